"""Association: one frame's observed points <-> the layout's markers.

Optimal assignment (Hungarian, ``scipy.optimize.linear_sum_assignment``) on squared distance
between each marker's predicted position and each observed point, with a gate per marker: the
cost matrix gets one "unassigned" column per marker whose cost is that marker's gate squared, so
a point farther than the gate is never taken and a marker with no point inside its gate stays
unassigned. At most one point per marker and one marker per point; points no marker takes are
left unassigned (ghosts, other subjects, markers the layout does not have).

Each assignment's confidence is its soft-assignment probability under the prediction's
uncertainty ``scale``: the Gaussian weight of the chosen point against every point and the
"unassigned" option -- 1 for a lone point near the prediction, about 1/2 where two points are
equally near (a swap is likely), low near the gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

UNASSIGNED = -1


@dataclass
class Association:
    point_of_marker: np.ndarray  # (M,) index into the frame's points, -1 unassigned
    distance: np.ndarray  # (M,) metres to the prediction, NaN unassigned
    confidence: np.ndarray  # (M,) in [0, 1], NaN unassigned

    @property
    def assigned(self) -> np.ndarray:
        return self.point_of_marker >= 0

    @property
    def count(self) -> int:
        return int(self.assigned.sum())


def associate(predicted: np.ndarray, points: np.ndarray, gate, scale=None) -> Association:
    """Assign ``points`` (N, 3; NaN rows = missing) to markers predicted at ``predicted`` (M, 3;
    NaN = no prediction, never assigned). ``gate``: metres, scalar or (M,); ``scale``: the
    prediction's uncertainty in metres for the confidence (default gate / 3)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    num_markers = len(predicted)
    gate = np.broadcast_to(np.asarray(gate, dtype=np.float64), (num_markers,))
    scale = gate / 3.0 if scale is None else np.broadcast_to(np.asarray(scale, dtype=np.float64), (num_markers,))
    out = Association(np.full(num_markers, UNASSIGNED, dtype=np.int64), np.full(num_markers, np.nan),
                      np.full(num_markers, np.nan))
    present = np.flatnonzero(np.isfinite(points).all(-1))
    rows = np.flatnonzero(np.isfinite(predicted).all(-1) & (gate > 0))
    if len(present) == 0 or len(rows) == 0:
        return out
    diff = predicted[rows, None, :] - points[None, present, :]
    d2 = np.einsum("mnc,mnc->mn", diff, diff)
    g2 = gate[rows] ** 2
    # Only markers with a point inside the gate and points inside some gate take part.
    inside = d2 < g2[:, None]
    keep_rows = inside.any(1)
    keep_cols = inside.any(0)
    if not keep_rows.any():
        return out
    rows, d2, g2, inside = rows[keep_rows], d2[keep_rows][:, keep_cols], g2[keep_rows], inside[keep_rows][:, keep_cols]
    present = present[keep_cols]
    big = float(g2.max()) * 4.0 + 1.0
    cost = np.where(inside, d2, big)
    unassigned = np.full((len(rows), len(rows)), big)
    np.fill_diagonal(unassigned, g2)
    r, c = linear_sum_assignment(np.concatenate([cost, unassigned], axis=1))
    real = c < len(present)
    r, c = r[real], c[real]
    ok = inside[r, c]
    r, c = r[ok], c[ok]
    markers = rows[r]
    out.point_of_marker[markers] = present[c]
    out.distance[markers] = np.sqrt(d2[r, c])
    s2 = 2.0 * scale[markers] ** 2
    weights = np.exp(-np.where(inside[r], d2[r], np.inf) / s2[:, None])
    chosen = np.exp(-d2[r, c] / s2)
    out.confidence[markers] = chosen / (weights.sum(1) + np.exp(-g2[r] / s2))
    return out


def observed_markers(points: np.ndarray, point_of_marker: np.ndarray) -> np.ndarray:
    """(..., N, 3) points and (..., M) point index per marker -> (..., M, 3): each marker's
    assigned point, NaN where unassigned."""
    point_of_marker = np.asarray(point_of_marker)
    picked = np.take_along_axis(np.asarray(points, dtype=np.float64), np.clip(point_of_marker, 0, None)[..., None],
                                axis=-2)
    return np.where((point_of_marker >= 0)[..., None], picked, np.nan)


def point_labels(point_of_marker: np.ndarray, num_points: int) -> np.ndarray:
    """(..., M) point index per marker -> (..., N) marker index per point, -1 for points no marker took."""
    point_of_marker = np.asarray(point_of_marker)
    flat = point_of_marker.reshape(-1, point_of_marker.shape[-1])
    labels = np.full((len(flat), num_points), UNASSIGNED, dtype=np.int64)
    rows, markers = np.nonzero(flat >= 0)
    labels[rows, flat[rows, markers]] = markers
    return labels.reshape(point_of_marker.shape[:-1] + (num_points,))
