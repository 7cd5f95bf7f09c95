"""Evaluate the solve on a real labeled recording: solved layout markers vs the recording's labels.

    python -m noisetail_addon evaluate-real TAKE.c3d --json out.json [--corrupt paper|heavy]
        [--model M.onnx | --labeled] [--layout L] [--body B] [--frames a:b] [--seed 0]

With a landmark model the labels are stripped and each frame's points shuffled before solving,
so the network must find the markers itself. ``--labeled`` evaluates the fitter alone: the
recording's own labeled markers are the landmarks (no network). ``--corrupt`` first applies the
paper's input corruption (occlusion, ghosts, shift; numbers of NoiseTail's presets in
``training/synth/config.py``); in labeled mode ghosts are dropped (they carry no label) and
occluded markers are missing. The solved body's layout markers are compared with the
*uncorrupted* recorded markers wherever the recording has them: RMSE, median, PCK at 10/20/30/50/
70 mm, per marker; markers hidden by ``--corrupt`` are also scored on their own (the body
predicts them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io.take import MarkerTake
from .layouts.matching import marker_columns, match_markers

PCK_MM = (10, 20, 30, 50, 70)


@dataclass(frozen=True)
class Corruption:
    """The paper's corruption law; numbers mirror training/synth/config.py's presets."""

    occlusion_prob: float
    occlusion_count: tuple[int, int]
    ghost_prob: float
    ghost_count: tuple[int, int]
    shift_prob: float
    shift_count: int
    shift_max: float
    jitter_sigma: float


CORRUPTIONS = {
    "paper": Corruption(0.7, (1, 8), 0.7, (1, 4), 0.8, 8, 0.02, 0.0),
    "heavy": Corruption(0.9, (3, 20), 0.9, (2, 12), 0.9, 20, 0.04, 0.005),
}


def corrupt_frames(points: np.ndarray, corruption: Corruption, rng: np.random.Generator):
    """(F, N, 3) NaN-missing points -> (corrupted (F, N, 3), occluded (F, N) bool, ghosts list of (G_f, 3))."""
    out = points.copy()
    num_frames, num_points = points.shape[:2]
    occluded = np.zeros((num_frames, num_points), dtype=bool)
    ghosts = []
    c = corruption
    for f in range(num_frames):
        visible = np.flatnonzero(np.isfinite(out[f]).all(-1))
        if len(visible) and rng.random() < c.occlusion_prob:
            k = min(int(rng.integers(c.occlusion_count[0], c.occlusion_count[1] + 1)), max(0, len(visible) - 8))
            hide = rng.choice(visible, size=k, replace=False) if k > 0 else np.zeros(0, dtype=int)
            occluded[f, hide] = True
            out[f, hide] = np.nan
        visible = np.flatnonzero(np.isfinite(out[f]).all(-1))
        g = np.zeros((0, 3))
        if len(visible) > 3 and rng.random() < c.ghost_prob:
            count = int(rng.integers(c.ghost_count[0], c.ghost_count[1] + 1))
            pts = out[f, visible]
            g = rng.multivariate_normal(np.median(pts, axis=0), np.cov(pts.T), size=count)
        ghosts.append(g)
        if len(visible) and rng.random() < c.shift_prob:
            k = min(int(rng.integers(1, c.shift_count + 1)), len(visible))
            idx = rng.choice(visible, size=k, replace=False)
            out[f, idx] += rng.uniform(-c.shift_max, c.shift_max, (k, 3))
        if c.jitter_sigma > 0:
            out[f, visible] += rng.normal(0, c.jitter_sigma, (len(visible), 3))
    return out, occluded, ghosts


GHOST = -1  # true label of a point that is no marker of the layout (ghost)
PADDING = -2  # a NaN slot of the padded cloud


def unlabeled_take(take: MarkerTake, points: np.ndarray, ghosts, rng: np.random.Generator):
    """Labels stripped, ghosts appended, each frame's points shuffled (NaN padding last).
    Returns (take, truth (F, W) int: each point's layout marker index, GHOST or PADDING)."""
    width = points.shape[1] + max([len(g) for g in ghosts] + [0])
    out = np.full((points.shape[0], width, 3), np.nan)
    truth = np.full((points.shape[0], width), PADDING, dtype=np.int64)
    for f in range(points.shape[0]):
        present = np.flatnonzero(np.isfinite(points[f]).all(-1))
        cloud = np.concatenate([points[f, present], ghosts[f]]) if len(ghosts[f]) else points[f, present]
        labels = np.concatenate([present, np.full(len(ghosts[f]), GHOST)])
        order = rng.permutation(len(cloud))
        out[f, :len(cloud)] = cloud[order]
        truth[f, :len(cloud)] = labels[order]
    return MarkerTake(points=out, fps=take.fps, valid=take.valid.copy(), labels=None, source_path=take.source_path,
                      first_frame=take.first_frame), truth


def labeling_metrics(predicted: np.ndarray, truth: np.ndarray, frames: np.ndarray | None = None) -> dict:
    """SOMA-style labeling scores over every observed point (ghosts are the negatives).

    predicted / truth: (F, N) marker index per point, -1 = unassigned / ghost (PADDING slots
    are skipped). accuracy: share of points whose label is right (a ghost left unassigned is
    right); precision: share of assigned points with the right marker; recall: share of real
    marker points assigned their own marker; F1 their harmonic mean."""
    real = truth != PADDING
    if frames is not None:
        real &= frames[:, None]
    p, t = predicted[real], truth[real]
    if p.size == 0:
        return {"points": 0}
    correct = p == t
    assigned = p >= 0
    is_marker = t >= 0
    tp = int((correct & assigned).sum())
    precision = tp / max(int(assigned.sum()), 1)
    recall = tp / max(int(is_marker.sum()), 1)
    f1 = 2 * precision * recall / max(precision + recall, 1e-12)
    return {"points": int(p.size), "accuracy": float(correct.mean()), "precision": float(precision),
            "recall": float(recall), "f1": float(f1), "ghosts": int((~is_marker).sum()),
            "ghosts_assigned": int((~is_marker & assigned).sum()),
            "wrong_marker": int((is_marker & assigned & ~correct).sum())}


def per_frame_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(F,) RMSE (mm) over each frame's scored markers, NaN where none is scored."""
    err = np.where(mask, np.linalg.norm(np.nan_to_num(pred - truth), axis=-1) * 1e3, np.nan)
    squared = np.where(mask, err, 0.0) ** 2
    count = mask.sum(1)
    return np.where(count > 0, np.sqrt(squared.sum(1) / np.maximum(count, 1)), np.nan)


def frame_error_shares(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, thresholds_mm=(30, 50, 100)) -> dict:
    """Share of frames whose RMSE over the scored markers is above each threshold (percent)."""
    counted = mask.any(1)
    rmse = per_frame_rmse(pred, truth, mask)
    out = {"frames": int(counted.sum())}
    for t in thresholds_mm:
        out[f"frames_over_{t}mm_pct"] = float((rmse[counted] > t).mean() * 100) if counted.any() else None
    return out


def marker_metrics(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, labels) -> dict:
    err = np.linalg.norm(pred - truth, axis=-1) * 1e3  # (F, M) mm
    use = mask & np.isfinite(err)
    values = err[use]
    if values.size == 0:
        return {"samples": 0}
    out = {"samples": int(values.size), "rmse_mm": float(np.sqrt(np.mean(values ** 2))),
           "mean_mm": float(values.mean()), "median_mm": float(np.median(values)),
           "p95_mm": float(np.percentile(values, 95))}
    for t in PCK_MM:
        out[f"pck{t}mm"] = float((values < t).mean() * 100)
    per = {}
    for m, label in enumerate(labels):
        v = err[use[:, m], m]
        if v.size:
            per[label] = {"rmse_mm": float(np.sqrt(np.mean(v ** 2))), "samples": int(v.size)}
    out["per_marker"] = per
    return out


def evaluate_real(path, model=None, labeled: bool = False, corrupt: str | None = None, layout=None, body=None,
                  frames=None, seed: int = 0, options=None, progress=None) -> dict:
    from .io import read_take
    from .pipeline import SolveError, frame_slice, resolve_body, resolve_layout, solve_take

    if model is None and not labeled:
        raise SolveError("evaluate-real needs a landmark model: pass one (the CLI defaults to the shipped model), "
                         "or --labeled to evaluate the fitter alone on the recording's own labels")
    take = read_take(path) if not isinstance(path, MarkerTake) else path
    sl = frame_slice(frames, take.num_frames)
    if sl != slice(0, take.num_frames):
        take = take.subset(sl)
    body = resolve_body(body)
    layout = resolve_layout(layout, body, model)
    truth = match_markers(layout, take)  # (F, M, 3)
    rng = np.random.default_rng(seed)
    matched = np.array(marker_columns(layout, take.labels)) >= 0
    points = truth.copy()
    occluded = np.zeros(truth.shape[:2], dtype=bool)
    ghosts = [np.zeros((0, 3))] * take.num_frames
    if corrupt:
        if corrupt not in CORRUPTIONS:
            raise SolveError(f"--corrupt must be one of {', '.join(CORRUPTIONS)}, got '{corrupt}'")
        points, occluded, ghosts = corrupt_frames(truth, CORRUPTIONS[corrupt], rng)
    if labeled:
        solve_input = MarkerTake(points=points, fps=take.fps, valid=take.valid.copy(), labels=layout.marker_labels,
                                 source_path=take.source_path, first_frame=take.first_frame)
        result = solve_take(solve_input, None, body, layout, None, options, progress=progress)
    else:
        solve_input, point_truth = unlabeled_take(take, points, ghosts, rng)
        result = solve_take(solve_input, model, body, layout, None, options, progress=progress)
    solved = result.solved[:, None]
    pred = result.fitted_landmarks[:, :layout.num_markers]
    recorded = np.isfinite(truth).all(-1)
    labels = layout.marker_labels
    report = {
        "take": str(getattr(take, "source_path", path)), "mode": "labeled (fitter only)" if labeled else "blind (landmark model + tracking solve)",
        "corrupt": corrupt or "none", "seed": seed, "layout": layout.name, "body": body.name,
        "frames": int(take.num_frames), "frames_solved": int(result.solved.sum()),
        "markers_matched": int(matched.sum()), "labels_stripped_and_shuffled": not labeled,
        "all_recorded": marker_metrics(pred, truth, recorded & solved, labels),
        "fitted_markers": marker_metrics(pred, truth, recorded & ~occluded & solved, labels),
        "solve": result.report,
    }
    if occluded.any():
        report["hidden_by_corruption"] = marker_metrics(pred, truth, recorded & occluded & solved, labels)
    report["frame_errors"] = frame_error_shares(pred, truth, recorded & solved)
    report["fps"] = float(take.fps)
    report["per_frame_rmse_mm"] = [None if not np.isfinite(v) else round(float(v), 2)
                                   for v in per_frame_rmse(pred, truth, recorded & solved)]
    if not labeled:
        report["network"] = network_report(model, solve_input.points, truth, layout.num_markers, take.fps)
    if not labeled and result.point_labels is not None:
        report["labeling"] = labeling_metrics(result.point_labels, point_truth)
        if result.frame_track is not None:
            states, counts = np.unique(result.frame_track, return_counts=True)
            report["labeling"]["frames_by_track"] = {str(s_): int(c) for s_, c in zip(states, counts)}
    report["stage_timings_s"] = {k: float(v) for k, v in result.report.get("timings_s", {}).items()}
    report["stage_frames_per_s"] = {k[:-2]: float(take.num_frames / v) for k, v in report["stage_timings_s"].items()
                                    if k.endswith("_s") and v > 0 and k in _STAGE_KEYS}
    return report


# Every real take opens with the actor's calibration pose (CMU 01_01: a T-pose over frames 0-53,
# 0.45 s at 120 Hz); the landmark model alone must already get it right there.
OPENING_SECONDS = 0.45


def network_report(model, clouds: np.ndarray, truth: np.ndarray, num_markers: int, fps: float) -> dict:
    """The landmark model alone, frame by frame (before any tracking or fitting): its markers
    against the recorded labels. ``opening``: the calibration pose the take opens with."""
    est = model.predict(clouds)
    pred = est.positions[:, :num_markers]
    recorded = np.isfinite(truth).all(-1)
    per_frame = per_frame_rmse(pred, truth, recorded)
    opening = max(1, int(round(OPENING_SECONDS * fps)))
    head = per_frame[:opening]
    head = head[np.isfinite(head)]
    return {"markers": marker_metrics(pred, truth, recorded, [str(i) for i in range(num_markers)]) | {"per_marker": None},
            "opening_frames": int(opening),
            "opening_max_frame_rmse_mm": float(head.max()) if head.size else None,
            "opening_median_frame_rmse_mm": float(np.median(head)) if head.size else None,
            "frames_over_50mm_pct": float(100 * np.mean(per_frame[np.isfinite(per_frame)] > 50.0))
            if np.isfinite(per_frame).any() else None}


# The stages of a solve whose frames/s the report gives (timings_s keys).
_STAGE_KEYS = ("track_network_s", "track_seed_s", "track_track_s", "track_repair_s", "calibrate_s", "relabel_s",
               "landmarks_s", "final_fit_s")


def format_summary(report: dict) -> str:
    a = report["all_recorded"]
    lines = [f"{report['take']}: {report['frames_solved']}/{report['frames']} frames solved "
             f"({report['mode']}, corrupt {report['corrupt']}, layout {report['layout']})"]
    if a.get("samples"):
        lines.append(f"labeled-marker error over {a['samples']} recorded samples: RMSE {a['rmse_mm']:.1f} mm, "
                     f"median {a['median_mm']:.1f} mm, PCK10 {a['pck10mm']:.1f}%, PCK30 {a['pck30mm']:.1f}%, "
                     f"PCK70 {a['pck70mm']:.1f}%")
    lab = report.get("labeling")
    if lab and lab.get("points"):
        lines.append(f"labeling over {lab['points']} points ({lab['ghosts']} ghosts): accuracy {lab['accuracy']:.2%}, "
                     f"F1 {lab['f1']:.2%} (precision {lab['precision']:.2%}, recall {lab['recall']:.2%})")
    net = report.get("network")
    if net and net["markers"].get("samples") and net.get("opening_max_frame_rmse_mm") is not None:
        lines.append(f"landmark model alone (before tracking): marker RMSE {net['markers']['rmse_mm']:.1f} mm, median "
                     f"{net['markers']['median_mm']:.1f} mm; opening {net['opening_frames']} frames: worst frame "
                     f"{net['opening_max_frame_rmse_mm']:.1f} mm")
    fe = report.get("frame_errors")
    if fe and fe.get("frames"):
        lines.append(f"frames worse than 50 mm RMSE: {fe['frames_over_50mm_pct']:.1f}%")
    h = report.get("hidden_by_corruption")
    if h and h.get("samples"):
        lines.append(f"markers hidden by the corruption ({h['samples']}): RMSE {h['rmse_mm']:.1f} mm, "
                     f"PCK30 {h['pck30mm']:.1f}%")
    return "\n".join(lines)


def add_evaluate_real_parser(subcommands):
    """Register ``evaluate-real`` on the CLI's subparsers (``args.run(args)`` runs it)."""
    from .pipeline import add_stage_arguments

    p = subcommands.add_parser("evaluate-real", help="solve a labeled recording blind and score it against its labels")
    p.add_argument("take", help="labeled recording (.c3d/.trc/.csv/.npz)")
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.add_argument("--corrupt", default=None, choices=tuple(CORRUPTIONS), help="corrupt the input first")
    p.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    p.add_argument("--labeled", action="store_true", help="evaluate the fitter alone on the take's labels")
    p.add_argument("--layout", default=None)
    p.add_argument("--body", default=None)
    p.add_argument("--frames", default=None, help="frame range start:stop")
    p.add_argument("--method", default="noise_aware", choices=("noise_aware", "plain", "barron"))
    p.add_argument("--seed", type=int, default=0)
    add_stage_arguments(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run_evaluate_real_command)
    return p


def run_evaluate_real_command(args) -> int:
    from .pipeline import SolveOptions, Progress, stage_options
    from .solve.cli import command_model

    model, failed = command_model(args)
    if failed:
        return 2
    progress = Progress(args.quiet)
    try:
        report = evaluate_real(args.take, model, args.labeled, args.corrupt, args.layout, args.body, args.frames,
                               args.seed, SolveOptions(method=args.method, **stage_options(args)), progress=progress)
    finally:
        progress.close()
    print(format_summary(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
