"""What a Dask worker runs: one take, read -> solve -> outputs, as one task.

Workers import ``core`` only, never bpy (``solve_take_task`` records ``'bpy' in sys.modules`` in its
row, and the tests check it). The landmark model and the body are loaded once per worker process and
kept; ONNX Runtime gets one thread, as the worker has one (a worker per core: threads would fight).

A take whose input is bad (a damaged file, a take with no solvable frame: ``ValueError``s, which the
readers and the solve raise naming the file, field or frame) comes back as a ``failed`` row: it
would fail the same way again. Anything else (a killed worker, a full disk) raises, and the batch
retries it.
"""

from __future__ import annotations

import os
import resource
import socket
import sys
import threading
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from .manifest import STATUS_DONE, STATUS_FAILED, atomic_path, write_json_atomic
from .plot import residual_plot

WORKER_ORT_THREADS = 1  # one thread per worker process (see the module text)
PROGRESS_TOPIC = "noisetail-batch"  # the Dask event topic the client subscribes to for progress lines
PROGRESS_STEP = 0.25  # a progress event each quarter of a take's frames
ERROR_INPUT = "input"  # a failure of the take's own bytes: the same bytes fail again, a rerun does not retry them
# The residual plot's review line; the report flags takes whose p95 is above it (report.py). A good
# solve's median is ~4-8 mm; a p95 above 50 mm means one marker sample in twenty is off by more than
# 5 cm: swapped labels, ghosts taken for markers, or a lost limb.
REVIEW_P95_MM = 50.0

_cache: dict = {}
_cache_lock = threading.Lock()


def _cached(key, make):
    with _cache_lock:
        if key not in _cache:
            _cache[key] = make()
        return _cache[key]


def _model(path: str | None):
    if path is None:
        return None
    from ..infer import LandmarkModel

    return _cached(("model", path), lambda: LandmarkModel(path, threads=WORKER_ORT_THREADS))


def _body(name: str | None):
    from ..body import load_body

    return _cached(("body", name), lambda: load_body(name))


def _publish(event: dict) -> None:
    """Send a progress event to the client (when running on a Dask worker)."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):  # not on a worker: a plain call (tests of the task itself)
        return
    worker.log_event(PROGRESS_TOPIC, {"pid": os.getpid(), "host": socket.gethostname(), **event})


def output_paths(take_id: str) -> dict[str, str]:
    """A take's outputs, relative to OUT."""
    base = f"takes/{take_id}"
    return {"solve": f"{base}.npz", "preview": f"{base}_preview.png", "residuals_plot": f"{base}_residuals.png",
            "report": f"{base}_report.json", "layout": f"{base}_layout.json"}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def _summary(result) -> dict:
    report = result.report
    confidence = result.label_confidence
    finite = confidence[np.isfinite(confidence)] if confidence is not None else np.empty(0)
    tracking = report.get("tracking") or {}
    return {
        "mode": report.get("mode"), "frames_total": report.get("frames_total"),
        "frames_solved": report.get("frames_solved"), "frames_skipped": report.get("frames_skipped"),
        "residual_median_mm": report.get("residual_median_mm"), "residual_p95_mm": report.get("residual_p95_mm"),
        "label_confidence_median": float(np.median(finite)) if finite.size else None,
        "frames_held_by_tracking": tracking.get("frames_holding"),
        "assigned_markers_median": tracking.get("assigned_markers_median"),
        "layout_markers": tracking.get("layout_markers"), "solve_wall_s": report.get("wall_s"),
        # why the solve did not calibrate the subject, in its words (None when it did or was not asked to)
        "calibration_skipped": (report.get("calibration") or {}).get("skipped"),
    }


def solve_take_task(spec: dict) -> dict:
    """Solve one take as ``spec`` says (built by ``runner.take_spec``) and write its outputs under
    ``spec['out']``, each atomically. Returns the manifest row's worker part."""
    from ..io import read_take
    from ..layouts import Layout
    from ..pipeline import SolveOptions, solve_take, write_preview

    started, cpu_started = time.perf_counter(), time.process_time()
    out = Path(spec["out"])
    take_id = spec["take"]
    row = {"take": take_id, "worker": {"host": socket.gethostname(), "pid": os.getpid(),
                                       "bpy_loaded": "bpy" in sys.modules}}
    _publish({"take": take_id, "event": "started", "attempt": spec.get("attempt", 1)})
    timings = {}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            take = read_take(spec["path"])
        row["read_warnings"] = [str(w.message) for w in caught][:10]
        timings["read_s"] = time.perf_counter() - started
        body = _body(spec.get("body"))
        model = _model(spec.get("model"))
        calibration = spec.get("calibration")
        options = dict(spec.get("solve_options") or {})
        if calibration is not None:  # the subject's placement and shape, kept as they are
            layout = Layout.from_dict(calibration["layout"], f"calibration of subject {spec['subject']}")
            options.update(betas=list(calibration["betas"]), calibrate=False)
        else:
            layout = spec.get("layout")
            options["calibrate"] = bool(spec.get("calibrate"))
        state = {"next": PROGRESS_STEP}

        def progress(done: int, total: int) -> None:
            if total and done / total >= state["next"]:
                state["next"] = (int(done / total / PROGRESS_STEP) + 1) * PROGRESS_STEP
                _publish({"take": take_id, "event": "progress", "done": int(done), "total": int(total)})

        t0 = time.perf_counter()
        result = solve_take(take, model, body, layout, spec.get("frames"), SolveOptions.from_any(options),
                            progress=progress)
        timings["solve_s"] = time.perf_counter() - t0
    except ValueError as exc:  # bad input: named by the reader or the solve; would fail again
        row.update(status=STATUS_FAILED, error=f"{type(exc).__name__}: {exc}", error_type=type(exc).__name__,
                   error_kind=ERROR_INPUT, traceback=traceback.format_exc(limit=4))
        row["timings"] = {**timings, "wall_s": time.perf_counter() - started,
                          "cpu_s": time.process_time() - cpu_started}
        row["worker"]["peak_rss_mb"] = _peak_rss_mb()
        return row

    t0 = time.perf_counter()
    paths = output_paths(take_id)
    outputs = {}
    with atomic_path(out / paths["solve"]) as temporary:
        result.save(temporary)
    outputs["solve"] = paths["solve"]
    if spec.get("preview", True) and result.solved.any():
        with atomic_path(out / paths["preview"]) as temporary:
            write_preview(result, temporary, body=body)
        outputs["preview"] = paths["preview"]
    with atomic_path(out / paths["residuals_plot"]) as temporary:
        plot_top_mm = residual_plot(result.frame_residuals * 1e3, temporary, REVIEW_P95_MM)
    outputs["residuals_plot"] = paths["residuals_plot"]
    write_json_atomic(out / paths["report"], result.report)
    outputs["report"] = paths["report"]
    calibrated = None
    if result.calibrated_layout is not None:
        calibrated = {"layout": result.calibrated_layout.to_dict(), "betas": [float(b) for b in result.betas],
                      "summary": {k: v for k, v in (result.report.get("calibration") or {}).items() if k != "betas"}}
        write_json_atomic(out / paths["layout"], calibrated["layout"])
        outputs["layout"] = paths["layout"]
    timings["write_s"] = time.perf_counter() - t0
    timings["wall_s"] = time.perf_counter() - started
    timings["cpu_s"] = time.process_time() - cpu_started
    row["worker"].update(peak_rss_mb=_peak_rss_mb(), bpy_loaded="bpy" in sys.modules)  # after the solve's imports
    row.update(status=STATUS_DONE, outputs=outputs, summary=_summary(result), timings=timings,
               plot_top_mm=plot_top_mm, calibrated=calibrated)
    return row
