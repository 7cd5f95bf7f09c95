"""The left/right self-check of the landmark network (``noisetail_addon.core.infer.selfcheck``):
rest-body landmarks relabeled in known ways, and the shipped model on real takes."""

import warnings

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.infer import LandmarkModel, default_model_path
from noisetail_addon.core.infer import real_check as rc
from noisetail_addon.core.infer.selfcheck import UNDECIDED, LimbSideCheck, limb_ambiguity, side_check_for
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout

FLAGGED = 0.5  # a pair scoring above this is "try the swap"


@pytest.fixture(scope="module")
def cmu():
    body = load_body()
    layout = load_layout("cmu41", body)
    rest = LayoutLandmarks(body, layout)().reshape(-1, 3)
    check = LimbSideCheck(layout.landmark_labels, layout.num_markers, rest[:layout.num_markers])
    return layout, rest, check


def _turned(rest, count=12, seed=0):
    """Copies of the rest landmarks turned about +y and moved on the floor."""
    rng = np.random.default_rng(seed)
    out = []
    for angle in rng.uniform(-np.pi, np.pi, count):
        c, s = np.cos(angle), np.sin(angle)
        turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        out.append(rest @ turn.T + rng.uniform(-2, 2, 3) * [1, 0, 1])
    return np.stack(out)


def _relabel(layout, frames, limbs):
    """Trade the named limbs' markers with their mirror partners (labels, not positions)."""
    groups = rc.limb_groups(layout.marker_labels)
    perm = np.arange(frames.shape[1])
    for limb in limbs:
        for i in groups.groups[limb]:
            perm[i] = groups.mirror[i]
    return frames[:, perm]


def test_rest_body_is_on_its_own_sides_in_every_facing(cmu):
    _, rest, check = cmu
    scores = check.ambiguity(_turned(rest))
    assert set(scores) == {"legs", "arms", "feet"}
    for pair, score in scores.items():
        assert score.shape == (12,) and (score < 0.01).all(), pair
    assert (check.margins(_turned(rest))["legs"] > 0.1).all()  # metres: the legs are well apart


def test_swapped_legs_are_flagged_and_nothing_else(cmu):
    layout, rest, check = cmu
    scores = check.ambiguity(_relabel(layout, _turned(rest), ("left_leg", "right_leg")))
    assert (scores["legs"] > 0.99).all() and (scores["feet"] > 0.99).all()
    assert (scores["arms"] < 0.01).all()
    scores = check.ambiguity(_relabel(layout, _turned(rest), ("left_arm", "right_arm")))
    assert (scores["arms"] > 0.99).all() and (scores["legs"] < 0.01).all()


def test_crossed_limbs_score_in_between_and_a_broken_torso_cannot_tell(cmu):
    layout, rest, check = cmu
    frames = _turned(rest, count=3)
    groups = rc.limb_groups(layout.marker_labels)
    left, right = groups.groups["left_leg"], groups.groups["right_leg"]
    crossed = frames.copy()  # both legs on the midline: no side to tell
    middle = 0.5 * (frames[:, left].mean(1, keepdims=True) + frames[:, right].mean(1, keepdims=True))
    crossed[:, left] += middle - frames[:, left].mean(1, keepdims=True)
    crossed[:, right] += middle - frames[:, right].mean(1, keepdims=True)
    assert np.allclose(check.ambiguity(crossed)["legs"], 0.5, atol=0.01)
    broken = frames.copy()
    broken[0, check.front] = np.nan
    broken[1, check.neck] = broken[1, check.pelvis]  # no vertical
    scores = check.ambiguity(broken)["legs"]
    assert scores[0] == UNDECIDED and scores[1] == UNDECIDED and scores[2] < 0.01


def test_side_check_needs_the_torso_frame(cmu):
    layout, rest, _ = cmu
    with pytest.raises(ValueError, match="no pelvis joint"):
        LimbSideCheck(layout.marker_labels + ["neck"], layout.num_markers, rest[:layout.num_markers])
    with pytest.raises(ValueError, match="rest_markers has shape"):
        LimbSideCheck(layout.landmark_labels, layout.num_markers, rest[:5])


def _take_clouds(path, step=4):
    from noisetail_addon.core.evaluate_real import unlabeled_take
    from noisetail_addon.core.io import read_take
    from noisetail_addon.core.layouts.matching import match_markers

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # HDM05-style takes warn about their vertical axis
        take = read_take(path).subset(slice(0, None, step))
    layout = load_layout("cmu41", load_body())
    truth = match_markers(layout, take)
    cloud, _ = unlabeled_take(take, truth, [np.zeros((0, 3))] * take.num_frames, np.random.default_rng(0))
    return cloud.points, truth, layout


@pytest.fixture(scope="module")
def shipped():
    model = LandmarkModel(default_model_path(), threads=1)
    return model, side_check_for(model)


def test_shipped_model_on_01_01_is_not_flagged_and_its_labels_swapped_are(shipped, c3d_01_01):
    model, check = shipped
    points, _, layout = _take_clouds(c3d_01_01)
    estimate = model.predict(points)
    scores = limb_ambiguity(model, points, estimate=estimate, check=check)
    # subject 1 is read right: its legs and arms are not flagged; a foot stepping across the other
    # (a walk's crossing steps) may be, in a few frames
    for pair, share in (("legs", 0.01), ("arms", 0.01), ("feet", 0.05)):
        assert (scores[pair] > FLAGGED).mean() < share, pair
    swapped = _relabel(layout, estimate.positions, ("left_leg", "right_leg"))
    assert (check.ambiguity(swapped)["legs"] > FLAGGED).mean() > 0.99


def test_self_check_flags_the_frames_whose_legs_the_network_swaps(shipped, shared_dir):
    """CMU subject 2 (02_05): its asymmetry markers sit at reversed heights. Wherever the network
    swaps its legs (by the landing metric), the self-check must mostly say so."""
    path = shared_dir / "data" / "c3d-subjects" / "cmu_02_05.c3d"
    if not path.exists():
        pytest.skip(f"{path} not present")
    model, check = shipped
    points, truth, layout = _take_clouds(path)
    estimate = model.predict(points)
    flagged = limb_ambiguity(model, points, estimate=estimate, check=check)["legs"] > FLAGGED
    groups = rc.limb_groups(layout.marker_labels)
    swapped = np.array([rc.limb_report(estimate.markers[i:i + 1], truth[i:i + 1], groups)["swaps_pct"]["legs_swapped"]
                        == 100.0 for i in range(len(truth))])
    if swapped.mean() > 0.1:  # a model that swaps these legs (the shipped one before issue 23: 91 % of frames)
        assert flagged[swapped].mean() > 0.7
    else:  # a model that reads them right must not cry wolf
        assert flagged.mean() < 0.1
