"""Rig calibration: wand bundle adjustment on simulated sensors, gravity from a Γ, the JSON file."""

import json

import numpy as np
import pytest

from noisetail_addon.core.sensors import (CalibrationOptions, ExtractOptions, Intrinsics, MarkerExtractor,
                                          MarkerObservations, RigidTransform, SensorCalibration, SensorDataError,
                                          calibrate_sensors, gamma_frame)
from noisetail_addon.core.sensors.calibrate import ransac_rigid
from noisetail_addon.core.sensors.camera import rotation_angle_deg
from noisetail_addon.core.sensors.evaluate import calibration_errors
from noisetail_addon.core.sensors.simulate import SimConfig, Simulator


@pytest.fixture(scope="module")
def wand_capture():
    """Three simulated sensors (binned mode: fast), 12 s of wand at 10 fps and the floor Γ."""
    sim = Simulator(SimConfig(sensors=3, mode="nfov_binned", wand_seconds=12.0), seed=5)
    extract = [MarkerExtractor(s.intrinsics, ExtractOptions()) for s in sim.rig]
    wand = [[extract[k](ir[k], d[k]) for k in range(3)] for ir, d, _ in sim.wand()]
    floor = [[extract[k](ir[k], d[k]) for k in range(3)] for ir, d, _ in sim.floor(6)]
    return sim, wand, floor


def test_wand_calibration_recovers_extrinsics(wand_capture):
    sim, wand, floor = wand_capture
    calib = calibrate_sensors(wand, sim.intrinsics, [s.name for s in sim.rig], floor)
    errors = calibration_errors(calib, np.stack([s.world_from_sensor.matrix for s in sim.rig]))
    # Between sensors (gauge-free): what the bundle adjustment itself achieves.
    for pair in errors["pairs"].values():
        assert pair["rotation_deg"] < 0.1 and pair["translation_mm"] < 6.0, errors["pairs"]
    # In the world (adds the Γ's gravity and origin).
    assert errors["rotation_deg_max"] < 0.5 and errors["translation_mm_max"] < 15.0, errors["sensors"]
    report = calib.report
    assert report["wand_frames_used"] > 0.8 * len(wand)
    assert report["bundle_adjustment"]["reprojection_rms_px"] < 0.5
    assert all(0.5 < h < 3.0 for h in report["sensor_heights_m"].values())
    g = calib.gravity
    assert abs(g["long_length_m"] - 0.6) < 0.01 and abs(g["short_length_m"] - 0.4) < 0.01
    assert abs(g["angle_deg"] - 90) < 2 and not g["warnings"]


def test_calibration_without_floor_is_in_the_reference_camera(wand_capture):
    sim, wand, _ = wand_capture
    calib = calibrate_sensors(wand, sim.intrinsics)
    assert calib.gravity is None and "reference sensor" in calib.world
    assert np.allclose(calib.world_from_sensor[0].matrix, np.eye(4))
    truth = [s.world_from_sensor for s in sim.rig]
    for k in (1, 2):
        rel_true = truth[0].inverse() @ truth[k]
        assert rotation_angle_deg(calib.world_from_sensor[k].rotation, rel_true.rotation) < 0.1
        assert np.linalg.norm(calib.world_from_sensor[k].translation - rel_true.translation) < 0.006


def test_ghost_blobs_do_not_break_the_calibration(wand_capture):
    sim, wand, _ = wand_capture
    rng = np.random.default_rng(0)
    noisy = []
    for frame in wand:
        out = []
        for obs in frame:
            if len(obs) and rng.random() < 0.3:  # a glint somewhere else in a third of the views
                extra = obs.subset([0])
                extra.positions = extra.positions + rng.normal(0, 0.5, 3)
                extra.pixels = extra.pixels + rng.normal(0, 40, 2)
                obs = MarkerObservations(*(np.concatenate([getattr(obs, f), getattr(extra, f)])
                                           for f in ("positions", "pixels", "area", "samples", "inliers", "spread", "peak")))
            out.append(obs)
        noisy.append(out)
    calib = calibrate_sensors(noisy, sim.intrinsics)
    truth = [s.world_from_sensor for s in sim.rig]
    rel_true = truth[0].inverse() @ truth[2]
    assert rotation_angle_deg(calib.world_from_sensor[2].rotation, rel_true.rotation) < 0.15


def test_too_few_wand_frames_is_a_clear_error(wand_capture):
    sim, wand, _ = wand_capture
    with pytest.raises(SensorDataError) as err:
        calibrate_sensors(wand[:4], sim.intrinsics)
    assert err.value.field == "wand"
    blind = [[frame[0], frame[1], MarkerObservations.empty()] for frame in wand]
    with pytest.raises(SensorDataError) as err:
        calibrate_sensors(blind, sim.intrinsics)
    assert err.value.field == "wand" and "sensor2" in str(err.value)
    with pytest.raises(SensorDataError) as err:
        calibrate_sensors([frame[:2] for frame in wand], sim.intrinsics)
    assert err.value.field == "wand[0]"


def _gamma_points(world_from_input: RigidTransform, radius=0.007):
    corner = np.array([0.0, radius, 0.0])
    world = np.stack([corner, corner + [0.4, 0, 0], corner + [0, 0, 0.6]])
    return world_from_input.inverse().apply(world)


@pytest.mark.parametrize("order", [(0, 1, 2), (2, 0, 1), (1, 2, 0)])
def test_gravity_from_gamma_in_any_frame_and_order(order):
    rng = np.random.default_rng(sum(order))
    truth = RigidTransform.from_rotvec(rng.normal(size=3), rng.normal(size=3))
    points = _gamma_points(truth)[list(order)]
    world_from_input, info = gamma_frame(points, marker_radius=0.007)
    assert np.allclose(world_from_input.matrix, truth.matrix, atol=1e-9)
    assert np.allclose(info["up"], truth.inverse().rotation[:, 1])  # +Y of the world, in input coordinates
    assert np.isclose(info["long_length"], 0.6) and np.isclose(info["short_length"], 0.4)
    assert np.isclose(info["angle_deg"], 90.0)


def test_gravity_up_is_long_cross_short():
    corner, long_end, short_end = np.zeros(3), np.array([0.0, 0.0, 0.6]), np.array([0.4, 0.0, 0.0])
    _, info = gamma_frame(np.stack([long_end, corner, short_end]))
    assert np.allclose(info["up"], np.cross(long_end - corner, short_end - corner) / 0.24)
    assert np.allclose(info["up"], [0, 1, 0])
    # The mirrored Γ (short edge the other way) gives the opposite up.
    _, mirrored = gamma_frame(np.stack([long_end, corner, -short_end]))
    assert np.allclose(mirrored["up"], [0, -1, 0])


def test_gamma_errors():
    with pytest.raises(SensorDataError, match="collinear"):
        gamma_frame(np.array([[0, 0, 0], [0.4, 0, 0], [1.0, 0, 0]], dtype=float))
    with pytest.raises(SensorDataError) as err:
        gamma_frame(np.array([[0, 0, 0], [np.nan, 0, 0], [1.0, 0, 0]]))
    assert err.value.field == "gamma"


def test_ransac_rigid_ignores_outliers():
    rng = np.random.default_rng(2)
    truth = RigidTransform.from_rotvec([0.3, -1.0, 0.2], [1.0, 0.5, -2.0])
    source = rng.uniform(-1, 1, (60, 3))
    target = truth.apply(source) + rng.normal(0, 0.002, (60, 3))
    target[:15] += rng.normal(0, 0.5, (15, 3))
    fit, inliers = ransac_rigid(source, target, 200, 0.02, rng)
    assert inliers[15:].all() and not inliers[:15].any()
    assert rotation_angle_deg(fit.rotation, truth.rotation) < 0.2


def test_calibration_file_round_trip_and_errors(tmp_path):
    intr = Intrinsics.azure()
    calib = SensorCalibration(["a", "b"], [intr, intr], [RigidTransform.identity(),
                                                         RigidTransform.from_rotvec([0, 1.0, 0], [1, 2, 3])],
                              0.007, gravity={"source": "gamma", "up_in_reference": np.array([0, -1.0, 0])},
                              report={"x": np.float64(1.5)}, depth_offsets=[0.0, 0.002])
    path = tmp_path / "calib.json"
    calib.save(path)
    back = SensorCalibration.load(path)
    assert back.names == ["a", "b"] and back.intrinsics == [intr, intr] and back.depth_offsets == [0.0, 0.002]
    assert np.allclose(back.world_from_sensor[1].matrix, calib.world_from_sensor[1].matrix)
    data = json.loads(path.read_text())
    assert data["format"] == "noisetail-sensor-calibration-1" and data["units"] == "m"

    def broken(edit):
        bad = json.loads(path.read_text())
        edit(bad)
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(bad).replace("NaN_VALUE", "NaN"))
        with pytest.raises(SensorDataError) as err:
            SensorCalibration.load(p)
        return err.value.field

    assert broken(lambda d: d.__setitem__("format", "x")) == "calibration.format"
    assert broken(lambda d: d["sensors"][1]["intrinsics"].__setitem__("fx", "NaN_VALUE")) == \
        "calibration.sensors[1].intrinsics.fx"
    assert broken(lambda d: d["sensors"][0]["intrinsics"].pop("cy")) == "calibration.sensors[0].intrinsics"
    assert broken(lambda d: d["sensors"][1]["world_from_sensor"].pop("rotation")) == \
        "calibration.sensors[1].world_from_sensor"
    assert broken(lambda d: d["sensors"][1]["world_from_sensor"].__setitem__("rotation", [[2, 0, 0], [0, 1, 0], [0, 0, 1]])) == \
        "calibration.sensors[1].world_from_sensor.rotation"
    assert broken(lambda d: d["sensors"][0].__setitem__("depth_offset_m", "x")) == "calibration.sensors[0].depth_offset_m"
    assert broken(lambda d: d.__setitem__("sensors", [])) == "calibration.sensors"
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(SensorDataError) as err:
        SensorCalibration.load(tmp_path / "junk.json")
    assert err.value.field == "calibration"


def test_depth_offset_of_a_biased_sensor_is_estimated():
    sim = Simulator(SimConfig(sensors=3, mode="nfov_binned", wand_seconds=10.0, depth_bias=0.0, depth_scale=0.0), seed=9)
    sim.rig[1].depth_bias = 0.015  # sensor1 reads everything 15 mm too far
    extract = [MarkerExtractor(s.intrinsics) for s in sim.rig]
    wand = [[extract[k](ir[k], d[k]) for k in range(3)] for ir, d, _ in sim.wand()]
    truth = np.stack([s.world_from_sensor.matrix for s in sim.rig])
    fitted = calibrate_sensors(wand, sim.intrinsics)
    plain = calibrate_sensors(wand, sim.intrinsics, options=CalibrationOptions(depth_offsets=False))
    offsets = np.array(fitted.depth_offsets)
    assert abs((offsets[1] - offsets[0]) - 0.015) < 0.004, offsets
    assert plain.depth_offsets == [0.0, 0.0, 0.0]

    def pair_error(calib):
        rel = calib.world_from_sensor[0].inverse() @ calib.world_from_sensor[1]
        true = np.linalg.inv(truth[0]) @ truth[1]
        return np.linalg.norm(rel.translation - true[:3, 3])

    assert pair_error(fitted) < 0.5 * pair_error(plain)
