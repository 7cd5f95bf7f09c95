"""Barron's general robust loss (CVPR 2019), with the derivatives the fitters need.

    rho(x, alpha, c) = |alpha - 2| / alpha * (((x / c)^2 / |alpha - 2| + 1)^(alpha / 2) - 1)

alpha = 2 is L2, 1 pseudo-Huber, 0 Cauchy (log), -2 Geman-McClure, -inf Welsch. The removable
singularities at alpha = 0 and 2 are stepped around by nudging alpha by ``ALPHA_NUDGE``
(the loss is continuous in alpha, so the error is of that order). ``rho`` is increasing in alpha
for every x: minimising it over alpha alone drives alpha to the lower end of its range; the paper
optimises alpha in [-7, 4] from -4.5 jointly with the pose.
"""

from __future__ import annotations

import numpy as np

ALPHA_NUDGE = 1e-4


def _nudged(alpha: np.ndarray) -> np.ndarray:
    alpha = np.asarray(alpha, dtype=np.float64)
    alpha = np.where(np.abs(alpha) < ALPHA_NUDGE, np.where(alpha < 0, -ALPHA_NUDGE, ALPHA_NUDGE), alpha)
    return np.where(np.abs(alpha - 2.0) < ALPHA_NUDGE, np.where(alpha < 2, 2.0 - ALPHA_NUDGE, 2.0 + ALPHA_NUDGE), alpha)


def barron(x2: np.ndarray, alpha, scale: float):
    """Loss and derivatives for squared residual norms ``x2`` (any shape) and alpha (broadcast).

    Returns ``(rho, drho/d(x2), drho/dalpha)``. Differentiating in x^2 keeps the residual's
    gradient ``2 drho/d(x2) r`` free of 0/0 at x = 0."""
    alpha = _nudged(alpha)
    b = np.abs(alpha - 2.0)
    q = x2 / (scale * scale)
    u = q / b + 1.0
    power = u ** (alpha / 2.0)
    rho = b / alpha * (power - 1.0)
    d_x2 = 0.5 / (scale * scale) * u ** (alpha / 2.0 - 1.0)
    # d/dalpha of (b/alpha) and of u^(alpha/2) (b depends on alpha: db/dalpha = sign(alpha - 2)).
    db = np.sign(alpha - 2.0)
    d_ratio = (db * alpha - b) / (alpha * alpha)
    du = -q * db / (b * b)
    d_power = power * (0.5 * np.log(u) + 0.5 * alpha * du / u)
    d_alpha = d_ratio * (power - 1.0) + b / alpha * d_power
    return rho, d_x2, d_alpha
