"""The report stage: what a solve did, as a dict (saved in the result and the JSON), as text,
and as a preview image."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..layouts import Layout
from .inputs import resolve_body
from .result import SOLVED_STATUSES, SolveError, SolveOptions, SolveResult


def tracking_report(tracked, layout: Layout) -> dict:
    states, counts = np.unique(tracked.state, return_counts=True)
    used = np.isfinite(tracked.residual)
    return {"frames_by_track": {str(s): int(c) for s, c in zip(states, counts)},
            "frames_holding": int(tracked.holds.sum()), "typical_assigned_markers": int(tracked.typical_count),
            "layout_markers": int(layout.num_markers), "network_frames": int(tracked.network_frames),
            "assigned_markers_median": float(np.median(tracked.count[used])) if used.any() else None,
            "discovered": list(tracked.discovered)}


def model_name(model) -> str | None:
    path = getattr(model, "path", None)
    return Path(path).name if path is not None else (None if model is None else type(model).__name__)



def build_report(result: SolveResult, fit, mode: str, opts: SolveOptions, timings: dict, wall: float,
                 interrupted: bool = False, cancelled: bool = False, model_name: str | None = None) -> dict:
    status = result.status
    reasons, counts = np.unique(status, return_counts=True)
    solved = result.solved
    used = np.isfinite(result.sigma) & np.isfinite(result.residuals) & solved[:, None]
    values = result.residuals[used]
    frames_s = timings.get("frames_s", 0.0)
    solved_count = int(solved.sum())
    report = {
        "mode": mode, "method": opts.method, "use": opts.use, "layout": result.layout_name, "body": result.body_name,
        "source": result.source_path, "frames_total": int(len(status)), "frames_solved": solved_count,
        "frames_skipped": {str(r): int(c) for r, c in zip(reasons, counts) if r not in SOLVED_STATUSES},
        "frames_by_status": {str(r): int(c) for r, c in zip(reasons, counts)},
        "residual_median_mm": float(np.median(values) * 1e3) if values.size else None,
        "residual_p95_mm": float(np.percentile(values, 95) * 1e3) if values.size else None,
        "sigma_median_mm": float(np.nanmedian(result.sigma[used]) * 1e3) if values.size else None,
        "betas": [float(b) for b in result.betas], "shape_frames": int(len(fit.shape_frames)),
        "cold_frames": int(fit.cold.sum()), "wall_s": wall, "timings_s": {k: float(v) for k, v in timings.items()},
        "fit_ms_per_frame": (frames_s / solved_count * 1e3) if solved_count else None,
        "fit_cpu_ms_per_frame": (timings.get("frames_cpu_s", 0.0) / solved_count * 1e3) if solved_count else None,
        "fps": (solved_count / wall) if wall > 0 else None, "interrupted": bool(interrupted),
        "cancelled": bool(cancelled), "partial": bool(interrupted or cancelled),
        "model": model_name,
        "landmarks_ms_per_frame": (timings.get("landmarks_s", 0.0) / len(status) * 1e3) if len(status) else None,
    }
    return report


def format_report(report: dict) -> str:
    lines = [f"solved {report['frames_solved']}/{report['frames_total']} frames "
             f"({report['mode']}, {report['method']}, layout {report['layout']}, body {report['body']})"]
    if report["frames_skipped"]:
        lines.append("skipped: " + ", ".join(f"{k} {v}" for k, v in report["frames_skipped"].items()))
    if report["residual_median_mm"] is not None:
        lines.append(f"landmark residual: median {report['residual_median_mm']:.1f} mm, "
                     f"p95 {report['residual_p95_mm']:.1f} mm; sigma median {report['sigma_median_mm']:.1f} mm")
    if report.get("model"):
        lines.append(f"landmarks: {report['model']}, {report['landmarks_ms_per_frame']:.2f} ms/frame (batched)")
    tracking = report.get("tracking")
    if tracking:
        by = ", ".join(f"{k} {v}" for k, v in tracking["frames_by_track"].items())
        lines.append(f"labeling: {tracking['frames_holding']}/{report['frames_total']} frames held by tracking "
                     f"({by}); median {tracking['assigned_markers_median']:.0f} of {tracking['layout_markers']} "
                     f"markers assigned; network run on {tracking['network_frames']} frames")
    line = calibration_line(report)
    if line:
        lines.append(line)
    ms = report.get("fit_ms_per_frame")
    lines.append(f"time {report['wall_s']:.1f} s ({report['fps']:.1f} frames/s overall"
                 + (f"; fit {ms:.2f} ms/frame wall, {report['fit_cpu_ms_per_frame']:.2f} ms/frame CPU)" if ms else ")"))
    if report["partial"]:
        lines.append("PARTIAL: the solve was " + ("interrupted" if report["interrupted"] else "cancelled")
                     + "; unsolved frames are marked 'cancelled'")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- preview
def write_preview(result: SolveResult, path: str | Path, body=None, count: int = 4, panel_size: int = 320) -> list[int]:
    """PNG of ``count`` solved frames spread over the take: the solved mesh, the landmarks it was
    fitted to (red) and the solved body's landmarks (blue). Returns the frame indices drawn."""
    from ..preview import MARKER_COLOUR, Panel, render_panels, write_png

    body = resolve_body(body if body is not None else (result.body_path or None))
    solved = np.flatnonzero(result.solved)
    if len(solved) == 0:
        raise SolveError("no solved frame to preview")
    picks = solved[np.linspace(0, len(solved) - 1, min(count, len(solved))).round().astype(int)]
    panels = []
    for f in picks:
        out = body.forward(result.betas, result.poses[f][None], result.trans[f][None], vertex_ids="all")
        observed = result.landmarks[f]
        observed = observed[np.isfinite(observed).all(-1)]
        fitted = result.fitted_landmarks[f]
        bones = (out.joints[0, body.parents[1:]], out.joints[0, 1:])
        panels.append(Panel(out.vertices[0], body.faces, [bones], [(fitted, (40, 90, 220)), (observed, MARKER_COLOUR)],
                            view="front", title=f"frame {int(result.frames[f])}"))
    write_png(path, render_panels(panels, panel_size=panel_size))
    return [int(f) for f in picks]




def calibration_line(report: dict) -> str | None:
    """One line on the subject calibration: what it learned from, or why it was skipped (never
    silent: a solve that did not calibrate says so, and why)."""
    calibration = report.get("calibration")
    if not calibration:
        return None
    if "skipped" in calibration:
        return f"subject calibration SKIPPED: {calibration['skipped']}"
    extra = ""
    if calibration.get("discovered"):
        extra += f"; found {', '.join(calibration['discovered'])} away from the layout's sites"
    if calibration.get("relabeled"):
        extra += "; swapped back " + ", ".join("/".join(c) for c in calibration["relabeled"])
    if calibration.get("names_swapped"):
        extra += "; names swapped to keep each side's markers on it and the midline's on the midline: " + ", ".join(
            "/".join(c) for c in calibration["names_swapped"])
    ranges = calibration.get("frame_ranges_used") or []
    spans = ", ".join(f"{a}-{b - 1}" for a, b in ranges[:6]) + (", ..." if len(ranges) > 6 else "")
    return (f"subject calibration: marker RMSE {calibration['rmse_before_mm']:.1f} -> "
            f"{calibration['rmse_after_mm']:.1f} mm on {calibration['frames']} labeled frames"
            + (f" (frames {spans}, of {calibration['confident_frames']} confident)" if spans else "") + extra)
