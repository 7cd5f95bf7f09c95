"""MarkerTake, the in-memory form of every recording, and the reader-side pipeline shared by
all formats: pick units/up axis (file value or override), screen frames for corruption,
convert to core axes, build the take.

Frame screening (``screen_frames``) is the one place that decides whether a frame is usable;
readers never crash on a bad frame, they mark it invalid, blank its points and count it in
``MarkerTake.skipped`` under one of the ``SKIP_*`` reasons. A read that leaves no valid frame
at all is an error (``TakeReadError``): there is nothing to solve.

Warnings, one mechanism for every reader: a reader hands what it noticed (a field it could
not trust, data it dropped or reinterpreted) to ``assemble_take`` as (field, message) pairs;
``assemble_take`` stores them, with its own (labels made unique, bad channels blanked), in
``MarkerTake.warnings`` (for import reports) and emits each as a ``TakeReadWarning``.
"""

from __future__ import annotations

import warnings as _warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from . import axes

# A frame reporting more points than this is treated as corrupt: no optical setup we target
# tracks that many markers, and a garbage frame of that size would dominate memory and time.
MAX_POINTS_PER_FRAME = 5000

# Upper bound on a plausible frame rate (Hz); above it the rate field is garbage.
MAX_FPS = 100_000.0

# Reasons a frame is skipped (keys of MarkerTake.skipped).
SKIP_NO_VISIBLE_POINTS = "no_visible_points"
SKIP_TOO_MANY_POINTS = "too_many_points"
SKIP_NON_FINITE = "non_finite"
SKIP_TRUNCATED = "truncated"          # declared in the header but cut off in the file (not stored)
SKIP_UNPARSEABLE = "unparseable"      # text row with a value that is not a number
SKIP_FRAME_GAP = "frame_number_gap"   # text formats: frame numbers missing between rows
SKIP_MARKED_INVALID = "marked_invalid"  # the file itself flags the frame invalid (NPZ `valid`)
SKIP_BAD_FRAME_NUMBER = "bad_frame_number"  # text row whose frame number is not an integer (rows, not stored)

# A point whose coordinates are corrupt (inf, or NaN in only some coordinates) in a frame where it
# is flagged present normally makes that frame invalid. A point corrupt in at least this many
# frames and in more than BAD_CHANNEL_FRACTION of them is a bad channel instead: its corrupt
# samples are blanked (missing) and the frames kept, so one bad channel never discards a take.
BAD_CHANNEL_MIN_FRAMES = 3
BAD_CHANNEL_FRACTION = 0.01

# A subject (median per-frame extent of at least SUBJECT_MARKERS markers) outside this range in
# metres is implausible: a file whose units make it so (metres labelled millimetres: 1.8 mm
# tall) is read in the units that make it plausible, with a warning (``units=`` forces).
PLAUSIBLE_SUBJECT_M = (0.02, 50.0)
SUBJECT_MARKERS = 5
SUBJECT_SAMPLE_FRAMES = 200


class TakeReadError(ValueError):
    """A recording that cannot be read. The message names the file and the field or frame."""

    def __init__(self, path, problem: str, *, field: str | None = None, frame: int | None = None):
        self.path = str(path)
        self.problem = problem
        self.field = field
        self.frame = frame
        where = [self.path]
        if field is not None:
            where.append(field)
        if frame is not None:
            where.append(f"frame {frame}")
        super().__init__(": ".join(where) + ": " + problem)

    def __reduce__(self):  # keyword-only fields: rebuild explicitly so the error pickles
        return _rebuild_take_read_error, (self.path, self.problem, self.field, self.frame)


def _rebuild_take_read_error(path, problem, field, frame) -> TakeReadError:
    return TakeReadError(path, problem, field=field, frame=frame)


class TakeReadWarning(UserWarning):
    """Something a reader noticed and worked around: what it did and what was dropped. The
    message names the file and the field, like ``TakeReadError``; the same text, without the
    file, is in ``MarkerTake.warnings``."""

    def __init__(self, path, problem: str, *, field: str | None = None):
        self.path = str(path)
        self.problem = problem
        self.field = field
        super().__init__(self.path + ": " + warning_text(field, problem))

    def __reduce__(self):
        return _rebuild_take_read_warning, (self.path, self.problem, self.field)


def _rebuild_take_read_warning(path, problem, field) -> TakeReadWarning:
    return TakeReadWarning(path, problem, field=field)


def warning_text(field: str | None, problem: str) -> str:
    """How a warning reads in ``MarkerTake.warnings``: 'FIELD: problem'."""
    return problem if not field else f"{field}: {problem}"


def unique_labels(labels: Sequence[str]) -> tuple[list[str], list[str]]:
    """(labels made unique, warning messages). An empty label becomes '*<index>' (the point's
    position, Vicon's name for an unlabeled trajectory); a repeated one gets '#2', '#3', ...
    ('LASI', 'LASI#2'). Names already in use are never produced twice."""
    out = [str(label) for label in labels]
    used = {label for label in out if label}
    empty, renamed = [], []
    for index, label in enumerate(out):
        if not label:
            candidate, bump = f"*{index}", 0
            while candidate in used:
                bump += 1
                candidate = f"*{index}_{bump}"
            out[index] = candidate
            used.add(candidate)
            empty.append(candidate)
    seen: set[str] = set()
    for index, label in enumerate(out):
        if label not in seen:
            seen.add(label)
            continue
        number = 2
        while f"{label}#{number}" in used:
            number += 1
        out[index] = f"{label}#{number}"
        used.add(out[index])
        seen.add(out[index])
        renamed.append(f"{label} -> {out[index]}")
    messages = []
    if empty:
        messages.append(f"{len(empty)} empty label(s) named {_listing(empty)}")
    if renamed:
        messages.append(f"{len(renamed)} duplicate label(s) made unique: {_listing(renamed)}")
    return out, messages


def _listing(items: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def strip_subject_prefix(label: str) -> str:
    """'Male:LFHD' -> 'LFHD' (Vicon prefixes marker names with the subject and a colon)."""
    return label.rsplit(":", 1)[-1].strip()


def strip_subject_prefixes(raw_labels: list[str]) -> list[str]:
    """Strip subject prefixes unless that would merge two distinct markers.

    With two subjects ('A:LFHD', 'B:LFHD') stripping would make labels ambiguous, so the
    labels are kept whole in that case.
    """
    stripped = [strip_subject_prefix(label) for label in raw_labels]
    distinct_raw = {label for label in raw_labels if label}
    distinct_stripped = {label for label in stripped if label}
    if len(distinct_stripped) < len(distinct_raw):
        return list(raw_labels)
    return stripped


def subject_size(points: np.ndarray, visible: np.ndarray | None = None) -> tuple[float | None, int]:
    """(median over sampled frames of the largest per-axis extent of the visible points, median
    visible points per frame), in the points' own units; (None, 0) when too few points."""
    if points.shape[0] == 0 or points.shape[1] == 0:
        return None, 0
    frames = np.unique(np.linspace(0, points.shape[0] - 1, min(points.shape[0], SUBJECT_SAMPLE_FRAMES)).astype(int))
    sample = np.array(points[frames], dtype=np.float64)
    present = ~np.isnan(sample).any(axis=2) if visible is None else np.asarray(visible)[frames]
    present &= np.isfinite(sample).all(axis=2)
    sample[~present] = np.nan
    counts = present.sum(axis=1)
    enough = counts >= min(SUBJECT_MARKERS, max(2, points.shape[1]))
    if not enough.any():
        return None, 0
    extents = np.nanmax(sample[enough], axis=1) - np.nanmin(sample[enough], axis=1)
    return float(np.median(extents.max(axis=1))), int(np.median(counts))


def plausible_units(size: float | None, markers: int, units: str) -> tuple[str, str | None]:
    """(units to read with, warning or None): `units` unless a subject of `size` (in those
    units, from ``subject_size``) would be implausibly small or large and other units make it
    plausible."""
    if not size or size <= 0 or markers < SUBJECT_MARKERS:
        return units, None
    metres = size * axes.METRES_PER_UNIT[units]
    low, high = PLAUSIBLE_SUBJECT_M
    if low <= metres <= high:
        return units, None
    best = min(axes.METRES_PER_UNIT, key=lambda name: abs(np.log10(size * axes.METRES_PER_UNIT[name])))
    best_metres = size * axes.METRES_PER_UNIT[best]
    if best == units or not low <= best_metres <= high:
        return units, None
    return best, (f"the subject would be {_length(metres)} tall in {units}: the values are {best}, read as "
                  f"{best} ({_length(best_metres)}); pass units='{units}' to keep {units}")


def _length(metres: float) -> str:
    if metres >= 1:
        return f"{metres:.3g} m"
    if metres >= 0.01:
        return f"{metres * 100:.3g} cm"
    return f"{metres * 1000:.3g} mm"


def _frame_blocks(points: np.ndarray, values: int = 1 << 22):
    """Views of `points` (F, N, ...) a few million values at a time, for checks whose
    temporaries would otherwise be as large as the take."""
    per_frame = max(1, int(np.prod(points.shape[1:])))
    step = max(1, values // per_frame)
    for start in range(0, points.shape[0], step):
        yield points[start:start + step]


@dataclass
class MarkerTake:
    """A marker recording in core convention.

    points:  float64 (F, N, 3) metres, Y up, right-handed; NaN (all three coordinates) marks
             a missing point. Invalid frames as produced by the readers hold only NaN.
    valid:   bool (F,); False for frames skipped as corrupt (see ``skipped``).
    labels:  N marker names with subject prefixes stripped, or None for unlabeled data.
    raw_labels: the labels as stored in the file, whitespace padding removed (None when
             unlabeled).
    fps:     frames per second.
    source_path / source_units / source_up_axis: where the data came from and the
             convention it was stored in ("mm"/"cm"/"m", "y"/"z").
    first_frame: the file's own number for frame 0 (C3D and TRC count from 1).
    skipped: frames skipped while reading, by reason (``SKIP_*``). Truncated frames are
             counted here but are not part of ``points``.
    warnings: what the reader noticed and worked around, 'FIELD: what was done' (also emitted
             as ``TakeReadWarning``); empty for a clean read.
    non_markers: entries of the file that are not marker positions and were left out of
             ``points`` (C3D model outputs: type group such as 'ANGLES', 'FORCES',
             'MODELED_MARKERS' -> labels), so an import report can name them.
    source_vertical: the file's signed axis read as up ('+Z', '-Y', '+X', ...), '' when the
             reader does not record it; ``source_up_axis`` names the frame the points were
             converted from after that axis was turned to +Z (or +Y).
    """

    points: np.ndarray
    fps: float
    valid: np.ndarray | None = None
    labels: list[str] | None = None
    raw_labels: list[str] | None = None
    source_path: str = ""
    source_units: str = axes.CORE_UNITS
    source_up_axis: str = axes.CORE_UP_AXIS
    first_frame: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    non_markers: dict[str, list[str]] = field(default_factory=dict)
    source_vertical: str = ""

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"MarkerTake.points must have shape (F, N, 3), got {points.shape}")
        # Checked a block of frames at a time: takes can hold hundreds of MB of points.
        if any(np.isinf(block).any() for block in _frame_blocks(points)):
            raise ValueError("MarkerTake.points must be finite or NaN (missing), found inf")
        for block in _frame_blocks(points):
            nan = np.isnan(block)
            if (nan.any(axis=2) != nan.all(axis=2)).any():
                raise ValueError("MarkerTake.points: a point must be fully NaN (missing) or fully finite")
        self.points = points

        num_frames = points.shape[0]
        if self.valid is None:
            self.valid = np.ones(num_frames, dtype=bool)
        valid = np.asarray(self.valid)
        if valid.dtype != np.bool_:
            raise ValueError(f"MarkerTake.valid must be bool, got {valid.dtype}")
        if valid.shape != (num_frames,):
            raise ValueError(f"MarkerTake.valid must have shape ({num_frames},), got {valid.shape}")
        self.valid = valid

        fps = float(self.fps)
        if not (np.isfinite(fps) and 0.0 < fps <= MAX_FPS):
            raise ValueError(f"MarkerTake.fps must be in (0, {MAX_FPS:g}], got {self.fps!r}")
        self.fps = fps

        for name in ("labels", "raw_labels"):
            value = getattr(self, name)
            if value is None:
                continue
            value = [str(label) for label in value]
            if len(value) != points.shape[1]:
                raise ValueError(f"MarkerTake.{name} has {len(value)} entries for {points.shape[1]} points")
            setattr(self, name, value)
        if self.raw_labels is None and self.labels is not None:
            self.raw_labels = list(self.labels)

        self.source_units = axes.canonical_units(self.source_units)
        self.source_up_axis = axes.canonical_up_axis(self.source_up_axis)
        self.first_frame = int(self.first_frame)
        self.skipped = {str(reason): int(count) for reason, count in self.skipped.items()}
        self.warnings = [str(text) for text in self.warnings]
        self.non_markers = {str(group): [str(label) for label in labels]
                            for group, labels in self.non_markers.items()}
        self.source_vertical = str(self.source_vertical)

    @property
    def num_frames(self) -> int:
        return self.points.shape[0]

    @property
    def num_points(self) -> int:
        return self.points.shape[1]

    @property
    def visible(self) -> np.ndarray:
        """(F, N) bool: the point is present (not NaN)."""
        return ~np.isnan(self.points[..., 0])

    def frame_points(self, index: int) -> np.ndarray:
        """The visible points of frame `index` as (K, 3), in marker order, no NaN."""
        frame = self.points[index]
        return frame[~np.isnan(frame[:, 0])]

    def subset(self, frames: slice = slice(None)) -> MarkerTake:
        """A take holding only `frames` (a slice). A step k divides fps by k; first_frame
        follows the first kept frame. ``skipped`` still describes the source file."""
        if not isinstance(frames, slice):
            raise TypeError(f"subset(frames=...) takes a slice, got {type(frames).__name__}")
        start, _, step = frames.indices(self.num_frames)
        if step <= 0:
            raise ValueError("subset(frames=...) needs a positive step")
        return replace(
            self,
            points=self.points[frames].copy(),
            valid=self.valid[frames].copy(),
            fps=self.fps / step,
            first_frame=self.first_frame + start,
            labels=None if self.labels is None else list(self.labels),
            raw_labels=None if self.raw_labels is None else list(self.raw_labels),
            skipped=dict(self.skipped),
            warnings=list(self.warnings),
            non_markers={group: list(labels) for group, labels in self.non_markers.items()},
        )

    def exported_points(self) -> np.ndarray:
        """Points as the writers store them: invalid frames blanked so they read back invalid."""
        points = self.points.copy()
        points[~self.valid] = np.nan
        return points


@dataclass
class FrameScreen:
    """Result of ``screen_frames``: cleaned points, per-frame validity, skip counts, and the
    bad channels (point index -> samples blanked) that were kept from discarding frames."""

    points: np.ndarray
    valid: np.ndarray
    skipped: dict[str, int]
    bad_channels: dict[int, int] = field(default_factory=dict)


def screen_frames(
    points: np.ndarray,
    *,
    visible: np.ndarray | None = None,
    point_counts: np.ndarray | None = None,
    rejected: Mapping[str, np.ndarray] | None = None,
    copy: bool = True,
) -> FrameScreen:
    """Mark corrupt frames invalid and blank them, counting each frame under one reason.

    points:       (F, N, 3) raw values in any units; NaN in all three coordinates = missing.
    visible:      (F, N) bool, for formats that flag presence separately (C3D residuals);
                  default: a point is visible unless all three coordinates are NaN.
    point_counts: (F,) int, points the file declared per frame when that can exceed what
                  `points` holds (long CSV keeps oversized frames out of the array).
    rejected:     reason -> (F,) bool, frames the reader already found bad (unparseable
                  rows, gaps, flagged invalid). These take precedence over the checks below.
    copy:         False: clean a float64 `points` in place (large takes: no second copy).

    Reasons, first match wins: reader rejections, too many points, non-finite values in a
    visible point (inf, or NaN in only some coordinates), no visible points. A point with
    non-finite values in many frames is a bad channel (see ``BAD_CHANNEL_MIN_FRAMES``): its
    corrupt samples are blanked instead and do not invalidate their frames.
    """
    if copy or not (isinstance(points, np.ndarray) and points.dtype == np.float64):
        points = np.array(points, dtype=np.float64)  # own copy: invalid frames get blanked below
    num_frames = points.shape[0]
    if visible is None:
        visible = np.concatenate([~np.isnan(block).all(axis=2) for block in _frame_blocks(points)]) \
            if num_frames else np.zeros(points.shape[:2], dtype=bool)
    else:
        visible = np.array(visible, dtype=bool)  # own copy: bad-channel samples get cleared

    corrupt = np.zeros(visible.shape, dtype=bool)
    start = 0
    for block in _frame_blocks(points):
        end = start + block.shape[0]
        corrupt[start:end] = visible[start:end] & ~np.isfinite(block).all(axis=2)
        start = end
    corrupt_frames = corrupt.any(axis=1)
    bad_channels: dict[int, int] = {}
    if corrupt_frames.any():
        per_channel = corrupt.sum(axis=0)
        bad = (per_channel >= BAD_CHANNEL_MIN_FRAMES) & (per_channel > BAD_CHANNEL_FRACTION * num_frames)
        for index in np.flatnonzero(bad):
            bad_channels[int(index)] = int(per_channel[index])
            visible[corrupt[:, index], index] = False
            corrupt[:, index] = False
    counts = visible.sum(axis=1) if point_counts is None else np.asarray(point_counts)

    reason_of_frame = np.full(num_frames, "", dtype=object)

    def assign(reason: str, mask: np.ndarray) -> None:
        reason_of_frame[mask & (reason_of_frame == "")] = reason

    for reason, mask in (rejected or {}).items():
        assign(reason, np.asarray(mask, dtype=bool))
    assign(SKIP_TOO_MANY_POINTS, counts > MAX_POINTS_PER_FRAME)
    # A frame left empty by blanking its bad channels is still a corrupt frame, not an empty one.
    assign(SKIP_NON_FINITE, corrupt.any(axis=1) | (corrupt_frames & (counts == 0)))
    assign(SKIP_NO_VISIBLE_POINTS, counts == 0)

    valid = reason_of_frame == ""
    points[~visible] = np.nan
    points[~valid] = np.nan
    reasons, frame_counts = np.unique(reason_of_frame[~valid].astype(str), return_counts=True)
    return FrameScreen(points, valid, {str(r): int(c) for r, c in zip(reasons, frame_counts)}, bad_channels)


def choose_setting(override: str | None, declared: str | None, *, declared_field: str,
                   argument: str) -> tuple[str | None, str]:
    """(value, where it came from) for a units/up-axis setting: the caller's override wins."""
    if override is not None:
        return override, f"{argument}= argument"
    return declared, declared_field


def _checked_setting(canonical, value, path, field: str, argument: str) -> str:
    """canonical(value), or a TakeReadError naming the field and how to override it."""
    try:
        return canonical(value)
    except ValueError as error:
        hint = "" if field.endswith("argument") else f"; pass {argument}= to override"
        raise TakeReadError(path, f"{error}{hint}", field=field) from None


def checked_units(units: tuple[str, str], path) -> str:
    """The canonical units of a (value, field) choice, or a TakeReadError naming the field."""
    return _checked_setting(axes.canonical_units, units[0], path, units[1], "units")


def assemble_take(
    points: np.ndarray,
    *,
    path,
    fps: float,
    units: tuple[str, str],
    up_axis: tuple[str, str],
    fps_field: str = "frame rate",
    raw_labels: list[str] | None = None,
    first_frame: int = 0,
    visible: np.ndarray | None = None,
    point_counts: np.ndarray | None = None,
    rejected: Mapping[str, np.ndarray] | None = None,
    extra_skipped: Mapping[str, int] | None = None,
    notes: Sequence[tuple[str | None, str]] = (),
    in_core: bool = False,
    non_markers: Mapping[str, list[str]] | None = None,
    source_vertical: str = "",
    warn_stacklevel: int = 3,
) -> MarkerTake:
    """The last step of every reader: validate settings, screen frames, convert, build.

    points are raw (F, N, 3) in the file's units and axes; units and up_axis are
    (value, field it came from) pairs so errors name the field; extra_skipped carries frames
    the reader could not even store (truncated data). notes: the reader's warnings as
    (field, message) pairs. in_core: `points` is a float64 array the reader already converted
    to the core convention (metres, Y up); it is screened in place, not copied (large takes).
    Labels are made unique (``unique_labels``), with a warning, whatever the format.
    """
    units_value, units_field = units
    up_value, up_field = up_axis
    source_units = _checked_setting(axes.canonical_units, units_value, path, units_field, "units")
    source_up_axis = _checked_setting(axes.canonical_up_axis, up_value, path, up_field, "up_axis")
    fps = float(fps)
    if not (np.isfinite(fps) and 0.0 < fps <= MAX_FPS):
        raise TakeReadError(path, f"frame rate {fps!r} Hz is not in (0, {MAX_FPS:g}]", field=fps_field)

    notes = list(notes)
    points = np.asarray(points)
    if points.shape[0] == 0:
        raise TakeReadError(path, "the recording has no frames")
    screen = screen_frames(points, visible=visible, point_counts=point_counts, rejected=rejected,
                           copy=not in_core)
    skipped = dict(screen.skipped)
    for reason, count in (extra_skipped or {}).items():
        if count:
            skipped[reason] = skipped.get(reason, 0) + int(count)
    if not screen.valid.any():
        summary = ", ".join(f"{count} {reason}" for reason, count in sorted(skipped.items()))
        raise TakeReadError(path, f"no usable frame in {points.shape[0]} ({summary})")

    labels = None
    if raw_labels is not None:
        raw_labels = [str(label).strip() for label in raw_labels]
        labels, label_notes = unique_labels(strip_subject_prefixes(raw_labels))
        notes += [("labels", message) for message in label_notes]
    for index, count in sorted(screen.bad_channels.items()):
        name = labels[index] if labels is not None else f"point {index}"
        notes.append(("points", f"{name!r} holds non-finite coordinates in {count} frames where it is "
                      "flagged present: a bad channel, read as missing there (frames kept)"))
    core_points = screen.points if in_core else axes.to_core(screen.points, source_units, source_up_axis)
    texts = [warning_text(field_name, message) for field_name, message in notes]
    for field_name, message in notes:
        _warnings.warn(TakeReadWarning(path, message, field=field_name), stacklevel=warn_stacklevel)
    return MarkerTake(
        points=core_points,
        fps=fps,
        valid=screen.valid,
        labels=labels,
        raw_labels=raw_labels,
        source_path=str(path),
        source_units=source_units,
        source_up_axis=source_up_axis,
        first_frame=first_frame,
        skipped=skipped,
        warnings=texts,
        non_markers=dict(non_markers or {}),
        source_vertical=source_vertical,
    )


# ----------------------------------------------------------- helpers for the text readers


def parse_text_values(cells: list[str], count: int) -> np.ndarray | None:
    """`count` numbers from text cells: blank or 'nan' -> NaN (missing); absent trailing
    cells -> NaN; extra cells must be blank. None when a cell is not a number."""
    values = np.full(count, np.nan)
    try:
        for index, cell in enumerate(cells[:count]):
            cell = cell.strip()
            if cell:
                values[index] = float(cell)
    except ValueError:
        return None
    if any(cell.strip() for cell in cells[count:]):
        return None
    return values


def parse_frame_number(cell: str) -> int | None:
    """'12' or '12.0' -> 12; None when the cell is not an integral number."""
    try:
        value = float(cell)
    except ValueError:
        return None
    return int(value) if value.is_integer() else None
