"""Retargeting onto the 24-joint body, the AMASS and BVH readers, and take-safe splits."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, load_body
from noisetail_addon.core.rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_matrix
from training.data.amass import read_amass, write_amass
from training.data.bvh import read_bvh, write_bvh
from training.data.corpus import CorpusEntry, note_clip_ids, read_manifest, take_groups
from training.data.retarget import JOINT_INDEX, Mapping, calibrate, list_mappings, retarget
from training.data.skeleton import SourceMotion, load_corpus_clip
from training.data.splits import clip_ids_overlap, make_splits

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CORPUS = SHARED / "data" / "cmu"
# Angles below this (degrees) count as equal: float noise of the conversions, far below any real
# misalignment (a wrong bone roll or a mirrored limb is tens of degrees).
ANGLE_TOL_DEG = 0.5
BONES = [(j, SMPL_PARENTS[j]) for j in range(1, 22)]  # bones up to the wrists (hands: no fingers)


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.fixture(scope="module")
def corpus():
    if not (CORPUS / "manifest.csv").exists():
        pytest.skip(f"shared corpus not found at {CORPUS} (only on development machines)")
    return CORPUS


# ----------------------------------------------------------------------------- synthetic sources
def tpose_source(body, frames_rot: np.ndarray, pre_rotations: np.ndarray | None = None) -> tuple[SourceMotion, Mapping]:
    """A source with the target's own skeleton and names (zero pose = the target's T-pose).

    ``pre_rotations`` (24, 3, 3) re-express every joint in a rolled frame, as FBX/CC rigs do: the
    zero pose then has arbitrary bone frames (a 'degenerate' rig) but the same motion in world."""
    rest = body.rest_joints()[0]
    parents = np.array(SMPL_PARENTS)
    offsets = np.zeros_like(rest)
    offsets[1:] = rest[1:] - rest[parents[1:]]
    local = np.asarray(frames_rot, dtype=float)
    if pre_rotations is not None:
        # Joint j's frame is F_j = W_j Q_j: local'_j = Q_p^T L_j Q_j, offsets'_j = Q_p^T offsets_j.
        q = pre_rotations
        local = np.einsum("jba,fjbc,jcd->fjad", q[parents.clip(0)], local, q)
        local[:, 0] = np.einsum("fab,bc->fac", frames_rot[:, 0], q[0])
        offsets = np.einsum("jba,jb->ja", q[parents.clip(0)], offsets)
        offsets[0] = 0
    ends = {"left_foot_end": (JOINT_INDEX["left_foot"], np.array([0, 0, 0.08])),
            "right_foot_end": (JOINT_INDEX["right_foot"], np.array([0, 0, 0.08])),
            "head_end": (JOINT_INDEX["head"], np.array([0, 0.12, 0]))}
    if pre_rotations is not None:
        ends = {k: (p, pre_rotations[p].T @ o) for k, (p, o) in ends.items()}
    motion = SourceMotion(
        joint_names=SMPL_JOINT_NAMES, parents=parents, offsets=offsets, rotations=matrix_to_quaternion(local),
        root_translation=np.tile(rest[0], (len(local), 1)), fps=30.0, end_sites=ends)
    mapping = Mapping.from_dict({
        "tag": "tpose", "zero_pose": "anatomical" if pre_rotations is None else "degenerate",
        "joints": {n: n for n in SMPL_JOINT_NAMES if n not in ("left_hand", "right_hand")},
        "ends": {"left_foot": "left_foot_end", "right_foot": "right_foot_end", "head": "head_end",
                 "left_wrist": "left_hand", "right_wrist": "right_hand"}})
    return motion, mapping


def flexing_motion(frames: int = 40, seed: int = 0) -> np.ndarray:
    """Local rotations (F, 24, 3, 3): knees fold about +X, elbows forwards, the rest sways a little."""
    rng = np.random.default_rng(seed)
    aa = rng.normal(0, 0.03, (frames, 24, 3))
    bend = np.linspace(0.2, 1.5, frames)
    aa[:, JOINT_INDEX["left_knee"]] = np.outer(bend, [1, 0, 0])
    aa[:, JOINT_INDEX["right_knee"]] = np.outer(bend, [1, 0, 0])
    aa[:, JOINT_INDEX["left_elbow"]] = np.outer(bend, [0, -1, 0])
    aa[:, JOINT_INDEX["right_elbow"]] = np.outer(bend, [0, 1, 0])
    aa[:, 0] = 0
    return axis_angle_to_matrix(aa)


def bone_angles(body, result, source_world_pos: np.ndarray, names) -> np.ndarray:
    """(F, bones) angle (degrees) between target and source world bone directions."""
    joints = body.forward(None, result.poses, result.trans).joints
    index = {n: k for k, n in enumerate(names)}
    out = []
    for j, p in BONES:
        a, b = SMPL_JOINT_NAMES[p], SMPL_JOINT_NAMES[j]
        if a in index and b in index:
            t = joints[:, j] - joints[:, p]
            s = source_world_pos[:, index[b]] - source_world_pos[:, index[a]]
            cos = np.sum(t * s, 1) / np.linalg.norm(t, axis=1) / np.linalg.norm(s, axis=1)
            out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.stack(out, 1)


def rotation_angles_deg(poses: np.ndarray) -> np.ndarray:
    return np.degrees(np.linalg.norm(poses, axis=-1))


# ----------------------------------------------------------------------------- retargeting
def test_zero_pose_of_a_tpose_source_is_the_target_rest(body):
    motion, mapping = tpose_source(body, flexing_motion())
    calibration = calibrate(motion, mapping, body)
    # Every bone found its direction (wrists and toes through the mapping's 'ends') and its roll.
    assert calibration.roll_source["left_wrist"] == "left_arm" and calibration.roll_source["right_foot"] == "right_leg"
    zero = replace(motion, rotations=matrix_to_quaternion(np.tile(np.eye(3), (1, 24, 1, 1))),
                   root_translation=motion.root_translation[:1])
    result = retarget(zero, mapping, body, calibration=calibration, floor=False)
    assert rotation_angles_deg(result.poses[0]).max() < ANGLE_TOL_DEG
    np.testing.assert_allclose(result.trans[0], 0, atol=1e-3)  # the pelvis: up to the root


def test_rolled_bone_frames_recover_the_same_motion(body):
    """A rig whose joints use arbitrary frames (zero pose: every bone rolled and bent) replays the
    same world motion as the plain T-pose rig: the retarget reads bone rolls from the motion."""
    rotations = flexing_motion(frames=60, seed=1)
    plain = retarget(*tpose_source(body, rotations), body, floor=False)
    rng = np.random.default_rng(2)
    pre = axis_angle_to_matrix(rng.normal(0, 1.2, (24, 3)))
    rolled = retarget(*tpose_source(body, rotations, pre_rotations=pre), body, floor=False)
    relative = np.einsum("fjba,fjbc->fjac", axis_angle_to_matrix(plain.poses), axis_angle_to_matrix(rolled.poses))
    angle = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    # Mean-pose leaves (the head) and averaged rolls agree to a few degrees; the limbs exactly.
    limbs = [JOINT_INDEX[n] for n in ("left_hip", "left_knee", "right_knee", "left_shoulder", "left_elbow", "right_elbow")]
    assert np.median(angle[:, limbs]) < ANGLE_TOL_DEG
    assert np.median(angle[:, :22]) < 5.0
    np.testing.assert_allclose(plain.trans, rolled.trans, atol=1e-6)


def test_arms_down_source_keeps_world_bone_directions(body):
    """A source whose zero pose has the arms down (not a T-pose): its zero pose retargets to arms
    down, and a known elbow rotation gives the target's forearm the source's world direction."""
    rotations = flexing_motion()
    motion, mapping = tpose_source(body, rotations)
    # Arms down: rotate each upper arm's offset chain by 90 degrees about the forward axis.
    down = {"left": axis_angle_to_matrix(np.array([0, 0, -np.pi / 2])), "right": axis_angle_to_matrix(np.array([0, 0, np.pi / 2]))}
    offsets = motion.offsets.copy()
    for side, rot in down.items():
        for joint in ("elbow", "wrist", "hand"):
            j = JOINT_INDEX[f"{side}_{joint}"]
            offsets[j] = rot @ offsets[j]
    motion = replace(motion, offsets=offsets)
    calibration = calibrate(motion, mapping, body)
    frame = np.tile(np.eye(3), (2, 24, 1, 1))
    frame[1, JOINT_INDEX["left_elbow"]] = axis_angle_to_matrix(np.array([0.0, 0.0, 1.1]))
    frame[1, JOINT_INDEX["right_shoulder"]] = axis_angle_to_matrix(np.array([0.4, -0.3, 0.2]))
    probe = replace(motion, rotations=matrix_to_quaternion(frame), root_translation=motion.root_translation[:2])
    result = retarget(probe, mapping, body, calibration=calibration, floor=False)
    _, source_pos = probe.forward()
    angles = bone_angles(body, result, source_pos, probe.joint_names)
    assert angles.max() < ANGLE_TOL_DEG
    wrist = body.forward(None, result.poses, result.trans).joints[0, JOINT_INDEX["left_wrist"]]
    elbow = body.forward(None, result.poses, result.trans).joints[0, JOINT_INDEX["left_elbow"]]
    assert (wrist - elbow)[1] < -0.2  # arm hangs down at the source's zero pose


def test_known_elbow_rotation_on_corpus_sources(body, corpus):
    """On real skeletons (arms-down DeepMimic, degenerate CC_Base): rotating the source elbow by a
    known rotation turns the target forearm to the source forearm's world direction."""
    for name in ("02_01__deepmimic.npz", "07_03__iclone.npz"):
        motion = load_corpus_clip(corpus / name).frames(slice(0, 60))
        mapping = Mapping.load(name.split("__")[1][:-4])
        calibration = calibrate(motion, mapping, body)
        elbow = motion.index(mapping.joints["left_elbow"])
        probe = motion.frames(slice(10, 11))
        turned = probe.rotations.copy()
        turned[0, elbow] = matrix_to_quaternion(quaternion_to_matrix(turned[0, elbow])
                                                @ axis_angle_to_matrix(np.array([0.0, 0.0, 0.7])))
        probe = replace(probe, rotations=turned)
        result = retarget(probe, mapping, body, calibration=calibration, floor=False)
        world_rot, world_pos = probe.forward()
        source_forearm = (probe.point_positions(world_rot, world_pos, mapping.joints["left_wrist"])
                          - world_pos[:, elbow])[0]
        joints = body.forward(None, result.poses, result.trans).joints[0]
        target_forearm = joints[JOINT_INDEX["left_wrist"]] - joints[JOINT_INDEX["left_elbow"]]
        cos = source_forearm @ target_forearm / np.linalg.norm(source_forearm) / np.linalg.norm(target_forearm)
        assert np.degrees(np.arccos(min(1.0, cos))) < ANGLE_TOL_DEG, name


@pytest.mark.parametrize("tag", ["acrnn", "amp", "cmumax", "cmump", "deepmimic", "fbxcmu", "fbxneo", "iclone"])
def test_every_corpus_convention_retargets_upright(body, corpus, tag):
    entry = next(e for e in read_manifest(corpus) if e.tag == tag)
    motion = load_corpus_clip(corpus / entry.file).frames(slice(0, 90))
    result = retarget(motion, Mapping.load(tag), body)
    assert np.isfinite(result.poses).all() and np.isfinite(result.trans).all()
    out = body.forward(None, result.poses, result.trans)
    trunk = out.joints[:, JOINT_INDEX["neck"]] - out.joints[:, 0]
    assert np.median(trunk[:, 1] / np.linalg.norm(trunk, axis=1)) > 0.8  # upright, Y up
    # The body's left (+X at rest) is where the source's left hip is.
    left = out.joints[:, JOINT_INDEX["left_hip"]] - out.joints[:, JOINT_INDEX["right_hip"]]
    names = list(result.source_names)
    source_left = result.source_joints[:, names.index("left_hip")] - result.source_joints[:, names.index("right_hip")]
    assert np.all(np.sum(left * source_left, axis=1) > 0)
    assert sorted(list_mappings()) == sorted(["acrnn", "amp", "cmumax", "cmump", "deepmimic", "fbxcmu", "fbxneo", "iclone"])


# ----------------------------------------------------------------------------- readers
def test_amass_round_trip(body, tmp_path):
    rng = np.random.default_rng(3)
    frames = 20
    poses = rng.normal(0, 0.3, (frames, 24, 3))
    poses[:, 22:] = 0  # SMPL+H has no SMPL hand joints: they come back at rest
    trans = rng.normal(0, 0.5, (frames, 3))
    path = tmp_path / "subject_01_poses.npz"
    write_amass(path, poses, trans, fps=60.0, body=body)
    with np.load(path) as data:
        assert data["poses"].shape == (frames, 156)
    result, meta = read_amass(path, body, floor=False)
    assert result.fps == 60.0 and meta["gender"] == "neutral"
    assert result.missing_joints == ["left_hand", "right_hand"]
    np.testing.assert_allclose(axis_angle_to_matrix(result.poses), axis_angle_to_matrix(poses), atol=1e-9)
    np.testing.assert_allclose(result.trans, trans, atol=1e-9)
    # The file really is Z-up: its third translation axis is our height (pelvis = J0 + trans there).
    pelvis_rest = body.rest_joints()[0, 0]
    with np.load(path) as data:
        np.testing.assert_allclose(data["trans"][:, 2] + pelvis_rest[2], trans[:, 1] + pelvis_rest[1], atol=1e-9)
    resampled, _ = read_amass(path, body, fps=30.0)
    assert len(resampled.poses) == frames // 2 and resampled.fps == 30.0


def test_amass_smpl_24_keeps_hands(body, tmp_path):
    rng = np.random.default_rng(4)
    poses = rng.normal(0, 0.2, (5, 72))
    path = tmp_path / "smpl.npz"
    np.savez(path, poses=poses, trans=np.zeros((5, 3)), betas=np.zeros(10), mocap_framerate=30.0, gender="male")
    result, meta = read_amass(path, body, floor=False)
    assert result.missing_joints == [] and meta["gender"] == "male"
    np.testing.assert_allclose(result.poses[:, 1:], poses.reshape(5, 24, 3)[:, 1:], atol=1e-12)


TINY_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT Leg
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -45 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 90 0 0 0 0 0 0 0
10 95 0 0 0 0 90 0 0
"""


def test_bvh_parse_tiny(tmp_path):
    path = tmp_path / "tiny.bvh"
    path.write_text(TINY_BVH)
    motion = read_bvh(path)  # 'auto': 85 units tall -> centimetres
    assert motion.joint_names == ("Hips", "Leg") and abs(motion.fps - 30.0) < 1e-3
    np.testing.assert_allclose(motion.offsets[1], [0, -0.4, 0])
    np.testing.assert_allclose(motion.root_translation[1], [0.1, 0.95, 0])
    world_rot, world_pos = motion.forward()
    foot = motion.point_positions(world_rot, world_pos, "Leg_end")
    np.testing.assert_allclose(foot[0], [0, 0.9 - 0.85, 0], atol=1e-9)
    # Frame 2: the leg turned 90 degrees about Z swings the end site from -Y to +X.
    np.testing.assert_allclose(foot[1] - world_pos[1, 1], [0.45, 0, 0], atol=1e-9)


def test_bvh_round_trip_of_a_corpus_clip(body, corpus, tmp_path):
    motion = load_corpus_clip(corpus / "60_01__acrnn.npz").frames(slice(0, 30))
    path = tmp_path / "60_01.bvh"
    write_bvh(path, motion)
    parsed = read_bvh(path, scale=1.0)
    order = [parsed.index(n) for n in motion.joint_names]
    _, pos_a = motion.forward()
    _, pos_b = parsed.forward()
    np.testing.assert_allclose(pos_b[:, order], pos_a, atol=1e-5)
    mapping = Mapping.load("acrnn")
    a, b = retarget(motion, mapping, body), retarget(parsed, mapping, body)
    np.testing.assert_allclose(axis_angle_to_matrix(b.poses), axis_angle_to_matrix(a.poses), atol=1e-4)
    np.testing.assert_allclose(b.trans, a.trans, atol=1e-4)


# ----------------------------------------------------------------------------- splits
def _entry(file, clip, tag, guess=()):
    return CorpusEntry(file=file, clip=clip, subject="?", tag=tag, description="", seconds=1.0, same_take_as=guess)


def test_splits_never_share_a_take():
    entries = [_entry(f"{s:02d}_{t:02d}__{tag}.npz", f"{s:02d}_{t:02d}", tag)
               for s in range(1, 30) for t in range(1, 4) for tag in ("iclone", "deepmimic")]
    entries.append(_entry("amp_walk__amp.npz", "amp_walk", "amp", note_clip_ids("07_01|08_02")))
    entries += [_entry("60_05__acrnn.npz", "60_05", "acrnn"), _entry("61_05__acrnn.npz", "61_05", "acrnn")]
    groups = take_groups(entries)
    assert groups["amp_walk__amp.npz"] == groups["07_01__iclone.npz"] == groups["08_02__deepmimic.npz"]
    assert groups["60_05__acrnn.npz"] == groups["61_05__acrnn.npz"]
    splits = make_splits(groups, {e.file: e.clip for e in entries}, seed=5)
    assert not clip_ids_overlap(splits, groups)
    clips = {name: {groups[f] for f in files} for name, files in splits.items()}
    assert not (clips["train"] & clips["val"] or clips["train"] & clips["test"] or clips["val"] & clips["test"])
    total = sum(len(v) for v in splits.values())
    assert total == len(entries) and 0.7 < len(splits["train"]) / total < 0.9
    assert make_splits(groups, {e.file: e.clip for e in entries}, seed=5) == splits  # seeded


def test_corpus_splits_by_clip_id(corpus):
    entries = read_manifest(corpus)
    groups = take_groups(entries)
    splits = make_splits(groups, {e.file: e.clip for e in entries})
    assert not clip_ids_overlap(splits, groups)
    clip_split = {}
    for name, files in splits.items():
        for f in files:
            clip = next(e.clip for e in entries if e.file == f)
            assert clip_split.setdefault(clip, name) == name
