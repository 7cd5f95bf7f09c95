"""Unit and up-axis conversion between recording conventions and the core convention.

Core convention: metres, Y up, right-handed. Recordings come in millimetres, centimetres
or metres, with Z up (Vicon, Qualisys, CMU, most C3D) or Y up (OpenSim TRC, many CSV exports).

Z up to Y up is a -90 degree rotation about X, (x, y, z) -> (x, z, -y): a proper rotation
(determinant +1), so handedness is kept. It is applied as a column permutation plus a sign
flip rather than a matrix product, so it is exact and NaN (missing) stays per-coordinate.

Every function here raises plain ``ValueError`` describing the bad value; readers add the
file and field to the message (see ``take.assemble_take``).
"""

from __future__ import annotations

import numpy as np

CORE_UNITS = "m"
# Core (Y up) -> Z up as a matrix, (x, y, z) -> (x, -z, y): what ``from_core(..., "z")`` does, for
# rotations (AMASS export, Blender's axes).
CORE_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CORE_UP_AXIS = "y"
UP_AXES = ("y", "z")

# Canonical unit name -> metres per unit. Spelled-out aliases map onto these.
METRES_PER_UNIT = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
UNIT_ALIASES = {
    "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "meter": "m", "meters": "m", "metre": "m", "metres": "m",
}



def canonical_units(units: str) -> str:
    """'MM', ' millimetres ' -> 'mm'. Raises ValueError for anything not mm/cm/m."""
    if not isinstance(units, str):
        raise ValueError(f"units must be a string, got {type(units).__name__}")
    key = units.strip().lower()
    key = UNIT_ALIASES.get(key, key)
    if key not in METRES_PER_UNIT:
        raise ValueError(f"unknown length units {units!r} (expected one of mm, cm, m)")
    return key


def canonical_up_axis(up_axis: str) -> str:
    """'Z', '+z' -> 'z'. Raises ValueError for anything but y/z."""
    if not isinstance(up_axis, str):
        raise ValueError(f"up axis must be a string, got {type(up_axis).__name__}")
    key = up_axis.strip().lower().lstrip("+")
    if key not in UP_AXES:
        raise ValueError(f"unsupported up axis {up_axis!r} (expected 'y' or 'z')")
    return key


def to_core(points: np.ndarray, units: str, up_axis: str) -> np.ndarray:
    """Points (..., 3) in `units` with `up_axis` up -> new float64 array in metres, Y up."""
    scale = METRES_PER_UNIT[canonical_units(units)]
    out = np.asarray(points, dtype=np.float64) * scale
    if canonical_up_axis(up_axis) == "z":
        out = np.stack([out[..., 0], out[..., 2], -out[..., 1]], axis=-1)  # (x, y, z) -> (x, z, -y)
    return out


def from_core(points: np.ndarray, units: str, up_axis: str) -> np.ndarray:
    """Inverse of ``to_core``: metres, Y up -> `units` with `up_axis` up (new float64 array)."""
    out = np.asarray(points, dtype=np.float64)
    if canonical_up_axis(up_axis) == "z":
        out = np.stack([out[..., 0], -out[..., 2], out[..., 1]], axis=-1)  # (x, y, z) -> (x, -z, y)
    return out / METRES_PER_UNIT[canonical_units(units)]
