"""Validation of a landmark model on a fixed set: inputs prepared by the numpy core exactly as
at run time, metrics of ``training.metrics``, and the dead-channel check."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from noisetail_addon.core import render
from training.configs import TrainConfig
from training.metrics import landmark_metrics
from training.models import LandmarkNet
from training.sources import motion_for, synth_config_for
from training.synth import Synthesizer


def model_inputs(config, cloud, mask) -> tuple[tuple[np.ndarray, ...], render.NormalizationParams]:
    """The network inputs of raw world clouds (N, P, 3) for a model config, prepared by the numpy
    core exactly as at run time: depth views for the UNet, the normalized cloud for point models."""
    if getattr(config, "needs_depth", True):
        depth, params = render.render_input(cloud, mask, render.RenderConfig(config.resolution))
        return (depth.astype(np.float32),), params
    points, keep, params = render.normalized_cloud(cloud, mask)
    return (points, keep), params


@dataclass
class ValSet:
    """Fixed frames: the model's inputs prepared by the numpy core (exactly as at run time) and truth."""

    inputs: tuple  # the network's input arrays: (depth (N, 2, R, R),) or (points (N, P, 3), mask (N, P))
    centre: np.ndarray  # (N, 3)
    scale: np.ndarray  # (N,)
    landmarks: np.ndarray  # (N, L, 3) metres, the model's landmark order (NaN where the set lacks one)
    name: str

    @classmethod
    def from_clouds(cls, cloud, mask, landmarks, config, name: str) -> "ValSet":
        """``config``: the model config (``UNetConfig`` or ``PointConfig``), or a resolution (a UNet's)."""
        if isinstance(config, int):
            from training.models import UNetConfig

            config = UNetConfig(resolution=config)
        inputs, params = model_inputs(config, cloud, mask)
        return cls(inputs, params.centre, params.scale, np.asarray(landmarks, np.float64), name)

    @property
    def depth(self) -> np.ndarray:
        return self.inputs[0]

    def __len__(self):
        return len(self.inputs[0])


def load_val_set(cfg: TrainConfig, body, layout, config) -> ValSet:
    """``config``: the model config whose inputs to prepare."""
    frames = cfg.val.frames
    if cfg.val.bench:
        from training.data.benchset import load_benchset

        meta, arrays = load_benchset(cfg.val.bench)
        labels = [str(x) for x in meta["layout"]["landmark_labels"]]
        truth = align_landmarks(arrays["landmarks"][:frames], labels, layout.landmark_labels)
        return ValSet.from_clouds(arrays["cloud"][:frames], arrays["mask"][:frames], truth, config,
                                  f"bench:{cfg.val.bench}")
    # A fixed synthetic set: corpus frames of the val split (or random poses), no augmentation.
    try:
        motion = motion_for(cfg, cfg.val.split, body)
    except (KeyError, ValueError):
        motion = motion_for(cfg, cfg.source.split, body)
    resolution = getattr(config, "resolution", config)
    synth = Synthesizer(body, layout, synth_config_for(cfg, cfg.val.preset, resolution, augment=False),
                        motion=motion, device="cpu", seed=cfg.val.seed)
    with torch.no_grad():
        batch = synth.sample(frames)
    return ValSet.from_clouds(batch.cloud.numpy(), batch.mask.numpy(), batch.targets_world.numpy(), config,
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
def predict_norm(net: LandmarkNet, inputs, device, batch_size: int = 64, amp: str = "none"):
    """Normalized landmarks and sigmas (N, L, 3) of the input arrays (a tuple, or one depth array)."""
    from training.trainer import autocast

    inputs = inputs if isinstance(inputs, tuple) else (inputs,)
    was_training = net.training
    net.eval()
    outs, sigmas = [], []
    for start in range(0, len(inputs[0]), batch_size):
        xs = [torch.as_tensor(a[start:start + batch_size], device=device) for a in inputs]
        with autocast(device, amp):
            out = net(*xs)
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
    pred_norm, _ = predict_norm(net, val.inputs, device, batch_size)
    pred = render.NormalizationParams(val.centre, val.scale).invert(pred_norm)
    metrics = landmark_metrics(pred, val.landmarks, num_markers)
    return (metrics, pred_norm) if with_predictions else metrics


def flat_landmarks(pred_norm: np.ndarray, labels: list[str]) -> list[str]:
    """The landmarks whose predictions do not move over the frames (dead heatmap channels)."""
    spread = np.asarray(pred_norm, dtype=np.float64).std(axis=0).max(axis=-1)  # (L,)
    return [labels[k] for k in np.flatnonzero(spread < FLAT_LANDMARK_STD)]

