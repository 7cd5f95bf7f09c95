"""A recorded (or simulated) multi-sensor capture on disk, and extracted markers.

Capture folder (format ``noisetail-tof-capture-1``)::

    capture.json          sensors (name, intrinsics), depth_unit (m per count), marker_radius,
                          sequences {name: {frames, fps}}, source
    take/000000.npz ...   one synchronised frame per file: ir (K, H, W) and depth (K, H, W) as the
    wand/000000.npz ...   sensors deliver them (uint16 IR counts; uint16 z-depth in depth_unit,
    floor/000000.npz ...  0 = none), time_us (K,) int64 per-sensor timestamps
    truth.npz             the simulator's ground truth (never read by the pipeline)

``take`` is the performance, ``wand`` the calibration wand waved through the volume, ``floor``
the three Γ markers on the floor. Extracted markers (``sensors extract``) are one ``.npz`` of
flat arrays: frame, sensor, positions (camera frame), pixels, area, samples, inliers, spread,
peak, with num_frames, num_sensors, names and fps.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .camera import Intrinsics, SensorDataError
from .extract import ExtractOptions, MarkerExtractor, MarkerObservations

CAPTURE_FORMAT = "noisetail-tof-capture-1"
MARKERS_FORMAT = "noisetail-tof-markers-1"
SEQUENCES = ("take", "wand", "floor")


@dataclass
class Capture:
    path: Path
    names: list
    intrinsics: list
    depth_unit: float
    marker_radius: float
    sequences: dict
    source: str = ""

    @property
    def num_sensors(self) -> int:
        return len(self.names)

    def fps(self, sequence: str) -> float:
        return float(self._sequence(sequence)["fps"])

    def num_frames(self, sequence: str) -> int:
        return int(self._sequence(sequence)["frames"])

    def has(self, sequence: str) -> bool:
        return sequence in self.sequences and int(self.sequences[sequence].get("frames", 0)) > 0

    def _sequence(self, sequence: str) -> dict:
        if sequence not in self.sequences:
            raise SensorDataError(f"capture.json: sequences.{sequence}",
                                  f"{self.path} has no '{sequence}' sequence (has: {', '.join(self.sequences) or 'none'})")
        return self.sequences[sequence]

    def frame_path(self, sequence: str, index: int) -> Path:
        return self.path / sequence / f"{index:06d}.npz"

    def read_frame(self, sequence: str, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ir (K, H, W), depth (K, H, W), time_us (K,)) of one frame, checked."""
        path = self.frame_path(sequence, index)
        where = f"{sequence}/{path.name}"
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except FileNotFoundError:
            raise SensorDataError(where, f"missing frame file {path}") from None
        except (OSError, ValueError) as exc:
            raise SensorDataError(where, f"cannot read ({exc})") from None
        for key in ("ir", "depth"):
            if key not in arrays:
                raise SensorDataError(f"{where}: {key}", "array missing")
        ir, depth = arrays["ir"], arrays["depth"]
        expected = (self.num_sensors,)
        for key, image in (("ir", ir), ("depth", depth)):
            if image.ndim != 3 or image.shape[0] != self.num_sensors:
                raise SensorDataError(f"{where}: {key}", f"must have shape (sensors={self.num_sensors}, H, W), got {image.shape}")
            for k, intr in enumerate(self.intrinsics):
                if image.shape[1:] != intr.shape:
                    raise SensorDataError(f"{where}: {key}", f"sensor {k} image is {image.shape[1:]}, intrinsics say {intr.shape}")
        time_us = arrays.get("time_us", np.full(expected, index, dtype=np.int64))
        return ir, depth, np.asarray(time_us).reshape(-1)

    def frames(self, sequence: str) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
        for index in range(self.num_frames(sequence)):
            yield (index, *self.read_frame(sequence, index))


def open_capture(path) -> Capture:
    path = Path(path)
    meta_path = path / "capture.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise SensorDataError("capture.json", f"{path} is not a capture folder (no capture.json)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise SensorDataError("capture.json", f"cannot read {meta_path}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != CAPTURE_FORMAT:
        raise SensorDataError("capture.json: format", f"expected {CAPTURE_FORMAT!r}, got {meta.get('format') if isinstance(meta, dict) else meta!r}")
    sensors = meta.get("sensors")
    if not isinstance(sensors, list) or not sensors:
        raise SensorDataError("capture.json: sensors", "must be a non-empty list")
    names, intrinsics = [], []
    for i, entry in enumerate(sensors):
        if not isinstance(entry, dict):
            raise SensorDataError(f"capture.json: sensors[{i}]", "must be an object")
        names.append(str(entry.get("name", f"sensor{i}")))
        intrinsics.append(Intrinsics.from_dict(entry.get("intrinsics"), f"capture.json: sensors[{i}].intrinsics"))
    unit = meta.get("depth_unit", 0.001)
    if not isinstance(unit, (int, float)) or not np.isfinite(unit) or unit <= 0:
        raise SensorDataError("capture.json: depth_unit", f"must be a positive number of metres, got {unit!r}")
    sequences = meta.get("sequences", {})
    if not isinstance(sequences, dict):
        raise SensorDataError("capture.json: sequences", "must be an object")
    for name, seq in sequences.items():
        if not isinstance(seq, dict) or not isinstance(seq.get("frames"), int) or seq["frames"] < 0 \
                or not isinstance(seq.get("fps"), (int, float)) or not seq["fps"] > 0:
            raise SensorDataError(f"capture.json: sequences.{name}", "needs integer 'frames' >= 0 and 'fps' > 0")
    return Capture(path, names, intrinsics, float(unit), float(meta.get("marker_radius", 0.007)), sequences,
                   str(meta.get("source", "")))


class CaptureWriter:
    """Writes a capture folder frame by frame; ``close`` writes capture.json."""

    def __init__(self, path, names, intrinsics, depth_unit: float = 0.001, marker_radius: float = 0.007,
                 source: str = "", compress: bool = True):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.names = list(names)
        self.intrinsics = list(intrinsics)
        self.depth_unit = depth_unit
        self.marker_radius = marker_radius
        self.source = source
        self.compress = compress
        self.sequences: dict = {}
        self.extra: dict = {}

    def add(self, sequence: str, fps: float, ir: np.ndarray, depth: np.ndarray, time_us: np.ndarray) -> None:
        seq = self.sequences.setdefault(sequence, {"frames": 0, "fps": float(fps)})
        folder = self.path / sequence
        folder.mkdir(exist_ok=True)
        save = np.savez_compressed if self.compress else np.savez
        save(folder / f"{seq['frames']:06d}.npz", ir=ir, depth=depth, time_us=np.asarray(time_us, dtype=np.int64))
        seq["frames"] += 1

    def close(self) -> None:
        meta = {"format": CAPTURE_FORMAT, "source": self.source, "depth_unit": self.depth_unit,
                "marker_radius": self.marker_radius,
                "sensors": [{"name": n, "intrinsics": i.to_dict()} for n, i in zip(self.names, self.intrinsics)],
                "sequences": self.sequences, **self.extra}
        (self.path / "capture.json").write_text(json.dumps(meta, indent=1) + "\n")


def extract_sequence(capture: Capture, sequence: str, options: ExtractOptions | None = None,
                     timings: list | None = None) -> list[list[MarkerObservations]]:
    """Markers of every frame of a sequence: per frame, one ``MarkerObservations`` per sensor."""
    import time

    options = options or ExtractOptions(marker_radius=capture.marker_radius, depth_unit=capture.depth_unit)
    extractors = [MarkerExtractor(intr, options) for intr in capture.intrinsics]
    out = []
    for _, ir, depth, _ in capture.frames(sequence):
        frame = []
        for k, ex in enumerate(extractors):
            start = time.perf_counter()
            frame.append(ex(ir[k], depth[k]))
            if timings is not None:
                timings.append(time.perf_counter() - start)
        out.append(frame)
    return out


def save_markers(path, frames: list[list[MarkerObservations]], names, fps: float) -> None:
    rows = {key: [] for key in ("frame", "sensor", "positions", "pixels", "area", "samples", "inliers", "spread", "peak")}
    for i, frame in enumerate(frames):
        for k, obs in enumerate(frame):
            n = len(obs)
            rows["frame"].append(np.full(n, i, dtype=np.int64))
            rows["sensor"].append(np.full(n, k, dtype=np.int64))
            for key in ("positions", "pixels", "area", "samples", "inliers", "spread", "peak"):
                rows[key].append(getattr(obs, key))
    arrays = {}
    for key, parts in rows.items():
        width = {"positions": (0, 3), "pixels": (0, 2)}.get(key, (0,))
        arrays[key] = np.concatenate(parts) if parts else np.zeros(width)
    np.savez_compressed(path, format=MARKERS_FORMAT, num_frames=len(frames), num_sensors=len(names),
                        names=np.array(list(names)), fps=float(fps), **arrays)


def load_markers(path) -> tuple[list[list[MarkerObservations]], list[str], float]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as exc:
        raise SensorDataError("markers", f"{path}: cannot read ({exc})") from None
    if str(arrays.get("format", "")) != MARKERS_FORMAT:
        raise SensorDataError("markers: format", f"{path} is not a {MARKERS_FORMAT} file")
    for key in ("frame", "sensor", "positions", "pixels", "area", "samples", "inliers", "spread", "peak"):
        if key not in arrays:
            raise SensorDataError(f"markers: {key}", f"{path}: array missing")
    num_frames, num_sensors = int(arrays["num_frames"]), int(arrays["num_sensors"])
    frames = [[None] * num_sensors for _ in range(num_frames)]
    order = np.lexsort((arrays["sensor"], arrays["frame"]))
    keyed = arrays["frame"][order] * num_sensors + arrays["sensor"][order]
    bounds = np.searchsorted(keyed, np.arange(num_frames * num_sensors + 1))
    for i in range(num_frames):
        for k in range(num_sensors):
            sel = order[bounds[i * num_sensors + k]:bounds[i * num_sensors + k + 1]]
            frames[i][k] = MarkerObservations(arrays["positions"][sel], arrays["pixels"][sel], arrays["area"][sel],
                                              arrays["samples"][sel], arrays["inliers"][sel], arrays["spread"][sel],
                                              arrays["peak"][sel])
    return frames, [str(n) for n in arrays["names"]], float(arrays["fps"])
