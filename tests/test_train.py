"""Training (training/train.py): the loss, exact resume, logs, the sample-source hook, bf16 and the
GPU script's CPU smoke path."""

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

from test_metrics import bench_dir, tiny_corpus  # noqa: F401  (module fixtures shared with the evaluate test)
from training.configs import load_config
from training.synth.render_torch import gaussian_profiles, heatmaps_from_profiles
from training.train import (
    BEST, CURVES, LAST, SAMPLE_SOURCES, TRAIN_LOG, VAL_LOG, SynthSource, Trainer, js_divergence, js_from_profiles,
    landmark_loss, make_synth_source, register_source, welsch,
)


def smoke(**overrides):
    return load_config("smoke", overrides)


def naive_js(p, q):
    m = 0.5 * (p + q)
    kl = lambda a, b: torch.where(a > 0, a * torch.log(a / b), torch.zeros_like(a)).sum((-2, -1))  # noqa: E731
    return 0.5 * kl(p, m) + 0.5 * kl(q, m)


def test_js_divergence_forms_agree():
    torch.manual_seed(0)
    res = 24
    gx, gy = gaussian_profiles(torch.rand(3, 2, 4, 2) * res, res, 1.0)
    p = heatmaps_from_profiles(gx, gy)
    logits = torch.randn(3, 2, 4, res, res) * 3
    log_q = torch.log_softmax(logits.flatten(-2), -1).view(logits.shape)
    q = log_q.exp()
    ref = naive_js(p, q)
    assert torch.allclose(js_divergence(logits, p), ref, atol=1e-5)
    assert torch.allclose(js_from_profiles(log_q, q, gx, gy), ref, atol=1e-5)
    assert (ref <= math.log(2) + 1e-6).all() and (ref >= 0).all()
    same = torch.log(p.clamp(min=1e-30))
    assert js_divergence(same, p).abs().max() < 1e-5  # identical distributions


def test_js_gradients_stay_finite_for_saturated_heatmaps():
    """Very peaked predictions underflow to exact zeros in the target's empty tail."""
    res = 16
    gx, gy = gaussian_profiles(torch.tensor([[3.2, 4.7]]), res, 1.0)
    logits = torch.zeros(1, res, res)
    logits[0, 12, 12] = 200.0  # far from the target, every other pixel's probability is 0 in float32
    logits.requires_grad_(True)
    log_q = torch.log_softmax(logits.flatten(-2), -1).view(logits.shape)
    js = js_from_profiles(log_q, log_q.exp(), gx, gy) + js_divergence(logits, heatmaps_from_profiles(gx, gy))
    js.sum().backward()
    assert torch.isfinite(js).all() and torch.isfinite(logits.grad).all()
    assert js[0].item() == pytest.approx(2 * math.log(2), abs=1e-3)  # disjoint supports


def test_welsch():
    a = torch.zeros(1, 3)
    assert welsch(a, a, 0.05).item() == 0.0
    b = torch.tensor([[0.05, 0.0, 0.0]])
    assert welsch(b, a, 0.05).item() == pytest.approx(1 - math.exp(-0.5))
    assert welsch(b * 100, a, 0.05).item() == pytest.approx(1.0)


def test_loss_uses_per_sample_weights():
    cfg = smoke()
    from noisetail_addon.core.body import load_body
    from training.train import resolve_layout
    from training.models import ModelSpec, build_model, model_config

    body = load_body()
    layout = resolve_layout("cmu41", body)
    source = make_synth_source(cfg, body, layout, torch.device("cpu"), 0)
    batch = source.sample(3)
    net = build_model(ModelSpec(model_config("tiny"), layout.landmark_labels, layout.num_markers, "t")).train()
    out = net(batch.depth)
    base, parts = landmark_loss(out, batch, cfg.loss)
    assert parts["js"] > 0 and parts["welsch"] > 0
    batch.weights = torch.tensor([2.0, 2.0, 2.0])
    assert landmark_loss(out, batch, cfg.loss)[0].item() == pytest.approx(2 * base.item(), rel=1e-6)
    batch.weights = torch.tensor([1.0, 0.0, 0.0])
    one = landmark_loss(out, batch, cfg.loss)[0].item()
    batch.weights = torch.tensor([0.0, 1.0, 1.0])
    assert one + landmark_loss(out, batch, cfg.loss)[0].item() == pytest.approx(base.item(), rel=1e-5)
    # the dense reference JS gives the same loss as the separable one
    dense = dict(out, log_probs=None)
    batch.weights = torch.ones(3)
    assert landmark_loss(dense, batch, cfg.loss)[0].item() == pytest.approx(base.item(), rel=1e-4)


def _weights(trainer):
    return {k: v.detach().clone() for k, v in trainer.net.state_dict().items()}


def test_resume_is_exact(tmp_path):
    # 4 steps straight vs 2 + 2 resumed; an epoch (4 steps) ends in both, so the schedule and a
    # validation pass (which must not touch any generator) happen along the way.
    straight = Trainer(smoke(max_steps=4, plots=False), tmp_path / "a", progress=False)
    straight.run()
    first = Trainer(smoke(max_steps=2, plots=False), tmp_path / "b", progress=False)
    first.run()
    assert (tmp_path / "b" / LAST).exists()
    resumed = Trainer(smoke(max_steps=4, plots=False), tmp_path / "b", resume=True, progress=False)
    assert resumed.step == 2 and resumed.samples_seen == 8
    resumed.run()
    assert resumed.step == straight.step == 4 and resumed.epoch == straight.epoch == 1
    a, b = _weights(straight), _weights(resumed)
    for key in a:
        assert torch.allclose(a[key].float(), b[key].float(), atol=1e-6, rtol=0), key
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    for key in sa:
        assert torch.allclose(sa[key]["exp_avg"], sb[key]["exp_avg"], atol=1e-6, rtol=0)
    assert straight.scheduler.state_dict() == resumed.scheduler.state_dict()
    assert straight.optimizer.param_groups[0]["lr"] == resumed.optimizer.param_groups[0]["lr"]
    # the sample stream continues identically
    na, nb = straight.source.sample(2), resumed.source.sample(2)
    assert torch.equal(na.depth, nb.depth)


def test_run_writes_logs_checkpoints_and_schedule(tmp_path):
    cfg = smoke(max_steps=None, epochs=3, epoch_samples=8, lr_step_epochs=1, lr_gamma=0.5)
    trainer = Trainer(cfg, tmp_path, progress=False)
    summary = trainer.run()
    assert summary["steps"] == cfg.total_steps == 6
    for name in (LAST, BEST, TRAIN_LOG, VAL_LOG, CURVES, "summary.json"):
        assert (tmp_path / name).exists(), name
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(cfg.lr * 0.5 ** 3)
    ckpt = torch.load(tmp_path / LAST, weights_only=False)
    for key in ("model", "optimizer", "scheduler", "ranks", "samples_seen", "model_spec", "config"):
        assert key in ckpt
    assert set(ckpt["ranks"][0]["rng"]) >= {"python", "numpy", "torch"}
    rows = (tmp_path / VAL_LOG).read_text().splitlines()
    assert len(rows) == 1 + 3 and "all_rmse3" in rows[0]  # one validation per epoch
    assert np.isfinite(summary["best"]["rmse3"])


def test_pluggable_source_and_bf16(tmp_path):
    calls = []

    def factory(cfg, body, layout, device, seed):
        inner = make_synth_source(cfg, body, layout, device, seed)

        class Counting(SynthSource):
            def sample(self, batch_size, timings=None):
                calls.append(batch_size)
                batch = super().sample(batch_size, timings)
                batch.weights = torch.full_like(batch.weights, 0.5)  # the relevance-weight hook
                return batch

        return Counting(inner.synth)

    register_source("counting", factory)
    try:
        trainer = Trainer(smoke(max_steps=2, amp="bf16", plots=False, **{"source.kind": "counting"}), tmp_path,
                          progress=False)
        summary = trainer.run()
    finally:
        SAMPLE_SOURCES.pop("counting")
    assert calls == [4, 4]
    assert all(np.isfinite(h["loss"]) for h in trainer.history) and summary["amp"] == "bf16"


def test_gpu_train_smoke_on_cpu(tmp_path, tiny_corpus, bench_dir):
    """The GPU script's whole path (corpus, training, export, parity, ONNX evaluation, cards) on the CPU."""
    from training.gpu_train import main

    assert main(["--out", str(tmp_path), "--smoke", "--corpus", str(tiny_corpus), "--val-bench", str(bench_dir),
                 "--eval-frames", "8"]) == 0
    report = json.loads((tmp_path / "gpu_train.json").read_text())
    assert set(report["runs"]) == {"gpu_realtime", "gpu_paper"}
    for name in ("gpu_realtime", "gpu_paper"):
        assert (tmp_path / f"{name}.onnx").exists() and (tmp_path / f"{name}_MODEL_CARD.md").exists()
        assert (tmp_path / name / CURVES).exists() and (tmp_path / name / TRAIN_LOG).exists()
        assert report["runs"][name]["parity_max_abs"] <= 1e-4
        assert np.isfinite(report["runs"][name]["evaluation"]["joints"]["rmse_mm"])
        assert report["runs"][name]["summary"]["corpus"] == str(tiny_corpus)


def test_flat_landmarks_names_dead_channels():
    """A landmark predicted at one fixed point over all frames is a dead heatmap channel."""
    from training.train import flat_landmarks

    rng = np.random.default_rng(0)
    pred = rng.uniform(0.2, 0.8, (32, 3, 3))
    pred[:, 1] = 0.5  # uniform softmax: the centre of mass sits at the cube centre
    assert flat_landmarks(pred, ["LANK", "RANK", "C7"]) == ["RANK"]
    assert flat_landmarks(pred[:, [0, 2]], ["LANK", "C7"]) == []


def test_realtime_head_has_no_relu():
    """The shipped preset keeps the head linear (the paper's ReLU head lost channels to dead units)."""
    from training.models import MODEL_PRESETS

    assert MODEL_PRESETS["realtime"].head_relu is False and MODEL_PRESETS["paper"].head_relu is True
