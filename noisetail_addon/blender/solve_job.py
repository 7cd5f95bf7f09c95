"""Running a solve off Blender's main thread (no bpy here).

``SolveRequest`` holds plain data only (a ``MarkerTake`` copied out of the scene, file paths,
options), so the worker thread never touches bpy. ``SolveJob`` runs the pipeline in a daemon
thread, publishes progress under a lock and honours cancellation through a ``threading.Event``
that the pipeline polls; the modal operator polls the job from the main thread. Batch mode runs
the very same ``SolveJob.run()`` synchronously (``bpy.app.timers`` do not run in the bpy module).
"""

from __future__ import annotations

import importlib
import inspect
import threading
import time
import traceback
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Callable

import numpy as np


class PipelineUnavailable(RuntimeError):
    """``core.pipeline`` is not importable (not shipped yet, or broken)."""


def shipped_layouts() -> list[str]:
    """Names of the shipped marker layouts (JSON files with markers; site-rule files excluded),
    CMU-41 layouts first."""
    import json

    from ..core.layouts import ASSET_LAYOUTS

    names = []
    for path in sorted(ASSET_LAYOUTS.glob("*.json")):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and "markers" in data:
            names.append(path.stem)
    return sorted(names, key=lambda n: (not n.startswith("cmu41"), n))


def default_layout() -> str:
    layouts = shipped_layouts()
    return layouts[0] if layouts else "cmu41"


@dataclass
class SolveRequest:
    take: Any                                # core.io.MarkerTake
    body_path: str | None = None             # None / "" -> the free default body
    layout: str | None = None                # shipped name or JSON path; None: the model's, else CMU-41
    model_path: str | None = None            # None / "" -> the shipped model
    frames: slice | None = None              # take frames to solve (None: all)
    options: dict = field(default_factory=dict)  # core.pipeline.SolveOptions fields by name (others ignored)
    landmarks: str = "AUTO"                  # AUTO: the model, else the take's labels | MODEL | LABELS


def load_pipeline():
    try:
        # relative: installed, the package is bl_ext.<repo>.noisetail.noisetail_addon
        return importlib.import_module("..core.pipeline", __package__)
    except ImportError as exc:
        raise PipelineUnavailable(f"the solve pipeline is not available ({exc})") from exc


def _build_options(pipeline, options: dict):
    """The pipeline's options object from a dict, keeping only the fields it knows."""
    cls = None
    for name in ("SolveOptions", "PipelineOptions", "Options"):
        cls = getattr(pipeline, name, None)
        if cls is not None:
            break
    if cls is None:
        return dict(options)
    if is_dataclass(cls):
        known = {f.name for f in fields(cls)}
    else:
        known = set(inspect.signature(cls).parameters)
    return cls(**{k: v for k, v in options.items() if k in known})


def _load_model(pipeline, model_path: str | None):
    """The landmark model: the pipeline's own loader if it has one, else ``core.infer``'s
    ``LandmarkModel`` (the shipped model when ``model_path`` is empty). Idle ONNX Runtime
    threads do not spin, so Blender's UI keeps its cores while a solve runs."""
    for name in ("load_model", "load_landmark_model"):
        loader = getattr(pipeline, name, None)
        if callable(loader):
            return loader(model_path or None)
    try:
        from ..core.infer import LandmarkModel
    except ImportError as exc:
        raise PipelineUnavailable(f"landmark inference is not available ({exc})") from exc
    return LandmarkModel(model_path or None, spinning=False)


def pipeline_solve(request: SolveRequest, progress: Callable[[int, int], None], cancel: threading.Event):
    """Load body and landmark model, then ``core.pipeline.solve_take``. Runs on the worker.

    Landmarks: ``MODEL`` needs a landmark model (``model_path`` or the shipped one); ``LABELS``
    solves a labeled take from its own markers (no network); ``AUTO`` uses the model when there
    is one and falls back to the labels of a labeled take."""
    from ..core.body import load_body

    pipeline = load_pipeline()
    body = load_body(request.body_path or None)
    model = None
    if request.landmarks != "LABELS":
        try:
            model = _load_model(pipeline, request.model_path)
        except (FileNotFoundError, OSError) as exc:
            if request.landmarks == "MODEL" or request.model_path or request.take.labels is None:
                raise PipelineUnavailable(f"no landmark model ({exc}); a labeled take can be solved "
                                          "from its own markers") from exc
    options = _build_options(pipeline, request.options)
    result = pipeline.solve_take(request.take, model, body, request.layout or None, request.frames, options,
                                 progress=progress, cancel=cancel)
    return result, body


class SolveJob:
    """One solve on a worker thread. Thread-safe reads of ``progress``; ``result``/``error`` once
    ``done``. ``solve`` (tests, ``--synthetic-motion``) replaces ``pipeline_solve`` with the same
    signature: ``solve(request, progress, cancel) -> result or (result, body)``."""

    def __init__(self, request: SolveRequest, solve: Callable | None = None,
                 listener: Callable[[int, int], None] | None = None):
        self.request = request
        self._solve = solve or pipeline_solve
        self._listener = listener  # also told of progress, on the solving thread
        self._lock = threading.Lock()
        self._done_count = 0
        self._total = 0
        self.cancel_event = threading.Event()
        self.thread: threading.Thread | None = None
        self.result = None
        self.body = None
        self.error: BaseException | None = None
        self.error_traceback = ""
        self.started = 0.0
        self.finished = 0.0
        self._finished_event = threading.Event()

    # --------------------------------------------------------------- state
    def _on_progress(self, done: int, total: int) -> None:
        with self._lock:
            self._done_count, self._total = int(done), int(total)
        if self._listener is not None:
            self._listener(done, total)

    @property
    def progress(self) -> tuple[int, int]:
        with self._lock:
            return self._done_count, self._total

    @property
    def fraction(self) -> float:
        done, total = self.progress
        return done / total if total else 0.0

    @property
    def done(self) -> bool:
        return self._finished_event.is_set()

    @property
    def cancelled(self) -> bool:
        return self.cancel_event.is_set()

    @property
    def elapsed(self) -> float:
        end = self.finished if self.done else time.perf_counter()
        return end - self.started if self.started else 0.0

    # --------------------------------------------------------------- control
    def run(self) -> None:
        """Solve here and now (the worker's body; batch mode calls it directly)."""
        self.started = self.started or time.perf_counter()
        try:
            out = self._solve(self.request, self._on_progress, self.cancel_event)
            self.result, self.body = out if isinstance(out, tuple) else (out, None)
        except BaseException as exc:  # noqa: BLE001 - everything is reported, nothing escapes
            self.error = exc
            self.error_traceback = traceback.format_exc()
        finally:
            self.finished = time.perf_counter()
            self._finished_event.set()

    def start(self) -> "SolveJob":
        self.started = time.perf_counter()
        self.thread = threading.Thread(target=self.run, name="noisetail-solve", daemon=True)
        self.thread.start()
        return self

    def cancel(self) -> None:
        self.cancel_event.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._finished_event.wait(timeout)


def summarize(motion, take=None, elapsed: float | None = None, cancelled: bool = False) -> dict:
    """Frames, skipped, residuals (mm) and time of a solve, for the panel and batch reports."""
    solved = motion.solved
    residuals = motion.residuals[solved] if motion.residuals is not None else np.array([])
    residuals = residuals[np.isfinite(residuals)]
    summary = {
        "frames_requested": int(motion.num_frames),
        "frames_solved": int(solved.sum()),
        "frames_skipped": int((~solved).sum()),
        "cancelled": bool(cancelled),
    }
    if take is not None:
        summary["take_frames"] = int(take.num_frames)
        summary["take_frames_invalid"] = int((~take.valid).sum())
    if residuals.size:
        summary["residual_mm_mean"] = round(float(residuals.mean()) * 1000, 3)
        summary["residual_mm_median"] = round(float(np.median(residuals)) * 1000, 3)
        summary["residual_mm_p95"] = round(float(np.percentile(residuals, 95)) * 1000, 3)
    if elapsed is not None:
        summary["seconds"] = round(float(elapsed), 3)
        if elapsed > 0:
            summary["frames_per_second"] = round(summary["frames_solved"] / elapsed, 2)
    for key, value in (motion.report or {}).items():
        if isinstance(value, (int, float, str, bool)) and key not in summary:
            summary[key] = value
    from ..core.solve.report import calibration_line

    line = calibration_line(motion.report or {})
    if line:
        summary["calibration"] = line
    return summary


def summary_line(summary: dict) -> str:
    parts = [f"{summary['frames_solved']}/{summary['frames_requested']} frames"]
    if summary.get("frames_skipped"):
        parts.append(f"{summary['frames_skipped']} skipped")
    if "residual_mm_mean" in summary:
        parts.append(f"residual {summary['residual_mm_mean']:.1f} mm mean, {summary['residual_mm_p95']:.1f} mm p95")
    if "seconds" in summary:
        parts.append(f"{summary['seconds']:.1f} s")
    if summary.get("cancelled"):
        parts.append("cancelled")
    return ", ".join(parts)
