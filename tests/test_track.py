"""The tracking solve: association, offline tracking with the shipped model, the causal form,
subject calibration's label-swap check and marker discovery, labeling scores, labeled export."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.evaluate_real import GHOST, PADDING, labeling_metrics, unlabeled_take
from noisetail_addon.core.io import read_take
from noisetail_addon.core.io.take import MarkerTake
from noisetail_addon.core.layouts import LayoutLandmarks, LayoutMarker, load_layout
from noisetail_addon.core.layouts.matching import match_markers
from noisetail_addon.core.pipeline import (
    SolveError, SolveOptions, add_solve_parser, live_tracker, open_landmark_model, relabel_swapped_placements,
    solve_take,
)
from noisetail_addon.core.track import TRACK_STATES, associate, point_labels
from noisetail_addon.core.track.discover import discover_markers
from noisetail_addon.core.track.seed import half_turn_partners

EXAMPLE_C3D = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"


# ------------------------------------------------------------------------------------ association
def test_association_is_optimal_gated_and_one_to_one():
    predicted = np.array([[0.0, 0, 0], [0.04, 0, 0], [1.0, 1, 1], [np.nan, np.nan, np.nan]])
    # Nearest-first would give point 0 to marker 1 (0.02 away) and leave marker 0 nothing in its
    # gate; the optimal assignment pairs marker 0 with point 0 and marker 1 with point 1.
    points = np.array([[0.02, 0, 0], [0.065, 0, 0], [np.nan, np.nan, np.nan], [5.0, 5, 5]])
    a = associate(predicted, points, gate=0.05)
    assert a.point_of_marker.tolist() == [0, 1, -1, -1]  # marker 2: nothing in its gate; 3: no prediction
    np.testing.assert_allclose(a.distance[:2], [0.02, 0.025])
    assert np.isnan(a.distance[2:]).all() and a.count == 2
    # A point outside every gate stays unassigned, one inside is taken.
    assert associate(predicted[:1], np.array([[0.051, 0, 0]]), gate=0.05).count == 0
    assert associate(predicted[:1], np.array([[0.049, 0, 0]]), gate=0.05).count == 1
    # Per-marker gates.
    a = associate(predicted[:2], np.array([[0.0, 0.03, 0], [0.04, 0.03, 0]]), gate=np.array([0.02, 0.04]))
    assert a.point_of_marker.tolist() == [-1, 1]


def test_association_confidence_reflects_ambiguity():
    predicted = np.zeros((1, 3))
    lone = associate(predicted, np.array([[0.002, 0, 0]]), gate=0.06)
    tie = associate(predicted, np.array([[0.01, 0, 0], [-0.01, 0, 0]]), gate=0.06)
    far = associate(predicted, np.array([[0.055, 0, 0]]), gate=0.06)
    assert lone.confidence[0] > 0.95
    assert 0.4 < tie.confidence[0] < 0.55
    assert far.confidence[0] < lone.confidence[0]


def test_point_labels_inverts_the_assignment():
    pom = np.array([[2, -1, 0], [-1, -1, -1]])
    labels = point_labels(pom, 4)
    assert labels.tolist() == [[2, -1, 0, -1], [-1, -1, -1, -1]]


def test_labeling_metrics_count_ghosts_as_negatives():
    truth = np.array([[0, 1, GHOST, PADDING]])
    perfect = labeling_metrics(np.array([[0, 1, -1, -1]]), truth)
    assert perfect["accuracy"] == 1.0 and perfect["f1"] == 1.0 and perfect["points"] == 3
    ghost_taken = labeling_metrics(np.array([[0, -1, 1, -1]]), truth)  # marker 1 given to the ghost
    assert ghost_taken["precision"] == 0.5 and ghost_taken["recall"] == 0.5 and ghost_taken["ghosts_assigned"] == 1
    assert ghost_taken["accuracy"] == pytest.approx(1 / 3)


# ------------------------------------------------------------------------------------ offline tracking
@pytest.fixture(scope="module")
def example():
    take = read_take(EXAMPLE_C3D).subset(slice(300, 540))  # 2 s of the shipped example, past the T-pose
    body = load_body(None)
    layout = load_layout("cmu41", body)
    truth = match_markers(layout, take)
    return take, body, layout, truth


def _raw(take, truth, ghosts_per_frame: int = 0, seed: int = 0):
    rng = np.random.default_rng(seed)
    ghosts = []
    for f in range(take.num_frames):
        centre = np.nanmedian(truth[f], axis=0)
        ghosts.append(centre + rng.normal(0, 0.3, (ghosts_per_frame, 3)))
    return unlabeled_take(take, truth, ghosts, rng)


@pytest.fixture(scope="module")
def model():
    return open_landmark_model()


def test_tracking_labels_raw_points_and_leaves_ghosts(example, model):
    take, body, layout, truth = example
    raw, point_truth = _raw(take, truth, ghosts_per_frame=3)
    result = solve_take(raw, model, body, layout, options=SolveOptions(calibrate=False))
    assert result.report["mode"] == "tracked"
    scores = labeling_metrics(result.point_labels, point_truth)
    assert scores["f1"] > 0.98 and scores["accuracy"] > 0.98, scores
    assert scores["ghosts_assigned"] < 0.02 * scores["ghosts"]
    assert set(np.unique(result.frame_track)) <= set(TRACK_STATES)
    # The network ran on the seeds (and re-acquired frames) only, not on every frame.
    assert result.report["tracking"]["network_frames"] < take.num_frames / 4
    # Labeled trajectories: observed where assigned, the solved body where not (flagged).
    assigned = result.label_confidence == result.label_confidence  # not NaN
    np.testing.assert_array_equal(assigned, ~result.marker_filled)
    pom = np.full(result.marker_filled.shape, -1)
    rows, cols = np.nonzero(result.point_labels >= 0)
    pom[rows, result.point_labels[rows, cols]] = cols
    observed = np.take_along_axis(raw.points, np.clip(pom, 0, None)[..., None], axis=1)
    np.testing.assert_array_equal(result.marker_points[~result.marker_filled], observed[~result.marker_filled])
    # The fitted body is close to the recorded markers.
    err = np.linalg.norm(result.fitted_landmarks[:, :layout.num_markers] - truth, axis=-1)
    assert np.nanmedian(err) < 0.02


def test_half_turn_partners_pair_front_with_back_and_left_with_right(example):
    _, body, layout, _ = example
    fl = LayoutLandmarks(body, layout)
    partner = half_turn_partners(fl(np.zeros(body.num_betas)).reshape(-1, 3), fl.num_markers)
    names = layout.landmark_labels
    turned = {names[i]: names[j] for i, j in enumerate(partner)}
    for a, b in (("LFHD", "RBHD"), ("RFHD", "LBHD"), ("CLAV", "C7"), ("STRN", "T10"), ("LSHO", "RSHO"),
                 ("LKNE", "RKNE"), ("left_knee", "right_knee"), ("left_shoulder", "right_shoulder")):
        assert turned[a] == b and turned[b] == a
    assert turned["pelvis"] == "pelvis" and turned["head"] == "head"
    assert (partner[:fl.num_markers] < fl.num_markers).all() and (partner[fl.num_markers:] >= fl.num_markers).all()


class _BackwardsNetwork:
    """The shipped model with its landmarks relabeled by the half turn: a network that faces
    every body the wrong way (points right, labels turned), as the shipped one does NexGen test1."""

    def __init__(self, model, partner):
        self.model, self.partner = model, partner

    def __getattr__(self, name):
        return getattr(self.model, name)

    def predict(self, clouds, mask=None):
        est = self.model.predict(clouds, mask)
        p = self.partner
        return replace(est, positions=est.positions[:, p], sigma=est.sigma[:, p], confidence=est.confidence[:, p],
                       assignment=None if est.assignment is None else est.assignment[:, p])


def test_tracking_recovers_from_a_network_that_faces_the_body_backwards(example, model):
    take, body, layout, truth = example
    fl = LayoutLandmarks(body, layout)
    backwards = _BackwardsNetwork(model, half_turn_partners(fl(np.zeros(body.num_betas)).reshape(-1, 3),
                                                            fl.num_markers))
    raw, point_truth = _raw(take, truth)
    result = solve_take(raw, backwards, body, layout, options=SolveOptions(calibrate=False))
    scores = labeling_metrics(result.point_labels, point_truth)
    assert scores["f1"] > 0.95, scores
    err = np.linalg.norm(result.fitted_landmarks[:, :layout.num_markers] - truth, axis=-1)
    assert np.nanmedian(err) < 0.03


def test_tracking_with_calibration_writes_a_reusable_layout(example, model, tmp_path):
    take, body, layout, truth = example
    raw, point_truth = _raw(take, truth)
    options = SolveOptions(calibration_frames=40, calibration_rounds=1, calibration_passes=1)
    result = solve_take(raw, model, body, layout, options=options)
    assert result.report["mode"] == "tracked+calibrated"
    cal = result.report["calibration"]
    assert cal["rmse_after_mm"] < 15 and cal["frames"] == 40  # the placement explains the labeled points
    assert result.calibrated_layout is not None and result.layout_name == layout.name
    path = tmp_path / "subject.json"
    result.calibrated_layout.save(path)
    again = load_layout(path, body)  # the next take of the subject passes it with --layout
    assert again.marker_labels == layout.marker_labels
    assert labeling_metrics(result.point_labels, point_truth)["f1"] > 0.98


def test_causal_tracker_follows_the_take_frame_by_frame(example, model):
    take, body, layout, truth = example
    raw, point_truth = _raw(take, truth, ghosts_per_frame=2, seed=1)
    tracker = live_tracker(model, body, layout)
    correct = total = 0
    states = []
    for f in range(120):
        frame = tracker.step(raw.points[f])
        states.append(frame.state)
        labels = point_labels(frame.point_of_marker, raw.points.shape[1])
        real = point_truth[f] != PADDING
        correct += int((labels[real] == point_truth[f][real]).sum())
        total += int(real.sum())
        assert frame.rot.shape == (body.num_joints, 3, 3) and frame.body_markers.shape == (layout.num_markers, 3)
    assert states[0] == "seed" and states.count("forward") > 100
    assert correct / total > 0.97


def test_tracking_refuses_bad_input_with_a_named_error(example, model):
    take, body, layout, _ = example
    empty = MarkerTake(points=np.full((5, 10, 3), np.nan), fps=120.0, source_path="nan_take.c3d")
    with pytest.raises(SolveError, match=r"nan_take.c3d: no frame could be solved \(too_few_landmarks: 5 of 5"):
        solve_take(empty, model, body, layout, options=SolveOptions(calibrate=False))
    with pytest.raises(SolveError, match="no frames"):
        solve_take(take, model, body, layout, frames="10:10")


# ------------------------------------------------------------------------------------ subject calibration
def test_relabel_swapped_placements_undoes_a_learned_swap():
    body = load_body(None)
    layout = load_layout("cmu41", body)
    labels = layout.marker_labels
    a, b = labels.index("LWRA"), labels.index("LWRB")
    markers = list(layout.markers)
    markers[a], markers[b] = (LayoutMarker("LWRA", layout.markers[b].vertex, layout.markers[b].distance_from_skin,
                                           layout.markers[b].offset),
                              LayoutMarker("LWRB", layout.markers[a].vertex, layout.markers[a].distance_from_skin,
                                           layout.markers[a].offset))
    swapped = type(layout)(layout.name, layout.body, markers, list(layout.joints))
    fixed, cycles = relabel_swapped_placements(body, layout, swapped, np.zeros(body.num_betas))
    assert sorted(map(sorted, cycles)) == [["LWRA", "LWRB"]]
    assert fixed.markers[a].vertex == layout.markers[a].vertex and fixed.markers[b].vertex == layout.markers[b].vertex
    same, none = relabel_swapped_placements(body, layout, layout, np.zeros(body.num_betas))
    assert none == [] and same is layout


def test_discovery_finds_a_marker_worn_far_from_its_site(example):
    take, body, layout, truth = example
    # The subject wears LTHI 12 cm lower than the layout's site: no gate reaches it, its point is
    # left over in every frame, and discovery must find it where it moves with the thigh.
    labels = layout.marker_labels
    m = labels.index("LTHI")
    rest = body.shaped_vertices(np.zeros(body.num_betas))[0]
    site = rest[layout.markers[m].vertex]
    lower = int(np.argmin(np.linalg.norm(rest - (site - np.array([0.0, 0.12, 0.0])), axis=-1)))
    worn = list(layout.markers)
    worn[m] = LayoutMarker("LTHI", lower, layout.markers[m].distance_from_skin)
    subject = type(layout)(layout.name, layout.body, worn, [])
    frames = 60
    rng = np.random.default_rng(0)
    pose = np.zeros((frames, body.num_joints, 3))
    pose[:, 1, 0] = np.linspace(-0.6, 0.3, frames)  # the left hip flexes: the thigh moves
    pose[:, 2, 0] = np.linspace(0.2, -0.4, frames)
    trans = np.zeros((frames, 3))
    from noisetail_addon.core.rotations import axis_angle_to_matrix
    rot = axis_angle_to_matrix(pose)
    points = LayoutLandmarks(body, subject)(np.zeros(body.num_betas), rot, trans)
    ghosts = rng.uniform(-1, 1, (frames, 4, 3)) + np.array([0, 1.0, 0])
    cloud = np.concatenate([points, ghosts], axis=1)
    point_of_marker = np.tile(np.arange(layout.num_markers), (frames, 1))
    point_of_marker[:, m] = -1
    found_layout, found = discover_markers(body, layout.with_joints([]), np.zeros(body.num_betas), rot, trans, cloud,
                                           point_of_marker)
    assert found == ["LTHI"]
    placed = LayoutLandmarks(body, found_layout)(np.zeros(body.num_betas), rot, trans)[:, m]
    assert np.linalg.norm(placed - points[:, m], axis=-1).max() < 0.02


# ------------------------------------------------------------------------------------ outputs
def test_cli_writes_the_labeled_take_and_the_subject_layout(tmp_path):
    parser = argparse.ArgumentParser()
    add_solve_parser(parser.add_subparsers(dest="command"))
    out, labeled, report = tmp_path / "s.npz", tmp_path / "labeled.c3d", tmp_path / "r.json"
    args = parser.parse_args(["solve", str(EXAMPLE_C3D), "--frames", "300:420", "-o", str(out), "--json",
                              str(report), "--labeled-out", str(labeled), "--quiet"])
    assert args.run(args) == 0
    data = json.loads(report.read_text())
    assert data["mode"] == "tracked+calibrated" and data["frames_solved"] == 120
    back = read_take(labeled)
    layout = load_layout("cmu41")
    assert back.labels == layout.marker_labels and back.num_frames == 120
    original = match_markers(layout, read_take(EXAMPLE_C3D).subset(slice(300, 420)))
    seen = np.isfinite(original).all(-1)
    err = np.linalg.norm(back.points - original, axis=-1)[seen]
    assert np.median(err) < 1e-3  # observed points written back under their solved labels
    assert (tmp_path / "s_layout.json").exists()


def test_row_nanmedian_matches_numpy():
    import warnings

    from noisetail_addon.core.fit.rowstats import row_nanmedian

    rng = np.random.default_rng(0)
    for _ in range(100):
        x = rng.normal(size=(4, int(rng.integers(1, 70))))
        x[rng.random(x.shape) < 0.3] = np.nan
        x[0] = np.nan  # a row with nothing finite
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected = np.nanmedian(x, axis=1)
        np.testing.assert_allclose(row_nanmedian(x), expected, equal_nan=True)


def test_a_calibration_window_too_short_to_calibrate_still_labels_the_whole_take(example, model):
    """The opening stretch (0.1 s: too few frames to calibrate) fails to calibrate: the whole take
    is then labeled once with the layout as given."""
    take, body, layout, truth = example
    raw, point_truth = _raw(take.subset(slice(0, 120)), truth[:120])
    result = solve_take(raw, model, body, layout, options=SolveOptions(calibration_window_s=0.1))
    assert result.report["mode"] == "tracked" and result.solved.all()
    assert result.report["tracking"]["frames_holding"] == 120
    assert labeling_metrics(result.point_labels, point_truth)["f1"] > 0.98


def test_a_gap_between_seeds_is_decided_over_its_length(example):
    """Forward and backward passes over a gap are kept apart and the gap takes one switch between
    them, where the two explain the most points in all: the forward pass right up to frame 7 and
    the backward from frame 3 give a right labeling throughout; a frame where a pass that is wrong
    everywhere else scores a little higher than the right one does not hand it the frame."""
    from noisetail_addon.core.pipeline import make_fitter
    from noisetail_addon.core.track import Tracker
    from noisetail_addon.core.track.frames import Frames
    from noisetail_addon.core.track.tracker import _decide_gap

    _, body, layout, _ = example
    tracker = Tracker(make_fitter(body, layout, SolveOptions()))
    n, markers = 10, tracker.num_markers
    passes = Frames(2 * n, markers, tracker.num_landmarks, body.num_joints)
    passes.assign[:] = np.arange(markers)
    passes.done[:] = True
    explained = np.zeros((2 * n, markers))
    explained[:, :5] = 1.0  # a wrong labeling: 5 markers the body does not explain
    explained[:7, :5] = 0.0  # forward right on frames 0-6
    explained[n + 3:, :5] = 0.0  # backward right on frames 3-9
    passes.marker_residual[:] = explained
    span = np.arange(n)
    rows = _decide_gap(tracker, passes, span, True, True, n)
    assert len(rows) == n and (tracker.score(passes, rows) == markers).all(), rows
    assert (np.diff((rows >= n).astype(int)) >= 0).all()  # forward, then backward: one switch

    passes.marker_residual[:] = 0.0
    passes.marker_residual[n:, :5] = 1.0  # backward wrong everywhere ...
    passes.marker_residual[n + 4] = 0.0  # ... but at frame 4, where it explains all
    passes.marker_residual[4, :1] = 1.0  # and forward one marker fewer
    rows = _decide_gap(tracker, passes, span, True, True, n)
    assert (rows == span).all(), rows  # the right pass keeps the whole gap
    assert (_decide_gap(tracker, passes, span, False, True, n) == span + n).all()  # the take's start: backward only
    assert (_decide_gap(tracker, passes, span, True, False, n) == span).all()


def test_a_lower_leg_lost_while_the_frame_holds_is_found_among_the_points_left_over():
    """A track that holds on the rest of the body can go on with a lower leg unassigned, the fitted
    leg where the prior puts it and every later gate around it (HDM05 with the paper's corruption:
    40 % of frames). The leg's points are still in the cloud: the search moves the leg's markers
    onto them, the body follows and explains them; with the leg's points gone (only a ghost far
    off) the frame keeps what it had."""
    from noisetail_addon.core.solve.inputs import make_fitter
    from noisetail_addon.core.track import Tracker
    from noisetail_addon.core.track.frames import Frames
    from noisetail_addon.core.track.limb_search import limb_groups, recover_lost_limbs

    body = load_body()
    layout = load_layout("cmu41", body)
    take = read_take(EXAMPLE_C3D)
    truth = match_markers(layout, take)
    frame = 600
    cloud = truth[frame][None].copy()  # point k is marker k
    tracker = Tracker(make_fitter(body, layout, SolveOptions()))
    leg = limb_groups(body, layout)["right_lower_leg"]
    assert {layout.marker_labels[m] for m in leg} >= {"RSHN", "RANK", "RHEE", "RTOE", "RMT5"}
    leg = np.concatenate([leg, [layout.marker_labels.index("RKNE")]])  # a thigh marker, lost with the leg
    seen = np.flatnonzero(np.isfinite(cloud[0]).all(-1))
    betas = np.zeros(body.num_betas)

    def tracked_without_the_leg(points):
        out = Frames(1, tracker.num_markers, tracker.num_landmarks, body.num_joints, "forward")
        out.assign[0, seen] = seen
        out.assign[0, leg] = -1
        tracker.fit_assigned(points, out, np.arange(1), betas, None, tracker.seed_fit)
        # the leg left where a wrong stretch put it: knee bent a quarter turn up and back
        from noisetail_addon.core.rotations import axis_angle_to_matrix
        rot = out.rot.copy()
        rot[0, body.joint_index("right_knee")] = axis_angle_to_matrix(np.array([1.6, 0.0, 0.0]))
        rot[0, body.joint_index("right_hip")] = axis_angle_to_matrix(np.array([-0.9, 0.0, 0.0]))
        out.rot[:] = rot
        out.body[:] = tracker.body_markers(betas, rot, out.trans)
        tracker.fit_assigned(points, out, np.arange(1), betas, (rot, out.trans), tracker.track_fit)
        return out

    out = tracked_without_the_leg(cloud)
    off = np.linalg.norm(out.body[0, leg] - cloud[0, leg], axis=-1)
    assert np.nanmedian(off) > 0.12  # beyond every body gate: tracking alone would not find it
    before = float(tracker.score(out)[0])
    # the leg seen in the frame before: the tracking finds it again by itself, no search
    seen_before = out.assign >= 0
    seen_before[0, leg] = True
    assert recover_lost_limbs(tracker, cloud, out, betas, (out.assign >= 0, seen_before)) == 0
    lost_before = out.assign >= 0
    assert recover_lost_limbs(tracker, cloud, out, betas, (lost_before, lost_before)) == 1
    assert (out.assign[0, leg] == leg).sum() >= len(leg) - 1
    assert float(tracker.score(out)[0]) > before
    # the leg's points gone, a ghost far off instead: nothing found, nothing changed
    bare = cloud.copy()
    bare[0, leg] = np.nan
    bare[0, leg[0]] = cloud[0, seen].mean(0) + np.array([0.0, 1.5, 0.0])
    out = tracked_without_the_leg(bare)
    kept = out.assign.copy()
    assert recover_lost_limbs(tracker, bare, out, betas) == 0
    assert (out.assign == kept).all()
