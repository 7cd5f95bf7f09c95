"""CSV marker recordings in two documented forms (comma separated, one header row).

Wide form, labeled, one row per frame:

    frame,LFHD_x,LFHD_y,LFHD_z,RFHD_x,RFHD_y,RFHD_z
    1,0.12,1.71,0.05,,,
    2,0.12,1.72,0.05,0.21,1.70,0.06

    Every marker has three columns named <label>_x, <label>_y, <label>_z. An empty cell (or
    'nan') is a missing coordinate.

Long form, unlabeled, one row per point (a variable number of points per frame):

    frame,x,y,z
    1,0.12,1.71,0.05
    1,0.21,1.70,0.06
    2,,,

    Rows with the same frame number are that frame's points, in row order (there is no
    identity across frames). A row with empty x, y, z keeps a frame without points on the
    timeline. Frames with more than MAX_POINTS_PER_FRAME points are skipped.

Both forms: frame numbers are integers; the smallest is ``first_frame``, and numbers missing
between it and the largest become empty frames (counted as ``frame_number_gap``). A row whose
frame number is not an integer cannot be placed on the timeline: it is left out, counted as
``bad_frame_number`` (rows; in the wide form one row is one frame) and reported in a warning;
a file with no row numbered at all is an error. CSV holds no metadata, so the frame rate must
be given (``fps=``) and units / up axis are arguments (default metres, Y up: the core
convention; without ``units=``, a subject that would be implausibly large or small in metres
is read in the units that fit, with a warning).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from . import axes
from .take import (MAX_POINTS_PER_FRAME, SKIP_BAD_FRAME_NUMBER, SKIP_FRAME_GAP, SKIP_UNPARSEABLE, MarkerTake,
                   TakeReadError, assemble_take, choose_setting, parse_frame_number, parse_text_values,
                   plausible_units, subject_size)

FRAME_COLUMN = "frame"
LONG_FORM_HEADER = [FRAME_COLUMN, "x", "y", "z"]
AXIS_SUFFIXES = ("_x", "_y", "_z")
NUMBER_FORMAT = ".10g"
# Filling frame-number gaps costs memory; a jump beyond this many frames means the frame
# column is not a frame counter.
MAX_GAP_FRAMES = 100_000


def _wide_labels(header: list[str], path) -> list[str]:
    columns = header[1:]
    if not columns or len(columns) % 3:
        raise TakeReadError(path, f"{len(columns)} coordinate columns; the wide form needs three per "
                            "marker (<label>_x, <label>_y, <label>_z)", field="header")
    labels = []
    for start in range(0, len(columns), 3):
        triple = [name.strip() for name in columns[start:start + 3]]
        label = triple[0][:-2]
        if [name.lower() for name in triple] != [(label + suffix).lower() for suffix in AXIS_SUFFIXES] or not label:
            raise TakeReadError(path, f"columns {triple} are not <label>_x, <label>_y, <label>_z",
                                field="header")
        labels.append(label)
    return labels


def _frame_slots(frame_numbers: list[int], path) -> tuple[int, np.ndarray, int]:
    """(first frame, slot of each row, number of frames including gaps)."""
    numbers = np.asarray(frame_numbers, dtype=np.int64)
    first, last = int(numbers.min()), int(numbers.max())
    num_frames = last - first + 1
    if num_frames - len(np.unique(numbers)) > MAX_GAP_FRAMES:
        raise TakeReadError(path, f"frame numbers run from {first} to {last} with more than "
                            f"{MAX_GAP_FRAMES} missing", field=FRAME_COLUMN)
    return first, numbers - first, num_frames


def read_csv_take(path, *, fps: float | None = None, units: str | None = None,
                  up_axis: str | None = None) -> MarkerTake:
    """Read either CSV form (see the module docstring). `fps` is required."""
    path = Path(path)
    if fps is None:
        raise TakeReadError(path, "CSV stores no frame rate; pass fps=", field="fps")
    with path.open(newline="", encoding="utf-8") as handle:
        rows = [row for row in csv.reader(handle) if any(cell.strip() for cell in row)]
    if not rows:
        raise TakeReadError(path, "empty file", field="header")
    header, rows = [cell.strip() for cell in rows[0]], rows[1:]
    if not header or header[0].lower() != FRAME_COLUMN:
        raise TakeReadError(path, f"first column is {header[:1]}, expected '{FRAME_COLUMN}'", field="header")
    if not rows:
        raise TakeReadError(path, "no data rows (zero frames)", field="data")

    frame_numbers, kept_rows, bad_rows = [], [], []
    for row_number, row in enumerate(rows, start=2):
        number = parse_frame_number(row[0])
        if number is None:
            bad_rows.append(f"row {row_number} ({row[0]!r})")
            continue
        frame_numbers.append(number)
        kept_rows.append(row)
    notes = []
    if bad_rows:
        if not kept_rows:
            raise TakeReadError(path, f"no row has an integer frame number (first: {bad_rows[0]})",
                                field=FRAME_COLUMN)
        shown = ", ".join(bad_rows[:5]) + (f", ... ({len(bad_rows) - 5} more)" if len(bad_rows) > 5 else "")
        notes.append((FRAME_COLUMN, f"{len(bad_rows)} row(s) whose frame number is not an integer left out: {shown}"))
    rows = kept_rows
    first_frame, slots, num_frames = _frame_slots(frame_numbers, path)

    long_form = [name.lower() for name in header] == LONG_FORM_HEADER
    labels = None if long_form else _wide_labels(header, path)
    values_per_row = 3 if long_form else 3 * len(labels)
    values = np.full((len(rows), values_per_row), np.nan)
    unparseable_rows = np.zeros(len(rows), dtype=bool)
    for index, row in enumerate(rows):
        row_values = parse_text_values(row[1:], values_per_row)
        if row_values is None:
            unparseable_rows[index] = True
        else:
            values[index] = row_values

    unparseable = np.zeros(num_frames, dtype=bool)
    unparseable[slots[unparseable_rows]] = True
    present = np.zeros(num_frames, dtype=bool)
    present[slots] = True
    if long_form:
        points, point_counts = _long_form_points(values, slots, num_frames)
    else:
        if len(np.unique(slots)) != len(slots):
            raise TakeReadError(path, "a frame number appears on more than one row (wide form has one "
                                "row per frame)", field=FRAME_COLUMN)
        points = np.full((num_frames, len(labels), 3), np.nan)
        points[slots] = values.reshape(len(rows), len(labels), 3)
        point_counts = None

    units_choice = choose_setting(units, axes.CORE_UNITS, argument="units",
                                  declared_field="CSV units (not stored; default metres)")
    if units is None:  # no units stored: a subject 1,700 m tall is in millimetres
        better, message = plausible_units(*subject_size(points), axes.CORE_UNITS)
        if message:
            notes.append(("CSV units", message))
            units_choice = (better, f"CSV units (not stored; {better} from the data)")

    return assemble_take(
        points,
        path=path,
        fps=fps,
        fps_field="fps= argument",
        units=units_choice,
        up_axis=choose_setting(up_axis, axes.CORE_UP_AXIS, argument="up_axis",
                               declared_field="CSV up axis (not stored; default Y up)"),
        raw_labels=labels,
        first_frame=first_frame,
        point_counts=point_counts,
        rejected={SKIP_UNPARSEABLE: unparseable, SKIP_FRAME_GAP: ~present},
        extra_skipped={SKIP_BAD_FRAME_NUMBER: len(bad_rows)},
        notes=notes,
    )


def _long_form_points(values: np.ndarray, slots: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of (x, y, z) -> (F, N, 3) padded with NaN, and the point count of every frame.

    A row with all three coordinates blank marks a frame but holds no point. Frames over
    MAX_POINTS_PER_FRAME stay out of the array (their count still flags them as corrupt), so
    one garbage frame cannot make every frame that wide.
    """
    has_point = ~np.isnan(values).all(axis=1)
    point_slots = slots[has_point]
    point_values = values[has_point]
    counts = np.bincount(point_slots, minlength=num_frames)
    kept = counts[point_slots] <= MAX_POINTS_PER_FRAME
    point_slots, point_values = point_slots[kept], point_values[kept]

    order = np.argsort(point_slots, kind="stable")  # row order within a frame is kept
    point_slots, point_values = point_slots[order], point_values[order]
    frame_starts = np.concatenate([[0], np.cumsum(np.bincount(point_slots, minlength=num_frames))[:-1]])
    rank_in_frame = np.arange(len(point_slots)) - frame_starts[point_slots]

    width = int(rank_in_frame.max()) + 1 if len(rank_in_frame) else 1
    points = np.full((num_frames, width, 3), np.nan)
    points[point_slots, rank_in_frame] = point_values
    return points, counts


def write_csv_take(path, take: MarkerTake, *, form: str | None = None, units: str = axes.CORE_UNITS,
                   up_axis: str = axes.CORE_UP_AXIS) -> None:
    """Write `take` in the 'wide' (default when labeled) or 'long' form.

    Unlabeled takes written wide get labels point1..pointN. Invalid frames are written
    without points (blank cells / a blank row), so they read back invalid."""
    form = form or ("wide" if take.labels is not None else "long")
    if form not in ("wide", "long"):
        raise ValueError(f"form must be 'wide' or 'long', got {form!r}")
    coordinates = axes.from_core(take.exported_points(), units, up_axis)
    frame_numbers = take.first_frame + np.arange(take.num_frames)

    def cell(value: float) -> str:
        return "" if np.isnan(value) else format(value, NUMBER_FORMAT)

    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        if form == "wide":
            labels = take.labels if take.labels is not None else [f"point{i + 1}" for i in range(take.num_points)]
            writer.writerow([FRAME_COLUMN] + [label + suffix for label in labels for suffix in AXIS_SUFFIXES])
            for number, frame in zip(frame_numbers, coordinates):
                writer.writerow([number] + [cell(value) for value in frame.reshape(-1)])
            return
        writer.writerow(LONG_FORM_HEADER)
        for number, frame in zip(frame_numbers, coordinates):
            visible = frame[~np.isnan(frame[:, 0])]
            if not len(visible):
                writer.writerow([number, "", "", ""])
            for point in visible:
                writer.writerow([number] + [cell(value) for value in point])
