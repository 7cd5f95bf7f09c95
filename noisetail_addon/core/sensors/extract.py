"""Marker extraction from one ToF frame: (IR image, pixel-registered depth map, intrinsics) ->
3D marker estimates in the camera frame (the paper's supplement, "System Details").

1. Threshold the IR image: retro-reflective markers return the sensor's own illumination and
   are far brighter than anything else.
2. Connected components (8-connected) of the bright pixels - the blobs whose outlines are the
   Suzuki-85 contours the paper uses. They are found on the sparse set of bright pixels (a sort
   and a graph of neighbours), so the cost follows the number of bright pixels, not the image.
3. Sub-pixel centre of each blob: intensity-weighted centroid of (IR - threshold).
4. Depth at the marker itself is undefined (the sensor saturates there), but around it the
   marker's strong return dominates the measurement. Each blob's contour - its boundary pixels
   (inner contour) and the pixels just outside (outer contour) - samples the structured point
   cloud; samples without a depth are dropped.
5. Median-absolute-deviation rejection on the samples' depth (Leys et al. 2013: keep
   |z - median| <= k * 1.4826 * MAD, k = 2.5), which removes flying pixels and background.
6. The survivors give the marker: ``position="ray"`` (default) puts it on the ray through the
   sub-pixel centre at the inliers' mean depth; ``position="mean"`` is the paper's literal
   average of the inlier 3D points. Either way the depth measured is the marker's near surface,
   so the centre is ``marker_radius`` further along the ray.

Everything is vectorised over all blobs of a frame; a 640x576 frame with ~50 markers takes
well under 2 ms (``benchmarks/sensors_extract.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .camera import Intrinsics, SensorDataError

MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution times this is its standard deviation
RING_CHOICES = ("inner", "outer", "both")
POSITION_CHOICES = ("ray", "mean")


@dataclass
class ExtractOptions:
    """Extraction settings; the defaults suit the Azure Kinect's 16-bit active-IR images (and the
    simulator, which renders like one)."""

    threshold: float = 16000.0      # IR counts: a marker pixel is at or above
    min_area: int = 1               # pixels; smaller blobs are noise
    max_area: int = 2000            # pixels; larger blobs are specular surfaces, not markers
    ring: str = "both"              # contour samples: the blob's boundary, the pixels outside, or both
    mad_k: float = 2.5              # MAD rejection: keep |z - median| <= mad_k * 1.4826 * MAD
    min_mad: float = 0.002          # m; MAD floor (depth maps are quantised to 1 mm)
    min_samples: int = 3            # depth samples left after rejection for a marker to count
    position: str = "ray"           # "ray" (sub-pixel centre at the inliers' depth) or "mean"
    marker_radius: float = 0.007    # m; the measured depth is the marker's near surface
    depth_unit: float = 0.001       # metres per count of an integer depth map (Azure: mm)
    min_depth: float = 0.2          # m; depth samples outside [min_depth, max_depth] are dropped
    max_depth: float = 10.0         # (at most 15.9: the per-blob median sorts on one float key)
    max_bright_pixels: int = 60000  # a frame with more bright pixels is flooded (returns nothing)

    def __post_init__(self):
        if self.ring not in RING_CHOICES:
            raise SensorDataError("ring", f"must be one of {RING_CHOICES}, got {self.ring!r}")
        if self.position not in POSITION_CHOICES:
            raise SensorDataError("position", f"must be one of {POSITION_CHOICES}, got {self.position!r}")
        for name in ("threshold", "mad_k", "min_mad", "depth_unit", "max_depth", "marker_radius", "min_depth"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0 or (value == 0 and name in ("mad_k", "depth_unit", "max_depth")):
                raise SensorDataError(name, f"must be a finite {'positive' if name in ('mad_k', 'depth_unit', 'max_depth') else 'non-negative'} number, got {value!r}")
        if self.max_depth >= 15.99:
            raise SensorDataError("max_depth", f"must be below 15.99 m, got {self.max_depth!r}")
        if self.min_area < 1 or self.max_area < self.min_area:
            raise SensorDataError("max_area", f"need 1 <= min_area <= max_area, got {self.min_area}, {self.max_area}")
        if self.min_samples < 1:
            raise SensorDataError("min_samples", f"must be at least 1, got {self.min_samples}")


@dataclass
class MarkerObservations:
    """The markers one sensor saw in one frame (N of them), camera frame."""

    positions: np.ndarray        # (N, 3) metres, camera frame
    pixels: np.ndarray           # (N, 2) sub-pixel centre (u, v)
    area: np.ndarray             # (N,) blob pixels
    samples: np.ndarray          # (N,) contour samples with a depth
    inliers: np.ndarray          # (N,) samples kept by the MAD test
    spread: np.ndarray           # (N,) metres, robust std of the inlier depths (1.4826 MAD)
    peak: np.ndarray             # (N,) brightest IR value of the blob
    rejected: dict = field(default_factory=dict)  # blobs dropped, by reason

    def __len__(self) -> int:
        return len(self.positions)

    @classmethod
    def empty(cls, rejected: dict | None = None) -> "MarkerObservations":
        z = np.zeros(0)
        return cls(np.zeros((0, 3)), np.zeros((0, 2)), z.astype(np.int64), z.astype(np.int64),
                   z.astype(np.int64), z.copy(), z.copy(), dict(rejected or {}))

    def subset(self, keep) -> "MarkerObservations":
        return MarkerObservations(self.positions[keep], self.pixels[keep], self.area[keep], self.samples[keep],
                                  self.inliers[keep], self.spread[keep], self.peak[keep], dict(self.rejected))


def check_frame(ir, depth, intrinsics: Intrinsics | None = None, *, index: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Validate one sensor's frame; returns (ir, depth) as arrays. Errors name the field."""
    where = f"[{index}]" if index != "" else ""
    if intrinsics is not None and not isinstance(intrinsics, Intrinsics):
        raise SensorDataError("intrinsics", f"must be an Intrinsics, got {type(intrinsics).__name__}")
    ir = np.asarray(ir)
    depth = np.asarray(depth)
    for name, image in (("ir", ir), ("depth", depth)):
        if image.ndim != 2:
            raise SensorDataError(name + where, f"must be a 2-D image (rows, columns), got shape {image.shape}")
        if image.size == 0:
            raise SensorDataError(name + where, "is empty")
        if image.dtype.kind not in "uif":
            raise SensorDataError(name + where, f"must be numeric, got dtype {image.dtype}")
    if ir.shape != depth.shape:
        raise SensorDataError("depth" + where, f"shape {depth.shape} differs from ir {ir.shape} (pixel-registered images)")
    if intrinsics is not None and ir.shape != intrinsics.shape:
        raise SensorDataError("ir" + where, f"shape {ir.shape} differs from the intrinsics' (height, width) = {intrinsics.shape}")
    return ir, depth


_NEIGHBOURS_FORWARD = ((0, 1), (1, -1), (1, 0), (1, 1))   # each 8-connected pair once
_NEIGHBOURS_4 = ((0, 1), (0, -1), (1, 0), (-1, 0))


def _group_median(values: np.ndarray, groups: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-group medians (NaN for empty groups) and counts. ``values`` must lie in [0, 16):
    depths and deviations in metres, so one float key (group * 16 + value) sorts both at once."""
    order = np.argsort(groups * 16.0 + np.minimum(values, 15.999))
    counts = np.bincount(groups, minlength=num_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sorted_values = values[order]
    has = counts > 0
    lo = starts + np.maximum(counts - 1, 0) // 2
    hi = starts + counts // 2
    med = np.full(num_groups, np.nan)
    if len(sorted_values):
        med[has] = 0.5 * (sorted_values[lo[has]] + sorted_values[np.minimum(hi[has], len(sorted_values) - 1)])
    return med, counts


def extract_markers(ir, depth, intrinsics: Intrinsics, options: ExtractOptions | None = None) -> MarkerObservations:
    """Markers in one sensor's frame. ``ir`` (H, W) any numeric dtype; ``depth`` (H, W) z-depth,
    integer counts of ``options.depth_unit`` metres (0 = none) or float metres (NaN/0 = none).
    For a stream of frames keep a ``MarkerExtractor`` (it reuses its scratch image)."""
    return MarkerExtractor(intrinsics, options)(ir, depth)


class MarkerExtractor:
    """Extraction bound to one sensor: intrinsics and options checked once, and a scratch index
    image (padded by one pixel) that turns neighbour look-ups into plain indexing. Not for use
    from two threads at once."""

    def __init__(self, intrinsics: Intrinsics, options: ExtractOptions | None = None):
        if not isinstance(intrinsics, Intrinsics):
            raise SensorDataError("intrinsics", f"must be an Intrinsics, got {type(intrinsics).__name__}")
        self.intrinsics = intrinsics
        self.options = options or ExtractOptions()
        if not isinstance(self.options, ExtractOptions):
            raise SensorDataError("options", f"must be an ExtractOptions, got {type(self.options).__name__}")
        self._stride = intrinsics.width + 2
        self._index = np.full((intrinsics.height + 2) * self._stride, -1, dtype=np.int32)
        self._stamp = np.full_like(self._index, -1)

    def __call__(self, ir, depth) -> MarkerObservations:
        options, intrinsics = self.options, self.intrinsics
        ir, depth = check_frame(ir, depth, intrinsics)
        height, width = ir.shape
        flat_ir = ir.reshape(-1)
        bright = np.flatnonzero(flat_ir >= options.threshold)
        if bright.size == 0:
            return MarkerObservations.empty()
        if bright.size > options.max_bright_pixels:
            return MarkerObservations.empty({"flooded_frame": 1})
        n = bright.size
        rows, cols = np.divmod(bright, width)
        stride = self._stride
        padded = (rows + 1) * stride + (cols + 1)
        index = self._index
        index[padded] = np.arange(n, dtype=np.int32)
        try:
            # Connected components over the bright pixels (8-connected). Each pixel's forward
            # neighbours, row by row, are already a CSR adjacency: no sorting, no COO.
            forward = np.stack([index[padded + (dr * stride + dc)] for dr, dc in _NEIGHBOURS_FORWARD], axis=1)
            linked = forward >= 0
            indptr = np.zeros(n + 1, dtype=np.int32)
            np.cumsum(linked.sum(axis=1), out=indptr[1:])
            neighbours = forward[linked]
            graph = csr_matrix((np.ones(len(neighbours)), neighbours, indptr), shape=(n, n))
            num_blobs, label = connected_components(graph, directed=False)

            # Contour samples: inner contour = bright pixels with a 4-neighbour that is not
            # bright (or the image edge); outer contour = the non-bright 4-neighbours of those.
            boundary = np.zeros(n, dtype=bool)
            outer_ids, outer_labels = [], []
            for dr, dc in _NEIGHBOURS_4:
                off = index[padded + (dr * stride + dc)] < 0
                boundary |= off
                if options.ring != "inner":
                    r2, c2 = rows + dr, cols + dc
                    out = off & (r2 >= 0) & (r2 < height) & (c2 >= 0) & (c2 < width)
                    outer_ids.append(r2[out] * width + c2[out])
                    outer_labels.append(label[out])
        finally:
            index[padded] = -1

        area = np.bincount(label, minlength=num_blobs)
        values = flat_ir[bright].astype(np.float64)
        weight = values - options.threshold + 1.0
        wsum = np.bincount(label, weight, minlength=num_blobs)
        centre_u = np.bincount(label, weight * cols, minlength=num_blobs) / wsum
        centre_v = np.bincount(label, weight * rows, minlength=num_blobs) / wsum
        order = np.argsort(label, kind="stable")
        starts = np.concatenate([[0], np.cumsum(area)[:-1]])
        peak = np.maximum.reduceat(values[order], starts)

        sample_ids, sample_labels = [], []
        if options.ring != "outer":
            sample_ids.append(bright[boundary])
            sample_labels.append(label[boundary])
        if options.ring != "inner":
            ids = np.concatenate(outer_ids)
            labs = np.concatenate(outer_labels)
            # A pixel outside two blobs (or next to two boundary pixels) counts once: stamp each
            # candidate's number into the scratch image and keep the one that stuck.
            scratch = self._stamp
            spot = (ids // width + 1) * stride + (ids % width + 1)
            number = np.arange(len(ids), dtype=np.int32)
            scratch[spot] = number
            once = scratch[spot] == number
            scratch[spot] = -1
            sample_ids.append(ids[once])
            sample_labels.append(labs[once])
        sample_ids = np.concatenate(sample_ids)
        sample_labels = np.concatenate(sample_labels)

        z = depth.reshape(-1)[sample_ids]
        z = z.astype(np.float64) * options.depth_unit if depth.dtype.kind in "ui" else z.astype(np.float64)
        ok = np.isfinite(z) & (z >= max(options.min_depth, 1e-9)) & (z <= options.max_depth)
        sample_ids, sample_labels, z = sample_ids[ok], sample_labels[ok], z[ok]

        med, counts = _group_median(z, sample_labels, num_blobs)
        dev = np.abs(z - med[sample_labels])
        mad, _ = _group_median(dev, sample_labels, num_blobs)
        sigma = MAD_TO_SIGMA * mad
        limit = options.mad_k * np.maximum(sigma, options.min_mad)
        keep = dev <= limit[sample_labels]
        kept_labels = sample_labels[keep]
        inliers = np.bincount(kept_labels, minlength=num_blobs)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_z = np.bincount(kept_labels, z[keep], minlength=num_blobs) / inliers

        good_area = (area >= options.min_area) & (area <= options.max_area)
        good_depth = inliers >= options.min_samples
        good = good_area & good_depth
        rejected = {}
        if (~good_area).any():
            rejected["area"] = int((~good_area).sum())
        if (good_area & ~good_depth).any():
            rejected["no_depth"] = int((good_area & ~good_depth).sum())

        with np.errstate(invalid="ignore", divide="ignore"):
            if options.position == "ray":
                points = intrinsics.backproject(centre_u, centre_v, mean_z)
            else:
                pts = intrinsics.backproject(sample_ids[keep] % width, sample_ids[keep] // width, z[keep])
                points = np.stack([np.bincount(kept_labels, pts[:, i], minlength=num_blobs) for i in range(3)],
                                  axis=1) / inliers[:, None]
            if options.marker_radius:
                points = points * (1.0 + options.marker_radius / np.linalg.norm(points, axis=1))[:, None]
        chosen = np.flatnonzero(good)
        return MarkerObservations(points[chosen], np.stack([centre_u, centre_v], axis=1)[chosen], area[chosen],
                                  counts[chosen], inliers[chosen], sigma[chosen], peak[chosen], rejected)
