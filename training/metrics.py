"""MoCap metrics of the paper's supplement ("Performance Metrics & Indicators"), in millimetres.

For predictions and ground truth (N, L, 3) in metres (landmarks = layout markers then joints):

* ``rmse_mm``: mean over samples of sqrt(mean over landmarks of ||gt - est||^2). The supplement
  prints sqrt(mean ||.||_2) (the norm not squared), which is not a root-*mean-squared* error and is
  not in millimetres; we use the standard form, as the numbers in its tables suggest.
* ``jpe_mm``: mean position error, mean over samples and landmarks of ||gt - est|| (for the joint
  group this is the usual MPJPE; for markers the same quantity over markers).
* ``pck1``, ``pck3``, ``pck7``: share (0..1) of landmarks within 10, 30, 70 mm, averaged per sample
  then over samples (the paper's formula).
* ``rmse3``: the paper's model-selection indicator (1 - PCK3) * RMSE, in mm (lower is better).

Each is computed for ``markers``, ``joints`` and ``all`` landmarks. Ground-truth entries that are
NaN (a landmark a benchmark does not have) are left out of that sample's means; samples with no
valid landmark in a group are left out of the group.
"""

from __future__ import annotations

import numpy as np

PCK_THRESHOLDS_MM = {"pck1": 10.0, "pck3": 30.0, "pck7": 70.0}
METRIC_KEYS = ("rmse_mm", "jpe_mm", "pck1", "pck3", "pck7", "rmse3")
GROUPS = ("markers", "joints", "all")
MM = 1000.0


def landmark_errors_mm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, L) Euclidean errors in mm (NaN where either side is missing)."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ")
    return np.linalg.norm(pred - gt, axis=-1) * MM


def metrics_from_errors(errors_mm: np.ndarray) -> dict:
    """Metrics of one group from (N, L) errors in mm (NaN = not counted)."""
    errors_mm = np.asarray(errors_mm, dtype=np.float64)
    valid = np.isfinite(errors_mm)
    count = valid.sum(axis=1)
    keep = count > 0
    if not keep.any():
        return {**{k: float("nan") for k in METRIC_KEYS}, "samples": 0, "landmarks": int(errors_mm.shape[1])}
    e, v, n = np.where(valid, errors_mm, 0.0)[keep], valid[keep], count[keep]
    out = {"rmse_mm": float(np.mean(np.sqrt((e ** 2).sum(axis=1) / n))),
           "jpe_mm": float(np.mean(e.sum(axis=1) / n))}
    for key, tau in PCK_THRESHOLDS_MM.items():
        out[key] = float(np.mean(((e < tau) & v).sum(axis=1) / n))
    out["rmse3"] = rmse3(out["rmse_mm"], out["pck3"])
    out["samples"] = int(keep.sum())
    out["landmarks"] = int(errors_mm.shape[1])
    return out


def rmse3(rmse_mm: float, pck3: float) -> float:
    """(1 - PCK3) x RMSE (mm; PCK3 as a share in 0..1)."""
    return float((1.0 - pck3) * rmse_mm)


def landmark_metrics(pred: np.ndarray, gt: np.ndarray, num_markers: int) -> dict:
    """{"markers": {...}, "joints": {...}, "all": {...}} for (N, L, 3) metres; landmarks
    [0, num_markers) are markers, the rest joints."""
    errors = landmark_errors_mm(pred, gt)
    groups = {"markers": errors[:, :num_markers], "joints": errors[:, num_markers:], "all": errors}
    return {name: metrics_from_errors(err) for name, err in groups.items() if err.shape[1] > 0}


def format_table(metrics: dict, title: str | None = None) -> str:
    """A fixed-width table of ``landmark_metrics`` output (PCKs in percent)."""
    lines = [title] if title else []
    lines.append(f"{'group':8s} {'RMSE mm':>8s} {'JPE mm':>8s} {'PCK1 %':>7s} {'PCK3 %':>7s} {'PCK7 %':>7s} "
                 f"{'rmse3':>7s} {'N':>7s}")
    for group in GROUPS:
        if group not in metrics:
            continue
        m = metrics[group]
        lines.append(f"{group:8s} {m['rmse_mm']:8.1f} {m['jpe_mm']:8.1f} {100 * m['pck1']:7.2f} "
                     f"{100 * m['pck3']:7.2f} {100 * m['pck7']:7.2f} {m['rmse3']:7.2f} {m['samples']:7d}")
    return "\n".join(lines)


# Gate of the labeling metric: a predicted marker claims a cloud point only within this distance
# (the tracking solve's gate for a marker seen in the last frame is 5 cm; a single-frame model
# gets twice that).
LABEL_GATE_M = 0.10


def labeling_metrics(pred_markers: np.ndarray, cloud: np.ndarray, cloud_marker: np.ndarray,
                     gate: float = LABEL_GATE_M, assignment: np.ndarray | None = None) -> dict:
    """How well predicted markers label the raw cloud, the same for every model family.

    ``pred_markers`` (F, M, 3) metres; ``cloud`` (F, P, 3) with NaN for empty slots; ``cloud_marker``
    (F, P): the index (into the M predicted markers) of the marker each point truly is, -1 for a
    ghost or an empty slot. Each frame's predicted markers take points by a gated optimal assignment
    (``core.track.associate``, what the solve's labeling does), so a point gets at most one label.
    ``accuracy``: share of real marker points that get their own label (the ones left unlabeled
    or mislabeled count against it); ``ghost_labeled``: share of ghost points given a label.
    ``assignment`` (F, M, P + 1), a point model's own soft assignment: adds ``assignment_accuracy``,
    the share of real marker points whose marker's argmax is that point."""
    from noisetail_addon.core.track.associate import associate

    pred_markers, cloud = np.asarray(pred_markers, np.float64), np.asarray(cloud, np.float64)
    real = correct = ghosts = ghosts_labeled = own_correct = 0
    for f in range(len(cloud)):
        present = np.isfinite(cloud[f]).all(-1)
        truth = np.where(present, cloud_marker[f], -2)
        point_of_marker = associate(pred_markers[f], cloud[f], gate).point_of_marker
        label_of_point = np.full(len(cloud[f]), -1)
        ok = point_of_marker >= 0
        label_of_point[point_of_marker[ok]] = np.flatnonzero(ok)
        is_real = truth >= 0
        real += int(is_real.sum())
        correct += int((label_of_point[is_real] == truth[is_real]).sum())
        is_ghost = present & (truth == -1)
        ghosts += int(is_ghost.sum())
        ghosts_labeled += int((label_of_point[is_ghost] >= 0).sum())
        if assignment is not None:
            best = np.asarray(assignment[f])[:, :-1].argmax(-1)  # (M,) each marker's most likely point
            own_correct += int(sum(best[m] == p for p, m in enumerate(truth) if m >= 0))
    out = {"accuracy": correct / max(real, 1), "ghost_labeled": ghosts_labeled / max(ghosts, 1),
           "marker_points": real, "ghost_points": ghosts, "gate_m": gate}
    if assignment is not None:
        out["assignment_accuracy"] = own_correct / max(real, 1)
    return out
