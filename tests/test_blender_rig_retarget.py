"""Retargeting onto real rigs in real Blender (the bpy module): Rigify's human metarig and the rig
it generates, a rig from a shared BVH (Blender's BVH importer), one from the shared FBX (Blender's
FBX importer), and an A-pose rig.

The take is the shipped example (CMU 01_01), frames 0:240 solved from its labels. For each rig,
what Blender evaluates after the bake (world bone heads, frame by frame) is compared with
- core's prediction (the bake is exact),
- the solve's own joints height-scaled: scaled by the leg-length ratio about the rig's origin, the
  one scale the retarget uses for the root and for the proportion pass's targets
  (``transfer.height_scaled``). Measured per group: the ends the proportion pass places (ankles,
  wrists: on target wherever the limb can reach), the knees and elbows between (placed by the IK
  at the rig's own bone lengths), the hips and shoulders (where the rig's pelvis and trunk put
  them) and the neck and head (on the spine, moved by no pass); the same figures without the pass
  (core's numbers, which the bake reproduces) show what it changed,
- the solve's contacts: the rig's ankles must not slide where the solve's feet are planted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402  (comes with bpy)

from noisetail_addon.core.body import SMPL_JOINT_NAMES  # noqa: E402
from noisetail_addon.core.retarget import BoneMapping, MappingError  # noqa: E402
from noisetail_addon.core.retarget.rig import Z_UP_TO_CORE  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"
SOLVE_FRAMES = "0:240"
CHECK_EVERY = 8             # frames between the frames Blender evaluates for the checks
BAKE_TOLERANCE = 1e-3       # m: evaluated heads vs core (keys are float32, Rigify adds its mechanism)
DEFORM_TOLERANCE = 2e-3     # m: a Rigify deform bone's head vs the FK control it follows
JOINT_AIM = 0.02            # m: the aim for joints vs the height-scaled source
SLIDE_AIM = 0.005           # m: the aim for an ankle's slide per contact frame
A_POSE_DEGREES = 45.0
CLI_WRIST_FRAMES = range(500, 740, 24)  # scene frames of the second take (the action left assigned)
BVH_SCALE = 0.01            # the ACCAD BVH is in centimetres
# Joints compared with the source: the limbs, where every rig agrees on the anatomy (pelvis and
# spine bones sit at different heights on each rig: Rigify's torso control is between the hips).
LIMB_BONES = tuple((f"{side}_{a}", f"{side}_{b}") for side in ("left", "right")
                   for a, b in (("hip", "knee"), ("knee", "ankle"), ("shoulder", "elbow"), ("elbow", "wrist")))
LIMB_JOINTS = ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
               "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
# ... in groups: what the proportion pass places, what its IK puts between, what the trunk carries
# (with fixed bone lengths a rig with wider hips or a shorter trunk can never match those), and
# what sits on the spine (moved by no pass).
JOINT_GROUPS = {
    "ends": ("left_ankle", "right_ankle", "left_wrist", "right_wrist"),
    "knees_elbows": ("left_knee", "right_knee", "left_elbow", "right_elbow"),
    "hips_shoulders": ("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
    "neck_head": ("neck", "head"),
}
LIMB_OF_END = {f"{side}_{end}": (f"{side}_{root}", f"{side}_{mid}", f"{side}_{end}")
               for side in ("left", "right") for root, mid, end in (("hip", "knee", "ankle"), ("shoulder", "elbow", "wrist"))}


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.pipeline import solve_take

    result = solve_take(read_take(EXAMPLE), None, None, None, frames=SOLVE_FRAMES)
    path = tmp_path_factory.mktemp("solve") / "example.npz"
    result.save(path)
    return path


def fresh_scene(solved_path):
    """An empty file holding the solve's SMPL armature (as the solve's own .blend does)."""
    from noisetail_addon.blender import props
    from noisetail_addon.blender.headless import build_scene
    from noisetail_addon.core.pipeline import SolveResult

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    props.ensure_registered()
    built = build_scene(SolveResult.load(solved_path), name="example")
    return built["armature"]


def new_armature(name):
    obj = bpy.data.objects.new(name, bpy.data.armatures.new(name))
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def metarig():
    addon_utils.enable("rigify", default_set=True)
    from rigify.metarigs import human

    obj = new_armature("metarig")
    human.create(obj)  # leaves the armature in edit mode
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def rigify_rig():
    """A rig generated by Rigify (its generate API) from the Basic Human metarig."""
    addon_utils.enable("rigify", default_set=True)
    from rigify import generate
    from rigify.metarigs.Basic import basic_human

    meta = new_armature("basic metarig")
    basic_human.create(meta)
    bpy.ops.object.mode_set(mode="OBJECT")
    before = set(bpy.data.objects)
    generate.generate_rig(bpy.context, meta)
    rig = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    meta.hide_set(True)
    return rig


def a_pose_rig():
    """The human metarig with its arms turned down 45 degrees at the shoulder (an A-pose rest)."""
    from mathutils import Matrix

    obj = metarig()
    obj.name = "A-pose rig"
    bpy.ops.object.mode_set(mode="EDIT")
    bones = obj.data.edit_bones
    for side, sign in (("L", 1.0), ("R", -1.0)):
        root = bones[f"upper_arm.{side}"]
        pivot = root.head.copy()
        turn = Matrix.Rotation(sign * np.radians(A_POSE_DEGREES), 4, "Y")  # +X arm down about +Y
        for bone in [root] + list(root.children_recursive):
            matrix = bone.matrix.copy()
            matrix.translation -= pivot
            matrix = turn @ matrix
            matrix.translation += pivot
            length = bone.length
            bone.matrix = matrix
            bone.length = length
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def imported_rig(path):
    before = set(bpy.data.objects)
    if path.suffix.lower() == ".bvh":
        bpy.ops.import_anim.bvh(filepath=str(path), global_scale=BVH_SCALE)
    else:
        bpy.ops.import_scene.fbx(filepath=str(path))
    rig = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    rig.animation_data_clear()  # the file's own motion: the retarget replaces it
    for pose_bone in rig.pose.bones:
        pose_bone.matrix_basis.identity()
    return rig


def evaluated_heads(rig, bone_names, frames):
    """(F, B, 3) world heads Blender evaluates (core axes)."""
    out = np.empty((len(frames), len(bone_names), 3))
    scene = bpy.context.scene
    for i, frame in enumerate(frames):
        scene.frame_set(int(frame))
        world = np.array(rig.matrix_world)
        for b, name in enumerate(bone_names):
            head = world[:3, :3] @ np.array(rig.pose.bones[name].head) + world[:3, 3]
            out[i, b] = Z_UP_TO_CORE @ head
    return out


def mm(errors) -> dict:
    errors = np.asarray(errors)
    if not errors.size:
        return {"mean": None, "max": None}
    return {"mean": round(1000 * float(errors.mean()), 1), "max": round(1000 * float(errors.max()), 1)}


def check_rig(source, rig, expect_preset):
    from noisetail_addon.blender.retarget import retarget_to_rig, solve_of
    from noisetail_addon.core.retarget import SourcePose, retarget_motion
    from noisetail_addon.core.retarget.contacts import BLEND_SECONDS
    from noisetail_addon.core.retarget.proportions import SOFT_REACH_START
    from noisetail_addon.core.retarget.transfer import height_scaled

    baked = retarget_to_rig(source, rig)  # the defaults: contacts kept, hands and feet matched
    mapping, motion = baked["mapping"], baked["motion"]
    assert mapping.name == expect_preset
    plan = motion.plan
    picks = np.arange(0, len(baked["frames"]), CHECK_EVERY)
    names = motion.bone_names
    heads = evaluated_heads(rig, names, baked["frames"][picks])
    bake_error = np.abs(heads - np.swapaxes(motion.heads, 0, 1)[picks]).max()
    assert bake_error < BAKE_TOLERANCE, f"{rig.name}: evaluated bones differ from core by {bake_error:.4f} m"

    # against the solve's joints (the frames the bake played), height-scaled about the rig's origin
    solve, body, _, _ = solve_of(source)
    solved = solve.solved
    pose = SourcePose.from_body(body, solve.betas, solve.poses[solved], solve.trans[solved], solve.fps)
    expected = height_scaled(plan, pose.joints[picks])
    # without the proportion pass: core's numbers (the bake reproduces core's, checked above)
    without_motion = retarget_motion(plan, pose, match_hands_feet=False)
    without = np.swapaxes(without_motion.heads, 0, 1)[picks]

    def errors(positions, joints):
        joints = [j for j in joints if j in plan.joints]
        slots, index = [plan.slot(j) for j in joints], [SMPL_JOINT_NAMES.index(j) for j in joints]
        return np.linalg.norm(positions[:, slots] - expected[:, index], axis=-1)

    def joint(positions, name):
        return positions[:, plan.slot(name)]

    # Ends the limb can reach (its target no further than the soft reach's start of its length, or
    # than the solve's own limb is stretched) and no contact holds: on target to the bake's precision.
    # The others the soft reach eases (short of a target the limb would have to be straighter for).
    blend_frames = int(round(BLEND_SECONDS * pose.fps))
    held = {end: np.zeros(len(picks), bool) for end in JOINT_GROUPS["ends"]}
    for side in ("left", "right"):
        near_contact = np.convolve(motion.contacts[side].astype(float), np.ones(2 * blend_frames + 1), "same") > 0
        held[f"{side}_ankle"] = near_contact[picks]
    reach_error, eased_error, eased = [], [], []
    for end, (root_joint, mid_joint, _) in LIMB_OF_END.items():
        root, mid, tip = (joint(heads, j) for j in (root_joint, mid_joint, end))
        length = np.linalg.norm(mid - root, axis=1) + np.linalg.norm(tip - mid, axis=1)
        wanted = np.linalg.norm(expected[:, SMPL_JOINT_NAMES.index(end)] - root, axis=1) / length
        s_root, s_mid, s_end = (pose.joints[picks, SMPL_JOINT_NAMES.index(j)] for j in (root_joint, mid_joint, end))
        solve_stretch = np.linalg.norm(s_end - s_root, axis=1) / (np.linalg.norm(s_mid - s_root, axis=1)
                                                                   + np.linalg.norm(s_end - s_mid, axis=1))
        reachable = (wanted <= SOFT_REACH_START) | (wanted <= solve_stretch)
        free = reachable & ~held[end]
        reach_error.append(errors(heads, (end,))[free, 0])
        eased_error.append(errors(heads, (end,))[~reachable, 0])
        eased.append(~reachable)
    reach_error, eased_error, eased = (np.concatenate(x) for x in (reach_error, eased_error, eased))

    # The pose, apart from proportions: each limb bone's direction against the solve's, as the
    # distance its far end would be off at the rig's bone length (a rig's limbs and shoulders are
    # longer or wider than the body's, which moves its joints even when every bone points right).
    def pose_error(positions):
        out = []
        for a, b in LIMB_BONES:
            if a in plan.joints and b in plan.joints:
                rig_bone = joint(positions, b) - joint(positions, a)
                solve_bone = pose.joints[picks, SMPL_JOINT_NAMES.index(b)] - pose.joints[picks, SMPL_JOINT_NAMES.index(a)]
                length = np.linalg.norm(rig_bone, axis=-1)
                out.append(np.linalg.norm(rig_bone - length[:, None] * solve_bone
                                          / np.linalg.norm(solve_bone, axis=-1, keepdims=True), axis=-1))
        return np.stack(out, axis=1)

    # contacts: the rig's ankles on the solve's planted frames, and how far the scaled solve's own
    # ankle drifts there from where it stood on average (what holding the foot still must cost)
    slides, planted_error, solve_drift = [], [], []
    for side in ("left", "right"):
        planted = motion.contacts[side]
        index = SMPL_JOINT_NAMES.index(f"{side}_ankle")
        ankle = evaluated_heads(rig, [mapping.bones[f"{side}_ankle"]], baked["frames"][planted])[:, 0]
        scaled = height_scaled(plan, pose.joints[planted, index])
        planted_error.append(np.linalg.norm(ankle - scaled, axis=1))
        runs = np.split(np.arange(len(ankle)), np.flatnonzero(np.diff(np.flatnonzero(planted)) > 1) + 1)
        for run in runs:
            if len(run) > 1:
                slides.append(np.linalg.norm(np.diff(ankle[run][:, [0, 2]], axis=0), axis=1))
                solve_drift.append(np.linalg.norm(scaled[run][:, [0, 2]] - scaled[run][:, [0, 2]].mean(axis=0), axis=1))
    slide = np.concatenate(slides) if slides else np.zeros(0)
    with_pose, without_pose = pose_error(heads), pose_error(without)
    figures = {"rig": rig.name, "preset": mapping.name, "bones": len(names), "scale": round(plan.scale, 3),
               "bake_error_mm": round(1000 * bake_error, 3),
               "joint_error_mm": {"with": mm(errors(heads, LIMB_JOINTS)), "without": mm(errors(without, LIMB_JOINTS))},
               **{f"{group}_mm": {"with": mm(errors(heads, joints)), "without": mm(errors(without, joints))}
                  for group, joints in JOINT_GROUPS.items()},
               "ends_by_joint_mm": {end: mm(errors(heads, (end,))) for end in JOINT_GROUPS["ends"]},
               "reachable_ends_mm": mm(reach_error), "eased_ends_mm": mm(eased_error),
               "eased_ends_share": round(float(eased.mean()), 3),
               "planted_ankles_mm": mm(np.concatenate(planted_error)),
               "solve_planted_drift_mm": mm(np.concatenate(solve_drift)),
               "pose_error_mm": {"with": mm(with_pose), "without": mm(without_pose)},
               "contact_frames": int(sum(m.sum() for m in motion.contacts.values())),
               "root_shift_mm_max": {"with": round(1000 * float(np.abs(motion.root_shift).max()), 1),
                                     "without": round(1000 * float(np.abs(without_motion.root_shift).max()), 1)},
               "slide_mm": {"mean": round(1000 * slide.mean(), 2) if len(slide) else 0.0,
                            "max": round(1000 * slide.max(), 2) if len(slide) else 0.0}}
    print(json.dumps(figures))
    assert figures["contact_frames"] > 0, "the example take stands still at its start: contacts expected"
    assert slide.max() <= SLIDE_AIM, figures
    # the pass: reachable free ends on target; the ends within the aim on average, and far nearer
    # than the rotation transfer leaves them
    assert len(reach_error) and reach_error.max() < BAKE_TOLERANCE, figures
    ends_with, ends_without = errors(heads, JOINT_GROUPS["ends"]), errors(without, JOINT_GROUPS["ends"])
    assert ends_with.mean() < JOINT_AIM and ends_with.mean() < 0.5 * ends_without.mean(), figures
    # without the pass every limb bone points where the solve's does (the contact pass aside)
    assert without_pose.mean() < JOINT_AIM, figures
    return baked, figures, heads


def test_rigify_generated_rig(solved):
    source = fresh_scene(solved)
    rig = rigify_rig()
    baked, figures, heads = check_rig(source, rig, "rigify")
    assert all(rig.pose.bones[s["bone"]][s["property"]] == s["value"] for s in baked["mapping"].settings)
    # the deform bones follow the FK controls that were keyed
    mapping = baked["mapping"]
    picks = baked["frames"][:: CHECK_EVERY * 3]
    joints = [j for j in mapping.deform if j in mapping.bones]
    controls = evaluated_heads(rig, [mapping.bones[j] for j in joints], picks)
    deform = evaluated_heads(rig, [mapping.deform[j] for j in joints], picks)
    assert np.abs(controls - deform).max() < DEFORM_TOLERANCE
    # a re-bake replaces the take's action
    action_name = baked["action"].name
    from noisetail_addon.blender.retarget import retarget_to_rig

    again = retarget_to_rig(source, rig)
    assert again["action"].name == action_name
    assert sum(a.name.startswith(action_name) for a in bpy.data.actions) == 1


def test_rigify_metarig_and_a_pose(solved):
    source = fresh_scene(solved)
    _, figures, heads = check_rig(source, metarig(), "rigify_metarig")
    rig = a_pose_rig()
    baked, a_figures, a_heads = check_rig(source, rig, "rigify_metarig")
    # the A-pose rig plays the same pose as the T-pose metarig: its arms are lifted into the T
    assert np.abs(a_heads - heads).max() < BAKE_TOLERANCE * 5


def test_bvh_rig(solved, shared_dir):
    path = shared_dir / "data" / "bvh-extra" / "accad_female1" / "Female1_A01_Stand.bvh"
    source = fresh_scene(solved)
    check_rig(source, imported_rig(path), "auto")


def test_fbx_rig(solved, shared_dir):
    path = shared_dir / "data" / "bvh-extra" / "cmu_ojh6404_fbx" / "87_03_cmu.fbx"
    source = fresh_scene(solved)
    check_rig(source, imported_rig(path), "auto")


def snapshot():
    """What a failed retarget must leave as it was."""
    return {"actions": sorted(a.name for a in bpy.data.actions),
            "objects": sorted(o.name for o in bpy.data.objects),
            "poses": {o.name: [tuple(p.matrix_basis.col[3]) + tuple(p.rotation_quaternion) + (p.rotation_mode,)
                               for p in o.pose.bones] for o in bpy.data.objects if o.type == "ARMATURE"}}


def test_a_rig_that_cannot_be_mapped_changes_nothing(solved):
    from noisetail_addon.blender.retarget import retarget_to_rig

    source = fresh_scene(solved)
    rig = new_armature("tail rig")
    bpy.ops.object.mode_set(mode="EDIT")
    for k, name in enumerate(("Hips", "LeftUpLeg", "LeftLeg", "Tail1")):
        bone = rig.data.edit_bones.new(name)
        bone.head, bone.tail = (0, 0, 1 - 0.2 * k), (0, 0.1, 1 - 0.2 * k)
    bpy.ops.object.mode_set(mode="OBJECT")
    before = snapshot()
    with pytest.raises(MappingError) as err:
        retarget_to_rig(source, rig)
    assert "tail rig" in str(err.value) and "right_hip" in str(err.value) and "left_wrist" in str(err.value)
    # a preset whose bones are not all there
    with pytest.raises(MappingError, match="torso"):
        retarget_to_rig(source, rig, BoneMapping.load("rigify"))
    assert snapshot() == before


def two_take_blend(solved, path):
    """A solve .blend holding two takes (as a batch session would): the example and a copy
    starting later."""
    from noisetail_addon.blender.headless import build_scene
    from noisetail_addon.core.pipeline import SolveResult

    fresh_scene(solved)
    build_scene(SolveResult.load(solved), name="second take", start_frame=500, match_scene=False)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


def test_cli_retarget_every_take_of_a_blend(solved, tmp_path):
    from noisetail_addon.blender_cli import main

    two_take_blend(solved, tmp_path / "session.blend")
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    rigify_rig()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "character.blend"))
    out = tmp_path / "out.blend"
    assert main(["retarget", str(tmp_path / "session.blend"), "--target", str(tmp_path / "character.blend"),
                 "--preset", "rigify", "-o", str(out)]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(out))
    from noisetail_addon.blender.bake import action_fcurves

    rig = next(o for o in bpy.data.objects if o.type == "ARMATURE" and "torso" in o.data.bones)
    actions = {a.name: a for a in bpy.data.actions if a.name.endswith(f"-> {rig.name}")}
    assert set(actions) == {f"example -> {rig.name}", f"second take -> {rig.name}"}
    assert all(a.use_fake_user for a in actions.values())
    curves = action_fcurves(rig.animation_data.action, rig)
    assert len(curves) == 4 * len(BoneMapping.load("rigify").bones) + 3
    assert {len(c.keyframe_points) for c in curves} == {240}
    assert rig.animation_data.action.frame_range[0] == 500  # the last take's action is the one assigned
    assert sum(1 for o in bpy.data.objects if o.type == "ARMATURE" and o.noisetail.role == "ARMATURE") == 2
    # a rig that cannot be mapped: a clear error, exit status 1, no file
    bad = tmp_path / "bad.blend"
    assert main(["retarget", str(tmp_path / "session.blend"), "--target", str(tmp_path / "character.blend"),
                 "--preset", "unreal", "-o", str(bad)]) == 1
    assert not bad.exists()
    # --no-match-hands-feet: bones only turn as the solve's do, so the wrist lands elsewhere (the
    # proportion pass moves Rigify's wrists by 69 mm on average on this take)
    plain = tmp_path / "rotations_only.blend"
    assert main(["retarget", str(tmp_path / "session.blend"), "--target", str(tmp_path / "character.blend"),
                 "--preset", "rigify", "--no-match-hands-feet", "-o", str(plain)]) == 0
    wrists = []
    for path in (out, plain):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        rig = next(o for o in bpy.data.objects if o.type == "ARMATURE" and "torso" in o.data.bones)
        wrists.append(evaluated_heads(rig, ["hand_fk.L"], CLI_WRIST_FRAMES)[:, 0])
    assert np.linalg.norm(wrists[0] - wrists[1], axis=1).mean() > JOINT_AIM


def test_panel_operators(solved, tmp_path):
    """The panel's operators in a child process (the add-on registered as Blender would)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, __file__, "child_operators", str(solved), str(tmp_path)], cwd=REPO,
                            capture_output=True, text=True, timeout=300, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, result.stdout[-3000:] + result.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["found"] == "rigify" and out["pairs"] == 24 and out["mapped"] == len(BoneMapping.load("rigify").bones)
    assert out["retarget"] == ["FINISHED"] and out["action"] == f"example -> {out['rig']}"
    assert out["edited"] == "upper_arm_fk.L" and out["loaded_bone"] == "upper_arm_fk.L"
    assert "no bone for SMPL joint(s) left_elbow" in out["bad"] and out["unchanged"]
    assert {"template_list:retarget_pairs", "prop:retarget_target", "prop:retarget_contacts",
            "prop:retarget_match_hands_feet", "operator:noisetail.retarget"} <= set(out["panel_calls"])


def child_operators(solved, tmp):
    import types

    import noisetail_addon as nt
    from test_blender_scene import _FakeLayout

    class Layout(_FakeLayout):
        def template_list(self, list_type, list_id, data, prop, active_data, active_prop, **kwargs):
            assert list_type in dir(bpy.types) and prop in data.bl_rna.properties
            self.calls.append(("template_list", prop))

    nt.register()
    tmp = Path(tmp)
    fresh_scene(solved)
    settings = bpy.context.scene.noisetail
    rig = rigify_rig()
    out = {}
    settings.retarget_target = rig
    assert bpy.ops.noisetail.retarget_find_mapping() == {"FINISHED"}
    pairs = settings.retarget_pairs
    out["pairs"], out["mapped"] = len(pairs), sum(1 for p in pairs if p.bone)
    out["found"] = "rigify" if pairs[SMPL_JOINT_NAMES.index("pelvis")].bone == "torso" else "?"
    # an edit in the list (unmap the left hand's joint: allowed), saved and loaded as a preset
    pairs[SMPL_JOINT_NAMES.index("left_foot")].bone = ""
    out["edited"] = pairs[SMPL_JOINT_NAMES.index("left_shoulder")].bone
    assert bpy.ops.noisetail.retarget_save_preset(filepath=str(tmp / "mine.json")) == {"FINISHED"}
    bpy.context.view_layer.objects.active = next(o for o in bpy.data.objects if o.noisetail.role == "ARMATURE")
    out["retarget"] = list(bpy.ops.noisetail.retarget())
    out["action"], out["rig"] = rig.animation_data.action.name, rig.name
    settings.retarget_pairs.clear()
    assert bpy.ops.noisetail.retarget_load_preset(filepath=str(tmp / "mine.json")) == {"FINISHED"}
    out["loaded_bone"] = settings.retarget_pairs[SMPL_JOINT_NAMES.index("left_shoulder")].bone
    calls = []
    bpy.types.NOISETAIL_PT_retarget.draw(types.SimpleNamespace(layout=Layout(calls)), bpy.context)
    out["panel_calls"] = [f"{kind}:{what}" for kind, what in calls]
    # a target the list cannot drive: the operator cancels with the message, the scene stays
    pairs = settings.retarget_pairs
    pairs[SMPL_JOINT_NAMES.index("left_elbow")].bone = ""
    before = snapshot()
    try:  # an operator that reports an error raises it when called from Python
        out["bad"] = list(bpy.ops.noisetail.retarget())
    except RuntimeError as exc:
        out["bad"] = str(exc)
    out["unchanged"] = snapshot() == before
    nt.unregister()
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    import sys

    globals()[sys.argv[1]](*sys.argv[2:])
