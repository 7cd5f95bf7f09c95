"""The blind solve on subjects the shipped layout and network were not made on: the subject
calibration engages on a new subject (and says why when it cannot), and the seeds recover a
network that labels part of the body the wrong way (a half turn of the lower body, swapped legs:
what the shipped network does on CMU 02_05)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.evaluate_real import labeling_metrics, unlabeled_take
from noisetail_addon.core.io import read_take
from noisetail_addon.core.io.take import MarkerTake
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker, load_layout
from noisetail_addon.core.layouts.matching import match_markers
from noisetail_addon.core.pipeline import SolveOptions, format_report, open_landmark_model, solve_take
from noisetail_addon.core.track.seed import RELABELINGS, relabelings

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_C3D = ROOT / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"
SUBJECT_2 = ROOT.parent / "shared" / "data" / "c3d-subjects" / "cmu_02_05.c3d"


@pytest.fixture(scope="module")
def example():
    take = read_take(EXAMPLE_C3D).subset(slice(300, 540))  # 2 s past the opening T-pose
    body = load_body(None)
    layout = load_layout("cmu41", body)
    return take, body, layout, match_markers(layout, take)


@pytest.fixture(scope="module")
def model():
    return open_landmark_model()


def _raw(take, truth, seed=0):
    return unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(seed))


class _RelabeledNetwork:
    """The shipped model with its landmarks relabeled: a network that labels part of the body
    the wrong way (its points right, their labels those of other markers)."""

    def __init__(self, model, order):
        self.model, self.order = model, order

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict(self, clouds, mask=None):
        est = self.model.predict(clouds, mask)
        o = self.order
        return replace(est, positions=est.positions[:, o], sigma=est.sigma[:, o], confidence=est.confidence[:, o],
                       assignment=None if est.assignment is None else est.assignment[:, o])


def test_relabelings_move_only_their_part_of_the_body(example):
    _, body, layout, _ = example
    maps = relabelings(body, layout, LayoutLandmarks(body, layout)(np.zeros(body.num_betas)).reshape(-1, 3))
    assert set(maps) == set(RELABELINGS)
    names = layout.landmark_labels
    pairs = lambda key: {names[i]: names[j] for i, j in enumerate(maps[key]) if i != j}  # noqa: E731
    legs = pairs("legs_swapped")
    assert legs["LKNE"] == "RKNE" and legs["RTOE"] == "LTOE" and legs["left_knee"] == "right_knee"
    assert not {"LFWT", "CLAV", "LELB", "pelvis"} & set(legs)
    lower = pairs("lower_half_turn")
    assert lower["LTHI"] == "RTHI" and lower["LFWT"] == "RBWT" and lower["RBWT"] == "LFWT"
    assert lower["LTOE"] == "RHEE" and lower["left_knee"] == "right_knee"
    assert not {"CLAV", "LSHO", "LFHD", "left_elbow"} & set(lower)
    upper = pairs("upper_half_turn")
    assert upper["LFHD"] == "RBHD" and upper["STRN"] == "T10" and not {"LKNE", "LFWT", "pelvis"} & set(upper)
    arms = pairs("arms_swapped")
    assert arms["LELB"] == "RELB" and arms["left_wrist"] == "right_wrist" and not {"LKNE", "CLAV"} & set(arms)
    for key in ("legs_swapped", "feet_swapped", "arms_swapped"):  # a mirror swaps pairs: it undoes itself
        np.testing.assert_array_equal(maps[key][maps[key]], np.arange(len(names)))


@pytest.mark.parametrize("mistake", ["lower_half_turn", "legs_swapped"])
def test_the_seeds_recover_a_network_that_labels_the_legs_the_wrong_way(example, model, mistake):
    take, body, layout, truth = example
    maps = relabelings(body, layout, LayoutLandmarks(body, layout)(np.zeros(body.num_betas)).reshape(-1, 3))
    raw, point_truth = _raw(take, truth)
    result = solve_take(raw, _RelabeledNetwork(model, maps[mistake]), body, layout,
                        options=SolveOptions(calibrate=False))
    scores = labeling_metrics(result.point_labels, point_truth)
    assert scores["f1"] > 0.97, scores


def _moved_layout(body, layout, rng, low=0.02, high=0.04) -> Layout:
    """Every marker worn 2-4 cm from its layout site: at a skin vertex of the same body part that
    far away in the rest pose (a subject placed by another technician)."""
    rest = body.forward(np.zeros(body.num_betas), vertex_ids="all").vertices[0]
    part = np.argmax(np.asarray(body.weights), axis=1)
    markers = []
    for m in layout.markers:
        distance = np.linalg.norm(rest - rest[m.vertex], axis=1)
        ring = np.flatnonzero((distance > low) & (distance < high) & (part == part[m.vertex]))
        vertex = int(rng.choice(ring)) if len(ring) else m.vertex
        markers.append(LayoutMarker(m.label, vertex, m.distance_from_skin, m.offset))
    return Layout(layout.name + "_moved", layout.body, markers, list(layout.joints), layout.description,
                  layout.source_path, dict(layout.extra))


def test_the_calibration_engages_on_a_subject_who_wears_the_markers_elsewhere(example, model):
    """A synthetic subject: the example's motion (its labeled fit) wearing every marker 2-4 cm
    from the shipped site. The blind solve calibrates on the frames it labeled confidently, says
    which, and its calibrated placement is as near the subject's as a calibration on the take's
    own labels gets (2 s of motion pins a placement only so far: measured, the labeled
    calibration 39 -> 30 mm median, the blind one 30 mm), and nearer than the shipped one."""
    from noisetail_addon.core.layouts.calibrate import CalibrationOptions, calibrate_layout
    from noisetail_addon.core.solve.calibration import CALIBRATION_MAX_MOVE_M

    take, body, layout, _ = example
    labeled = solve_take(take, None, body, layout, options=SolveOptions())
    moved = _moved_layout(body, layout, np.random.default_rng(1))
    markers = LayoutLandmarks(body, moved.with_joints([]))(labeled.betas, labeled.poses, labeled.trans)
    subject = MarkerTake(points=markers, fps=take.fps, valid=np.ones(take.num_frames, bool),
                         labels=moved.marker_labels, source_path="moved-subject", first_frame=0)
    raw, point_truth = _raw(subject, markers)
    options = SolveOptions()
    result = solve_take(raw, model, body, layout, options=options)
    calibration = result.report["calibration"]
    assert "skipped" not in calibration, calibration
    assert result.report["mode"] == "tracked+calibrated"
    assert calibration["frames"] >= 20 and calibration["frame_ranges_used"]
    assert "subject calibration:" in format_report(result.report) and "frames" in format_report(result.report)
    reference = calibrate_layout(body, layout, subject, CalibrationOptions(
        rounds=options.calibration_rounds, frame_step=1, max_frames=options.calibration_frames,
        min_matched_fraction=0.25, max_move=CALIBRATION_MAX_MOVE_M))
    rest = lambda lay: LayoutLandmarks(body, lay.with_joints([]))(labeled.betas)[0]  # noqa: E731
    error = lambda lay: np.median(np.linalg.norm(rest(lay) - rest(moved), axis=1))  # noqa: E731
    shipped, own_labels, blind = error(layout), error(reference.layout), error(result.calibrated_layout)
    assert own_labels < shipped, (shipped, own_labels)
    assert blind < min(shipped, 1.25 * own_labels), (shipped, own_labels, blind)
    # Moved 2-4 cm, 5 of the 41 markers are worn nearer another marker's shipped site than their
    # own (heels by the ankles, wrist bars by the fingers): a labeling from the shipped layout
    # cannot be sure of those (measured F1 0.897); the rest it must label.
    worn, shipped_sites = rest(moved), rest(layout)
    nearest_own = np.argmin(np.linalg.norm(worn[:, None] - shipped_sites[None], axis=-1), axis=1) == np.arange(len(worn))
    assert labeling_metrics(result.point_labels, point_truth)["f1"] > 0.98 * nearest_own.mean(), nearest_own.mean()


def test_a_skipped_calibration_is_named_in_the_report(example, model):
    take, body, layout, truth = example
    raw, _ = _raw(take.subset(slice(0, 120)), truth[:120])
    result = solve_take(raw, model, body, layout, options=SolveOptions(calibration_window_s=0.1))
    assert result.report["mode"] == "tracked"
    reason = result.report["calibration"]["skipped"]
    assert "frames labeled confidently" in reason and "needed" in reason
    assert "subject calibration SKIPPED: " + reason in format_report(result.report)


@pytest.mark.skipif(not SUBJECT_2.exists(), reason=f"shared data not present: {SUBJECT_2}")
def test_the_blind_solve_of_cmu_subject_2_calibrates_and_labels_the_legs(model):
    """CMU 02_05 (subject 2): the shipped network sees the lower body from behind (its LKNE on
    the recording's RKNE in 98 % of frames). Before the relabeling seeds and the labeling-gated
    calibration the blind solve labeled 63 % of the points right and never calibrated."""
    from noisetail_addon.core.evaluate_real import evaluate_real

    report = evaluate_real(SUBJECT_2, model, frames="0:600", options=SolveOptions())
    calibration = report["solve"]["calibration"]
    assert "skipped" not in calibration and calibration["frames"] >= 20, calibration
    assert report["solve"]["mode"] == "tracked+calibrated"
    # 0.875 measured (first 600 frames; the whole take 0.924): the feet are the misses, a foot's
    # markers shifted one along it (heel on the ankle's point), which no limb-pair relabeling undoes.
    assert report["labeling"]["f1"] > 0.85, report["labeling"]
    per_marker = report["all_recorded"]["per_marker"]
    for marker in ("LTHI", "LKNE", "LSHN", "RTHI", "RKNE", "RSHN"):  # the legs the network swaps
        assert per_marker[marker]["rmse_mm"] < 50, (marker, per_marker[marker])


def _worn_like_hdm05(body, layout) -> Layout:
    """The layout as HDM05 wears the CMU set's back markers: RBAC on the left of the back (the
    mirror image of its site), T10 higher up the spine, at RBAC's height."""
    rest = body.forward(np.zeros(body.num_betas), vertex_ids="all").vertices[0]
    labels = layout.marker_labels
    t10, rbac = layout.markers[labels.index("T10")], layout.markers[labels.index("RBAC")]
    mirrored = rest[rbac.vertex] * np.array([-1.0, 1.0, 1.0])
    left_back = int(np.argmin(np.linalg.norm(rest - mirrored, axis=1)))
    high = rest[t10.vertex] + np.array([0.0, rest[rbac.vertex][1] - rest[t10.vertex][1], 0.0])
    back = np.flatnonzero(rest[:, 2] < rest[t10.vertex][2] + 0.03)  # the back's skin, not the chest's
    high_t10 = int(back[np.argmin(np.linalg.norm(rest[back] - high, axis=1))])
    markers = [LayoutMarker(m.label, left_back if m.label == "RBAC" else high_t10 if m.label == "T10" else m.vertex,
                            m.distance_from_skin, m.offset) for m in layout.markers]
    return Layout(layout.name + "_hdm05_back", layout.body, markers, list(layout.joints), layout.description,
                  layout.source_path, dict(layout.extra))


def test_midline_markers_undo_a_lab_s_back_marker_swap(example):
    """HDM05 (another lab) wears RBAC on the left of the back and T10 high: the first labeling
    reads the two the wrong way round in every frame, and both placements explain the points.
    The layout's midline list tells them apart: the swap is found from the labeled points; the
    right labeling, and the shipped layout's own subject, are left alone."""
    from types import SimpleNamespace

    from noisetail_addon.core.rotations import axis_angle_to_matrix
    from noisetail_addon.core.solve.calibration import midline_relabeling

    take, body, layout, truth = example
    assert set(layout.extra["midline"]) == {"C7", "T10", "CLAV", "STRN"}
    labeled = solve_take(take, None, body, layout, options=SolveOptions())
    poses = np.asarray(labeled.poses).reshape(take.num_frames, body.num_joints, 3)
    tracked = SimpleNamespace(betas=np.asarray(labeled.betas, dtype=np.float64), rot=axis_angle_to_matrix(poses),
                              trans=np.asarray(labeled.trans, dtype=np.float64))
    confident = np.ones(take.num_frames, dtype=bool)
    worn = _worn_like_hdm05(body, layout)
    points = LayoutLandmarks(body, worn.with_joints([]))(tracked.betas, poses, tracked.trans)
    t10, rbac = layout.marker_labels.index("T10"), layout.marker_labels.index("RBAC")
    swapped = points.copy()
    swapped[:, [t10, rbac]] = swapped[:, [rbac, t10]]
    assert midline_relabeling(body, layout, tracked, swapped, confident) == [(t10, rbac)]
    assert midline_relabeling(body, layout, tracked, points, confident) == []
    assert midline_relabeling(body, layout, tracked, truth, confident) == []  # CMU subject 1 as recorded


def test_left_and_right_partners_read_the_wrong_way_round_are_swapped_back(example):
    """The suite's NexGen test1 (Plug-in Gait): LTOE and RTOE read the wrong way round in every
    frame, the fitted feet turned in to reach them. Read through the pelvis, each toe's points lie
    on the other's side: the pair is named back; the right labeling is left alone."""
    from types import SimpleNamespace

    from noisetail_addon.core.rotations import axis_angle_to_matrix
    from noisetail_addon.core.solve.calibration import side_relabeling

    take, body, layout, truth = example
    labeled = solve_take(take, None, body, layout, options=SolveOptions())
    poses = np.asarray(labeled.poses).reshape(take.num_frames, body.num_joints, 3)
    tracked = SimpleNamespace(betas=np.asarray(labeled.betas, dtype=np.float64), rot=axis_angle_to_matrix(poses),
                              trans=np.asarray(labeled.trans, dtype=np.float64))
    confident = np.ones(take.num_frames, dtype=bool)
    ltoe, rtoe = layout.marker_labels.index("LTOE"), layout.marker_labels.index("RTOE")
    swapped = truth.copy()
    swapped[:, [ltoe, rtoe]] = swapped[:, [rtoe, ltoe]]
    assert side_relabeling(body, layout, layout, tracked, swapped, confident) == [(ltoe, rtoe)]
    assert side_relabeling(body, layout, layout, tracked, truth, confident) == []


def test_a_wrist_bar_read_the_wrong_way_round_is_named_back_by_its_handedness(example):
    """Vicon's zerowire (Plug-in Gait): the left wrist bar's two ends, 44 mm apart, read the wrong
    way round in every frame. Against the forearm's axis and the back of the hand (FIN), the
    swapped labels put the hand on the palm's side: the pair is named back; the right labeling is
    left alone, and so is a swap the hand cannot tell (FIN moved into the bar's plane)."""
    from noisetail_addon.core.solve.calibration import handedness_relabeling

    take, body, layout, truth = example
    betas = np.zeros(body.num_betas)
    confident = np.ones(take.num_frames, dtype=bool)
    index = layout.marker_labels.index
    lwra, lwrb, lelb, lfin = index("LWRA"), index("LWRB"), index("LELB"), index("LFIN")
    swapped = truth.copy()
    swapped[:, [lwra, lwrb]] = swapped[:, [lwrb, lwra]]
    assert handedness_relabeling(body, layout, layout, betas, swapped, confident) == [(lwra, lwrb)]
    assert handedness_relabeling(body, layout, layout, betas, truth, confident) == []
    # FIN in the plane of the forearm and the bar: nothing tells the two ends apart
    centre = 0.5 * (swapped[:, lwra] + swapped[:, lwrb])
    normal = np.cross(centre - swapped[:, lelb], swapped[:, lwra] - swapped[:, lwrb])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = np.einsum("fi,fi->f", normal, swapped[:, lfin] - centre)
    swapped[:, lfin] -= offset[:, None] * normal
    assert handedness_relabeling(body, layout, layout, betas, swapped, confident) == []
