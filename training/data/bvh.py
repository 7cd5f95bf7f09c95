"""A small BVH reader (and writer) producing :class:`SourceMotion` for the retargeter.

A user's own BVH library is retargeted with a mapping JSON they provide (the layout of
``mappings/<tag>.json``: ``joints`` SMPL name -> BVH joint name, optional ``ends``/``rest``).
Supported: any Tait-Bryan rotation channel order per joint (intrinsic, in channel order, degrees),
position channels on the root; position channels on other joints are ignored (BVH exporters write
them equal to the offsets). ``End Site`` blocks become end sites named ``<joint>_end``. The file is
assumed Y-up (the BVH convention) unless ``up_axis="z"`` (a Z-up file, e.g. AnimatedDrawings'
``fair1``: it is turned -90 degrees about X so that its +Z becomes +Y and its -Y becomes +Z);
``scale`` converts its units to metres (``"auto"`` takes centimetres when the skeleton is taller
than 10 units in its up axis).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from noisetail_addon.core.rotations import matrix_to_quaternion, quaternion_to_matrix

from .skeleton import SourceMotion, forward_kinematics

AXES = "XYZ"
# A skeleton taller than this in file units is in centimetres (no human is 10 m tall).
AUTO_CENTIMETRE_HEIGHT = 10.0
CENTIMETRE = 0.01
ROOT_POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
WRITE_ROTATION_ORDER = "ZXY"
# File axes -> Y-up axes (a proper rotation: left stays left). Z-up: (x, y, z) -> (x, z, -y).
UP_AXIS_ROTATION = {"y": np.eye(3), "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])}


class BVHError(ValueError):
    pass


def _axis_matrix(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1
    out[..., i, i], out[..., j, j] = c, c
    out[..., i, j], out[..., j, i] = -s, s
    return out


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic rotations in ``order`` (e.g. ``"ZXY"``), radians (..., 3) -> (..., 3, 3)."""
    out = None
    for k, axis in enumerate(order):
        r = _axis_matrix(AXES.index(axis), angles[..., k])
        out = r if out is None else out @ r
    return out


def matrix_to_euler(rot: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` for Tait-Bryan orders (middle angle in [-90, 90] deg)."""
    i, j, k = (AXES.index(a) for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # cyclic (XYZ, YZX, ZXY) or not
    middle = np.arcsin(np.clip(sign * rot[..., i, k], -1, 1))
    first = np.arctan2(-sign * rot[..., j, k], rot[..., k, k])
    last = np.arctan2(-sign * rot[..., i, j], rot[..., i, i])
    return np.stack([first, middle, last], axis=-1)


def _tokens(text: str):
    for line in text.splitlines():
        yield from line.split()


def read_bvh(path: str | Path, scale: float | str = "auto", up_axis: str = "y") -> SourceMotion:
    """Parse a BVH file into a SourceMotion (rotations relative to the offsets' zero pose), Y-up
    (``up_axis``: the file's up axis, ``"y"`` or ``"z"``).

    A file that is not valid BVH raises ``BVHError`` (a ``ValueError``) naming the file and what is
    wrong, whatever the defect (truncated, a stray brace, a non-number, not text)."""
    path = Path(path)
    if up_axis not in UP_AXIS_ROTATION:
        raise ValueError(f"up_axis must be one of {sorted(UP_AXIS_ROTATION)}, not '{up_axis}'")
    try:
        motion = _read_bvh(path, scale, up_axis)
    except BVHError:
        raise
    except (ValueError, IndexError, KeyError) as exc:  # a malformed token the parser did not expect
        raise BVHError(f"{path}: malformed BVH ({type(exc).__name__}: {exc})") from exc
    return to_y_up(motion, up_axis)


def to_y_up(motion: SourceMotion, up_axis: str) -> SourceMotion:
    """The motion in Y-up axes: offsets, end sites and root path turned by R, every local rotation
    conjugated (R L R^T), so that world rotations become R G R^T and positions R p."""
    rot = UP_AXIS_ROTATION[up_axis]
    if up_axis == "y":
        return motion
    local = quaternion_to_matrix(motion.rotations)
    rotations = matrix_to_quaternion(rot @ local @ rot.T)
    return replace(motion, offsets=motion.offsets @ rot.T, root_translation=motion.root_translation @ rot.T,
                   rotations=rotations, end_sites={k: (p, rot @ o) for k, (p, o) in motion.end_sites.items()},
                   meta={**motion.meta, "up_axis": up_axis})


def _read_bvh(path: Path, scale: float | str, up_axis: str = "y") -> SourceMotion:
    tokens = list(_tokens(path.read_text()))
    pos = 0

    def take(expected: str | None = None) -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise BVHError(f"{path}: unexpected end of file")
        tok = tokens[pos]
        pos += 1
        if expected is not None and tok.upper() != expected.upper():
            raise BVHError(f"{path}: expected '{expected}', found '{tok}'")
        return tok

    names, parents, offsets, channels = [], [], [], []
    end_sites: dict[str, tuple[int, np.ndarray]] = {}
    take("HIERARCHY")
    stack: list[int] = []
    while True:
        tok = take()
        kind = tok.upper()
        if kind in ("ROOT", "JOINT"):
            names.append(take())
            parents.append(stack[-1] if stack else -1)
            take("{")
            take("OFFSET")
            offsets.append([float(take()) for _ in range(3)])
            take("CHANNELS")
            count = int(take())
            channels.append([take() for _ in range(count)])
            stack.append(len(names) - 1)
        elif kind == "END":
            take("Site")
            take("{")
            take("OFFSET")
            offset = np.array([float(take()) for _ in range(3)])
            take("}")
            end_sites[f"{names[stack[-1]]}_end"] = (stack[-1], offset)
        elif kind == "}":
            stack.pop()
            if not stack:
                break
        else:
            raise BVHError(f"{path}: unexpected token '{tok}' in HIERARCHY")
    take("MOTION")
    take("Frames:")
    frames = int(take())
    take("Frame")
    take("Time:")
    frame_time = float(take())
    if frames < 1 or not frame_time > 0:
        raise BVHError(f"{path}: no motion ({frames} frames, frame time {frame_time})")
    width = sum(len(c) for c in channels)
    values = np.array([float(t) for t in tokens[pos:pos + frames * width]])
    if values.size != frames * width:
        raise BVHError(f"{path}: {values.size} motion values for {frames} frames x {width} channels")
    values = values.reshape(frames, width)

    offsets = np.asarray(offsets, dtype=np.float64)
    rotations = np.empty((frames, len(names), 4))
    root_translation = np.tile(offsets[0], (frames, 1))
    column = 0
    for j, chans in enumerate(channels):
        block = values[:, column:column + len(chans)]
        column += len(chans)
        rot_order = "".join(c[0].upper() for c in chans if c.lower().endswith("rotation"))
        rot_cols = [k for k, c in enumerate(chans) if c.lower().endswith("rotation")]
        if len(rot_order) not in (0, 3):
            raise BVHError(f"{path}: joint '{names[j]}' has {len(rot_order)} rotation channels (need 0 or 3)")
        if rot_order:
            matrices = euler_to_matrix(np.radians(block[:, rot_cols]), rot_order)
            rotations[:, j] = matrix_to_quaternion(matrices)
        else:
            rotations[:, j] = (1.0, 0.0, 0.0, 0.0)
        if parents[j] < 0:
            for k, c in enumerate(chans):
                if c in ROOT_POSITION_CHANNELS:
                    root_translation[:, ROOT_POSITION_CHANNELS.index(c)] = block[:, k]

    if scale == "auto":
        identity = np.broadcast_to(np.eye(3), (1, len(names), 3, 3))
        _, rest = forward_kinematics(identity, offsets, np.asarray(parents), np.zeros((1, 3)))
        up = "xyz".index(up_axis)
        scale = CENTIMETRE if np.ptp(rest[0, :, up]) > AUTO_CENTIMETRE_HEIGHT else 1.0
    scale = float(scale)
    return SourceMotion(
        joint_names=tuple(names), parents=np.asarray(parents, dtype=np.int64), offsets=offsets * scale,
        rotations=rotations, root_translation=root_translation * scale, fps=1.0 / frame_time,
        end_sites={k: (p, o * scale) for k, (p, o) in end_sites.items()},
        meta={"source": f"BVH {path.name}", "source_path": str(path)},
    )


def write_bvh(path: str | Path, motion: SourceMotion, order: str = WRITE_ROTATION_ORDER) -> None:
    """Write a SourceMotion as BVH (metres, ``order`` Euler channels, root position channels)."""
    children = {j: [c for c in range(len(motion.parents)) if motion.parents[c] == j] for j in range(len(motion.parents))}
    ends = {parent: offset for parent, offset in motion.end_sites.values()}
    lines = ["HIERARCHY"]
    dfs: list[int] = []

    def emit(j: int, depth: int) -> None:
        pad = "  " * depth
        kind = "ROOT" if motion.parents[j] < 0 else "JOINT"
        lines.append(f"{pad}{kind} {motion.joint_names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET " + " ".join(f"{v:.6f}" for v in motion.offsets[j]))
        rot = " ".join(f"{a}rotation" for a in order)
        if kind == "ROOT":
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rot}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rot}")
        dfs.append(j)
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            offset = ends.get(j, np.zeros(3))
            lines.extend([f"{pad}  End Site", f"{pad}  {{",
                          f"{pad}    OFFSET " + " ".join(f"{v:.6f}" for v in offset), f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(int(np.flatnonzero(np.asarray(motion.parents) < 0)[0]), 0)
    euler = np.degrees(matrix_to_euler(quaternion_to_matrix(motion.rotations), order))  # (F, J, 3)
    lines += ["MOTION", f"Frames: {motion.num_frames}", f"Frame Time: {1.0 / motion.fps:.8f}"]
    for f in range(motion.num_frames):
        row = list(motion.root_translation[f]) + [v for j in dfs for v in euler[f, j]]
        lines.append(" ".join(f"{v:.6f}" for v in row))
    Path(path).write_text("\n".join(lines) + "\n")
