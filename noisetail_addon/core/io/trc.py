"""TRC (Motion Analysis / OpenSim track row column) reader and writer.

Layout, tab separated:

    PathFileType  4  (X/Y/Z)  name.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    120  120  2751  42  mm  120  1  2751
    Frame#  Time  LFHD  <tab>  <tab>  RFHD ...
            X1  Y1  Z1  X2  Y2  Z2 ...
    <optional blank line>
    1  0.000  x1  y1  z1  x2 ...

A blank cell is a missing coordinate. Rows are consecutive frames; the first row's Frame#
becomes ``first_frame``. TRC has no up-axis field: we assume Y up (OpenSim's convention)
unless ``up_axis=`` says otherwise. Fewer data rows than NumFrames count as truncated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import axes
from .take import (SKIP_TRUNCATED, SKIP_UNPARSEABLE, MarkerTake, TakeReadError, assemble_take,
                   choose_setting, parse_frame_number, parse_text_values)

DEFAULT_UP_AXIS = "y"
HEADER_LINES = 5  # PathFileType, keys, values, labels, X1/Y1/Z1
SEPARATOR = "\t"
NUMBER_FORMAT = ".10g"  # about 1e-7 mm / 1e-10 m resolution: lossless enough for float64 round trips


def read_trc(path, *, units: str | None = None, up_axis: str | None = None) -> MarkerTake:
    """Read a TRC file. `units` overrides the Units field; `up_axis` defaults to 'y'."""
    path = Path(path)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    if len(lines) < HEADER_LINES:
        raise TakeReadError(path, f"only {len(lines)} lines; a TRC header has {HEADER_LINES}", field="header")
    if not lines[0].startswith("PathFileType"):
        raise TakeReadError(path, "first line does not start with 'PathFileType': not a TRC file", field="header")

    keys = [cell.strip() for cell in lines[1].split(SEPARATOR)]
    values = [cell.strip() for cell in lines[2].split(SEPARATOR)]
    header = dict(zip(keys, values))

    def header_number(key: str) -> float:
        try:
            return float(header[key])
        except (KeyError, ValueError):
            raise TakeReadError(path, f"missing or not a number: {header.get(key)!r}", field=key) from None

    fps = header_number("DataRate")
    num_markers = int(header_number("NumMarkers"))
    declared_frames = int(header_number("NumFrames"))
    if num_markers <= 0:
        raise TakeReadError(path, f"{num_markers} markers", field="NumMarkers")

    labels = [cell.strip() for cell in lines[3].split(SEPARATOR)[2:] if cell.strip()]
    if len(labels) != num_markers:
        raise TakeReadError(path, f"labels row names {len(labels)} markers, header says {num_markers}",
                            field="NumMarkers")

    rows = [line.split(SEPARATOR) for line in lines[HEADER_LINES:] if line.strip()]
    if not rows:
        raise TakeReadError(path, "no data rows (zero frames)", field="data")
    points = np.full((len(rows), num_markers * 3), np.nan)
    unparseable = np.zeros(len(rows), dtype=bool)
    for index, cells in enumerate(rows):
        row_values = parse_text_values(cells[2:], num_markers * 3)
        if row_values is None:
            unparseable[index] = True
        else:
            points[index] = row_values

    first_frame = parse_frame_number(rows[0][0])
    if first_frame is None:
        first_frame = parse_frame_number(header.get("OrigDataStartFrame", "1")) or 1

    return assemble_take(
        points.reshape(len(rows), num_markers, 3),
        path=path,
        fps=fps,
        fps_field="DataRate",
        units=choose_setting(units, header.get("Units"), declared_field="Units", argument="units"),
        up_axis=choose_setting(up_axis, DEFAULT_UP_AXIS, argument="up_axis",
                               declared_field="TRC up axis (not stored; assumed Y up)"),
        raw_labels=labels,
        first_frame=first_frame,
        rejected={SKIP_UNPARSEABLE: unparseable},
        extra_skipped={SKIP_TRUNCATED: max(declared_frames - len(rows), 0)},
    )


def write_trc(path, take: MarkerTake, *, units: str | None = None, up_axis: str = DEFAULT_UP_AXIS) -> None:
    """Write `take` as TRC in `units` (default: the take's source units) with `up_axis` up.

    Unlabeled takes get labels Marker1..MarkerN. Invalid frames are written with every
    coordinate blank, so they read back invalid."""
    path = Path(path)
    units = axes.canonical_units(units or take.source_units)
    labels = take.labels if take.labels is not None else [f"Marker{i + 1}" for i in range(take.num_points)]
    if any(SEPARATOR in label or not label.strip() for label in labels):
        raise ValueError("TRC labels must be non-empty and contain no tabs")
    coordinates = axes.from_core(take.exported_points(), units, up_axis).reshape(take.num_frames, -1)

    num_frames, num_markers = take.num_frames, take.num_points
    rate = format(take.fps, NUMBER_FORMAT)
    lines = [
        SEPARATOR.join(["PathFileType", "4", "(X/Y/Z)", path.name]),
        SEPARATOR.join(["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
                        "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]),
        SEPARATOR.join([rate, rate, str(num_frames), str(num_markers), units,
                        rate, str(take.first_frame), str(num_frames)]),
        SEPARATOR.join(["Frame#", "Time"] + [cell for label in labels for cell in (label, "", "")]),
        SEPARATOR.join(["", ""] + [f"{axis}{i + 1}" for i in range(num_markers) for axis in "XYZ"]),
        "",
    ]
    for index, row in enumerate(coordinates):
        cells = ["" if np.isnan(value) else format(value, NUMBER_FORMAT) for value in row]
        lines.append(SEPARATOR.join([str(take.first_frame + index), f"{index / take.fps:.6f}"] + cells))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
