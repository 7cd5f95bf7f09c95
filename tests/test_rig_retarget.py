"""Rig retargeting math without Blender (core/retarget): mapping, rest alignment, channels, contacts.

Rigs here are made from the free body itself: bones at its rest joints (or an A-pose of it), with
random bone rolls, an FBX-like object transform (turned, centimetre scale) and other proportions,
so that what must not matter (rolls, axes, rest pose, placement) is shown not to, and what must
(proportions, contacts) is measured. (``test_retarget.py`` is about the other direction: corpora
onto the body for training.)
"""

import json

import numpy as np
import pytest

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, load_body
from noisetail_addon.core.io.axes import CORE_TO_Z_UP
from noisetail_addon.core.retarget import (BoneMapping, MappingError, RigError, RigRest, SourcePose,
                                           auto_mapping, list_presets, plan_retarget, retarget_motion)
from noisetail_addon.core.retarget.contacts import detect_contacts
from noisetail_addon.core.retarget.rig import Z_UP_TO_CORE
from noisetail_addon.core.rotations import axis_angle_to_matrix, quaternion_to_matrix

FPS = 120.0
A_POSE_DEGREES = 45.0


@pytest.fixture(scope="module")
def body():
    return load_body()


def random_rotations(rng, count):
    return axis_angle_to_matrix(rng.normal(0, 1.5, (count, 3)))


def body_rig(body, betas=None, *, pose=None, names=None, rolls=True, matrix_world=None, seed=0,
             keep=None, leg_stretch=1.0) -> RigRest:
    """A rig whose bones sit on the body's joints (posed by ``pose`` (24, 3), e.g. an A-pose),
    with random rolls; ``keep``: only these SMPL joints get bones (the rest are left out);
    ``leg_stretch`` lengthens the shins (other proportions than the source)."""
    rng = np.random.default_rng(seed)
    out = body.forward(betas, None if pose is None else pose[None])
    joints, rots = out.joints[0].copy(), out.rotations[0]
    for side in ("left", "right"):
        knee, ankle = SMPL_JOINT_NAMES.index(f"{side}_knee"), SMPL_JOINT_NAMES.index(f"{side}_ankle")
        below = [ankle, SMPL_JOINT_NAMES.index(f"{side}_foot")]
        joints[below] += (leg_stretch - 1.0) * (joints[ankle] - joints[knee])
    world = np.eye(4) if matrix_world is None else np.asarray(matrix_world)
    axes = rots @ (random_rotations(rng, 24) if rolls else np.eye(3))
    kept = [j for j in range(24) if keep is None or SMPL_JOINT_NAMES[j] in keep]
    names = names or {n: f"bone_{n}" for n in SMPL_JOINT_NAMES}
    parents = []
    for j in kept:
        p = SMPL_PARENTS[j]
        while p >= 0 and p not in kept:
            p = SMPL_PARENTS[p]
        parents.append(kept.index(p) if p >= 0 else -1)
    inverse = np.linalg.inv(world)
    local = np.tile(np.eye(4), (len(kept), 1, 1))
    scale = np.cbrt(np.linalg.det(world[:3, :3]))
    rotation = world[:3, :3] / scale
    for i, j in enumerate(kept):
        blender_head = CORE_TO_Z_UP @ joints[j]
        local[i, :3, 3] = inverse[:3, :3] @ blender_head + inverse[:3, 3]
        local[i, :3, :3] = rotation.T @ CORE_TO_Z_UP @ axes[j]
    return RigRest(bone_names=[names[SMPL_JOINT_NAMES[j]] for j in kept], parents=np.array(parents),
                   matrix_local=local, matrix_world=world, connected=np.zeros(len(kept), bool), name="test rig")


def mapping_for(rig, names=None):
    names = names or {n: f"bone_{n}" for n in SMPL_JOINT_NAMES}
    return BoneMapping(bones={j: b for j, b in names.items() if b in rig.bone_names}, name="test")


def smooth_take(body, frames=90, seed=1):
    """A T-pose first frame, then smooth random motion of every joint and a walk of the root."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)[:, None, None]
    amplitude = rng.normal(0, 0.35, (1, 24, 3))
    poses = amplitude * np.sin(np.pi * t) * np.cos(3 * t + rng.uniform(0, 3, (1, 24, 1)))
    poses[0] = 0.0
    trans = np.stack([0.5 * t[:, 0, 0], 0.02 * np.sin(5 * t[:, 0, 0]), 0.8 * t[:, 0, 0]], axis=1)
    return SourcePose.from_body(body, None, poses, trans, FPS)


def fk_from_channels(plan, motion):
    """Rebuild world bone axes from the pose-bone quaternions the bake writes, the way Blender
    composes them (world_b = world_p Q_p^T Q_b L_b), to check the channels themselves."""
    local = quaternion_to_matrix(motion.quaternions)
    world = np.empty_like(motion.world)
    for s in range(len(plan.joints)):
        p = plan.parents[s]
        parent_part = np.eye(3) if p < 0 else world[p] @ plan.rest_axes[p].T
        world[s] = parent_part @ plan.rest_axes[s] @ local[:, s]
    return world


# ------------------------------------------------------------------------------------- poses
def test_same_body_any_rolls_gives_the_source_joints(body):
    source = smooth_take(body)
    rig = body_rig(body)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    motion = retarget_motion(plan, source, contacts=False)
    assert plan.scale == pytest.approx(1.0)
    assert np.abs(motion.joint_positions() - source.joints).max() < 1e-6
    # the channels Blender keys rebuild the same world axes
    assert np.abs(fk_from_channels(plan, motion) - motion.world).max() < 1e-6


def test_a_pose_rig_plays_a_t_pose_on_the_first_frame(body):
    pose = np.zeros((24, 3))
    down = np.radians(A_POSE_DEGREES)
    pose[SMPL_JOINT_NAMES.index("left_shoulder")] = [0, 0, -down]
    pose[SMPL_JOINT_NAMES.index("right_shoulder")] = [0, 0, down]
    rig = body_rig(body, pose=pose, seed=3)
    source = smooth_take(body)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    motion = retarget_motion(plan, source, contacts=False)
    positions = motion.joint_positions()
    assert np.abs(positions[0] - source.rest - source.joints[0, 0] + source.rest[0]).max() < 1e-6  # T-pose
    assert np.abs(positions - source.joints).max() < 1e-6
    wrist = SMPL_JOINT_NAMES.index("left_wrist")
    assert plan.rest_heads[plan.slot("left_wrist"), 1] < source.rest[wrist, 1] - 0.2  # the rig's rest really is an A


def test_fbx_like_object_transform_and_units(body):
    """A rig turned 90 degrees about X with a 0.01 scale (an FBX import) at an offset plays the same
    motion about its origin; the root location channel is in the rig's own (centimetre) units."""
    turn = np.eye(4)
    turn[:3, :3] = 0.01 * axis_angle_to_matrix(np.array([np.pi / 2, 0, 0]))
    turn[:3, 3] = [2.0, 1.0, 0.0]
    rig = body_rig(body, matrix_world=turn, seed=5)
    source = smooth_take(body)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    motion = retarget_motion(plan, source, contacts=False)
    origin = Z_UP_TO_CORE @ turn[:3, 3]
    assert np.abs(motion.joint_positions() - origin - source.joints).max() < 1e-6
    pelvis = plan.slot("pelvis")
    local = plan.rig.matrix_local[plan.bones[pelvis]]
    armature_head = local[:3, 3] + motion.root_location @ local[:3, :3].T
    world_head = armature_head @ turn[:3, :3].T + turn[:3, 3]
    assert np.abs(world_head @ Z_UP_TO_CORE.T - motion.heads[pelvis]).max() < 1e-6


def test_scaled_rig_scales_the_root_by_leg_length(body):
    rig = body_rig(body, seed=7)
    big = RigRest(rig.bone_names, rig.parents, rig.matrix_local.copy(), rig.matrix_world, rig.connected, "big")
    big.matrix_local[:, :3, 3] *= 1.25
    source = smooth_take(body)
    plan = plan_retarget(big, mapping_for(big), source.rest)
    motion = retarget_motion(plan, source, contacts=False)
    assert plan.scale == pytest.approx(1.25)
    assert np.abs(motion.joint_positions() - 1.25 * source.joints).max() < 1e-6


def test_missing_spine_and_collars_still_aim_the_chest(body):
    keep = set(SMPL_JOINT_NAMES) - {"spine2", "spine3", "left_collar", "right_collar"}
    rig = body_rig(body, keep=keep, seed=9)
    source = smooth_take(body)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    motion = retarget_motion(plan, source, contacts=False)
    positions = motion.joint_positions()
    neck = SMPL_JOINT_NAMES.index("neck")
    # one bone stands for spine1..3: the neck lands where the source's is (the chain is the same length
    # only at rest, so the error is the change of the spine's curvature)
    assert np.linalg.norm(positions[:, neck] - source.joints[:, neck], axis=1).max() < 0.03
    assert np.isnan(positions[:, SMPL_JOINT_NAMES.index("spine2")]).all()


# ------------------------------------------------------------------------------------- contacts
def planted_take(body, frames=120):
    """The left foot planted while the pelvis sways and turns (a step in place): the rig with
    longer shins would slide its foot without the contact pass."""
    t = np.linspace(0, 2 * np.pi, frames)
    poses = np.zeros((frames, 24, 3))
    poses[:, 0, 1] = 0.3 * np.sin(t)                        # pelvis turns ...
    poses[:, 0, 0] = 0.2 * np.sin(2 * t)                    # ... and tilts the standing leg
    poses[:, SMPL_JOINT_NAMES.index("right_hip"), 0] = -0.6 * np.clip(np.sin(t), 0, None)  # right leg lifts
    poses[:, SMPL_JOINT_NAMES.index("right_knee"), 0] = 1.0 * np.clip(np.sin(t), 0, None)
    rest = body.rest_joints()[0]
    out = body.forward(None, poses)
    ankle = SMPL_JOINT_NAMES.index("left_ankle")
    trans = out.joints[0, ankle] - out.joints[:, ankle]     # keep the left ankle where it starts
    trans[:, 1] += -rest[ankle, 1] + 0.08
    return SourcePose.from_body(body, None, poses, trans, FPS)


def slide(positions, planted):
    """Horizontal distance (m) of a point on each planted frame from where it stood on the first
    frame of that contact (a drift, stricter than the step from frame to frame)."""
    drift = np.zeros(len(positions))
    edges = np.diff(np.concatenate([[0], planted.astype(int), [0]]))
    for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        drift[start:stop] = np.linalg.norm(positions[start:stop, [0, 2]] - positions[start, [0, 2]], axis=1)
    return drift[planted]


def test_contacts_detected_and_kept_on_a_rig_with_other_proportions(body):
    source = planted_take(body)
    contacts = detect_contacts(source)
    assert contacts["left"].all()            # planted throughout
    assert not contacts["right"][20:45].any()  # lifted in the first half
    rig = body_rig(body, seed=11, leg_stretch=1.3)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    free = retarget_motion(plan, source, contacts=False)
    held = retarget_motion(plan, source, contacts=True)
    ankle = SMPL_JOINT_NAMES.index("left_ankle")
    before = slide(free.joint_positions()[:, ankle], contacts["left"])
    after = slide(held.joint_positions()[:, ankle], contacts["left"])
    assert before.max() > 0.005              # the proportions alone make it slide ...
    assert after.max() < 0.0005              # ... and the root correction + leg IK hold it
    assert np.abs(held.root_shift[:, [0, 2]]).max() > 0.001 and not held.root_shift[:, 1].any()  # over the floor only
    assert np.abs(fk_from_channels(plan, held) - held.world).max() < 1e-6
    # the leg stays one piece: thigh and shin keep their rest lengths
    hip, knee = plan.slot("left_hip"), plan.slot("left_knee")
    rest_thigh = np.linalg.norm(plan.rest_heads[knee] - plan.rest_heads[hip])
    assert np.abs(np.linalg.norm(held.heads[knee] - held.heads[hip], axis=1) - rest_thigh).max() < 1e-6


# ------------------------------------------------------------------------------------- mapping
def test_presets_load_and_each_is_found_by_its_own_names():
    assert {"rigify", "rigify_metarig", "mixamo", "unreal", "smpl"} <= set(list_presets())
    for name in list_presets():
        preset = BoneMapping.load(name)
        assert not preset.missing(), name
        parents = {b: None for b in preset.bones.values()}
        assert auto_mapping(list(preset.bones.values()), parents).name == name


def test_mixamo_with_another_namespace():
    preset = BoneMapping.load("mixamo")
    names = [b.replace("mixamorig:", "mixamorig7:") for b in preset.bones.values()]
    found = auto_mapping(names, {b: None for b in names})
    assert found.name == "mixamo" and found.bones["left_knee"] == "mixamorig7:LeftLeg"


def test_names_and_hierarchy_without_a_preset():
    # An ACCAD-like BVH skeleton (22 joints, no preset): names plus the spine chain.
    tree = {"Hips": None, "ToSpine": "Hips", "Spine": "ToSpine", "Spine1": "Spine", "Neck": "Spine1",
            "Head": "Neck"}
    for side in ("Left", "Right"):
        tree.update({f"{side}Shoulder": "Spine1", f"{side}Arm": f"{side}Shoulder",
                     f"{side}ForeArm": f"{side}Arm", f"{side}Hand": f"{side}ForeArm",
                     f"{side}UpLeg": "Hips", f"{side}Leg": f"{side}UpLeg", f"{side}Foot": f"{side}Leg",
                     f"{side}ToeBase": f"{side}Foot"})
    found = auto_mapping(list(tree), tree)
    assert found.name == "auto"
    assert found.bones["pelvis"] == "Hips" and found.bones["left_collar"] == "LeftShoulder"
    assert found.bones["left_shoulder"] == "LeftArm" and found.bones["right_ankle"] == "RightFoot"
    assert [found.bones[j] for j in ("spine1", "spine2", "spine3")] == ["ToSpine", "Spine", "Spine1"]
    unreal_like = {"pelvis": None, "thigh_l": "pelvis", "calf_l": "thigh_l"}
    with pytest.raises(MappingError) as err:
        auto_mapping(list(unreal_like), unreal_like, rig_name="Quadruped")
    message = str(err.value)
    assert "Quadruped" in message and "right_hip" in message and "left_wrist" in message
    assert "left_hip" not in message.split("joint(s)")[1].split(";")[0].split(", ")


def test_bad_mapping_names_what_is_wrong(body, tmp_path):
    rig = body_rig(body)
    mapping = mapping_for(rig)
    del mapping.bones["left_elbow"]
    mapping.bones["right_knee"] = "no_such_bone"
    with pytest.raises(MappingError) as err:
        plan_retarget(rig, mapping, body.rest_joints()[0])
    assert "left_elbow" in str(err.value) and "right_knee -> no_such_bone" in str(err.value)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"bones": {"left_elbo": "x"}}))
    with pytest.raises(MappingError, match="left_elbo"):
        BoneMapping.load(bad)
    saved = mapping_for(rig).save(tmp_path / "mine.json")
    assert BoneMapping.load(saved).bones == mapping_for(rig).bones


def test_sheared_rig_is_refused(body):
    rig = body_rig(body)
    with pytest.raises(RigError, match="non-uniform scale"):
        RigRest(rig.bone_names, rig.parents, rig.matrix_local, np.diag([1.0, 2.0, 1.0, 1.0]), rig.connected, "sheared")
