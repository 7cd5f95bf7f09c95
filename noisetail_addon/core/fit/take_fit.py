"""Fitting a whole take: one shape for the take, then a pose and translation per frame.

1. Shape: ``shape_frames`` frames spread over the take (those with the most landmarks) are fitted
   together with one shared beta (``BodyFitter.fit_shared_shape``: the paper's stage 1 over
   beta, theta, T, then — for the noise-aware method — stage 2 and a re-estimate of beta under
   the stage-2 sigmas).
2. Poses: the usable frames are split into ``lanes`` contiguous runs solved side by side; each
   frame is warm-started from the previous frame of its run (stage 1 then stage 2, a few
   iterations each), so the work is vectorised over lanes and still sequential in time. A run's
   first frame, a frame after a gap and a frame whose warm solve lost track (median residual
   above ``relock_residual``) are solved cold from a rigid alignment.

With ``window > 1`` each lane solves ``window`` consecutive frames at once, sharing one sigma per
landmark over them (the alternative to a floor in the brief), all warm-started from the lane's
last solved frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .noise_aware import BodyFitter, FitOptions
from .rowstats import row_nanmedian

STATUS_OK = "ok"
STATUS_POOR = "poor_fit"  # solved, but the median residual is above ``poor_residual``
STATUS_INVALID = "invalid_frame"  # the recording marks the frame invalid
STATUS_FEW = "too_few_landmarks"
STATUS_CANCELLED = "cancelled"


@dataclass
class TakeFitOptions:
    fit: FitOptions | None = None  # None: the fitter's own options
    shape_frames: int = 40  # at most (a short take uses about a quarter of its frames, at least 8)
    shape_rounds: int = 4
    lanes: int = 64  # at most; a run is at least ``min_lane_frames`` long
    min_lane_frames: int = 120
    window: int = 1
    warm_stage1: int = 2
    warm_stage2: int = 3
    cold_stage1: int = 40
    cold_stage2: int = 15
    min_landmarks: int = 12  # active landmarks a frame needs to be solved
    max_gap: int = 12  # frames: a longer run of unusable frames restarts cold
    relock_residual: float = 0.04  # m: a warm frame with a larger median residual is re-solved cold
    poor_residual: float = 0.05  # m: median residual above which a solved frame is "poor_fit"
    betas: np.ndarray | None = None  # a known shape: skips the shape stage


@dataclass
class TakeFit:
    rot_local: np.ndarray  # (F, J, 3, 3)
    trans: np.ndarray  # (F, 3)
    betas: np.ndarray  # (S,)
    sigma: np.ndarray  # (F, L)
    residuals: np.ndarray  # (F, L)
    energy: np.ndarray  # (F,)
    status: np.ndarray  # (F,) str
    solved: np.ndarray  # (F,) bool
    cold: np.ndarray  # (F,) bool: solved from a rigid alignment (run start, gap, relock)
    shape_frames: np.ndarray
    timings: dict
    interrupted: bool = False


def _active_counts(fitter: BodyFitter, targets: np.ndarray, options: FitOptions) -> np.ndarray:
    visible = np.isfinite(targets).all(-1)
    return (visible & fitter.use_masks[options.use][None]).sum(-1)


def choose_shape_frames(usable: np.ndarray, counts: np.ndarray, count: int) -> np.ndarray:
    """Up to ``count`` usable frames spread evenly over the take, each the best-covered of its slot."""
    candidates = np.flatnonzero(usable)
    if len(candidates) <= count:
        return candidates
    slots = np.array_split(candidates, count)
    return np.array([slot[np.argmax(counts[slot])] for slot in slots if len(slot)], dtype=np.int64)


def fit_take(fitter: BodyFitter, targets: np.ndarray, confidences: np.ndarray | None = None,
             valid: np.ndarray | None = None, options: TakeFitOptions | None = None, progress=None,
             cancel=None, interruptible: bool = False, sigma_seed: np.ndarray | None = None) -> TakeFit:
    """Fit every frame of ``targets`` (F, L, 3) (NaN = missing).

    progress(done, total): called after each batch; cancel: an object with ``is_set()`` checked
    between batches; interruptible: a KeyboardInterrupt stops the fit and returns what is solved."""
    options = options or TakeFitOptions()
    fo = options.fit or fitter.options
    targets = np.asarray(targets, dtype=np.float64)
    num_frames, num_landmarks = targets.shape[:2]
    body = fitter.body
    valid = np.ones(num_frames, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    counts = _active_counts(fitter, targets, fo)
    usable = valid & (counts >= options.min_landmarks)
    status = np.full(num_frames, STATUS_CANCELLED, dtype=object)
    status[~valid] = STATUS_INVALID
    status[valid & ~usable] = STATUS_FEW
    rot = np.broadcast_to(np.eye(3), (num_frames, body.num_joints, 3, 3)).copy()
    trans = np.zeros((num_frames, 3))
    sigma = np.full((num_frames, num_landmarks), np.nan)
    residuals = np.full((num_frames, num_landmarks), np.nan)
    energy = np.full(num_frames, np.nan)
    solved = np.zeros(num_frames, dtype=bool)
    cold = np.zeros(num_frames, dtype=bool)
    timings = {"shape_s": 0.0, "frames_s": 0.0, "frames_cpu_s": 0.0}
    interrupted = False
    conf = None if confidences is None else np.asarray(confidences, dtype=np.float64)
    seed = None if sigma_seed is None else np.asarray(sigma_seed, dtype=np.float64)

    def sub_conf(idx):
        return None if conf is None else conf[idx]

    def sub_seed(idx):
        return None if seed is None else seed[idx]

    # ---------------------------------------------------------------- shape
    shape_idx = np.zeros(0, dtype=np.int64)
    started = time.perf_counter()
    if options.betas is not None:
        betas = np.asarray(options.betas, dtype=np.float64).reshape(-1)
    elif usable.any():
        # A short take needs fewer: about one frame in four, at least 8.
        count = min(options.shape_frames, max(8, int(usable.sum()) // 4))
        shape_idx = choose_shape_frames(usable, counts, count)
        shape_options = replace(fo, stage1_iterations=options.cold_stage1, stage2_iterations=options.cold_stage2)
        betas, shape_fit = fitter.fit_shared_shape(targets[shape_idx], sub_conf(shape_idx), rounds=options.shape_rounds,
                                                   options=shape_options, sigma_seed=sub_seed(shape_idx))
    else:
        betas = np.zeros(body.num_betas)
    timings["shape_s"] = time.perf_counter() - started

    # ---------------------------------------------------------------- lanes
    window = max(1, options.window)
    frames = np.flatnonzero(usable)
    total = len(frames)
    if len(shape_idx) and window == 1:
        # Runs start at the shape frames, already solved with the take's shape: every run is
        # warm from its first frame. Frames before the first shape frame run backwards from it.
        starts = np.searchsorted(frames, shape_idx)
        lanes = [frames[a:b] for a, b in zip(starts, list(starts[1:]) + [len(frames)])]
        if starts[0] > 0:
            lanes.append(frames[:starts[0] + 1][::-1])
        lanes = [lane for lane in lanes if len(lane)]
    else:
        num_lanes = int(np.clip(total // max(1, options.min_lane_frames), 1, max(1, options.lanes)))
        lanes = [lane for lane in np.array_split(frames, num_lanes) if len(lane)]
    warm_options = replace(fo, stage1_iterations=options.warm_stage1, stage2_iterations=options.warm_stage2)
    cold_options = replace(fo, stage1_iterations=options.cold_stage1, stage2_iterations=options.cold_stage2)
    previous_fitted = np.full((num_frames, num_landmarks, 3), np.nan)
    done_count = 0
    started, started_cpu = time.perf_counter(), time.process_time()

    def store(idx, fit):
        rot[idx], trans[idx] = fit.rot_local, fit.trans
        sigma[idx], residuals[idx], energy[idx] = fit.sigma, fit.residuals, fit.energy
        solved[idx] = True
        if fo.smooth_weight > 0:
            previous_fitted[idx] = fitter.fl(betas, fit.rot_local, fit.trans)

    def cold_solve(idx):
        fit = fitter.fit(targets[idx], sub_conf(idx), betas=betas, options=cold_options,
                         groups=None if window == 1 else _groups_for(idx), sigma_seed=sub_seed(idx))
        store(idx, fit)
        cold[idx] = True
        return fit

    lane_groups = {}

    def _groups_for(idx):
        return np.array([lane_groups[i] for i in idx])

    seeded = np.zeros(num_frames, dtype=bool)
    if len(shape_idx) and window == 1:
        store(shape_idx, shape_fit)
        seeded[shape_idx] = True
        done_count += len(shape_idx)
    steps = max((len(lane) + window - 1) // window for lane in lanes) if lanes else 0
    try:
        for step in range(steps):
            warm_idx, warm_prev, cold_idx = [], [], []
            for lane_id, lane in enumerate(lanes):
                chunk = lane[step * window:(step + 1) * window]
                chunk = chunk[~seeded[chunk]]
                if len(chunk) == 0:
                    continue
                for i in chunk:
                    lane_groups[int(i)] = lane_id
                prev = lane[step * window - 1] if step > 0 else -1
                if prev < 0 or abs(chunk[0] - prev) > options.max_gap:
                    cold_idx.extend(chunk.tolist())
                else:
                    warm_idx.extend(chunk.tolist())
                    warm_prev.extend([prev] * len(chunk))
            if cold_idx:
                cold_solve(np.array(cold_idx))
            if warm_idx:
                idx, prev = np.array(warm_idx), np.array(warm_prev)
                previous = previous_fitted[prev] if fo.smooth_weight > 0 else None
                fit = fitter.fit(targets[idx], sub_conf(idx), betas=betas, init=(rot[prev], trans[prev]),
                                 options=warm_options, groups=None if window == 1 else _groups_for(idx),
                                 previous_landmarks=previous, sigma_seed=sub_seed(idx))
                store(idx, fit)
                lost = row_nanmedian(np.where(np.isfinite(fit.sigma), fit.residuals, np.nan)) > options.relock_residual
                if lost.any():
                    lost_idx = idx[lost]
                    keep = (rot[lost_idx].copy(), trans[lost_idx].copy(), sigma[lost_idx].copy(),
                            residuals[lost_idx].copy(), energy[lost_idx].copy())
                    retry = fitter.fit(targets[lost_idx], sub_conf(lost_idx), betas=betas, options=cold_options,
                                       sigma_seed=sub_seed(lost_idx))
                    better = retry.energy < keep[4]
                    chosen = lost_idx[better]
                    if len(chosen):
                        rot[chosen], trans[chosen] = retry.rot_local[better], retry.trans[better]
                        sigma[chosen], residuals[chosen] = retry.sigma[better], retry.residuals[better]
                        energy[chosen] = retry.energy[better]
                        cold[chosen] = True
            done_count += len(cold_idx) + len(warm_idx)
            if progress is not None:
                progress(done_count, total)
            if cancel is not None and cancel.is_set():
                break
    except KeyboardInterrupt:
        if not interruptible:
            raise
        interrupted = True
    timings["frames_s"] = time.perf_counter() - started
    timings["frames_cpu_s"] = time.process_time() - started_cpu
    timings["frames_solved"] = int(solved.sum())
    median = np.full(num_frames, np.nan)
    if solved.any():
        median[solved] = row_nanmedian(np.where(np.isfinite(sigma[solved]), residuals[solved], np.nan))
    status[solved] = np.where(median[solved] > options.poor_residual, STATUS_POOR, STATUS_OK)
    return TakeFit(rot, trans, betas, sigma, residuals, energy, status.astype(str), solved, cold, shape_idx, timings,
                   interrupted)
