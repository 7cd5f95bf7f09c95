"""Re-acquisition off the real-time thread: the landmark network and the seed fits run in a
worker process of their own while the live tracker goes on with the newest frames.

    acquirer = BackgroundAcquirer(AcquireSpec(model_path=None, layout=layout, betas=betas))
    acquirer.submit(points, init=None)      # at most one request in flight; False while busy
    frames = acquirer.poll()                # the seeded frame (a core.track Frames row) or None
    acquirer.close()

A re-acquisition costs a network run and a few body fits from several starts (the seeds'
hypotheses): 100-250 ms on two busy cores, thirty live frames. Run inline it stalls the solve;
run in a thread it still holds the GIL through thousands of small numpy calls and delays the
real-time step by up to the interpreter's switch interval each time. A process has its own
interpreter: the real-time thread only pays for sending one cloud and receiving one frame.
The worker builds its own tracker (model, body, layout, prior) from the ``AcquireSpec``; it never
imports bpy.
"""

from __future__ import annotations

import multiprocessing
import queue
import time
from dataclasses import dataclass, field

import numpy as np

# The worker reports ready after loading the model and building the fitter; requests sent before
# that wait in its queue. ``close`` waits this long for the worker to exit before ending it.
CLOSE_TIMEOUT_S = 3.0
READY_POLL_S = 0.02
# Catching up after a seed: each round tracks the clouds forwarded meanwhile (every
# CATCHUP_STRIDE-th frame: 25 ms at 120 Hz, the live loop's bridging step, which the tracker's
# motion prediction spans), oldest first, at most CATCHUP_STEPS of them; CATCHUP_ROUNDS rounds at
# most, so a worker slower than the stream still answers.
CATCHUP_STRIDE = 3
CATCHUP_STEPS = 8
CATCHUP_ROUNDS = 100
# ... and for at most this long: a worker slower than the stream (a machine busy with other work)
# answers with how far it got rather than never (the real-time thread's carry step, or the next
# request, takes it from there).
CATCHUP_MAX_S = 1.0


@dataclass
class AcquireSpec:
    """What the worker needs to build the same tracker as the real-time thread (picklable)."""

    model_path: str | None = None  # None: the shipped model
    body: str | None = None  # a body file or shipped name (None: the free default body)
    layout: object = None  # a Layout or a layout name (None: the model's)
    betas: np.ndarray | None = None
    track_options: dict = field(default_factory=dict)  # core.track.TrackOptions fields by name


def _serve(requests, answers, spec: AcquireSpec) -> None:
    """The worker process: build the tracker once; per request seed the frame, then track the
    clouds the stream sent since (the real-time thread forwards every CATCHUP_STRIDE-th cloud
    while a request is in flight) until none is left, and answer with the track's state at the
    newest of them."""
    from dataclasses import replace

    from ..pipeline import live_tracker, open_landmark_model
    from ..track import Tracker
    from ..track.associate import observed_markers
    from ..track.frames import TRACK_FORWARD, TRACK_SEED, Frames
    from ..track.seed import seed_frames
    from ..track.tracker import _step, start_state

    causal = live_tracker(open_landmark_model(spec.model_path), body=spec.body, layout=spec.layout, betas=spec.betas)
    tracker = Tracker(causal.tracker.fitter, replace(causal.tracker.options, **spec.track_options))
    answers.put(("ready", None))
    pending = []  # a message read while catching up that belongs after the answer
    while True:
        request = pending.pop(0) if pending else requests.get()
        if request is None:
            return
        if request[0] != "seed":
            continue  # a cloud forwarded after its request was answered
        _, ticket, points, init, typical = request
        try:
            out = Frames(1, tracker.num_markers, tracker.num_landmarks, tracker.fitter.body.num_joints, TRACK_SEED)
            targets, sigma = causal.network(points)
            seed_frames(tracker, points[None], targets, sigma, causal.betas, out, np.arange(1),
                        init=None if init is None else (init[0][None], init[1][None]))
            if not out.done[0]:
                answers.put((ticket, "the seed fit found no body"))
                continue
            state = start_state(points[None], out, np.arange(1), tracker.options.offset_smoothing)
            caught_up = 0
            backlog = []
            give_up = time.monotonic() + CATCHUP_MAX_S
            for _ in range(CATCHUP_ROUNDS):
                if time.monotonic() > give_up:
                    break
                while not pending:
                    try:
                        message = requests.get_nowait()
                    except queue.Empty:
                        break
                    if message is None or message[0] == "seed":
                        pending.append(message)
                    else:
                        backlog.append(message[1])
                if not backlog:
                    break
                # Oldest first, at most CATCHUP_STEPS a round, then look for newer clouds.
                block, backlog = backlog[:CATCHUP_STEPS], backlog[CATCHUP_STEPS:]
                for newest in block:
                    step = _step(tracker, newest[None], state, causal.betas, typical, None, [TRACK_FORWARD])
                    if not step.done[0]:
                        continue
                    state.advance(np.arange(1), observed_markers(newest[None], step.assign), step, np.arange(1))
                    out, points, caught_up = step, newest, caught_up + 1
            answers.put((ticket, (out, points, state, caught_up)))
        except Exception as exc:  # noqa: BLE001 - a bad cloud is answered, never ends the worker
            answers.put((ticket, f"{type(exc).__name__}: {exc}"))


class BackgroundAcquirer:
    """A worker process that seeds frames for a live tracker (see the module text). Messages go
    through ``multiprocessing`` queues, whose ``put`` hands the message to a feeder thread and
    returns: the real-time thread never blocks on a worker that is busy seeding."""

    def __init__(self, spec: AcquireSpec):
        context = multiprocessing.get_context("spawn")  # no fork of a process with threads and sockets
        self._requests, self._answers = context.Queue(), context.Queue()
        self._process = context.Process(target=_serve, args=(self._requests, self._answers, spec),
                                        name="noisetail-acquire", daemon=True)
        self._process.start()
        self.ready = False
        self.busy = False
        self.dead = False  # the worker exited: the tracker acquires inline from then on
        self._offered = 0  # clouds offered to forward for the request in flight
        self._ticket = 0
        self.requests = 0
        self.results = 0
        self.errors: list[str] = []

    def submit(self, points: np.ndarray, init=None, typical: int = 0) -> bool:
        """Ask for ``points`` (N, 3) to be seeded (``init``: (rot, trans) of the track's last
        pose, or None for a cold seed; ``typical``: the tracker's typical marker count, for the
        worker's catch-up tracking). False, and nothing sent, while a request is in flight."""
        if self.busy or self.dead:
            return False
        self._ticket += 1
        rot_trans = None if init is None else (np.asarray(init[0], dtype=np.float64),
                                               np.asarray(init[1], dtype=np.float64))
        self._requests.put(("seed", self._ticket, np.asarray(points, dtype=np.float64), rot_trans, int(typical)))
        self._offered = 0
        self.busy = True
        self.requests += 1
        return True

    def forward(self, points: np.ndarray) -> None:
        """While a request is in flight, the stream's newest cloud: the worker tracks the seeded
        body through every CATCHUP_STRIDE-th of them to the newest before it answers."""
        if not self.busy or self.dead:
            return
        self._offered += 1
        if self._offered % CATCHUP_STRIDE == 0:
            self._requests.put(("frame", np.asarray(points, dtype=np.float64)))

    def poll(self):
        """The answer to the request in flight, or None if there is none yet (or it failed: the
        error is kept in ``errors``). Never blocks. An answer: (the one-row ``Frames`` of the
        newest frame the worker reached, that frame's cloud, the track's ``TrackState`` there,
        how many forwarded clouds it tracked after the seed)."""
        while True:
            try:
                ticket, payload = self._answers.get_nowait()
            except queue.Empty:
                break
            except (EOFError, OSError) as exc:  # the worker is gone: say so, the tracker falls back to inline
                self.busy = False
                self.dead = True
                self.errors.append(f"the acquisition worker is gone ({type(exc).__name__}: {exc})")
                return None
            if ticket == "ready":
                self.ready = True
                continue
            self.busy = False
            if isinstance(payload, str):
                self.errors.append(payload)
                return None
            self.results += 1
            return payload
        if not self._process.is_alive() and not self.dead:
            self.busy = False
            self.dead = True
            self.errors.append(f"the acquisition worker exited (code {self._process.exitcode})")
        return None

    def wait_ready(self, timeout: float) -> bool:
        """Block until the worker has built its tracker (at most ``timeout`` s); True when ready.
        For a caller that starts streaming only then; not while another thread polls."""
        deadline = time.monotonic() + timeout
        while not self.ready and not self.dead and time.monotonic() < deadline:
            self.poll()
            time.sleep(READY_POLL_S)
        return self.ready

    def close(self) -> None:
        try:
            self._requests.put(None)
        except (ValueError, OSError):  # already closed
            pass
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(CLOSE_TIMEOUT_S)
        for q in (self._requests, self._answers):
            q.cancel_join_thread()  # unread forwarded clouds must not hold the closing process
            q.close()
