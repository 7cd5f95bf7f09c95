"""What every live source produces: one ``CloudFrame`` per instant, in core convention.

Each protocol decoder converts at the edge (units, up axis) so that everything after the
receiver sees metres, Y up, like ``MarkerTake``. A malformed packet raises ``PacketError``
(a ValueError with a short ``reason`` the receiver counts by); nothing a sender can put on the
wire raises anything else out of a decoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Limits every protocol enforces on what it accepts (a sender cannot make us allocate more).
MAX_POINTS = 65536            # points in one frame, any protocol
MAX_COORDINATE_M = 1000.0     # |coordinate| in metres above this is not a marker: malformed
CLOCK_UNIX = "unix"           # capture_time is seconds since the Unix epoch (comparable to time.time())
CLOCK_SOURCE = "source"       # capture_time is the sender's own clock (QTM, NatNet): only differences mean anything


class PacketError(ValueError):
    """A packet that does not decode; ``reason`` is a short key the receiver counts by."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass
class CloudFrame:
    """One instant of a live marker cloud.

    points:       (N, 3) float64, metres, Y up (core convention); an all-NaN row is a missing slot
                  (labeled sources keep their slot order), partial NaN never occurs.
    sequence:     the sender's frame counter (wraps at 2^32).
    capture_time: seconds on ``clock`` when the frame was captured.
    clock:        CLOCK_UNIX or CLOCK_SOURCE.
    confidence:   (N,) in [0, 1], or None.
    received:     time.perf_counter() when the receiver decoded it (set by the receiver).
    received_unix: time.time() then.
    """

    points: np.ndarray
    sequence: int
    capture_time: float
    clock: str = CLOCK_UNIX
    confidence: np.ndarray | None = None
    received: float = 0.0
    received_unix: float = 0.0

    @property
    def num_visible(self) -> int:
        return int(np.isfinite(self.points).all(axis=1).sum())


def check_count(count: int, limit: int = MAX_POINTS, what: str = "points") -> int:
    if not 0 <= count <= limit:
        raise PacketError("count", f"{count} {what} (limit {limit})")
    return count


def check_points(xyz: np.ndarray, metres_per_unit: float = 1.0, allow_missing: bool = True) -> np.ndarray:
    """Validate decoded coordinates (N, 3) in the source's units: finite, or a whole row NaN
    (a missing slot) when ``allow_missing``; inf, partial NaN or implausible magnitudes raise.
    Returns the points (missing rows rewritten as quiet NaN: safe to compute with)."""
    nan = np.isnan(xyz)
    missing = nan.all(axis=1)
    if (nan.any(axis=1) & ~missing).any():
        raise PacketError("non_finite", "a point with some coordinates NaN")
    if missing.any() and not allow_missing:
        raise PacketError("non_finite", "NaN point")
    present = xyz[~missing]
    if present.size and not np.isfinite(present).all():
        raise PacketError("non_finite", "infinite coordinate")
    if present.size and np.abs(present).max() * metres_per_unit > MAX_COORDINATE_M:
        raise PacketError("range", f"coordinate beyond {MAX_COORDINATE_M:g} m")
    if missing.any():  # any NaN bit pattern (a signalling one too) becomes a plain quiet NaN
        xyz = xyz.copy()
        xyz[missing] = np.nan
    return xyz


def check_confidence(conf: np.ndarray) -> np.ndarray:
    if not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
        raise PacketError("confidence", "confidence must be finite and in [0, 1]")
    return conf
