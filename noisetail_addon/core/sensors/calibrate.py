"""Extrinsic calibration of K depth sensors from a one-marker wand, and gravity from a floor Γ.

1. Wand observations: in every synchronised frame each sensor sees the wand's marker (or, with
   a multipath ghost, more than one blob, or nothing).
2. Initialisation: for every pair of sensors, a rigid alignment (Kabsch inside RANSAC) of their
   synchronised 3D wand tracks from the frames where both saw exactly one blob; the pairs form a
   graph and the best-connected spanning tree from the reference sensor (sensor 0) chains the
   transforms.
3. Association: in every frame each sensor's blob closest to the consensus position is the
   wand; frames seen by fewer than two sensors are left out.
4. Bundle adjustment (``scipy.optimize.least_squares``, trust-region reflective with a sparse
   Jacobian pattern): the 6-DoF pose of every sensor but the reference and the 3D wand position
   of every frame, minimising each observation's reprojection error (pixels, against the
   sub-pixel centre) and depth error (metres, against the ToF depth: it fixes the scale), each
   divided by its standard deviation, under a robust loss; observations left with residuals
   beyond ``outlier_sigma`` are dropped and the problem solved again.
5. Gravity (the paper's Γ): three floor markers, a corner with a long and a short edge; up is
   the normalised cross product long x short. The world frame: origin on the floor under the
   corner, +Y up, +Z along the long edge, +X along the short edge (so a Γ that reads as the
   letter seen from above gives +Y up). All extrinsics are re-expressed in it.

The result is a ``SensorCalibration``, saved as JSON (format ``noisetail-sensor-calibration-1``,
documented in ``docs/sensors.md``) with a residual report.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from ..rotations import axis_angle_to_matrix
from .camera import Intrinsics, RigidTransform, SensorDataError, rigid_fit
from .extract import MarkerObservations

CALIBRATION_FORMAT = "noisetail-sensor-calibration-1"
WORLD_DESCRIPTION = ("metres, Y up; origin on the floor under the corner marker of the Γ, +Z along its long edge, "
                     "+X along its short edge")
WORLD_WITHOUT_GRAVITY = "the reference sensor's camera frame (x right, y down, z forward): no floor Γ was given"
CAMERA_CONVENTION = "x right, y down, z forward (OpenCV); pixel centres at integer (u = column, v = row)"


@dataclass
class CalibrationOptions:
    pixel_sigma: float = 0.25            # px, std of a wand centre in the image
    depth_sigma_base: float = 0.003      # m, std of a wand depth: base + quad * z^2
    depth_sigma_quad: float = 0.001
    loss: str = "soft_l1"
    loss_scale: float = 2.0              # in standard deviations
    ransac_iterations: int = 300
    ransac_threshold: float = 0.04       # m
    association_radius: float = 0.06     # m
    min_shared_frames: int = 8
    max_nfev: int = 60
    depth_offsets: bool = True           # estimate a constant depth offset per sensor (ToF bias)
    outlier_sigma: float = 5.0
    gamma_radius: float = 0.03           # m, clustering the floor markers over frames
    gamma_min_share: float = 0.3         # a floor marker is seen in at least this share of frames
    seed: int = 0


@dataclass
class SensorCalibration:
    """Calibrated rig: per sensor its intrinsics and ``world_from_sensor``."""

    names: list
    intrinsics: list
    world_from_sensor: list
    marker_radius: float = 0.007
    world: str = WORLD_DESCRIPTION
    gravity: dict | None = None
    report: dict = field(default_factory=dict)
    depth_offsets: list | None = None   # m per sensor: the sensor reads depth this much too far

    def __post_init__(self):
        count = len(self.names)
        if self.depth_offsets is None:
            self.depth_offsets = [0.0] * count
        if len(self.depth_offsets) != count or not np.isfinite(np.asarray(self.depth_offsets, dtype=float)).all():
            raise SensorDataError("depth_offset", f"need one finite depth offset per sensor, got {self.depth_offsets!r}")
        self.depth_offsets = [float(v) for v in self.depth_offsets]
        if count < 1:
            raise SensorDataError("sensors", "a calibration needs at least one sensor")
        if len(self.intrinsics) != count or len(self.world_from_sensor) != count:
            raise SensorDataError("sensors", f"{count} names, {len(self.intrinsics)} intrinsics, "
                                             f"{len(self.world_from_sensor)} poses")
        if len(set(self.names)) != count:
            raise SensorDataError("sensors", f"sensor names must be unique, got {self.names}")

    @property
    def num_sensors(self) -> int:
        return len(self.names)

    def to_dict(self) -> dict:
        return {
            "format": CALIBRATION_FORMAT,
            "units": "m",
            "world": self.world,
            "camera_convention": CAMERA_CONVENTION,
            "marker_radius": self.marker_radius,
            "sensors": [{"name": name, "intrinsics": intr.to_dict(), "world_from_sensor": pose.to_dict(),
                         "depth_offset_m": offset}
                        for name, intr, pose, offset in zip(self.names, self.intrinsics, self.world_from_sensor,
                                                            self.depth_offsets)],
            "gravity": self.gravity,
            "report": self.report,
        }

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(_jsonable(self.to_dict()), indent=1) + "\n")

    @classmethod
    def from_dict(cls, data) -> "SensorCalibration":
        if not isinstance(data, dict):
            raise SensorDataError("calibration", "must be a JSON object")
        if data.get("format") != CALIBRATION_FORMAT:
            raise SensorDataError("calibration.format", f"expected {CALIBRATION_FORMAT!r}, got {data.get('format')!r}")
        sensors = data.get("sensors")
        if not isinstance(sensors, list) or not sensors:
            raise SensorDataError("calibration.sensors", "must be a non-empty list")
        names, intrinsics, poses, offsets = [], [], [], []
        for i, entry in enumerate(sensors):
            where = f"calibration.sensors[{i}]"
            if not isinstance(entry, dict):
                raise SensorDataError(where, "must be an object")
            offset = entry.get("depth_offset_m", 0.0)
            if not isinstance(offset, (int, float)) or isinstance(offset, bool) or not np.isfinite(offset):
                raise SensorDataError(f"{where}.depth_offset_m", f"must be a finite number, got {offset!r}")
            offsets.append(float(offset))
            names.append(str(entry.get("name", f"sensor{i}")))
            intrinsics.append(Intrinsics.from_dict(entry.get("intrinsics"), f"{where}.intrinsics"))
            poses.append(RigidTransform.from_dict(entry.get("world_from_sensor"), f"{where}.world_from_sensor"))
        radius = data.get("marker_radius", 0.007)
        if not isinstance(radius, (int, float)) or not np.isfinite(radius) or radius < 0:
            raise SensorDataError("calibration.marker_radius", f"must be a non-negative number, got {radius!r}")
        return cls(names, intrinsics, poses, float(radius), str(data.get("world", WORLD_DESCRIPTION)),
                   data.get("gravity"), data.get("report") or {}, offsets)

    def sensor_points(self, k: int, positions: np.ndarray) -> np.ndarray:
        """Sensor k's camera-frame marker positions in the world, its depth offset removed."""
        return self.world_from_sensor[k].apply(correct_depth(positions, self.depth_offsets[k]))

    @classmethod
    def load(cls, path) -> "SensorCalibration":
        try:
            data = json.loads(Path(path).read_text())
        except OSError as exc:
            raise SensorDataError("calibration", f"{path}: cannot read ({exc.strerror or exc})") from None
        except json.JSONDecodeError as exc:
            raise SensorDataError("calibration", f"{path}: not JSON ({exc})") from None
        return cls.from_dict(data)


def correct_depth(positions: np.ndarray, offset: float) -> np.ndarray:
    """Camera-frame points moved along their rays so that their depth is ``offset`` smaller."""
    positions = np.asarray(positions, dtype=np.float64)
    if not offset or len(positions) == 0:
        return positions
    z = positions[:, 2:3]
    return positions * ((z - offset) / np.where(np.abs(z) > 1e-9, z, 1e-9))


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# --- initialisation ------------------------------------------------------------------------

def ransac_rigid(source: np.ndarray, target: np.ndarray, iterations: int, threshold: float,
                 rng: np.random.Generator) -> tuple[RigidTransform, np.ndarray]:
    """Rigid ``target ~ T(source)`` robust to outliers: (transform, inlier mask)."""
    n = len(source)
    best = np.zeros(n, dtype=bool)
    for _ in range(iterations):
        pick = rng.choice(n, 3, replace=False)
        a = source[pick]
        if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) < 1e-4:
            continue
        transform = rigid_fit(a, target[pick])
        inliers = np.linalg.norm(transform.apply(source) - target, axis=1) < threshold
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 3:
        best = np.ones(n, dtype=bool)
    transform = rigid_fit(source[best], target[best])
    for _ in range(2):
        inliers = np.linalg.norm(transform.apply(source) - target, axis=1) < threshold
        if inliers.sum() >= 3:
            transform = rigid_fit(source[inliers], target[inliers])
    inliers = np.linalg.norm(transform.apply(source) - target, axis=1) < threshold
    return transform, inliers


def _check_wand(wand, num_sensors: int) -> None:
    if not isinstance(wand, Sequence) or len(wand) == 0:
        raise SensorDataError("wand", "no wand frames")
    for i, frame in enumerate(wand):
        if len(frame) != num_sensors:
            raise SensorDataError(f"wand[{i}]", f"has {len(frame)} sensors' observations, expected {num_sensors}")
        for k, obs in enumerate(frame):
            if not isinstance(obs, MarkerObservations):
                raise SensorDataError(f"wand[{i}][{k}]", f"must be MarkerObservations, got {type(obs).__name__}")


def initial_poses(wand: list, num_sensors: int, options: CalibrationOptions,
                  names: Sequence[str]) -> tuple[list[RigidTransform], dict]:
    """ref_from_sensor for every sensor from pairwise alignments of unambiguous wand frames."""
    rng = np.random.default_rng(options.seed)
    single = np.full((len(wand), num_sensors, 3), np.nan)
    for i, frame in enumerate(wand):
        for k, obs in enumerate(frame):
            if len(obs) == 1:
                single[i, k] = obs.positions[0]
    seen = ~np.isnan(single[..., 0])
    weights = np.zeros((num_sensors, num_sensors))
    pair_transforms = {}
    pair_report = {}
    for a in range(num_sensors):
        for b in range(a + 1, num_sensors):
            both = np.flatnonzero(seen[:, a] & seen[:, b])
            pair_report[f"{names[a]}-{names[b]}"] = {"shared_frames": int(len(both))}
            if len(both) < options.min_shared_frames:
                continue
            a_from_b, inliers = ransac_rigid(single[both, b], single[both, a], options.ransac_iterations,
                                             options.ransac_threshold, rng)
            spread = np.linalg.svd(single[both[inliers], a] - single[both[inliers], a].mean(0), compute_uv=False)
            if inliers.sum() < options.min_shared_frames or spread[1] < 0.05 * np.sqrt(inliers.sum()):
                continue  # too few agreeing frames, or a track that is (nearly) a line
            pair_transforms[(a, b)] = a_from_b
            pair_transforms[(b, a)] = a_from_b.inverse()
            weights[a, b] = weights[b, a] = inliers.sum()
            pair_report[f"{names[a]}-{names[b]}"]["inliers"] = int(inliers.sum())
    tree = minimum_spanning_tree(sparse.csr_matrix(np.where(weights > 0, 1.0 / np.maximum(weights, 1), 0.0)))
    order, predecessors = breadth_first_order(tree, 0, directed=False)
    if len(order) < num_sensors:
        missing = sorted(set(range(num_sensors)) - set(order.tolist()))
        raise SensorDataError("wand", "no usable wand frames link " + ", ".join(names[m] for m in missing)
                              + f" to {names[0]} (need at least {options.min_shared_frames} frames seen by a pair "
                              "of sensors, with the wand not moved along a line)")
    ref_from = [None] * num_sensors
    ref_from[0] = RigidTransform.identity()
    for node in order[1:]:
        parent = predecessors[node]
        ref_from[node] = ref_from[parent] @ pair_transforms[(parent, node)]
    return ref_from, pair_report


def associate(wand: list, ref_from: list[RigidTransform], radius: float):
    """Per frame, the blob of each sensor that is the wand: arrays (frame, sensor, obs index)."""
    frames, sensors, picks = [], [], []
    for i, frame in enumerate(wand):
        cands, owner, index = [], [], []
        for k, obs in enumerate(frame):
            if len(obs):
                cands.append(ref_from[k].apply(obs.positions))
                owner.extend([k] * len(obs))
                index.extend(range(len(obs)))
        if not cands:
            continue
        cands = np.concatenate(cands)
        owner = np.asarray(owner)
        index = np.asarray(index)
        if len(set(owner.tolist())) < 2:
            continue
        dist = np.linalg.norm(cands[:, None] - cands[None], axis=-1)
        close = (dist < radius) & (owner[:, None] != owner[None])
        support = np.array([len(set(owner[close[c]].tolist())) for c in range(len(cands))])
        anchor = int(np.argmax(support))
        if support[anchor] == 0:
            continue
        chosen = []
        for k in sorted(set(owner.tolist())):
            mine = np.flatnonzero(owner == k)
            best = mine[np.argmin(dist[anchor, mine])]
            if dist[anchor, best] < radius:
                chosen.append(best)
        if len(chosen) >= 2:
            frames.extend([i] * len(chosen))
            sensors.extend(owner[chosen].tolist())
            picks.extend(index[chosen].tolist())
    return np.asarray(frames, dtype=np.int64), np.asarray(sensors, dtype=np.int64), np.asarray(picks, dtype=np.int64)


# --- bundle adjustment ----------------------------------------------------------------------

@dataclass
class _Problem:
    """Parameters: [rotation vector, translation] of sensors 1..K-1 (ref_from_sensor), then
    (optionally) one depth offset per sensor, then the wand points (reference frame)."""

    intrinsics: list
    point_of: np.ndarray    # (n,) index of the observation's wand point
    sensor: np.ndarray      # (n,)
    uv: np.ndarray          # (n, 2)
    z: np.ndarray           # (n,)
    sigma_z: np.ndarray     # (n,)
    pixel_sigma: float
    num_points: int
    num_sensors: int
    offsets: bool = False

    @property
    def num_offsets(self) -> int:
        return self.num_sensors if self.offsets else 0

    def unpack(self, x):
        k = self.num_sensors - 1
        poses = x[:6 * k].reshape(k, 6)
        rot = np.concatenate([np.eye(3)[None], axis_angle_to_matrix(poses[:, :3])])
        trans = np.concatenate([np.zeros((1, 3)), poses[:, 3:]])
        offsets = x[6 * k:6 * k + self.num_offsets] if self.offsets else np.zeros(self.num_sensors)
        points = x[6 * k + self.num_offsets:].reshape(self.num_points, 3)
        return rot, trans, offsets, points

    def predict(self, x):
        rot, trans, offsets, points = self.unpack(x)
        rel = points[self.point_of] - trans[self.sensor]
        cam = np.einsum("nji,nj->ni", rot[self.sensor], rel)  # R^T (X - t)
        fx = np.array([c.fx for c in self.intrinsics])[self.sensor]
        fy = np.array([c.fy for c in self.intrinsics])[self.sensor]
        cx = np.array([c.cx for c in self.intrinsics])[self.sensor]
        cy = np.array([c.cy for c in self.intrinsics])[self.sensor]
        zc = np.where(cam[:, 2] > 1e-6, cam[:, 2], 1e-6)
        uv = np.stack([fx * cam[:, 0] / zc + cx, fy * cam[:, 1] / zc + cy], axis=1)
        return uv, cam[:, 2] + offsets[self.sensor]

    def residuals(self, x):
        uv, z = self.predict(x)
        return np.concatenate([(uv - self.uv) / self.pixel_sigma, ((z - self.z) / self.sigma_z)[:, None]], axis=1).ravel()

    def sparsity(self):
        n = len(self.sensor)
        k = self.num_sensors - 1
        rows, cols = [], []
        obs_rows = np.arange(3 * n).reshape(n, 3)
        has_pose = self.sensor > 0
        for j in range(6):
            for r in range(3):
                rows.append(obs_rows[has_pose, r])
                cols.append(6 * (self.sensor[has_pose] - 1) + j)
        if self.offsets:
            rows.append(obs_rows[:, 2])
            cols.append(6 * k + self.sensor)
        first_point = 6 * k + self.num_offsets
        for j in range(3):
            for r in range(3):
                rows.append(obs_rows[:, r])
                cols.append(first_point + 3 * self.point_of + j)
        rows = np.concatenate(rows)
        cols = np.concatenate(cols)
        return sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)),
                                 shape=(3 * n, first_point + 3 * self.num_points)).tocsr()


def bundle_adjust(wand: list, intrinsics: list, ref_from: list[RigidTransform], options: CalibrationOptions,
                  frames: np.ndarray, sensors: np.ndarray, picks: np.ndarray):
    """Refine ref_from_sensor (sensor 0 fixed) and the wand points; returns (poses, details)."""
    num_sensors = len(intrinsics)
    uv = np.array([wand[f][k].pixels[p] for f, k, p in zip(frames, sensors, picks)]).reshape(-1, 2)
    pos = np.array([wand[f][k].positions[p] for f, k, p in zip(frames, sensors, picks)]).reshape(-1, 3)
    keep = np.ones(len(frames), dtype=bool)
    result = None
    rounds = []
    poses = list(ref_from)
    points_world = None
    offsets = np.zeros(num_sensors if options.depth_offsets else 0)
    for round_index in range(2):
        f, s = frames[keep], sensors[keep]
        used, point_of = np.unique(f, return_inverse=True)
        z = pos[keep, 2]
        problem = _Problem(intrinsics, point_of, s, uv[keep], z,
                           options.depth_sigma_base + options.depth_sigma_quad * z * z, options.pixel_sigma,
                           len(used), num_sensors, options.depth_offsets)
        world = np.stack([poses[k].apply(p) for k, p in zip(s, pos[keep])])
        counts = np.bincount(point_of, minlength=len(used))[:, None]
        init_points = np.stack([np.bincount(point_of, world[:, i], minlength=len(used)) for i in range(3)], 1) / counts
        x0 = np.concatenate([np.concatenate([poses[k].rotvec, poses[k].translation]) for k in range(1, num_sensors)]
                            + [offsets] + [init_points.ravel()])
        start = time.perf_counter()
        result = least_squares(problem.residuals, x0, jac_sparsity=problem.sparsity(), method="trf",
                               loss=options.loss, f_scale=options.loss_scale, x_scale="jac",
                               max_nfev=options.max_nfev, tr_solver="lsmr")
        rot, trans, fitted_offsets, points = problem.unpack(result.x)
        poses = [RigidTransform(rot[k], trans[k]) for k in range(num_sensors)]
        if options.depth_offsets:
            offsets = fitted_offsets
        res = result.fun.reshape(-1, 3)
        norm = np.sqrt((res ** 2).sum(axis=1) / 3.0)
        rounds.append({"observations": int(keep.sum()), "frames": int(len(used)), "cost": float(result.cost),
                       "iterations": int(result.nfev), "seconds": time.perf_counter() - start})
        points_world = (used, points, problem, result.x)
        if round_index == 0:
            bad = norm > options.outlier_sigma
            if not bad.any():
                break
            idx = np.flatnonzero(keep)
            keep[idx[bad]] = False
    used, points, problem, x = points_world
    uv_pred, z_pred = problem.predict(x)
    off = offsets if options.depth_offsets else np.zeros(num_sensors)
    obs_world = np.stack([poses[k].apply(correct_depth(p[None], off[k])[0]) for k, p in zip(problem.sensor, pos[keep])])
    err3d = np.linalg.norm(obs_world - points[problem.point_of], axis=1)
    reproj = np.linalg.norm(uv_pred - problem.uv, axis=1)
    depth_err = z_pred - problem.z
    details = {"rounds": rounds, "dropped_observations": int((~keep).sum()), "frames": int(len(used)),
               "per_sensor": {}}
    for k in range(num_sensors):
        mine = problem.sensor == k
        details["per_sensor"][k] = {
            "observations": int(mine.sum()),
            "depth_offset_mm": float(1000 * offsets[k]) if options.depth_offsets else None,
            "reprojection_rms_px": float(np.sqrt(np.mean(reproj[mine] ** 2))) if mine.any() else None,
            "depth_rms_mm": float(1000 * np.sqrt(np.mean(depth_err[mine] ** 2))) if mine.any() else None,
            "residual_3d_rms_mm": float(1000 * np.sqrt(np.mean(err3d[mine] ** 2))) if mine.any() else None,
            "residual_3d_median_mm": float(1000 * np.median(err3d[mine])) if mine.any() else None,
        }
    details["reprojection_rms_px"] = float(np.sqrt(np.mean(reproj ** 2)))
    details["depth_rms_mm"] = float(1000 * np.sqrt(np.mean(depth_err ** 2)))
    details["residual_3d_rms_mm"] = float(1000 * np.sqrt(np.mean(err3d ** 2)))
    details["residual_3d_median_mm"] = float(1000 * np.median(err3d))
    details["wand_points"] = points
    details["depth_offsets"] = off
    details["wand_frames"] = used
    return poses, details


# --- gravity --------------------------------------------------------------------------------

def gamma_frame(points: np.ndarray, marker_radius: float = 0.0) -> tuple[RigidTransform, dict]:
    """World frame from the three Γ markers (any order), in the frame the points are given in:
    returns (world_from_input, description). Up = normalise(long x short)."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape != (3, 3) or not np.isfinite(points).all():
        raise SensorDataError("gamma", f"need three finite 3D marker positions, got shape {points.shape}")
    pairs = [(0, 1), (0, 2), (1, 2)]
    lengths = [np.linalg.norm(points[i] - points[j]) for i, j in pairs]
    hyp = int(np.argmax(lengths))
    corner = ({0, 1, 2} - set(pairs[hyp])).pop()
    ends = list(pairs[hyp])
    d = [np.linalg.norm(points[e] - points[corner]) for e in ends]
    if min(d) < 1e-3:
        raise SensorDataError("gamma", "two floor markers coincide")
    long_end, short_end = (ends[0], ends[1]) if d[0] >= d[1] else (ends[1], ends[0])
    c = points[corner]
    long_edge = points[long_end] - c
    short_edge = points[short_end] - c
    up = np.cross(long_edge, short_edge)
    if np.linalg.norm(up) < 1e-6:
        raise SensorDataError("gamma", "the three floor markers are collinear")
    up /= np.linalg.norm(up)
    angle = float(np.degrees(np.arccos(np.clip(long_edge @ short_edge / (np.linalg.norm(long_edge) * np.linalg.norm(short_edge)), -1, 1))))
    info = {"corner": c, "long_end": points[long_end], "short_end": points[short_end],
            "long_length": float(np.linalg.norm(long_edge)), "short_length": float(np.linalg.norm(short_edge)),
            "angle_deg": angle, "up": up}
    return _frame_from(c, long_edge, up, marker_radius), info


def _frame_from(corner, long_edge, up, marker_radius) -> RigidTransform:
    z = long_edge - (long_edge @ up) * up
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    basis = np.stack([x, up, z], axis=1)  # world axes in input coordinates
    origin = corner - marker_radius * up
    return RigidTransform(basis.T, -basis.T @ origin)


def floor_markers(floor: list, ref_from: list[RigidTransform], options: CalibrationOptions,
                  offsets=None) -> np.ndarray:
    """The three Γ markers (reference frame) from the floor capture."""
    pts, frame_of = [], []
    offsets = np.zeros(len(ref_from)) if offsets is None else offsets
    for i, frame in enumerate(floor):
        for k, obs in enumerate(frame):
            if len(obs):
                pts.append(ref_from[k].apply(correct_depth(obs.positions, offsets[k])))
                frame_of.extend([i] * len(obs))
    if not pts:
        raise SensorDataError("floor", "no markers seen in the floor capture")
    pts = np.concatenate(pts)
    frame_of = np.asarray(frame_of)
    pairs = cKDTree(pts).query_pairs(options.gamma_radius, output_type="ndarray")
    graph = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    count, label = connected_components(graph, directed=False)
    support = np.array([len(set(frame_of[label == c].tolist())) for c in range(count)])
    strong = np.flatnonzero(support >= max(1, options.gamma_min_share * len(floor)))
    if len(strong) != 3:
        raise SensorDataError("floor", f"found {len(strong)} markers seen steadily in the floor capture, "
                                       "expected the 3 markers of the Γ")
    return np.stack([np.median(pts[label == c], axis=0) for c in strong])


# --- the whole calibration ------------------------------------------------------------------

def calibrate_sensors(wand: list, intrinsics: Sequence[Intrinsics], names: Sequence[str] | None = None,
                      floor: list | None = None, options: CalibrationOptions | None = None,
                      marker_radius: float = 0.007) -> SensorCalibration:
    """Calibrate K sensors. ``wand`` and ``floor``: per frame, a list of K ``MarkerObservations``."""
    options = options or CalibrationOptions()
    intrinsics = list(intrinsics)
    num_sensors = len(intrinsics)
    if num_sensors < 2:
        raise SensorDataError("intrinsics", f"need at least 2 sensors to calibrate, got {num_sensors}")
    for k, intr in enumerate(intrinsics):
        if not isinstance(intr, Intrinsics):
            raise SensorDataError(f"intrinsics[{k}]", f"must be an Intrinsics, got {type(intr).__name__}")
    names = list(names) if names is not None else [f"sensor{k}" for k in range(num_sensors)]
    if len(names) != num_sensors:
        raise SensorDataError("names", f"{len(names)} names for {num_sensors} sensors")
    _check_wand(wand, num_sensors)
    start = time.perf_counter()
    init, pairs = initial_poses(wand, num_sensors, options, names)
    frames, sensors, picks = associate(wand, init, options.association_radius)
    if len(np.unique(frames)) < options.min_shared_frames:
        raise SensorDataError("wand", f"only {len(np.unique(frames))} wand frames seen by two sensors or more")
    ref_from, details = bundle_adjust(wand, intrinsics, init, options, frames, sensors, picks)
    wand_points = details.pop("wand_points")
    offsets = details.pop("depth_offsets")
    details.pop("wand_frames")
    report = {
        "wand_frames": len(wand),
        "wand_frames_used": details["frames"],
        "pairs": pairs,
        "bundle_adjustment": {key: value for key, value in details.items() if key != "per_sensor"},
        "sensors": {names[k]: value for k, value in details["per_sensor"].items()},
    }
    world_from_ref = RigidTransform.identity()
    gravity = None
    world = WORLD_WITHOUT_GRAVITY
    if floor:
        gamma = floor_markers(floor, ref_from, options, offsets)
        world_from_ref, info = gamma_frame(gamma, marker_radius)
        heights = [(world_from_ref @ pose).translation[1] for pose in ref_from]
        warnings = []
        if np.median(heights) < 0:
            info["up"] = -info["up"]
            world_from_ref = _frame_from(info["corner"], info["long_end"] - info["corner"], info["up"], marker_radius)
            warnings.append("the sensors were below the floor the Γ defines (a mirrored Γ?): up flipped")
        if abs(info["angle_deg"] - 90.0) > 10.0:
            warnings.append(f"the Γ's corner angle is {info['angle_deg']:.1f} degrees, not 90")
        gravity = {"source": "gamma", "up_in_reference": info["up"], "corner_in_reference": info["corner"],
                   "long_end_in_reference": info["long_end"], "short_end_in_reference": info["short_end"],
                   "long_length_m": info["long_length"], "short_length_m": info["short_length"],
                   "angle_deg": info["angle_deg"], "warnings": warnings}
        world = WORLD_DESCRIPTION
    poses = [world_from_ref @ pose for pose in ref_from]
    report["sensor_heights_m"] = {names[k]: float(p.translation[1]) for k, p in enumerate(poses)}
    wand_world = world_from_ref.apply(wand_points)
    report["wand_extent_m"] = (wand_world.max(0) - wand_world.min(0)).tolist()
    report["seconds"] = time.perf_counter() - start
    return SensorCalibration(names, intrinsics, poses, marker_radius, world, gravity, report, list(offsets))
