"""Where frames come from, and the sensor chain as a live input (fused clouds for NoiseTail's stream).

Frames in: ``SensorFrames`` is the interface a device fills - K hardware-synchronised sensors,
each with its intrinsics, delivering per capture an IR image and a z-depth map (``read``).
``CaptureFrames`` plays a capture folder (``capture.py``) through it; a driver for real sensors
(Azure Kinect with ``pyk4a``, RealSense with ``pyrealsense2``: see ``docs/sensors.md``) would be
one more subclass, and everything below takes it unchanged. ``record_frames`` writes any
``SensorFrames`` to a capture folder, which ``sensors calibrate`` and ``sensors run`` read.

Clouds out, neither touching the stream package's own code:

* ``ToFSource`` is a ``core.stream.sources.Source``: the receiver polls it like a network
  source and gets one ``CloudFrame`` (points + per-point confidence) per synchronised capture,
  through ``SensorRig``. A device paces itself (``read`` blocks until its next capture); a
  replay is paced at its rate. ``ToFCaptureSource`` is the one that plays a capture folder.
* ``send_frames`` / ``send_capture`` send the same clouds as NoiseTail UDP datagrams (NTLC, see
  ``core.stream.noisetail_format``) to a receiver listening with the ``noisetail`` source -
  what a capture program running beside the sensors would do (``sensors run --stream``).
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np

from ..stream import noisetail_format
from ..stream.frames import CLOCK_UNIX, CloudFrame
from ..stream.sources import Source
from .calibrate import SensorCalibration
from .camera import Intrinsics, SensorDataError
from .capture import Capture, CaptureWriter, open_capture
from .extract import ExtractOptions
from .fuse import FusionOptions, SensorRig


class SensorFrames:
    """Synchronised frames of K depth sensors: what a device driver implements.

    Attributes a subclass sets: ``names`` (K unique names), ``intrinsics`` (K ``Intrinsics`` of
    the undistorted, pixel-registered IR/depth images), ``depth_unit`` (metres per depth count;
    1 mm for Azure Kinect), ``marker_radius`` (m), ``fps`` (the capture rate), ``live`` (True:
    ``read`` blocks until the device's next capture; False: a recording, paced by its reader).

    ``read(timeout)`` returns ``(ir (K, H, W), depth (K, H, W), time_us (K,))`` - IR as counts
    (uint16 or float; extraction thresholds them, ``ExtractOptions.threshold``), depth as z (not
    range) in ``depth_unit`` with 0 for no measurement, per-sensor timestamps in microseconds on
    one clock - or None when no capture came within ``timeout`` seconds, or at the end
    (``ended`` is then True).
    """

    names: list = []
    intrinsics: list = []
    depth_unit: float = 0.001
    marker_radius: float = 0.007
    fps: float = 30.0
    live: bool = True
    ended: bool = False

    @property
    def num_sensors(self) -> int:
        return len(self.intrinsics)

    @property
    def num_frames(self) -> int | None:
        """Frames a recording holds; None for a device."""
        return None

    def open(self) -> None:
        self.ended = False

    def close(self) -> None:
        pass

    def read(self, timeout: float | None = None):
        raise NotImplementedError

    def describe(self) -> str:
        return f"{type(self).__name__} ({self.num_sensors} sensors, {self.fps:g} Hz)"

    def extract_options(self, calibration: SensorCalibration | None = None, **overrides) -> ExtractOptions:
        radius = calibration.marker_radius if calibration is not None else self.marker_radius
        return ExtractOptions(**{"marker_radius": radius, "depth_unit": self.depth_unit, **overrides})

    def check(self, ir, depth, time_us=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A capture as ``read`` must return it, checked against the sensors (errors name the field)."""
        ir, depth = np.asarray(ir), np.asarray(depth)
        k = self.num_sensors
        for key, image in (("ir", ir), ("depth", depth)):
            if image.ndim != 3 or image.shape[0] != k:
                raise SensorDataError(f"frames: {key}", f"must have shape (sensors={k}, H, W), got {image.shape}")
            for s, intr in enumerate(self.intrinsics):
                if image.shape[1:] != intr.shape:
                    raise SensorDataError(f"frames: {key}", f"sensor {s} image is {image.shape[1:]}, intrinsics say {intr.shape}")
        stamps = np.zeros(k, dtype=np.int64) if time_us is None else np.asarray(time_us, dtype=np.int64).reshape(-1)
        if stamps.shape != (k,):
            raise SensorDataError("frames: time_us", f"need one timestamp per sensor ({k}), got {stamps.shape}")
        return ir, depth, stamps

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class CaptureFrames(SensorFrames):
    """A capture folder's sequence as ``SensorFrames`` (a recording: ``live`` is False)."""

    live = False

    def __init__(self, capture, sequence: str = "take", loop: bool = False):
        self.capture = capture if isinstance(capture, Capture) else open_capture(capture)
        self.sequence = sequence
        self.loop = loop
        self.names = list(self.capture.names)
        self.intrinsics = list(self.capture.intrinsics)
        self.depth_unit = self.capture.depth_unit
        self.marker_radius = self.capture.marker_radius
        self.fps = self.capture.fps(sequence)
        self.index = 0

    @property
    def num_frames(self) -> int:
        return self.capture.num_frames(self.sequence)

    def open(self) -> None:
        super().open()
        self.index = 0

    def describe(self) -> str:
        return f"{self.capture.path} ({self.sequence}, {self.fps:g} Hz)"

    def read(self, timeout: float | None = None):
        total = self.num_frames
        if self.index >= total:
            if not self.loop or total == 0:
                self.ended = True
                return None
            self.index = 0
        frame = self.capture.read_frame(self.sequence, self.index)
        self.index += 1
        return frame


def _frames(frames, sequence: str = "take", loop: bool = False) -> SensorFrames:
    if isinstance(frames, SensorFrames):
        return frames
    return CaptureFrames(frames, sequence, loop)


def _check(calibration: SensorCalibration, frames: SensorFrames) -> None:
    if calibration.num_sensors != frames.num_sensors:
        raise SensorDataError("calib", f"calibration has {calibration.num_sensors} sensors, the frames "
                                       f"{frames.num_sensors}")
    for k, (a, b) in enumerate(zip(calibration.intrinsics, frames.intrinsics)):
        if a.shape != b.shape:
            raise SensorDataError(f"calib: sensors[{k}].intrinsics", f"image size {a.shape} differs from the "
                                                                     f"frames' {b.shape}")


class ToFSource(Source):
    """Any ``SensorFrames`` through the sensor chain, as a live source."""

    kind = "tof"

    def __init__(self, frames: SensorFrames, calibration: SensorCalibration, rate: float | None = None,
                 fusion: FusionOptions | None = None, extract: ExtractOptions | None = None):
        super().__init__("sensors", 0)
        self.frames = frames
        _check(calibration, frames)
        self.rate = float(rate or frames.fps)
        self.rig = SensorRig(calibration, extract or frames.extract_options(calibration), fusion)
        self._open = False
        self._sequence = 0
        self._start = 0.0
        self.timings: list[dict] = []

    @property
    def is_open(self) -> bool:
        return self._open

    def describe(self) -> str:
        return f"tof {self.frames.describe()}"

    def open(self) -> None:
        self.frames.open()
        self._open = True
        self._sequence = 0
        self._start = time.perf_counter()
        self.status = "streaming"

    def close(self) -> None:
        if self._open:
            self.frames.close()
        self._open = False
        self.status = "closed"

    def poll(self, timeout: float) -> list[CloudFrame]:
        if not self._open:
            raise ConnectionError("source closed")
        if self.frames.ended:
            self.status = "end of capture"
            time.sleep(max(0.0, timeout))
            return []
        if not self.frames.live:
            wait = self._start + self._sequence / self.rate - time.perf_counter()
            if wait > timeout:
                time.sleep(max(0.0, timeout))
                return []
            if wait > 0:
                time.sleep(wait)
        got = self.frames.read(timeout)
        if got is None:
            if self.frames.ended:
                self.status = "end of capture"
            return []
        ir, depth, _ = got
        fused = self.rig.process(ir, depth, self._sequence / self.frames.fps)
        self.timings.append(fused.timings)
        frame = CloudFrame(fused.points.copy(), self._sequence & 0xFFFFFFFF, time.time(), CLOCK_UNIX,
                           fused.confidence.astype(np.float64))
        self._sequence += 1
        self.packets += 1
        return [frame]


class ToFCaptureSource(ToFSource):
    """Replays a capture folder's sequence through the sensor chain as a live source."""

    def __init__(self, capture, calibration: SensorCalibration, sequence: str = "take", rate: float | None = None,
                 loop: bool = False, fusion: FusionOptions | None = None, extract: ExtractOptions | None = None):
        frames = CaptureFrames(capture, sequence, loop)
        super().__init__(frames, calibration, rate, fusion, extract)
        self.capture = frames.capture
        self.sequence = sequence
        self.loop = loop


def send_frames(frames: SensorFrames, calibration: SensorCalibration, host: str = "127.0.0.1",
                port: int = noisetail_format.DEFAULT_PORT, rate: float | None = None, max_frames: int | None = None,
                fusion: FusionOptions | None = None, extract: ExtractOptions | None = None,
                timeout: float = 1.0) -> dict:
    """Fuse frames one capture at a time and send each cloud as one NTLC datagram; a recording is
    paced at ``rate`` (default its own), a device at its own pace."""
    _check(calibration, frames)
    rig = SensorRig(calibration, extract or frames.extract_options(calibration), fusion)
    rate = float(rate or frames.fps)
    sent = late = 0
    chain_ms, points = [], []
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frames.open()
    start = time.perf_counter()
    try:
        while max_frames is None or sent < max_frames:
            if not frames.live:
                wait = start + sent / rate - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                elif wait < -0.25:
                    late += 1
            got = frames.read(timeout)
            if got is None:
                if frames.ended:
                    break
                continue
            ir, depth, _ = got
            fused = rig.process(ir, depth)
            message = noisetail_format.encode_frame(fused.points, sent, confidence=fused.confidence)
            sock.sendto(message, (host, int(port)))
            chain_ms.append(fused.timings["extract_ms"] + fused.timings["fuse_ms"])
            points.append(len(fused))
            sent += 1
    finally:
        sock.close()
        frames.close()
    wall = time.perf_counter() - start
    return {"sent": sent, "late": late, "achieved_hz": sent / wall if wall > 0 else 0.0,
            "chain_ms_median": float(np.median(chain_ms)) if chain_ms else None,
            "points_per_frame": float(np.mean(points)) if points else 0.0}


def send_capture(capture, calibration: SensorCalibration, host: str = "127.0.0.1",
                 port: int = noisetail_format.DEFAULT_PORT, sequence: str = "take", rate: float | None = None,
                 loop: bool = False, max_frames: int | None = None, fusion: FusionOptions | None = None,
                 extract: ExtractOptions | None = None) -> dict:
    """``send_frames`` of a capture folder's sequence (or of any ``SensorFrames``)."""
    return send_frames(_frames(capture, sequence, loop), calibration, host, port, rate, max_frames, fusion, extract)


def record_frames(frames: SensorFrames, path, sequence: str = "take", max_frames: int | None = None,
                  seconds: float | None = None, timeout: float = 1.0, compress: bool = True) -> int:
    """Write ``frames`` to a capture folder as ``sequence`` (take, wand or floor): a device's
    recording becomes what ``sensors calibrate`` and ``sensors run`` read. A folder that already
    holds other sequences of the same sensors keeps them. Stops after ``max_frames``, after
    ``seconds``, or at the end of a recording; returns the frames written."""
    path = Path(path)
    existing = {}
    if (path / "capture.json").exists():
        capture = open_capture(path)
        if capture.names != list(frames.names) or [i.to_dict() for i in capture.intrinsics] != \
                [i.to_dict() for i in frames.intrinsics]:
            raise SensorDataError("capture.json", f"{path} holds a capture of other sensors ({', '.join(capture.names)})")
        if capture.has(sequence):
            raise SensorDataError(f"capture.json: sequences.{sequence}", f"{path} already holds a '{sequence}' sequence")
        existing = {name: seq for name, seq in capture.sequences.items() if name != sequence}
        extra = json.loads((path / "capture.json").read_text())
    else:
        extra = {}
    for k, intr in enumerate(frames.intrinsics):
        if not isinstance(intr, Intrinsics):
            raise SensorDataError(f"intrinsics[{k}]", f"must be an Intrinsics, got {type(intr).__name__}")
    writer = CaptureWriter(path, frames.names, frames.intrinsics, frames.depth_unit, frames.marker_radius,
                           source=extra.get("source") or frames.describe(), compress=compress)
    writer.sequences = dict(existing)
    count = 0
    frames.open()
    start = time.perf_counter()
    try:
        while (max_frames is None or count < max_frames) and (seconds is None or time.perf_counter() - start < seconds):
            got = frames.read(timeout)
            if got is None:
                if frames.ended:
                    break
                continue
            ir, depth, time_us = frames.check(*got)
            writer.add(sequence, frames.fps, ir, depth, time_us)
            count += 1
    finally:
        frames.close()
        writer.close()
    return count
