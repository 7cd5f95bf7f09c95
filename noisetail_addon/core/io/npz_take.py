"""NoiseTail's own NPZ take format (numpy ``savez_compressed``, no pickled objects).

Keys:
    points       float (F, N, 3), metres, core axes (Y up); NaN = missing. Alias: ``markers``.
    fps          scalar frame rate.
    labels       optional str (N,) marker names.
    valid        optional bool (F,) per-frame validity; False frames are skipped.
    first_frame  optional int scalar (default 0).

``units=`` / ``up_axis=`` on the reader reinterpret an array stored in another convention.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from . import axes
from .take import SKIP_MARKED_INVALID, MarkerTake, TakeReadError, assemble_take, choose_setting

POINTS_KEYS = ("points", "markers")


def read_npz_take(path, *, units: str | None = None, up_axis: str | None = None) -> MarkerTake:
    path = Path(path)
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise TakeReadError(path, "holds a single array, not an NPZ archive of named arrays")
        with loaded:
            arrays = {key: loaded[key] for key in loaded.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as error:
        if isinstance(error, TakeReadError):
            raise
        raise TakeReadError(path, f"not a readable NPZ archive ({error})") from None

    points_key = next((key for key in POINTS_KEYS if key in arrays), None)
    if points_key is None:
        raise TakeReadError(path, f"no 'points' (or 'markers') array; keys are {sorted(arrays)}", field="points")
    points = arrays[points_key]
    if points.ndim != 3 or points.shape[2] != 3 or points.dtype.kind not in "fiu":
        raise TakeReadError(path, f"expected a numeric (F, N, 3) array, got {points.dtype} {points.shape}",
                            field=points_key)
    if "fps" not in arrays or arrays["fps"].size != 1:
        raise TakeReadError(path, "missing or non-scalar frame rate", field="fps")

    rejected = {}
    if "valid" in arrays:
        valid = arrays["valid"]
        if valid.dtype != np.bool_ or valid.shape != points.shape[:1]:
            raise TakeReadError(path, f"expected bool ({points.shape[0]},), got {valid.dtype} {valid.shape}",
                                field="valid")
        rejected[SKIP_MARKED_INVALID] = ~valid

    labels = None
    if "labels" in arrays:
        labels = [str(label) for label in arrays["labels"].reshape(-1)]
        if len(labels) != points.shape[1]:
            raise TakeReadError(path, f"{len(labels)} labels for {points.shape[1]} points", field="labels")

    first_frame = 0
    if "first_frame" in arrays:
        stored = arrays["first_frame"]
        if stored.size != 1 or stored.dtype.kind not in "iu":
            raise TakeReadError(path, f"expected an integer scalar, got {stored.dtype} {stored.shape}",
                                field="first_frame")
        first_frame = int(stored.reshape(()))
    return assemble_take(
        points,
        path=path,
        fps=float(arrays["fps"].reshape(())),
        fps_field="fps",
        units=choose_setting(units, axes.CORE_UNITS, argument="units",
                             declared_field="NPZ units (always metres)"),
        up_axis=choose_setting(up_axis, axes.CORE_UP_AXIS, argument="up_axis",
                               declared_field="NPZ up axis (always Y up)"),
        raw_labels=labels,
        first_frame=first_frame,
        rejected=rejected,
    )


def write_npz_take(path, take: MarkerTake) -> None:
    """Write `take` in core convention (metres, Y up), compressed."""
    arrays = {
        "points": take.points,
        "fps": np.float64(take.fps),
        "valid": take.valid,
        "first_frame": np.int64(take.first_frame),
    }
    if take.labels is not None:
        arrays["labels"] = np.asarray(take.labels, dtype=str)
    # savez appends '.npz' to names without it; write through a handle to keep the path exact.
    with Path(path).open("wb") as handle:
        np.savez_compressed(handle, **arrays)
