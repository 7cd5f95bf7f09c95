"""Shared pieces of the stream tests: a stand-in tracker, a small synthetic take, packet mutation,
waiting for a condition."""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np


def wait_for(check, timeout=20.0, step=0.01):
    """Poll `check` until it holds (True at once on success) or `timeout` seconds pass (then its
    last value). Generous timeouts: a busy machine is slow, and only a hang should ever use them
    up; the tests assert what happened, never how long it took."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(step)
    return check()


@dataclass
class _Fit:
    stage2_iterations: int = 1


class FakeTracker:
    """The CausalTracker interface the live loop uses, with a fixed cost per step."""

    def __init__(self, cost_s: float = 0.0, joints: int = 24):
        self.cost_s, self.joints = cost_s, joints
        self.tracker = SimpleNamespace(options=SimpleNamespace(min_points=1), track_fit=_Fit(),
                                       fitter=SimpleNamespace(body=None))
        self.betas = np.zeros(10)
        self.state = None
        self.steps = 0
        self.resets = 0

    def reset(self):
        self.state = None
        self.resets += 1

    def step(self, points):
        if self.cost_s:
            end = time.perf_counter() + self.cost_s
            while time.perf_counter() < end:  # busy, like a real solve (holds the GIL part of the time)
                time.sleep(0.0005)
        self.steps += 1
        state = "seed" if self.state is None else "forward"
        self.state = SimpleNamespace(observed=np.zeros((3, 3)), observed_before=np.zeros((3, 3)),
                                     body=np.zeros((3, 3)), body_before=np.zeros((3, 3)))
        points = np.asarray(points)
        trans = np.nanmean(points, axis=0) if np.isfinite(points).any() else np.zeros(3)
        return SimpleNamespace(point_of_marker=np.zeros(3, dtype=int), confidence=np.ones(3),
                               rot=np.broadcast_to(np.eye(3), (self.joints, 3, 3)).copy(), trans=trans,
                               sigma=np.zeros(3), body_markers=np.zeros((3, 3)), state=state, holds=True)


def synthetic_points(num_frames: int = 60, num_points: int = 30, seed: int = 0) -> np.ndarray:
    """(F, N, 3) metres, Y up: points on a slowly moving blob, ~10% missing (NaN rows)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=0.3, size=(num_points, 3)) + np.array([0.0, 1.0, 0.0])
    t = np.arange(num_frames)[:, None, None] / 120.0
    points = base[None] + np.concatenate([0.3 * np.sin(t), 0 * t, 0.5 * t], axis=-1)
    points[rng.random(points.shape[:2]) < 0.1] = np.nan
    return points


def mutations(packet: bytes, rng, count: int):
    """Random corruptions of a valid packet: bit flips, byte overwrites, truncation, extension,
    field splices; plus pure random bytes."""
    for _ in range(count):
        kind = rng.integers(6)
        data = bytearray(packet)
        if kind == 0 and data:
            for _ in range(rng.integers(1, 8)):
                i = rng.integers(len(data))
                data[i] ^= 1 << int(rng.integers(8))
        elif kind == 1 and data:
            i = rng.integers(len(data))
            data[i:i + 4] = rng.integers(0, 256, size=4, dtype=np.uint8).tobytes()
        elif kind == 2:
            data = data[:rng.integers(len(data) + 1)]
        elif kind == 3:
            data += rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        elif kind == 4 and len(data) > 8:
            i = rng.integers(len(data) - 4)
            data[i:i + 4] = np.array([rng.choice([0, 1, 0xFFFFFFFF, 0x7FFFFFFF, 65536, 4097])], dtype="<u4").tobytes()
        else:
            data = bytearray(rng.integers(0, 256, size=int(rng.integers(0, 512)), dtype=np.uint8).tobytes())
        yield bytes(data)
