"""The balanced sample source (``source.kind = "balanced"`` in a training config).

    python -m training.train --config balanced_ours --corpus CORPUS --val-bench VAL --out RUN \\
        --set source.balance.relevance=REL.npz --set source.balance.prior=PRIOR.pt

Wraps the corpus source of ``training.synth`` (``MotionSource`` -> ``Synthesizer``) and changes what
it draws, never how a sample is synthesized:

* every frame's relevance rho (``training/balance/relevance.py``, looked up in the training split's
  table; a frame the table skipped takes its nearest neighbour's) is its loss weight
  (``MotionFrames.weights`` -> ``SynthBatch.weights`` -> ``landmark_loss``) when
  ``balance.weights`` is on, else 1;
* tail anchors (``training/balance/anchors.py``: rho > mean + k std) are left out of the frames
  drawn (``balance.exclude_anchors``);
* a share ``balance.oversample_share`` of every batch (rounded to whole samples, the same count in
  every batch) is new poses: latents from ``sample_latents`` (``balance.method``), decoded by the
  prior into the 21 body joints, the rest (root orientation, translation, shape, hands) from a
  random drawn (non-anchor) training frame, frame index -1. (The donor's translation can leave a
  generated crouch in the air or a lunge's foot below the floor; the network never sees height:
  its input is normalized from the cloud alone.)

The weight of a generated pose (``balance.oversample_weight``, only with ``balance.weights``; else 1):

* ``"mean"`` (default): the mean rho of the frames drawn from (3.8 on CMU), so that a generated
  pose weighs what an average real frame does and "ours" = "sampling" (the same share of the loss
  on generated poses) + "relevance" (rho among the real frames): the ablation's two halves add up.
* ``"rho"``: its own relevance through the same prior and sigma. Measured on CMU this is not
  rarity but the VAE's round trip failing off its data manifold: SLERP blends of anchors come back
  with median rho 56 (their anchors' median: 15; over 10 % clamped at ``RHO_MAX``), lerp 33,
  z ~ N(0, I) 6; a quarter of the batch would carry ~85 % of the loss.
* ``"one"``: 1, less than any real frame (rho >= 2).

Every random draw goes through the synthesizer's numpy generator (and its torch generator for the
synthesis), so ``state_dict``/``load_state_dict`` (inherited from ``SynthSource``) keep a resumed run
exact; decoding is deterministic.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from noisetail_addon.core.fit.prior import BODY_JOINTS
from training.balance.anchors import (
    DEFAULT_ANCHOR_K, DEFAULT_BLEND_MAX, DEFAULT_LATENT_NOISE, METHODS, anchor_threshold, sample_latents,
)
from training.balance.relevance import RelevanceTable, reconstruction_error, relevance_from_error
from training.synth.motion import MotionFrames, MotionSource
from training.synth.synth import StageTimer
from training.synth.calibration import CalibrationPoseMix
from training.train import SynthSource, make_synth_source, register_source

SOURCE_KIND = "balanced"
OVERSAMPLE_WEIGHTS = ("mean", "rho", "one")


@dataclass
class BalanceSettings:
    """``source.balance`` of a training config (module text)."""

    relevance: str | None = None  # relevance table (.npz) of the training split
    prior: str | None = None  # RVPoser checkpoint; needed when oversampling
    weights: bool = True  # rho as the loss weight
    exclude_anchors: bool = True
    anchor_k: float = DEFAULT_ANCHOR_K
    oversample_share: float = 0.0  # of every batch
    method: str = "slerp"  # "slerp" | "lerp" | "random"
    latent_noise: float = DEFAULT_LATENT_NOISE  # s
    blend_max: float = DEFAULT_BLEND_MAX  # B
    oversample_weight: str = "mean"  # "mean" | "rho" | "one" (module text)

    @classmethod
    def from_dict(cls, data: dict | None) -> "BalanceSettings":
        data = dict(data or {})
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown source.balance keys: {sorted(unknown)}")
        settings = cls(**data)
        if settings.method not in METHODS:
            raise ValueError(f"source.balance.method '{settings.method}' is not one of {', '.join(METHODS)}")
        if settings.oversample_weight not in OVERSAMPLE_WEIGHTS:
            raise ValueError(f"source.balance.oversample_weight must be one of {OVERSAMPLE_WEIGHTS}")
        if not 0.0 <= settings.oversample_share <= 1.0:
            raise ValueError("source.balance.oversample_share must lie in [0, 1]")
        return settings


def oversample_count(batch_size: int, share: float) -> int:
    return int(round(batch_size * share))


class BalancedSource(SynthSource):
    """Relevance-weighted, anchor-free, oversampled frames for a ``Synthesizer`` on a ``MotionSource``."""

    def __init__(self, synth, settings: BalanceSettings, table: RelevanceTable, prior=None, body=None):
        super().__init__(synth)
        motion = synth.motion
        # Calibration poses (source.calibration_share) are mixed into the drawn frames here, after
        # the relevance-weighted draw from the corpus underneath them.
        self.calibration = motion if isinstance(motion, CalibrationPoseMix) else None
        if self.calibration is not None:
            motion = self.calibration.base
        if not isinstance(motion, MotionSource):
            raise TypeError("the balanced source needs a corpus (source.corpus): relevance is per corpus frame")
        self.settings, self.table, self.prior, self.body = settings, table, prior, body if body is not None else synth.body
        self.motion = motion
        rows = table.lookup(motion.files, motion.clip_of_frame, motion.frame_in_clip)
        self.frame_rho = table.rho[rows].astype(np.float32)
        self.threshold = anchor_threshold(table.rho, settings.anchor_k)
        self.frame_is_anchor = self.frame_rho > self.threshold
        self.pool = np.flatnonzero(~self.frame_is_anchor) if settings.exclude_anchors else np.arange(len(motion))
        if not len(self.pool):
            raise ValueError("every training frame is a tail anchor: lower source.balance.anchor_k")
        self.anchor_latents = table.latent[table.rho > self.threshold]
        self.pool_mean_rho = float(self.frame_rho[self.pool].mean())
        if settings.oversample_share > 0:
            if prior is None:
                raise ValueError("oversampling (source.balance.oversample_share > 0) needs the prior (source.balance.prior)")
            if settings.method != "random" and len(self.anchor_latents) < 2:
                raise ValueError(f"{settings.method} oversampling needs >= 2 tail anchors, the table has "
                                 f"{len(self.anchor_latents)} (lower source.balance.anchor_k)")

    def describe(self) -> dict:
        return {"frames": int(len(self.motion)), "pool": int(len(self.pool)),
                "excluded_anchor_frames": int(len(self.motion) - len(self.pool)),
                "anchors": int(len(self.anchor_latents)), "threshold": float(self.threshold),
                "tail_share": float(self.frame_is_anchor.mean()), "pool_mean_rho": self.pool_mean_rho,
                **dataclasses.asdict(self.settings)}

    def sample(self, batch_size: int, timings: dict | None = None):
        with StageTimer(timings, self.synth.device)("motion"):
            frames = self.frames(batch_size)
        return self.synth.synthesize(frames, timings)

    def frames(self, batch_size: int) -> MotionFrames:
        """The body parameters of one batch: drawn real frames, then oversampled poses."""
        rng = self.synth.rng
        extra = oversample_count(batch_size, self.settings.oversample_share)
        picked = self.pool[rng.integers(0, len(self.pool), batch_size - extra)]
        real = self.motion.frames(picked)
        real.weights = self.frame_rho[picked] if self.settings.weights else np.ones(len(picked), np.float32)
        if self.calibration is not None:
            real, replaced = self.calibration.apply(real, rng)
            real.weights = np.array(real.weights, copy=True)
            # A calibration pose is common motion, not the corpus frame it replaced: the pool's mean rho.
            real.weights[replaced] = self.pool_mean_rho if self.settings.weights else 1.0
        if not extra:
            return real
        new = self.oversampled(extra)
        return MotionFrames(*(np.concatenate([getattr(real, f.name), getattr(new, f.name)])
                              for f in dataclasses.fields(MotionFrames)))

    @torch.no_grad()
    def oversampled(self, count: int) -> MotionFrames:
        rng, s = self.synth.rng, self.settings
        latents = sample_latents(self.anchor_latents, count, s.method, rng, s.latent_noise, s.blend_max)
        body_pose = self.prior.decode(torch.as_tensor(latents)).reshape(count, len(BODY_JOINTS), 3).float()
        donors = self.motion.frames(self.pool[rng.integers(0, len(self.pool), count)])
        poses = donors.poses.copy()
        poses[:, BODY_JOINTS] = body_pose.numpy()
        if s.weights and s.oversample_weight == "rho":
            epsilon = reconstruction_error(self.prior, body_pose, self.body).epsilon.numpy()
            weights = relevance_from_error(epsilon, self.table.sigma, self.table.rho_max).astype(np.float32)
        elif s.weights and s.oversample_weight == "mean":
            weights = np.full(count, self.pool_mean_rho, np.float32)
        else:
            weights = np.ones(count, np.float32)
        return MotionFrames(poses, donors.trans, donors.betas, donors.clip, np.full(count, -1, np.int32), weights)


def make_balanced_source(cfg, body, layout, device, seed: int) -> BalancedSource:
    settings = BalanceSettings.from_dict(cfg.source.balance)
    if not settings.relevance:
        raise ValueError("source.kind 'balanced' needs source.balance.relevance (python -m training.balance relevance)")
    table = RelevanceTable.load(settings.relevance)
    prior = None
    if settings.prior:
        from training.prior.rvposer import load_rvposer

        prior = load_rvposer(settings.prior)
    synth = make_synth_source(cfg, body, layout, device, seed).synth
    return BalancedSource(synth, settings, table, prior, body)


register_source(SOURCE_KIND, make_balanced_source)
