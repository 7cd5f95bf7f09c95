"""BVH export of a solved skeleton (bpy-free), and a small reader for round trips.

The skeleton is the body's kinematic tree at the solved shape: joint offsets are the rest-pose
(T-pose) bone vectors, so zero rotations give the body's rest pose, exactly as in SMPL. Local
rotations are written as Euler angles in ``ZXY`` channel order (intrinsic, degrees: the common BVH
convention), the root also carries its position. Units are centimetres by default (``scale``
100; most BVH tools expect cm), Y up, the body facing +Z (NoiseTail's frame and BVH's).
Leaf joints get an ``End Site`` 10 cm along their bone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .rotations import as_rotation_matrices

ROTATION_ORDER = "ZXY"
DEFAULT_SCALE = 100.0  # metres -> centimetres
END_SITE_LENGTH = 0.10  # m


def _axis_matrix(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(np.shape(angle) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., j, j] = c, c
    out[..., i, j], out[..., j, i] = -s, s
    return out


def euler_to_matrix(angles: np.ndarray, order: str = ROTATION_ORDER) -> np.ndarray:
    """(..., 3) radians in channel order -> (..., 3, 3): R = R_order[0] @ R_order[1] @ R_order[2]."""
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for k, axis in enumerate(order):
        out = out @ _axis_matrix("XYZ".index(axis), angles[..., k])
    return out


def matrix_to_euler(rot: np.ndarray, order: str = ROTATION_ORDER) -> np.ndarray:
    """Inverse of ``euler_to_matrix`` for Tait-Bryan orders (middle angle in [-90, 90] degrees)."""
    rot = np.asarray(rot, dtype=np.float64)
    i, j, k = ("XYZ".index(a) for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # even permutation of XYZ
    middle = np.arcsin(np.clip(sign * rot[..., i, k], -1.0, 1.0))
    first = np.arctan2(-sign * rot[..., j, k], rot[..., k, k])
    last = np.arctan2(-sign * rot[..., i, j], rot[..., i, i])
    # Gimbal lock: |middle| = 90 degrees, put everything in the first angle.
    locked = np.abs(np.abs(sign * rot[..., i, k]) - 1.0) < 1e-9
    if np.any(locked):
        first = np.where(locked, np.arctan2(sign * rot[..., k, j], rot[..., j, j]), first)
        last = np.where(locked, 0.0, last)
    return np.stack([first, middle, last], axis=-1)


def write_bvh(path: str | Path, result=None, body=None, *, poses=None, trans=None, betas=None, fps=None,
              scale: float = DEFAULT_SCALE, order: str = ROTATION_ORDER) -> None:
    """Write a solved take (a ``SolveResult``, or ``poses``/``trans``/``betas``/``fps``) as BVH.

    body: the ``BodyModel`` (or a body file / shipped name; default the result's body)."""
    from .body import BodyModel, load_body

    if result is not None:
        poses = result.poses if poses is None else poses
        trans = result.trans if trans is None else trans
        betas = result.betas if betas is None else betas
        fps = result.mocap_framerate if fps is None else fps
        if body is None:
            body = result.body_path or None
    body = body if isinstance(body, BodyModel) else load_body(body)
    rot = as_rotation_matrices(np.asarray(poses, dtype=np.float64), body.num_joints)
    num_frames = rot.shape[0]
    trans = np.zeros((num_frames, 3)) if trans is None else np.asarray(trans, dtype=np.float64).reshape(num_frames, 3)
    rest = body.rest_joints(betas)[0]
    parents = body.parents
    children = {j: [k for k in range(body.num_joints) if parents[k] == j] for j in range(body.num_joints)}
    lines = ["HIERARCHY"]

    def fmt(v):
        return " ".join(f"{x:.6f}" for x in v)

    def emit(j: int, depth: int):
        pad = "  " * depth
        offset = np.zeros(3) if parents[j] < 0 else (rest[j] - rest[parents[j]]) * scale
        lines.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {body.joint_names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {fmt(offset)}")
        rotation = " ".join(f"{a}rotation" for a in order)
        if parents[j] < 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rotation}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rotation}")
        for k in children[j]:
            emit(k, depth + 1)
        if not children[j]:
            bone = rest[j] - rest[parents[j]] if parents[j] >= 0 else np.array([0.0, 1.0, 0.0])
            tip = bone / max(np.linalg.norm(bone), 1e-9) * END_SITE_LENGTH * scale
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET {fmt(tip)}", pad + "  }"])
        lines.append(pad + "}")

    emit(0, 0)
    euler = np.degrees(matrix_to_euler(rot, order))  # (F, J, 3)
    root_position = (rest[0] + trans) * scale  # the pelvis in the world (the root rotates about it)
    order_of_joints = []

    def walk(j):
        order_of_joints.append(j)
        for k in children[j]:
            walk(k)

    walk(0)
    lines += ["MOTION", f"Frames: {num_frames}", f"Frame Time: {1.0 / float(fps or 30.0):.8f}"]
    for f in range(num_frames):
        values = [root_position[f]] + [euler[f, j] for j in order_of_joints]
        lines.append(" ".join(f"{x:.6f}" for x in np.concatenate(values)))
    Path(path).write_text("\n".join(lines) + "\n")


@dataclass
class BVHMotion:
    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray  # (J, 3) file units
    channels: list[list[str]]
    motion: np.ndarray  # (F, C)
    frame_time: float

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) from each joint's rotation channels (in their written order)."""
        num_frames = self.motion.shape[0]
        out = np.empty((num_frames, len(self.names), 3, 3))
        column = 0
        for j, chans in enumerate(self.channels):
            rot = np.broadcast_to(np.eye(3), (num_frames, 3, 3)).copy()
            for c in chans:
                if c.endswith("rotation"):
                    rot = rot @ _axis_matrix("XYZ".index(c[0].upper()), np.radians(self.motion[:, column]))
                column += 1
            out[:, j] = rot
        return out

    def root_positions(self) -> np.ndarray:
        chans = self.channels[0]
        return np.stack([self.motion[:, chans.index(f"{a}position")] for a in "XYZ"], axis=-1)

    def world_positions(self) -> np.ndarray:
        """(F, J, 3) forward kinematics in file units (root offset + position channels)."""
        rot = self.local_rotations()
        num_frames, num_joints = rot.shape[:2]
        world_rot = np.empty_like(rot)
        pos = np.empty((num_frames, num_joints, 3))
        for j in range(num_joints):
            p = self.parents[j]
            if p < 0:
                world_rot[:, j] = rot[:, j]
                pos[:, j] = self.offsets[j] + self.root_positions()
            else:
                world_rot[:, j] = world_rot[:, p] @ rot[:, j]
                pos[:, j] = pos[:, p] + np.einsum("fij,j->fi", world_rot[:, p], self.offsets[j])
        return pos


def read_bvh(path: str | Path) -> BVHMotion:
    tokens = Path(path).read_text().split()
    pos = 0
    names, parents, offsets, channels, stack = [], [], [], [], []
    while tokens[pos] != "MOTION":
        tok = tokens[pos]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[pos + 1])
            parents.append(stack[-1] if stack else -1)
            pos += 2
        elif tok == "End":
            depth = 0
            pos += 2  # "End Site"
            while True:  # skip the block
                if tokens[pos] == "{":
                    depth += 1
                elif tokens[pos] == "}":
                    depth -= 1
                    if depth == 0:
                        pos += 1
                        break
                pos += 1
        elif tok == "{":
            stack.append(len(names) - 1)
            pos += 1
        elif tok == "}":
            stack.pop()
            pos += 1
        elif tok == "OFFSET":
            offsets.append([float(v) for v in tokens[pos + 1:pos + 4]])
            pos += 4
        elif tok == "CHANNELS":
            count = int(tokens[pos + 1])
            channels.append(tokens[pos + 2:pos + 2 + count])
            pos += 2 + count
        else:
            pos += 1
    num_frames = int(tokens[pos + 2])
    frame_time = float(tokens[pos + 5])
    values = np.array(tokens[pos + 6:], dtype=np.float64)
    width = sum(len(c) for c in channels)
    return BVHMotion(names, np.array(parents), np.array(offsets), channels, values.reshape(num_frames, width), frame_time)
