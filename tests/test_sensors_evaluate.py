"""Scores against a simulation's truth: noise statistics in the corruption's terms, point labels,
calibration errors with and without a Γ, the calibration report."""

import numpy as np
import pytest

from precision import SAME_ROTATION_DEG
from noisetail_addon.core.sensors import Intrinsics, RigidTransform, SensorCalibration, SensorDataError
from noisetail_addon.core.sensors.evaluate import (calibration_errors, calibration_report, displacement_stats,
                                                   noise_statistics, point_truth_labels)


def _truth(frames=4, markers=10, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (frames, markers, 3))  # markers far apart (> 6 cm) in practice


def test_noise_statistics_counts_missing_ghosts_duplicates_and_displacement():
    truth = _truth()
    shift = np.array([0.003, 0.0, -0.004])  # 5 mm
    clouds = []
    for f in range(len(truth)):
        cloud = truth[f].copy()
        cloud[0] += shift                                   # one displaced marker
        cloud = np.delete(cloud, [1, 2][:f % 3], axis=0)    # 0, 1, 2, 0 markers missing
        extra = [truth[f, 3] + [0.012, 0, 0]] if f == 1 else []      # a duplicate 12 mm away
        ghost = [[5.0, 5.0, 5.0]] if f >= 2 else []                  # a ghost far from all
        clouds.append(np.concatenate([cloud, np.reshape(extra, (-1, 3)), np.reshape(ghost, (-1, 3))]))
    stats = noise_statistics(clouds, truth)
    assert stats["frames"] == 4 and stats["markers_per_frame"] == 10
    assert stats["missing_share"] == pytest.approx(np.mean([0, 1, 2, 0]) / 10)
    assert stats["frames_with_missing"] == 0.5 and stats["missing_per_frame"]["max"] == 2
    assert stats["ghosts_per_frame"] == 0.5 and stats["duplicates_per_frame"] == 0.25
    assert stats["frames_with_extra"] == 0.75
    d = stats["displacement_mm"]
    assert d["count"] == 40 - 3 and d["max"] == pytest.approx(5.0) and d["share_over_10mm"] == 0.0
    # A displacement beyond the gate is a missing marker and a ghost.
    far = [t.copy() for t in truth]
    far[0][0] += [0.05, 0, 0]
    stats = noise_statistics(far, truth)
    assert stats["missing_per_frame"]["max"] == 1 and stats["ghosts_per_frame"] == 0.25
    # NaN rows (padding) are no points; a NaN true marker is not expected, so its point is a ghost.
    padded = [np.concatenate([t, np.full((3, 3), np.nan)]) for t in truth]
    truth_nan = truth.copy()
    truth_nan[:, -1] = np.nan
    stats = noise_statistics(padded, truth_nan)
    assert stats["markers_per_frame"] == 9 and stats["missing_share"] == 0
    assert stats["ghosts_per_frame"] == 1 and stats["duplicates_per_frame"] == 0
    with pytest.raises(SensorDataError):
        noise_statistics(clouds[:2], truth)


def test_displacement_stats_of_gaussian_jitter():
    rng = np.random.default_rng(1)
    d = displacement_stats(rng.normal(0, 0.005, (20000, 3)))
    assert d["axis_sigma_robust"] == pytest.approx(5.0, rel=0.05) and d["axis_std"] == pytest.approx(5.0, rel=0.05)
    assert d["median"] == pytest.approx(5.0 * 1.538, rel=0.05)  # the Maxwell median
    assert displacement_stats(np.zeros((0, 3))) == {"count": 0}


def test_point_truth_labels_nearest_and_one_to_one():
    truth = np.array([[0.0, 0, 0], [1.0, 0, 0], [np.nan, np.nan, np.nan]])
    cloud = np.array([[0.002, 0, 0], [0.015, 0, 0], [1.0, 0.05, 0], [0.99, 0, 0]])
    assert point_truth_labels(cloud, truth).tolist() == [0, 0, -1, 1]
    assert point_truth_labels(cloud, truth, one_to_one=True).tolist() == [0, -1, -1, 1]
    assert point_truth_labels(np.zeros((0, 3)), truth).shape == (0,)


def _rig():
    intr = Intrinsics.azure("nfov_binned")
    truth = [RigidTransform.look_at([2.0, 1.8, 0.0], [0, 1, 0]), RigidTransform.look_at([-1.5, 1.9, 1.5], [0, 1, 0])]
    nudge = RigidTransform.from_rotvec([0.0, 0.002, 0.0], [0.003, 0.0, -0.004])  # 0.115 deg, 5 mm
    return intr, truth, nudge


def test_calibration_errors_in_the_world_and_relative_to_the_reference():
    intr, truth, nudge = _rig()
    matrices = np.stack([t.matrix for t in truth])
    with_gamma = SensorCalibration(["a", "b"], [intr, intr], [truth[0], nudge @ truth[1]], gravity={"source": "gamma"})
    err = calibration_errors(with_gamma, matrices)
    # Sensor a is exact: its error is zero up to the arccos's resolution (rotation_angle_deg of
    # a rotation and itself reads 1.7e-6 degrees from 2 ulps in the trace; see precision.py).
    # Positions in metres are ~2 m: a few ulps are 1e-12 mm, so 1e-6 mm holds anywhere.
    assert err["frame"] == "world" and err["sensors"]["a"]["rotation_deg"] < SAME_ROTATION_DEG
    assert err["sensors"]["a"]["translation_mm"] < 1e-6
    assert err["sensors"]["b"]["rotation_deg"] == pytest.approx(np.degrees(0.002), rel=1e-3)
    assert err["gravity_tilt_deg"] < SAME_ROTATION_DEG  # an arccos of a dot of unit vectors, too
    # Without a Γ the calibration's world is sensor a's camera: the truth is moved there.
    ref = truth[0].inverse()
    without = SensorCalibration(["a", "b"], [intr, intr], [RigidTransform.identity(), ref @ truth[1]])
    err = calibration_errors(without, matrices)
    assert err["frame"] == "reference sensor" and err["gravity_tilt_deg"] is None
    assert err["sensors"]["b"]["rotation_deg"] < SAME_ROTATION_DEG and err["sensors"]["b"]["translation_mm"] < 1e-6
    assert err["pairs"]["a-b"]["rotation_deg"] < SAME_ROTATION_DEG  # gauge-free: exact as well
    with pytest.raises(SensorDataError):
        calibration_errors(without, matrices[:1])


def test_calibration_report_keys():
    intr, truth, nudge = _rig()
    report = {"wand_frames": 3, "bundle_adjustment": {"residual_3d_rms_mm": 2.0, "residual_3d_median_mm": 1.5,
                                                      "reprojection_rms_px": 0.1, "depth_rms_mm": 3.0},
              "sensors": {"a": {"residual_3d_rms_mm": 2.0}, "b": {"residual_3d_rms_mm": 2.1}}}
    calib = SensorCalibration(["a", "b"], [intr, intr], [truth[0], nudge @ truth[1]], gravity={"source": "gamma"},
                              report=report, depth_offsets=[0.001, -0.002])
    blind = calibration_report(calib)
    assert blind["truth_known"] is False and blind["errors_vs_truth"] is None
    assert blind["sensors"]["b"]["rotation_error_deg"] is None and blind["sensors"]["b"]["depth_offset_mm"] == -2.0
    assert blind["residual_3d_rms_mm"] == 2.0 and blind["wand_frames"] == 3
    assert "rotation_error_deg" not in calib.report["sensors"]["a"]  # the calibration's own report is untouched
    known = calibration_report(calib, {"world_from_sensor": np.stack([t.matrix for t in truth]),
                                       "depth_bias": np.array([0.0015, -0.0025])})
    assert known["truth_known"] is True
    assert known["sensors"]["b"]["translation_error_mm"] == pytest.approx(known["errors_vs_truth"]["sensors"]["b"]["translation_mm"])
    assert known["sensors"]["a"]["true_depth_bias_mm"] == pytest.approx(1.5)
