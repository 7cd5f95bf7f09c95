"""solve_take end to end: labeled and model modes, cancellation / Ctrl-C partial results, result
files, preview, the CLI functions, and a labeled solve of the first frames of CMU 01_01."""

import argparse
import json
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.evaluate_real import add_evaluate_real_parser, evaluate_real
from noisetail_addon.core.fit.prior import GaussianPosePrior
from noisetail_addon.core.fit.synthetic import model_noise, smooth_motion
from noisetail_addon.core.io.take import MarkerTake
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout
from noisetail_addon.core.pipeline import SolveError, SolveOptions, SolveResult, add_solve_parser, solve_take, write_preview

EXAMPLE_C3D = Path(__file__).resolve().parents[1] / "noisetail_addon" / "assets" / "examples" / "cmu_01_01_10s.c3d"

FAST = dict(shape_frames=10, lanes=4, warm_stage1=2, warm_stage2=3)


@pytest.fixture(scope="module")
def scene():
    body = load_body()
    layout = load_layout("cmu41_anatomical", body)
    marks = LayoutLandmarks(body, layout)
    rng = np.random.default_rng(0)
    poses, trans = smooth_motion(GaussianPosePrior.isotropic(0.3), 60, 60.0, rng, pose_scale=0.5)
    betas = rng.normal(0, 1, body.num_betas)
    landmarks = marks(betas, poses, trans)
    noisy, _, _ = model_noise(landmarks, rng, sigma_range=(0.001, 0.003), outlier_prob=0.01, num_markers=41)
    markers = noisy[:, :layout.num_markers].copy()
    markers[5, :30] = np.nan  # too few markers in frame 5
    valid = np.ones(60, dtype=bool)
    valid[7] = False
    markers[7] = np.nan
    take = MarkerTake(points=markers, fps=60.0, valid=valid, labels=layout.marker_labels, source_path="synthetic")
    return SimpleNamespace(body=body, layout=layout, marks=marks, poses=poses, trans=trans, betas=betas,
                           landmarks=landmarks, noisy=noisy, take=take)


def test_labeled_solve_end_to_end(scene, tmp_path):
    seen = []
    result = solve_take(scene.take, None, scene.body, scene.layout, options=SolveOptions(**FAST),
                        progress=lambda done, total: seen.append((done, total)))
    assert result.poses.shape == (60, 24, 3) and result.trans.shape == (60, 3) and result.betas.shape == (16,)
    assert result.mocap_framerate == 60.0 and result.landmarks.shape == (60, 65, 3)
    assert result.status[5] == "too_few_landmarks" and result.status[7] == "invalid_frame"
    assert result.solved.sum() == 58 and seen[-1] == (58, 58)
    assert np.isfinite(result.poses).all()  # unsolved frames hold a neighbour's pose
    joints = scene.body.forward(result.betas, result.poses, result.trans).joints
    truth = scene.body.forward(scene.betas, scene.poses, scene.trans).joints
    assert np.median(np.linalg.norm(joints - truth, axis=-1)[result.solved]) < 0.01
    report = result.report
    assert report["frames_solved"] == 58 and report["frames_skipped"] == {"invalid_frame": 1, "too_few_landmarks": 1}
    assert report["residual_median_mm"] < 5 and report["fit_ms_per_frame"] > 0 and not report["partial"]
    path = tmp_path / "solved.npz"
    result.save(path)
    again = SolveResult.load(path)
    np.testing.assert_allclose(again.poses, result.poses, atol=1e-6)
    assert list(again.status) == list(result.status) and again.report["frames_solved"] == 58
    with np.load(path) as data:  # AMASS-style keys
        assert {"poses", "trans", "betas", "mocap_framerate"} <= set(data.files)
    picks = write_preview(result, tmp_path / "preview.png", body=scene.body, count=3, panel_size=120)
    assert len(picks) == 3 and (tmp_path / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cancel_and_ctrl_c_keep_a_partial_result(scene, tmp_path):
    cancel = threading.Event()
    result = solve_take(scene.take, None, scene.body, scene.layout, options=SolveOptions(**FAST),
                        progress=lambda done, total: cancel.set(), cancel=cancel)
    solved = result.solved.sum()
    assert 0 < solved < 58 and (result.status == "cancelled").sum() == 58 - solved
    assert result.report["cancelled"] and result.report["partial"]
    result.save(tmp_path / "partial.npz")

    def interrupt(done, total):
        raise KeyboardInterrupt

    result = solve_take(scene.take, None, scene.body, scene.layout, options=SolveOptions(interruptible=True, **FAST),
                        progress=interrupt)
    assert result.report["interrupted"] and 0 < result.solved.sum() < 58
    with pytest.raises(KeyboardInterrupt):
        solve_take(scene.take, None, scene.body, scene.layout, options=SolveOptions(**FAST), progress=interrupt)


def test_model_mode_uses_predictions_and_seeds_sigma(scene):
    class FakeModel:
        """Returns the noisy landmarks of the frames it is given (valid frames, in order)."""
        labels = scene.layout.landmark_labels
        metadata = SimpleNamespace(layout=scene.layout)

        def __init__(self):
            self.rows = list(np.flatnonzero(scene.take.valid[:40]))

        def predict(self, clouds):
            index, self.rows = self.rows[:len(clouds)], self.rows[len(clouds):]
            np.testing.assert_array_equal(np.isnan(clouds), np.isnan(scene.take.points[index]))
            return SimpleNamespace(positions=scene.noisy[index], confidence=np.full((len(index), 65), 0.9),
                                   sigma_rms=np.full((len(index), 65), 0.004))

    unlabeled = MarkerTake(points=scene.take.points, fps=60.0, valid=scene.take.valid, labels=None)
    # The network-only solve (the tracking solve's --no-track): the model's landmarks are fitted.
    result = solve_take(unlabeled, FakeModel(), scene.body, None, frames="0:40",
                        options=SolveOptions(**FAST, track=False))
    assert result.report["mode"] == "model" and result.confidences is not None
    assert result.solved.sum() == 39  # frame 7 is invalid; frame 5 has every landmark from the model
    with pytest.raises(SolveError, match="landmark model"):
        solve_take(unlabeled, None, scene.body, scene.layout)


def _cli(argv):
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command")
    add_solve_parser(commands)
    add_evaluate_real_parser(commands)
    args = parser.parse_args(argv)
    return args.run(args)


def test_cli_names_a_bad_model_file(capsys, tmp_path):
    assert _cli(["solve", str(tmp_path / "x.c3d"), "--model", str(tmp_path / "missing.onnx")]) == 2
    assert "missing.onnx: landmark model not found" in capsys.readouterr().err
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    assert _cli(["evaluate-real", str(tmp_path / "x.c3d"), "--model", str(junk)]) == 2
    assert "junk.onnx: not a usable landmark model" in capsys.readouterr().err


def test_cli_solves_raw_clouds_with_the_shipped_model(tmp_path):
    """No --model and no --labeled: the shipped default model labels the example's raw clouds."""
    out, report = tmp_path / "s.npz", tmp_path / "s.json"
    rc = _cli(["solve", str(EXAMPLE_C3D), "--frames", "0:8", "-o", str(out), "--json", str(report), "--quiet"])
    assert rc == 0
    data = json.loads(report.read_text())
    # 8 frames are too few to calibrate a subject (the tracking solve then keeps the layout).
    assert data["mode"] == "tracked" and data["frames_solved"] == 8
    assert data["tracking"]["frames_holding"] == 8
    rc = _cli(["solve", str(EXAMPLE_C3D), "--frames", "0:8", "-o", str(out), "--json", str(report), "--quiet",
               "--no-track"])
    assert rc == 0 and json.loads(report.read_text())["mode"] == "model"


def test_solve_labeled_first_frames_of_01_01(c3d_01_01, tmp_path, capsys):
    out, report = tmp_path / "s.npz", tmp_path / "s.json"
    rc = _cli(["solve", str(c3d_01_01), "--labeled", "--frames", "0:60", "-o", str(out), "--json", str(report),
               "--bvh", str(tmp_path / "s.bvh"), "--preview", str(tmp_path / "s.png"),
               "--amass", str(tmp_path / "amass.npz"), "--quiet"])
    assert rc == 0
    data = json.loads(report.read_text())
    assert data["frames_solved"] == 60 and data["mode"] == "labeled"
    assert data["residual_median_mm"] < 60  # the shipped cmu41 layout is calibrated on this take: a few mm
    result = SolveResult.load(out)
    assert result.mocap_framerate == 120.0 and np.all(np.diff(result.frames) == 1)  # the file's own frame numbers
    assert (tmp_path / "s.bvh").exists() and (tmp_path / "s.png").exists()
    with np.load(tmp_path / "amass.npz") as amass:  # AMASS convention: Z up, (F, 72) poses
        assert amass["poses"].shape == (60, 72) and float(amass["mocap_framerate"]) == 120.0
        pelvis_rest = load_body(str(result.body_path) or None).rest_joints(result.betas)[0, 0]
        pelvis_height_core = result.trans[:, 1] + pelvis_rest[1]  # Y up in NoiseTail's result
        np.testing.assert_allclose(amass["trans"][:, 2] + pelvis_rest[2], pelvis_height_core, atol=1e-5)


def test_evaluate_real_labeled_on_01_01(c3d_01_01):
    report = evaluate_real(c3d_01_01, labeled=True, corrupt="paper", frames="0:60",
                           options=SolveOptions(**FAST), seed=1)
    assert report["frames_solved"] == 60 and report["markers_matched"] == 41
    assert report["all_recorded"]["rmse_mm"] < 80 and 0 < report["all_recorded"]["pck30mm"] <= 100
    assert report["hidden_by_corruption"]["samples"] > 0
