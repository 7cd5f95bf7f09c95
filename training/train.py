"""Train a landmark model on synthetic samples.

    python -m training.train --config cpu_default --out runs/cpu [--corpus DIR] [--val-bench DIR]
                             [--resume] [--max-steps N] [--max-time S] [--set key=value ...]
    torchrun --nproc_per_node 2 -m training.train --config ... --out ...     (DDP: gloo on CPU, nccl on GPU)

Loss (paper, Eq. 3 and the supplement's Eq. 1), per sample, summed over landmarks:

    rho * ( lambda * JS(H_gt, softmax(H_est)) + Welsch_nu(l_gt, l_est) ),
    Welsch_nu(x) = 1 - exp(-|x|^2 / (2 nu^2))  on normalized 3D coordinates, nu = 0.05,

with the JS divergence of each landmark averaged over the two views and ``rho`` the sample's weight
(``SynthBatch.weights``: 1 for the "synth" source, the pose's relevance for the "balanced" source of
``training/balance``), the batch loss the mean over samples; ``loss.bmse_weight`` > 0 adds Balanced
MSE (``training/balance/bmse.py``, its learnable sigma_n optimized and checkpointed with the model).
Adam, lr 2e-4 x 0.95 every 4 epochs, batch 16, fixed seed (the ``paper`` config; ``cpu_default``
uses lr 1e-3, see ``training/models/README.md``); an "epoch" is ``epoch_samples`` synthetic samples
(all in ``training/configs``).

The shipped CPU model (about 2 hours on 2 cores, resumable: rerun the same command with --resume):

    python -m training.data benchset --corpus CORPUS --out VAL --noise paper --frames 1000 --split val
    python -m training.train --config cpu_default --out RUN --corpus CORPUS --val-bench VAL --resume

Samples come from a pluggable source (``SAMPLE_SOURCES``; "synth" wraps ``training.synth.Synthesizer``,
"balanced" is ``training/balance/source.py``): anything with ``sample(batch_size) -> SynthBatch``,
``state_dict()`` and ``load_state_dict()``.

Checkpoints (``last.pt`` every ``checkpoint_every`` steps and at the end, ``best.pt`` at the best
validation rmse3 = (1 - PCK3) x RMSE over all landmarks) hold the model (and BMSE's sigma_n),
optimizer, scheduler, the torch/numpy/python RNG states, the sample source's generators and the
sample counter: a resumed run continues bit for bit as if never stopped. Logs in ``--out``:
``train_log.csv``, ``val_log.csv``, ``curves.png`` (TensorBoard too when installed), ``summary.json``.
"""

from __future__ import annotations

import os

# Shared CPUs: OpenMP threads that busy-wait for a core another process holds make every op
# wait (10-50x slower steps). Only takes effect when this module is the first to load torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import csv
import json
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from noisetail_addon.core import render
from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import load_layout
from training.configs import TrainConfig, load_config, parse_override
from training.metrics import format_table, landmark_metrics
from training.models import LandmarkNet, ModelSpec, build_model, gflops, model_config
from training.synth import MotionSource, RandomPoseSource, Synthesizer, SynthConfig, preset
from training.synth.config import AugmentConfig

LAST = "last.pt"
BEST = "best.pt"
TRAIN_LOG = "train_log.csv"
VAL_LOG = "val_log.csv"
CURVES = "curves.png"
SUMMARY = "summary.json"
LN2 = math.log(2.0)
# Until the canonical "cmu41" layout ships, the anatomical-site version (its name is also cmu41) stands in.
LAYOUT_FALLBACKS = {"cmu41": "cmu41_anatomical"}


def resolve_layout(name: str, body):
    try:
        return load_layout(name, body)
    except Exception:
        if name not in LAYOUT_FALLBACKS:
            raise
        return load_layout(LAYOUT_FALLBACKS[name], body)


# ----------------------------------------------------------------------------------------- loss
def js_divergence(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Jensen-Shannon divergence (nats) between target maps (..., R, R) (each summing to 1) and the
    spatial softmax of ``logits`` (..., R, R) -> (...). The reference form; training uses
    ``js_from_profiles`` (the same value, fewer passes over the maps)."""
    log_q = torch.log_softmax(logits.float().flatten(-2), dim=-1)
    p = target.float().flatten(-2)
    q = log_q.exp()
    log_m = _safe_log(0.5 * (p + q))
    kl_pm = torch.xlogy(p, p).sum(-1) - (p * log_m).sum(-1)
    kl_qm = (q * (log_q - log_m)).sum(-1)
    return 0.5 * (kl_pm + kl_qm)


def _safe_log(x: torch.Tensor) -> torch.Tensor:
    """log with a finite value (and zero gradient) at 0: where a softmax probability underflows to
    0 in the target's empty tail, M = 0 and xlogy's gradient (-inf) times dq/dlog q (= 0) is NaN."""
    return torch.log(x.clamp(min=torch.finfo(x.dtype).tiny))


def js_from_profiles(log_q: torch.Tensor, q: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """JS(P, Q) for separable targets P = gy (x) gx (profiles (..., R), each summing to 1) and the
    predicted maps Q (..., R, R) with their logs, as 1/2 (sum P log P + sum Q log Q) - sum M log M,
    M = (P + Q) / 2. The target's entropy is separable (sum gx log gx + sum gy log gy), so the dense
    maps are touched only to form M: a handful of passes instead of a dozen (the loss is ~a third of
    a CPU training step otherwise)."""
    p_ent = torch.xlogy(gx, gx).sum(-1) + torch.xlogy(gy, gy).sum(-1)
    q_ent = (q * log_q).sum(dim=(-2, -1))
    m = 0.5 * (gy[..., :, None] * gx[..., None, :] + q)
    return 0.5 * (p_ent + q_ent) - (m * _safe_log(m)).sum(dim=(-2, -1))


def welsch(pred: torch.Tensor, target: torch.Tensor, nu: float) -> torch.Tensor:
    """1 - exp(-|pred - target|^2 / (2 nu^2)) over the last axis."""
    return 1.0 - torch.exp(-((pred.float() - target.float()) ** 2).sum(-1) / (2.0 * nu * nu))


def landmark_loss(out: dict, batch, loss_cfg, bmse=None) -> tuple[torch.Tensor, dict]:
    """The paper's supervision; returns the batch loss and its parts (detached means). ``bmse``: a
    ``training.balance.bmse.BalancedMSE`` adds ``loss_cfg.bmse_weight`` x its BMC loss."""
    if out.get("log_probs") is not None:
        js = js_from_profiles(out["log_probs"], out["probs"], batch.heatmap_x.float(), batch.heatmap_y.float())
    else:
        js = js_divergence(out["logits"], batch.heatmaps)  # (B, V, L)
    if loss_cfg.mask_out_of_view:
        js = js * batch.target_in_view[:, None, :].to(js.dtype)
    js = js.mean(dim=1)  # (B, L): the two views' heatmaps of a landmark
    wl = welsch(out["landmarks"], batch.targets_norm, loss_cfg.welsch_nu)  # (B, L)
    per_sample = (loss_cfg.js_weight * js + loss_cfg.welsch_weight * wl).sum(dim=-1)
    rho = batch.weights.to(per_sample.dtype)
    loss = (rho * per_sample).mean()
    with torch.no_grad():
        err = (out["landmarks"].float() - batch.targets_norm.float()).norm(dim=-1)
        parts = {"js": float(js.sum(-1).mean()), "welsch": float(wl.sum(-1).mean()),
                 "rmse_norm": float(err.pow(2).mean(-1).sqrt().mean())}
    if bmse is not None:
        balanced = bmse(out["landmarks"], batch.targets_norm, batch.num_markers)
        loss = loss + loss_cfg.bmse_weight * balanced
        parts.update(bmse=float(balanced.detach()), bmse_sigma=float(bmse.noise_sigma.detach()))
    return loss, parts


# -------------------------------------------------------------------------------- sample sources
class SynthSource:
    """Samples from ``training.synth.Synthesizer`` (on the training device); its numpy and torch
    generators are the state to checkpoint."""

    def __init__(self, synth: Synthesizer):
        self.synth = synth

    def sample(self, batch_size: int, timings: dict | None = None):
        return self.synth.sample(batch_size, timings)

    def state_dict(self) -> dict:
        return {"numpy": self.synth.rng.bit_generator.state, "torch": self.synth.gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.synth.rng.bit_generator.state = state["numpy"]
        self.synth.gen.set_state(state["torch"].cpu())


def synth_config_for(cfg: TrainConfig, preset_name: str, resolution: int, augment: bool = True) -> SynthConfig:
    base = preset(preset_name, resolution=resolution).to_dict()
    for key, value in cfg.source.synth.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key].update(value)
        else:
            base[key] = value
    base["render"] = {"resolution": resolution, **{k: v for k, v in base.get("render", {}).items() if k != "resolution"}}
    config = SynthConfig.from_dict(base)
    if not augment:
        config.augment = AugmentConfig.none()
    return config


def motion_for(cfg: TrainConfig, split: str, body):
    if cfg.source.corpus:
        return MotionSource(cfg.source.corpus, split=split, fps=cfg.source.fps)
    return RandomPoseSource(body.num_betas)


def make_synth_source(cfg: TrainConfig, body, layout, device, seed: int) -> SynthSource:
    resolution = model_config(cfg.model).resolution
    synth = Synthesizer(body, layout, synth_config_for(cfg, cfg.source.preset, resolution),
                        motion=motion_for(cfg, cfg.source.split, body), device=device, seed=seed)
    return SynthSource(synth)


# kind -> factory(cfg, body, layout, device, seed) -> source. Later issues register theirs here.
SAMPLE_SOURCES = {"synth": make_synth_source}
# kind -> module that registers it on import (they import this module, so not imported up here).
SOURCE_MODULES = {"balanced": "training.balance.source"}


def register_source(kind: str, factory) -> None:
    SAMPLE_SOURCES[kind] = factory


def source_factory(kind: str):
    if kind not in SAMPLE_SOURCES and kind in SOURCE_MODULES:
        import importlib

        importlib.import_module(SOURCE_MODULES[kind])
    if kind not in SAMPLE_SOURCES:
        raise KeyError(f"unknown source.kind '{kind}' (registered: {', '.join(sorted(SAMPLE_SOURCES))})")
    return SAMPLE_SOURCES[kind]


# ----------------------------------------------------------------------------------- validation
@dataclass
class ValSet:
    """Fixed frames: depth maps rendered by the numpy core (exactly as at run time) and truth."""

    depth: np.ndarray  # (N, 2, R, R) float32
    centre: np.ndarray  # (N, 3)
    scale: np.ndarray  # (N,)
    landmarks: np.ndarray  # (N, L, 3) metres, the model's landmark order (NaN where the set lacks one)
    name: str

    @classmethod
    def from_clouds(cls, cloud, mask, landmarks, resolution: int, name: str, splat_radius=None) -> "ValSet":
        depth, params = render.render_input(cloud, mask, render.RenderConfig(resolution, splat_radius))
        return cls(depth.astype(np.float32), params.centre, params.scale, np.asarray(landmarks, np.float64), name)

    def __len__(self):
        return len(self.depth)


def load_val_set(cfg: TrainConfig, body, layout, resolution: int) -> ValSet:
    frames = cfg.val.frames
    if cfg.val.bench:
        from training.data.benchset import load_benchset

        meta, arrays = load_benchset(cfg.val.bench)
        labels = [str(x) for x in meta["layout"]["landmark_labels"]]
        truth = align_landmarks(arrays["landmarks"][:frames], labels, layout.landmark_labels)
        return ValSet.from_clouds(arrays["cloud"][:frames], arrays["mask"][:frames], truth, resolution,
                                  f"bench:{cfg.val.bench}")
    # A fixed synthetic set: corpus frames of the val split (or random poses), no augmentation.
    try:
        motion = motion_for(cfg, cfg.val.split, body)
    except (KeyError, ValueError):
        motion = motion_for(cfg, cfg.source.split, body)
    synth = Synthesizer(body, layout, synth_config_for(cfg, cfg.val.preset, resolution, augment=False),
                        motion=motion, device="cpu", seed=cfg.val.seed)
    with torch.no_grad():
        batch = synth.sample(frames)
    return ValSet.from_clouds(batch.cloud.numpy(), batch.mask.numpy(), batch.targets_world.numpy(), resolution,
                              f"synthetic:{cfg.val.preset}:{type(motion).__name__}")


def align_landmarks(truth: np.ndarray, truth_labels: list[str], model_labels: list[str]) -> np.ndarray:
    """Ground truth (N, L_set, 3) reordered to the model's labels (NaN for labels the set lacks)."""
    index = {label: i for i, label in enumerate(truth_labels)}
    out = np.full(truth.shape[:1] + (len(model_labels), 3), np.nan)
    for j, label in enumerate(model_labels):
        if label in index:
            out[:, j] = truth[:, index[label]]
    if not np.isfinite(out).any():
        raise ValueError("benchset and model share no landmark labels")
    return out


@torch.no_grad()
def predict_norm(net: LandmarkNet, depth: np.ndarray, device, batch_size: int = 64, amp: str = "none"):
    was_training = net.training
    net.eval()
    outs, sigmas = [], []
    for start in range(0, len(depth), batch_size):
        x = torch.as_tensor(depth[start:start + batch_size], device=device)
        with autocast(device, amp):
            out = net(x)
        outs.append(out["landmarks"].float().cpu().numpy())
        sigmas.append(out["sigma"].float().cpu().numpy())
    net.train(was_training)
    return np.concatenate(outs), np.concatenate(sigmas)


# A landmark whose prediction moves less than this (normalized units, std over the validation
# frames) is "flat": its heatmap channel is dead (constant logits, uniform softmax, centre of mass
# pinned at the cube centre). Live landmarks move ~0.1-0.3 with the pose.
FLAT_LANDMARK_STD = 1e-3


def evaluate_val(net: LandmarkNet, val: ValSet, device, num_markers: int, batch_size: int = 64,
                 with_predictions: bool = False):
    """Metrics on the validation set (and, with ``with_predictions``, the normalized predictions)."""
    pred_norm, _ = predict_norm(net, val.depth, device, batch_size)
    pred = render.NormalizationParams(val.centre, val.scale).invert(pred_norm)
    metrics = landmark_metrics(pred, val.landmarks, num_markers)
    return (metrics, pred_norm) if with_predictions else metrics


def flat_landmarks(pred_norm: np.ndarray, labels: list[str]) -> list[str]:
    """The landmarks whose predictions do not move over the frames (dead heatmap channels)."""
    spread = np.asarray(pred_norm, dtype=np.float64).std(axis=0).max(axis=-1)  # (L,)
    return [labels[k] for k in np.flatnonzero(spread < FLAT_LANDMARK_STD)]


# ------------------------------------------------------------------------------------- trainer
def autocast(device, amp: str):
    device_type = torch.device(device).type
    return torch.autocast(device_type=device_type, dtype=torch.bfloat16, enabled=amp == "bf16")


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def rng_states() -> dict:
    states = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


class Trainer:
    """One training run in ``out``; ``run()`` trains until the config's steps (or time) are done."""

    def __init__(self, cfg: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
                 val_set: ValSet | None = None):
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.rank, self.world = 0, 1
        device = pick_device(cfg.device)
        if self.distributed:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            self.rank, self.world = dist.get_rank(), dist.get_world_size()
            if device.type == "cuda":
                device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
                torch.cuda.set_device(device)
        self.device = device
        self.is_main = self.rank == 0
        if cfg.threads and device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        seed_everything(cfg.seed + 1000 * self.rank)

        self.body = load_body(cfg.body)
        self.layout = resolve_layout(cfg.layout, self.body)
        mcfg = model_config(cfg.model)
        self.spec = ModelSpec(mcfg, self.layout.landmark_labels, self.layout.num_markers, self.layout.name)
        self.net = build_model(self.spec).to(device)
        if cfg.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.model = self.net
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel

            self.model = DistributedDataParallel(self.net, device_ids=[device.index] if device.type == "cuda" else None)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.bmse = None  # Balanced MSE's learnable noise scale, only when the loss uses it
        if cfg.loss.bmse_weight > 0:
            from training.balance.bmse import BalancedMSE

            self.bmse = BalancedMSE(cfg.loss.bmse_init_sigma, cfg.loss.bmse_landmarks).to(device)
            self.optimizer.add_param_group({"params": list(self.bmse.parameters()), "lr": cfg.loss.bmse_sigma_lr})
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
        self.source = source_factory(cfg.source.kind)(cfg, self.body, self.layout, device, cfg.seed + 1000 * self.rank)
        self.step = 0
        self.samples_seen = 0  # global (all ranks)
        self.epoch = 0
        self.best = {"rmse3": float("inf"), "step": -1}
        self.history: list[dict] = []
        self.val_history: list[dict] = []
        self.elapsed_before = 0.0  # wall seconds of earlier (resumed-from) sessions
        self.timing = {"synth_s": 0.0, "net_s": 0.0, "steps": 0}
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.val_set = val_set
        if self.val_set is None and self.is_main:
            self.val_set = load_val_set(cfg, self.body, self.layout, mcfg.resolution)
        self.tb = None
        if resume and (self.out / LAST).exists():
            self.load(self.out / LAST)

    # -------------------------------------------------------------------------- checkpointing
    def state(self) -> dict:
        states = {"rng": rng_states(), "source": self.source.state_dict()}
        if self.distributed:
            import torch.distributed as dist

            gathered = [None] * self.world
            dist.all_gather_object(gathered, states)
            per_rank = gathered
        else:
            per_rank = [states]
        return {
            "format": "noisetail-checkpoint-1", "config": self.cfg.to_dict(), "model_spec": self.spec.to_dict(),
            "model": self.net.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "ranks": per_rank, "world_size": self.world,
            "step": self.step, "samples_seen": self.samples_seen, "epoch": self.epoch, "best": dict(self.best),
            "history": self.history, "val_history": self.val_history, "timing": dict(self.timing),
            "elapsed_s": self.elapsed(), "summary": self.summary(),
            **({"bmse": self.bmse.state_dict()} if self.bmse is not None else {}),
        }

    def save(self, path: Path, state: dict | None = None) -> None:
        state = state if state is not None else self.state()
        if not self.is_main:
            return
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, path)

    def load(self, path: Path) -> None:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
        self.net.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        if self.bmse is not None:
            self.bmse.load_state_dict(ckpt["bmse"])
        ranks = ckpt["ranks"]
        mine = ranks[self.rank] if self.rank < len(ranks) else None
        if mine is not None:
            set_rng_states(mine["rng"])
            self.source.load_state_dict(mine["source"])
        self.step, self.samples_seen, self.epoch = ckpt["step"], ckpt["samples_seen"], ckpt["epoch"]
        self.best, self.history, self.val_history = ckpt["best"], ckpt["history"], ckpt["val_history"]
        self.timing = ckpt.get("timing", self.timing)
        self.elapsed_before = ckpt.get("elapsed_s", 0.0)

    def elapsed(self) -> float:
        return self.elapsed_before + (time.perf_counter() - self._started if hasattr(self, "_started") else 0.0)

    # ------------------------------------------------------------------------------ training
    def train_step(self) -> dict:
        cfg, dev = self.cfg, self.device
        t0 = time.perf_counter()
        batch = self.source.sample(cfg.batch_size)
        batch = batch.to(dev) if batch.depth.device != dev else batch
        depth = batch.depth
        if cfg.channels_last:
            depth = depth.contiguous(memory_format=torch.channels_last)
        self._sync()
        t1 = time.perf_counter()
        self.model.train()
        with autocast(dev, cfg.amp):
            out = self.model(depth)
        loss, parts = landmark_loss(out, batch, cfg.loss, self.bmse)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._average_loss_gradients()
        self.optimizer.step()
        self._sync()
        t2 = time.perf_counter()
        self.step += 1
        self.samples_seen += cfg.batch_size * self.world
        self.timing["synth_s"] += t1 - t0
        self.timing["net_s"] += t2 - t1
        self.timing["steps"] += 1
        epoch = self.samples_seen // cfg.epoch_samples
        while self.epoch < epoch:  # the schedule counts epochs of samples
            self.epoch += 1
            self.scheduler.step()
        return {"loss": float(loss.detach()), **parts, "synth_ms": 1e3 * (t1 - t0), "net_ms": 1e3 * (t2 - t1)}

    def _average_loss_gradients(self) -> None:
        """DDP averages the network's gradients; the loss' own parameters (BMSE's sigma_n) by hand."""
        if not self.distributed or self.bmse is None:
            return
        import torch.distributed as dist

        for param in self.bmse.parameters():
            if param.grad is not None:
                dist.all_reduce(param.grad, op=dist.ReduceOp.SUM)
                param.grad /= self.world

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def sync_buffers(self) -> None:
        """Average the batch-norm statistics over ranks (DDP keeps gradients in step, not buffers)."""
        if not self.distributed:
            return
        import torch.distributed as dist

        for buffer in self.net.buffers():
            if buffer.dtype.is_floating_point:
                dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
                buffer /= self.world

    def done(self) -> bool:
        if self.step >= self.cfg.total_steps:
            return True
        return self.cfg.max_time_s is not None and self.elapsed() >= self.cfg.max_time_s

    def run(self) -> dict:
        cfg = self.cfg
        self._started = time.perf_counter()
        val_every = cfg.val.every_samples or cfg.epoch_samples
        next_val = (self.samples_seen // val_every + 1) * val_every
        bar = None
        if self.progress and self.is_main:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=self.step, desc=cfg.name, unit="step", dynamic_ncols=True)
        self._open_tensorboard()
        window: list[dict] = []
        while not self.done():
            row = self.train_step()
            window.append(row)
            if bar is not None:
                bar.update(1)
            if self.step % cfg.log_every == 0 or self.done():
                self._log_train(window, bar)
                window = []
            validate = self.samples_seen >= next_val or self.done()
            if validate:
                while next_val <= self.samples_seen:
                    next_val += val_every
                self.validate()
            if validate or self.step % cfg.checkpoint_every == 0 or self.done():
                self.sync_buffers()
                self.save(self.out / LAST)
        if bar is not None:
            bar.close()
        if self.is_main:
            if cfg.plots:
                self.write_curves()
            (self.out / SUMMARY).write_text(json.dumps(self.summary(), indent=1) + "\n")
        if self.tb is not None:
            self.tb.close()
        return self.summary()

    def _log_train(self, window: list[dict], bar) -> None:
        if not window or not self.is_main:
            return
        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
        row = {"step": self.step, "samples": self.samples_seen, "epoch": self.epoch,
               "lr": self.optimizer.param_groups[0]["lr"], "elapsed_s": round(self.elapsed(), 2), **mean}
        self.history.append(row)
        _append_csv(self.out / TRAIN_LOG, row)
        if self.tb is not None:
            for key in ("loss", "js", "welsch", "rmse_norm", "lr"):
                self.tb.add_scalar(f"train/{key}", row[key], self.samples_seen)
        if bar is not None:
            bar.set_postfix(loss=f"{mean['loss']:.3f}", rmse_n=f"{mean['rmse_norm']:.4f}",
                            best=f"{self.best['rmse3']:.1f}")

    def validate(self) -> dict | None:
        """Rank 0 evaluates the fixed validation set; a new best rmse3 writes ``best.pt`` (the
        checkpoint gathers every rank's generator states, so all ranks take part in that)."""
        self.sync_buffers()
        metrics, improved = None, False
        if self.is_main:
            metrics, pred_norm = evaluate_val(self.net, self.val_set, self.device, self.spec.num_markers,
                                              self.cfg.val.batch_size, with_predictions=True)
            row = {"step": self.step, "samples": self.samples_seen, "epoch": self.epoch,
                   "elapsed_s": round(self.elapsed(), 2)}
            for group, values in metrics.items():
                for key in ("rmse_mm", "jpe_mm", "pck1", "pck3", "pck7", "rmse3"):
                    row[f"{group}_{key}"] = values[key]
            flat = flat_landmarks(pred_norm, self.spec.landmark_labels)
            if flat:  # a dead channel never recovers: say so now, not after two hours
                from tqdm import tqdm

                tqdm.write(f"warning: step {self.step}: {len(flat)} landmark(s) predicted at one fixed point "
                           f"(dead heatmap channels): {', '.join(flat)}")
            self.val_history.append(row)
            _append_csv(self.out / VAL_LOG, row)
            if self.tb is not None:
                for key, value in row.items():
                    if key.startswith(("all_", "markers_", "joints_")):
                        self.tb.add_scalar(f"val/{key}", value, self.samples_seen)
            score = metrics["all"]["rmse3"]
            improved = score < self.best["rmse3"]
            if improved:
                self.best = {"rmse3": score, "step": self.step, "samples": self.samples_seen, "metrics": metrics}
        if self.distributed:
            import torch.distributed as dist

            flag = [improved]
            dist.broadcast_object_list(flag, src=0)
            improved = flag[0]
        if improved:
            self.save(self.out / BEST)
        return metrics

    def _barrier(self):
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def _open_tensorboard(self):
        if not self.is_main or self.tb is not None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard not installed: CSV and PNG only
            return
        self.tb = SummaryWriter(str(self.out / "tensorboard"))

    def summary(self) -> dict:
        from training.export import machine_description

        steps = max(self.timing["steps"], 1)
        return {
            "config": self.cfg.name, "model": self.spec.config.to_dict(), "layout": self.spec.layout,
            "gflop": gflops(self.spec.config, self.spec.num_landmarks), "steps": self.step,
            "samples_seen": self.samples_seen, "epochs": self.samples_seen / self.cfg.epoch_samples, "epoch_samples": self.cfg.epoch_samples,
            "wall_time_s": round(self.elapsed(), 1), "machine": machine_description(), "world_size": self.world,
            "amp": self.cfg.amp, "corpus": self.cfg.source.corpus, "preset": self.cfg.source.preset,
            "synth_ms_per_step": 1e3 * self.timing["synth_s"] / steps, "net_ms_per_step": 1e3 * self.timing["net_s"] / steps,
            "val_set": self.val_set.name if self.val_set is not None else None,
            "best": {k: v for k, v in self.best.items()},
            "last_val": self.val_history[-1] if self.val_history else None,
        }

    def write_curves(self) -> Path | None:
        return write_curves(self.out / CURVES, self.history, self.val_history, self.cfg.name)


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def write_curves(path: Path, history: list[dict], val_history: list[dict], title: str) -> Path | None:
    if not history:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    samples = [h["samples"] for h in history]
    axes[0].plot(samples, [h["loss"] for h in history], label="loss")
    axes[0].plot(samples, [h["js"] for h in history], label="JS (sum over landmarks)")
    axes[0].plot(samples, [h["welsch"] for h in history], label="Welsch (sum)")
    axes[0].set_xlabel("samples"), axes[0].set_title("training loss"), axes[0].legend(), axes[0].set_yscale("log")
    axes[1].plot(samples, [h["rmse_norm"] for h in history])
    axes[1].set_xlabel("samples"), axes[1].set_title("train RMSE (normalized units)"), axes[1].set_yscale("log")
    if val_history:
        vs = [v["samples"] for v in val_history]
        for group in ("all", "markers", "joints"):
            if f"{group}_rmse_mm" in val_history[0]:
                axes[2].plot(vs, [v[f"{group}_rmse_mm"] for v in val_history], marker="o", label=f"{group} RMSE mm")
        axes[2].plot(vs, [v["all_rmse3"] for v in val_history], marker="x", label="all rmse3")
        axes[2].set_xlabel("samples"), axes[2].set_title("validation"), axes[2].legend(), axes[2].set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter, LogLocator

    for ax in axes:  # plain tick labels: log axes' default mathtext labels cost seconds to lay out
        if ax.get_yscale() == "log":
            ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------- CLI
def build_arg_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m training.train", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu_default", help="config name (training/configs) or JSON path")
    parser.add_argument("--out", required=True, help="run directory (checkpoints, logs, curves)")
    parser.add_argument("--corpus", default=None, help="prepared motion corpus (sets source.corpus)")
    parser.add_argument("--val-bench", default=None, help="fixed validation benchset directory (sets val.bench)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if present")
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--max-time", type=float, default=None, help="wall seconds in total (over resumes)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value (dotted keys, JSON values), e.g. --set loss.js_weight=0.5")
    parser.add_argument("--export", default=None, help="export the best checkpoint to this ONNX file at the end")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--save-rank-weights", action="store_true", help=argparse.SUPPRESS)  # DDP test
    return parser


def config_from_args(args) -> TrainConfig:
    overrides = dict(parse_override(s) for s in args.set)
    if args.corpus:
        overrides["source.corpus"] = args.corpus
    if args.val_bench:
        overrides["val.bench"] = args.val_bench
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.max_time is not None:
        overrides["max_time_s"] = args.max_time
    return load_config(args.config, overrides)


def main(argv=None) -> int:
    args = build_arg_parser().parse_args(argv)
    cfg = config_from_args(args)
    trainer = Trainer(cfg, args.out, resume=args.resume, progress=not args.no_progress)
    summary = trainer.run()
    if args.save_rank_weights:
        torch.save({k: v.detach().cpu() for k, v in trainer.net.state_dict().items()},
                   Path(args.out) / f"rank{trainer.rank}_weights.pt")
    if trainer.is_main:
        best = summary["best"]
        if "metrics" in best:
            print(format_table(best["metrics"], f"best validation ({trainer.val_set.name}) at step {best['step']}:"))
        print(f"{summary['steps']} steps, {summary['samples_seen']} samples in {summary['wall_time_s']:.0f} s "
              f"(synthesis {summary['synth_ms_per_step']:.1f} ms + network {summary['net_ms_per_step']:.1f} ms per step)")
        if args.export:
            from training.export import export_model, load_checkpoint_model, training_summary

            ckpt_path = Path(args.out) / (BEST if (Path(args.out) / BEST).exists() else LAST)
            net, ckpt = load_checkpoint_model(ckpt_path)
            print(f"wrote {export_model(net, args.export, training=training_summary(ckpt))}")
    if trainer.distributed:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
