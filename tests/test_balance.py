"""Balanced regression (training/balance, training/ablate.py): relevance, anchors and latent
oversampling, the balanced source, Balanced MSE, the tail benchmark and an ablation smoke run."""

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

from test_metrics import bench_dir, tiny_corpus  # noqa: F401  (module fixtures: a two-clip corpus, a val benchset)
from noisetail_addon.core.body import load_body
from noisetail_addon.core.fit.prior import BODY_JOINTS
from training.balance.anchors import anchor_mask, anchor_threshold, lerp, sample_latents, slerp
from training.balance.bmse import BalancedMSE, bmc_loss
from training.balance.relevance import (
    RHO_MAX, RelevanceTable, compute_relevance, full_body_pose, reconstruction_error, relevance_from_error,
)
from training.configs import load_config
from training.train import LAST, Trainer, landmark_loss

# Tiny corpus: 40 random poses per clip, so tail anchors are set lower than the shipped k = 2 to get a few.
TEST_ANCHOR_K = 1.0


@pytest.fixture(scope="module")
def body():
    return load_body()


@pytest.fixture(scope="module")
def prior_path(tiny_corpus, tmp_path_factory):
    """A small RVPoser trained for a few steps (a real VAE; its accuracy does not matter here)."""
    from training.prior.rvposer import RVPoserConfig, TrainConfig, corpus_poses, train_rvposer

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("rvposer")
    train = corpus_poses(tiny_corpus, "train", fps=30.0, mirror=False)
    val = corpus_poses(tiny_corpus, "val", fps=30.0, mirror=False)
    train_rvposer(train, val, out, model_cfg=RVPoserConfig(hidden=32),
                  train_cfg=TrainConfig(steps=4, batch_size=16, warmup_steps=1, log_every=2, val_every=4,
                                        checkpoint_every=4), progress=False)
    return out / "best.pt"


@pytest.fixture(scope="module")
def prior(prior_path):
    from training.prior.rvposer import load_rvposer

    return load_rvposer(prior_path)


@pytest.fixture(scope="module")
def relevance_paths(tiny_corpus, prior, prior_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("relevance")
    train = compute_relevance(tiny_corpus, prior, split="train", prior_path=str(prior_path))
    val = compute_relevance(tiny_corpus, prior, split="val", sigma=train.sigma, prior_path=str(prior_path))
    return train.save(out / "train.npz"), val.save(out / "val.npz")


def smoke(**overrides):
    return load_config("smoke", overrides)


# ------------------------------------------------------------------------------------ relevance
def test_rho_formula_and_clamp():
    eps = np.array([0.0, 0.5, 1.0, 50.0])
    rho = relevance_from_error(eps, sigma=0.5)
    assert rho[:3] == pytest.approx([2.0, 1 + math.e, 1 + math.e ** 2])
    assert rho[3] == RHO_MAX
    assert torch.allclose(relevance_from_error(torch.tensor(eps), 0.5), torch.tensor(rho))
    assert relevance_from_error(np.array([1.0]), 1.0, rho_max=2.5)[0] == 2.5
    with pytest.raises(ValueError):
        relevance_from_error(eps, 0.0)


def test_reconstruction_error_is_normalized_joint_rmse(tiny_corpus, prior, body):
    from training.prior.rvposer import joints_from_body_pose
    from training.synth.motion import MotionSource

    poses = MotionSource(tiny_corpus, split="train").poses[:5]
    rec = reconstruction_error(prior, full_body_pose(poses), body)
    with torch.no_grad():
        pose = torch.as_tensor(poses[:, BODY_JOINTS])
        joints = joints_from_body_pose(pose, body).numpy()
        again = joints_from_body_pose(prior.decode(prior.encode_mean(pose)), body).numpy()
    rmse = np.sqrt(((joints - again) ** 2).sum(-1).mean(-1))
    diagonal = np.linalg.norm(joints.max(1) - joints.min(1), axis=-1)
    assert rec.epsilon.numpy() == pytest.approx(rmse / diagonal, rel=1e-5)
    assert (rec.epsilon > 0).all() and rec.latent.shape == (5, prior.config.latent_dim)


def test_relevance_table_round_trip_and_lookup(relevance_paths):
    table = RelevanceTable.load(relevance_paths[0])
    assert len(table) == 40 and table.meta["split"] == "train"
    assert table.sigma == pytest.approx(float(table.epsilon.mean()), rel=1e-5)  # sigma: mean epsilon
    assert table.rho == pytest.approx(relevance_from_error(table.epsilon, table.sigma), rel=1e-5)
    rows = table.lookup(table.files, np.zeros(3, np.int64), np.array([0, 7, 39]))
    assert list(table.frame[rows]) == [0, 7, 39]
    # a table at a lower rate answers with the nearest frame it holds
    every_other = RelevanceTable(table.files, table.clip[::2], table.frame[::2], table.epsilon[::2], table.rho[::2],
                                 table.latent[::2], table.sigma, meta=table.meta)
    assert list(every_other.frame[every_other.lookup(table.files, np.zeros(3, np.int64), np.array([3, 4, 39]))]) == [2, 4, 38]
    with pytest.raises(KeyError):
        table.lookup(np.array(["missing.npz"]), np.zeros(1, np.int64), np.zeros(1, np.int64))


def test_relevance_cli_writes_table_and_pictures(tiny_corpus, prior_path, tmp_path):
    from training.balance.__main__ import main

    out = tmp_path / "rel.npz"
    assert main(["relevance", "--corpus", str(tiny_corpus), "--prior", str(prior_path), "--out", str(out),
                 "--split", "val", "--fps", "15"]) == 0
    table = RelevanceTable.load(out)
    assert len(table) == 20 and table.meta["fps"] == 15.0  # every second frame of the 30 fps clip
    assert (tmp_path / "rel_hist.png").stat().st_size > 1000 and (tmp_path / "rel_sheet.png").stat().st_size > 1000


# ------------------------------------------------------------------------------------ anchors
def test_anchor_threshold():
    rho = np.r_[np.full(99, 3.0), 100.0]
    assert anchor_threshold(rho, 2.0) == pytest.approx(rho.mean() + 2 * rho.std())
    assert np.flatnonzero(anchor_mask(rho, 2.0)).tolist() == [99]
    assert not anchor_mask(rho, 20.0).any()
    assert anchor_mask(rho, -1.0).all()


def test_slerp_properties():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(4, 8)), rng.normal(size=(4, 8)) * 3
    assert np.allclose(slerp(p, q, np.zeros(4)), p) and np.allclose(slerp(p, q, np.ones(4)), q)
    b = np.array([0.25, 0.5, 0.75, 0.1])
    mid = slerp(p, q, b)
    # the norm interpolates linearly, the direction along the great circle (angle to p = b * omega)
    assert np.linalg.norm(mid, axis=1) == pytest.approx((1 - b) * np.linalg.norm(p, axis=1) + b * np.linalg.norm(q, axis=1))
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)  # noqa: E731
    omega = np.arccos((unit(p) * unit(q)).sum(1))
    assert np.arccos(np.clip((unit(mid) * unit(p)).sum(1), -1, 1)) == pytest.approx(b * omega, rel=1e-6)
    # a linear blend of equal-norm latents cuts inside the shell, slerp stays on it
    r = unit(q) * np.linalg.norm(p, axis=1, keepdims=True)
    half = np.full(4, 0.5)
    assert np.linalg.norm(slerp(p, r, half), axis=1) == pytest.approx(np.linalg.norm(p, axis=1))
    assert (np.linalg.norm(lerp(p, r, half), axis=1) < np.linalg.norm(p, axis=1) - 1e-3).all()
    assert np.allclose(slerp(p, p, half), p)  # no angle: no NaN


def test_sample_latents_methods():
    anchors = np.random.default_rng(1).normal(size=(5, 6)).astype(np.float32)
    # s = 0 and b = 0: every sample is exactly its first anchor
    z = sample_latents(anchors, 50, "slerp", np.random.default_rng(2), s=0.0, blend_max=0.0)
    assert all(any(np.array_equal(row, a) for a in anchors) for row in z)
    # b = 1: the second anchor, never the first (i != j)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    at_first = sample_latents(anchors, 200, "lerp", rng_a, s=0.0, blend_max=0.0)
    at_second = sample_latents(anchors, 200, "lerp", rng_b, s=0.0, blend_max=1.0)
    assert z.dtype == np.float32 and not any(np.allclose(a, b) for a, b in zip(at_first, at_second))
    assert sample_latents(anchors, 7, "slerp", np.random.default_rng(4)).shape == (7, 6)
    random = sample_latents(anchors, 4000, "random", np.random.default_rng(5))
    assert abs(random.mean()) < 0.05 and abs(random.std() - 1) < 0.05
    with pytest.raises(ValueError):
        sample_latents(anchors[:1], 3, "slerp", np.random.default_rng(0))
    with pytest.raises(ValueError):
        sample_latents(anchors, 3, "cubic", np.random.default_rng(0))


# ------------------------------------------------------------------------------------ source
def balanced_cfg(tiny_corpus, relevance_paths, prior_path, **balance):
    settings = {"relevance": str(relevance_paths[0]), "prior": str(prior_path), "anchor_k": TEST_ANCHOR_K,
                "weights": True, "oversample_share": 0.25, "method": "slerp", **balance}
    return smoke(**{"source.kind": "balanced", "source.corpus": str(tiny_corpus), "source.balance": settings})


def make_source(cfg, body):
    from training.balance.source import make_balanced_source
    from training.train import resolve_layout

    return make_balanced_source(cfg, body, resolve_layout(cfg.layout, body), torch.device("cpu"), seed=0)


def test_source_excludes_anchors_and_carries_weights(tiny_corpus, relevance_paths, prior_path, body):
    source = make_source(balanced_cfg(tiny_corpus, relevance_paths, prior_path, oversample_weight="rho"), body)
    table = RelevanceTable.load(relevance_paths[0])
    anchors = np.flatnonzero(anchor_mask(table.rho, TEST_ANCHOR_K))
    assert len(anchors) >= 2 and len(source.anchor_latents) == len(anchors)
    assert source.describe()["excluded_anchor_frames"] == len(anchors)
    frames = source.frames(400)
    real = frames.frame >= 0
    assert real.sum() == 300 and (frames.frame[~real] == -1).all()  # a quarter oversampled
    assert not set(frames.frame[real]) & set(table.frame[anchors])  # no anchor frame is ever drawn
    assert frames.weights[real] == pytest.approx(table.rho[frames.frame[real]])
    # oversampled poses: decoded body joints, root and translation of a real non-anchor frame
    motion = source.motion
    donors = [np.flatnonzero((motion.trans == t).all(1)) for t in frames.trans[~real]]
    assert all(len(d) and not set(d) & set(anchors) for d in donors)
    assert all(np.array_equal(frames.poses[~real][k, 0], motion.poses[d[0], 0]) for k, d in enumerate(donors))
    own = reconstruction_error(source.prior, full_body_pose(frames.poses[~real]), body).epsilon.numpy()
    assert frames.weights[~real] == pytest.approx(relevance_from_error(own, table.sigma), rel=1e-5)  # their own rho
    # the weights reach the batch
    state = source.state_dict()
    expected = source.frames(8).weights
    source.load_state_dict(state)
    batch = source.sample(8)
    assert torch.equal(batch.weights, torch.as_tensor(expected))
    # by default a generated pose weighs the mean rho of the frames drawn from
    mean = make_source(balanced_cfg(tiny_corpus, relevance_paths, prior_path), body)
    generated = mean.frames(40)
    pool_rho = table.rho[~anchor_mask(table.rho, TEST_ANCHOR_K)].mean()
    assert generated.weights[generated.frame == -1] == pytest.approx(np.full(10, pool_rho), rel=1e-5)
    # without relevance weighting everything weighs 1
    plain = make_source(balanced_cfg(tiny_corpus, relevance_paths, prior_path, weights=False), body)
    assert (plain.frames(40).weights == 1).all()


def test_source_mixes_calibration_poses_under_relevance_weights(tiny_corpus, relevance_paths, prior_path, body):
    """source.calibration_share with the balanced source: the relevance draw is made from the corpus,
    then a share of the drawn frames become calibration poses, weighted as the pool's mean rho."""
    cfg = balanced_cfg(tiny_corpus, relevance_paths, prior_path, oversample_share=0.0)
    cfg.source.calibration_share = 0.5
    source = make_source(cfg, body)
    assert source.calibration is not None
    frames = source.frames(400)
    replaced = frames.frame == -1
    assert 0.4 < replaced.mean() < 0.6
    assert (np.abs(frames.poses[replaced][:, 0, [0, 2]]) == 0).all()  # upright calibration roots
    table = RelevanceTable.load(relevance_paths[0])
    assert frames.weights[~replaced] == pytest.approx(table.rho[frames.frame[~replaced]])
    assert frames.weights[replaced] == pytest.approx(np.full(int(replaced.sum()), source.pool_mean_rho))


def test_source_resume_is_exact(tiny_corpus, relevance_paths, prior_path, body):
    cfg = balanced_cfg(tiny_corpus, relevance_paths, prior_path, method="lerp")
    straight = make_source(cfg, body)
    straight.sample(4)
    second = straight.sample(4)
    first = make_source(cfg, body)
    first.sample(4)
    resumed = make_source(cfg, body)
    resumed.load_state_dict(first.state_dict())
    again = resumed.sample(4)
    for name in ("depth", "weights", "poses", "trans", "frame"):
        assert torch.equal(getattr(second, name), getattr(again, name)), name


def test_trainer_resume_is_exact_with_balanced_source_and_bmse(tiny_corpus, relevance_paths, prior_path, tmp_path):
    def cfg(steps):
        base = balanced_cfg(tiny_corpus, relevance_paths, prior_path)
        return load_config(base, {"max_steps": steps, "plots": False, "loss.bmse_weight": 1.0, "val.frames": 4})

    straight = Trainer(cfg(3), tmp_path / "a", progress=False)
    straight.run()
    Trainer(cfg(2), tmp_path / "b", progress=False).run()
    resumed = Trainer(cfg(3), tmp_path / "b", resume=True, progress=False)
    assert resumed.step == 2
    resumed.run()
    for key, value in straight.net.state_dict().items():
        assert torch.allclose(value.float(), resumed.net.state_dict()[key].float(), atol=1e-6, rtol=0), key
    assert float(straight.bmse.noise_sigma.detach()) == float(resumed.bmse.noise_sigma.detach())
    assert torch.equal(straight.source.sample(2).weights, resumed.source.sample(2).weights)


# ------------------------------------------------------------------------------------ BMSE
def test_bmc_loss_matches_hand_computation():
    pred = torch.tensor([[[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]]])
    target = torch.tensor([[[0.0, 1.0, 0.0]], [[1.0, 0.0, 2.0]]])
    sigma = 0.8
    d2 = np.array([[1.0, 5.0], [2.0, 4.0]])  # |pred_i - target_j|^2
    logits = -d2 / (2 * sigma ** 2)
    ce = np.mean([np.log(np.exp(logits[i]).sum()) - logits[i, i] for i in range(2)])
    assert bmc_loss(pred, target, torch.tensor(sigma ** 2)).item() == pytest.approx(ce * 2 * sigma ** 2, rel=1e-6)
    # markers are left out with landmarks="joints"
    module = BalancedMSE(sigma, "joints")
    with_marker = torch.cat([torch.randn(2, 3, 3), pred], 1), torch.cat([torch.randn(2, 3, 3), target], 1)
    assert module(*with_marker, num_markers=3).item() == pytest.approx(ce * 2 * sigma ** 2, rel=1e-6)
    loss = module(pred, target)
    loss.backward()
    assert module.noise_sigma.grad is not None and module.noise_sigma.grad.abs() > 0


def test_bmse_sigma_is_trained_and_checkpointed(tmp_path):
    cfg = smoke(max_steps=2, plots=False, **{"loss.bmse_weight": 1.0, "loss.bmse_init_sigma": 0.3})
    trainer = Trainer(cfg, tmp_path, progress=False)
    assert len(trainer.optimizer.param_groups) == 2
    trainer.run()
    sigma = float(trainer.bmse.noise_sigma.detach())
    assert sigma != pytest.approx(0.3, abs=1e-6)
    assert {"bmse", "bmse_sigma"} <= set(trainer.history[-1])
    ckpt = torch.load(tmp_path / LAST, weights_only=False)
    assert float(ckpt["bmse"]["noise_sigma"]) == pytest.approx(sigma)
    resumed = Trainer(smoke(max_steps=2, plots=False, **{"loss.bmse_weight": 1.0}), tmp_path, resume=True,
                      progress=False)
    assert float(resumed.bmse.noise_sigma.detach()) == pytest.approx(sigma)
    # the loss adds bmse_weight x BMC to the paper's loss
    batch = trainer.source.sample(4)
    out = trainer.net(batch.depth)
    plain, _ = landmark_loss(out, batch, cfg.loss)
    total, parts = landmark_loss(out, batch, cfg.loss, trainer.bmse)
    assert total.item() == pytest.approx(plain.item() + parts["bmse"], rel=1e-5)
    assert Trainer(smoke(max_steps=1), tmp_path / "plain", progress=False).bmse is None  # off by default


# ------------------------------------------------------------------------------------ tail benchmark
def test_tail_bench_is_a_benchset_of_the_highest_relevance_frames(tiny_corpus, relevance_paths, tmp_path, body):
    from test_export import randomized_net
    from training.balance.tail_bench import build_tail_bench
    from training.evaluate import evaluate
    from training.export import export_model
    from training.train import resolve_layout

    out = tmp_path / "tail"
    meta = build_tail_bench(tiny_corpus, relevance_paths[1], out, "paper", frames=6, split="val",
                            layout="cmu41_anatomical")
    table = RelevanceTable.load(relevance_paths[1])
    top = sorted(int(f) for f in table.frame[np.argsort(-table.epsilon)[:6]])
    from training.data.benchset import load_benchset

    bench_meta, arrays = load_benchset(out)
    assert meta["frames"] == 6 and sorted(arrays["frame_ids"].tolist()) == top
    assert bench_meta["selection"]["kind"] == "tail" and bench_meta["split"] == "val"
    assert bench_meta["selection"]["rho_min"] == pytest.approx(float(np.sort(table.rho)[-6]))
    model = export_model(randomized_net(resolve_layout("cmu41", body)), tmp_path / "m.onnx")
    report = evaluate(model, out, threads=1, latency_frames=0)
    assert report["frames"] == 6 and np.isfinite(report["joints"]["rmse_mm"])
    with pytest.raises(ValueError):  # a table of another split
        build_tail_bench(tiny_corpus, relevance_paths[0], tmp_path / "bad", "paper", frames=4, split="val")


def test_tail_ranking_breaks_clamped_ties_by_error():
    from training.balance.tail_bench import highest_relevance_rows

    eps = np.array([0.1, 5.0, 9.0, 7.0, 0.2])  # 5, 9 and 7 all clamp at rho_max (sigma 1)
    rho = relevance_from_error(eps, 1.0, rho_max=100.0)
    table = RelevanceTable(np.array(["a.npz"]), np.zeros(5, np.int32), np.arange(5, dtype=np.int32), eps, rho,
                           np.zeros((5, 2), np.float32), 1.0, 100.0)
    assert highest_relevance_rows(table, 3).tolist() == [2, 3, 1]
    table.clip = np.array([0, 0, 0, 1, 1], np.int32)
    table.files = np.array(["a.npz", "b.npz"])
    assert highest_relevance_rows(table, 3, max_per_clip=1).tolist() == [2, 3]


# ------------------------------------------------------------------------------------ ablation
def test_ablation_smoke(tiny_corpus, bench_dir, relevance_paths, prior_path, tmp_path, capsys):
    from training.ablate import CHART, RESULT, TABLE_MD, main
    from training.balance.tail_bench import build_tail_bench

    tail = tmp_path / "tail"
    build_tail_bench(tiny_corpus, relevance_paths[1], tail, "paper", frames=8, split="val", layout="cmu41_anatomical")
    init = tmp_path / "init"
    Trainer(smoke(max_steps=1, plots=False), init, progress=False).run()
    out, report_path = tmp_path / "ablation", tmp_path / "ablation.json"
    argv = ["--bench-common", str(bench_dir), "--bench-tail", str(tail), "--json", str(report_path),
            "--corpus", str(tiny_corpus), "--prior", str(prior_path), "--relevance", str(relevance_paths[0]),
            "--budget-steps", "2", "--variants", "base,ours", "--out", str(out), "--config", "smoke",
            "--init", str(init / LAST), "--eval-frames", "8", "--threads", "1", "--no-progress",
            "--set", f"source.balance.anchor_k={TEST_ANCHOR_K}", "--set", "plots=false"]
    assert main(argv) == 0
    report = json.loads(report_path.read_text())
    assert set(report["variants"]) == {"base", "ours"} and len(report["table"]) == 2
    for variant in ("base", "ours"):
        (result,) = report["variants"][variant]  # one run each: no --seeds
        assert result["summary"]["steps"] == 2 and (out / variant / RESULT).exists()
        for bench in ("common", "tail"):
            assert np.isfinite(result[bench]["joints"]["rmse_mm"]) and result[bench]["frames"] == 8
    ours = report["variants"]["ours"][0]["config"]["source"]["balance"]
    assert ours["weights"] and ours["oversample_share"] == 0.25
    assert not report["variants"]["base"][0]["config"]["source"]["balance"]["weights"]
    assert report["variants"]["ours"][0]["source"]["excluded_anchor_frames"] > 0
    assert "| ours |" in (out / TABLE_MD).read_text() and (out / CHART).stat().st_size > 1000
    assert report["variants"]["ours"][0]["init"] == str(init / LAST)
    assert all(c["verdict"].startswith("one seed") for c in report["claim"])
    # a rerun skips what is done
    capsys.readouterr()
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "base: done earlier" in printed and "ours: done earlier" in printed


def test_ablation_seeds_give_mean_and_spread(tiny_corpus, bench_dir, relevance_paths, prior_path, tmp_path, capsys):
    from training.ablate import CURVES, RESULT, TABLE_MD, main
    from training.balance.tail_bench import build_tail_bench

    tail = tmp_path / "tail"
    build_tail_bench(tiny_corpus, relevance_paths[1], tail, "paper", frames=8, split="val", layout="cmu41_anatomical")
    out, report_path = tmp_path / "ablation", tmp_path / "ablation.json"
    common = ["--bench-common", str(bench_dir), "--bench-tail", str(tail), "--json", str(report_path),
              "--corpus", str(tiny_corpus), "--prior", str(prior_path), "--relevance", str(relevance_paths[0]),
              "--budget-steps", "2", "--out", str(out), "--config", "smoke", "--eval-frames", "8", "--threads", "1",
              "--no-progress", "--set", f"source.balance.anchor_k={TEST_ANCHOR_K}", "--set", "plots=false"]
    # one process per seed (as on a machine with a core per run), then one call collects both
    assert main(common + ["--variants", "base", "--seeds", "3"]) == 0
    capsys.readouterr()
    assert main(common + ["--variants", "base,ours", "--seeds", "3,4"]) == 0
    printed = capsys.readouterr().out
    assert "base (seed 3): done earlier" in printed and "ours (seed 4): training" in printed
    report = json.loads(report_path.read_text())
    assert report["seeds"] == [3, 4]
    for variant in ("base", "ours"):
        runs = report["variants"][variant]
        assert [r["seed"] for r in runs] == [3, 4]
        for seed in (3, 4):
            assert (out / f"seed{seed}" / variant / RESULT).exists()
        row = next(r for r in report["table"] if r["variant"] == variant)
        values = [r["tail"]["joints"]["rmse_mm"] for r in runs]
        assert values[0] != values[1]  # the seeds train differently
        assert row["tail_joints_rmse_mm"] == pytest.approx(sum(values) / 2)
        assert row["tail_joints_rmse_mm_spread"] == pytest.approx(abs(values[0] - values[1]) / 2)
    claims = {(c["bench"], c["metric"]): c for c in report["claim"]}
    assert set(claims) == {(b, m) for b in ("common", "tail") for m in ("joints rmse_mm", "joints pck3")}
    rows = {r["variant"]: r for r in report["table"]}
    tail_rmse = claims["tail", "joints rmse_mm"]
    assert tail_rmse["ours_minus_base"] == pytest.approx(rows["ours"]["tail_joints_rmse_mm"] - rows["base"]["tail_joints_rmse_mm"])
    assert "±" in (out / TABLE_MD).read_text() and "ours − base" in (out / TABLE_MD).read_text()
    assert (out / CURVES).stat().st_size > 1000
    with pytest.raises(SystemExit):
        main(common + ["--variants", "base", "--seeds", "1,1"])


def test_late_change_of_a_curve():
    from training.ablate import late_change, mean_and_spread

    samples = [float(s) for s in range(1, 101)]
    flat = [40.0] * 100
    assert late_change(samples, flat) == pytest.approx(0.0)
    falling = [140.0 - s for s in samples]  # falls 20 mm over the last fifth, ends at 40 mm
    assert late_change(samples, falling) == pytest.approx(-20.0 / 40.0, rel=0.02)
    assert late_change(samples[:2], falling[:2]) is None and late_change([], []) is None
    assert mean_and_spread([1.0, 3.0]) == (2.0, 1.0) and mean_and_spread([5.0]) == (5.0, 0.0)


def test_warm_start_loads_the_weights(tmp_path):
    from training.ablate import warm_start

    source = Trainer(smoke(max_steps=1, plots=False), tmp_path / "a", progress=False)
    source.run()
    other = Trainer(smoke(max_steps=1, seed=5), tmp_path / "b", progress=False)
    warm_start(other, tmp_path / "a" / LAST)
    for key, value in source.net.state_dict().items():
        assert torch.equal(value, other.net.state_dict()[key]), key
    with pytest.raises(ValueError):  # another model
        warm_start(Trainer(smoke(max_steps=1, model="realtime"), tmp_path / "c", progress=False), tmp_path / "a" / LAST)
