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

import json
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from .body import BodyModel, load_body
from .fit.noise_aware import BodyFitter, FitOptions
from .fit.prior import load_pose_prior
from .fit.take_fit import STATUS_CANCELLED, TakeFitOptions, fit_take
from .io.take import MarkerTake
from .layouts import Layout, LayoutLandmarks, load_layout
from .layouts.layout import ASSET_LAYOUTS
from .rotations import matrix_to_axis_angle

RESULT_FORMAT = "noisetail-solve-1"
DEFAULT_LAYOUTS = ("cmu41", "cmu41_anatomical")  # the first shipped one is the default
INFERENCE_BATCH = 256
SOLVED_STATUSES = ("ok", "poor_fit")
# The tracking solve's arrays in a saved result, with their stored dtypes.
LABELING_ARRAYS = {"point_labels": np.int16, "marker_points": np.float32, "marker_filled": np.bool_,
                   "label_confidence": np.float32, "frame_track": str}


class SolveError(ValueError):
    pass


@dataclass
class SolveOptions:
    """Options of a solve (flat, by name, so that the Blender add-on can pass a dict)."""

    method: str = "noise_aware"  # noise_aware | plain | barron
    use: str = "both"  # landmarks in the data term: both | markers | joints
    solver: str = "lm"  # lm | lbfgs (slow, the paper's quasi-Newton)
    sigma_init: float = 0.01
    sigma_min: float = 0.003
    sigma_floor_relative: float = 1.5
    prior_weight: float = 0.01
    shape_weight: float = 0.5
    smooth_weight: float = 0.0  # temporal smoothness (off by default)
    stage2_translation: bool = True
    prior: str | None = None  # pose prior file, "isotropic", or None for the shipped one
    shape_frames: int = 40
    lanes: int = 64
    window: int = 1  # frames sharing one sigma per landmark
    warm_stage1: int = 2
    warm_stage2: int = 3
    min_landmarks: int = 12
    betas: list | None = None  # a known shape (skips the shape stage)
    inference_batch: int = INFERENCE_BATCH
    interruptible: bool = False  # Ctrl-C returns the partial result instead of raising
    # The tracking solve (raw clouds with a model): label the points by tracking the body, then
    # fit the recorded points; off = the network's landmarks fitted frame by frame.
    track: bool = True
    # Subject calibration after the first labeling: the MoSh-style placement step on the
    # confidently labeled frames, then the solve again with that layout.
    calibrate: bool = True
    calibration_frames: int = 120  # at most this many labeled frames (spread over the take)
    calibration_rounds: int = 3
    # Label -> calibrate -> label again with the subject's placement, this many times: a first
    # labeling with another subject's placement is right for most markers; the calibration on
    # its confident frames moves the rest toward where this subject wears them.
    calibration_passes: int = 2
    calibration_window_s: float = 30.0  # the opening seconds the calibration learns from (0: the whole take)
    # Fit the network's joint landmarks too, beside the recorded markers (the network then runs on
    # every frame, ~6 ms a frame batched). Measured on CMU 01_01, 600 frames, tracked without
    # calibration (20-frame blocks' RMSE): clean 16.5 -> 17.5 mm mean (worse); at the paper's
    # corruption 24.8 -> 22.9 mm mean and the worst block 336 -> 81 mm (the joints hold a limb
    # whose markers are all hidden longer than the gap bridge). Off by default for its cost and
    # the clean case; on for heavily occluded takes.
    network_joints: bool = False
    # Gaps of a labeled marker up to this long are bridged from its own motion before the final fit
    # (core.track.gapfill); the bridged samples stay flagged as filled. 0: off.
    bridge_gaps_s: float = 0.25
    track_options: dict | None = None  # core.track.TrackOptions fields by name (tuning, experiments)

    def fit_options(self) -> FitOptions:
        return FitOptions(method=self.method, use=self.use, solver=self.solver, sigma_init=self.sigma_init,
                          sigma_min=self.sigma_min, sigma_floor_relative=self.sigma_floor_relative,
                          prior_weight=self.prior_weight, shape_weight=self.shape_weight,
                          smooth_weight=self.smooth_weight, stage2_translation=self.stage2_translation)

    def take_options(self) -> TakeFitOptions:
        return TakeFitOptions(fit=self.fit_options(), shape_frames=self.shape_frames, lanes=self.lanes,
                              window=self.window, warm_stage1=self.warm_stage1, warm_stage2=self.warm_stage2,
                              min_landmarks=self.min_landmarks,
                              betas=None if self.betas is None else np.asarray(self.betas, dtype=np.float64))

    @classmethod
    def from_any(cls, options) -> "SolveOptions":
        if options is None:
            return cls()
        if isinstance(options, cls):
            return options
        if isinstance(options, dict):
            known = {f.name for f in fields(cls)}
            return cls(**{k: v for k, v in options.items() if k in known})
        raise TypeError(f"options must be SolveOptions or a dict, got {type(options).__name__}")


@dataclass
class SolveResult:
    """A solved take. AMASS-style: ``poses`` (F, 24, 3) local axis-angle (SMPL joint order; frames
    that were not solved hold the nearest solved pose, see ``status``), ``trans`` (F, 3),
    ``betas`` (S,), ``mocap_framerate``; NoiseTail's frame: metres, Y up (AMASS is Z up)."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    mocap_framerate: float
    frames: np.ndarray  # (F,) the take's own frame numbers
    landmarks: np.ndarray  # (F, L, 3) the landmarks the body was fitted to (NaN: missing)
    fitted_landmarks: np.ndarray  # (F, L, 3) the solved body's landmarks
    landmark_labels: list[str]
    sigma: np.ndarray  # (F, L) fitted sigma per landmark (m)
    residuals: np.ndarray  # (F, L) |landmark - fitted| (m)
    status: np.ndarray  # (F,) str: ok, poor_fit, invalid_frame, too_few_landmarks, cancelled
    report: dict = field(default_factory=dict)
    body_name: str = ""
    body_path: str = ""
    layout_name: str = ""
    joint_names: list[str] = field(default_factory=list)
    source_path: str = ""
    confidences: np.ndarray | None = None  # (F, L) model confidence, when a model was used
    # The tracking solve's labeling (None for a solve that did not label the raw points):
    point_labels: np.ndarray | None = None  # (F, N) int: layout marker index of each input point, -1 unassigned
    marker_points: np.ndarray | None = None  # (F, M, 3) labeled trajectories: observed where assigned, else the body
    marker_filled: np.ndarray | None = None  # (F, M) bool: marker_points comes from the solved body (gap-filled)
    label_confidence: np.ndarray | None = None  # (F, M) in [0, 1]: the assignment's confidence, NaN unassigned
    frame_track: np.ndarray | None = None  # (F,) str: how the frame was labeled (see core.track.TRACK_STATES)
    calibrated_layout: Layout | None = None  # the subject's placement, when the solve calibrated one (not saved)

    @property
    def solved(self) -> np.ndarray:
        return np.isin(self.status, SOLVED_STATUSES)

    @property
    def frame_residuals(self) -> np.ndarray:
        """(F,) RMS landmark residual per frame over the landmarks that were fitted (m)."""
        used = np.isfinite(self.sigma) & np.isfinite(self.residuals)
        squared = np.where(used, self.residuals, 0.0) ** 2
        count = used.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, np.sqrt(squared.sum(1) / np.maximum(count, 1)), np.nan)

    def save(self, path: str | Path) -> None:
        arrays = {
            "format": np.array(RESULT_FORMAT), "poses": self.poses.astype(np.float32),
            "trans": self.trans.astype(np.float32), "betas": self.betas.astype(np.float32),
            "mocap_framerate": np.array(self.mocap_framerate), "gender": np.array("neutral"),
            "up_axis": np.array("y"), "units": np.array("m"),
            "frames": self.frames.astype(np.int64), "landmarks": self.landmarks.astype(np.float32),
            "fitted_landmarks": self.fitted_landmarks.astype(np.float32),
            "landmark_labels": np.array(self.landmark_labels), "sigma": self.sigma.astype(np.float32),
            "residuals": self.residuals.astype(np.float32), "status": np.array(self.status).astype(str),
            "report": np.array(json.dumps(self.report)), "body_name": np.array(self.body_name),
            "body_path": np.array(self.body_path), "layout_name": np.array(self.layout_name),
            "joint_names": np.array(self.joint_names), "source_path": np.array(self.source_path),
        }
        if self.confidences is not None:
            arrays["confidences"] = self.confidences.astype(np.float32)
        for name in LABELING_ARRAYS:
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value.astype(LABELING_ARRAYS[name])
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "SolveResult":
        with np.load(path, allow_pickle=False) as data:
            if str(data.get("format", "")) != RESULT_FORMAT:
                raise SolveError(f"{path}: not a NoiseTail solve result")
            text = lambda key: str(data[key]) if key in data.files else ""  # noqa: E731
            return cls(poses=data["poses"].astype(np.float64), trans=data["trans"].astype(np.float64),
                       betas=data["betas"].astype(np.float64), mocap_framerate=float(data["mocap_framerate"]),
                       frames=data["frames"], landmarks=data["landmarks"].astype(np.float64),
                       fitted_landmarks=data["fitted_landmarks"].astype(np.float64),
                       landmark_labels=[str(s) for s in data["landmark_labels"]],
                       sigma=data["sigma"].astype(np.float64), residuals=data["residuals"].astype(np.float64),
                       status=data["status"].astype(str), report=json.loads(text("report") or "{}"),
                       body_name=text("body_name"), body_path=text("body_path"), layout_name=text("layout_name"),
                       joint_names=[str(s) for s in data["joint_names"]], source_path=text("source_path"),
                       confidences=data["confidences"].astype(np.float64) if "confidences" in data.files else None,
                       **{name: (data[name].astype(np.float64) if kind == np.float32 else data[name].astype(kind))
                          for name, kind in LABELING_ARRAYS.items() if name in data.files})


# ---------------------------------------------------------------------------- inputs
def default_layout_name() -> str:
    for name in DEFAULT_LAYOUTS:
        if (ASSET_LAYOUTS / f"{name}.json").exists():
            return name
    raise SolveError(f"no default layout shipped ({', '.join(DEFAULT_LAYOUTS)}); pass a layout")


def _resolve_body(body) -> BodyModel:
    return body if isinstance(body, BodyModel) else load_body(body)


def _resolve_layout(layout, body: BodyModel, model) -> Layout:
    if isinstance(layout, Layout):
        return layout.check_against(body)
    if layout is None and model is not None:
        name = getattr(getattr(model, "metadata", None), "layout", None) or getattr(model, "layout", None)
        if isinstance(name, Layout):
            return name.check_against(body)
        if name:
            layout = name
    return load_layout(layout or default_layout_name(), body)


def _frame_slice(frames, num_frames: int) -> slice:
    if frames is None:
        return slice(0, num_frames)
    if isinstance(frames, slice):
        return frames
    if isinstance(frames, str):
        return parse_frames(frames)
    start, stop = frames
    return slice(start, stop)


def parse_frames(text: str) -> slice:
    """'a:b' (either may be empty; b exclusive), like Python slicing of the take's frames."""
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise SolveError(f"--frames takes 'start:stop' (e.g. 0:600), got '{text}'")
    values = [int(p) if p.strip() else None for p in parts]
    return slice(*values)


def labeled_targets(take: MarkerTake, layout: Layout) -> np.ndarray:
    """(F, L, 3): the take's markers in layout order by label (NaN where absent); joints NaN."""
    from .layouts.matching import match_markers

    markers = match_markers(layout, take)
    joints = np.full((take.num_frames, len(layout.joints), 3), np.nan)
    return np.concatenate([markers, joints], axis=1)


def model_landmarks(model, points: np.ndarray, valid: np.ndarray, batch: int, layout: Layout, progress=None,
                    cancel=None):
    """Run the landmark model on the valid frames in batches: (landmarks, sigma, confidence)."""
    num_frames = points.shape[0]
    labels = list(getattr(model, "labels", []) or [])
    if labels and labels != layout.landmark_labels:
        raise SolveError(f"the model's landmarks ({len(labels)}) do not match layout '{layout.name}' "
                         f"({layout.num_landmarks}); use the model's own layout")
    num_landmarks = layout.num_landmarks
    out = np.full((num_frames, num_landmarks, 3), np.nan)
    sigma = np.full((num_frames, num_landmarks), np.nan)
    confidence = np.full((num_frames, num_landmarks), np.nan)
    rows = np.flatnonzero(valid)
    for start in range(0, len(rows), batch):
        idx = rows[start:start + batch]
        est = model.predict(points[idx])
        positions = getattr(est, "positions", None)
        if positions is None:  # a (landmarks, confidences) pair
            positions, conf = est
            spread = None
        else:
            conf = getattr(est, "confidence", None)
            spread = getattr(est, "sigma_rms", None)
        out[idx] = positions
        if conf is not None:
            confidence[idx] = conf
        if spread is not None:
            sigma[idx] = spread
        if cancel is not None and cancel.is_set():
            break
    return out, (sigma if np.isfinite(sigma).any() else None), (confidence if np.isfinite(confidence).any() else None)


# ---------------------------------------------------------------------------- solve
def solve_take(take: MarkerTake, model=None, body=None, layout=None, frames=None, options=None,
               progress=None, cancel=None) -> SolveResult:
    """Solve ``take`` (see the module text). ``model``: a ``LandmarkModel`` or None (labeled
    mode); ``body``: a ``BodyModel``, a body file / shipped name, or None (anny24); ``layout``: a
    ``Layout`` or name (default: the model's, else cmu41); ``frames``: a slice, (a, b) or 'a:b'."""
    started = time.perf_counter()
    opts = SolveOptions.from_any(options)
    body = _resolve_body(body)
    layout = _resolve_layout(layout, body, model)
    sl = _frame_slice(frames, take.num_frames)
    if sl != slice(0, take.num_frames):
        take = take.subset(sl)
    if take.num_frames == 0:
        raise SolveError("no frames to solve (empty take or frame range)")
    points = np.asarray(take.points, dtype=np.float64)
    valid = np.asarray(take.valid, dtype=bool)
    mode = "model" if model is not None else "labeled"
    timings = {}
    t0 = time.perf_counter()
    seed = confidences = None
    tracked = calibration = None
    fitter = _make_fitter(body, layout, opts)
    if model is None:
        if take.labels is None:
            raise SolveError(f"{take.source_path or 'take'}: no landmark model given and the take is unlabeled; "
                             "a landmark model is needed for raw clouds (pass one, e.g. the shipped default_model_path())")
        targets = labeled_targets(take, layout)
    elif opts.track:
        mode = "tracked"
        tracked, layout, fitter, calibration = _tracking_stage(take, model, body, layout, fitter, opts, timings,
                                                               progress, cancel)
        from .track.gapfill import bridge_gaps
        labeled, _ = bridge_gaps(tracked.labeled_points(points), int(round(opts.bridge_gaps_s * take.fps)))
        targets = np.concatenate([labeled, np.full((take.num_frames, len(layout.joints), 3), np.nan)], axis=1)
        if opts.network_joints:
            t_net = time.perf_counter()
            network_targets, seed, _ = model_landmarks(model, points, valid, opts.inference_batch, layout)
            targets[:, layout.num_markers:] = network_targets[:, layout.num_markers:]
            if seed is not None:  # recorded markers start at the fit's own sigma; joints at the network's
                seed[:, :layout.num_markers] = opts.sigma_init
            timings["track_network_s"] = timings.get("track_network_s", 0.0) + time.perf_counter() - t_net
        if calibration is not None:
            mode = "tracked+calibrated"
    else:
        targets, seed, confidences = model_landmarks(model, points, valid, opts.inference_batch, layout,
                                                     progress=progress, cancel=cancel)
    # The network's own time (the tracking stage runs it on seeds and re-acquired frames only).
    timings["landmarks_s"] = timings.get("track_network_s", time.perf_counter() - t0)

    take_options = opts.take_options()
    if calibration is not None:
        take_options.betas = calibration.betas
    elif tracked is not None and opts.betas is None:
        take_options.betas = tracked.betas
    t_fit = time.perf_counter()
    fit = fit_take(fitter, targets, confidences=None if seed is not None else confidences, valid=valid,
                   options=take_options, progress=progress if tracked is None else None, cancel=cancel,
                   interruptible=opts.interruptible, sigma_seed=seed)
    timings.update(fit.timings)
    timings["final_fit_s"] = time.perf_counter() - t_fit

    solved = fit.solved
    if not solved.any() and not fit.interrupted and not (cancel is not None and cancel.is_set()):
        reasons, counts = np.unique(fit.status, return_counts=True)
        raise SolveError(f"{take.source_path or 'take'}: no frame could be solved ("
                         + ", ".join(f"{r}: {c}" for r, c in zip(reasons, counts)) + " of "
                         f"{take.num_frames} frames); nothing was written")
    poses = np.zeros((take.num_frames, body.num_joints, 3))
    poses[solved] = matrix_to_axis_angle(fit.rot_local[solved])
    trans = fit.trans.copy()
    _hold_fill(poses, trans, solved)
    fitted = np.full_like(targets, np.nan)
    if solved.any():
        fitted = fitter.fl(fit.betas, poses, trans)
    status = fit.status.copy()
    if fit.interrupted or (cancel is not None and cancel.is_set()):
        status[(status == STATUS_CANCELLED)] = STATUS_CANCELLED
    frame_numbers = take.first_frame + np.arange(take.num_frames)
    result = SolveResult(
        poses=poses, trans=trans, betas=fit.betas, mocap_framerate=float(take.fps), frames=frame_numbers,
        landmarks=targets, fitted_landmarks=fitted, landmark_labels=layout.landmark_labels, sigma=fit.sigma,
        residuals=fit.residuals, status=status, body_name=body.name, body_path=body.source_path,
        layout_name=layout.name, joint_names=list(body.joint_names), source_path=take.source_path,
        confidences=confidences)
    if tracked is not None:
        _attach_labeling(result, points, tracked.point_of_marker, tracked.confidence, tracked.state, layout)
    elif model is None:
        _attach_recorded_labeling(result, take, layout)
    result.report = build_report(result, fit, mode, opts, timings, time.perf_counter() - started,
                                 interrupted=fit.interrupted, cancelled=cancel is not None and cancel.is_set(),
                                 model_name=_model_name(model))
    if tracked is not None:
        result.report["tracking"] = tracking_report(tracked, layout)
    if calibration is not None:
        result.report["calibration"] = calibration.report_summary
    result.calibrated_layout = layout if calibration is not None else None
    return result


def live_tracker(model, body=None, layout=None, betas=None, options=None, fps: float = 120.0):
    """A ``core.track.CausalTracker`` for live frames: the tracking solve's step, forward only.

        tracker = live_tracker(open_landmark_model())      # free body, the model's layout
        frame = tracker.step(points)                       # (N, 3) metres, Y up -> CausalFrame
        pose = frame.rot, frame.trans                      # the body's local rotations and root translation

    ``betas``: the subject's shape (e.g. from a calibrated solve of an earlier take; default the
    mean shape); ``layout``: their calibrated layout, if any (default: the model's)."""
    from .track import CausalTracker, TrackOptions, Tracker

    opts = SolveOptions.from_any(options)
    body = _resolve_body(body)
    layout = _resolve_layout(layout, body, model)
    fitter = _make_fitter(body, layout, opts)

    def network(points):
        targets, sigma, _ = model_landmarks(model, np.asarray(points, dtype=np.float64)[None], np.ones(1, bool), 1,
                                            layout)
        return targets, sigma

    betas = np.zeros(body.num_betas) if betas is None else np.asarray(betas, dtype=np.float64)
    return CausalTracker(Tracker(fitter, TrackOptions()), betas, network=network, fps=fps)


def _make_fitter(body: BodyModel, layout: Layout, opts: "SolveOptions") -> BodyFitter:
    return BodyFitter(LayoutLandmarks(body, layout), load_pose_prior(opts.prior), opts.fit_options())


@dataclass
class _Calibration:
    betas: np.ndarray
    report_summary: dict


def _tracking_stage(take: MarkerTake, model, body: BodyModel, layout: Layout, fitter: BodyFitter,
                    opts: "SolveOptions", timings: dict, progress, cancel):
    """Label the raw points by tracking (core.track); with ``opts.calibrate``, calibrate the
    subject's marker placement on the confidently labeled frames and label again with it.
    Returns (TrackResult, layout, fitter, calibration or None)."""
    from .track import TrackOptions, Tracker, track_take

    points = np.asarray(take.points, dtype=np.float64)
    visible_count = np.isfinite(points).all(-1).sum(1)
    usable = np.asarray(take.valid, dtype=bool) & (visible_count >= TrackOptions().min_points)

    def network(idx):
        targets, sigma, _ = model_landmarks(model, points[idx], np.ones(len(idx), bool), opts.inference_batch, layout)
        return targets, sigma

    track_options = TrackOptions(**(opts.track_options or {}))
    # Calibration learns from the take's opening stretch (a take opens with the subject's
    # calibration and range-of-motion poses); the whole take is then labeled once with the
    # subject's placement. A take no longer than the stretch is labeled whole every pass.
    window = take.num_frames
    if opts.calibrate and opts.calibration_window_s > 0:
        window = min(take.num_frames, max(1, int(round(opts.calibration_window_s * take.fps))))
    calibration = None
    betas = opts.betas
    passes = opts.calibration_passes if opts.calibrate else 0
    done_passes = 0
    final = passes == 0
    while True:
        span = take.num_frames if final else window
        if cancel is not None and cancel.is_set():
            break
        t0 = time.perf_counter()
        tracker = Tracker(fitter, track_options)
        tracked_span = track_take(points[:span], usable[:span], take.fps, tracker, network, betas=betas,
                                  progress=progress if final else None, cancel=cancel)
        for k, v in tracked_span.timings.items():
            timings[f"track_{k}"] = timings.get(f"track_{k}", 0.0) + v
        timings["track_total_s"] = timings.get("track_total_s", 0.0) + time.perf_counter() - t0
        tracked = tracked_span
        if final:
            break
        t0 = time.perf_counter()
        calibrated = _calibrate_subject(take.subset(slice(0, span)), tracked, body, layout, opts)
        timings["calibrate_s"] = timings.get("calibrate_s", 0.0) + time.perf_counter() - t0
        done_passes += 1
        if calibrated is None:
            if span == take.num_frames:  # the whole take is labeled already
                break
            final = True  # label the whole take once, with what was learned so far
            continue
        layout, betas, summary = calibrated
        # Markers tracking never assigned: look for them among the leftover points.
        from .track.discover import discover_markers
        confident = np.flatnonzero(tracked.holds)
        layout, summary["discovered"] = discover_markers(body, layout, betas, tracked.rot[confident],
                                                         tracked.trans[confident], points[confident],
                                                         tracked.point_of_marker[confident])
        summary["window_frames"] = int(span)
        fitter = _make_fitter(body, layout, opts)
        calibration = _Calibration(betas, summary)
        final = done_passes >= passes
    if passes == 0 and not (cancel is not None and cancel.is_set()):
        # Without calibration, a marker worn far from its layout site (beyond every gate) would
        # stay unlabeled for the whole take: look for it among the leftover points once, and
        # label the take again if one is found (the placement is the only thing that changes).
        from .track.discover import discover_markers

        confident = np.flatnonzero(tracked.holds)
        found_layout, found = discover_markers(body, layout, tracked.betas, tracked.rot[confident],
                                               tracked.trans[confident], points[confident],
                                               tracked.point_of_marker[confident])
        if found:
            layout, fitter = found_layout, _make_fitter(body, found_layout, opts)
            t0 = time.perf_counter()
            tracked = track_take(points, usable, take.fps, Tracker(fitter, track_options), network,
                                 betas=betas, progress=progress, cancel=cancel)
            timings["track_total_s"] = timings.get("track_total_s", 0.0) + time.perf_counter() - t0
            tracked.discovered = list(found)
    return tracked, layout, fitter, calibration


def _calibrate_subject(take: MarkerTake, tracked, body: BodyModel, layout: Layout, opts: "SolveOptions"):
    """The MoSh placement step on the frames tracking labeled confidently; None when too few."""
    from .layouts.calibrate import CalibrationOptions, calibrate_layout

    labeled = tracked.labeled_points(np.asarray(take.points, dtype=np.float64))
    confident = tracked.holds & (tracked.score >= 0.9 * max(tracked.typical_count, 1))
    if confident.sum() < 20:
        return None
    options = CalibrationOptions(rounds=opts.calibration_rounds, frame_step=1, max_frames=opts.calibration_frames,
                                 min_matched_fraction=0.25)
    labeled_take = MarkerTake(points=labeled, fps=take.fps, valid=confident, labels=layout.marker_labels,
                              source_path=take.source_path or "take", first_frame=take.first_frame)
    try:
        result = calibrate_layout(body, layout, labeled_take, options)
    except ValueError:
        return None
    calibrated, relabeled = relabel_swapped_placements(body, layout, result.layout, result.betas)
    summary = {"relabeled": relabeled, "frames": int(len(result.frames)), "seconds": result.seconds,
               "rmse_before_mm": float(np.sqrt(np.nanmean(result.rmse_before ** 2)) * 1e3),
               "rmse_after_mm": float(np.sqrt(np.nanmean(result.rmse_after ** 2)) * 1e3),
               "betas": [float(b) for b in result.betas]}
    return calibrated, result.betas, summary


# A cycle of labels is re-assigned when the placements it needs lie this much closer (each, and in
# all) to the shipped placements of the labels it takes.
RELABEL_GAIN_FRACTION = 0.5
RELABEL_MIN_GAIN_M = 0.03
RELABEL_GATE_M = 0.15


def relabel_swapped_placements(body: BodyModel, reference: Layout, calibrated: Layout, betas: np.ndarray):
    """Undo label swaps that a calibration learned. When a first labeling swaps two nearby markers
    (a wrist bar's two ends, say) over the whole take, the calibration moves each marker to the
    other's site and the swap then explains the take perfectly. Compared in the rest pose, each
    swapped marker's calibrated placement lies near the *other* label's reference placement: an
    optimal assignment of calibrated placements to reference sites finds such cycles, and the
    labels are given the placements of their own sites. Returns (layout, [relabelled cycles])."""
    from scipy.optimize import linear_sum_assignment

    def rest(layout):
        return LayoutLandmarks(body, layout.with_joints([]))(betas)[0]

    ours, theirs = rest(calibrated), rest(reference)
    distance = np.linalg.norm(ours[:, None] - theirs[None], axis=-1)
    cost = np.where(distance < RELABEL_GATE_M, distance, 10.0)
    rows, cols = linear_sum_assignment(cost)
    target = np.arange(len(ours))
    target[rows] = cols
    markers = list(calibrated.markers)
    relabeled, seen = [], set()
    for start in range(len(target)):
        if start in seen or target[start] == start:
            continue
        cycle, i = [], start
        while i not in seen:
            seen.add(i)
            cycle.append(i)
            i = int(target[i])
        before = distance[cycle, cycle].sum()
        after = distance[cycle, target[cycle]].sum()
        if after < RELABEL_GAIN_FRACTION * before and before - after > RELABEL_MIN_GAIN_M * len(cycle):
            # the points labelled i are marker target[i]: that label takes i's placement
            for i in cycle:
                j = int(target[i])
                m = calibrated.markers[i]
                markers[j] = type(m)(calibrated.markers[j].label, m.vertex, m.distance_from_skin, m.offset)
            relabeled.append([calibrated.markers[i].label for i in cycle])
    if not relabeled:
        return calibrated, []
    return Layout(calibrated.name, calibrated.body, markers, list(calibrated.joints), calibrated.description,
                  calibrated.source_path, dict(calibrated.extra)), relabeled


def _attach_labeling(result: "SolveResult", points: np.ndarray, point_of_marker: np.ndarray, confidence: np.ndarray,
                     track_state: np.ndarray, layout: Layout) -> None:
    """The labeled trajectories (observed where assigned, else the solved body: gap-filled)."""
    from .track import observed_markers, point_labels

    num_markers = layout.num_markers
    assigned = point_of_marker >= 0
    observed = observed_markers(points, point_of_marker)
    body = result.fitted_landmarks[:, :num_markers]
    solved = result.solved[:, None]
    result.marker_points = np.where(assigned[..., None], observed, np.where(solved[..., None], body, np.nan))
    result.marker_filled = ~assigned & solved
    result.label_confidence = np.where(assigned, confidence, np.nan)
    result.point_labels = point_labels(point_of_marker, points.shape[1])
    result.frame_track = np.asarray(track_state).astype(str)


def _attach_recorded_labeling(result: "SolveResult", take: MarkerTake, layout: Layout) -> None:
    """A labeled solve's labeling is the recording's own, gap-filled from the body."""
    from .layouts.matching import marker_columns
    from .track import TRACK_LABELS

    columns = np.array(marker_columns(layout, take.labels))
    points = np.asarray(take.points, dtype=np.float64)
    present = np.isfinite(points).all(-1)
    point_of_marker = np.where(columns[None] >= 0, columns[None], -1).repeat(take.num_frames, 0)
    visible = np.take_along_axis(present, np.clip(point_of_marker, 0, None), axis=1) & (point_of_marker >= 0)
    point_of_marker = np.where(visible, point_of_marker, -1)
    _attach_labeling(result, points, point_of_marker, np.where(visible, 1.0, np.nan),
                     np.full(take.num_frames, TRACK_LABELS), layout)


def tracking_report(tracked, layout: Layout) -> dict:
    states, counts = np.unique(tracked.state, return_counts=True)
    used = np.isfinite(tracked.residual)
    return {"frames_by_track": {str(s): int(c) for s, c in zip(states, counts)},
            "frames_holding": int(tracked.holds.sum()), "typical_assigned_markers": int(tracked.typical_count),
            "layout_markers": int(layout.num_markers), "network_frames": int(tracked.network_frames),
            "assigned_markers_median": float(np.median(tracked.count[used])) if used.any() else None,
            "discovered": list(tracked.discovered)}


def _model_name(model) -> str | None:
    path = getattr(model, "path", None)
    return Path(path).name if path is not None else (None if model is None else type(model).__name__)


def _hold_fill(poses: np.ndarray, trans: np.ndarray, solved: np.ndarray) -> None:
    """Frames that were not solved take the nearest solved frame's pose and translation."""
    if solved.all() or not solved.any():
        return
    index = np.flatnonzero(solved)
    nearest = index[np.clip(np.searchsorted(index, np.arange(len(solved))), 0, len(index) - 1)]
    before = index[np.clip(np.searchsorted(index, np.arange(len(solved))) - 1, 0, len(index) - 1)]
    frames = np.arange(len(solved))
    use_before = np.abs(frames - before) < np.abs(nearest - frames)
    source = np.where(use_before, before, nearest)
    poses[~solved] = poses[source[~solved]]
    trans[~solved] = trans[source[~solved]]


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
    calibration = report.get("calibration")
    if calibration:
        extra = ""
        if calibration.get("discovered"):
            extra += f"; found {', '.join(calibration['discovered'])} away from the layout's sites"
        if calibration.get("relabeled"):
            extra += "; swapped back " + ", ".join("/".join(c) for c in calibration["relabeled"])
        lines.append(f"subject calibration: marker RMSE {calibration['rmse_before_mm']:.1f} -> "
                     f"{calibration['rmse_after_mm']:.1f} mm on {calibration['frames']} labeled frames{extra}")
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
    from .preview import MARKER_COLOUR, Panel, render_panels, write_png

    body = _resolve_body(body if body is not None else (result.body_path or None))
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


# ---------------------------------------------------------------------------- command line
class _Progress:
    """tqdm when installed, else one refreshed stderr line."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.last = 0.0
        self.started = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if self.quiet:
            return
        if self.bar is None:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit="frame", desc="solving", file=sys.stderr)
            except ImportError:
                self.bar = False
        if self.bar:
            self.bar.update(done - self.bar.n)
            return
        now = time.perf_counter()
        if now - self.last > 0.5 or done == total:
            self.last = now
            rate = done / max(now - self.started, 1e-9)
            print(f"\rsolving {done}/{total} frames ({rate:.0f} frames/s)", end="" if done < total else "\n",
                  file=sys.stderr, flush=True)

    def close(self):
        if self.bar:
            self.bar.close()


def add_solve_parser(subcommands):
    """Register ``solve`` on the CLI's subparsers (``args.run(args)`` runs it)."""
    p = subcommands.add_parser("solve", help="solve a recording onto the body (landmarks -> noise-aware fit)")
    p.add_argument("input", help="recording (.c3d/.trc/.csv/.npz)")
    p.add_argument("-o", "--output", default=None, help="result .npz (default: INPUT stem + _solved.npz)")
    p.add_argument("--blend", default=None, help="also write a .blend (needs Blender's bpy: the 'blender' extra)")
    p.add_argument("--model", default=None, help="landmark model .onnx (default: the shipped model)")
    p.add_argument("--labeled", action="store_true", help="use the take's own labeled markers (no network)")
    p.add_argument("--body", default=None, help="body file or shipped name (default: anny24)")
    p.add_argument("--layout", default=None, help="layout JSON or shipped name (default: the model's, else cmu41)")
    p.add_argument("--frames", default=None, help="frame range start:stop of the take")
    p.add_argument("--json", default=None, help="write the report as JSON")
    p.add_argument("--bvh", default=None, help="also write the solved skeleton as BVH")
    p.add_argument("--amass", default=None, help="also write an AMASS-convention .npz (Z up, solved frames only)")
    p.add_argument("--preview", default=None, help="PNG of a few solved frames (mesh + landmarks)")
    p.add_argument("--method", default="noise_aware", choices=("noise_aware", "plain", "barron"))
    p.add_argument("--use", default="both", choices=("both", "markers", "joints"))
    p.add_argument("--prior", default=None, help="pose prior: .npz, a shipped name ('pose_gmm', 'rvposer': the VAE) "
                   "or 'isotropic' (default: pose_gmm)")
    p.add_argument("--window", type=int, default=1, help="frames sharing one sigma per landmark")
    p.add_argument("--smooth", type=float, default=0.0, help="temporal smoothness weight (0: off)")
    add_stage_arguments(p)
    p.add_argument("--save-layout", default=None,
                   help="where to write the subject's calibrated layout (default: OUT stem + _layout.json; "
                        "reuse it for the next take of the same subject with --layout)")
    p.add_argument("--labeled-out", default=None, help="also write the take with the solved labels, gaps filled "
                   "from the body and flagged (.c3d, .trc or .csv)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(run=run_solve_command)
    return p


def add_stage_arguments(p) -> None:
    """The flags that switch the tracking solve's stages off (solve and evaluate-real share them)."""
    p.add_argument("--no-track", action="store_true",
                   help="fit the network's landmarks frame by frame (no labeling of the raw points)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="keep the layout as given (no subject calibration after the first labeling)")
    p.add_argument("--network-joints", action="store_true",
                   help="also fit the network's joint landmarks (holds limbs whose markers stay hidden; runs the "
                        "network on every frame)")


def stage_options(args) -> dict:
    return {"track": not getattr(args, "no_track", False), "calibrate": not getattr(args, "no_calibrate", False),
            "network_joints": bool(getattr(args, "network_joints", False))}


def open_landmark_model(path=None):
    """The landmark model at ``path`` or, with None, the shipped one; a ``SolveError`` (not a
    traceback) when ONNX Runtime is missing or no model is there."""
    try:
        from .infer import LandmarkModel, default_model_path
    except ImportError as exc:
        raise SolveError(f"landmark inference is not available ({exc})") from exc
    if path is None:
        try:
            path = default_model_path()
        except FileNotFoundError as exc:
            raise SolveError(f"{exc}; or --labeled to solve a labeled take from its own markers") from exc
    if not Path(path).is_file():
        raise SolveError(f"{path}: landmark model not found")
    try:
        return LandmarkModel(path)
    except Exception as exc:  # ONNX Runtime raises its own types for a file that is not a model
        raise SolveError(f"{path}: not a usable landmark model ({exc})") from exc


def run_solve_command(args) -> int:
    from .io import read_take

    model = None
    if not args.labeled:
        try:
            model = open_landmark_model(args.model)
        except SolveError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    take = read_take(args.input)
    options = SolveOptions(method=args.method, use=args.use, prior=args.prior, window=args.window,
                           smooth_weight=args.smooth, interruptible=True, **stage_options(args))
    progress = _Progress(args.quiet)
    try:
        result = solve_take(take, model, args.body, args.layout, args.frames, options, progress=progress)
    finally:
        progress.close()
    output = Path(args.output) if args.output else Path(args.input).with_name(Path(args.input).stem + "_solved.npz")
    result.save(output)
    print(format_report(result.report))
    print(f"wrote {output}")
    if result.calibrated_layout is not None:
        layout_path = Path(args.save_layout) if args.save_layout else output.with_name(output.stem + "_layout.json")
        result.calibrated_layout.save(layout_path)
        print(f"wrote {layout_path} (this subject's marker placement: pass it with --layout for their next take)")
    if args.labeled_out:
        from .io.labeled import write_labeled_take
        written = write_labeled_take(args.labeled_out, result)
        print("wrote " + ", ".join(str(w) for w in written) + " (solved labels; gap-filled samples flagged)")
    if args.json:
        Path(args.json).write_text(json.dumps(result.report, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.amass:
        from .export_amass import write_amass_npz
        write_amass_npz(args.amass, result, _resolve_body(args.body if args.body else (result.body_path or None)))
        print(f"wrote {args.amass}")
    if args.bvh:
        from .export_bvh import write_bvh
        write_bvh(args.bvh, result, body=args.body)
        print(f"wrote {args.bvh}")
    if args.preview:
        frames = write_preview(result, args.preview, body=args.body)
        print(f"wrote {args.preview} (frames {', '.join(str(int(result.frames[f])) for f in frames)})")
    # ``--blend`` is written by the command line's own solve wrapper (noisetail_addon.cli): core
    # never imports the Blender layer. It finds what it needs here.
    args.solved = (result, take)
    return 130 if result.report.get("interrupted") else 0
