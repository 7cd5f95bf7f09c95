"""Fusion of several sensors' markers: 1 cm clustering, confidence, the take and the live rig."""

import numpy as np
import pytest

from noisetail_addon.core.io import read_take, write_take
from noisetail_addon.core.sensors import (FusionOptions, Intrinsics, MarkerObservations, RigidTransform,
                                          SensorCalibration, SensorDataError, SensorRig, fuse_frame, fuse_points,
                                          fused_take)
from noisetail_addon.core.sensors.evaluate import marker_errors
from noisetail_addon.core.sensors.simulate import SimConfig, Simulator


def observations(points, spread=0.002, inliers=20):
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    n = len(points)
    return MarkerObservations(points, np.zeros((n, 2)), np.full(n, 10), np.full(n, inliers), np.full(n, inliers),
                              np.full(n, spread), np.full(n, 65535.0))


def three_sensor_calibration():
    intr = Intrinsics.azure()
    poses = [RigidTransform.identity(), RigidTransform.from_rotvec([0, np.pi / 2, 0], [1, 0, 0]),
             RigidTransform.from_rotvec([0, -np.pi / 2, 0], [-1, 0, 0])]
    return SensorCalibration(["s0", "s1", "s2"], [intr] * 3, poses)


def test_points_within_the_radius_merge_and_gain_confidence():
    calib = three_sensor_calibration()
    world = np.array([[0.0, 1.0, 2.0], [0.3, 1.2, 2.1], [-0.4, 0.5, 1.8], [0.0, 1.03, 2.0]])
    per_sensor = []
    rng = np.random.default_rng(0)
    for k, pose in enumerate(calib.world_from_sensor):
        seen = {0: [0, 1, 3], 1: [0, 1], 2: [0, 2]}[k]
        noisy = world[seen] + rng.normal(0, 0.0015, (len(seen), 3))
        per_sensor.append(observations(pose.inverse().apply(noisy)))
    fused = fuse_frame(per_sensor, calib)
    assert len(fused) == 4  # the point 3 cm away from the first stays its own
    order = np.argsort(np.linalg.norm(fused.points[:, None] - world[None], axis=-1).argmin(axis=1))
    assert np.allclose(fused.sensors[order], [3, 2, 1, 1])
    assert np.allclose(fused.confidence[order], [1.0, 2 / 3, 1 / 3, 1 / 3])
    assert np.allclose(fused.observations[order], [3, 2, 1, 1])
    assert np.abs(fused.points[order] - world).max() < 0.004
    assert fused.spread[order][2] == 0.0 and fused.spread[order][0] > 0.0
    # A 5 cm radius swallows the nearby marker too; min_sensors filters single views.
    assert len(fuse_frame(per_sensor, calib, FusionOptions(radius=0.05))) == 3
    assert len(fuse_frame(per_sensor, calib, FusionOptions(min_sensors=2))) == 2


def test_inverse_variance_weighting_and_floor_clip():
    points = np.array([[0.0, 1.0, 0.0], [0.008, 1.0, 0.0], [0.5, -0.2, 0.0]])
    owner = np.array([0, 1, 0])
    sigma = np.array([0.001, 0.003, 0.001])
    fused = fuse_points(points, owner, sigma, 2)
    merged = fused.points[np.argmin(fused.points[:, 1] < 0)]
    assert np.isclose(merged[0], 0.008 * (1 / 9) / (1 + 1 / 9))  # pulled toward the sharper point
    uniform = fuse_points(points, owner, sigma, 2, FusionOptions(weighting="uniform"))
    assert np.isclose(uniform.points[:, 0].min(), 0.004)
    assert len(fuse_points(points, owner, sigma, 2, FusionOptions(floor_clip=-0.01))) == 1


def test_chains_merge_by_single_linkage_and_zero_radius_keeps_all():
    points = np.array([[0.0, 0, 0], [0.008, 0, 0], [0.016, 0, 0]])
    assert len(fuse_points(points, np.arange(3), np.full(3, 0.001), 3)) == 1
    assert len(fuse_points(points, np.arange(3), np.full(3, 0.001), 3, FusionOptions(radius=0.0))) == 3
    empty = fuse_points(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), 3)
    assert len(empty) == 0


def test_fused_take_writes_c3d(tmp_path):
    frames = [fuse_points(np.array([[0, 1.0, 0], [0.2, 1.1, 0]]), np.array([0, 1]), np.full(2, 0.001), 2),
              fuse_points(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), 2),
              fuse_points(np.array([[0, 1.0, 0]]), np.array([0]), np.full(1, 0.001), 2)]
    take, confidence, spread = fused_take(frames, 30.0)
    assert take.points.shape == (3, 2, 3) and take.labels is None
    assert np.isnan(take.points[1]).all() and np.isnan(take.points[2, 1]).all()
    assert np.allclose(confidence[0], 0.5)
    write_take(tmp_path / "t.c3d", take)
    back = read_take(tmp_path / "t.c3d")
    assert back.fps == 30.0
    assert np.allclose(back.points[0], take.points[0], atol=1e-5)


def test_malformed_fusion_inputs():
    calib = three_sensor_calibration()
    with pytest.raises(SensorDataError) as err:
        fuse_frame([observations([[0, 0, 1.0]])] * 2, calib)
    assert err.value.field == "observations"
    with pytest.raises(SensorDataError) as err:
        fuse_frame([observations([[0, 0, 1.0]]), None, observations([])], calib)
    assert err.value.field == "observations[1]"
    with pytest.raises(SensorDataError) as err:
        fuse_points(np.array([[np.nan, 0, 0]]), np.array([0]), np.array([0.001]), 1)
    assert err.value.field == "points"
    with pytest.raises(SensorDataError) as err:
        FusionOptions(radius=-1.0)
    assert err.value.field == "radius"


def test_rig_on_simulated_frames_with_true_calibration():
    sim = Simulator(SimConfig(sensors=3, mode="nfov_binned", seconds=0.4), seed=4)
    calib = SensorCalibration([s.name for s in sim.rig], sim.intrinsics, [s.world_from_sensor for s in sim.rig])
    rig = SensorRig(calib)
    clouds, truths, counts = [], [], []
    for i, (ir, depth, truth) in enumerate(sim.take()):
        fused = rig.process(ir, depth, i / 30.0)
        assert set(fused.timings) == {"extract_ms", "fuse_ms"}
        clouds.append(fused.points)
        counts.append(fused.sensors)
        truths.append(truth)
    seen = np.stack([(t.peak >= 16000).any(axis=0) for t in truths])
    ghost_frame = np.concatenate([np.full(len(t.ghosts), i) for i, t in enumerate(truths)])
    ghosts = np.concatenate([t.ghosts for t in truths]).reshape(-1, 3)
    scores = marker_errors(clouds, np.stack([t.points for t in truths]), seen, ghost_frame, ghosts, counts)
    assert scores["recall_seen"] > 0.8 and scores["precision"] > 0.7
    assert scores["error_mm"]["median"] < 10.0
    with pytest.raises(SensorDataError) as err:
        rig.process(ir[:2], depth[:2])
    assert err.value.field == "frames"
