"""Short gaps in labeled trajectories, bridged from the marker's own motion around them.

A marker occluded for a few frames leaves its body segment unconstrained there; a fit of the
other markers alone may swing a limb anywhere the pose prior allows (a foot whose four markers
are all hidden, say). Bridging each short gap with a cubic through the frames on either side --
what a mocap technician's spline fill does -- keeps the limb where the marker's own motion says
it is. Only gaps bounded by observations on both sides and at most ``max_frames`` long are
bridged; the result says which samples were bridged (they stay flagged as filled in the
solve's output).
"""

from __future__ import annotations

import numpy as np

CONTEXT_FRAMES = 3  # observed frames used on each side of a gap


def bridge_gaps(trajectories: np.ndarray, max_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """``trajectories`` (F, M, 3), NaN where unobserved -> (bridged copy, bridged (F, M) bool)."""
    out = trajectories.copy()
    bridged = np.zeros(trajectories.shape[:2], dtype=bool)
    if max_frames <= 0:
        return out, bridged
    seen = np.isfinite(trajectories).all(-1)
    num_frames = len(trajectories)
    for m in range(trajectories.shape[1]):
        column = seen[:, m]
        if column.all() or not column.any():
            continue
        padded = np.concatenate([[True], column, [True]]).astype(np.int8)
        edges = np.diff(padded)
        starts, stops = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)  # gap = [start, stop)
        observed = np.flatnonzero(column)
        for start, stop in zip(starts, stops):
            if start == 0 or stop >= num_frames or stop - start > max_frames:
                continue
            k = np.searchsorted(observed, start)
            before = observed[max(0, k - CONTEXT_FRAMES):k]
            after = observed[k:k + CONTEXT_FRAMES]
            times = np.concatenate([before, after]).astype(np.float64)
            values = trajectories[times.astype(int), m]
            gap = np.arange(start, stop, dtype=np.float64)
            degree = min(3, len(times) - 1)
            centre = times.mean()
            coefficients = np.polyfit(times - centre, values, degree)
            out[start:stop, m] = np.stack([np.polyval(coefficients[:, c], gap - centre) for c in range(3)], axis=-1)
            bridged[start:stop, m] = True
    return out, bridged
