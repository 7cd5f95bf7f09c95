"""MarkerTake, the in-memory form of every recording, and the reader-side pipeline shared by
all formats: pick units/up axis (file value or override), screen frames for corruption,
convert to core axes, build the take.

Frame screening (``screen_frames``) is the one place that decides whether a frame is usable;
readers never crash on a bad frame, they mark it invalid, blank its points and count it in
``MarkerTake.skipped`` under one of the ``SKIP_*`` reasons. A read that leaves no valid frame
at all is an error (``TakeReadError``): there is nothing to solve.
"""

from __future__ import annotations

from collections.abc import Mapping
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

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError(f"MarkerTake.points must have shape (F, N, 3), got {points.shape}")
        if np.isinf(points).any():
            raise ValueError("MarkerTake.points must be finite or NaN (missing), found inf")
        nan_per_point = np.isnan(points).sum(axis=2)
        if ((nan_per_point != 0) & (nan_per_point != 3)).any():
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
        )

    def exported_points(self) -> np.ndarray:
        """Points as the writers store them: invalid frames blanked so they read back invalid."""
        points = self.points.copy()
        points[~self.valid] = np.nan
        return points


@dataclass
class FrameScreen:
    """Result of ``screen_frames``: cleaned points, per-frame validity, skip counts."""

    points: np.ndarray
    valid: np.ndarray
    skipped: dict[str, int]


def screen_frames(
    points: np.ndarray,
    *,
    visible: np.ndarray | None = None,
    point_counts: np.ndarray | None = None,
    rejected: Mapping[str, np.ndarray] | None = None,
) -> FrameScreen:
    """Mark corrupt frames invalid and blank them, counting each frame under one reason.

    points:       (F, N, 3) raw values in any units; NaN in all three coordinates = missing.
    visible:      (F, N) bool, for formats that flag presence separately (C3D residuals);
                  default: a point is visible unless all three coordinates are NaN.
    point_counts: (F,) int, points the file declared per frame when that can exceed what
                  `points` holds (long CSV keeps oversized frames out of the array).
    rejected:     reason -> (F,) bool, frames the reader already found bad (unparseable
                  rows, gaps, flagged invalid). These take precedence over the checks below.

    Reasons, first match wins: reader rejections, too many points, non-finite values in a
    visible point (inf, or NaN in only some coordinates), no visible points.
    """
    points = np.array(points, dtype=np.float64)  # own copy: invalid frames get blanked below
    if visible is None:
        visible = ~np.isnan(points).all(axis=2)
    counts = visible.sum(axis=1) if point_counts is None else np.asarray(point_counts)

    num_frames = points.shape[0]
    reason_of_frame = np.full(num_frames, "", dtype=object)

    def assign(reason: str, mask: np.ndarray) -> None:
        reason_of_frame[mask & (reason_of_frame == "")] = reason

    for reason, mask in (rejected or {}).items():
        assign(reason, np.asarray(mask, dtype=bool))
    assign(SKIP_TOO_MANY_POINTS, counts > MAX_POINTS_PER_FRAME)
    assign(SKIP_NON_FINITE, (visible & ~np.isfinite(points).all(axis=2)).any(axis=1))
    assign(SKIP_NO_VISIBLE_POINTS, counts == 0)

    valid = reason_of_frame == ""
    points[~visible] = np.nan
    points[~valid] = np.nan
    reasons, frame_counts = np.unique(reason_of_frame[~valid].astype(str), return_counts=True)
    return FrameScreen(points, valid, {str(r): int(c) for r, c in zip(reasons, frame_counts)})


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
) -> MarkerTake:
    """The last step of every reader: validate settings, screen frames, convert, build.

    points are raw (F, N, 3) in the file's units and axes; units and up_axis are
    (value, field it came from) pairs so errors name the field; extra_skipped carries frames
    the reader could not even store (truncated data).
    """
    units_value, units_field = units
    up_value, up_field = up_axis
    source_units = _checked_setting(axes.canonical_units, units_value, path, units_field, "units")
    source_up_axis = _checked_setting(axes.canonical_up_axis, up_value, path, up_field, "up_axis")
    fps = float(fps)
    if not (np.isfinite(fps) and 0.0 < fps <= MAX_FPS):
        raise TakeReadError(path, f"frame rate {fps!r} Hz is not in (0, {MAX_FPS:g}]", field=fps_field)

    points = np.asarray(points)
    if points.shape[0] == 0:
        raise TakeReadError(path, "the recording has no frames")
    screen = screen_frames(points, visible=visible, point_counts=point_counts, rejected=rejected)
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
        labels = strip_subject_prefixes(raw_labels)
    return MarkerTake(
        points=axes.to_core(screen.points, source_units, source_up_axis),
        fps=fps,
        valid=screen.valid,
        labels=labels,
        raw_labels=raw_labels,
        source_path=str(path),
        source_units=source_units,
        source_up_axis=source_up_axis,
        first_frame=first_frame,
        skipped=skipped,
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
