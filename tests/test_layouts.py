"""Shipped layouts on the free body, anatomical placement, and calibration on synthetic and real takes."""

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.io.take import MarkerTake
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker, load_layout
from noisetail_addon.core.layouts.calibrate import CalibrationOptions, calibrate_layout
from noisetail_addon.core.layouts.sites import place_layout
from noisetail_addon.core.fit.frame_lm import PoseFitOptions

CMU41 = ("LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAC LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM "
         "RWRA RWRB RFIN LFWT RFWT LBWT RBWT LTHI LKNE LSHN LANK LHEE LTOE LMT5 RTHI RKNE RSHN RANK RHEE RTOE RMT5").split()


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.mark.parametrize("name", ["cmu41", "cmu41_anatomical", "superset"])
def test_shipped_layouts_fit_the_free_body(body, name):
    layout = load_layout(name, body)
    assert len(set(layout.vertex_ids.tolist())) == layout.num_markers
    if name.startswith("cmu41"):
        assert layout.marker_labels == CMU41
    else:
        assert layout.num_markers >= 80 and set(CMU41) <= set(layout.marker_labels)


def test_anatomical_sites_are_on_the_right_side_and_height(body):
    layout = place_layout(body, "cmu41")
    markers = dict(zip(layout.marker_labels, LayoutLandmarks(body, layout).compute().markers[0]))
    joints = dict(zip(body.joint_names, body.rest_joints()[0]))
    for label, pos in markers.items():
        if label[0] in "LR" and label not in ("LBWT",) and len(label) == 4:
            assert (pos[0] > 0) == (label[0] == "L"), label  # the body's left is +x
    assert markers["LFHD"][1] > joints["head"][1] and markers["LFHD"][2] > markers["LBHD"][2]
    assert markers["LTOE"][2] > markers["LHEE"][2] and markers["LANK"][1] < joints["left_knee"][1]
    assert markers["C7"][2] < joints["neck"][2] and markers["CLAV"][2] > joints["spine3"][2]


def _synthetic_take(body, layout, frames=24, seed=0):
    rng = np.random.default_rng(seed)
    pose = np.zeros((frames, 24, 3))
    pose[:, 1:] = rng.normal(0, 0.15, (frames, 23, 3))
    pose[:, 16, 2], pose[:, 17, 2] = -1.1, 1.1  # arms down-ish, as people stand
    pose[:, 0, 1] = rng.uniform(-np.pi, np.pi, frames)  # any facing
    trans = rng.normal(0, 0.3, (frames, 3))
    betas = rng.normal(0, 0.5, body.num_betas)
    points = LayoutLandmarks(body, layout).compute(betas, pose, trans).markers
    return MarkerTake(points=points, fps=30.0, labels=layout.marker_labels, source_path="synthetic")


def test_calibration_recovers_moved_markers(body):
    start = load_layout("cmu41_anatomical", body)
    rng = np.random.default_rng(3)
    # The "lab's" true placement: each marker slid 1-3 cm over the skin and 5-25 mm off it.
    true_vertices = []
    rest = body.shaped_vertices()[0]
    for marker in start.markers:
        near = np.flatnonzero(np.linalg.norm(rest - rest[marker.vertex], axis=1) < 0.03)
        true_vertices.append(int(rng.choice(near)))
    truth = Layout("cmu41", body.name, [LayoutMarker(m.label, v, float(rng.uniform(0.005, 0.025)))
                                        for m, v in zip(start.markers, true_vertices)], [])
    take = _synthetic_take(body, truth, frames=12)
    options = CalibrationOptions(rounds=2, frame_step=1, placement="standoff", pose=PoseFitOptions(iterations=12))
    result = calibrate_layout(body, start, take, options)
    before = float(np.sqrt(np.nanmean(result.rmse_before ** 2)))
    after = result.summary()["rmse_mm"] / 1e3
    assert after < 0.5 * before and after < 0.006, (before, after)


def test_calibration_refuses_unlabeled_and_foreign_takes(body):
    layout = load_layout("cmu41_anatomical", body)
    take = _synthetic_take(body, layout, frames=3)
    unlabeled = MarkerTake(points=take.points, fps=30.0)
    with pytest.raises(ValueError, match="labeled"):
        calibrate_layout(body, layout, unlabeled)
    foreign = MarkerTake(points=take.points, fps=30.0, labels=[f"X{i}" for i in range(41)], source_path="foreign.c3d")
    with pytest.raises(ValueError, match="foreign.c3d.*missing: LFHD"):
        calibrate_layout(body, layout, foreign)
