"""Bake benchmark (not a test): how long NoiseTail's keyframe baking takes for a long take.

    python benchmarks/bake_benchmark.py                       # 72,000 frames (10 min at 120 Hz) x 24 bones
    python benchmarks/bake_benchmark.py --frames 7200 --insert-frames 100 --json out.json

Runs in the bpy module (real Blender 5.0). Bakes a synthetic random-walk motion on the free body's
armature with ``blender.bake.bake_motion`` (``keyframe_points.add`` + ``foreach_set``: 24 quaternion
bones + root location = 99 F-curves) and, for comparison, the per-key ``keyframe_insert`` loop on a
short range, extrapolated per key to the same number of keys. Optionally saves the .blend.
"""

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=72_000, help="frames to bake (default 72,000)")
    parser.add_argument("--insert-frames", type=int, default=200, help="frames for the keyframe_insert loop")
    parser.add_argument("--save", default=None, help="also save the baked .blend here and time it")
    parser.add_argument("--json", default=None, help="write the numbers as JSON")
    args = parser.parse_args(argv)

    import bpy
    import numpy as np

    from noisetail_addon.blender import armature, bake, props, scene_build
    from noisetail_addon.blender.convert import bone_pose_quaternions, root_bone_locations
    from noisetail_addon.blender.motion import synthetic_motion
    from noisetail_addon.core.body import load_body

    props.ensure_registered()
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    body = load_body(None)
    names = list(body.joint_names)
    motion = synthetic_motion(body, num_frames=args.frames, fps=120.0)
    collection = scene_build.take_collection(bpy.context.scene, "bench")
    channels = len(names) * 4 + 3
    keys = channels * args.frames

    # ----------------------------------------------------------------- NoiseTail bake
    arm = armature.build_armature(body, motion.betas, "bench fast", collection)
    rest = armature.bone_rest_rotations(arm, names)
    t0 = time.perf_counter()
    quats = bone_pose_quaternions(motion.poses, rest)
    root_bone_locations(motion.trans, rest[0])
    math_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    action = bake.bake_motion(arm, motion, names, rest)
    bake_s = time.perf_counter() - t0
    fcurves = list(bake.action_fcurves(action, arm))
    assert len(fcurves) == channels and all(len(fc.keyframe_points) == args.frames for fc in fcurves)
    # spot check: a key equals the solver's number
    curve = next(fc for fc in fcurves if fc.data_path == f'pose.bones["{names[5]}"].rotation_quaternion'
                 and fc.array_index == 2)
    sample = curve.keyframe_points[args.frames // 2].co[1]
    assert abs(sample - quats[args.frames // 2, 5, 2]) < 1e-6

    # ----------------------------------------------------------------- keyframe_insert loop
    slow = armature.build_armature(body, motion.betas, "bench insert", collection)
    n = min(args.insert_frames, args.frames)
    q_short = quats[:n]
    loc_short = root_bone_locations(motion.trans[:n], rest[0])
    t0 = time.perf_counter()
    for f in range(n):
        for j, name in enumerate(names):
            pose_bone = slow.pose.bones[name]
            pose_bone.rotation_quaternion = q_short[f, j]
            pose_bone.keyframe_insert("rotation_quaternion", frame=f + 1)
        root = slow.pose.bones[names[0]]
        root.location = loc_short[f]
        root.keyframe_insert("location", frame=f + 1)
    insert_s = time.perf_counter() - t0
    per_key_insert = insert_s / (channels * n)
    extrapolated = per_key_insert * keys

    result = {
        "blender": bpy.app.version_string,
        "frames": args.frames, "bones": len(names), "fcurves": channels, "keys": keys,
        "bake_seconds": round(bake_s, 3), "of_which_math_seconds": round(math_s, 3),
        "bake_us_per_key": round(bake_s / keys * 1e6, 4),
        "keyframe_insert_frames": n, "keyframe_insert_seconds": round(insert_s, 3),
        "keyframe_insert_us_per_key": round(per_key_insert * 1e6, 3),
        "keyframe_insert_extrapolated_seconds": round(extrapolated, 1),
        "speedup": round(extrapolated / bake_s, 1),
    }
    if args.save:
        t0 = time.perf_counter()
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.save).resolve()))
        result["save_seconds"] = round(time.perf_counter() - t0, 3)
        result["blend_mb"] = round(Path(args.save).stat().st_size / 1e6, 1)
    print(f"NoiseTail bake: {args.frames} frames x {len(names)} bones = {keys:,} keys in {bake_s:.2f} s "
          f"({result['bake_us_per_key']} us/key; conversion math {math_s:.2f} s)")
    print(f"keyframe_insert: {n} frames in {insert_s:.2f} s = {result['keyframe_insert_us_per_key']} us/key "
          f"-> {extrapolated:.0f} s extrapolated to {keys:,} keys ({result['speedup']}x slower)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
