"""Keep every frame a live source delivered, and write it as a take (C3D, TRC, CSV, NPZ).

Frames are placed by their sequence number, so frames lost on the way become invalid (all
NaN) frames and the take keeps its timing; a sequence restart (a looping replay) just appends.
Memory is bounded by ``max_bytes``: past it, recording stops adding and ``truncated`` is set
(the frames so far are kept and written).
"""

from __future__ import annotations

import threading

import numpy as np

from ..io import MarkerTake, write_take
from .frames import CloudFrame

MAX_GAP_FRAMES = 1200  # a longer gap in the sequence is a restart, not loss to fill with empty frames


class StreamRecorder:
    def __init__(self, max_bytes: int = 512 * 1024 * 1024):
        self.max_bytes = int(max_bytes)
        self.truncated = False
        self._frames: list[np.ndarray | None] = []
        self._times: list[float] = []
        self._bytes = 0
        self._last_sequence = None
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def num_frames(self) -> int:
        return len(self._frames)

    def add(self, frame: CloudFrame) -> None:
        points = np.asarray(frame.points, dtype=np.float32)
        with self._lock:
            if self.truncated:
                return
            gap = 0
            if self._last_sequence is not None:
                step = (frame.sequence - self._last_sequence) % (1 << 32)
                if 1 < step <= MAX_GAP_FRAMES:
                    gap = step - 1
            size = points.nbytes + 64 * (gap + 1)
            if self._bytes + size > self.max_bytes:
                self.truncated = True
                return
            self._frames.extend([None] * gap)
            self._times.extend([np.nan] * gap)
            self._frames.append(points)
            self._times.append(frame.capture_time)
            self._bytes += size
            self._last_sequence = frame.sequence

    def estimated_fps(self, default: float = 120.0) -> float:
        with self._lock:
            times = np.array(self._times, dtype=np.float64)
        steps = np.diff(times)
        steps = steps[np.isfinite(steps) & (steps > 0)]
        if len(steps) < 3:
            return default
        fps = 1.0 / float(np.median(steps))
        for nominal in (24, 25, 30, 48, 50, 60, 90, 100, 120, 144, 180, 200, 240, 250, 300, 360, 480, 500):
            if abs(fps - nominal) / nominal < 0.02:
                return float(nominal)
        return round(fps, 3)

    def to_take(self, fps: float | None = None, source: str = "") -> MarkerTake:
        with self._lock:
            frames = list(self._frames)
        width = max((len(f) for f in frames if f is not None), default=0)
        points = np.full((len(frames), width, 3), np.nan)
        valid = np.zeros(len(frames), dtype=bool)
        for i, f in enumerate(frames):
            if f is not None:
                points[i, :len(f)] = f
                valid[i] = True
        return MarkerTake(points=points, fps=float(fps or self.estimated_fps()), valid=valid, source_path=source,
                          source_units="mm", source_up_axis="z")

    def write(self, path, fps: float | None = None, source: str = "", **options) -> MarkerTake:
        """Write what arrived (C3D in millimetres, Z up by default, like most mocap files)."""
        take = self.to_take(fps, source)
        write_take(path, take, **options)
        return take
