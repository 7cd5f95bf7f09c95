"""Synthetic motion and landmark noise for developing and testing the fitters (numpy only).

``smooth_motion`` makes a plausible-looking take (keyframe poses from the pose prior, blended,
a wandering root); ``data_noise`` applies the paper's input corruption to landmarks (occlusion,
shift of a few markers by U(-M, M), jitter — ghosts do not apply to labeled landmarks);
``model_noise`` stands in for a landmark model's errors until one ships (per-landmark Gaussian
noise of a fixed random scale plus gross outliers: mislabels, swaps, hallucinations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_axis_angle
from .prior import GaussianPosePrior


def _slerp_axis_angle(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-joint quaternion slerp between axis-angle poses a, b (J, 3) at times t (T,)."""
    qa, qb = matrix_to_quaternion(axis_angle_to_matrix(a)), matrix_to_quaternion(axis_angle_to_matrix(b))
    dot = (qa * qb).sum(-1, keepdims=True)
    qb = np.where(dot < 0, -qb, qb)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    small = omega < 1e-6
    s = np.where(small, 1.0, np.sin(omega))
    t = t[:, None, None]
    wa = np.where(small, 1 - t, np.sin((1 - t) * omega) / s)
    wb = np.where(small, t, np.sin(t * omega) / s)
    q = wa * qa + wb * qb
    return quaternion_to_axis_angle(q / np.linalg.norm(q, axis=-1, keepdims=True))


def smooth_motion(prior: GaussianPosePrior, num_frames: int, fps: float, rng: np.random.Generator,
                  key_seconds: float = 0.6, pose_scale: float = 0.8, num_joints: int = 24):
    """(poses (F, J, 3) axis-angle, trans (F, 3)) of a smooth random take, Y up, ~1 m above ground."""
    keys = max(2, int(np.ceil(num_frames / (key_seconds * fps))) + 1)
    key_poses = np.zeros((keys, num_joints, 3))
    key_poses[:, prior.joints] = (pose_scale * prior.sample(keys, rng) + (1 - pose_scale) * prior.means[0]).reshape(
        keys, -1, 3)
    yaw = np.cumsum(rng.normal(0, 0.6, keys))
    key_poses[:, 0] = np.stack([rng.normal(0, 0.1, keys), yaw, rng.normal(0, 0.1, keys)], -1)
    span = num_frames / (keys - 1)
    poses = np.zeros((num_frames, num_joints, 3))
    for f0 in range(keys - 1):
        lo, hi = int(round(f0 * span)), min(num_frames, int(round((f0 + 1) * span)))
        if hi <= lo:
            continue
        t = (np.arange(lo, hi) - f0 * span) / span
        t = 0.5 - 0.5 * np.cos(np.pi * np.clip(t, 0, 1))  # ease in/out
        poses[lo:hi] = _slerp_axis_angle(key_poses[f0], key_poses[f0 + 1], t)
    speed = 0.8  # m/s along a wandering heading
    heading = np.interp(np.arange(num_frames), np.linspace(0, num_frames - 1, keys), yaw)
    step = speed / fps * np.stack([np.sin(heading), np.zeros(num_frames), np.cos(heading)], -1)
    trans = np.cumsum(step, axis=0) + np.array([0.0, 0.0, 0.0])
    trans[:, 1] += 0.02 * np.sin(np.arange(num_frames) / fps * 2 * np.pi * 1.8)
    return poses, trans


@dataclass
class NoiseReport:
    occluded: np.ndarray  # (F, L) bool
    shifted: np.ndarray  # (F, L) bool
    outliers: np.ndarray  # (F, L) bool


def data_noise(landmarks: np.ndarray, num_markers: int, rng: np.random.Generator, occlusion_prob=0.7,
               occlusion_count=(1, 8), shift_prob=0.8, shift_count=8, shift_max=0.02, jitter_sigma=0.0,
               landmark_shift: bool = True):
    """The paper's input corruption (supplement Sec. 3.2) on landmarks (F, L, 3): occluded markers
    become NaN (joints are never occluded: a model completes them), up to ``shift_count``
    landmarks move by U(-shift_max, shift_max) per axis, everything jitters by ``jitter_sigma``.
    Defaults are NoiseTail's "paper" preset (training/synth/config.py)."""
    out = landmarks.copy()
    num_frames, num_landmarks = landmarks.shape[:2]
    occluded = np.zeros((num_frames, num_landmarks), dtype=bool)
    shifted = np.zeros((num_frames, num_landmarks), dtype=bool)
    shift_pool = num_landmarks if landmark_shift else num_markers
    for f in range(num_frames):
        if rng.random() < occlusion_prob:
            k = rng.integers(occlusion_count[0], occlusion_count[1] + 1)
            occluded[f, rng.choice(num_markers, size=min(k, num_markers), replace=False)] = True
        if rng.random() < shift_prob:
            k = rng.integers(1, shift_count + 1)
            idx = rng.choice(shift_pool, size=min(k, shift_pool), replace=False)
            shifted[f, idx] = True
            out[f, idx] += rng.uniform(-shift_max, shift_max, (len(idx), 3))
    if jitter_sigma > 0:
        out += rng.normal(0, jitter_sigma, out.shape)
    out[occluded] = np.nan
    return out, NoiseReport(occluded, shifted, np.zeros_like(occluded))


def model_noise(landmarks: np.ndarray, rng: np.random.Generator, sigma_range=(0.003, 0.015),
                joint_sigma_scale: float = 1.5, num_markers: int | None = None, outlier_prob: float = 0.04,
                outlier_range=(0.05, 0.25), scales: np.ndarray | None = None):
    """A landmark model's errors: each landmark has its own noise scale (drawn once from
    ``sigma_range``, joints ``joint_sigma_scale`` times larger) and with ``outlier_prob`` per
    sample a gross error of ``outlier_range`` metres in a random direction. Returns
    (noisy, scales (L,), outlier mask)."""
    num_frames, num_landmarks = landmarks.shape[:2]
    if scales is None:
        scales = rng.uniform(*sigma_range, num_landmarks)
        if num_markers is not None:
            scales[num_markers:] *= joint_sigma_scale
    out = landmarks + rng.normal(size=landmarks.shape) * scales[None, :, None]
    outliers = rng.random((num_frames, num_landmarks)) < outlier_prob
    direction = rng.normal(size=(int(outliers.sum()), 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    out[outliers] += direction * rng.uniform(*outlier_range, (len(direction), 1))
    return out, scales, outliers


def replace_with_outliers(landmarks: np.ndarray, fraction: float, rng: np.random.Generator, radius=(0.1, 0.4)):
    """Replace ``fraction`` of each frame's landmarks by points ``radius`` metres away (gross outliers)."""
    out = landmarks.copy()
    num_frames, num_landmarks = landmarks.shape[:2]
    mask = np.zeros((num_frames, num_landmarks), dtype=bool)
    count = int(round(fraction * num_landmarks))
    for f in range(num_frames):
        mask[f, rng.choice(num_landmarks, size=count, replace=False)] = True
    direction = rng.normal(size=(int(mask.sum()), 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    out[mask] += direction * rng.uniform(*radius, (len(direction), 1))
    return out, mask
