"""The sensor chain as a live input: fused clouds for NoiseTail's stream.

Two ways in, neither touching the stream package's own code:

* ``ToFCaptureSource`` is a ``core.stream.sources.Source``: the receiver polls it like a network
  source and gets one ``CloudFrame`` (points + per-point confidence) per synchronised capture,
  paced at the capture's rate. It plays a capture folder (``capture.py``) through
  ``SensorRig``; a driver for real sensors would hand ``SensorRig.process`` its frames the same
  way.
* ``send_capture`` sends the same clouds as NoiseTail UDP datagrams (NTLC, see
  ``core.stream.noisetail_format``) to a receiver listening with the ``noisetail`` source -
  what a capture program running beside the sensors would do (``sensors stream``).
"""

from __future__ import annotations

import socket
import time

import numpy as np

from ..stream import noisetail_format
from ..stream.frames import CLOCK_UNIX, CloudFrame
from ..stream.sources import Source
from .calibrate import SensorCalibration
from .capture import Capture, open_capture
from .camera import SensorDataError
from .extract import ExtractOptions
from .fuse import FusionOptions, SensorRig


def _capture_options(calibration: SensorCalibration, capture: Capture) -> ExtractOptions:
    return ExtractOptions(marker_radius=calibration.marker_radius, depth_unit=capture.depth_unit)


def _check(calibration: SensorCalibration, capture: Capture) -> None:
    if calibration.num_sensors != capture.num_sensors:
        raise SensorDataError("calib", f"calibration has {calibration.num_sensors} sensors, capture {capture.num_sensors}")


class ToFCaptureSource(Source):
    """Replays a capture folder's sequence through the sensor chain as a live source."""

    kind = "tof"

    def __init__(self, capture, calibration: SensorCalibration, sequence: str = "take", rate: float | None = None,
                 loop: bool = False, fusion: FusionOptions | None = None, extract: ExtractOptions | None = None):
        super().__init__("capture", 0)
        self.capture = capture if isinstance(capture, Capture) else open_capture(capture)
        _check(calibration, self.capture)
        self.sequence = sequence
        self.rate = float(rate or self.capture.fps(sequence))
        self.loop = loop
        self.rig = SensorRig(calibration, extract or _capture_options(calibration, self.capture), fusion)
        self._open = False
        self._index = 0
        self._sequence = 0
        self._start = 0.0
        self.timings: list[dict] = []

    @property
    def is_open(self) -> bool:
        return self._open

    def describe(self) -> str:
        return f"tof {self.capture.path} ({self.sequence}, {self.rate:g} Hz)"

    def open(self) -> None:
        self._open = True
        self._index = 0
        self._start = time.perf_counter()
        self.status = "streaming"

    def close(self) -> None:
        self._open = False
        self.status = "closed"

    def poll(self, timeout: float) -> list[CloudFrame]:
        if not self._open:
            raise ConnectionError("source closed")
        total = self.capture.num_frames(self.sequence)
        if self._index >= total:
            if not self.loop:
                self.status = "end of capture"
                time.sleep(max(0.0, timeout))
                return []
            self._index = 0
            self._start = time.perf_counter() - self._sequence / self.rate
        due = self._start + self._sequence / self.rate
        wait = due - time.perf_counter()
        if wait > timeout:
            time.sleep(max(0.0, timeout))
            return []
        if wait > 0:
            time.sleep(wait)
        ir, depth, _ = self.capture.read_frame(self.sequence, self._index)
        fused = self.rig.process(ir, depth, self._index / self.capture.fps(self.sequence))
        self.timings.append(fused.timings)
        frame = CloudFrame(fused.points.copy(), self._sequence & 0xFFFFFFFF, time.time(), CLOCK_UNIX,
                           fused.confidence.astype(np.float64))
        self._index += 1
        self._sequence += 1
        self.packets += 1
        return [frame]


def send_capture(capture, calibration: SensorCalibration, host: str = "127.0.0.1",
                 port: int = noisetail_format.DEFAULT_PORT, sequence: str = "take", rate: float | None = None,
                 loop: bool = False, max_frames: int | None = None, fusion: FusionOptions | None = None,
                 extract: ExtractOptions | None = None) -> dict:
    """Fuse a capture frame by frame and send each cloud as one NTLC datagram, paced at ``rate``."""
    capture = capture if isinstance(capture, Capture) else open_capture(capture)
    _check(calibration, capture)
    rig = SensorRig(calibration, extract or _capture_options(calibration, capture), fusion)
    rate = float(rate or capture.fps(sequence))
    total = capture.num_frames(sequence)
    sent = late = 0
    extract_ms, points = [], []
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.perf_counter()
    try:
        while max_frames is None or sent < max_frames:
            index = sent % total if loop else sent
            if index >= total or total == 0:
                break
            due = start + sent / rate
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.25:
                late += 1
            ir, depth, _ = capture.read_frame(sequence, index)
            fused = rig.process(ir, depth)
            message = noisetail_format.encode_frame(fused.points, sent, confidence=fused.confidence)
            sock.sendto(message, (host, int(port)))
            extract_ms.append(fused.timings["extract_ms"] + fused.timings["fuse_ms"])
            points.append(len(fused))
            sent += 1
    finally:
        sock.close()
    wall = time.perf_counter() - start
    return {"sent": sent, "late": late, "achieved_hz": sent / wall if wall > 0 else 0.0,
            "chain_ms_median": float(np.median(extract_ms)) if extract_ms else None,
            "points_per_frame": float(np.mean(points)) if points else 0.0}
