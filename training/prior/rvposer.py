"""RVPoser: the paper's VAE pose prior (Albanis et al. 2023, supplement), trained on the corpus.

    python -m training.prior.rvposer train --corpus DIR --out RUN [--minutes M] [--steps N]
        [--resume] [--seed 0] [--hidden 512] [--batch 256] [--threads 1] [--no-mirror]
        [--loss-weight kl=0.1 ...]
    python -m training.prior.rvposer export --checkpoint RUN/best.pt
        [--out noisetail_addon/assets/priors/rvposer.npz]

A VPoser-style VAE over the 21 body joints (SMPL joints 1..21, ``core.fit.prior.BODY_JOINTS``):
the encoder reads the joints' rotation matrices (21 x 9, or 6D) through FC layers (LeakyReLU,
batch norm after the hidden activations) into a 32-d Normal (mean, softplus scale); the decoder
maps z through FC layers to 6D per joint, made rotations by Gram-Schmidt. The paper's three
changes to VPoser, all here: no batch norm before the encoder's first FC layer, no dropout in the
decoder, no activation after the decoder's last layer.

Loss (``DEFAULT_LOSS_WEIGHTS``): ``kl * Psi(KL) + rec * L_rec + orth * L_orth``, with
``Psi(x) = sqrt(1 + x^2) - 1`` (Charbonnier) on the batch-mean KL divergence to N(0, I) (summed
over latent dims), ``L_rec`` the mean squared joint-position error (m^2) of the 24 joints through
the body model (mean shape, root at identity: ``kinematics.joints_from_body_pose``), ``L_orth`` the mean of
``(3 - tr(R^T R_hat)) / 2`` = 1 - cos(angle) between input and reconstructed joint rotations.
AdamW, cosine learning rate over ``--steps``.

Training data: the corpus' train split at ``--fps`` frames per second
(``training.synth.motion.MotionSource``) plus left/right mirrored poses (``gmm.mirror_poses``);
validation on the val split every ``val_every`` steps. Batches and the reparametrisation noise are
drawn from generators seeded by (seed, step), so a resumed run (``--resume`` reads ``RUN/last.pt``)
continues exactly as an uninterrupted one. ``RUN`` receives ``last.pt``, ``best.pt`` (best val
loss), ``log.csv``, ``curves.png`` and ``summary.json`` with the supplement's sample metrics (FID
and DIV, ``training.prior.metrics``) and their real-vs-real indicator values.

``export`` folds the batch norms into the linear layers and writes the run-time prior that
``noisetail_addon.core.fit.vae_prior.VAEPosePrior`` (numpy) loads; ``load_pose_prior`` picks it by
its format field.

Measured (the shipped ``assets/priors/rvposer.npz``: defaults, 15,000 steps, 8 min on one CPU
thread, 35,102 mirrored train poses): val mean joint error 19.3 mm, KL 66 nats; FID of samples vs
val 0.159 (real val vs train: 0.113), DIV 1.09 (real: 1.35). In the fitter
(``core.fit.vae_prior``; ``training.fit_compare`` on 100 frames of the val benchset, both noises,
ours_mj, lambda_z 0.01) the encoder-mean penalty |z(theta)|^2 alone trails the GMM (RMSE 15.4 vs
13.7 mm, MAE 31.3 vs 11.6 deg): it hardly constrains directions the encoder is insensitive to
(bone twist). Adding the decoder's reconstruction residual c (theta - G(z(theta))) fixes that:
c = 10: 12.9 mm / 11.1 deg, c = 30 (the default): 11.4 mm / 7.3 deg, c = 100: 14.3 mm / 9.8 deg
-- better than the GMM on these frame fits. On the labeled real take (the example, 1,200 frames)
it fits the recorded markers worse (median residual 6.3 vs 3.5 mm) at 3x the time per frame, so
the GMM stays the default and ``solve --prior rvposer`` is the option.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from noisetail_addon.core.body import SMPL_JOINT_NAMES, load_body
from noisetail_addon.core.fit.prior import BODY_JOINTS
from noisetail_addon.core.fit.vae_prior import DEFAULT_VAE_PRIOR_FILE, VAEPosePrior
from noisetail_addon.core.rotations import SMALL_ANGLE
from training.prior.kinematics import joints_from_body_pose  # callers import it from here too
from training.prior.metrics import sample_metrics
from training.synth.lbs_torch import axis_angle_to_matrix, quaternion_to_axis_angle

CMU_NOTICE = ("Trained on motion from the CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu). "
              "The database was created with funding from NSF EIA-0196217.")
CHECKPOINT_FORMAT = "noisetail-rvposer-checkpoint-1"
# Added to the softplus scale so that log-densities and the KL stay finite.
MIN_SCALE = 1e-6
# Gram-Schmidt divides by column norms: keep them off zero.
MIN_COLUMN_NORM = 1e-8
# Loss weights. rec is per m^2 of squared joint error: 1e4 makes 1 cm of error cost 1. orth: 1 -
# cos(angle) ~ angle^2 / 2, so 100 makes a 0.1 rad error cost 0.5 per joint on average. kl per nat:
# at rate R the distortion D falls like exp(-2R / d) (d ~ 30 effective dims), so the balance
# kl = 2D / d puts D near 1.5 (about 1 cm RMS joint error); 0.01 let the KL grow past 170 nats
# (measured), and z ~ N(0, I) then decodes poorly. Override with --loss-weight kl=...
DEFAULT_LOSS_WEIGHTS = {"kl": 0.1, "rec": 1e4, "orth": 100.0}


# ---------------------------------------------------------------------------- configs
class _DictMixin:
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict):
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class RVPoserConfig(_DictMixin):
    latent_dim: int = 32
    hidden: int = 512
    encoder_layers: int = 2  # hidden FC layers before the mean / scale heads
    decoder_layers: int = 2  # hidden FC layers before the (linear) 6D output layer
    num_joints: int = len(BODY_JOINTS)
    input_repr: str = "matrix"  # "matrix" (9 per joint) or "6d" (the first two columns)
    activation_slope: float = 0.2  # LeakyReLU's negative slope (VPoser's)
    encoder_batch_norm: bool = True  # after each hidden activation (never before the first FC)


@dataclass
class TrainConfig(_DictMixin):
    steps: int = 8000  # length of the cosine schedule (and the default stopping point)
    batch_size: int = 256
    lr: float = 1e-3
    final_lr_fraction: float = 0.05  # the cosine ends at lr x this
    warmup_steps: int = 200
    weight_decay: float = 1e-4
    loss_weights: dict = field(default_factory=lambda: dict(DEFAULT_LOSS_WEIGHTS))
    log_every: int = 50
    val_every: int = 500
    checkpoint_every: int = 500
    seed: int = 0


# ---------------------------------------------------------------------------- rotations (torch)
def matrix_to_axis_angle(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) via a quaternion (Shepperd: the largest component is computed from
    the diagonal, the others from the off-diagonal sums) and ``lbs_torch.quaternion_to_axis_angle``."""
    m = rot
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2
    magnitudes = torch.stack([1 + trace, 1 + 2 * m00 - trace, 1 + 2 * m11 - trace, 1 + 2 * m22 - trace], -1)
    twice = magnitudes.clamp(min=SMALL_ANGLE).sqrt()  # 2 |q_k| for each candidate k
    t_w, t_x, t_y, t_z = twice.unbind(-1)
    cand = torch.stack([
        torch.stack([t_w / 2, (m21 - m12) / (2 * t_w), (m02 - m20) / (2 * t_w), (m10 - m01) / (2 * t_w)], -1),
        torch.stack([(m21 - m12) / (2 * t_x), t_x / 2, (m01 + m10) / (2 * t_x), (m02 + m20) / (2 * t_x)], -1),
        torch.stack([(m02 - m20) / (2 * t_y), (m01 + m10) / (2 * t_y), t_y / 2, (m12 + m21) / (2 * t_y)], -1),
        torch.stack([(m10 - m01) / (2 * t_z), (m02 + m20) / (2 * t_z), (m12 + m21) / (2 * t_z), t_z / 2], -1),
    ], dim=-2)  # (..., 4 candidates, 4)
    choice = magnitudes.argmax(-1)[..., None, None].expand(magnitudes.shape[:-1] + (1, 4))
    quat = cand.gather(-2, choice)[..., 0, :]
    return quaternion_to_axis_angle(quat / quat.norm(dim=-1, keepdim=True))


def sixd_to_matrix(six: torch.Tensor) -> torch.Tensor:
    """(..., 6) two columns -> (..., 3, 3) by Gram-Schmidt (same as ``vae_prior.sixd_to_matrix``)."""
    a1, a2 = six[..., 0:3], six[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp(min=MIN_COLUMN_NORM)
    u = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = u / u.norm(dim=-1, keepdim=True).clamp(min=MIN_COLUMN_NORM)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], dim=-1)


def rotation_features(rot: torch.Tensor, input_repr: str) -> torch.Tensor:
    """(..., 3, 3) -> (..., 9) or (..., 6) (same as ``vae_prior.rotation_features``)."""
    if input_repr == "matrix":
        return rot.reshape(rot.shape[:-2] + (9,))
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


# ---------------------------------------------------------------------------- the model
class RVPoser(nn.Module):
    """The VAE (see the module text). Poses in and out are (B, 21, 3) axis-angle."""

    def __init__(self, config: RVPoserConfig | None = None):
        super().__init__()
        self.config = config = config or RVPoserConfig()
        per_joint = 9 if config.input_repr == "matrix" else 6
        layers: list[nn.Module] = []
        width = per_joint * config.num_joints
        for _ in range(config.encoder_layers):  # FC first: no batch norm on the raw input (paper)
            layers += [nn.Linear(width, config.hidden), nn.LeakyReLU(config.activation_slope)]
            if config.encoder_batch_norm:
                layers.append(nn.BatchNorm1d(config.hidden))
            width = config.hidden
        self.encoder = nn.Sequential(*layers)
        self.mean_head = nn.Linear(width, config.latent_dim)
        self.scale_head = nn.Linear(width, config.latent_dim)
        layers = []
        width = config.latent_dim
        for _ in range(config.decoder_layers):  # no dropout (paper)
            layers += [nn.Linear(width, config.hidden), nn.LeakyReLU(config.activation_slope)]
            width = config.hidden
        layers.append(nn.Linear(width, 6 * config.num_joints))  # linear output: no activation (paper)
        self.decoder = nn.Sequential(*layers)

    def features(self, pose_body: torch.Tensor) -> torch.Tensor:
        rot = axis_angle_to_matrix(pose_body.reshape(len(pose_body), self.config.num_joints, 3))
        return rotation_features(rot, self.config.input_repr).reshape(len(pose_body), -1)

    def encode(self, pose_body: torch.Tensor) -> torch.distributions.Normal:
        hidden = self.encoder(self.features(pose_body))
        scale = nn.functional.softplus(self.scale_head(hidden)) + MIN_SCALE
        return torch.distributions.Normal(self.mean_head(hidden), scale)

    def encode_mean(self, pose_body: torch.Tensor) -> torch.Tensor:
        return self.mean_head(self.encoder(self.features(pose_body)))

    def decode_matrices(self, z: torch.Tensor) -> torch.Tensor:
        return sixd_to_matrix(self.decoder(z).view(len(z), self.config.num_joints, 6))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return matrix_to_axis_angle(self.decode_matrices(z))

    def forward(self, pose_body: torch.Tensor, noise: torch.Tensor | None = None) -> dict:
        """``noise`` (B, D) standard normal for the reparametrisation (drawn when None)."""
        q = self.encode(pose_body)
        noise = torch.randn_like(q.loc) if noise is None else noise
        z = q.loc + q.scale * noise
        matrices = self.decode_matrices(z)
        return {"mean": q.loc, "std": q.scale, "z": z, "matrices": matrices, "pose": matrix_to_axis_angle(matrices)}


def load_rvposer(path: str | Path) -> RVPoser:
    """The model of a training checkpoint (``last.pt`` / ``best.pt``), in eval mode."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not an RVPoser checkpoint")
    model = RVPoser(RVPoserConfig.from_dict(checkpoint["config"]))
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval()


# ---------------------------------------------------------------------------- loss
def charbonnier(x: torch.Tensor) -> torch.Tensor:
    """Psi(x) = sqrt(1 + x^2) - 1: quadratic near 0, linear (|x|) far away."""
    return torch.sqrt(1.0 + x * x) - 1.0


def rvposer_loss(model: RVPoser, pose_body: torch.Tensor, body, weights: dict,
                 noise: torch.Tensor | None = None) -> dict:
    """The loss terms of a batch: total, kl (nats per pose), rec (m^2), orth, joint_mm (mean error)."""
    out = model(pose_body, noise)
    target = axis_angle_to_matrix(pose_body)
    prior = torch.distributions.Normal(torch.zeros_like(out["mean"]), torch.ones_like(out["std"]))
    kl = torch.distributions.kl_divergence(torch.distributions.Normal(out["mean"], out["std"]), prior).sum(-1).mean()
    error = joints_from_body_pose(out["matrices"], body) - joints_from_body_pose(pose_body, body)
    rec = (error ** 2).sum(-1).mean()
    trace = (target * out["matrices"]).sum((-1, -2))  # tr(R^T R_hat)
    orth = ((3.0 - trace) / 2.0).mean()
    total = weights["kl"] * charbonnier(kl) + weights["rec"] * rec + weights["orth"] * orth
    joint_mm = error.detach().norm(dim=-1).mean() * 1e3
    return {"total": total, "kl": kl, "rec": rec, "orth": orth, "joint_mm": joint_mm}


# ---------------------------------------------------------------------------- data
def body_poses(poses: np.ndarray) -> np.ndarray:
    """(F, 24, 3) full poses -> (F, 21, 3) the prior's joints."""
    return np.asarray(poses)[:, BODY_JOINTS].astype(np.float32)


def corpus_poses(corpus: str | Path, split: str, fps: float, mirror: bool) -> np.ndarray:
    """(N, 21, 3) body poses of a corpus split (``MotionSource``), with mirrored copies if asked."""
    from training.prior.gmm import mirror_poses
    from training.synth.motion import MotionSource

    poses = MotionSource(corpus, split=split, fps=fps).poses.astype(np.float64)
    if mirror:
        poses = np.concatenate([poses, mirror_poses(poses)])
    return body_poses(poses)


# ---------------------------------------------------------------------------- training
def _step_generators(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    """Generators of one step, from (seed, step) alone: a resumed run draws what a straight one would."""
    numpy_rng = np.random.default_rng([seed, step])
    torch_rng = torch.Generator().manual_seed(int(numpy_rng.integers(2 ** 62)))
    return numpy_rng, torch_rng


def learning_rate(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    floor = cfg.lr * cfg.final_lr_fraction
    return floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@torch.no_grad()
def evaluate(model: RVPoser, poses: torch.Tensor, body, weights: dict, seed: int, batch: int = 2048) -> dict:
    """Mean loss terms on ``poses`` in eval mode with fixed noise (comparable across steps)."""
    was_training = model.training
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    sums, count = {}, 0
    for start in range(0, len(poses), batch):
        chunk = poses[start:start + batch]
        noise = torch.randn((len(chunk), model.config.latent_dim), generator=generator, dtype=chunk.dtype)
        terms = rvposer_loss(model, chunk, body, weights, noise)
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(chunk)
        count += len(chunk)
    model.train(was_training)
    return {k: v / count for k, v in sums.items()}


LOG_FIELDS = ("step", "elapsed_s", "lr", "train_total", "train_kl", "train_rec", "train_orth", "train_joint_mm",
              "val_total", "val_kl", "val_rec", "val_orth", "val_joint_mm")


def _write_log(out: Path, history: list[dict]) -> None:
    with open(out / "log.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LOG_FIELDS)
        writer.writeheader()
        for row in history:
            writer.writerow({k: row.get(k, "") for k in LOG_FIELDS})


def _plot(out: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    for ax, term in zip(axes, ("total", "kl", "joint_mm", "orth")):
        for split, style in (("train", "-"), ("val", "o-")):
            rows = [r for r in history if f"{split}_{term}" in r]
            if rows:
                ax.plot([r["step"] for r in rows], [r[f"{split}_{term}"] for r in rows], style, label=split, ms=3)
        ax.set_title(term)
        ax.set_xlabel("step")
        ax.set_yscale("log" if term != "kl" else "linear")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=80)
    plt.close(fig)


def _save_checkpoint(path: Path, model, optimizer, model_cfg, train_cfg, step, best_val, history, elapsed) -> None:
    torch.save({"format": CHECKPOINT_FORMAT, "config": model_cfg.to_dict(), "train_config": train_cfg.to_dict(),
                "state_dict": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                "best_val": best_val, "history": history, "elapsed_s": elapsed}, path)


def train_rvposer(train_poses: np.ndarray, val_poses: np.ndarray, out: str | Path, body=None,
                  model_cfg: RVPoserConfig | None = None, train_cfg: TrainConfig | None = None,
                  resume: bool = False, max_minutes: float | None = None, stop_step: int | None = None,
                  progress: bool = True) -> dict:
    """Train on (N, 21, 3) body poses; writes checkpoints and logs to ``out``; returns the summary.

    Stops at ``train_cfg.steps``, or earlier at ``stop_step`` or after ``max_minutes`` of this
    call. ``resume`` continues from ``out/last.pt`` (its configs win)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    body = load_body() if body is None else body
    model_cfg, train_cfg = model_cfg or RVPoserConfig(), train_cfg or TrainConfig()
    last = out / "last.pt"
    checkpoint = torch.load(last, map_location="cpu", weights_only=False) if resume and last.exists() else None
    if checkpoint is not None:
        model_cfg = RVPoserConfig.from_dict(checkpoint["config"])
        train_cfg = TrainConfig.from_dict(checkpoint["train_config"])
    torch.manual_seed(train_cfg.seed)  # the initial weights
    model = RVPoser(model_cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    step, best_val, history, elapsed_before = 0, math.inf, [], 0.0
    if checkpoint is not None:
        model.load_state_dict(checkpoint["state_dict"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        step, best_val = checkpoint["step"], checkpoint["best_val"]
        history, elapsed_before = checkpoint["history"], checkpoint["elapsed_s"]
    train_t = torch.as_tensor(np.asarray(train_poses, np.float32))
    val_t = torch.as_tensor(np.asarray(val_poses, np.float32))
    weights = train_cfg.loss_weights
    end_step = train_cfg.steps if stop_step is None else min(stop_step, train_cfg.steps)
    started = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=train_cfg.steps, initial=step, desc="rvposer", unit="step", dynamic_ncols=True)
    running: dict[str, float] = {}
    running_count = 0
    model.train()

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - started

    def save():
        _save_checkpoint(last, model, optimizer, model_cfg, train_cfg, step, best_val, history, elapsed())

    while step < end_step:
        if max_minutes is not None and time.perf_counter() - started > 60.0 * max_minutes:
            break
        numpy_rng, torch_rng = _step_generators(train_cfg.seed, step)
        batch = train_t[numpy_rng.integers(0, len(train_t), train_cfg.batch_size)]
        noise = torch.randn((len(batch), model_cfg.latent_dim), generator=torch_rng)
        lr = learning_rate(train_cfg, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        terms = rvposer_loss(model, batch, body, weights, noise)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimizer.step()
        step += 1
        for k, v in terms.items():
            running[k] = running.get(k, 0.0) + float(v.detach())
        running_count += 1
        row = None
        if step % train_cfg.log_every == 0 or step == end_step:
            row = {"step": step, "elapsed_s": round(elapsed(), 2), "lr": lr,
                   **{f"train_{k}": v / running_count for k, v in running.items()}}
            running, running_count = {}, 0
        if step % train_cfg.val_every == 0 or step == train_cfg.steps:
            row = row or {"step": step, "elapsed_s": round(elapsed(), 2), "lr": lr}
            val = evaluate(model, val_t, body, weights, train_cfg.seed)
            row.update({f"val_{k}": v for k, v in val.items()})
            if val["total"] < best_val:
                best_val = val["total"]
                _save_checkpoint(out / "best.pt", model, optimizer, model_cfg, train_cfg, step, best_val,
                                 history + [row], elapsed())
        if row is not None:
            history.append(row)
            if bar is not None:
                bar.set_postfix(loss=f"{row.get('train_total', float('nan')):.3f}",
                                mm=f"{row.get('train_joint_mm', float('nan')):.1f}",
                                kl=f"{row.get('train_kl', float('nan')):.1f}")
        if step % train_cfg.checkpoint_every == 0:
            save()
            _write_log(out, history)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    # A final validation when the run stopped between validations (time limit, stop_step).
    if not history or "val_total" not in history[-1] or history[-1]["step"] != step:
        val = evaluate(model, val_t, body, weights, train_cfg.seed)
        history.append({"step": step, "elapsed_s": round(elapsed(), 2), **{f"val_{k}": v for k, v in val.items()}})
        if val["total"] < best_val:
            best_val = val["total"]
            _save_checkpoint(out / "best.pt", model, optimizer, model_cfg, train_cfg, step, best_val, history,
                             elapsed())
    save()
    _write_log(out, history)
    _plot(out, history)
    final_val = {k[4:]: v for k, v in history[-1].items() if k.startswith("val_")}
    return {"steps": step, "elapsed_s": elapsed(), "best_val_total": best_val, "final_val": final_val,
            "config": model_cfg.to_dict(), "train_config": train_cfg.to_dict(),
            "train_poses": int(len(train_t)), "val_poses": int(len(val_t))}


# ---------------------------------------------------------------------------- export
def _linear(layer: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    return layer.weight.detach().double().numpy().copy(), layer.bias.detach().double().numpy().copy()


def _fold(bn: nn.BatchNorm1d | None, weight: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """W (s * x + t) + b with the eval-mode batch norm x -> s * x + t folded in."""
    if bn is None:
        return weight, bias
    scale = bn.weight.detach().double().numpy() / np.sqrt(bn.running_var.detach().double().numpy() + bn.eps)
    shift = bn.bias.detach().double().numpy() - scale * bn.running_mean.detach().double().numpy()
    return weight * scale[None, :], bias + weight @ shift


def to_numpy_prior(model: RVPoser, notice: str = CMU_NOTICE, source: str = "") -> VAEPosePrior:
    """The run-time prior: encoder mean path and decoder as plain arrays, batch norms folded."""
    model = model.eval()
    encoder, pending_bn = [], None
    for module in model.encoder:
        if isinstance(module, nn.Linear):
            encoder.append(_fold(pending_bn, *_linear(module)))
            pending_bn = None
        elif isinstance(module, nn.BatchNorm1d):
            pending_bn = module
        elif not isinstance(module, nn.LeakyReLU):
            raise TypeError(f"cannot export encoder module {type(module).__name__}")
    mean = _fold(pending_bn, *_linear(model.mean_head))
    decoder = [_linear(m) for m in model.decoder if isinstance(m, nn.Linear)]
    return VAEPosePrior(encoder, mean, decoder, model.config.activation_slope, BODY_JOINTS, model.config.input_repr,
                        name="rvposer", notice=notice, source=source)


def export(checkpoint: str | Path, out: str | Path = DEFAULT_VAE_PRIOR_FILE) -> VAEPosePrior:
    data = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = load_rvposer(checkpoint)
    cfg = data["config"]
    source = (f"RVPoser (latent {cfg['latent_dim']}, hidden {cfg['hidden']}, input {cfg['input_repr']}) "
              f"from {Path(checkpoint).name} at step {data['step']}")
    prior = to_numpy_prior(model, source=source)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    prior.save(out, joint_names=[SMPL_JOINT_NAMES[j] for j in BODY_JOINTS])
    return prior


# ---------------------------------------------------------------------------- CLI
def _cmd_train(args) -> int:
    torch.set_num_threads(args.threads)
    corpus = Path(args.corpus)
    if not corpus.is_dir():
        print(f"error: corpus not found: {corpus}", file=sys.stderr)
        return 1
    train_poses = corpus_poses(corpus, "train", args.fps, mirror=not args.no_mirror)
    val_poses = corpus_poses(corpus, "val", args.fps, mirror=False)
    model_cfg = RVPoserConfig(hidden=args.hidden, latent_dim=args.latent_dim, input_repr=args.input_repr)
    weights = dict(DEFAULT_LOSS_WEIGHTS)
    for item in args.loss_weight:
        key, _, value = item.partition("=")
        if key not in weights:
            print(f"error: unknown loss weight '{key}' (have {', '.join(weights)})", file=sys.stderr)
            return 1
        weights[key] = float(value)
    train_cfg = TrainConfig(steps=args.steps, batch_size=args.batch, lr=args.lr, seed=args.seed, loss_weights=weights)
    print(f"train poses {len(train_poses)} (mirrored: {not args.no_mirror}), val poses {len(val_poses)}", flush=True)
    summary = train_rvposer(train_poses, val_poses, args.out, model_cfg=model_cfg, train_cfg=train_cfg,
                            resume=args.resume, max_minutes=args.minutes)
    out = Path(args.out)
    model = load_rvposer(out / "best.pt")
    summary["metrics"] = sample_metrics(model, val_poses, train_poses, load_body(), seed=args.seed)
    summary["corpus"] = str(corpus)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: summary[k] for k in ("steps", "elapsed_s", "best_val_total", "final_val", "metrics")},
                     indent=1))
    return 0


def _cmd_export(args) -> int:
    prior = export(args.checkpoint, args.out)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1e6:.2f} MB): {prior.source}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.prior.rvposer", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train the VAE on a corpus")
    t.add_argument("--corpus", required=True, help="prepared motion corpus (per-clip npz, splits.json)")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--minutes", type=float, default=None, help="stop after this much wall time")
    t.add_argument("--steps", type=int, default=TrainConfig.steps, help="cosine schedule length (default %(default)s)")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--hidden", type=int, default=RVPoserConfig.hidden)
    t.add_argument("--latent-dim", type=int, default=RVPoserConfig.latent_dim)
    t.add_argument("--input-repr", default=RVPoserConfig.input_repr, choices=("matrix", "6d"))
    t.add_argument("--batch", type=int, default=TrainConfig.batch_size)
    t.add_argument("--lr", type=float, default=TrainConfig.lr)
    t.add_argument("--fps", type=float, default=10.0, help="frames per second kept from each clip")
    t.add_argument("--no-mirror", action="store_true", help="do not add left/right mirrored poses")
    t.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    t.add_argument("--loss-weight", action="append", default=[], metavar="TERM=W",
                   help=f"override a loss weight (defaults {DEFAULT_LOSS_WEIGHTS})")
    e = sub.add_parser("export", help="write the run-time numpy prior")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--out", default=str(DEFAULT_VAE_PRIOR_FILE), help="default: %(default)s")
    args = parser.parse_args(argv)
    return _cmd_train(args) if args.command == "train" else _cmd_export(args)


if __name__ == "__main__":
    sys.exit(main())
