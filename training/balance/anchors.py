"""Tail anchors and latent oversampling (the paper's balanced sampling).

Tail anchors are the training frames whose relevance lies beyond ``mean + k * std`` of the split's
rho (``anchor_mask``; ``k`` = ``source.balance.anchor_k``, default ``DEFAULT_ANCHOR_K``). They are
kept out of the frames the balanced source draws (``training/balance/source.py``): the model sees the
tail only through new poses generated around it, and the tail benchmark
(``python -m training.balance tail-bench``) is drawn from the held-out val/test split, so neither
measures memorized frames. Their prior latents (posterior means, ``RelevanceTable.latent``) form
the anchor set A.

``sample_latents(anchors, count, method, rng, s, B)`` makes new latents:

* ``"slerp"``: anchors i != j, z_i ~ N(a_i, s^2 I), z_j ~ N(a_j, s^2 I), b ~ U(0, B), and the
  spherical blend ``slerp(z_i, z_j, b)``: the direction moves along the great circle, the norm
  linearly from |z_i| to |z_j|. A Gaussian VAE's latents of real poses live near a shell of radius
  ~sqrt(D); a straight (linear) blend of two distinct tail latents cuts through the inside of the
  shell, towards the origin, which decodes to the *mean* pose: the opposite of a tail sample.
* ``"lerp"``: the linear blend ``(1 - b) z_i + b z_j`` (the ablation's foil).
* ``"random"``: z ~ N(0, I), the prior's own distribution (no anchors).

i and j are drawn as an ordered pair, so b ~ U(0, 1) covers each arc once from each end; B < 1
keeps blends nearer their first anchor. The decoded body pose (joints 1..21) is completed by a
random real training frame (``source.py``): its root orientation, translation, shape and hands.
"""

from __future__ import annotations

import numpy as np

DEFAULT_ANCHOR_K = 2.0  # standard deviations of rho above its mean
# s: latent std around each anchor, about the prior's own posterior spread (the CMU RVPoser's
# posterior scale: median 0.12, mean 0.16 per axis), so a draw stays a pose the anchor could be.
DEFAULT_LATENT_NOISE = 0.1
DEFAULT_BLEND_MAX = 1.0  # B: blend factors b ~ U(0, B)
METHODS = ("slerp", "lerp", "random")
# Below this angle (radians) between two latents slerp's sin(omega) denominator is ill-conditioned;
# the great-circle arc is then a straight segment to float precision, so lerp the direction.
SLERP_MIN_ANGLE = 1e-6


def anchor_threshold(rho: np.ndarray, k: float = DEFAULT_ANCHOR_K) -> float:
    rho = np.asarray(rho, dtype=np.float64)
    return float(rho.mean() + k * rho.std())


def anchor_mask(rho: np.ndarray, k: float = DEFAULT_ANCHOR_K) -> np.ndarray:
    """Which frames are tail anchors: rho > mean(rho) + k std(rho)."""
    return np.asarray(rho) > anchor_threshold(rho, k)


def slerp(p: np.ndarray, q: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Spherical blend of latents p, q (N, D) at b (N,): direction along the great circle from p to
    q, norm linear between |p| and |q|; b = 0 gives p, b = 1 gives q."""
    b = np.asarray(b, dtype=np.float64)[:, None]
    p_norm = np.linalg.norm(p, axis=1, keepdims=True)
    q_norm = np.linalg.norm(q, axis=1, keepdims=True)
    p_dir = p / np.maximum(p_norm, np.finfo(np.float64).tiny)
    q_dir = q / np.maximum(q_norm, np.finfo(np.float64).tiny)
    omega = np.arccos(np.clip((p_dir * q_dir).sum(1, keepdims=True), -1.0, 1.0))
    sin_omega = np.sin(omega)
    straight = omega < SLERP_MIN_ANGLE
    safe = np.where(straight, 1.0, sin_omega)
    w_p = np.where(straight, 1.0 - b, np.sin((1.0 - b) * omega) / safe)
    w_q = np.where(straight, b, np.sin(b * omega) / safe)
    direction = w_p * p_dir + w_q * q_dir
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), np.finfo(np.float64).tiny)
    return direction * ((1.0 - b) * p_norm + b * q_norm)


def lerp(p: np.ndarray, q: np.ndarray, b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)[:, None]
    return (1.0 - b) * p + b * q


def sample_latents(anchors: np.ndarray, count: int, method: str, rng: np.random.Generator,
                   s: float = DEFAULT_LATENT_NOISE, blend_max: float = DEFAULT_BLEND_MAX) -> np.ndarray:
    """``count`` new latents (count, D) float32 from the anchor latents (A, D) (module text).
    Every draw comes from ``rng``, so a generator state reproduces the batch."""
    anchors = np.asarray(anchors, dtype=np.float64)
    if method not in METHODS:
        raise ValueError(f"unknown oversampling method '{method}' (one of {', '.join(METHODS)})")
    if method == "random":
        return rng.standard_normal((count, anchors.shape[1])).astype(np.float32)
    if len(anchors) < 2:
        raise ValueError(f"{method} oversampling needs at least 2 tail anchors, got {len(anchors)}")
    first = rng.integers(0, len(anchors), count)
    second = (first + rng.integers(1, len(anchors), count)) % len(anchors)  # any anchor but the first
    z_first = anchors[first] + s * rng.standard_normal((count, anchors.shape[1]))
    z_second = anchors[second] + s * rng.standard_normal((count, anchors.shape[1]))
    b = rng.uniform(0.0, blend_max, count)
    blend = slerp if method == "slerp" else lerp
    return blend(z_first, z_second, b).astype(np.float32)
