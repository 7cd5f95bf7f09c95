"""Retarget benchmark (not a test): a 10-minute take baked onto a Rigify rig.

    python benchmarks/retarget_bake.py                    # 72,000 frames (10 min at 120 Hz)
    python benchmarks/retarget_bake.py --frames 7200 --json out.json

Runs in the bpy module (real Blender 5.0). The take is the shipped example (CMU 01_01, 1,200
frames solved from its labels; ``--result`` takes a solve .npz instead) played forward and
backward to the length asked for. It is retargeted onto a rig Rigify generates from its Basic
Human metarig with ``blender.retarget.retarget_to_rig`` (reading the solve and the rig, body
forward pass, rest alignment, hands and feet, contacts, one action by ``foreach_set``), then each
stage is timed again on its own; the baseline, in the same run, is the solve's own bake of the same frames onto
NoiseTail's SMPL armature (``bake.bake_motion``: 24 bones, the keys only). The core math is also
timed without the proportion pass (``match_hands_feet=False``), to show what matching hands and
feet costs.
"""

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


def long_solve(result_path, frames: int):
    """(SolveResult, seconds to solve) of the example (or ``result_path``), tiled forward and
    backward to ``frames`` frames (no jump where it turns)."""
    import numpy as np

    from noisetail_addon.core.pipeline import SolveResult

    started = time.perf_counter()
    if result_path:
        result = SolveResult.load(result_path)
    else:
        from noisetail_addon.core.io import read_take
        from noisetail_addon.core.pipeline import solve_take

        result = solve_take(read_take(EXAMPLE), None, None, None)
    solve_s = time.perf_counter() - started
    order = np.concatenate([np.arange(len(result.poses)), np.arange(len(result.poses))[::-1]])
    pick = np.resize(order, frames)
    result.poses, result.trans = result.poses[pick], result.trans[pick]
    result.status = result.status[pick]
    result.frames = np.arange(frames)
    result.sigma, result.residuals = result.sigma[pick], result.residuals[pick]  # per-frame residuals
    for name in ("landmarks", "fitted_landmarks", "confidences", "point_labels", "marker_points",
                 "marker_filled", "label_confidence", "frame_track"):
        setattr(result, name, None)  # only the motion is retargeted
    return result, solve_s


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=72_000, help="frames to bake (default 72,000)")
    parser.add_argument("--result", default=None, help="a solve .npz (default: solve the shipped example)")
    parser.add_argument("--json", default=None, help="write the numbers as JSON")
    args = parser.parse_args(argv)

    import bpy  # first: addon_utils comes with it
    import addon_utils

    from noisetail_addon.blender import armature, bake, props, retarget, scene_build
    from noisetail_addon.blender.motion import as_solved_motion
    from noisetail_addon.core.body import load_body
    from noisetail_addon.core.retarget import SourcePose, plan_retarget, retarget_motion

    result, solve_s = long_solve(args.result, args.frames)
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    props.ensure_registered()
    body = load_body(result.body_path or None)

    # ----------------------------------------------------------------- baseline: the solve's own bake
    built = scene_build.build_result(bpy.context.scene, as_solved_motion(result), body, name="bench")
    source = built["armature"]
    smpl_motion, joint_names = scene_build.load_solve_data(source.noisetail.solve_data)
    rest = armature.bone_rest_rotations(source, joint_names)
    t0 = time.perf_counter()
    bake.bake_motion(source, smpl_motion, joint_names, rest, name="bench baseline")
    smpl_s = time.perf_counter() - t0

    # ----------------------------------------------------------------- the Rigify rig
    addon_utils.enable("rigify", default_set=True)
    from rigify import generate
    from rigify.metarigs.Basic import basic_human

    meta = bpy.data.objects.new("metarig", bpy.data.armatures.new("metarig"))
    bpy.context.scene.collection.objects.link(meta)
    bpy.context.view_layer.objects.active = meta
    basic_human.create(meta)
    bpy.ops.object.mode_set(mode="OBJECT")
    before = set(bpy.data.objects)
    generate.generate_rig(bpy.context, meta)
    rig = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")

    # ----------------------------------------------------------------- retarget, end to end and by stage
    t0 = time.perf_counter()
    baked = retarget.retarget_to_rig(source, rig, retarget.find_mapping(rig, "rigify"))
    total_s = time.perf_counter() - t0
    motion, _, _, _ = retarget.solve_of(source)
    t0 = time.perf_counter()
    pose = SourcePose.from_body(body, motion.betas, motion.poses, motion.trans, motion.fps)
    forward_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    plan = plan_retarget(retarget.rig_rest(rig), baked["mapping"], pose.rest)
    rig_motion = retarget_motion(plan, pose)
    math_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    retarget_motion(plan_retarget(retarget.rig_rest(rig), baked["mapping"], pose.rest), pose, match_hands_feet=False)
    math_without_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    bake.bake_bone_channels(rig, baked["frames"], rig_motion.bone_names, rig_motion.quaternions,
                            {baked["mapping"].bones["pelvis"]: rig_motion.root_location}, "bench keys only")
    keys_s = time.perf_counter() - t0

    curves = list(bake.action_fcurves(baked["action"], rig))
    keys = sum(len(c.keyframe_points) for c in curves)
    assert all(len(c.keyframe_points) == args.frames for c in curves)
    figures = {
        "frames": args.frames, "bones_keyed": len(rig_motion.bone_names), "fcurves": len(curves), "keys": keys,
        "retarget_total_s": round(total_s, 3),
        "stages_s": {"body_forward": round(forward_s, 3), "alignment_hands_feet_contacts": round(math_s, 3),
                     "alignment_contacts_without_hands_feet": round(math_without_s, 3),
                     "keys_foreach_set": round(keys_s, 3)},
        "frames_per_s": round(args.frames / total_s),
        "baseline_smpl_bake_s": round(smpl_s, 3),
        "ratio_to_baseline": round(total_s / smpl_s, 2),
        "contact_frames": int(sum(int(m.sum()) for m in rig_motion.contacts.values())),
        "solve_s": round(solve_s, 1),
    }
    print(f"retarget onto Rigify: {args.frames} frames, {len(curves)} F-curves, {keys:,} keys in "
          f"{total_s:.2f} s ({figures['frames_per_s']:,} frames/s; body forward {forward_s:.2f} s, "
          f"alignment + hands and feet + contacts {math_s:.2f} s (without hands and feet {math_without_s:.2f} s), "
          f"keys {keys_s:.2f} s)")
    print(f"baseline, the solve's own bake of the same frames onto its SMPL armature (24 bones): {smpl_s:.2f} s "
          f"(retarget / baseline = {figures['ratio_to_baseline']})")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
