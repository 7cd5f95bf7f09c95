"""Fusion: every sensor's markers of one synchronised frame -> one unstructured cloud.

Each sensor's camera-frame markers go to the world with the calibration; points closer than
``radius`` (the paper: 1 cm, absorbing slight calibration error) are clustered (single linkage:
connected components of the radius graph) and each cluster becomes one point, the
inverse-variance weighted mean of its members. A point's ``confidence`` is the share of the
rig's sensors that saw it (1/K .. 1). That cloud is the landmark model's input: per frame, with
``SensorRig`` for live use, or over a take as a ``MarkerTake`` (``fused_take``) for C3D.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..io import MarkerTake
from .calibrate import SensorCalibration
from .camera import SensorDataError
from .extract import ExtractOptions, MarkerExtractor, MarkerObservations

POSITION_FLOOR = 0.001  # m, the least standard deviation given to one sensor's marker


@dataclass
class FusionOptions:
    radius: float = 0.01                 # m, clustering radius
    min_sensors: int = 1                 # drop points seen by fewer sensors
    floor_clip: float | None = None      # m; drop points below this height (floor reflections)
    weighting: str = "inverse_variance"  # or "uniform"

    def __post_init__(self):
        if not (np.isfinite(self.radius) and self.radius >= 0):
            raise SensorDataError("radius", f"must be a non-negative number of metres, got {self.radius!r}")
        if self.min_sensors < 1:
            raise SensorDataError("min_sensors", f"must be at least 1, got {self.min_sensors!r}")
        if self.weighting not in ("inverse_variance", "uniform"):
            raise SensorDataError("weighting", f"must be 'inverse_variance' or 'uniform', got {self.weighting!r}")


@dataclass
class FusedFrame:
    """One frame's fused cloud (M points, world frame)."""

    points: np.ndarray        # (M, 3)
    confidence: np.ndarray    # (M,) share of the rig's sensors that saw the point
    sensors: np.ndarray       # (M,) how many distinct sensors
    observations: np.ndarray  # (M,) how many sensor markers were merged
    spread: np.ndarray        # (M,) m, RMS distance of the members from the point (0 for one)
    time: float = 0.0         # s
    timings: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


def observations_to_world(observations: Sequence[MarkerObservations], calibration: SensorCalibration):
    """(points (N, 3), sensor (N,), sigma (N,)) of a frame's markers in the world."""
    if len(observations) != calibration.num_sensors:
        raise SensorDataError("observations", f"{len(observations)} sensors' markers for a "
                                              f"{calibration.num_sensors}-sensor calibration")
    points, owner, sigma = [], [], []
    for k, obs in enumerate(observations):
        if not isinstance(obs, MarkerObservations):
            raise SensorDataError(f"observations[{k}]", f"must be MarkerObservations, got {type(obs).__name__}")
        if len(obs):
            points.append(calibration.sensor_points(k, obs.positions))
            owner.append(np.full(len(obs), k))
            sigma.append(np.sqrt(obs.spread ** 2 / np.maximum(obs.inliers, 1) + POSITION_FLOOR ** 2))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
    return np.concatenate(points), np.concatenate(owner), np.concatenate(sigma)


def cluster(points: np.ndarray, radius: float) -> np.ndarray:
    """Single-linkage cluster labels of points closer than ``radius``."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if radius <= 0 or n == 1:
        return np.arange(n)
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    graph = sparse.coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def fuse_points(points: np.ndarray, owner: np.ndarray, sigma: np.ndarray, num_sensors: int,
                options: FusionOptions | None = None, time_s: float = 0.0) -> FusedFrame:
    options = options or FusionOptions()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(points).all():
        raise SensorDataError("points", "marker positions must be finite")
    label = cluster(points, options.radius)
    count = int(label.max()) + 1 if len(label) else 0
    w = 1.0 / sigma ** 2 if options.weighting == "inverse_variance" else np.ones(len(points))
    wsum = np.bincount(label, w, minlength=count)
    centre = np.stack([np.bincount(label, w * points[:, i], minlength=count) for i in range(3)], axis=1) / wsum[:, None] \
        if count else np.zeros((0, 3))
    members = np.bincount(label, minlength=count)
    distinct = np.bincount(np.unique(label * max(num_sensors, 1) + owner) // max(num_sensors, 1), minlength=count) \
        if count else np.zeros(0, dtype=np.int64)
    sq = np.sum((points - centre[label]) ** 2, axis=1) if count else np.zeros(0)
    spread = np.sqrt(np.bincount(label, sq, minlength=count) / np.maximum(members, 1))
    keep = distinct >= options.min_sensors
    if options.floor_clip is not None:
        keep &= centre[:, 1] >= options.floor_clip
    return FusedFrame(centre[keep], distinct[keep] / float(num_sensors), distinct[keep], members[keep], spread[keep],
                      time_s)


def fuse_frame(observations: Sequence[MarkerObservations], calibration: SensorCalibration,
               options: FusionOptions | None = None, time_s: float = 0.0) -> FusedFrame:
    points, owner, sigma = observations_to_world(observations, calibration)
    return fuse_points(points, owner, sigma, calibration.num_sensors, options, time_s)


class SensorRig:
    """The live chain for one calibrated rig: K (IR, depth) frames -> fused cloud, with the
    time of each stage. A stream source calls ``process`` once per synchronised capture."""

    def __init__(self, calibration: SensorCalibration, extract: ExtractOptions | None = None,
                 fusion: FusionOptions | None = None):
        self.calibration = calibration
        extract = extract or ExtractOptions(marker_radius=calibration.marker_radius)
        self.extractors = [MarkerExtractor(intr, extract) for intr in calibration.intrinsics]
        self.fusion = fusion or FusionOptions()

    def extract(self, irs, depths) -> list[MarkerObservations]:
        if len(irs) != len(self.extractors) or len(depths) != len(self.extractors):
            raise SensorDataError("frames", f"got {len(irs)} IR and {len(depths)} depth images for "
                                            f"{len(self.extractors)} sensors")
        return [ex(ir, depth) for ex, ir, depth in zip(self.extractors, irs, depths)]

    def process(self, irs, depths, time_s: float = 0.0) -> FusedFrame:
        start = time.perf_counter()
        observations = self.extract(irs, depths)
        mid = time.perf_counter()
        fused = fuse_frame(observations, self.calibration, self.fusion, time_s)
        end = time.perf_counter()
        fused.timings = {"extract_ms": 1000 * (mid - start), "fuse_ms": 1000 * (end - mid)}
        return fused


def fused_take(frames: Sequence[FusedFrame], fps: float, source: str = "") -> tuple[MarkerTake, np.ndarray, np.ndarray]:
    """(unlabeled MarkerTake (F, N max, 3, NaN-padded), confidence (F, N), spread (F, N)).
    Points keep their fused order: there is no identity across frames (a raw cloud)."""
    num = max((len(f) for f in frames), default=0)
    num = max(num, 1)
    points = np.full((len(frames), num, 3), np.nan)
    confidence = np.full((len(frames), num), np.nan)
    spread = np.full((len(frames), num), np.nan)
    for i, frame in enumerate(frames):
        n = len(frame)
        if n:
            points[i, :n] = frame.points
            confidence[i, :n] = frame.confidence
            spread[i, :n] = frame.spread
    take = MarkerTake(points, fps, labels=None, source_path=source, source_units="mm", source_up_axis="y")
    return take, confidence, spread
