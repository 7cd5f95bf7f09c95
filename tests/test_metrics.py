"""MoCap metrics (training/metrics.py) and the evaluation CLI on a benchset (training/evaluate.py)."""

import json

import numpy as np
import pytest

from training.metrics import format_table, landmark_metrics, metrics_from_errors, rmse3


def offsets_case():
    """Two frames, four landmarks (two markers, two joints) off by known distances (mm)."""
    gt = np.zeros((2, 4, 3))
    pred = gt.copy()
    dist_mm = np.array([[5.0, 20.0, 50.0, 100.0], [0.0, 0.0, 40.0, 8.0]])
    pred[..., 0] = dist_mm / 1000.0
    return pred, gt, dist_mm


def test_rmse_is_root_mean_square_per_frame_then_mean():
    pred, gt, d = offsets_case()
    m = landmark_metrics(pred, gt, num_markers=2)
    expected_rmse = np.mean(np.sqrt((d ** 2).mean(axis=1)))
    assert m["all"]["rmse_mm"] == pytest.approx(expected_rmse)
    assert m["all"]["jpe_mm"] == pytest.approx(d.mean())
    # markers are the first two landmarks, joints the rest
    assert m["markers"]["rmse_mm"] == pytest.approx(np.mean(np.sqrt((d[:, :2] ** 2).mean(1))))
    assert m["joints"]["jpe_mm"] == pytest.approx(d[:, 2:].mean())


def test_pck_thresholds_and_rmse3():
    pred, gt, d = offsets_case()
    m = landmark_metrics(pred, gt, num_markers=2)["all"]
    assert m["pck1"] == pytest.approx(np.mean([(d[i] < 10).mean() for i in range(2)]))  # 10 mm
    assert m["pck3"] == pytest.approx(np.mean([(d[i] < 30).mean() for i in range(2)]))  # 30 mm
    assert m["pck7"] == pytest.approx(np.mean([(d[i] < 70).mean() for i in range(2)]))  # 70 mm
    assert m["rmse3"] == pytest.approx((1 - m["pck3"]) * m["rmse_mm"])
    assert rmse3(50.0, 0.8) == pytest.approx(10.0)


def test_missing_ground_truth_is_left_out():
    pred, gt, d = offsets_case()
    gt[0, 3] = np.nan  # the 100 mm landmark of frame 0 is unknown
    m = landmark_metrics(pred, gt, num_markers=2)["all"]
    assert m["jpe_mm"] == pytest.approx(np.mean([d[0, :3].mean(), d[1].mean()]))
    assert metrics_from_errors(np.full((3, 2), np.nan))["samples"] == 0
    assert "RMSE" in format_table(landmark_metrics(pred, gt, 2))


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        landmark_metrics(np.zeros((2, 3, 3)), np.zeros((2, 4, 3)), 1)


def _need_training_extra(*modules):
    """Skip (with the reason) when the training extra is absent: the corpus and benchset fixtures and the
    evaluate CLI need torch (and onnx)."""
    for name in modules:
        pytest.importorskip(name, reason=f"the training extra is not installed ({name}): pip install -e '.[training]'")


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    """Two clips of random poses in the prepared-corpus format, with a train/val split."""
    _need_training_extra("torch")  # training.synth (its package imports torch)
    from training.synth.motion import RandomPoseSource

    root = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    for i, name in enumerate(("a", "b")):
        frames = RandomPoseSource(16, joint_sigma=0.2).sample(40, rng)
        np.savez(root / f"{name}.npz", poses=frames.poses, trans=frames.trans, betas=frames.betas[0], fps=np.array(30.0),
                 source=np.array("test"), clip_id=np.array(name))
    (root / "splits.json").write_text(json.dumps({"train": ["a"], "val": ["b"], "test": []}))
    return root


@pytest.fixture(scope="module")
def bench_dir(tiny_corpus, tmp_path_factory):
    _need_training_extra("torch")
    from training.data.benchset import build_benchset

    out = tmp_path_factory.mktemp("bench")
    build_benchset(tiny_corpus, out, "paper", frames=24, split="val", layout="cmu41_anatomical")
    return out


def test_evaluate_cli_on_a_benchset(bench_dir, tmp_path, capsys):
    _need_training_extra("torch", "onnx")
    from test_export import randomized_net
    from noisetail_addon.core.body import load_body
    from training.evaluate import main
    from training.export import export_model
    from training.train import resolve_layout

    layout = resolve_layout("cmu41", load_body())
    model = export_model(randomized_net(layout), tmp_path / "m.onnx")
    out = tmp_path / "eval.json"
    assert main(["--model", str(model), "--bench", str(bench_dir), "--json", str(out), "--threads", "1",
                 "--latency-frames", "4"]) == 0
    report = json.loads(out.read_text())
    for group in ("markers", "joints"):
        for key in ("rmse_mm", "jpe_mm", "pck1", "pck3", "pck7"):
            assert np.isfinite(report[group][key])
    assert report["frames"] == 24 and report["preset"] == "paper"
    assert report["inference_ms"]["per_frame_batched"] > 0 and report["inference_ms"]["batch1_median"] > 0
    assert report["landmarks"]["shared"] == len(layout.landmark_labels)
    printed = capsys.readouterr().out
    assert "markers" in printed and "PCK3" in printed
