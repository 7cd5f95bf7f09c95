"""Per-limb landing shares and swap rates of the network alone on real takes
(``noisetail_addon.core.infer.real_check``), checked on known relabelings of real and rest-body markers."""

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.infer import real_check as rc
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout
from noisetail_addon.core.track.seed import half_turn_partners


@pytest.fixture(scope="module")
def cmu():
    body = load_body()
    layout = load_layout("cmu41", body)
    rest = LayoutLandmarks(body, layout)().reshape(-1, 3)[:layout.num_markers]
    return layout, rest, rc.limb_groups(layout.marker_labels, half_turn_partners(rest, layout.num_markers))


def _frames(rest, count=20, seed=0):
    """``count`` copies of the rest markers, each moved somewhere on the floor."""
    shift = np.random.default_rng(seed).uniform(-2.0, 2.0, (count, 1, 3)) * np.array([1.0, 0.0, 1.0])
    return rest[None] + shift


def _swap(groups, left, right):
    """A relabeling that trades the markers of two limbs with their mirror partners."""
    perm = np.arange(len(groups.labels))
    for i in np.concatenate([groups.groups[left], groups.groups[right]]):
        perm[i] = groups.mirror[i]
    return perm


def test_limb_groups_of_the_cmu_set(cmu):
    layout, _, groups = cmu
    names = lambda key: sorted(layout.marker_labels[i] for i in groups.groups[key])  # noqa: E731
    assert names("left_leg") == sorted(["LTHI", "LKNE", "LSHN", "LANK", "LHEE", "LTOE", "LMT5"])
    assert names("right_arm") == sorted(["RUPA", "RELB", "RFRM", "RWRA", "RWRB", "RFIN"])
    assert names("left_foot") == sorted(["LANK", "LHEE", "LTOE", "LMT5"])
    assert {"C7", "CLAV", "RBAC", "LFHD", "LSHO", "LFWT"} <= set(names("torso_head"))
    labels = layout.marker_labels
    assert labels[groups.mirror[labels.index("LKNE")]] == "RKNE"
    assert labels[groups.mirror[labels.index("RBAC")]] == "RBAC"  # unpaired
    assert labels[groups.half_turn[labels.index("LFHD")]] == "RBHD"
    assert labels[groups.half_turn[labels.index("CLAV")]] == "C7"
    total = sum(len(groups.groups[k]) for k in rc.LIMBS)
    assert total == layout.num_markers


def test_right_labels_read_as_right(cmu):
    _, rest, groups = cmu
    truth = _frames(rest)
    noisy = truth + np.random.default_rng(1).normal(0, 0.003, truth.shape)
    report = rc.limb_report(noisy, truth, groups)
    assert report["markers_on_own_pct"] == 100.0
    assert all(v["on_own_pct"] == 100.0 for v in report["limbs"].values())
    assert all(v == 0.0 for v in report["swaps_pct"].values())


def test_swapped_legs_read_as_a_full_leg_swap(cmu):
    _, rest, groups = cmu
    truth = _frames(rest)
    perm = _swap(groups, "left_leg", "right_leg")
    report = rc.limb_report(truth[:, perm], truth, groups)
    swaps = report["swaps_pct"]
    assert swaps["legs_swapped"] == 100.0 and swaps["feet_swapped"] == 100.0
    assert swaps["arms_swapped"] == 0.0 and swaps["mirrored"] == 0.0 and swaps["half_turn"] == 0.0
    assert report["limbs"]["left_leg"]["on_own_pct"] == 0.0 and report["limbs"]["right_leg"]["on_own_pct"] == 0.0
    assert report["limbs"]["left_arm"]["on_own_pct"] == 100.0 and report["limbs"]["torso_head"]["on_own_pct"] == 100.0


def test_swapped_arms_in_half_the_frames(cmu):
    _, rest, groups = cmu
    truth = _frames(rest, count=40)
    predicted = truth.copy()
    predicted[::2] = truth[::2][:, _swap(groups, "left_arm", "right_arm")]
    report = rc.limb_report(predicted, truth, groups)
    assert report["swaps_pct"]["arms_swapped"] == 50.0 and report["swaps_pct"]["legs_swapped"] == 0.0
    assert report["limbs"]["right_arm"]["on_own_pct"] == 50.0


def test_mirror_and_half_turn_are_told_apart(cmu):
    _, rest, groups = cmu
    truth = _frames(rest)
    mirrored = rc.limb_report(truth[:, groups.mirror], truth, groups)["swaps_pct"]
    assert mirrored["mirrored"] == 100.0 and mirrored["half_turn"] == 0.0
    assert mirrored["legs_swapped"] == 100.0 and mirrored["arms_swapped"] == 100.0
    turned = rc.limb_report(truth[:, groups.half_turn], truth, groups)["swaps_pct"]
    assert turned["half_turn"] == 100.0 and turned["mirrored"] == 0.0


def test_far_off_markers_land_nowhere_and_missing_ones_are_not_scored(cmu):
    _, rest, groups = cmu
    truth = _frames(rest)
    report = rc.limb_report(truth + np.array([0.0, 0.0, 0.1]), truth, groups)
    assert report["markers_on_own_pct"] == 0.0 and report["limbs"]["left_leg"]["markers_nowhere_pct"] == 100.0
    assert report["swaps_pct"]["legs_swapped"] == 0.0
    gappy = truth.copy()
    left_leg = groups.groups["left_leg"]
    gappy[:, left_leg] = np.nan
    predicted = truth.copy()
    predicted[:, left_leg] = 5.0  # wrong, but its points are not recorded: not scored
    report = rc.limb_report(predicted, gappy, groups)
    assert report["limbs"]["left_leg"]["frames"] == 0 and report["limbs"]["left_leg"]["on_own_pct"] is None
    assert report["markers_on_own_pct"] == 100.0
    landed = rc.landings(predicted, gappy)
    assert (landed[:, left_leg] == rc.UNSCORED).all()


def test_landing_radius_and_shape_errors(cmu):
    _, rest, groups = cmu
    truth = _frames(rest, count=2)
    near = truth + np.array([0.025, 0.0, 0.0])
    assert rc.limb_report(near, truth, groups, radius=0.03)["markers_on_own_pct"] > 90.0
    assert rc.limb_report(near, truth, groups, radius=0.02)["markers_on_own_pct"] == 0.0
    with pytest.raises(ValueError, match="must both be"):
        rc.landings(truth[:, :10], truth)
    with pytest.raises(ValueError, match="half_turn must be"):
        rc.limb_groups(groups.labels, np.arange(5))
    assert rc.limb_report(truth, truth, rc.limb_groups(groups.labels))["swaps_pct"]["half_turn"] is None


def test_real_take_labels_relabeled_read_as_the_relabeling(cmu, c3d_01_01):
    """01_01's own recorded markers: as predictions they are all right; with the legs' labels
    swapped, every frame is a leg swap."""
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts.matching import match_markers

    layout, _, groups = cmu
    take = read_take(c3d_01_01).subset(slice(0, 300))
    truth = match_markers(layout, take)
    right = rc.limb_report(truth, truth, groups)
    assert right["markers_on_own_pct"] == 100.0 and right["swaps_pct"]["legs_swapped"] == 0.0
    swapped = rc.limb_report(truth[:, _swap(groups, "left_leg", "right_leg")], truth, groups)
    assert swapped["swaps_pct"]["legs_swapped"] == 100.0
    assert swapped["limbs"]["left_leg"]["on_own_pct"] == 0.0


def test_real_take_report_of_the_shipped_model_on_01_01(c3d_01_01):
    """The runner end to end (real ONNX Runtime, real take): subject 1 is read right."""
    from training.evaluate import real_take_report

    from noisetail_addon.core.infer import default_model_path

    report = real_take_report(default_model_path(), c3d_01_01, frames="0:200")
    assert report["frames"] == 200 and report["layout"] == "cmu41"
    assert report["swaps_pct"]["legs_swapped"] == 0.0 and report["swaps_pct"]["mirrored"] == 0.0
    assert report["markers_on_own_pct"] > 90.0 and report["median_error_mm"] < 10.0


def _fraction(points, labels, marker, side, start, end):
    where = {label: i for i, label in enumerate(labels)}
    a = np.mean([points[:, where[side + n]] for n in start], axis=0)
    b = np.mean([points[:, where[side + n]] for n in end], axis=0)
    return np.einsum("fc,fc->f", points[:, where[side + marker]] - a, b - a) / np.einsum("fc,fc->f", b - a, b - a)


def test_asymmetry_heights_swapped_on_01_01(cmu, c3d_01_01):
    """Each asymmetry marker moves to its partner's fraction of the segment; nothing else moves."""
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts.matching import match_markers

    layout, _, _ = cmu
    truth = match_markers(layout, read_take(c3d_01_01).subset(slice(0, 300)))
    moved = rc.with_asymmetry_heights_swapped(truth, layout.marker_labels)
    labels = layout.marker_labels
    for marker, (start, end) in rc.ASYMMETRY_SEGMENTS.items():
        before = {side: _fraction(truth, labels, marker, side, start, end) for side in "LR"}
        after = {side: _fraction(moved, labels, marker, side, start, end) for side in "LR"}
        assert np.allclose(after["L"], before["R"]) and np.allclose(after["R"], before["L"]), marker
        assert abs(np.median(before["L"]) - np.median(before["R"])) > 0.1, marker  # subject 1's asymmetry is real
    asym = [labels.index(side + m) for m in rc.ASYMMETRY_SEGMENTS for side in "LR"]
    rest = [i for i in range(len(labels)) if i not in asym]
    assert np.array_equal(moved[:, rest], truth[:, rest], equal_nan=True)
    keep = [i for i, label in enumerate(labels) if label != "LTHI"]
    with pytest.raises(ValueError, match="has no LTHI"):
        rc.with_asymmetry_heights_swapped(truth[:, keep], [labels[i] for i in keep])


# Issue 23's aim for the network alone on a subject of the CMU set: legs and arms swapped in
# fewer than 1 % of frames, and at least 95 % of the markers on their own point.
SWAP_AIM_PCT = 1.0
ON_OWN_AIM_PCT = 95.0
# The shipped model's checkpoint (the wide-placement fine-tune, issue 23): the ONNX file in
# assets/models is its export.
SHIPPED_CHECKPOINT = "training/checkpoints/cpu_points_wide_last.pt"


def test_shipped_model_on_01_01_with_its_asymmetry_heights_swapped(c3d_01_01):
    """Issue 23: subject 1 wearing the thigh, shin and forearm markers at the other side's heights
    (as CMU subject 2 does) keeps its legs' and arms' labels, the network alone (the model shipped
    before the wide-placement fine-tune swapped the legs in 81.4 % of these frames; this one
    measures 0.1 % / 0.0 %, 96.4 % of markers on their point)."""
    from noisetail_addon.core.infer import default_model_path
    from training.evaluate import real_take_report

    report = real_take_report(default_model_path(), c3d_01_01, swap_heights=True)
    assert report["asymmetry_heights_swapped"] and report["frames"] > 2000
    assert report["swaps_pct"]["legs_swapped"] < SWAP_AIM_PCT
    assert report["swaps_pct"]["arms_swapped"] < SWAP_AIM_PCT
    assert report["markers_on_own_pct"] >= ON_OWN_AIM_PCT


def test_shipped_model_is_the_export_of_its_committed_checkpoint(c3d_01_01, tmp_path):
    """The checkpoint committed beside the shipped model (for resuming and warm starts) exports to
    the same network: one take's clouds give the same landmarks through both files."""
    pytest.importorskip("torch", reason="the training extra is not installed (torch)")
    from pathlib import Path

    from noisetail_addon.core.infer import LandmarkModel, default_model_path
    from noisetail_addon.core.io import read_take
    from training.export import export_model, load_checkpoint_model, training_summary

    checkpoint = Path(__file__).resolve().parents[1] / SHIPPED_CHECKPOINT
    net, ckpt = load_checkpoint_model(checkpoint)
    exported = export_model(net, tmp_path / "again.onnx", training=training_summary(ckpt))
    clouds = np.asarray(read_take(c3d_01_01).points[:64:8], dtype=np.float64)
    ours = LandmarkModel(exported, threads=1).predict(clouds)
    shipped = LandmarkModel(default_model_path(), threads=1).predict(clouds)
    # the same weights through the same exporter: equal up to float32 rounding of the landmarks
    np.testing.assert_allclose(ours.positions, shipped.positions, atol=1e-5, equal_nan=True)
