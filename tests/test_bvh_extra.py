"""bvh-extra (../shared/data/bvh-extra): the folder table, the new mappings, one short clip per
skeleton through the retargeter and the checks, and the splits staying stable for the corpus.

Skips when the shared folder is absent. Short clips only (a frame limit per clip): well under 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.data import bvh_extra
from training.data.bvh import read_bvh
from training.data.checks import check_clip
from training.data.retarget import JOINT_INDEX, Mapping, retarget
from training.data.splits import make_splits

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh-extra"
MAX_FRAMES = 90  # 3 s at 30 fps per clip
# One short clip per skeleton, and a stretch of it where the figure stands (frames at 30 fps).
CLIPS = {
    "accad_female1": "Female1_B03_Walk1.bvh",
    "animated_drawings/fair1": "zombie.bvh",
    "animated_drawings/rokoko": "jesse_dance.bvh",
    "animated_drawings/cmu1": "jumping_jacks.bvh",
    "cmu_creativeinquiry": "94_01.bvh",
    "cmu_nub_daz": "80_64.bvh",
}

needs_data = pytest.mark.skipif(not ROOT.is_dir(), reason=f"shared bvh-extra data not found at {ROOT}")


@pytest.fixture(scope="module")
def table():
    return bvh_extra.load_table()


@pytest.fixture(scope="module")
def body():
    from noisetail_addon.core.body import load_body

    return load_body()


def test_table_loads_and_names_mappings(table):
    for folder, spec in table.items():
        if spec.skip:
            assert spec.skip.strip(), folder
            continue
        mapping = spec.load_mapping()  # every mapping the table names loads
        assert mapping.joints and spec.scale > 0 and spec.up_axis in ("y", "z")


@needs_data
def test_table_covers_every_folder(table):
    folders = bvh_extra.motion_folders(ROOT)
    assert folders, ROOT
    assert bvh_extra.uncovered_folders(ROOT, table) == []
    assert set(CLIPS) == {f for f in folders if not table[f].skip}


@needs_data
@pytest.mark.parametrize("folder", sorted(CLIPS))
def test_mapping_joints_exist_in_every_file(table, folder):
    spec = table[folder]
    mapping = spec.load_mapping()
    for path in sorted((ROOT / folder).glob("*.bvh")):
        motion = read_bvh(path, scale=spec.scale, up_axis=spec.up_axis)
        mapping.check(motion)  # KeyError naming the absent joints otherwise
        if spec.fps is not None:
            assert motion.fps == pytest.approx(spec.fps, rel=bvh_extra.FPS_TOLERANCE), path.name


@needs_data
@pytest.mark.parametrize("folder", sorted(CLIPS))
def test_source_left_is_anatomical_left(table, folder):
    """The source's 'Left' joints are on the figure's left (left x up points forward, the way the
    toes point), i.e. the names and the up-axis turn do not mirror the figure."""
    spec = table[folder]
    mapping = spec.load_mapping()
    motion = bvh_extra.read_clip_motion(ROOT / folder / CLIPS[folder], spec, 30.0, max_frames=MAX_FRAMES)
    world_rot, world_pos = motion.forward()

    def pos(smpl):
        return motion.point_positions(world_rot, world_pos, mapping.joints.get(smpl, smpl))

    lateral = pos("left_hip") - pos("right_hip")
    up = pos("neck") - 0.5 * (pos("left_hip") + pos("right_hip"))
    foot = "left_foot" if "left_foot" in mapping.joints else "left_ankle"
    toe = pos(mapping.ends[foot]) if foot in mapping.ends else pos(foot)
    forward = toe - pos("left_ankle")
    assert np.median(up[:, 1] / np.linalg.norm(up, axis=1)) > 0.7  # Y up after the file's up axis
    assert np.median(np.sum(np.cross(lateral, up) * forward, axis=1)) > 0


@needs_data
@pytest.mark.parametrize("folder", sorted(CLIPS))
def test_short_clip_retargets_and_passes_checks(table, body, folder):
    spec = table[folder]
    motion = bvh_extra.read_clip_motion(ROOT / folder / CLIPS[folder], spec, 30.0, max_frames=None)
    motion = motion.frames(slice(0, MAX_FRAMES))
    result = retarget(motion, spec.load_mapping(), body)
    names = list(result.source_names)
    hips = 0.5 * (result.source_joints[:, names.index("left_hip")] + result.source_joints[:, names.index("right_hip")])
    check = check_clip(body, result.poses, result.trans, result.fps, source_hips=hips,
                       source_floor_gap=result.source_floor_gap)
    assert check.passed, (folder, check.reasons)
    joints = body.forward(None, result.poses, result.trans).joints
    # Upright: the head above the pelvis in every frame.
    assert np.all(joints[:, JOINT_INDEX["head"], 1] > joints[:, 0, 1])
    # Feet near the floor (the checks hold the soles' 5th percentile to +-3 cm): the lower ankle
    # (~8 cm above the sole standing flat, more on tiptoe) is below 25 cm in a tenth of the frames
    # (dances jump) and never under the floor.
    ankles = np.minimum(joints[:, JOINT_INDEX["left_ankle"], 1], joints[:, JOINT_INDEX["right_ankle"], 1])
    assert np.percentile(ankles, 10) < 0.25 and ankles.min() > 0.0
    assert abs(check.measures["sole_p5_cm"]) <= 3.0
    # The body's left hand is the source's left hand (nearer it than the source's right hand), and
    # on the body's left side (+X of the pelvis frame).
    left, right = joints[:, JOINT_INDEX["left_wrist"]], joints[:, JOINT_INDEX["right_wrist"]]
    src_left, src_right = (result.source_joints[:, names.index(n)] for n in ("left_wrist", "right_wrist"))
    assert np.mean(np.linalg.norm(left - src_left, axis=1) < np.linalg.norm(left - src_right, axis=1)) > 0.9
    pelvis = body.forward(None, result.poses, result.trans).rotations[:, 0]
    side = np.einsum("fij,fi->fj", pelvis, left - right)[:, 0]  # in the pelvis frame: +X is left
    assert np.mean(side > 0) > 0.9


def test_extra_takes_never_move_corpus_splits():
    """Adding inputs deals the corpus's takes exactly as without them; an extra file of a corpus take
    joins that take's split; the extra takes are split per source without straddling."""
    corpus_groups = {f"{i:02d}_01__x.npz": f"{i:02d}_01" for i in range(1, 60)}
    corpus_clips = {f: g for f, g in corpus_groups.items()}
    alone = make_splits(corpus_groups, corpus_clips, seed=0)
    groups, clips, later = dict(corpus_groups), dict(corpus_clips), {}
    for k in range(30):  # ACCAD-like: two files (a take and its T2 retake) per group
        for suffix in ("", "T2"):
            f = f"Female1_A{k:02d}{suffix}__accad.npz"
            groups[f], clips[f], later[f] = f"accad:Female1_A{k:02d}", f"accad:Female1_A{k:02d}{suffix}", "accad"
    groups["87_03_cmu__fbx.npz"], clips["87_03_cmu__fbx.npz"], later["87_03_cmu__fbx.npz"] = "05_01", "87_03", "fbx"
    both = make_splits(groups, clips, seed=0, later=later)
    side = {f: s for s, files in both.items() for f in files}
    for split, files in alone.items():
        assert all(side[f] == split for f in files)
    assert side["87_03_cmu__fbx.npz"] == side["05_01__x.npz"]
    for k in range(30):
        assert side[f"Female1_A{k:02d}__accad.npz"] == side[f"Female1_A{k:02d}T2__accad.npz"]
    accad = [side[f] for f in later if f.startswith("Female1")]
    assert accad.count("val") >= 4 and accad.count("test") >= 4  # its own ~80/10/10


def test_accad_take_codes_and_cmu_ids(table):
    accad = table["accad_female1"]
    assert accad.clip_of("Female1_A02_SwayT2") == "accad:Female1_A02_SwayT2"
    assert accad.same_take("Female1_A02_SwayT2") == accad.same_take("Female1_A02_Sway") == ("accad:Female1_A02",)
    assert accad.same_take("Female1_B21_S2_PutDownBoxToWalk") == ("accad:Female1_B21",)
    assert table["cmu_creativeinquiry"].clip_of("94_01") == "94_01"
    assert table["cmu_nub_daz"].clip_of("80_52") == "80_52"
    assert table["cmu_nub_daz"].drop_first_frames > 0
