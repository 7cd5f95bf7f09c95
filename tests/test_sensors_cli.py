"""The sensors CLI round trip on a tiny simulated capture, the live source, and clear errors."""

import json
import socket

import numpy as np
import pytest

from precision import SAME_ROTATION_DEG
from noisetail_addon.cli import main
from noisetail_addon.core.io import read_take
from noisetail_addon.core.sensors import SensorCalibration, SensorDataError, load_markers, open_capture
from noisetail_addon.core.stream import noisetail_format


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensors") / "cap"
    rc = main(["sensors", "simulate", "--sensors", "2", "--wand", "--seed", "3", "--seconds", "0.3",
               "--wand-seconds", "8", "--mode", "nfov_binned", "--quiet", "-o", str(out)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def calib(capture):
    path = capture.parent / "calib.json"
    assert main(["sensors", "calibrate", str(capture), "-o", str(path), "--report", str(capture.parent / "rep.json")]) == 0
    return path


def test_simulate_writes_a_capture_folder(capture):
    cap = open_capture(capture)
    assert cap.names == ["sensor0", "sensor1"] and cap.num_sensors == 2
    assert cap.num_frames("take") == 9 and cap.num_frames("wand") == 80 and cap.num_frames("floor") == 10
    ir, depth, time_us = cap.read_frame("take", 0)
    assert ir.shape == depth.shape == (2, 288, 320) and ir.dtype == np.uint16
    assert time_us[1] - time_us[0] == 160  # hardware-synchronised, depth cameras offset by 160 us
    truth = np.load(capture / "truth.npz")
    assert truth["take_points"].shape == (9, 41, 3) and truth["world_from_sensor"].shape == (2, 4, 4)
    assert truth["wand_points"].shape == (80, 1, 3) and truth["gamma"].shape == (3, 3)


def test_calibrate_extract_fuse_evaluate(capture, calib, tmp_path, capsys):
    calibration = SensorCalibration.load(calib)
    assert calibration.names == ["sensor0", "sensor1"] and calibration.gravity["source"] == "gamma"
    report = json.loads((capture.parent / "rep.json").read_text())
    assert report["bundle_adjustment"]["reprojection_rms_px"] < 0.5

    markers = tmp_path / "markers.npz"
    assert main(["sensors", "extract", str(capture), "-o", str(markers)]) == 0
    frames, names, fps = load_markers(markers)
    assert len(frames) == 9 and names == ["sensor0", "sensor1"] and fps == 30.0
    assert all(len(frame) == 2 for frame in frames) and sum(len(o) for o in frames[0]) > 10

    take_path = tmp_path / "take.c3d"
    assert main(["sensors", "fuse", str(capture), "--calib", str(calib), "--markers", str(markers),
                 "-o", str(take_path)]) == 0
    take = read_take(take_path)
    assert take.num_frames == 9 and take.fps == 30.0 and take.labels is None  # a raw, unlabeled cloud
    side = np.load(tmp_path / "take.fusion.npz")
    assert side["confidence"].shape == (9, take.num_points)
    visible = np.isfinite(take.points[..., 0])
    assert np.array_equal(visible, np.isfinite(side["confidence"]))
    assert set(np.unique(side["confidence"][visible])) <= {0.5, 1.0}
    # The take is in core convention: the body stands on the floor (points below it are floor
    # reflections, which the simulator makes and fusion keeps unless --floor-clip).
    heights = take.points[..., 1][visible]
    assert 0.5 < np.median(heights) < 1.3 and heights.max() < 2.2 and np.mean(heights < -0.01) < 0.1

    evaluation = tmp_path / "eval.json"
    capsys.readouterr()
    assert main(["sensors", "evaluate", str(capture), "--calib", str(calib), "--json", str(evaluation)]) == 0
    printed = capsys.readouterr().out
    assert "calibration: rotation" in printed and "fused: recall" in printed
    scores = json.loads(evaluation.read_text())
    assert scores["calibration"]["rotation_deg_max"] < 1.0 and scores["calibration"]["translation_mm_max"] < 30.0
    assert scores["fused"]["recall_seen"] > 0.7 and scores["fused"]["error_mm"]["median"] < 15.0


REPORT_SENSOR_KEYS = {"rotation_error_deg", "translation_error_mm", "residual_3d_rms_mm", "residual_3d_median_mm",
                      "reprojection_rms_px", "depth_rms_mm", "depth_offset_mm", "observations"}


def test_calibrate_json_report(capture, tmp_path, capsys):
    """``calibrate --json``: per sensor the error against the simulator's truth (deg, mm) beside
    its residuals, and the 3D marker residual; ``--report`` is the same option."""
    out, report_path = tmp_path / "calibration.json", tmp_path / "report.json"
    assert main(["sensors", "calibrate", str(capture), "-o", str(out), "--json", str(report_path)]) == 0
    assert "vs the simulator's truth (world)" in capsys.readouterr().out
    report = json.loads(report_path.read_text())
    assert report["truth_known"] is True and report["capture"] == str(capture)
    assert set(report["sensors"]) == {"sensor0", "sensor1"}
    for name, entry in report["sensors"].items():
        assert REPORT_SENSOR_KEYS <= set(entry), (name, sorted(entry))
        assert 0 <= entry["rotation_error_deg"] < 1.0 and 0 <= entry["translation_error_mm"] < 30.0
        assert entry["residual_3d_rms_mm"] < 20.0
    assert 0 < report["residual_3d_rms_mm"] < 20.0 and report["residual_3d_median_mm"] <= report["residual_3d_rms_mm"]
    errors = report["errors_vs_truth"]
    assert errors["frame"] == "world" and errors["gravity_tilt_deg"] < 1.0
    assert errors["sensors"]["sensor1"]["rotation_deg"] == report["sensors"]["sensor1"]["rotation_error_deg"]
    assert errors["wand_marker"]["found"] > 0.8 and errors["wand_marker"]["error_mm"]["median"] < 15.0
    # The old report's keys are all still there (the file is a superset of --report's).
    for key in ("wand_frames", "wand_frames_used", "pairs", "bundle_adjustment", "sensor_heights_m", "seconds"):
        assert key in report
    # The calibration itself never saw the truth: the file is the one --report wrote before.
    assert SensorCalibration.load(out).report["wand_frames"] == report["wand_frames"]
    alias = tmp_path / "alias.json"
    assert main(["sensors", "calibrate", str(capture), "-o", str(tmp_path / "c2.json"), "--report", str(alias)]) == 0
    assert json.loads(alias.read_text())["sensors"].keys() == report["sensors"].keys()


def test_calibrate_report_without_truth_or_floor(capture, tmp_path):
    import shutil

    blind = tmp_path / "blind"
    shutil.copytree(capture, blind, ignore=shutil.ignore_patterns("truth.npz", "take"))
    report_path = tmp_path / "r.json"
    assert main(["sensors", "calibrate", str(blind), "-o", str(tmp_path / "c.json"), "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert report["truth_known"] is False and report["errors_vs_truth"] is None
    assert all(v["rotation_error_deg"] is None and v["translation_error_mm"] is None for v in report["sensors"].values())
    assert report["residual_3d_rms_mm"] > 0
    # No Γ: the world is the reference camera, and the truth is compared there.
    report_path = tmp_path / "nofloor.json"
    assert main(["sensors", "calibrate", str(capture), "-o", str(tmp_path / "c3.json"), "--no-floor",
                 "--json", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    errors = report["errors_vs_truth"]
    assert errors["frame"] == "reference sensor" and errors["gravity_tilt_deg"] is None
    # sensor0 is the reference: exact up to the arccos's resolution (precision.py); its position
    # (metres, ~2 m: rounding ~1e-12 mm) is exact to far below 1e-6 mm.
    assert errors["sensors"]["sensor0"]["rotation_deg"] < SAME_ROTATION_DEG
    assert errors["sensors"]["sensor0"]["translation_mm"] < 1e-6
    assert errors["sensors"]["sensor1"]["rotation_deg"] < 0.2 and errors["sensors"]["sensor1"]["translation_mm"] < 10.0
    assert errors["wand_marker"]["error_mm"]["median"] < 15.0


def test_run_writes_the_fused_take(capture, calib, tmp_path):
    """``run -o take.c3d``: the file holds exactly the clouds the chain fuses, frame by frame;
    ``fuse`` (its older name) writes the same."""
    from noisetail_addon.core.sensors import extract_sequence, fuse_frame

    take_path = tmp_path / "take.c3d"
    assert main(["sensors", "run", str(capture), "--calib", str(calib), "-o", str(take_path)]) == 0
    take = read_take(take_path)
    cap = open_capture(capture)
    calibration = SensorCalibration.load(calib)
    fused = [fuse_frame(obs, calibration) for obs in extract_sequence(cap, "take")]
    assert take.num_frames == len(fused) == 9 and take.fps == 30.0 and take.labels is None
    assert take.num_points == max(len(f) for f in fused)
    for i, frame in enumerate(fused):
        got = take.points[i][np.isfinite(take.points[i]).all(axis=1)]
        assert len(got) == len(frame)
        assert np.abs(got - frame.points).max() < 1e-4  # the C3D's float precision (mm in float32)
    side = np.load(tmp_path / "take.fusion.npz")
    assert np.allclose(side["confidence"][0, :len(fused[0])], fused[0].confidence)
    old = tmp_path / "old.c3d"
    assert main(["sensors", "fuse", str(capture), "--calib", str(calib), "-o", str(old)]) == 0
    assert np.array_equal(read_take(old).points, take.points, equal_nan=True)


def test_run_streams_and_checks_its_target(capture, calib, tmp_path, capsys):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    port = receiver.getsockname()[1]
    try:
        assert main(["sensors", "run", str(capture), "--calib", str(calib), "--stream", f"127.0.0.1:{port}",
                     "--rate", "200", "--frames", "3"]) == 0
        frames = [noisetail_format.decode_frame(receiver.recv(65536)) for _ in range(3)]
    finally:
        receiver.close()
    assert [f.sequence for f in frames] == [0, 1, 2] and all(len(f.points) > 5 for f in frames)
    capsys.readouterr()
    assert main(["sensors", "run", str(capture), "--calib", str(calib), "--stream", "nowhere"]) == 1
    assert "stream: expected HOST:PORT" in capsys.readouterr().err
    assert main(["sensors", "run", str(capture), "--calib", str(calib), "-o", str(tmp_path / "t.c3d"),
                 "--frames", "2"]) == 1
    assert "--frames goes with --stream" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one of -o / --stream is required
        main(["sensors", "run", str(capture), "--calib", str(calib)])


def test_stream_sends_ntlc_datagrams(capture, calib):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    port = receiver.getsockname()[1]
    try:
        assert main(["sensors", "stream", str(capture), "--calib", str(calib), "--to", f"127.0.0.1:{port}",
                     "--rate", "200", "--frames", "4"]) == 0
        frames = [noisetail_format.decode_frame(receiver.recv(65536)) for _ in range(4)]
    finally:
        receiver.close()
    assert [f.sequence for f in frames] == [0, 1, 2, 3]
    assert all(len(f.points) > 5 and f.confidence is not None for f in frames)


def test_live_source_yields_cloud_frames(capture, calib):
    from noisetail_addon.core.sensors.source import ToFCaptureSource

    source = ToFCaptureSource(capture, SensorCalibration.load(calib), rate=500.0)
    source.open()
    got = []
    for _ in range(20):
        got.extend(source.poll(0.05))
        if len(got) >= 3:
            break
    source.close()
    assert len(got) >= 3 and got[0].sequence == 0
    assert got[0].points.shape[1] == 3 and got[0].confidence.shape == (len(got[0].points),)
    assert not source.is_open


def test_cli_errors_name_the_problem(capture, calib, tmp_path, capsys):
    assert main(["sensors", "calibrate", str(tmp_path), "-o", str(tmp_path / "c.json")]) == 1
    assert "capture.json" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    data = json.loads(calib.read_text())
    data["sensors"] = data["sensors"][:1]
    bad.write_text(json.dumps(data))
    assert main(["sensors", "fuse", str(capture), "--calib", str(bad), "-o", str(tmp_path / "t.c3d")]) == 1
    assert "calib" in capsys.readouterr().err
    assert main(["sensors", "simulate", "--sensors", "1", "-o", str(tmp_path / "x")]) == 1
    assert "sensors" in capsys.readouterr().err
    assert main(["sensors", "simulate", "--sensors", "2", "-o", str(capture)]) == 1
    assert "not empty" in capsys.readouterr().err


def test_malformed_capture_files(capture, tmp_path):
    import shutil

    copy = tmp_path / "cap"
    shutil.copytree(capture, copy, ignore=shutil.ignore_patterns("wand", "floor"))
    np.savez(copy / "take" / "000001.npz", ir=np.zeros((2, 10, 10), np.uint16), depth=np.zeros((2, 10, 10), np.uint16))
    np.savez(copy / "take" / "000002.npz", depth=np.zeros((2, 288, 320), np.uint16))
    cap = open_capture(copy)
    with pytest.raises(SensorDataError) as err:
        cap.read_frame("take", 1)
    assert err.value.field == "take/000001.npz: ir"
    with pytest.raises(SensorDataError) as err:
        cap.read_frame("take", 2)
    assert err.value.field == "take/000002.npz: ir" and "missing" in str(err.value)
    with pytest.raises(SensorDataError) as err:
        cap.read_frame("wand", 0)
    assert err.value.field.startswith("wand/")
    meta = json.loads((copy / "capture.json").read_text())
    meta["sensors"][1]["intrinsics"]["fx"] = None
    (copy / "capture.json").write_text(json.dumps(meta))
    with pytest.raises(SensorDataError) as err:
        open_capture(copy)
    assert err.value.field == "capture.json: sensors[1].intrinsics.fx"
