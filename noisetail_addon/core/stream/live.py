"""Real-time solve: a receiver thread feeds a bounded newest-wins queue; a solver thread takes
the newest frame, tracks it (``core.track.CausalTracker``: association + a warm noise-aware fit
step; the landmark network acquires the first frame and re-acquires when tracking loses hold),
optionally smooths the pose (One-Euro) and publishes it with its capture timestamp.

    solver = LiveSolver("qtm:192.168.1.20", tracker_factory=default_tracker_factory()).start()
    pose = solver.latest          # the newest LivePose or None; never blocks
    print(status_line(solver.stats()))
    solver.stop()                 # joins both threads, releases the socket

Nothing here blocks the receiver (the queue drops the oldest frame when the solver is behind)
or the reader of ``latest`` (one attribute swap; a LivePose is never changed after it is
published). The tracker (model, body, prior) is built on the solver thread, so starting
returns at once.

Time budget: each tracked frame gets ``k`` warm noise-aware iterations (1 <= k <=
``max_iterations``), k raised while k + 1 of them fit in ``budget_ms`` (default: the source's
frame period) and lowered when k overrun it. What does not fit is skipped by the newest-wins
queue rather than queued up (latency stays one solve, not a growing backlog).
After a stall (a re-acquisition takes ~150-250 ms on two busy cores) the newest frame can be
20+ frames past the last solved one, too far for the tracker's constant-velocity prediction;
the loop then solves a few frames ``bridge_step_s`` apart (from the queue) up to the newest
instead of jumping, so one stall does not cascade into re-acquisition after re-acquisition.
Re-acquisition: besides the tracker's own (every frame that does not hold gets a network
retry: in a background process by default, ``core.stream.acquire``, so the loop never stalls on
it), the tracker is reset -- so the next frame is acquired from scratch -- after
``reacquire_after_lost`` consecutive lost frames (inline acquisition only), after a gap of
``reacquire_after_gap_s`` in the capture clock (the subject may have moved anywhere) and when
the sender restarts.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections import Counter, deque
from dataclasses import dataclass, replace

import numpy as np

from ..rotations import matrix_to_axis_angle
from .blas import set_blas_threads
from .frames import CLOCK_UNIX, CloudFrame
from .one_euro import PoseSmoother
from .receiver import FrameQueue, Receiver

TRACKED_STATES = ("forward",)
MAX_RETIME = 4.0
ACQUIRED_STATES = ("seed", "reacquired")


@dataclass
class LiveOptions:
    queue_size: int = 32                 # frames the receiver holds for the solver (newest wins past it)
    bridge_step_s: float = 0.025         # after a stall, bridge the gap with frames this far apart ...
    bridge_frames: int = 4               # ... at most this many (1: strict newest-wins)
    budget_ms: float | None = None       # per frame; None: the source's frame period (8.3 ms until known)
    max_iterations: int = 2              # warm noise-aware iterations per tracked frame, at most
    smoothing: bool = False              # One-Euro on the published pose
    min_cutoff: float = 1.5              # Hz
    beta: float = 0.3
    silent_after_s: float = 0.5          # no frame for this long: the source shows as silent
    reacquire_after_lost: int = 5        # consecutive lost frames -> reset the tracker
    reacquire_after_gap_s: float = 1.0   # a capture-clock gap this long -> reset the tracker
    blas_threads: int | None = 1         # OpenBLAS threads while the solver runs (None: leave as is)
    record_poses: bool = False           # keep every published pose (for baking an action)
    window: int = 600                    # poses in the rolling status figures
    history: int = 1_000_000             # latencies kept for ``summary`` (benchmarks)


@dataclass(frozen=True)
class LivePose:
    index: int                 # the solver's count of published poses
    sequence: int              # the source frame's sequence number
    capture_time: float        # seconds, on ``clock``
    clock: str
    received: float            # perf_counter when the frame arrived
    ready: float               # perf_counter when this pose was ready
    latency_s: float           # capture -> pose ready (Unix-clock sources), else arrival -> pose ready
    solve_s: float             # the tracker step (+ smoothing)
    rot: np.ndarray            # (J, 3, 3) local rotations, SMPL joint order, core axes
    poses: np.ndarray          # (J, 3) the same as axis-angle
    trans: np.ndarray          # (3,)
    points: np.ndarray         # (N, 3) the frame's raw points (core axes)
    body_markers: np.ndarray   # (M, 3) the fitted body's layout markers
    point_of_marker: np.ndarray
    state: str                 # the tracker's state: seed / forward / reacquired / lost
    holds: bool
    iterations: int


# Acquisition budget for live use: the tracking solve's seed (a cold fit from the network's
# landmarks, then associate -> refit rounds, from two facing hypotheses) with fewer iterations.
# Measured on the example take (20 acquisitions, each followed by 20 tracked frames): 149 ms per
# acquisition instead of 236 ms on a busy machine (87 vs 151 ms with the two-start seed of an
# earlier tracker), every seed held and every following frame tracked with both.
# A re-acquisition stalls the solver, and a stall is what loses the next frames; so it pays.
LIVE_SEED = {"seed_stage1": 12, "seed_stage2": 6, "seed_rounds": 2, "refit_stage1": 2, "refit_stage2": 3}


def live_track_options(tracker) -> None:
    """Give a CausalTracker's step the live acquisition budget (``LIVE_SEED``), in place."""
    from ..track import Tracker

    inner = tracker.tracker
    tracker.tracker = Tracker(inner.fitter, replace(inner.options, **LIVE_SEED))


def default_tracker_factory(model_path=None, body=None, layout=None, betas=None, fast_acquire: bool = True,
                            background_acquire: bool = True):
    """A factory building ``core.pipeline.live_tracker`` with the shipped (or given) model.
    ``background_acquire``: (re-)acquisition runs in a worker process
    (``core.stream.acquire``), so the real-time step never waits for the network and its seed
    fits; off: inline, as the offline solve does."""

    def build():
        from ..pipeline import live_tracker, open_landmark_model

        tracker = live_tracker(open_landmark_model(model_path), body=body, layout=layout, betas=betas)
        if fast_acquire:
            live_track_options(tracker)
        if background_acquire:
            attach_background_acquirer(tracker, model_path, LIVE_SEED if fast_acquire else {})
        return tracker

    return build


def attach_background_acquirer(tracker, model_path=None, track_options: dict | None = None) -> None:
    """Give a CausalTracker a ``BackgroundAcquirer`` building the same tracker (its body, layout,
    shape and ``track_options``) in its worker process, in place."""
    from .acquire import AcquireSpec, BackgroundAcquirer

    landmarks = tracker.tracker.fitter.fl
    tracker.acquirer = BackgroundAcquirer(AcquireSpec(
        model_path=None if model_path is None else str(model_path), body=landmarks.body.source_path or None,
        layout=landmarks.layout, betas=np.array(tracker.betas), track_options=dict(track_options or {})))


def _percentiles(values) -> dict:
    if len(values) == 0:
        return {"median": None, "p95": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=np.float64) * 1e3
    return {"median": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


class LiveSolver:
    def __init__(self, source, tracker=None, tracker_factory=None, options: LiveOptions | None = None,
                 recorder=None, receiver: Receiver | None = None):
        if (tracker is None) == (tracker_factory is None):
            raise ValueError("give a tracker or a tracker_factory")
        self.options = options or LiveOptions()
        self.queue = FrameQueue(self.options.queue_size) if receiver is None else receiver.queue
        self.receiver = receiver or Receiver(source, self.queue, recorder=recorder)
        self.tracker = tracker
        self.tracker_factory = tracker_factory
        self.latest: LivePose | None = None
        self.ready = False
        self.error = ""
        self.iterations = 1
        self.poses: list[LivePose] = []
        self.counts: Counter = Counter()     # solved, unusable, errors, resets, acquisitions, states
        self._recent: deque = deque(maxlen=self.options.window)          # (ready, latency, solve)
        self._latency: deque = deque(maxlen=self.options.history)
        self._solve: deque = deque(maxlen=self.options.history)
        self._arrivals: deque = deque(maxlen=64)                         # (perf, frames received)
        self._smoother = PoseSmoother(self.options.min_cutoff, self.options.beta) if self.options.smoothing else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_capture = None
        self._last_sequence_restarts = 0
        self._lost_run = 0
        self._step_cost = None   # EMA seconds per iteration
        self._period = None      # EMA of the capture-clock frame period
        self._times: list[float] = []  # capture times of the tracker's last two frames
        self._state_before, self._last_state, self._last_holds = None, None, False
        self.cpu_s = 0.0
        self.started = None

    # ------------------------------------------------------------------ control
    def start(self) -> "LiveSolver":
        self._stop.clear()
        self.started = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="NoiseTail live solver", daemon=True)
        self._thread.start()
        self.receiver.start()
        return self

    def stop(self, timeout: float = 3.0) -> None:
        self._stop.set()
        self.receiver.stop(timeout)
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        cpu0 = time.thread_time()
        previous_blas = set_blas_threads(self.options.blas_threads) if self.options.blas_threads else []
        try:
            if self.tracker is None:
                self.tracker = self.tracker_factory()
            self._base_fit = self.tracker.tracker.track_fit
            self.ready = True
            while not self._stop.is_set():
                frames = self.queue.drain(timeout=0.1)
                if frames:
                    picks = self._pick(frames)
                    self.queue.skipped += len(frames) - len(picks)
                    for i, frame in enumerate(picks):
                        self._solve_frame(frame, publish=i == len(picks) - 1)
                self.cpu_s = time.thread_time() - cpu0
        except Exception as exc:  # noqa: BLE001 - the loop's owner reads .error; nothing is raised into it
            self.error = f"{type(exc).__name__}: {exc}"
            self.error_traceback = traceback.format_exc()
        finally:
            if previous_blas:
                set_blas_threads(max(previous_blas))
            close = getattr(self.tracker, "close", None)
            if close is not None:
                close()  # the background acquirer's worker process, if any
            self.cpu_s = time.thread_time() - cpu0

    def _pick(self, frames: list[CloudFrame]) -> list[CloudFrame]:
        """Newest wins; but while tracking, a gap longer than ``bridge_step_s`` since the last
        solved frame (the solver stalled: a re-acquisition) is bridged with frames
        ``bridge_step_s`` apart ending at the newest, at most ``bridge_frames`` of them, so the
        tracker's next prediction spans one short step instead of the whole stall."""
        newest = frames[-1]
        o = self.options
        if self.tracker.state is None or self._last_capture is None or o.bridge_frames <= 1 \
                or not self._last_holds:
            return [newest]  # bridging a lost track would only multiply re-acquisitions
        if newest.capture_time - self._last_capture <= o.bridge_step_s * 1.5:
            return [newest]
        picks, next_time = [newest], newest.capture_time - o.bridge_step_s
        for frame in reversed(frames[:-1]):
            if len(picks) >= o.bridge_frames or frame.capture_time <= self._last_capture + 0.5 * o.bridge_step_s:
                break
            if frame.capture_time <= next_time:
                picks.append(frame)
                next_time = frame.capture_time - o.bridge_step_s
        self.counts["bridged"] += len(picks) - 1
        return picks[::-1]

    def _maybe_reset(self, frame: CloudFrame) -> None:
        o = self.options
        reason = None
        restarts = self.receiver.stats.restarts
        if restarts != self._last_sequence_restarts:
            self._last_sequence_restarts = restarts
            reason = "restart"
        elif self._last_capture is not None:
            gap = frame.capture_time - self._last_capture
            if gap < 0 or gap > o.reacquire_after_gap_s:
                reason = "gap"
        background = getattr(self.tracker, "acquirer", None) is not None
        # A background acquirer re-acquires a lost track from its pose and from a cold start (its
        # seeds include the rest pose aligned to the network) without stalling; a reset would
        # acquire the next frame inline, the stall the worker is there to avoid.
        if self._lost_run >= o.reacquire_after_lost and not background:
            reason = "lost"
        if reason is not None and self.tracker.state is not None:
            self.tracker.reset()
            self.counts["resets"] += 1
            self.counts[f"reset_{reason}"] += 1
            self._lost_run = 0
            self._times = []
            if self._smoother is not None:
                self._smoother.reset()

    def _solve_frame(self, frame: CloudFrame, publish: bool = True) -> None:
        """Track one frame; ``publish``: make it the newest pose (bridging frames before the
        newest are solved for the track's sake and recorded, not shown)."""
        o = self.options
        if self._last_capture is not None and frame.capture_time > self._last_capture:
            step = frame.capture_time - self._last_capture
            if step < 0.2:
                self._period = step if self._period is None else 0.95 * self._period + 0.05 * step
        self._maybe_reset(frame)
        self._last_capture = frame.capture_time
        if frame.num_visible < self.tracker.tracker.options.min_points:
            self.counts["unusable"] += 1
            return
        started = time.perf_counter()
        self._retime(frame.capture_time)
        try:
            out = self.tracker.step(frame.points)
        except Exception:  # noqa: BLE001 - a frame that breaks the tracker is dropped, the loop goes on
            self.counts["errors"] += 1
            self.tracker.reset()
            return
        if out.state == "unusable":
            self.counts["unusable"] += 1
            self._times = []
            return
        self._times = (self._times + [frame.capture_time])[-2:] if self.tracker.state is not None else []
        rot, trans = out.rot, out.trans
        if self._smoother is not None:
            rot, trans = self._smoother.smooth(rot, trans, frame.capture_time)
        poses = matrix_to_axis_angle(rot)
        ready, ready_unix = time.perf_counter(), time.time()
        solve_s = ready - started
        self._adapt(out.state, solve_s)
        latency = ready_unix - frame.capture_time if frame.clock == CLOCK_UNIX else ready - frame.received
        self.counts["solved"] += 1
        self.counts[f"state_{out.state}"] += 1
        if out.state in ACQUIRED_STATES:
            self.counts["acquisitions"] += 1
        self._lost_run = self._lost_run + 1 if out.state == "lost" else 0
        self._state_before, self._last_state, self._last_holds = self._last_state, out.state, bool(out.holds)
        pose = LivePose(index=self.counts["solved"], sequence=frame.sequence, capture_time=frame.capture_time,
                        clock=frame.clock, received=frame.received, ready=ready, latency_s=latency, solve_s=solve_s,
                        rot=rot, poses=poses, trans=np.asarray(trans, dtype=np.float64), points=frame.points,
                        body_markers=out.body_markers, point_of_marker=out.point_of_marker, state=out.state,
                        holds=out.holds, iterations=self.iterations)
        if o.record_poses:
            self.poses.append(pose)
        if not publish:
            self.counts["bridge_solves"] += 1
            return
        self.counts["published"] += 1
        self.latest = pose
        self._recent.append((ready, latency, solve_s))
        self._latency.append(latency)
        self._solve.append(solve_s)

    def _retime(self, capture_time: float) -> None:
        """Scale the tracker's last motion step to the time this frame is ahead of the last one.

        The causal tracker predicts each marker with constant velocity per *solved frame*
        (previous minus the one before it). Newest-wins skips a varying number of frames, so
        that step is rescaled to ``(t_now - t_prev) / (t_prev - t_prev2)`` of itself; clipped at
        ``MAX_RETIME`` (beyond that constant velocity is no prediction, the gates take over)."""
        state = self.tracker.state
        if state is None:
            return
        continued = self._last_state in TRACKED_STATES or (
            self._last_state == "reacquired" and self._state_before in TRACKED_STATES)
        if not continued:
            # After a lost frame, or a re-acquisition that did not follow a tracked one, the
            # "previous" frame does not belong to this track: no velocity to carry (the tracker
            # would extrapolate the jump between them).
            state.observed_before = np.full_like(state.observed, np.nan)
            state.body_before = np.full_like(state.body, np.nan)
            return
        if len(self._times) < 2:
            return
        t_prev2, t_prev = self._times
        last_step, this_step = t_prev - t_prev2, capture_time - t_prev
        if last_step <= 0 or this_step <= 0:
            return
        ratio = min(this_step / last_step, MAX_RETIME)
        if abs(ratio - 1.0) < 1e-3:
            return
        state.observed_before = state.observed - (state.observed - state.observed_before) * ratio
        state.body_before = state.body - (state.body - state.body_before) * ratio
        self.counts["retimed"] += 1

    def _adapt(self, state: str, solve_s: float) -> None:
        """Warm-fit iterations for the next tracked frame, from this one's cost."""
        if state not in TRACKED_STATES:
            return
        per_iteration = solve_s / self.iterations
        self._step_cost = per_iteration if self._step_cost is None else 0.9 * self._step_cost + 0.1 * per_iteration
        budget = self.budget_s
        k = self.iterations
        if k < self.options.max_iterations and (k + 1) * self._step_cost < 0.6 * budget:
            k += 1
        elif k > 1 and k * self._step_cost > 0.9 * budget:
            k -= 1
        if k != self.iterations:
            self.iterations = k
            self.tracker.tracker.track_fit = replace(self._base_fit, stage2_iterations=k)

    @property
    def budget_s(self) -> float:
        if self.options.budget_ms is not None:
            return self.options.budget_ms * 1e-3
        return self._period if self._period else 1.0 / 120.0

    # ------------------------------------------------------------------ figures
    def recorded_poses(self) -> list[LivePose]:
        return list(self.poses)

    def stats(self) -> dict:
        """Rolling status: rates over the last ``window`` poses, counts since start."""
        now = time.perf_counter()
        rx = self.receiver.stats
        self._arrivals.append((now, rx.frames))
        recent = list(self._recent)
        rate = None
        if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
            rate = (len(recent) - 1) / (recent[-1][0] - recent[0][0])
        if recent and now - recent[-1][0] > 1.0:
            rate = 0.0
        old = next((a for a in self._arrivals if now - a[0] <= 2.0), self._arrivals[0])
        received_hz = (rx.frames - old[1]) / (now - old[0]) if now - old[0] > 0.2 else None
        silent_for = self.receiver.silent_for()
        malformed = dict(self.receiver.malformed)
        if self.error:
            state = "error"
        elif not self.ready:
            state = "starting"
        elif silent_for is None:
            state = "waiting"
        elif silent_for > self.options.silent_after_s:
            state = "silent"
        else:
            latest = self.latest
            state = latest.state if latest is not None else "acquiring"
        return {
            "state": state, "source": self.receiver.source.describe(), "source_status": self.receiver.source.status,
            "error": self.error or rx.error, "received": rx.frames, "received_hz": received_hz,
            "solved": self.counts["solved"], "published": self.counts["published"], "rate_hz": rate,
            "dropped": self.queue.dropped + self.queue.skipped + rx.lost + rx.superseded,
            "queue_dropped": self.queue.dropped, "skipped": self.queue.skipped, "lost": rx.lost,
            "superseded": rx.superseded,
            "out_of_order": rx.out_of_order, "malformed": sum(malformed.values()), "malformed_by_reason": malformed,
            "unusable": self.counts["unusable"], "errors": self.counts["errors"], "resets": self.counts["resets"],
            "acquisitions": self.counts["acquisitions"], "silent_s": silent_for,
            "latency_ms": _percentiles([r[1] for r in recent]), "solve_ms": _percentiles([r[2] for r in recent]),
            "iterations": self.iterations,
        }

    def summary(self) -> dict:
        """Whole-run figures (every pose since start, up to ``history``)."""
        return {"latency_ms": _percentiles(self._latency), "solve_ms": _percentiles(self._solve),
                "states": {k[6:]: v for k, v in self.counts.items() if k.startswith("state_")},
                "counts": {k: v for k, v in self.counts.items() if not k.startswith("state_")}}


def status_line(stats: dict) -> str:
    """One line for a UI: state, solve rate, drops, latency."""
    state = stats["state"]
    if state == "error":
        return f"Error: {stats['error']}"
    if state == "starting":
        return "Starting: loading the model…"
    if state == "waiting":
        detail = stats.get("error") or stats.get("source_status") or ""
        return f"Waiting for {stats['source']}" + (f" ({detail})" if detail else "")
    if state == "silent":
        return f"Source silent for {stats['silent_s']:.1f} s ({stats['received']} frames so far)"
    rate = stats["rate_hz"]
    latency = stats["latency_ms"]
    parts = [state, f"{rate:.0f} Hz" if rate is not None else "- Hz", f"{stats['dropped']} dropped"]
    if latency["median"] is not None:
        parts.append(f"latency {latency['median']:.1f} ms (p99 {latency['p99']:.1f})")
    if stats["malformed"]:
        parts.append(f"{stats['malformed']} malformed")
    return " · ".join(parts)
