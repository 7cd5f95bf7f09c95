"""Normalization of a raw marker cloud into the unit cube, from the input cloud alone.

The network sees every cloud in *normalized* coordinates: the cube ``[0, 1]^3`` with gravity along
+y (input is already Y up, so normalization is a translation and one isotropic scale, never a
rotation). Inference knows only the unlabeled, noisy input, so the parameters come from robust
statistics of the visible input points and from nothing else (never from targets, which would leak
the answer into training and be unavailable at run time).

Points farther than ``OUTLIER_GATE`` metres (on any axis) from the per-axis median of the visible
points are ignored first: no pose of a human puts a marker that far from its marker median, so
that only drops junk (a wand on the floor, a reflection across the room). Then, per axis, the
``ROBUST_QUANTILE`` and ``1 - ROBUST_QUANTILE`` quantiles of the remaining points give

* centre: the midpoint of those quantiles on every axis (the robust box is centred in the image,
  so a body with one arm out still fills it; a median would leave the far side of the arm out or
  force a looser scale);
* scale: the largest robust extent over the three axes divided by ``FILL`` (one isotropic scale,
  so shapes are not distorted and a quarter turn about y maps the cube onto itself: the yz view is
  the xy view of the turned body, see ``views``).

The trimmed quantile keeps a ghost at the edge of the cloud from stretching the box; whatever
falls outside the cube is simply not drawn. ``normalized = (world - centre) / scale + 0.5``.
On random poses (cmu41, 2000 frames) the body spans ~0.90 of the image edge (58 of 64 pixels);
no clean landmark leaves the cube, 0.5% of frames under the ``paper`` corruption preset and 5%
under ``heavy`` have one (an occluded extreme marker the input cannot know about) outside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Quantile trimmed at each end per axis. With the ~40-60 points of a frame it sits between the
# most and second-most extreme point: a ghost at the edge moves it only part of the way.
ROBUST_QUANTILE = 0.01
# Fraction of the cube's edge the robust extent spans. The rest is margin for extreme markers
# beyond the quantile (a hand or head marker), so limbs stay inside the image.
FILL = 0.88
# Metres from the per-axis median beyond which a point cannot be on the body (the largest marker
# distance over random poses of +-2.5 sd shapes is ~1.8 m).
OUTLIER_GATE = 2.0
MEDIAN = 0.5  # quantile level of the median (the gate's reference; the ghosts' mean)
# Smallest scale (metres per normalized unit): a degenerate cloud (one point, or all points
# coincident) must not blow up to infinity.
MIN_SCALE = 0.05
# Normalized coordinate of the cube's centre.
CUBE_CENTRE = 0.5


@dataclass
class NormalizationParams:
    """World <-> normalized mapping for one frame (``centre`` (3,), ``scale`` ()) or a batch of
    frames (``centre`` (..., 3), ``scale`` (...)); points are (..., N, 3) with matching leading dims."""

    centre: np.ndarray
    scale: np.ndarray

    def __post_init__(self):
        self.centre = np.asarray(self.centre, dtype=np.float64)
        self.scale = np.asarray(self.scale, dtype=np.float64)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """World points (..., N, 3) -> normalized cube coordinates."""
        centre, scale = self._broadcast()
        return (np.asarray(points, dtype=np.float64) - centre) / scale + CUBE_CENTRE

    def invert(self, points_norm: np.ndarray) -> np.ndarray:
        """Normalized points (..., N, 3) -> world metres."""
        centre, scale = self._broadcast()
        return (np.asarray(points_norm, dtype=np.float64) - CUBE_CENTRE) * scale + centre

    def __getitem__(self, index) -> "NormalizationParams":
        return NormalizationParams(self.centre[index], self.scale[index])

    def _broadcast(self):
        return self.centre[..., None, :], self.scale[..., None, None]


def visible_mask(points: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(..., N) True where a point is present: finite, and True in ``mask`` if one is given."""
    valid = np.all(np.isfinite(points), axis=-1)
    return valid if mask is None else valid & np.asarray(mask, dtype=bool)


def masked_quantile(values: np.ndarray, valid: np.ndarray, q: float) -> np.ndarray:
    """Linear-interpolated quantile over the last axis of the ``valid`` entries (0 where none).

    Written out (sort, then interpolate between neighbouring order statistics) rather than with
    ``np.nanquantile`` so that the torch mirror can use the very same arithmetic."""
    count = valid.sum(axis=-1)
    ordered = np.sort(np.where(valid, values, np.inf), axis=-1)
    position = q * np.maximum(count - 1, 0)
    below = np.floor(position)
    frac = position - below
    below = below.astype(np.int64)
    above = np.minimum(below + 1, np.maximum(count - 1, 0))
    low = np.take_along_axis(ordered, below[..., None], axis=-1)[..., 0]
    high = np.take_along_axis(ordered, above[..., None], axis=-1)[..., 0]
    has_any = count > 0  # empty rows sorted to +inf: zero them before any arithmetic
    low, high = np.where(has_any, low, 0.0), np.where(has_any, high, 0.0)
    return low + frac * (high - low)


def normalization_params(points: np.ndarray, mask: np.ndarray | None = None) -> NormalizationParams:
    """Normalization of a cloud (N, 3) or a batch (..., N, 3); missing points are NaN or False in
    ``mask``. Frames without a single visible point get centre 0 and ``MIN_SCALE``."""
    points = np.asarray(points, dtype=np.float64)
    valid = visible_mask(points, mask)
    coords = np.moveaxis(points, -1, -2)  # (..., 3, N): one row per axis
    median = masked_quantile(coords, np.broadcast_to(valid[..., None, :], coords.shape), MEDIAN)
    with np.errstate(invalid="ignore"):  # NaN points compare False and are invalid anyway
        valid = valid & (np.abs(points - median[..., None, :]).max(axis=-1) <= OUTLIER_GATE)
    axis_valid = np.broadcast_to(valid[..., None, :], coords.shape)
    low = masked_quantile(coords, axis_valid, ROBUST_QUANTILE)
    high = masked_quantile(coords, axis_valid, 1.0 - ROBUST_QUANTILE)
    centre = 0.5 * (low + high)
    scale = np.maximum((high - low).max(axis=-1) / FILL, MIN_SCALE)
    return NormalizationParams(centre, scale)


# The point-attention models read the normalized cloud itself. A point this far outside the cube
# (normalized units) is dropped as the depth views drop what falls outside the image: with the
# robust box it can only be junk far from the body, and its huge coordinates would dominate the
# token features.
POINT_INPUT_MARGIN = 0.25


def normalized_cloud(points: np.ndarray, mask: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, NormalizationParams]:
    """The run-time input of a point model: a raw cloud (..., N, 3) (NaN or ``mask`` False =
    missing) -> normalized points (..., N, 3) float32 with 0 where not kept, the kept mask
    (..., N) float32 (1 = a real point inside the cube's margin), and the normalization."""
    points = np.asarray(points, dtype=np.float64)
    params = normalization_params(points, mask)
    valid = visible_mask(points, mask)
    with np.errstate(invalid="ignore"):
        norm = params.apply(np.where(valid[..., None], points, 0.0))
        inside = np.all((norm >= -POINT_INPUT_MARGIN) & (norm <= 1.0 + POINT_INPUT_MARGIN), axis=-1)
    keep = valid & inside
    norm = np.where(keep[..., None], norm, 0.0)
    return norm.astype(np.float32), keep.astype(np.float32), params
