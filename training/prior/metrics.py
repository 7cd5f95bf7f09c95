"""Sample metrics of a pose prior (the paper's supplement): FID and DIV of generated poses.

Feature space (the supplement does not fix one; NoiseTail's choice): the 24 joint positions of a
pose on the mean-shape body, root at identity and zero translation (``kinematics.joints_from_body_pose``),
made root-relative and flattened (72 values, metres), then multiplied by a FIXED random projection
(``FEATURE_DIM`` = 32 columns, entries N(0, 1 / FEATURE_DIM), drawn from ``PROJECTION_SEED``) so
that the covariances are well conditioned on a few thousand poses. Random projections keep
distances (Johnson-Lindenstrauss), so the features stay in metres.

* FID: the Frechet distance between Gaussians fitted to two feature sets,
  ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^(1/2))`` (m^2);
* DIV: the mean feature distance over ``DIVERSITY_PAIRS`` random pairs of one set (m, seeded).

``sample_metrics`` compares poses decoded from z ~ N(0, I) with the real val poses and reports
the indicator values of real data (val vs train: the FID a perfect generator would get with this
much data, and the real sets' DIVs).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import linalg

from training.prior.kinematics import joints_from_body_pose

FEATURE_DIM = 32
PROJECTION_SEED = 0
DIVERSITY_PAIRS = 2000
JOINT_FEATURES = 24 * 3


def projection(dim: int = FEATURE_DIM, seed: int = PROJECTION_SEED, inputs: int = JOINT_FEATURES) -> np.ndarray:
    """(inputs, dim) the fixed random projection."""
    return np.random.default_rng(seed).normal(0.0, 1.0 / np.sqrt(dim), (inputs, dim))


def pose_features(body_pose: np.ndarray, body, dim: int = FEATURE_DIM, seed: int = PROJECTION_SEED) -> np.ndarray:
    """(N, 21, 3) body axis-angles -> (N, dim) projected root-relative joint positions (m)."""
    with torch.no_grad():
        joints = joints_from_body_pose(torch.as_tensor(np.asarray(body_pose), dtype=torch.float64), body).numpy()
    joints = joints - joints[:, :1]
    flat = joints.reshape(len(joints), -1)
    return flat @ projection(dim, seed, flat.shape[1])


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """FID between feature sets (N, D) and (M, D)."""
    mu_a, mu_b = a.mean(0), b.mean(0)
    cov_a, cov_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = linalg.sqrtm(cov_a @ cov_b)
    root = np.real(root)  # numerical noise gives tiny imaginary parts
    return float(((mu_a - mu_b) ** 2).sum() + np.trace(cov_a + cov_b - 2.0 * root))


def diversity(features: np.ndarray, pairs: int = DIVERSITY_PAIRS, seed: int = 0) -> float:
    """DIV: mean distance between ``pairs`` random (distinct) pairs of rows."""
    rng = np.random.default_rng(seed)
    first = rng.integers(0, len(features), pairs)
    second = (first + rng.integers(1, len(features), pairs)) % len(features)  # never the same row
    return float(np.linalg.norm(features[first] - features[second], axis=-1).mean())


def sample_metrics(model, val_poses: np.ndarray, train_poses: np.ndarray, body, seed: int = 0,
                   count: int | None = None) -> dict:
    """FID / DIV of ``count`` (default: as many as val poses) samples vs the val poses, and the
    real-data indicators (val vs an equally large random subset of train)."""
    rng = np.random.default_rng(seed)
    count = len(val_poses) if count is None else count
    model = model.eval()
    with torch.no_grad():
        z = torch.as_tensor(rng.standard_normal((count, model.config.latent_dim)), dtype=torch.float32)
        samples = model.decode(z).double().numpy()
    train_subset = np.asarray(train_poses)[rng.choice(len(train_poses), size=min(count, len(train_poses)),
                                                      replace=False)]
    f_samples, f_val, f_train = (pose_features(x, body) for x in (samples, val_poses, train_subset))
    return {"feature": f"root-relative joints (m) x random projection {JOINT_FEATURES}->{FEATURE_DIM} "
                       f"(seed {PROJECTION_SEED})", "samples": int(count),
            "fid_samples_vs_val": frechet_distance(f_samples, f_val),
            "div_samples": diversity(f_samples, seed=seed),
            "fid_indicator_val_vs_train": frechet_distance(f_val, f_train),
            "div_indicator_val": diversity(f_val, seed=seed), "div_indicator_train": diversity(f_train, seed=seed)}
