"""Tracking: label a take's raw points by following the solved body through time.

Each frame's prediction of where every marker is comes from the frame solved before it, not
from the landmark network: the fitted body's marker site plus the offset (observed - site) the
marker last showed, smoothed over the frames it was seen, moved by the body's motion there (see
``Tracker.predict``). Observed points are assigned to the
predictions (``associate``), the body is fitted to the assigned points where they were recorded
(the noise-aware fit, warm-started from the previous frame), and the step repeats. The network
seeds each lane and re-acquires where tracking loses hold.

Offline (``track_take``): the take is cut into lanes solved side by side (vectorised fits). Each
lane's seed is the best of a few candidate frames near its start (network -> cold fit ->
associate -> refit to the assigned points; best = most markers assigned). Each gap between two
seeds is tracked forward from the one and backward from the other, each pass on its own, and
decided over its length: forward up to one frame, backward from it on, at the frame where the two
explain the most points over the gap (the take's ends: the one pass that reaches them). Then every run of frames that did
not hold (the network's bad frames: a take's opening T-pose, say) is tracked again from the
nearest frame that held on each side -- backward from the frame after the run, forward from the
frame before it -- and each frame keeps the pass that labeled it best.

Causal (``CausalTracker``): the same step, forward only, frame by frame, for live input.

A frame *holds* when it assigned at least ``hold_fraction`` of the markers it could: the take's
typical count (the median over the seeds: a take whose marker set lacks some of the layout's
markers is not held to them), or the frame's own point count where that is smaller; and its
assigned markers' median fit residual is below ``hold_residual``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from ..fit.rowstats import row_nanmedian
from .associate import associate, observed_markers
from .frames import (  # noqa: F401 - the states are part of this module's interface (core.track re-exports them)
    TRACK_BACKWARD, TRACK_FORWARD, TRACK_LABELS, TRACK_LOST, TRACK_REACQUIRED, TRACK_SEED, TRACK_STATES,
    TRACK_UNUSABLE, Frames,
)
from .limb_search import limb_groups, recover_lost_limbs
from .seed import implausibility, lane_bounds, pose_energy, relabelings, seed_frames, seed_lanes


@dataclass
class TrackOptions:
    # Gates (metres). A marker assigned in the previous frame has a known offset from its site and
    # gets ``gate_tracked`` (room for the paper's per-frame shifts of up to 2 cm a coordinate); one
    # not seen then carries the body's error on a subject it was not calibrated for (tens of mm),
    # so it gets ``gate_body``, widened to ``gate_sigmas`` times the marker's fitted sigma.
    gate_tracked: float = 0.05
    # A marker seen in the previous frame is predicted from the body fitted to all of them plus
    # its own smoothed offset from its site (observed - body, exponentially averaged with this
    # weight on the newest): a per-frame jitter of one point then moves its prediction little.
    # ``trajectory_weight`` mixes in its own constant-velocity trajectory instead (1: only that).
    # Measured on CMU 01_01 (400 frames, the paper's corruption, no calibration): body + offset
    # left 376 real points unassigned and 48 mislabeled, the trajectory 1,209 and 108; both
    # labeled the clean take perfectly.
    trajectory_weight: float = 0.0
    offset_smoothing: float = 0.3
    gate_body: float = 0.07
    gate_body_max: float = 0.12
    gate_sigmas: float = 3.0
    # Seeding: one seed per lane, the best of ``seed_candidates`` frames spread over the lane's
    # first ``seed_window_s`` seconds.
    seed_spacing_s: float = 2.5  # one lane (one seed) per this many seconds of take
    max_lanes: int = 512
    seed_candidates: int = 6
    seed_window_s: float = 1.5
    seed_rounds: int = 3  # associate -> refit rounds at a seed
    hold_fraction: float = 0.8
    hold_residual: float = 0.03
    # A track that lost hold asks the network again at most once per this many seconds (the
    # network and a cold fit cost tens of frames' tracking; between tries, tracking goes on).
    reacquire_interval_s: float = 0.25
    reacquire_cold: bool = False  # re-acquire with a cold network fit (else from the track's last pose)
    incomplete_markers: int = 3  # this many markers and points both left over also ask the network
    # A frame's score is its number of assigned markers the fitted body explains within this
    # radius: a mislabeled point is far from the body fitted to the others (its sigma grows, the
    # body stays), so between two passes the one with fewer wrong labels scores higher.
    explained_radius: float = 0.03
    # Fit iterations per tracked frame (warm-started from the previous frame) and at a seed.
    # Warm from the previous frame, one noise-aware step (pose, translation and sigma together) is
    # both cheaper and closer than a fixed-sigma step before it (measured: 4.7 vs 11.2 ms per
    # frame at batch 1 on a busy machine, 8.7 vs 10.4 mm median residual on the example take).
    track_stage1: int = 0
    track_stage2: int = 1
    seed_stage1: int = 40
    seed_stage2: int = 15
    refit_stage1: int = 4
    refit_stage2: int = 4
    min_points: int = 8  # a frame with fewer observed points is not tracked
    # Relabeling a take from an earlier labeling's bodies (after a calibration): associate -> refit
    # rounds per frame (the second's gates come from the first's sigma).
    relabel_rounds: int = 2
    chunk: int = 256  # frames per fit call (bounds the Jacobians' memory)


@dataclass
class TrackResult:
    point_of_marker: np.ndarray  # (F, M) point index per marker, -1 unassigned
    confidence: np.ndarray  # (F, M)
    distance: np.ndarray  # (F, M) metres to the prediction
    rot: np.ndarray  # (F, J, 3, 3) the tracking fit's pose (a good warm start)
    trans: np.ndarray  # (F, 3)
    sigma: np.ndarray  # (F, L)
    residual: np.ndarray  # (F,) median residual of the assigned markers (m)
    holds: np.ndarray  # (F,) bool
    score: np.ndarray  # (F,) assigned markers the body explains (see TrackOptions.explained_radius)
    state: np.ndarray  # (F,) str, one of TRACK_STATES
    betas: np.ndarray
    typical_count: int
    network_frames: int  # frames the network was run on
    timings: dict
    discovered: list = field(default_factory=list)  # markers found away from their sites (pipeline)

    @property
    def count(self) -> np.ndarray:
        return (self.point_of_marker >= 0).sum(1)

    def labeled_points(self, points: np.ndarray) -> np.ndarray:
        """(F, M, 3): each marker's assigned observed point, NaN where unassigned."""
        return observed_markers(points, self.point_of_marker)



def _stages(options) -> tuple[int, ...]:
    """The fit stages that have iterations to run."""
    return tuple(stage for stage, n in ((1, options.stage1_iterations), (2, options.stage2_iterations)) if n > 0)


def _median_assigned_residual(residuals: np.ndarray, assigned: np.ndarray) -> np.ndarray:
    values = np.where(assigned, residuals, np.nan)
    out = np.full(len(values), np.inf)
    has = assigned.any(1)
    out[has] = row_nanmedian(values[has])
    return out


class Tracker:
    """The per-frame machinery shared by the offline and causal trackers."""

    def __init__(self, fitter, options: TrackOptions | None = None):
        self.fitter = fitter
        self.options = options or TrackOptions()
        self.num_markers = fitter.fl.num_markers
        self.num_landmarks = fitter.fl.num_landmarks
        o, fo = self.options, fitter.options
        self.track_fit = replace(fo, stage1_iterations=o.track_stage1, stage2_iterations=o.track_stage2)
        self.seed_fit = replace(fo, stage1_iterations=o.seed_stage1, stage2_iterations=o.seed_stage2)
        self.refit = replace(fo, stage1_iterations=o.refit_stage1, stage2_iterations=o.refit_stage2)
        rest = fitter.fl(np.zeros(fitter.num_betas)).reshape(-1, 3)
        self.relabelings = relabelings(fitter.fl.body, fitter.fl.layout, rest)
        # Those a re-acquisition tries (seed_frames with a start pose): all until the take's
        # seeds say which the network needs (seed_lanes).
        self.reacquire_relabelings = set(self.relabelings) - {"half_turn"}
        self.side_check = _side_check(fitter.fl.layout, rest[:self.num_markers])
        self.limb_groups = limb_groups(fitter.fl.body, fitter.fl.layout)  # searched for where lost (limb_search)

    # ------------------------------------------------------------------ pieces
    def targets_from(self, points: np.ndarray, assign: np.ndarray) -> np.ndarray:
        """(B, L, 3): assigned observed points at their markers; joints and the rest NaN."""
        batch = len(assign)
        out = np.full((batch, self.num_landmarks, 3), np.nan)
        rows, markers = np.nonzero(assign >= 0)
        out[rows, markers] = points[rows, assign[rows, markers]]
        return out

    def body_markers(self, betas, rot, trans) -> np.ndarray:
        return self.fitter.fl(betas, rot, trans)[:, :self.num_markers]

    def body_gate(self, sigma: np.ndarray) -> np.ndarray:
        """(..., L) fitted sigma -> (..., M) gates for markers predicted by the body."""
        o = self.options
        s = np.nan_to_num(sigma[..., :self.num_markers], nan=0.0)
        return np.clip(o.gate_sigmas * s, o.gate_body, o.gate_body_max)

    def associate_batch(self, predicted, gates, points, frames: Frames, idx):
        frames.visible[idx] = np.isfinite(points).all(-1).sum(-1)
        for k, f in enumerate(idx):
            a = associate(predicted[k], points[k], gates[k])
            frames.assign[f], frames.conf[f], frames.dist[f] = a.point_of_marker, a.confidence, a.distance

    def fit_assigned(self, points, frames: Frames, idx, betas, init, options, sigma_seed=None):
        """Fit the body to each frame's assigned points (chunked); store pose, sigma, body markers."""
        chunk = self.options.chunk
        for start in range(0, len(idx), chunk):
            sl = slice(start, start + chunk)
            rows = idx[sl]
            targets = self.targets_from(points[sl], frames.assign[rows])
            with warnings.catch_warnings():  # a frame with no assigned marker: NaN medians, kept as lost
                warnings.simplefilter("ignore", RuntimeWarning)
                fit = self.fitter.fit(targets, betas=betas, init=None if init is None else (init[0][sl], init[1][sl]),
                                      options=options, sigma_seed=None if sigma_seed is None else sigma_seed[sl],
                                      stages=_stages(options))
            frames.rot[rows], frames.trans[rows], frames.sigma[rows] = fit.rot_local, fit.trans, fit.sigma
            # The fit's own forward pass at its solution: what body_markers(betas, rot, trans) computes
            # again for the same shape (the fit holds ``betas`` fixed), pose and translation.
            frames.body[rows] = fit.landmarks[:, :self.num_markers]
            assigned = frames.assign[rows] >= 0
            marker_residual = fit.residuals[:, :self.num_markers]
            frames.marker_residual[rows] = np.where(assigned, marker_residual, np.nan)
            frames.residual[rows] = _median_assigned_residual(marker_residual, assigned)
            frames.done[rows] = True

    def predict(self, observed_prev, observed_prev2, body_prev, body_prev2, offset):
        """Predicted markers (B, M, 3) and gates (B, M) for the next frame of B tracks.

        observed_prev / observed_prev2: the assigned observed markers one and two frames back
        (B, M, 3), NaN unassigned; body_prev / body_prev2: the fitted body's markers then (prev2
        NaN at a track's first step); offset: each marker's smoothed observed-minus-body offset.
        Every marker is predicted at its body site plus its offset, moved by the body's motion at
        the site; with ``trajectory_weight`` > 0 a marker seen in the last frame mixes in its own
        constant-velocity trajectory."""
        o = self.options
        body_motion = np.nan_to_num(body_prev - body_prev2)
        own_motion = observed_prev - observed_prev2
        has_own = np.isfinite(own_motion).all(-1)
        motion = np.where(has_own[..., None], np.nan_to_num(own_motion), body_motion)
        seen = np.isfinite(observed_prev).all(-1)
        from_body = body_prev + np.nan_to_num(offset) + body_motion
        w = o.trajectory_weight
        trajectory = np.nan_to_num(observed_prev) + motion
        predicted = np.where(seen[..., None], w * trajectory + (1 - w) * from_body, from_body)
        gates = np.where(seen, o.gate_tracked, o.gate_body)
        return predicted, gates

    def score(self, frames: Frames, idx=slice(None)) -> np.ndarray:
        """Points the fitted body explains, less its pose's implausibility in markers (see
        ``seed.PLAUSIBLE_POSE_ENERGY``): a body that explains the points only by a pose no one
        takes (legs crossed through each other, a pelvis turned against the chest) loses to one
        that explains them as well with a plausible pose."""
        # The energy is computed here, for the frames compared, not on every fitted frame: a live
        # step compares nothing (and pays nothing) until a re-acquired body competes with it.
        return frames.score(self.options.explained_radius, idx) - implausibility(pose_energy(self.fitter,
                                                                                              frames.rot[idx]))

    def holds(self, frames: Frames, idx, typical: int) -> np.ndarray:
        """Tracking holds a frame that assigned most of the markers it could (the take's typical
        count, or fewer where fewer points were recorded) with a low residual. Counted on
        assignments, not on the explained score, so that shifted or noisy points (which the
        score does not count) do not send a well-tracked frame back to the network."""
        o = self.options
        expected = np.minimum(typical, frames.visible[idx])
        return (frames.count(idx) >= o.hold_fraction * expected) & (frames.residual[idx] <= o.hold_residual)


def track_take(points: np.ndarray, usable: np.ndarray, fps: float, tracker: Tracker, network, betas=None,
               progress=None, cancel=None, shape_frames: int = 40) -> TrackResult:
    """Label every usable frame of ``points`` (F, N, 3). ``network(frame_indices) -> (targets
    (B, L, 3), sigma (B, L) or None)`` runs the landmark model on those frames; ``betas``: a known
    shape, else one is fitted to the seed candidates' network landmarks."""
    o = tracker.options
    fitter = tracker.fitter
    num_frames = len(points)
    timings = {"network_s": 0.0, "seed_s": 0.0, "track_s": 0.0, "repair_s": 0.0}
    frames = Frames(num_frames, tracker.num_markers, tracker.num_landmarks, fitter.body.num_joints)
    run_network = _TimedNetwork(network, timings)

    lanes = lane_bounds(usable, fps, o)
    if not lanes:
        return _result(frames, np.zeros(fitter.body.num_betas) if betas is None else betas, 0, 0, timings,
                       o.explained_radius)

    # ------------------------------------------------------------ seeds
    started = time.perf_counter()
    frames, seeds, betas, typical = seed_lanes(tracker, points, usable, fps, lanes, run_network, betas, shape_frames)
    timings["seed_s"] = time.perf_counter() - started - timings["network_s"]

    # ------------------------------------------------------------ every gap between seeds, both ways
    # Each gap is tracked forward from the seed before it and backward from the seed after it,
    # each pass on its own (the forward results in ``passes``' first num_frames rows, the backward
    # in the rest), and the gap is then decided over its whole length: forward up to one frame,
    # backward from there on, the frame chosen so that the two explain the most points over the
    # gap. A frame-by-frame choice, with each pass going on from the frame's better result, let a
    # near tie at one frame hand a wrong limb labeling to both passes (HDM05: the right foot's
    # markers shifted one along it for 2.2 s, both passes wrong, forward right up to the frame it
    # took the backward pass's result).
    started = time.perf_counter()
    passes = Frames(2 * num_frames, tracker.num_markers, tracker.num_landmarks, fitter.body.num_joints)
    passes.copy_rows(frames, seeds)
    passes.copy_rows(frames, seeds + num_frames, seeds)
    tracks, gaps = [], []
    bounds = [-1] + seeds.tolist() + [num_frames]
    for k in range(len(bounds) - 1):
        left, right = bounds[k], bounds[k + 1]
        span = np.arange(left + 1, right)
        span = span[usable[span]]
        gaps.append((left, right, span))
        if left >= 0:
            tracks.append((left, span, TRACK_FORWARD, 0))
        if right < num_frames:
            tracks.append((right, span[::-1], TRACK_BACKWARD, num_frames))
    interval = max(1, int(round(o.reacquire_interval_s * fps)))
    _run_tracks(tracker, points, passes, tracks, betas, typical, run_network, progress, cancel,
                total=2 * int(usable.sum()), interval=interval)
    for left, right, span in gaps:
        if len(span):
            frames.copy_rows(passes, span, _decide_gap(tracker, passes, span, left >= 0, right < num_frames,
                                                       num_frames))
    timings["track_s"] = time.perf_counter() - started

    # ------------------------------------------------------------ repair the runs that did not hold
    started = time.perf_counter()
    holds = _repair_runs(tracker, points, frames, usable, betas, typical, run_network, cancel, interval)
    timings["repair_s"] = time.perf_counter() - started
    return _result(frames, betas, typical, run_network.frames, timings, o.explained_radius, holds)


class _TimedNetwork:
    """``network(idx) -> (targets, sigma)`` that counts the frames it ran on and its time
    (``timings["network_s"]``)."""

    def __init__(self, network, timings: dict):
        self.network, self.timings, self.frames = network, timings, 0

    def __call__(self, idx):
        t0 = time.perf_counter()
        targets, sigma = self.network(idx)
        self.frames += len(idx)
        self.timings["network_s"] += time.perf_counter() - t0
        return targets, sigma


def _decide_gap(tracker: Tracker, passes: Frames, span: np.ndarray, has_forward: bool, has_backward: bool,
                offset: int) -> np.ndarray:
    """The rows of ``passes`` that label the gap ``span`` (its frames in order): the forward pass
    (rows ``span``) up to a frame and the backward pass (rows ``span + offset``) from it on, at the
    frame where the two together score most over the gap (``Tracker.score``: points explained,
    less the pose's implausibility). A frame a pass did not reach (it was cancelled) scores
    nothing there."""
    forward, backward = span, span + offset
    if not has_backward:
        return forward
    if not has_forward:
        return backward
    unreached = -1e9  # finite, so that the sums over the gap stay comparable
    f = np.where(passes.done[forward], tracker.score(passes, forward), unreached)
    b = np.where(passes.done[backward], tracker.score(passes, backward), unreached)
    # total[k]: forward on the first k frames, backward on the rest (k = 0 ... len(span)).
    total = np.concatenate([[0.0], np.cumsum(f)]) + np.concatenate([np.cumsum(b[::-1])[::-1], [0.0]])
    switch = int(np.argmax(total))
    return np.concatenate([forward[:switch], backward[switch:]])


def _repair_runs(tracker: Tracker, points, frames: Frames, usable, betas, typical, run_network, cancel,
                 interval: int) -> np.ndarray:
    """Every run of frames that did not hold is tracked again from the nearest frame that held on
    each side (backward from the frame after the run, forward from the frame before it); each
    frame keeps the pass that labeled it best. Marks the frames that still do not hold lost;
    returns (F,) holds."""
    num_frames = len(points)
    holds = np.zeros(num_frames, dtype=bool)
    done = np.flatnonzero(frames.done)
    holds[done] = tracker.holds(frames, done, typical)
    repair_tracks = []
    bad = frames.done & ~holds
    for run_start, run_stop in _runs(bad):
        after = run_stop if run_stop < num_frames and holds[run_stop] else None
        before = run_start - 1 if run_start > 0 and holds[run_start - 1] else None
        span = np.arange(run_start, run_stop)
        span = span[usable[span]]
        if after is not None:
            repair_tracks.append((after, span[::-1], TRACK_BACKWARD))
        if before is not None:
            repair_tracks.append((before, span, TRACK_FORWARD))
    if repair_tracks and not (cancel is not None and cancel.is_set()):
        _run_tracks(tracker, points, frames, repair_tracks, betas, typical, run_network, None, cancel, total=0,
                    keep_better=True, interval=interval)
        done = np.flatnonzero(frames.done)
        holds[done] = tracker.holds(frames, done, typical)
    frames.state[frames.done & ~holds & (frames.state != TRACK_SEED)] = TRACK_LOST
    return holds


def relabel_take(points: np.ndarray, usable: np.ndarray, fps: float, tracker: Tracker, network,
                 previous: TrackResult, betas, progress=None, cancel=None) -> TrackResult:
    """Label the take again from an earlier labeling's bodies: after a subject calibration the
    frames are the same and the placement better, so each frame's own earlier body is a closer
    prediction than any from the frame before it, and every frame is relabeled at once (chunks
    of ``chunk``: associate to the body, one tracking fit step, ``relabel_rounds`` times) instead
    of tracked one after another. Runs that then do not hold are repaired by tracking, as in
    ``track_take``. For a placement that changed at a few markers (a marker found away from its
    site): it keeps the earlier labeling's mistakes elsewhere, so a calibration pass tracks afresh."""
    o = tracker.options
    num_frames = len(points)
    timings = {"network_s": 0.0, "relabel_s": 0.0, "repair_s": 0.0}
    run_network = _TimedNetwork(network, timings)

    started = time.perf_counter()
    betas = np.asarray(betas, dtype=np.float64)
    frames = Frames(num_frames, tracker.num_markers, tracker.num_landmarks, tracker.fitter.body.num_joints)
    rows = np.flatnonzero(usable[:len(previous.state)] & (previous.state != TRACK_UNUSABLE))
    frames.state[rows] = previous.state[rows]
    for start in range(0, len(rows), o.chunk):
        chunk = rows[start:start + o.chunk]
        rot, trans, sigma = previous.rot[chunk], previous.trans[chunk], previous.sigma[chunk]
        for _ in range(o.relabel_rounds):
            gates = tracker.body_gate(sigma)
            tracker.associate_batch(tracker.body_markers(betas, rot, trans), gates, points[chunk], frames, chunk)
            tracker.fit_assigned(points[chunk], frames, chunk, betas, (rot, trans), tracker.track_fit)
            rot, trans, sigma = frames.rot[chunk], frames.trans[chunk], frames.sigma[chunk]
        if progress is not None:
            progress(min(start + o.chunk, len(rows)), len(rows))
        if cancel is not None and cancel.is_set():
            break
    timings["relabel_s"] = time.perf_counter() - started
    typical = previous.typical_count
    started = time.perf_counter()
    interval = max(1, int(round(o.reacquire_interval_s * fps)))
    holds = _repair_runs(tracker, points, frames, usable, betas, typical, run_network, cancel, interval)
    timings["repair_s"] = time.perf_counter() - started
    return _result(frames, betas, typical, run_network.frames, timings, o.explained_radius, holds)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


@dataclass
class TrackState:
    """What a track carries from frame to frame (B tracks)."""

    observed: np.ndarray  # (B, M, 3) the last frame's assigned observed markers, NaN unassigned
    observed_before: np.ndarray  # (B, M, 3) the frame before that's
    body: np.ndarray  # (B, M, 3) the last frame's fitted body markers
    body_before: np.ndarray  # (B, M, 3)
    offset: np.ndarray  # (B, M, 3) each marker's last seen observed-minus-body offset
    rot: np.ndarray  # (B, J, 3, 3)
    trans: np.ndarray  # (B, 3)
    sigma: np.ndarray  # (B, L)
    offset_smoothing: float = 1.0  # weight of the newest offset (1: the last seen offset)

    def take(self, rows) -> "TrackState":
        return TrackState(*(getattr(self, f)[rows] for f in _STATE_ARRAYS), self.offset_smoothing)

    def advance(self, rows, observed_now: np.ndarray, frames: "Frames", frame_rows) -> None:
        """Rows ``rows`` moved on to ``frames``' rows ``frame_rows`` (their result is there)."""
        seen = np.isfinite(observed_now).all(-1)
        body_now = frames.body[frame_rows]
        a = self.offset_smoothing
        new = observed_now - body_now
        old = self.offset[rows]
        blended = np.where(np.isfinite(old), (1 - a) * old + a * new, new)
        self.offset[rows] = np.where(seen[..., None], blended, old)
        self.observed_before[rows], self.observed[rows] = self.observed[rows], observed_now
        self.body_before[rows], self.body[rows] = self.body[rows], body_now
        self.rot[rows], self.trans[rows], self.sigma[rows] = frames.rot[frame_rows], frames.trans[frame_rows], \
            frames.sigma[frame_rows]


_STATE_ARRAYS = ("observed", "observed_before", "body", "body_before", "offset", "rot", "trans", "sigma")


def start_state(points, frames: "Frames", rows, offset_smoothing: float = 1.0) -> TrackState:
    """Tracks starting from ``frames``' rows (solved frames, e.g. seeds) with their points."""
    observed = observed_markers(points, frames.assign[rows])
    nan = np.full_like(observed, np.nan)
    return TrackState(observed, nan.copy(), frames.body[rows].copy(), nan.copy(), observed - frames.body[rows],
                      frames.rot[rows].copy(), frames.trans[rows].copy(), frames.sigma[rows].copy(), offset_smoothing)


def _side_check(layout, rest_markers: np.ndarray):
    """The network's left/right self-check for ``layout`` (core.infer.selfcheck), or None for a
    layout it cannot read a torso frame from (then every relabeling is tried)."""
    from ..infer.selfcheck import LimbSideCheck

    try:
        return LimbSideCheck(layout.landmark_labels, layout.num_markers, rest_markers)
    except ValueError:
        return None


def needs_network(tracker: Tracker, out: Frames, typical: int) -> np.ndarray:
    """(B,) the frames that ask the network again: tracking lost hold, or markers and recorded
    points are both left over (a limb lost at a take's start, the network's bad T-pose, leaves
    its markers unassigned while the frame still holds on the rest)."""
    count = out.count()
    incomplete = np.minimum(out.visible - count, tracker.num_markers - count) >= tracker.options.incomplete_markers
    return ~tracker.holds(out, np.arange(len(count)), typical) | incomplete


def _step(tracker: Tracker, points_now: np.ndarray, state: TrackState, betas, typical, run_network, names,
          may_reacquire: np.ndarray | None = None) -> "Frames":
    """One frame for each of B tracks: predict -> associate -> fit -> (re-acquire where lost).
    ``points_now`` (B, N, 3); ``run_network(rows) -> (targets, sigma)`` for rows of this batch.
    Returns the B frames' results."""
    num_markers = tracker.num_markers
    batch = len(points_now)
    predicted, gates = tracker.predict(state.observed, state.observed_before, state.body, state.body_before,
                                       state.offset)
    sigma_gates = tracker.body_gate(state.sigma)
    gates = np.where(gates > tracker.options.gate_tracked, np.maximum(gates, sigma_gates), gates)
    out = Frames(batch, num_markers, tracker.num_landmarks, state.rot.shape[1])
    out.state = np.asarray(names, dtype=object).copy()
    local = np.arange(batch)
    tracker.associate_batch(predicted, gates, points_now, out, local)
    tracker.fit_assigned(points_now, out, local, betas, (state.rot, state.trans), tracker.track_fit)
    # the markers the track assigned in its two frames before (observed: NaN where unassigned)
    seen_before = tuple(np.isfinite(observed).all(-1) for observed in (state.observed, state.observed_before))
    recover_lost_limbs(tracker, points_now, out, betas, seen_before)
    lost_mask = needs_network(tracker, out, typical)
    if may_reacquire is not None:
        lost_mask &= may_reacquire
    out.tried = lost_mask & (run_network is not None)
    lost = np.flatnonzero(lost_mask)
    if len(lost) and run_network is not None:  # re-acquire: the network, then seed-style association
        targets, sigma = run_network(lost)
        retry = Frames(len(lost), num_markers, tracker.num_landmarks, state.rot.shape[1], TRACK_REACQUIRED)
        seed_frames(tracker, points_now[lost], targets, sigma, betas, retry, np.arange(len(lost)),
                            init=None if tracker.options.reacquire_cold else (state.rot[lost], state.trans[lost]))
        better = tracker.score(retry) > tracker.score(out, lost)
        out.copy_rows(retry, lost[better], np.flatnonzero(better))
    return out


def _run_tracks(tracker: Tracker, points, frames: Frames, tracks, betas, typical, run_network, progress, cancel,
                total: int, keep_better: bool = False, interval: int = 1):
    """Step every track one frame at a time, all tracks together. A track: (start frame, the
    frames it visits in order, state name[, row offset: it reads and writes ``frames``' rows
    frame + offset, e.g. a pass kept apart from another over the same frames]). ``keep_better``:
    a frame already labeled keeps its old result unless the new one explains more markers
    (another pass over it)."""
    offsets = np.array([t[3] if len(t) > 3 else 0 for t in tracks], dtype=np.int64)
    starts = np.array([t[0] for t in tracks], dtype=np.int64)
    state = start_state(points[starts], frames, starts + offsets, tracker.options.offset_smoothing)
    steps = max((len(t[1]) for t in tracks), default=0)
    cooldown = np.zeros(len(tracks), dtype=np.int64)  # frames until a track may ask the network again
    done_count = 0
    for step in range(steps):
        active = np.array([k for k, t in enumerate(tracks) if step < len(t[1])], dtype=np.int64)
        idx = np.array([tracks[k][1][step] for k in active], dtype=np.int64)
        rows_at = idx + offsets[active]
        names = [tracks[k][2] for k in active]
        may = cooldown[active] <= 0
        out = _step(tracker, points[idx], state.take(active), betas, typical, lambda rows: run_network(idx[rows]), names,
                    may_reacquire=may)
        # A try that did not beat tracking waits ``interval`` frames before the next.
        failed = out.tried & (out.state != TRACK_REACQUIRED)
        cooldown[active] = np.where(failed, interval, cooldown[active] - 1)
        local = np.arange(len(idx))
        write = np.ones(len(idx), dtype=bool)
        if keep_better:
            old, new = tracker.score(frames, rows_at), tracker.score(out)
            write = ~frames.done[rows_at] | (new > old) | ((new == old) & (out.residual < frames.residual[rows_at]))
        rows = local[write]
        frames.copy_rows(out, rows_at[rows], rows)
        # Each track goes on from the frame's kept result (the other pass's, where that was better).
        observed_now = observed_markers(points[idx], frames.assign[rows_at])
        state.advance(active, observed_now, frames, rows_at)
        if progress is not None and total:
            done_count += len(idx)
            progress(min(done_count, total), total)
        if cancel is not None and cancel.is_set():
            break


def _result(frames: Frames, betas, typical, network_frames, timings, radius: float, holds=None) -> TrackResult:
    holds = np.zeros(len(frames.done), dtype=bool) if holds is None else holds
    return TrackResult(frames.assign, frames.conf, frames.dist, frames.rot, frames.trans, frames.sigma,
                       frames.residual, holds, frames.score(radius), frames.state.astype(str), np.asarray(betas, dtype=np.float64),
                       int(typical), int(network_frames), timings)


TYPICAL_WARMUP_FRAMES = 30
TYPICAL_WINDOW_FRAMES = 600


@dataclass
class CausalFrame:
    """One live frame's labeling and body."""

    point_of_marker: np.ndarray  # (M,) index into the frame's points, -1 unassigned
    confidence: np.ndarray  # (M,)
    rot: np.ndarray  # (J, 3, 3)
    trans: np.ndarray  # (3,)
    sigma: np.ndarray  # (L,)
    body_markers: np.ndarray  # (M, 3) the fitted body's markers (gap fill for unassigned ones)
    state: str  # TRACK_SEED (acquired by the network), TRACK_FORWARD, TRACK_REACQUIRED, TRACK_LOST
    holds: bool


class CausalTracker:
    """The tracking step, forward only and one frame at a time: the live path's labeler.

        tracker = CausalTracker(Tracker(fitter), betas, network=lambda pts: (targets, sigma))
        frame = tracker.step(points)          # (N, 3) observed points, NaN rows ignored

    The first frame, and any frame after tracking lost hold, is acquired through ``network``
    (one frame's cloud -> landmark targets (1, L, 3) and sigma (1, L) or None); the others are
    predicted from the frames before them. ``typical``: the number of markers a frame of this
    subject assigns (learned as it runs when not given, see ``typical``); ``fps``: the stream's
    rate (paces re-acquisition tries).

    ``acquirer`` (a ``core.stream.acquire.BackgroundAcquirer``): re-acquisition runs in its
    worker process instead of inside ``step``; a tracked frame never waits for it. A tracked
    frame that needs the network sends its cloud and goes on tracked; when the answer comes, the
    seeded body (tracked by the worker through the clouds sent meanwhile) is carried to the frame
    at hand by one tracking step and replaces the track only where it explains that frame better.
    A frame with no track (the first, one after a gap in the stream) and any frame before the
    worker is ready (it loads the model) are acquired inline: there is no track to keep in time."""

    def __init__(self, tracker: Tracker, betas, network=None, typical: int | None = None, fps: float = 120.0,
                 acquirer=None):
        self.tracker, self.network, self.acquirer = tracker, network, acquirer
        self._requested_points = None  # the cloud the acquirer is seeding
        self.betas = np.asarray(betas, dtype=np.float64)
        self.fixed_typical = typical
        self.state: TrackState | None = None
        self.counts: list[int] = []  # assigned markers of every solved frame
        self.interval = max(1, int(round(tracker.options.reacquire_interval_s * fps)))
        self.cooldown = 0

    @property
    def typical(self) -> int:
        if self.fixed_typical is not None:
            return self.fixed_typical
        # Until enough frames are seen, expect every layout marker (min'ed with what a frame
        # records): a wrong start then fails to hold and is re-acquired, where a typical learned
        # from its own frames would keep it. Then the 90th percentile of recent frames' counts
        # (a marker set smaller than the layout's is not held to the layout).
        if len(self.counts) < TYPICAL_WARMUP_FRAMES:
            return self.tracker.num_markers
        return max(1, int(np.percentile(self.counts[-TYPICAL_WINDOW_FRAMES:], 90)))

    def reset(self) -> None:
        self.state = None

    def _acquire(self, points: np.ndarray) -> "Frames":
        tracker = self.tracker
        out = Frames(1, tracker.num_markers, tracker.num_landmarks, tracker.fitter.body.num_joints, TRACK_SEED)
        if self.network is None:
            return out
        targets, sigma = self.network(points)
        seed_frames(tracker, points[None], targets, sigma, self.betas, out, np.arange(1))
        return out

    def close(self) -> None:
        """Stop the background acquirer's worker, if any."""
        if self.acquirer is not None:
            self.acquirer.close()

    def _request(self, points: np.ndarray, out: "Frames | None") -> None:
        self.acquirer.submit(points, None if out is None else (out.rot[0], out.trans[0]), self.typical)

    def _collect(self, points: np.ndarray, name: str) -> "Frames | None":
        """The acquirer's answer, if one came, carried to ``points`` by one tracking step from the
        newest frame the worker reached (it tracks the seeded body through the clouds forwarded
        while it worked, so the step spans a frame or two, not the whole acquisition)."""
        answer = self.acquirer.poll()
        if answer is None:
            self.acquirer.forward(points)
            return None
        out, _, state, _ = answer
        if not out.done[0]:
            return None
        carried = _step(self.tracker, points[None], state, self.betas, self.typical, None, [name])
        return carried if carried.done[0] else None

    def _background_step(self, points: np.ndarray) -> tuple["Frames", bool]:
        """A tracked frame with a background acquirer: (this frame's result, whether it starts a
        new track: the acquirer's answer, carried here, explained it better)."""
        tracker = self.tracker
        out = _step(tracker, points[None], self.state, self.betas, self.typical, None, [TRACK_FORWARD])
        carried = self._collect(points, TRACK_REACQUIRED)
        if carried is not None and tracker.score(carried)[0] > tracker.score(out)[0]:
            return carried, True
        if self.cooldown <= 0 and bool(needs_network(tracker, out, self.typical)[0]):
            self._request(points, out)
            self.cooldown = self.interval
        else:
            self.cooldown -= 1
        return out, False

    def step(self, points) -> CausalFrame:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        tracker = self.tracker
        if self.acquirer is not None and getattr(self.acquirer, "dead", False):
            self.acquirer = None  # its worker is gone (reported in its errors): acquire inline
        if self.acquirer is not None and not self.acquirer.ready:
            self.acquirer.poll()  # until its worker has loaded the model, acquire inline (as without it)
        if self.acquirer is not None and self.acquirer.ready and self.state is not None:
            out, restart = self._background_step(points)
            if restart:
                self.state = None
        elif self.state is None:
            out = self._acquire(points)
        else:
            network = None if self.network is None else (lambda rows: self.network(points))
            may = np.array([self.cooldown <= 0])
            out = _step(tracker, points[None], self.state, self.betas, self.typical, network, [TRACK_FORWARD],
                        may_reacquire=may)
            failed = bool(out.tried[0]) and out.state[0] != TRACK_REACQUIRED
            self.cooldown = self.interval if failed else self.cooldown - 1
        count = int(out.count()[0])
        holds = bool(tracker.holds(out, np.arange(1), self.typical)[0]) if out.done[0] else False
        if out.done[0]:
            self.counts.append(count)
        if not out.done[0]:
            self.state = None
        elif self.state is None:
            self.state = start_state(points[None], out, np.arange(1), tracker.options.offset_smoothing)
        else:
            self.state.advance(np.arange(1), observed_markers(points[None], out.assign), out, np.arange(1))
        state = str(out.state[0]) if out.done[0] else TRACK_UNUSABLE
        if out.done[0] and not holds and state != TRACK_SEED:
            state = TRACK_LOST
        return CausalFrame(out.assign[0].copy(), out.conf[0].copy(), out.rot[0].copy(), out.trans[0].copy(),
                           out.sigma[0].copy(), out.body[0].copy(), state, holds)
