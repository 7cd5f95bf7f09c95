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
* Noise statistics (``noise_statistics``): the fused clouds described in the terms of the
  training corruption (``core.evaluate_real.CORRUPTIONS``): per frame the share of markers
  missing, the extra points (ghosts: no true marker within the gate; duplicates: a second point
  on a marker), and the displacement of the matched markers.
* ``calibration_report``: what ``sensors calibrate --json`` writes - the calibration's own
  residuals and, where the capture has a simulator's truth, each sensor's error against it.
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


def truth_poses(calibration: SensorCalibration, world_from_sensor_true: np.ndarray) -> tuple[list, RigidTransform, str]:
    """The true poses in the calibration's world: (poses, calibration_world_from_truth_world,
    frame). With a Γ the calibrated world is the simulator's (no alignment); without one it is
    the reference sensor's camera frame, so the truth is moved there."""
    truth = [RigidTransform(m[:3, :3], m[:3, 3]) for m in np.asarray(world_from_sensor_true)]
    if len(truth) != calibration.num_sensors:
        raise SensorDataError("truth.world_from_sensor", f"{len(truth)} sensors in the truth, "
                                                         f"{calibration.num_sensors} calibrated")
    if calibration.gravity is not None:
        return truth, RigidTransform.identity(), "world"
    ref_from_world = truth[0].inverse()
    return [ref_from_world @ t for t in truth], ref_from_world, "reference sensor"


def calibration_errors(calibration: SensorCalibration, world_from_sensor_true: np.ndarray) -> dict:
    """Per sensor rotation (deg) and optical-centre (mm) error against the truth, every pair's
    gauge-free error, the gravity tilt (None without a Γ: the world is then the reference
    camera's, and the errors are relative to it)."""
    truth, _, frame = truth_poses(calibration, world_from_sensor_true)
    out = {"frame": frame, "sensors": {}, "pairs": {}}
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
    out["gravity_tilt_deg"] = None
    if frame == "world":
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


def wand_errors(calibration: SensorCalibration, wand: list, truth: dict, gate: float = 0.03) -> dict:
    """The wand's marker fused with the calibration, frame by frame, against its true position
    (mm): the rig's 3D accuracy where the calibration was measured. ``wand``: per frame the K
    sensors' ``MarkerObservations``."""
    from .fuse import fuse_frame

    _, calib_from_truth, frame = truth_poses(calibration, truth["world_from_sensor"])
    points = calib_from_truth.apply(np.asarray(truth["wand_points"]).reshape(-1, 3))
    if len(points) != len(wand):
        raise SensorDataError("truth.wand_points", f"{len(points)} true wand frames for {len(wand)} wand frames")
    errors, fused_frames = [], 0
    for obs, true_point in zip(wand, points):
        cloud = fuse_frame(obs, calibration).points
        if len(cloud):
            fused_frames += 1
            d = np.linalg.norm(cloud - true_point, axis=1).min()
            if d < gate:
                errors.append(d)
    return {"frame": frame, "gate_mm": 1000 * gate, "frames": len(wand), "frames_with_points": fused_frames,
            "found": len(errors) / max(len(wand), 1), "error_mm": _stats_mm(np.asarray(errors))}


def calibration_report(calibration: SensorCalibration, truth: dict | None = None, wand: list | None = None) -> dict:
    """What ``sensors calibrate --json`` writes: the calibration's report (``calibration.report``,
    unchanged keys) with, per sensor, ``rotation_error_deg`` and ``translation_error_mm`` against
    the truth where it is known (else None) beside the sensor's residuals, and on top the 3D
    marker residual of the bundle adjustment, ``truth_known`` and ``errors_vs_truth``."""
    import copy

    report = copy.deepcopy(calibration.report)
    ba = report.get("bundle_adjustment", {})
    sensors = report.get("sensors", {})
    errors = None
    if truth is not None and "world_from_sensor" in truth:
        errors = calibration_errors(calibration, truth["world_from_sensor"])
        if wand is not None and "wand_points" in truth and len(np.asarray(truth["wand_points"]).reshape(-1, 3)) == len(wand):
            errors["wand_marker"] = wand_errors(calibration, wand, truth)
    for k, name in enumerate(calibration.names):
        entry = sensors.setdefault(name, {})
        err = errors["sensors"][name] if errors else None
        entry["rotation_error_deg"] = err["rotation_deg"] if err else None
        entry["translation_error_mm"] = err["translation_mm"] if err else None
        entry["depth_offset_mm"] = entry.get("depth_offset_mm", 1000 * calibration.depth_offsets[k])
        if truth is not None and "depth_bias" in truth:
            entry["true_depth_bias_mm"] = float(1000 * np.asarray(truth["depth_bias"])[k])
    report["sensors"] = sensors
    report["residual_3d_rms_mm"] = ba.get("residual_3d_rms_mm")
    report["residual_3d_median_mm"] = ba.get("residual_3d_median_mm")
    report["reprojection_rms_px"] = ba.get("reprojection_rms_px")
    report["depth_rms_mm"] = ba.get("depth_rms_mm")
    report["world"] = calibration.world
    report["gravity"] = calibration.gravity
    report["truth_known"] = errors is not None
    report["errors_vs_truth"] = errors
    return report


# --- noise statistics (vs the training corruption) -----------------------------------------

def point_truth_labels(cloud: np.ndarray, truth: np.ndarray, gate: float = 0.03, one_to_one: bool = False) -> np.ndarray:
    """(N,) the true marker of each point of a cloud: the nearest true marker within ``gate``,
    else -1 (a ghost). ``one_to_one``: markers matched to points one-to-one (Hungarian), so a
    second point on a marker (a duplicate) is -1 as well."""
    cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    truth = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(cloud), -1, dtype=np.int64)
    ok = np.isfinite(truth).all(axis=1)
    if len(cloud) == 0 or not ok.any():
        return out
    index = np.flatnonzero(ok)
    if one_to_one:
        rows, cols, _ = _match(cloud, truth[index], gate)
        out[rows] = index[cols]
        return out
    dist = np.linalg.norm(cloud[:, None] - truth[index][None], axis=-1)
    nearest = dist.argmin(axis=1)
    near = dist[np.arange(len(cloud)), nearest] < gate
    out[near] = index[nearest[near]]
    return out


def _spread_stats(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return {"mean": 0.0, "p50": 0.0, "p95": 0.0, "max": 0.0}
    return {"mean": float(values.mean()), "p50": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(values.max())}


def displacement_stats(displacements: np.ndarray) -> dict:
    """Statistics (mm) of (n, 3) displacements of matched markers from their true centres."""
    d = 1000.0 * np.asarray(displacements, dtype=np.float64).reshape(-1, 3)
    if len(d) == 0:
        return {"count": 0}
    norm = np.linalg.norm(d, axis=1)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return {"count": int(len(d)), "median": float(np.median(norm)), "mean": float(norm.mean()),
            "p95": float(np.percentile(norm, 95)), "p99": float(np.percentile(norm, 99)), "max": float(norm.max()),
            "rms": float(np.sqrt(np.mean(norm ** 2))),
            "share_over_10mm": float((norm > 10).mean()), "share_over_20mm": float((norm > 20).mean()),
            "axis_sigma_robust": float(np.mean(1.4826 * mad)), "axis_std": float(np.mean(d.std(axis=0)))}


def noise_statistics(clouds: list, truth_points: np.ndarray, gate: float = 0.03) -> dict:
    """The clouds' corruption in the terms of ``core.evaluate_real.CORRUPTIONS``: each frame's
    points matched one-to-one to the true markers within ``gate`` (Hungarian). Per frame: the
    markers missing (no point matched), the extra points - ghosts (no true marker within the
    gate) and duplicates (within the gate of a marker another point took) - and, over all
    matches, the displacement of the matched markers (mm). A displacement beyond the gate shows
    up as a missing marker plus a ghost."""
    truth_points = np.asarray(truth_points, dtype=np.float64)
    if len(clouds) != len(truth_points):
        raise SensorDataError("frames", f"{len(clouds)} clouds for {len(truth_points)} true frames")
    missing, extra, ghosts, duplicates, markers, displacement = [], [], [], [], [], []
    for cloud, truth in zip(clouds, truth_points):
        cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
        cloud = cloud[np.isfinite(cloud).all(axis=1)]
        ok = np.isfinite(truth).all(axis=1)
        present = truth[ok]
        rows, cols, _ = _match(cloud, present, gate)
        displacement.append(cloud[rows] - present[cols])
        markers.append(len(present))
        missing.append(len(present) - len(rows))
        rest = np.setdiff1d(np.arange(len(cloud)), rows)
        near = np.zeros(len(rest), dtype=bool)
        if len(rest) and len(present):
            near = np.linalg.norm(cloud[rest][:, None] - present[None], axis=-1).min(axis=1) < gate
        extra.append(len(rest))
        duplicates.append(int(near.sum()))
        ghosts.append(int((~near).sum()))
    markers = np.asarray(markers, dtype=np.float64)
    missing = np.asarray(missing, dtype=np.float64)
    extra = np.asarray(extra, dtype=np.float64)
    frames = len(clouds)
    return {
        "frames": frames, "gate_mm": 1000 * gate, "markers_per_frame": float(markers.mean()) if frames else 0.0,
        "missing_share": float(np.mean(missing / np.maximum(markers, 1))) if frames else 0.0,
        "frames_with_missing": float(np.mean(missing > 0)) if frames else 0.0,
        "missing_per_frame": _spread_stats(missing),
        "extra_per_frame": _spread_stats(extra),
        "ghosts_per_frame": float(np.mean(ghosts)) if frames else 0.0,
        "duplicates_per_frame": float(np.mean(duplicates)) if frames else 0.0,
        "frames_with_extra": float(np.mean(extra > 0)) if frames else 0.0,
        "displacement_mm": displacement_stats(np.concatenate(displacement) if displacement else np.zeros((0, 3))),
    }
