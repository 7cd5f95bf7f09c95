"""SO(3) Jacobians that map axis-angle changes to rotation increments (batched numpy).

With ``exp(a + da) = exp(J_l(a) da) exp(a)`` to first order, ``J_l`` is the left Jacobian. The
fitters move joints by world-frame increments ``omega`` (see ``jacobians.update_local_rotations``),
whose local left increment is ``P^T omega`` (``P`` the parent's world rotation); so
``omega = P J_l(a) da`` and ``da = J_l(a)^-1 P^T omega``.
"""

from __future__ import annotations

import numpy as np

from ..rotations import skew

SERIES_ANGLE = 1e-4  # below this angle use Taylor series
# J_l^-1 is singular at pi (the axis-angle chart folds there); keep the angle just below it.
MAX_ANGLE = np.pi - 1e-3


def left_jacobian(a: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3): I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2, K = [a]x."""
    a = np.asarray(a, dtype=np.float64)
    t = np.linalg.norm(a, axis=-1)[..., None, None]
    small = t < SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    t2 = t * t
    c1 = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    c2 = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    k = skew(a)
    return np.eye(3) + c1 * k + c2 * (k @ k)


def left_jacobian_inverse(a: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3): I - K/2 + (1/t^2 - (1 + cos t) / (2 t sin t)) K^2."""
    a = np.asarray(a, dtype=np.float64)
    t = np.linalg.norm(a, axis=-1)[..., None, None]
    small = t < SERIES_ANGLE
    ts = np.clip(np.where(small, 1.0, t), SERIES_ANGLE, MAX_ANGLE)
    c2 = np.where(small, 1.0 / 12.0 + t * t / 720.0,
                  1.0 / (ts * ts) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    k = skew(a)
    return np.eye(3) - 0.5 * k + c2 * (k @ k)
