"""The One-Euro filter (Casiez, Roussel and Vogel, CHI 2012): a low-pass filter whose cutoff
rises with speed, so slow motion is smoothed and fast motion keeps little lag.

    cutoff = min_cutoff + beta * |filtered derivative|,   alpha = 1 / (1 + 1 / (2 pi cutoff dt))

``OneEuro`` filters arrays of any shape with the speed taken per ``group`` of trailing values
(a 3-vector moves as one, a quaternion as one). ``PoseSmoother`` filters a body pose: local
rotations as quaternions kept in one hemisphere (then renormalised) and the root translation.
"""

from __future__ import annotations

import math

import numpy as np

from ..rotations import matrix_to_quaternion, quaternion_to_matrix


def _alpha(cutoff, dt: float):
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


class OneEuro:
    def __init__(self, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0, group: int = 1):
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError("min_cutoff and d_cutoff must be > 0, beta >= 0")
        self.min_cutoff, self.beta, self.d_cutoff, self.group = min_cutoff, beta, d_cutoff, int(group)
        self.reset()

    def reset(self) -> None:
        self._x = self._dx = self._t = None

    def __call__(self, x, t: float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self._x is None or self._x.shape != x.shape or t <= self._t:
            if self._x is None or self._x.shape != x.shape:
                self._x, self._dx = x.copy(), np.zeros_like(x)
            else:  # same or earlier time: nothing to integrate over, take the sample
                self._x = x.copy()
            self._t = t
            return self._x.copy()
        dt = t - self._t
        dx = (x - self._x) / dt
        self._dx = self._dx + _alpha(self.d_cutoff, dt) * (dx - self._dx)
        if self.group > 1:
            speed = np.linalg.norm(self._dx.reshape(-1, self.group), axis=-1)
            speed = np.repeat(speed, self.group).reshape(x.shape)
        else:
            speed = np.abs(self._dx)
        a = _alpha(self.min_cutoff + self.beta * speed, dt)
        self._x = self._x + a * (x - self._x)
        self._t = t
        return self._x.copy()


class PoseSmoother:
    """One-Euro on a pose: ``smooth(rot (J, 3, 3), trans (3,), t)`` -> smoothed (rot, trans)."""

    def __init__(self, min_cutoff: float = 1.5, beta: float = 0.3, d_cutoff: float = 1.0,
                 trans_min_cutoff: float | None = None, trans_beta: float | None = None):
        self.rotations = OneEuro(min_cutoff, beta, d_cutoff, group=4)
        self.translation = OneEuro(trans_min_cutoff or min_cutoff, trans_beta if trans_beta is not None else beta * 10,
                                   d_cutoff, group=3)
        self._last_q = None

    def reset(self) -> None:
        self.rotations.reset()
        self.translation.reset()
        self._last_q = None

    def smooth(self, rot, trans, t: float):
        q = matrix_to_quaternion(np.asarray(rot, dtype=np.float64))
        if self._last_q is not None and self._last_q.shape == q.shape:
            q = np.where((np.einsum("jc,jc->j", q, self._last_q) < 0)[:, None], -q, q)
        filtered = self.rotations(q, t)
        filtered /= np.linalg.norm(filtered, axis=-1, keepdims=True)
        self._last_q = filtered
        return quaternion_to_matrix(filtered), self.translation(trans, t)
