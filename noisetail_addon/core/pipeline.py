"""The offline solve: recording -> landmarks -> noise-aware body fit -> SMPL-format motion.

    result = solve_take(take, model)            # a LandmarkModel: raw, unlabeled clouds
    result = solve_take(take)                   # no model: the take's own labeled markers
    result.save("out.npz")                      # AMASS-style arrays + landmarks, sigma, status

``solve_take`` reads the take's points, gets landmarks (a ``core.infer.LandmarkModel`` run in
batches, or — for labeled takes, "--labeled" — the take's markers matched to the layout by label,
joints unobserved), fits one shape for the take and a pose and translation per frame
(``core.fit.take_fit``), and returns a ``SolveResult``. ``progress(done, total)`` is called as
frames are solved; setting ``cancel`` (a ``threading.Event``) stops between batches and returns
what is solved (status ``cancelled`` for the rest), as does Ctrl-C with ``interruptible=True``.

Command line (hook: ``add_solve_parser(subcommands)``)::

    python -m noisetail_addon solve INPUT [-o OUT.npz] [--blend OUT.blend] [--model M.onnx]
        [--body B] [--layout L] [--frames a:b] [--json report.json] [--labeled] [--bvh OUT.bvh]
        [--preview OUT.png] [--method noise_aware|plain|barron] [--use both|markers|joints] [--quiet]
"""


from __future__ import annotations

import time

import numpy as np

from .io.take import MarkerTake
from .solve.calibration import (
    RELABEL_GAIN_FRACTION, RELABEL_GATE_M, RELABEL_MIN_GAIN_M, relabel_swapped_placements,
)
from .solve.cli import Progress, add_solve_parser, add_stage_arguments, run_solve_command, stage_options
from .solve.final_fit import (
    assemble_result, attach_labeling, attach_recorded_labeling, fit_stage, tracked_targets,
)
from .solve.inputs import (
    DEFAULT_LAYOUTS, default_layout_name, frame_slice, labeled_targets, make_fitter, model_landmarks,
    open_landmark_model, parse_frames, resolve_body, resolve_layout,
)
from .solve.report import build_report, format_report, model_name, tracking_report, write_preview
from .solve.result import (
    INFERENCE_BATCH, LABELING_ARRAYS, RESULT_FORMAT, SOLVED_STATUSES, SolveError, SolveOptions, SolveResult,
)
from .solve.tracking import live_tracker, track_stage

__all__ = [  # the solve's public names, importable from here as before the stages had modules of their own
    "DEFAULT_LAYOUTS", "INFERENCE_BATCH", "LABELING_ARRAYS", "RELABEL_GAIN_FRACTION", "RELABEL_GATE_M",
    "RELABEL_MIN_GAIN_M", "RESULT_FORMAT", "SOLVED_STATUSES", "Progress", "SolveError", "SolveOptions", "SolveResult",
    "add_solve_parser", "add_stage_arguments", "assemble_result", "attach_labeling", "attach_recorded_labeling",
    "build_report", "default_layout_name", "fit_stage", "format_report", "frame_slice", "labeled_targets",
    "live_tracker", "make_fitter", "model_landmarks", "model_name", "open_landmark_model", "parse_frames",
    "relabel_swapped_placements", "resolve_body", "resolve_layout", "run_solve_command", "solve_take",
    "stage_options", "track_stage", "tracked_targets", "tracking_report", "write_preview",
]


def solve_take(take: MarkerTake, model=None, body=None, layout=None, frames=None, options=None,
               progress=None, cancel=None) -> SolveResult:
    """Solve ``take`` (see the module text). ``model``: a ``LandmarkModel`` or None (labeled
    mode); ``body``: a ``BodyModel``, a body file / shipped name, or None (anny24); ``layout``: a
    ``Layout`` or name (default: the model's, else cmu41); ``frames``: a slice, (a, b) or 'a:b'.

    The stages, each in its own module under ``core/solve/``: inputs -> (raw clouds) the tracking
    stage (seeds, tracking and subject calibration: ``solve.tracking``, ``solve.calibration``,
    ``core.track``) or the network's landmarks frame by frame, or (labeled takes) the recording's
    labels -> the fit (``solve.final_fit``) -> the report (``solve.report``)."""
    started = time.perf_counter()
    opts = SolveOptions.from_any(options)
    body = resolve_body(body)
    layout = resolve_layout(layout, body, model)
    sl = frame_slice(frames, take.num_frames)
    if sl != slice(0, take.num_frames):
        take = take.subset(sl)
    if take.num_frames == 0:
        raise SolveError("no frames to solve (empty take or frame range)")
    timings = {}
    t0 = time.perf_counter()
    sigma_seed = confidences = None
    tracked = calibration = calibration_note = None
    fitter = make_fitter(body, layout, opts)
    if model is None:
        if take.labels is None:
            raise SolveError(f"{take.source_path or 'take'}: no landmark model given and the take is unlabeled; "
                             "a landmark model is needed for raw clouds (pass one, e.g. the shipped default_model_path())")
        mode = "labeled"
        targets = labeled_targets(take, layout)
    elif opts.track:
        tracked, layout, fitter, calibration, calibration_note = track_stage(take, model, body, layout, fitter, opts,
                                                                             timings, progress, cancel)
        targets, sigma_seed = tracked_targets(take, tracked, layout, model, opts, timings)
        mode = "tracked" if calibration is None else "tracked+calibrated"
    else:
        mode = "model"
        targets, sigma_seed, confidences = model_landmarks(model, np.asarray(take.points, dtype=np.float64),
                                                           np.asarray(take.valid, dtype=bool), opts.inference_batch,
                                                           layout, progress=progress, cancel=cancel)
    # The network's own time (the tracking stage runs it on seeds and re-acquired frames only).
    timings["landmarks_s"] = timings.get("track_network_s", time.perf_counter() - t0)

    betas = None
    if calibration is not None:
        betas = calibration.betas
    elif tracked is not None and opts.betas is None:
        betas = tracked.betas
    fit = fit_stage(take, fitter, targets, opts, betas, sigma_seed, confidences, timings,
                    progress=progress if tracked is None else None, cancel=cancel)
    result = assemble_result(take, body, layout, fitter, fit, targets, confidences, cancel)
    if tracked is not None:
        attach_labeling(result, np.asarray(take.points, dtype=np.float64), tracked.point_of_marker,
                        tracked.confidence, tracked.state, layout)
    elif model is None:
        attach_recorded_labeling(result, take, layout)
    result.report = build_report(result, fit, mode, opts, timings, time.perf_counter() - started,
                                 interrupted=fit.interrupted, cancelled=cancel is not None and cancel.is_set(),
                                 model_name=model_name(model))
    if tracked is not None:
        result.report["tracking"] = tracking_report(tracked, layout)
    if calibration_note is not None:
        result.report["calibration"] = calibration_note
    result.calibrated_layout = layout if calibration is not None else None
    return result
