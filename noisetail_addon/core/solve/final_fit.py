"""The fit stage: the body fitted to the labeled points (or the landmarks) over the whole take,
and the labeling attached to the result."""

from __future__ import annotations

import time

import numpy as np

from ..body import BodyModel
from ..fit.noise_aware import BodyFitter
from ..fit.take_fit import STATUS_CANCELLED, TakeFit, fit_take
from ..io.take import MarkerTake
from ..layouts import Layout
from ..rotations import matrix_to_axis_angle
from .inputs import model_landmarks
from .result import SolveError, SolveOptions, SolveResult


def attach_labeling(result: "SolveResult", points: np.ndarray, point_of_marker: np.ndarray, confidence: np.ndarray,
                     track_state: np.ndarray, layout: Layout) -> None:
    """The labeled trajectories (observed where assigned, else the solved body: gap-filled)."""
    from ..track import observed_markers, point_labels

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


def attach_recorded_labeling(result: "SolveResult", take: MarkerTake, layout: Layout) -> None:
    """A labeled solve's labeling is the recording's own, gap-filled from the body."""
    from ..layouts.matching import marker_columns
    from ..track import TRACK_LABELS

    columns = np.array(marker_columns(layout, take.labels))
    points = np.asarray(take.points, dtype=np.float64)
    present = np.isfinite(points).all(-1)
    point_of_marker = np.where(columns[None] >= 0, columns[None], -1).repeat(take.num_frames, 0)
    visible = np.take_along_axis(present, np.clip(point_of_marker, 0, None), axis=1) & (point_of_marker >= 0)
    point_of_marker = np.where(visible, point_of_marker, -1)
    attach_labeling(result, points, point_of_marker, np.where(visible, 1.0, np.nan),
                     np.full(take.num_frames, TRACK_LABELS), layout)


def hold_fill(poses: np.ndarray, trans: np.ndarray, solved: np.ndarray) -> None:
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



def tracked_targets(take: MarkerTake, tracked, layout: Layout, model, opts: SolveOptions, timings: dict):
    """The fit's targets from the tracking stage's labeling: each marker's assigned recorded point
    (short gaps bridged from its own motion), joints from the network with ``network_joints``.
    Returns (targets (F, L, 3), sigma seed (F, L) or None)."""
    from ..track.gapfill import bridge_gaps

    points = np.asarray(take.points, dtype=np.float64)
    labeled, _ = bridge_gaps(tracked.labeled_points(points), int(round(opts.bridge_gaps_s * take.fps)))
    targets = np.concatenate([labeled, np.full((take.num_frames, len(layout.joints), 3), np.nan)], axis=1)
    sigma_seed = None
    if opts.network_joints:
        t_net = time.perf_counter()
        network_targets, sigma_seed, _ = model_landmarks(model, points, np.asarray(take.valid, dtype=bool),
                                                         opts.inference_batch, layout)
        targets[:, layout.num_markers:] = network_targets[:, layout.num_markers:]
        if sigma_seed is not None:  # recorded markers start at the fit's own sigma; joints at the network's
            sigma_seed[:, :layout.num_markers] = opts.sigma_init
        timings["track_network_s"] = timings.get("track_network_s", 0.0) + time.perf_counter() - t_net
    return targets, sigma_seed


def fit_stage(take: MarkerTake, fitter: BodyFitter, targets: np.ndarray, opts: SolveOptions, betas, sigma_seed,
              confidences, timings: dict, progress=None, cancel=None) -> TakeFit:
    """One shape for the take and a pose per frame fitted to ``targets`` (``betas``: a known
    shape, else the options'); a ``SolveError`` when no frame could be solved."""
    take_options = opts.take_options()
    if betas is not None:
        take_options.betas = np.asarray(betas, dtype=np.float64)
    t_fit = time.perf_counter()
    fit = fit_take(fitter, targets, confidences=None if sigma_seed is not None else confidences,
                   valid=np.asarray(take.valid, dtype=bool), options=take_options, progress=progress, cancel=cancel,
                   interruptible=opts.interruptible, sigma_seed=sigma_seed)
    timings.update(fit.timings)
    timings["final_fit_s"] = time.perf_counter() - t_fit
    if not fit.solved.any() and not fit.interrupted and not (cancel is not None and cancel.is_set()):
        reasons, counts = np.unique(fit.status, return_counts=True)
        raise SolveError(f"{take.source_path or 'take'}: no frame could be solved ("
                         + ", ".join(f"{r}: {c}" for r, c in zip(reasons, counts)) + " of "
                         f"{take.num_frames} frames); nothing was written")
    return fit


def assemble_result(take: MarkerTake, body: BodyModel, layout: Layout, fitter: BodyFitter, fit: TakeFit,
                    targets: np.ndarray, confidences, cancel=None) -> SolveResult:
    """The fit as a ``SolveResult``: local axis-angle poses (unsolved frames hold the nearest
    solved one), the solved body's landmarks, per-frame status."""
    solved = fit.solved
    poses = np.zeros((take.num_frames, body.num_joints, 3))
    poses[solved] = matrix_to_axis_angle(fit.rot_local[solved])
    trans = fit.trans.copy()
    hold_fill(poses, trans, solved)
    fitted = np.full_like(targets, np.nan)
    if solved.any():
        fitted = fitter.fl(fit.betas, poses, trans)
    status = fit.status.copy()
    if fit.interrupted or (cancel is not None and cancel.is_set()):
        status[(status == STATUS_CANCELLED)] = STATUS_CANCELLED
    frame_numbers = take.first_frame + np.arange(take.num_frames)
    return SolveResult(
        poses=poses, trans=trans, betas=fit.betas, mocap_framerate=float(take.fps), frames=frame_numbers,
        landmarks=targets, fitted_landmarks=fitted, landmark_labels=layout.landmark_labels, sigma=fit.sigma,
        residuals=fit.residuals, status=status, body_name=body.name, body_path=body.source_path,
        layout_name=layout.name, joint_names=list(body.joint_names), source_path=take.source_path,
        confidences=confidences)
