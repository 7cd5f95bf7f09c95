"""The ToF rig simulator renders the failure modes it promises."""

import numpy as np
import pytest

from noisetail_addon.core.sensors.camera import Intrinsics, RigidTransform, SensorDataError
from noisetail_addon.core.sensors.simulate import (Emitter, SensorRenderer, SimConfig, SimSensor, Simulator, gamma_markers,
                                                   grazing_factor, line_of_sight, ray_capsule, segment_distance,
                                                   wand_path)


def renderer(seed=0, **config):
    cfg = SimConfig(mode="nfov_binned", **config)
    # 2 m up, looking down at the floor 2.5 m ahead.
    sensor = SimSensor("s", Intrinsics.azure("nfov_binned"), RigidTransform.look_at([0, 2.0, 0], [0, 0.0, 2.5]))
    return SensorRenderer(sensor, cfg, np.random.default_rng(seed))


def wall(r, distance):
    """A fat capsule across the view, ``distance`` metres in front of the camera (camera frame)."""
    a = np.array([-1.0, 0.0, distance + 0.3])
    b = np.array([1.0, 0.0, distance + 0.3])
    return np.stack([a]), np.stack([b]), np.array([0.3])


def test_depth_noise_grows_with_distance():
    stds = []
    for distance in (1.0, 3.0):
        r = renderer()
        d1 = r.render(None, wall(r, distance))[1].astype(float)
        d2 = r.render(None, wall(r, distance))[1].astype(float)
        centre = (slice(140, 148), slice(150, 170))
        assert (d1[centre] > 0).all()
        stds.append(np.std(d1[centre] - d2[centre]) / np.sqrt(2))
    assert stds[1] > 3 * stds[0], stds


def test_flying_pixels_at_silhouettes():
    r = renderer(flying_fraction=1.0)
    caps = (np.array([[0.0, -0.6, 1.5]]), np.array([[0.0, 0.6, 1.5]]), np.array([0.1]))
    depth = r.render(None, caps)[1].astype(float) / 1000.0
    clean = renderer(flying_fraction=0.0).render(None, caps)[1].astype(float) / 1000.0
    body = (clean > 0) & (clean < 1.6)
    rows = np.arange(100, 200)
    # Along each row, the pixels just at the capsule's edge read between the body and the floor.
    between = 0
    for row in rows:
        cols = np.flatnonzero(body[row])
        if len(cols) == 0:
            continue
        for edge in (cols[0], cols[-1]):
            floor = clean[row, edge - 3] if edge == cols[0] else clean[row, edge + 3]
            value = depth[row, edge]
            if clean[row, edge] + 0.05 < value < floor - 0.05:
                between += 1
    assert between > 40, between


def test_saturated_marker_has_no_depth_but_its_bloom_does():
    r = renderer()
    cam = np.array([[0.05, 0.1, 2.0]])
    emit = Emitter(cam, np.array([0.007]), np.array([r.config.marker_gain / 4.0]), np.array([2.0 - 0.007]))
    ir, depth = r.render(emit, None)
    u, v = np.rint(r.sensor.intrinsics.project(cam)[0]).astype(int)
    assert ir[v, u] == 65535 and depth[v, u] == 0
    window = (slice(v - 3, v + 4), slice(u - 3, u + 4))
    bloom = depth[window][(depth[window] > 0) & (ir[window] > 8000)].astype(float) / 1000.0
    expected_z = (2.0 - 0.007) * cam[0, 2] / np.linalg.norm(cam[0])  # the near surface's range, as z
    assert len(bloom) >= 4
    assert np.abs(bloom - expected_z).max() < 0.03 and abs(np.median(bloom) - expected_z) < 0.01


def test_grazing_markers_fade_out():
    assert grazing_factor(np.cos(np.radians(30.0)), (60.0, 85.0)) == 1.0
    assert grazing_factor(np.cos(np.radians(88.0)), (60.0, 85.0)) == 0.0
    mid = grazing_factor(np.cos(np.radians(72.0)), (60.0, 85.0))
    assert 0.0 < mid < 1.0
    sim = Simulator(SimConfig(sensors=2, mode="nfov_binned", dropout=0.0), seed=0)
    eye = sim.rig[0].world_from_sensor.translation
    point = np.array([[0.2, 1.0, 0.3]])
    facing = (eye - point) / np.linalg.norm(eye - point)
    side = np.cross(facing, [0, 1.0, 0])
    side /= np.linalg.norm(side)
    drawn, peak = sim._visible(0, np.concatenate([point, point]), np.concatenate([facing, side]), None)
    assert drawn[0] and peak[0] > 0 and not drawn[1]


def test_body_occludes_markers_behind_it():
    eye = np.array([0.0, 1.0, 3.0])
    caps = (np.array([[0.0, 0.5, 0.0]]), np.array([[0.0, 1.5, 0.0]]), np.array([0.12]))
    front, behind, aside = [0.0, 1.0, 0.14], [0.0, 1.0, -0.14], [0.6, 1.0, -0.14]
    clear = line_of_sight(eye, np.array([front, behind, aside]), *caps, margin=0.03)
    assert clear.tolist() == [True, False, True]


def test_ray_capsule_and_segment_distance():
    rays = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.05, 1.0]])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    t = ray_capsule(rays, np.array([-1.0, 0.0, 2.0]), np.array([1.0, 0.0, 2.0]), 0.1)
    assert np.isclose(t[0], 1.9) and np.isinf(t[1]) and 1.85 < t[2] < 2.0
    # A ray along the capsule's axis hits the end cap.
    t_cap = ray_capsule(np.array([[0.0, 0.0, 1.0]]), np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 3.0]), 0.1)
    assert np.isclose(t_cap[0], 1.9)
    d = segment_distance(np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.5, 1.0, -1.0]), np.array([0.5, 1.0, 1.0]))
    assert np.isclose(d, 1.0)


def test_floor_reflection_ghosts_are_mirror_images():
    sim = Simulator(SimConfig(sensors=2, mode="nfov_binned", ghost_rate=3.0, mirror_share=1.0), seed=1)
    points = np.array([[0.2, 0.3, 0.3], [0.3, 0.5, 0.2]])
    up = np.tile([0.0, 1.0, 0.0], (2, 1))
    *_, truth = sim.frame(points, up)
    mirror = truth.ghosts[truth.ghost_kind == 0]
    assert len(mirror) > 0
    for ghost in mirror:
        assert np.min(np.linalg.norm(points * [1, -1, 1] - ghost, axis=1)) < 1e-9


def test_wand_and_gamma_geometry():
    config = SimConfig()
    path = wand_path(config, 200, np.random.default_rng(0))
    assert path[:, 1].min() > 0.3 and path[:, 1].max() < 1.9
    assert np.ptp(path[:, 0]) > 1.0 and np.ptp(path[:, 2]) > 1.0
    gamma = gamma_markers(0.007)
    assert np.allclose(gamma["corner"], [0, 0.007, 0])
    assert np.isclose(np.linalg.norm(gamma["long"] - gamma["corner"]), 0.6)
    up = np.cross(gamma["long"] - gamma["corner"], gamma["short"] - gamma["corner"])
    assert np.allclose(up / np.linalg.norm(up), [0, 1, 0])


def test_take_truth_is_consistent():
    sim = Simulator(SimConfig(sensors=3, mode="nfov_binned", seconds=0.1), seed=2)
    frames = list(sim.take())
    assert len(frames) == 3
    ir, depth, truth = frames[0]
    assert ir.shape == depth.shape == (3, 288, 320) and ir.dtype == depth.dtype == np.uint16
    assert truth.points.shape == (41, 3) and truth.rendered.shape == (3, 41)
    assert (truth.peak[~truth.rendered] == 0).all()
    # Every marker is drawn by some sensor most of the time, never by all from one side only.
    assert truth.rendered.any(axis=0).mean() > 0.8
    assert sim.trajectory.markers.shape == (3, 41, 3)


def test_motion_from_an_amass_style_file(tmp_path):
    frames = 240  # 2 s at 120 Hz: the sensors sample every 4th frame
    poses = np.zeros((frames, 24, 3))
    poses[:, 18, 1] = np.linspace(0.0, -1.0, frames)  # left elbow bends
    trans = np.stack([np.linspace(-3.0, -2.0, frames), np.zeros(frames), np.full(frames, 5.0)], axis=1)
    np.savez(tmp_path / "clip.npz", poses=poses, trans=trans, mocap_framerate=120.0, betas=np.zeros(10))
    sim = Simulator(SimConfig(sensors=2, mode="nfov_binned", seconds=1.0, motion=str(tmp_path / "clip.npz")), seed=0)
    list(sim.take())
    traj = sim.trajectory
    assert traj.markers.shape == (30, 41, 3)
    pelvis = traj.joints[:, 0]
    # Moved so that the path's middle is the volume centre; sampled at 30 Hz from 120 Hz.
    centre = np.asarray(SimConfig().volume_centre)
    assert np.allclose(0.5 * (pelvis[0, [0, 2]] + pelvis[-1, [0, 2]]), centre[[0, 2]], atol=0.02)
    assert np.isclose(pelvis[1, 0] - pelvis[0, 0], 4 * 1.0 / (frames - 1), atol=1e-6)
    np.savez(tmp_path / "bad.npz", poses=poses)
    with pytest.raises(SensorDataError) as err:
        list(Simulator(SimConfig(sensors=2, mode="nfov_binned", seconds=0.1, motion=str(tmp_path / "bad.npz"))).take())
    assert err.value.field == "motion.trans"
