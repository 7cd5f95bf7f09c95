"""Rig retargeting math without Blender (core/retarget): mapping, rest alignment, channels, contacts.

Rigs here are made from the free body itself: bones at its rest joints (or an A-pose of it), with
random bone rolls, an FBX-like object transform (turned, centimetre scale) and other proportions,
so that what must not matter (rolls, axes, rest pose, placement) is shown not to, and what must
(proportions: hands and feet on the scaled solve; contacts) is measured. The defaults run the
proportion pass, so the exact-match tests also show it leaves a rig of the solve's proportions
as the rotation transfer has it. (``test_retarget.py`` is about the other direction: corpora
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
from noisetail_addon.core.retarget.ik import LIMBS, POLE_HINT_SHARE, limb_pole_hints, two_bone_ik
from noisetail_addon.core.retarget.proportions import SOFT_REACH_START, soft_reach
from noisetail_addon.core.retarget.rig import Z_UP_TO_CORE
from noisetail_addon.core.rotations import axis_angle_to_matrix, quaternion_to_matrix

FPS = 120.0
A_POSE_DEGREES = 45.0
JOINT = {name: k for k, name in enumerate(SMPL_JOINT_NAMES)}
LIMB_ENDS = [JOINT[chain[2]] for chain in LIMBS.values()]  # ankles and wrists
EXACT = 1e-6  # m: what float64 round-off leaves of "the same position"


@pytest.fixture(scope="module")
def body():
    return load_body()


def random_rotations(rng, count):
    return axis_angle_to_matrix(rng.normal(0, 1.5, (count, 3)))


def body_rig(body, betas=None, *, pose=None, names=None, rolls=True, matrix_world=None, seed=0,
             keep=None, leg_stretch=1.0, arm_stretch=1.0) -> RigRest:
    """A rig whose bones sit on the body's joints (posed by ``pose`` (24, 3), e.g. an A-pose),
    with random rolls; ``keep``: only these SMPL joints get bones (the rest are left out);
    ``leg_stretch`` and ``arm_stretch`` scale the shins and forearms (other proportions than the
    source)."""
    rng = np.random.default_rng(seed)
    out = body.forward(betas, None if pose is None else pose[None])
    joints, rots = out.joints[0].copy(), out.rotations[0]
    for side in ("left", "right"):
        for mid_name, end_name, below_name, stretch in (("knee", "ankle", "foot", leg_stretch),
                                                        ("elbow", "wrist", "hand", arm_stretch)):
            mid, end, below = (SMPL_JOINT_NAMES.index(f"{side}_{n}") for n in (mid_name, end_name, below_name))
            joints[[end, below]] += (stretch - 1.0) * (joints[end] - joints[mid])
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
    free = retarget_motion(plan, source, contacts=False, match_hands_feet=False)
    held = retarget_motion(plan, source, contacts=True, match_hands_feet=False)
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
    # with the proportion pass (the default) first: the contact still wins on the planted frames,
    # and the root needs less correction, the foot already standing where the scaled solve's does
    both = retarget_motion(plan, source)
    assert slide(both.joint_positions()[:, ankle], contacts["left"]).max() < 0.0005
    assert np.abs(both.root_shift).max() < 0.5 * np.abs(held.root_shift).max()
    assert np.abs(fk_from_channels(plan, both) - both.world).max() < 1e-6


# ------------------------------------------------------------------------------------- hands and feet
def limb_points(positions, limb):
    return [positions[:, JOINT[name]] for name in LIMBS[limb]]


def bend_degrees(positions, limb):
    """(F,) how far each frame's knee or elbow is bent from straight."""
    root, mid, end = limb_points(positions, limb)
    upper, lower = mid - root, end - mid
    cosine = np.sum(upper * lower, axis=1) / np.linalg.norm(upper, axis=1) / np.linalg.norm(lower, axis=1)
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def side_of_line(positions, limb):
    """(F, 3) the middle joint's offset from the root -> end line."""
    root, mid, end = limb_points(positions, limb)
    line = (end - root) / np.linalg.norm(end - root, axis=1, keepdims=True)
    return (mid - root) - np.sum((mid - root) * line, axis=1, keepdims=True) * line


def test_hands_and_feet_land_on_the_scaled_solve(body):
    """Shorter shins (the root scaled by the shorter legs, the arms relatively longer): the rotation
    transfer alone leaves ankles and wrists centimetres off the height-scaled solve; the proportion
    pass puts them on it wherever the limb can reach, with rigid bones, hands and feet keeping their
    world rotation and knees and elbows bending to the side the solve's do."""
    source = smooth_take(body)
    rig = body_rig(body, seed=13, leg_stretch=0.8)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    rotations_only = retarget_motion(plan, source, contacts=False, match_hands_feet=False)
    matched = retarget_motion(plan, source, contacts=False)
    assert matched.matched_limbs == tuple(LIMBS) and rotations_only.matched_limbs == ()
    expected = plan.rig.origin + plan.scale * source.joints  # the root's scale, about the rig's origin
    positions = matched.joint_positions()
    before = np.linalg.norm(rotations_only.joint_positions()[:, LIMB_ENDS] - expected[:, LIMB_ENDS], axis=-1)
    after = np.linalg.norm(positions[:, LIMB_ENDS] - expected[:, LIMB_ENDS], axis=-1)
    assert before.mean(axis=0).min() > 0.01  # every end was a centimetre off or more
    checked_bends = 0
    for column, limb in enumerate(LIMBS):
        root, mid, end = limb_points(positions, limb)
        length = np.linalg.norm(mid - root, axis=1) + np.linalg.norm(end - mid, axis=1)
        wanted = np.linalg.norm(expected[:, JOINT[LIMBS[limb][2]]] - root, axis=1) / length
        s_root, s_mid, s_end = limb_points(source.joints, limb)
        source_extension = np.linalg.norm(s_end - s_root, axis=1) / (np.linalg.norm(s_mid - s_root, axis=1)
                                                                       + np.linalg.norm(s_end - s_mid, axis=1))
        reachable = (wanted <= SOFT_REACH_START) | (wanted <= source_extension)
        assert reachable.mean() > 0.7, limb
        assert after[reachable, column].max() < EXACT, limb
        assert after[:, column].max() < 0.1 * before[:, column].mean(), limb  # the rest: eased, not left
        # the knee or elbow on the side of the line the solve's is, where the solve's is bent by more
        # than the pole hint's share (straighter, the hint decides)
        bent = np.linalg.norm(side_of_line(source.joints, limb), axis=1) > POLE_HINT_SHARE * plan.scale * (
            np.linalg.norm(s_mid - s_root, axis=1) + np.linalg.norm(s_end - s_mid, axis=1))
        checked_bends += int(bent.sum())
        assert np.all(np.sum(side_of_line(positions, limb)[bent] * side_of_line(source.joints, limb)[bent], axis=1) > 0), limb
    assert checked_bends > 20
    # rigid bones: every mapped bone keeps its rest length
    for s in range(len(plan.joints)):
        p = plan.parents[s]
        if p >= 0 and plan.joints[p] != "pelvis":
            rest = np.linalg.norm(plan.rest_heads[s] - plan.rest_heads[p])
            assert np.abs(np.linalg.norm(matched.heads[s] - matched.heads[p], axis=1) - rest).max() < EXACT
    # hands and feet (and the toes and fingers below) keep their world rotation; so does the trunk
    untouched = [plan.slot(j) for j in plan.joints if j not in {c[0] for c in LIMBS.values()} | {c[1] for c in LIMBS.values()}]
    assert np.abs(matched.world[untouched] - rotations_only.world[untouched]).max() < EXACT
    assert np.abs(fk_from_channels(plan, matched) - matched.world).max() < 1e-6


def test_a_limb_too_short_eases_towards_straight_and_never_snaps(body):
    """An arm that bends and straightens again on a rig whose forearms are 20 % short: the target
    leaves its reach as the solve's arm straightens. Held to a hard limit the elbow would snap
    straight (its angle goes as the square root of what is left); the soft reach keeps its speed
    near the solve's own, and it is straight exactly where the solve's is."""
    frames = 121
    poses = np.zeros((frames, 24, 3))
    poses[:, JOINT["left_elbow"], 1] = -1.2 * np.sin(np.linspace(0.0, np.pi, frames)) ** 2  # folds forward
    source = SourcePose.from_body(body, None, poses, np.zeros(3), FPS)
    rig = body_rig(body, seed=17, arm_stretch=0.8)
    plan = plan_retarget(rig, mapping_for(rig), source.rest)
    rotations_only = retarget_motion(plan, source, contacts=False, match_hands_feet=False)
    matched = retarget_motion(plan, source, contacts=False)
    shoulder, elbow, wrist = (plan.slot(name) for name in LIMBS["left_arm"])
    goal = plan.rig.origin + plan.scale * source.joints[:, JOINT["left_wrist"]]
    hard_elbow, hard_wrist = two_bone_ik(rotations_only.heads[shoulder], rotations_only.heads[elbow],
                                         rotations_only.heads[wrist], goal, limb_pole_hints(source, "left_arm"))
    hard = rotations_only.joint_positions()
    hard[:, JOINT["left_elbow"]], hard[:, JOINT["left_wrist"]] = hard_elbow, hard_wrist
    step = {name: np.abs(np.diff(bend_degrees(points, "left_arm"))).max()
            for name, points in (("source", source.joints), ("soft", matched.joint_positions()), ("hard", hard))}
    assert step["hard"] > 2.5 * step["source"]   # the snap the soft reach is there to prevent ...
    assert step["soft"] < 1.5 * step["source"]   # ... and does
    out_of_reach = np.linalg.norm(matched.joint_positions()[:, JOINT["left_wrist"]] - goal, axis=1) > EXACT
    assert 0.1 < out_of_reach.mean() < 0.9       # the take really leaves the arm's reach and comes back
    straight = bend_degrees(source.joints, "left_arm") < 1.0
    assert np.all(bend_degrees(matched.joint_positions(), "left_arm")[straight] < 1.0)  # a T stays a T


def test_soft_reach_is_the_wanted_reach_up_to_its_start_and_below_full_length_after():
    wanted = np.linspace(0.0, 1.5, 1501)  # float64 rounds the easing to 1 only past about 1.8
    eased = soft_reach(wanted)
    assert np.array_equal(eased[wanted <= SOFT_REACH_START], wanted[wanted <= SOFT_REACH_START])
    assert np.all(eased < 1.0) and np.all(np.diff(eased) > 0)
    near_start = np.linspace(SOFT_REACH_START - 0.01, SOFT_REACH_START + 0.01, 2001)
    slope = np.diff(soft_reach(near_start)) / np.diff(near_start)
    assert np.abs(np.diff(slope)).max() < 1e-3  # no kink where the easing starts (a kink would jump by ~1)


def test_two_bone_ik_bends_a_straight_limb_to_its_hint_and_leaves_a_reached_one_alone():
    root = np.zeros((1, 3))
    hint = np.array([[0.0, 0.0, 1.0]])
    length = 0.45 + 0.4
    goal = np.array([[0.0, -0.7, 0.0]])
    for off_line in (0.0, -0.001, 0.001):  # straight, a millimetre to the wrong side, to the right one
        mid, end = np.array([[0.0, -0.45, off_line]]), np.array([[0.0, -length, 0.0]])
        new_mid, new_end = two_bone_ik(root, mid, end, goal, hint)
        assert np.allclose(new_end, goal)
        assert new_mid[0, 2] > 0.1, off_line  # to the hint's side, not flipped to the other
        assert np.isclose(np.linalg.norm(new_mid - root), 0.45) and np.isclose(np.linalg.norm(new_end - new_mid), 0.4)
    # bent clearly away from the hint: its own plane holds
    mid, end = np.array([[0.0, -0.4, -0.2]]), np.array([[0.0, -0.75, 0.0]])
    assert two_bone_ik(root, mid, end, goal, hint)[0][0, 2] < -0.1
    # a goal already reached: nothing moves
    new_mid, new_end = two_bone_ik(root, mid, end, end.copy(), hint)
    assert np.abs(new_mid - mid).max() < 1e-12 and np.abs(new_end - end).max() < 1e-12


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
