"""The receiver thread: reads a source, validates, hands frames to a bounded queue where the
newest frame wins, and (optionally) records every frame that arrived.

Nothing here waits on the solver or on Blender: a full queue drops its oldest frame (counted),
a recorder that reached its memory budget stops adding (flagged), and a source that goes away
is reopened every ``retry_s`` while the thread keeps running.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque

from .frames import CloudFrame
from .sources import Source, open_source

SEQUENCE_MODULUS = 1 << 32
RESTART_FRAMES = 1000  # a sequence this far back is a restarted sender (a new take), not reordering
RESYNC_AFTER = 30      # this many frames in a row "behind" the last one: resynchronise on them


class FrameQueue:
    """Bounded, newest-wins hand-over between the receiver and the solver."""

    def __init__(self, maxlen: int = 32):
        self._frames: deque = deque(maxlen=max(1, int(maxlen)))
        self._ready = threading.Condition()
        self.dropped = 0   # pushed out by newer frames before anyone took them
        self.skipped = 0   # older frames left behind when the newest was taken

    def __len__(self) -> int:
        return len(self._frames)

    def put(self, frame) -> None:
        with self._ready:
            if len(self._frames) == self._frames.maxlen:
                self.dropped += 1
            self._frames.append(frame)
            self._ready.notify()

    def drain(self, timeout: float | None = None) -> list:
        """Every waiting frame, oldest first (empty after ``timeout``); the taker decides which
        to use and adds the rest to ``skipped``."""
        with self._ready:
            if not self._frames and not self._ready.wait_for(lambda: bool(self._frames), timeout):
                return []
            frames = list(self._frames)
            self._frames.clear()
            return frames

    def get_newest(self, timeout: float | None = None):
        """The newest frame (older waiting ones are discarded), or None after ``timeout``."""
        with self._ready:
            if not self._frames and not self._ready.wait_for(lambda: bool(self._frames), timeout):
                return None
            frame = self._frames.pop()
            self.skipped += len(self._frames)
            self._frames.clear()
            return frame


class ReceiverStats:
    def __init__(self):
        self.frames = 0            # decoded frames handed on
        self.lost = 0              # sequence numbers never seen (network or sender loss)
        self.out_of_order = 0      # frames older than one already handed on (dropped)
        self.restarts = 0          # sender sequence restarted (e.g. a looping replay or a new QTM take)
        self.superseded = 0        # datagrams not decoded: newer ones came in the same read
        self.connects = 0
        self.last_frame = None     # perf_counter of the last frame
        self.first_frame = None
        self.error = ""


class Receiver:
    """``Receiver(source, queue).start()`` ... ``stop()``. ``source``: a Source or a spec
    ('qtm:host', see ``sources.parse_source``). ``recorder``: a StreamRecorder or None."""

    def __init__(self, source, queue: FrameQueue | None = None, recorder=None, retry_s: float = 1.0,
                 poll_s: float = 0.05, on_frame=None):
        self.source: Source = open_source(source)
        self.source.keep_all = recorder is not None
        self.queue = queue if queue is not None else FrameQueue()
        self.recorder = recorder
        self.retry_s, self.poll_s = retry_s, poll_s
        self.on_frame = on_frame
        self.stats = ReceiverStats()
        self._last_sequence = None
        self._behind_run = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.cpu_s = 0.0

    # ------------------------------------------------------------------ control
    def start(self) -> "Receiver":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"NoiseTail receiver ({self.source.kind})",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
        self.source.close()  # after the join: the thread closes it itself; this is for a stuck one

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def malformed(self) -> Counter:
        return self.source.malformed

    def silent_for(self) -> float | None:
        """Seconds since the last frame (None: none yet)."""
        last = self.stats.last_frame
        return None if last is None else time.perf_counter() - last

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        cpu0 = time.thread_time()
        try:
            while not self._stop.is_set():
                if not self.source.is_open:
                    try:
                        self.source.open()
                        self.stats.connects += 1
                        self.stats.error = ""
                    except (OSError, ConnectionError, ValueError) as exc:
                        self.stats.error = f"{self.source.describe()}: {exc}"
                        self.source.status = "waiting for the source"
                        self._stop.wait(self.retry_s)
                        continue
                self.source.keep_all = self.recorder is not None and not self.recorder.truncated
                try:
                    frames = self.source.poll(self.poll_s)
                except (OSError, ConnectionError) as exc:
                    if self._stop.is_set():
                        break
                    self.stats.error = f"{self.source.describe()}: {exc}"
                    self.source.close()
                    self.source.status = "reconnecting"
                    continue
                if frames:
                    self._hand_on(frames)
                self.cpu_s = time.thread_time() - cpu0
        finally:
            self.source.close()
            self.cpu_s = time.thread_time() - cpu0

    def _hand_on(self, frames: list[CloudFrame]) -> None:
        now, now_unix = time.perf_counter(), time.time()
        stats = self.stats
        for frame in frames:
            frame.received, frame.received_unix = now, now_unix
            if self._last_sequence is not None:
                step = (frame.sequence - self._last_sequence) % SEQUENCE_MODULUS
                back = SEQUENCE_MODULUS - step
                behind = step == 0 or (step >= SEQUENCE_MODULUS // 2 and back <= RESTART_FRAMES)
                if behind and self._behind_run < RESYNC_AFTER:
                    stats.out_of_order += 1
                    self._behind_run += 1
                    continue
                if behind or step >= SEQUENCE_MODULUS // 2:
                    # a big step back is a new take; a long run of "old" frames means the last one
                    # we took was the odd one out (a stray packet): follow the stream again
                    stats.restarts += 1
                elif step > 1:
                    stats.lost += step - 1
            self._last_sequence = frame.sequence
            self._behind_run = 0
            if frame.points is None:  # superseded in its read by newer frames: counted, not decoded
                stats.superseded += 1
                continue
            stats.frames += 1
            stats.last_frame = now
            if stats.first_frame is None:
                stats.first_frame = now
            if self.recorder is not None:
                self.recorder.add(frame)
            self.queue.put(frame)
            if self.on_frame is not None:
                self.on_frame(frame)
