"""Labeled trajectories of a tracking solve, as a ``MarkerTake`` and as C3D / TRC / CSV files
with the gap-filled samples flagged, and the per-marker colours the Blender layer shows.

A tracking solve (``SolveResult`` with ``point_labels`` / ``marker_points`` / ``marker_filled``)
gives one trajectory per layout marker: the observed point where one was assigned to the marker,
else the solved body's marker position (gap-filled), NaN where the frame was not solved.

How a gap-filled sample is flagged, per format:

- C3D: the point residual (word 4 of each point; C3D user guide, "3D point residuals" and "Notes
  for programmers"): -1 = invalid / missing; 0 = not measured (interpolated, filtered or modelled),
  which is what a gap-filled sample is; > 0 = a measured point. Observed samples get the distance
  from the point to the solved body's marker as their residual (POINT:UNITS, in steps of
  |POINT:SCALE|, at least one step so it is never 0). A ``NOISETAIL`` parameter group says so in
  words (``NOISETAIL:RESIDUALS``) and names the layout and the source take.
- TRC and CSV store no per-sample flag, so the flags go to a sidecar ``<stem>_filled.csv`` next to
  the file: ``frame,<label 1>,<label 2>,...`` and one row per frame, 1 where the sample is
  gap-filled, 0 where not. The TRC / CSV files themselves stay standard (any TRC / CSV reader,
  ours included, reads them); ``read_filled_sidecar`` reads the flags back.

Default conventions per format (pass ``units=`` / ``up_axis=`` to change): C3D millimetres, Z up
(Vicon / Qualisys / CMU); TRC millimetres, Y up (OpenSim); CSV metres, Y up (what
``read_csv_take`` assumes). Each reads back with ``read_take`` and no overrides (CSV needs fps=).
"""

from __future__ import annotations

import csv
import math
import struct
from pathlib import Path

import numpy as np

from . import axes
from .c3d import write_c3d
from .csv_take import write_csv_take
from .take import MarkerTake
from .trc import write_trc

FORMAT_DEFAULTS = {".c3d": ("mm", "z"), ".trc": ("mm", "y"), ".csv": ("m", "y")}
SIDECAR_SUFFIX = "_filled.csv"
FRAME_COLUMN = "frame"

C3D_GROUP = "NOISETAIL"
C3D_GROUP_DESCRIPTION = "NoiseTail tracking solve: labeled trajectories"
C3D_FORMAT = "noisetail-labeled-1"
C3D_RESIDUAL_TEXT = (
    "residual > 0: observed point labeled as this marker; the residual is its distance to the",
    "  solved body's marker (POINT:UNITS, steps of |POINT:SCALE|, at least one step)",
    "residual 0: gap-filled from the solved body (not measured)",
    "residual -1: missing (frame not solved)",
)

UNASSIGNED_COLOUR = (0.35, 0.35, 0.38, 1.0)  # unassigned raw points (ghosts, unlabeled frames)
_GOLDEN = 0.6180339887498949


# ---------------------------------------------------------------------------------- take
def _labeling(result, what: str = "result") -> tuple[np.ndarray, np.ndarray]:
    """(marker_points (F, M, 3) float64 with partial points blanked, filled (F, M) bool)."""
    points, filled = getattr(result, "marker_points", None), getattr(result, "marker_filled", None)
    if points is None or filled is None:
        raise ValueError(f"{what}: the solve did not label the take's points (marker_points / marker_filled are "
                         "None); only a tracking solve gives labeled trajectories to export")
    points = np.array(points, dtype=np.float64)
    filled = np.asarray(filled, dtype=bool)
    frames = np.asarray(result.frames)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[0] != len(frames):
        raise ValueError(f"{what}: marker_points must be ({len(frames)}, M, 3), got {points.shape}")
    if filled.shape != points.shape[:2]:
        raise ValueError(f"{what}: marker_filled must be {points.shape[:2]}, got {filled.shape}")
    if points.shape[1] > len(result.landmark_labels):
        raise ValueError(f"{what}: {points.shape[1]} markers but only {len(result.landmark_labels)} landmark labels")
    if len(frames) > 1 and not (np.diff(frames) == 1).all():
        raise ValueError(f"{what}: the solved frame numbers are not consecutive")
    present = np.isfinite(points).all(axis=2)
    points[~present] = np.nan
    return points, filled & present


def labeled_take(result) -> tuple[MarkerTake, np.ndarray]:
    """The labeled trajectories of a tracking solve as a labeled ``MarkerTake`` (core convention,
    one point per layout marker, the first M ``landmark_labels``) and the (F, M) bool flags of
    the gap-filled samples. Frames without a solved marker are invalid. ValueError for a result
    that did not label its points or solved no frame."""
    what = result.source_path or "result"
    points, filled = _labeling(result, what)
    valid = np.isfinite(points[..., 0]).any(axis=1)
    if not valid.any():
        raise ValueError(f"{what}: no frame has a labeled marker; nothing to export")
    take = MarkerTake(points=points, fps=float(result.mocap_framerate), valid=valid,
                      labels=list(result.landmark_labels[:points.shape[1]]), source_path=str(result.source_path or ""),
                      first_frame=int(np.asarray(result.frames)[0]) if len(result.frames) else 0)
    return take, filled


def _observed_residuals(result, points: np.ndarray, filled: np.ndarray, units: str) -> np.ndarray:
    """(F, M) residuals in `units`: distance to the solved body's marker where observed (a tiny
    positive value where that is unknown, which the writer rounds up to one step), 0 where
    gap-filled, NaN where missing."""
    num_markers = points.shape[1]
    fitted = getattr(result, "fitted_landmarks", None)
    distance = np.full(points.shape[:2], np.nan)
    if fitted is not None and np.shape(fitted)[:2] == (points.shape[0], len(result.landmark_labels)):
        distance = np.linalg.norm(points - np.asarray(fitted, dtype=np.float64)[:, :num_markers], axis=2)
    distance = distance / axes.METRES_PER_UNIT[units]
    present = np.isfinite(points[..., 0])
    observed = np.where(np.isfinite(distance) & (distance > 0), distance, 1e-9)
    return np.where(~present, np.nan, np.where(filled, 0.0, observed))


# ---------------------------------------------------------------------------------- files
def sidecar_path(path) -> Path:
    """Where the filled flags of a TRC / CSV export go: ``<stem>_filled.csv`` beside it."""
    path = Path(path)
    return path.with_name(path.stem + SIDECAR_SUFFIX)


def write_labeled_take(path, result, *, units: str | None = None, up_axis: str | None = None) -> list[Path]:
    """Write the labeled trajectories of a tracking solve to `path` (.c3d, .trc or .csv, by suffix)
    with the gap-filled samples flagged (see the module text). Returns the files written."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMAT_DEFAULTS:
        raise ValueError(f"{path}: cannot write labeled trajectories as '{suffix or '(no extension)'}'; "
                         f"supported: {', '.join(sorted(FORMAT_DEFAULTS))}")
    default_units, default_up = FORMAT_DEFAULTS[suffix]
    units = axes.canonical_units(units or default_units)
    up_axis = axes.canonical_up_axis(up_axis or default_up)
    take, filled = labeled_take(result)
    if suffix == ".c3d":
        residuals = _observed_residuals(result, take.points, filled, units)
        write_c3d(path, take, units=units, up_axis=up_axis, residuals=residuals)
        _append_c3d_group(path, C3D_GROUP, C3D_GROUP_DESCRIPTION, [
            ("FORMAT", "what wrote this file", [C3D_FORMAT]),
            ("RESIDUALS", "what the point residuals mean", list(C3D_RESIDUAL_TEXT)),
            ("LAYOUT", "marker layout of the labels", [str(getattr(result, "layout_name", "") or "")]),
            ("SOURCE", "the unlabeled take that was solved", [_c3d_text(str(result.source_path or ""))]),
        ])
        return [path]
    if suffix == ".trc":
        write_trc(path, take, units=units, up_axis=up_axis)
    else:
        write_csv_take(path, take, form="wide", units=units, up_axis=up_axis)
    sidecar = sidecar_path(path)
    _write_sidecar(sidecar, take, filled)
    return [path, sidecar]


def _write_sidecar(path: Path, take: MarkerTake, filled: np.ndarray) -> None:
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow([FRAME_COLUMN] + list(take.labels))
        for index, row in enumerate(filled):
            writer.writerow([take.first_frame + index] + [int(flag) for flag in row])


def read_filled_sidecar(path) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(frame numbers (F,), labels, filled (F, M) bool) from a ``<stem>_filled.csv`` (or from the
    TRC / CSV file it belongs to)."""
    path = Path(path)
    if not path.name.endswith(SIDECAR_SUFFIX):
        path = sidecar_path(path)
    with path.open(newline="", encoding="utf-8") as handle:
        rows = [row for row in csv.reader(handle) if row]
    if not rows or rows[0][:1] != [FRAME_COLUMN]:
        raise ValueError(f"{path}: not a filled-flags file (the first column must be '{FRAME_COLUMN}')")
    labels = rows[0][1:]
    try:
        values = np.array([[int(cell) for cell in row] for row in rows[1:]], dtype=np.int64)
        values = values.reshape(-1, len(labels) + 1)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return values[:, 0], labels, values[:, 1:] != 0


# ------------------------------------------------------------------- C3D parameter group
def _c3d_text(text: str) -> str:
    encoded = text.encode("latin-1", "replace")
    return encoded[-255:].decode("latin-1")  # a C3D string is at most 255 bytes; keep the file name end


def _append_c3d_group(path: Path, group: str, description: str, parameters: list[tuple[str, str, list[str]]]) -> None:
    """Add a parameter group of character parameters to a C3D file written by ``write_c3d`` (Intel
    processor): link it after the section's last record, grow the section by whole blocks if it
    must (moving the data and updating header word 9 and POINT:DATA_START)."""
    data = bytearray(path.read_bytes())
    start = (data[0] - 1) * 512
    if data[start + 3] != 84:
        raise ValueError(f"{path}: only Intel-format C3D parameter sections can be extended")
    old_blocks = data[start + 2]
    position, last, group_ids, data_start_at = start + 4, None, set(), None
    current_group = {}
    while True:
        name_length, group_id = struct.unpack_from("bb", data, position)
        name_length = abs(name_length)
        if name_length == 0:
            break
        name = bytes(data[position + 2:position + 2 + name_length]).decode("latin-1").upper()
        offset_at = position + 2 + name_length
        next_offset = struct.unpack_from("<h", data, offset_at)[0]
        body = offset_at + 2
        group_ids.add(abs(group_id))
        if group_id < 0:
            current_group[-group_id] = name
            end = body + 1 + data[body]
        else:
            dims = data[body + 2:body + 2 + data[body + 1]]
            value_at = body + 2 + len(dims)
            end = value_at + abs(struct.unpack_from("b", data, body)[0]) * math.prod(dims)
            end += 1 + data[end]
            if current_group.get(group_id) == "POINT" and name == "DATA_START":
                data_start_at = value_at
        last = (offset_at, end)
        if next_offset == 0:
            break
        position = offset_at + next_offset
    if last is None or data_start_at is None:
        raise ValueError(f"{path}: parameter section without POINT:DATA_START")

    # (name part, part after the next-offset word) of the group record and its parameters
    group_id = max(group_ids) + 1
    encoded_description = description.encode("latin-1")
    records = [(struct.pack("bb", len(group), -group_id) + group.encode("latin-1"),
                bytes([len(encoded_description)]) + encoded_description)]
    for name, text, strings in parameters:
        encoded = [s.encode("latin-1", "replace") for s in strings] or [b""]
        length = max(1, max(len(s) for s in encoded))
        if length > 255 or len(encoded) > 255:
            raise ValueError(f"C3D parameter {group}:{name}: at most 255 strings of at most 255 bytes")
        value = b"".join(s.ljust(length) for s in encoded)
        note = text.encode("latin-1")
        records.append((struct.pack("bb", len(name), group_id) + name.encode("latin-1"),
                        struct.pack("bBBB", -1, 2, length, len(encoded)) + value + bytes([len(note)]) + note))
    tail = bytearray()
    for index, (head, rest) in enumerate(records):
        next_offset = 0 if index == len(records) - 1 else len(rest) + 2
        tail += head + struct.pack("<h", next_offset) + rest

    last_offset_at, last_end = last
    struct.pack_into("<h", data, last_offset_at, last_end - last_offset_at)
    section = bytes(data[start:last_end]) + bytes(tail)
    blocks = -(-len(section) // 512)
    if blocks > 255:
        raise ValueError(f"{path}: the parameter section would exceed 255 blocks")
    extra = max(0, blocks - old_blocks)
    old_end = start + old_blocks * 512
    section = section.ljust((old_blocks + extra) * 512, b"\x00")
    out = data[:start] + section + data[old_end:]
    out[start + 2] = old_blocks + extra
    if extra:
        header_data_start = struct.unpack_from("<H", out, 16)[0] + extra
        struct.pack_into("<H", out, 16, header_data_start)
        struct.pack_into("<h", out, data_start_at, header_data_start)
    path.write_bytes(bytes(out))


# ---------------------------------------------------------------------------------- colours
def marker_palette(num_markers: int) -> np.ndarray:
    """(M, 4) RGBA, a stable colour per marker index: hues spread by the golden ratio (neighbouring
    indices far apart on the colour wheel), saturation and value alternating for more contrast."""
    index = np.arange(num_markers)
    hue = (index * _GOLDEN) % 1.0
    saturation = np.where(index % 2 == 0, 0.85, 0.6)
    value = np.where(index % 3 == 2, 0.75, 0.95)
    sector = np.floor(hue * 6.0).astype(int) % 6
    f = hue * 6.0 - np.floor(hue * 6.0)
    p, q, t = value * (1 - saturation), value * (1 - f * saturation), value * (1 - (1 - f) * saturation)
    rgb = np.choose(sector[None], [np.stack(c) for c in ((value, t, p), (q, value, p), (p, value, t),
                                                          (p, q, value), (t, p, value), (value, p, q))])
    return np.concatenate([rgb.T, np.ones((num_markers, 1))], axis=1).astype(np.float32)


def label_colours(point_labels, num_markers: int) -> np.ndarray:
    """(F, N, 4) float32 RGBA for (F, N) marker indices: each marker's ``marker_palette`` colour,
    ``UNASSIGNED_COLOUR`` for -1. ValueError for an index outside [-1, num_markers)."""
    labels = np.asarray(point_labels)
    if labels.size and (labels.min() < -1 or labels.max() >= num_markers):
        raise ValueError(f"point labels must be in [-1, {num_markers}), got {labels.min()}..{labels.max()}")
    palette = np.concatenate([marker_palette(num_markers), np.asarray([UNASSIGNED_COLOUR], dtype=np.float32)])
    return palette[np.where(labels >= 0, labels, num_markers)]
