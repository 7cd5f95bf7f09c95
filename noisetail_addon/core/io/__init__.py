"""Marker recording readers and writers (C3D, TRC, CSV, NPZ) producing ``MarkerTake``.

Every reader returns points in the core convention (metres, Y up, right-handed), marks
corrupt frames invalid instead of failing, and raises ``TakeReadError`` (a ValueError) naming
the file and field when the file as a whole cannot be read. Readers accept ``units=`` and
``up_axis=`` to override what the file declares (or the format's default).
"""

from __future__ import annotations

from pathlib import Path

from .c3d import read_c3d, write_c3d
from .csv_take import read_csv_take, write_csv_take
from .npz_take import read_npz_take, write_npz_take
from .take import MAX_POINTS_PER_FRAME, MarkerTake, TakeReadError
from .trc import read_trc, write_trc

READERS = {".c3d": read_c3d, ".trc": read_trc, ".csv": read_csv_take, ".npz": read_npz_take}
WRITERS = {".c3d": write_c3d, ".trc": write_trc, ".csv": write_csv_take, ".npz": write_npz_take}


def _unsupported(path, table: dict) -> str:
    suffix = Path(path).suffix.lower() or "(no extension)"
    return f"unsupported file type '{suffix}'; supported: {', '.join(sorted(table))}"


def read_take(path, **overrides) -> MarkerTake:
    """Read a recording, choosing the reader by extension. `overrides` go to the reader
    (units=, up_axis= for all; fps= is required for CSV)."""
    reader = READERS.get(Path(path).suffix.lower())
    if reader is None:
        raise TakeReadError(path, _unsupported(path, READERS), field="file extension")
    return reader(path, **overrides)


def write_take(path, take: MarkerTake, **options) -> None:
    """Write a recording, choosing the writer by extension; `options` go to the writer."""
    writer = WRITERS.get(Path(path).suffix.lower())
    if writer is None:
        raise ValueError(f"{path}: {_unsupported(path, WRITERS)}")
    writer(path, take, **options)


__all__ = [
    "MAX_POINTS_PER_FRAME", "MarkerTake", "TakeReadError", "read_take", "write_take",
    "read_c3d", "write_c3d", "read_trc", "write_trc", "read_csv_take", "write_csv_take",
    "read_npz_take", "write_npz_take",
]
