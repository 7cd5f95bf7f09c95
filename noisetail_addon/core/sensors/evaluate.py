"""Scores of the sensor chain against a simulated capture's ground truth (``truth.npz``).

* Calibration: per sensor, the rotation (degrees) and optical-centre (mm) error of the
  calibrated ``world_from_sensor`` against the truth (the simulator's world is the Γ's, so no
  alignment is needed), the gauge-free error of every pair's relative pose, and the tilt of the
  estimated up direction (gravity).
* Markers: per frame, fused points are matched one-to-one to the true marker centres
  (Hungarian, gated at ``gate``). Recall over all markers and over the markers bright enough for
  at least one sensor; precision over fused points; the unmatched points split into ghosts
  (within the gate of a multipath ghost's return), duplicates (within ``duplicate_gate`` of a
  true marker: one marker that fusion left as two points) and other; errors of the matches, in
  mm, overall and by the number of sensors that saw the point.
* Extraction: the same per sensor, in the camera frame, before fusion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from .calibrate import SensorCalibration
from .camera import RigidTransform, SensorDataError, rotation_angle_deg


def load_truth(path) -> dict:
    path = Path(path)
    if path.is_dir():
        path = path / "truth.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except FileNotFoundError:
        raise SensorDataError("truth", f"{path} not found (only simulated captures have a ground truth)") from None
    except (OSError, ValueError) as exc:
        raise SensorDataError("truth", f"{path}: cannot read ({exc})") from None


def _stats_mm(d: np.ndarray) -> dict:
    if len(d) == 0:
        return {"count": 0}
    d = 1000.0 * np.asarray(d)
    return {"count": int(len(d)), "mean": float(d.mean()), "median": float(np.median(d)),
            "p95": float(np.percentile(d, 95)), "rms": float(np.sqrt(np.mean(d ** 2))), "max": float(d.max())}


def calibration_errors(calibration: SensorCalibration, world_from_sensor_true: np.ndarray) -> dict:
    truth = [RigidTransform(m[:3, :3], m[:3, 3]) for m in np.asarray(world_from_sensor_true)]
    if len(truth) != calibration.num_sensors:
        raise SensorDataError("truth.world_from_sensor", f"{len(truth)} sensors in the truth, "
                                                         f"{calibration.num_sensors} calibrated")
    out = {"sensors": {}, "pairs": {}}
    for k, (est, tru) in enumerate(zip(calibration.world_from_sensor, truth)):
        out["sensors"][calibration.names[k]] = {
            "rotation_deg": rotation_angle_deg(est.rotation, tru.rotation),
            "translation_mm": float(1000 * np.linalg.norm(est.translation - tru.translation))}
    for a in range(len(truth)):
        for b in range(a + 1, len(truth)):
            est = calibration.world_from_sensor[a].inverse() @ calibration.world_from_sensor[b]
            tru = truth[a].inverse() @ truth[b]
            out["pairs"][f"{calibration.names[a]}-{calibration.names[b]}"] = {
                "rotation_deg": rotation_angle_deg(est.rotation, tru.rotation),
                "translation_mm": float(1000 * np.linalg.norm(est.translation - tru.translation))}
    # Gravity: the world's up seen from the reference sensor, estimated vs true (tilt only; the
    # rest of the rotation error is a turn about the vertical).
    up_est = calibration.world_from_sensor[0].rotation.T @ np.array([0.0, 1.0, 0.0])
    up_true = truth[0].rotation.T @ np.array([0.0, 1.0, 0.0])
    out["gravity_tilt_deg"] = float(np.degrees(np.arccos(np.clip(up_est @ up_true, -1.0, 1.0))))
    rot = [v["rotation_deg"] for v in out["sensors"].values()]
    trans = [v["translation_mm"] for v in out["sensors"].values()]
    out["rotation_deg_mean"], out["rotation_deg_max"] = float(np.mean(rot)), float(np.max(rot))
    out["translation_mm_mean"], out["translation_mm_max"] = float(np.mean(trans)), float(np.max(trans))
    return out


def _match(points: np.ndarray, truth: np.ndarray, gate: float):
    """One-to-one matches (fused index, truth index, distance) within ``gate``."""
    if len(points) == 0 or len(truth) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    dist = np.linalg.norm(points[:, None] - truth[None], axis=-1)
    rows, cols = linear_sum_assignment(np.where(dist < gate, dist, 1e3))
    ok = dist[rows, cols] < gate
    return rows[ok], cols[ok], dist[rows[ok], cols[ok]]


def marker_errors(clouds: list, truth_points: np.ndarray, seen: np.ndarray, ghost_frame: np.ndarray,
                  ghost_points: np.ndarray, sensors_of: list | None = None, gate: float = 0.03,
                  duplicate_gate: float = 0.06) -> dict:
    """``clouds``: per frame (M_i, 3) points; ``truth_points`` (F, M, 3); ``seen`` (F, M) bool
    (bright enough for at least one sensor); ``sensors_of``: per frame (M_i,) sensor counts."""
    if len(clouds) != len(truth_points):
        raise SensorDataError("frames", f"{len(clouds)} fused frames for {len(truth_points)} true frames")
    errors, by_sensors = [], {}
    matched = seen_total = all_total = points_total = ghosts = duplicates = 0
    ghost_hits = ghost_total = 0
    matched_seen = 0
    for i, cloud in enumerate(clouds):
        cloud = np.asarray(cloud).reshape(-1, 3)
        truth = truth_points[i]
        rows, cols, dist = _match(cloud, truth, gate)
        matched += len(rows)
        matched_seen += int(seen[i][cols].sum())
        seen_total += int(seen[i].sum())
        all_total += len(truth)
        points_total += len(cloud)
        errors.append(dist)
        if sensors_of is not None:
            for r, d in zip(rows, dist):
                by_sensors.setdefault(int(sensors_of[i][r]), []).append(d)
        unmatched = np.setdiff1d(np.arange(len(cloud)), rows)
        frame_ghosts = ghost_points[ghost_frame == i]
        ghost_total += len(frame_ghosts)
        if len(frame_ghosts) and len(cloud):
            ghost_hits += int((np.linalg.norm(frame_ghosts[:, None] - cloud[None], axis=-1).min(axis=1) < gate).sum())
        if len(unmatched):
            rest = cloud[unmatched]
            is_ghost = np.zeros(len(rest), dtype=bool)
            if len(frame_ghosts):
                is_ghost = np.linalg.norm(rest[:, None] - frame_ghosts[None], axis=-1).min(axis=1) < gate
            near_true = np.linalg.norm(rest[:, None] - truth[None], axis=-1).min(axis=1) < duplicate_gate
            ghosts += int(is_ghost.sum())
            duplicates += int((~is_ghost & near_true).sum())
    errors = np.concatenate(errors) if errors else np.zeros(0)
    other = points_total - matched - ghosts - duplicates
    return {
        "frames": len(clouds), "gate_mm": 1000 * gate,
        "recall_all": matched / max(all_total, 1),
        "recall_seen": matched_seen / max(seen_total, 1),
        "precision": matched / max(points_total, 1),
        "points_per_frame": points_total / max(len(clouds), 1),
        "true_markers_per_frame": all_total / max(len(clouds), 1),
        "seen_markers_per_frame": seen_total / max(len(clouds), 1),
        "ghost_share": ghosts / max(points_total, 1),
        "duplicate_share": duplicates / max(points_total, 1),
        "other_share": other / max(points_total, 1),
        "ghost_recall": ghost_hits / max(ghost_total, 1),
        "ghosts_per_frame": ghost_total / max(len(clouds), 1),
        "error_mm": _stats_mm(errors),
        "error_mm_by_sensors": {str(k): _stats_mm(np.asarray(v)) for k, v in sorted(by_sensors.items())},
    }


def extraction_errors(frames: list, truth: dict, prefix: str = "take", threshold: float = 16000.0,
                      gate: float = 0.03) -> dict:
    """Per sensor, extracted markers (camera frame) against the true markers drawn for it."""
    poses = [RigidTransform(m[:3, :3], m[:3, 3]).inverse() for m in truth["world_from_sensor"]]
    points = truth[f"{prefix}_points"]
    peak = truth[f"{prefix}_peak"]
    ghost_frame, ghost_sensor = truth[f"{prefix}_ghost_frame"], truth[f"{prefix}_ghost_sensor"]
    ghost_points = truth[f"{prefix}_ghost_points"]
    out = {}
    for k, camera_from_world in enumerate(poses):
        clouds = [frame[k].positions for frame in frames]
        truth_cam = np.stack([camera_from_world.apply(p) for p in points])
        seen = peak[:, k] >= threshold
        mine = ghost_sensor == k
        ghosts_cam = camera_from_world.apply(ghost_points[mine]) if mine.any() else np.zeros((0, 3))
        result = marker_errors(clouds, truth_cam, seen, ghost_frame[mine], ghosts_cam, None, gate)
        # Per sensor, "recall" means of the markers this sensor could see.
        out[str(truth["names"][k])] = {key: result[key] for key in
                                       ("recall_seen", "precision", "ghost_share", "ghost_recall", "points_per_frame",
                                        "seen_markers_per_frame", "error_mm")}
    return out
