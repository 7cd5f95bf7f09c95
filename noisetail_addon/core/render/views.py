"""The two orthographic views of a normalized cloud: depth-map input and 2D landmark coordinates.

Paper (Sec. 3.2): gravity along y, two orthogonal orthographic views "xy" and "yz" sharing the y
axis; the model predicts a heatmap per landmark in each view and the views are fused, y being the
average of both. The yz view is rendered as the xy view of the body turned a quarter turn about y,
so one network sees one image distribution in both passes.

Coordinates, all in the normalized cube ``[0, 1]^3`` (see ``normalize``):

* view coordinates ``(u, v, depth)``: u to the image right, v up, depth towards the viewer
  (nearer = larger). "xy" looks along -z at the body's front: ``(x, y, z)``, the body's left (+x)
  on the image right. "yz" is that view of the body turned by -90 deg about y: ``(1 - z, y, x)``;
  it looks along -x at the body's left side, the front on the image left (the ``side`` view of
  ``core.preview``). Both are proper rotations about the cube's centre.
* pixels ``(col, row)``: continuous, row 0 at the image top; pixel ``[i, j]`` spans
  ``[j, j+1) x [i, i+1)`` with its centre at ``(j + 0.5, i + 0.5)``. ``col = u * R``,
  ``row = (1 - v) * R`` for resolution R.

Depth maps: every present point inside the cube is splatted as a disk of ``splat_radius`` pixels
(pixels whose centre is within the radius) carrying its depth; overlapping splats keep the
maximum (the nearest), empty pixels are 0. Points outside the cube (ghosts, outliers, now and then
an extremity) are clipped: not drawn in a view where they fall outside the image or the depth
range. The arithmetic is float32 and written so the torch mirror
(``training/synth/render_torch.py``) can repeat it operation for operation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .normalize import NormalizationParams, normalization_params, visible_mask

VIEW_NAMES: tuple[str, ...] = ("xy", "yz")
# Per view, for (u, v, depth): (normalized axis, mirrored). A mirrored axis reads 1 - n.
VIEW_AXES: tuple[tuple[tuple[int, bool], ...], ...] = (
    ((0, False), (1, False), (2, False)),  # xy: looking along -z
    ((2, True), (1, False), (0, False)),   # yz: xy view of the body turned -90 deg about y
)
NUM_VIEWS = len(VIEW_NAMES)
# The paper renders 160 x 160; 64 x 64 keeps CPU training and tests fast.
PAPER_RESOLUTION = 160
DEFAULT_RESOLUTION = 64
# Default splat radius as a fraction of the image edge (1 px at 64, 2.5 px at 160): a marker stays
# a few pixels wide at any resolution; never below one pixel by default (small test images).
SPLAT_RADIUS_FRACTION = 1.0 / 64.0
DEFAULT_MIN_SPLAT_RADIUS = 1.0
# Any point lies within sqrt(1/2) px of its own pixel's centre: a smaller radius could draw nothing.
MIN_SPLAT_RADIUS = math.sqrt(0.5)
PIXEL_CENTRE = 0.5  # pixel j's centre is at j + PIXEL_CENTRE
EMPTY_DEPTH = 0.0  # background; normalized depth of drawn points is in [0, 1]


@dataclass(frozen=True)
class RenderConfig:
    """Image size and marker splat size (pixels); part of a trained model's input contract."""

    resolution: int = DEFAULT_RESOLUTION
    splat_radius: float | None = None  # None: SPLAT_RADIUS_FRACTION * resolution, at least 1 px

    @property
    def radius(self) -> float:
        radius = (max(self.resolution * SPLAT_RADIUS_FRACTION, DEFAULT_MIN_SPLAT_RADIUS) if self.splat_radius is None
                  else float(self.splat_radius))
        if radius < MIN_SPLAT_RADIUS:
            raise ValueError(f"splat radius {radius:g} px is below {MIN_SPLAT_RADIUS:.3f} px: markers could vanish")
        return radius


def view_rotation(view: int) -> np.ndarray:
    """The view as a 3x3 matrix (rows: u, v, depth axes) acting on cube-centred coordinates."""
    rot = np.zeros((3, 3))
    for row, (axis, mirrored) in enumerate(VIEW_AXES[view]):
        rot[row, axis] = -1.0 if mirrored else 1.0
    return rot


def view_coordinates(points_norm: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Normalized points (..., N, 3) -> (..., V, N, 3) view coordinates (u, v, depth)."""
    pts = np.asarray(points_norm, dtype=dtype)
    views = [np.stack([1.0 - pts[..., a] if mirrored else pts[..., a] for a, mirrored in axes], axis=-1)
             for axes in VIEW_AXES]
    return np.stack(views, axis=-3)


def landmark_uv(points_norm: np.ndarray) -> np.ndarray:
    """Un-quantized 2D coordinates (..., V, N, 2) in each view (normalized units, for heatmap
    targets and fusion); NaN points stay NaN."""
    return view_coordinates(points_norm)[..., :2]


def uv_to_pixels(uv: np.ndarray, resolution: int) -> np.ndarray:
    """Normalized (u, v) -> continuous pixel (col, row)."""
    uv = np.asarray(uv)  # float32 stays float32: the depth splats depend on this exact rounding
    return np.stack([uv[..., 0] * resolution, (1.0 - uv[..., 1]) * resolution], axis=-1)


def pixels_to_uv(pixels: np.ndarray, resolution: int) -> np.ndarray:
    """Continuous pixel (col, row) -> normalized (u, v)."""
    pixels = np.asarray(pixels, dtype=np.float64)
    return np.stack([pixels[..., 0] / resolution, 1.0 - pixels[..., 1] / resolution], axis=-1)


def pixel_centres(resolution: int) -> np.ndarray:
    """(R,) continuous coordinate of each pixel column's (or row's) centre."""
    return np.arange(resolution, dtype=np.float64) + PIXEL_CENTRE


def fuse_views(uv_xy: np.ndarray, uv_yz: np.ndarray) -> np.ndarray:
    """Inverse of ``landmark_uv``: per-view (..., L, 2) coordinates -> normalized (..., L, 3).

    Each cube axis is read from every view showing it on the image (x from xy, z from yz, y from
    both, averaged, as the paper's marginal fusion does)."""
    per_view = (np.asarray(uv_xy, dtype=np.float64), np.asarray(uv_yz, dtype=np.float64))
    total = np.zeros(per_view[0].shape[:-1] + (3,))
    count = np.zeros(3)
    for uv, axes in zip(per_view, VIEW_AXES):
        for image_axis, (axis, mirrored) in enumerate(axes[:2]):
            total[..., axis] += 1.0 - uv[..., image_axis] if mirrored else uv[..., image_axis]
            count[axis] += 1
    return total / count


def expected_uv(heatmaps: np.ndarray) -> np.ndarray:
    """Centre of mass of heatmaps (..., R, R) (rows top to bottom) -> normalized (..., 2) (u, v)."""
    heatmaps = np.asarray(heatmaps, dtype=np.float64)
    resolution = heatmaps.shape[-1]
    centres = pixel_centres(resolution)
    mass = np.maximum(heatmaps.sum(axis=(-2, -1)), np.finfo(np.float64).tiny)
    col = (heatmaps.sum(axis=-2) * centres).sum(axis=-1) / mass
    row = (heatmaps.sum(axis=-1) * centres).sum(axis=-1) / mass
    return pixels_to_uv(np.stack([col, row], axis=-1), resolution)


def splat_offsets(radius: float) -> np.ndarray:
    """(K, 2) integer (dcol, drow) offsets from a point's own pixel that a disk of ``radius`` px can
    reach: those whose centre is within the radius of *some* position inside the own pixel."""
    reach = int(math.ceil(radius)) + 1
    grid = np.arange(-reach, reach + 1)
    dc, dr = np.meshgrid(grid, grid, indexing="xy")
    gap = lambda o: np.maximum(np.abs(o) - PIXEL_CENTRE, 0.0)  # noqa: E731  nearest distance per axis
    keep = gap(dc) ** 2 + gap(dr) ** 2 <= radius * radius
    return np.stack([dc[keep], dr[keep]], axis=-1).astype(np.float32)


def splat_radius_squared(radius: float) -> float:
    """The coverage threshold, rounded through float32 exactly as the torch mirror rounds it."""
    r = np.float32(radius)
    return float(r * r)


def render_depth(points_norm: np.ndarray, resolution: int = DEFAULT_RESOLUTION,
                 splat_radius: float | None = None) -> np.ndarray:
    """Depth maps (..., V, R, R) float32 of normalized points (..., N, 3); NaN points are skipped."""
    radius = RenderConfig(resolution, splat_radius).radius
    pts = np.asarray(points_norm, dtype=np.float32)
    lead, num = pts.shape[:-2], pts.shape[-2]
    coords = view_coordinates(pts.reshape(-1, num, 3), dtype=np.float32)  # (B, V, N, 3)
    image = np.full(coords.shape[0] * NUM_VIEWS * resolution * resolution, EMPTY_DEPTH, dtype=np.float32)
    pix = uv_to_pixels(coords[..., :2], resolution)
    with np.errstate(invalid="ignore"):  # NaN compares False: missing points are not drawn
        present = (coords[..., 2] >= 0) & (coords[..., 2] <= 1) & np.all(np.isfinite(pix), axis=-1)
    image_id = np.broadcast_to(np.arange(coords.shape[0] * NUM_VIEWS).reshape(-1, NUM_VIEWS, 1), present.shape)
    col, row = pix[..., 0][present], pix[..., 1][present]
    depth = coords[..., 2][present]
    image_id = image_id[present]

    offsets = splat_offsets(radius)
    cols = np.floor(col)[:, None] + offsets[None, :, 0]
    rows = np.floor(row)[:, None] + offsets[None, :, 1]
    dc = cols + np.float32(PIXEL_CENTRE) - col[:, None]
    dr = rows + np.float32(PIXEL_CENTRE) - row[:, None]
    covered = ((dc * dc + dr * dr <= np.float32(splat_radius_squared(radius)))
               & (cols >= 0) & (cols < resolution) & (rows >= 0) & (rows < resolution))
    flat = (image_id[:, None] * resolution + rows.astype(np.int64)) * resolution + cols.astype(np.int64)
    np.maximum.at(image, flat[covered], np.broadcast_to(depth[:, None], covered.shape)[covered])
    return image.reshape(lead + (NUM_VIEWS, resolution, resolution))


def render_input(points: np.ndarray, mask: np.ndarray | None = None,
                 config: RenderConfig = RenderConfig()) -> tuple[np.ndarray, NormalizationParams]:
    """The run-time entry: a raw world cloud (..., N, 3) (NaN or ``mask`` False = missing) ->
    depth maps (..., V, R, R) and the normalization needed to map predictions back to metres."""
    points = np.asarray(points, dtype=np.float64)
    params = normalization_params(points, mask)
    valid = visible_mask(points, mask)
    points_norm = np.where(valid[..., None], params.apply(points), np.nan)
    return render_depth(points_norm, config.resolution, config.splat_radius), params
