"""Core <-> Blender conventions: the one place where axes change (numpy only, no bpy).

Core: metres, Y up, the body faces +Z. Blender: metres, Z up, the character faces -Y (Blender's
front view looks along +Y, so it sees the character's face).

``C`` maps core coordinates to Blender coordinates, (x, y, z) -> (x, -z, y): a +90 degree rotation
about X (det +1), so handedness is kept and a core rotation R becomes ``C R C^T`` in Blender axes.

Bones. Blender poses bone j in armature space as ``M_j = M_parent B_parent^-1 B_j L_j`` (``B`` the
bone's rest matrix in armature space, ``L`` its local pose, ``M_root = B_root L_root``). SMPL
moves joint j with the rigid transform ``T_j`` (world rotation ``G_j`` about the rest joint, then
the root translation). Asking ``M_j = T_j B_j`` for every bone, with the bone's head at the rest
joint, gives for a bone with rest orientation ``Q_j`` (the 3x3 of ``B_j``):

    rotation_j = Q_j^T (C R_j C^T) Q_j          R_j the SMPL local rotation (core axes)
    location_j = 0                               (non-root bones)
    location_root = Q_root^T C trans             (the root bone's rest frame)

which is ``B_rest^-1 C R_smpl C^-1 B_rest`` from the design notes. ``Q_j`` is read back from the
real bone (``bone.matrix_local``) after the armature is built, so any roll Blender chose is exact.
"""

from __future__ import annotations

import numpy as np

from ..core.io.axes import CORE_TO_Z_UP
from ..core.rotations import matrix_to_quaternion, quaternion_to_matrix

# core (x, y, z) -> Blender (x, -z, y): Blender is Z up
CORE_TO_BLENDER = CORE_TO_Z_UP
BLENDER_TO_CORE = CORE_TO_BLENDER.T


def to_blender(points: np.ndarray) -> np.ndarray:
    """Core points (..., 3) -> Blender points (..., 3) (exact permutation + sign; NaN stays NaN)."""
    p = np.asarray(points)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def from_blender(points: np.ndarray) -> np.ndarray:
    """Blender points (..., 3) -> core points (..., 3)."""
    p = np.asarray(points)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def rotation_to_blender(rot: np.ndarray) -> np.ndarray:
    """Core rotation matrices (..., 3, 3) -> the same rotations in Blender axes, C R C^T."""
    return CORE_TO_BLENDER @ np.asarray(rot, dtype=np.float64) @ BLENDER_TO_CORE


def continuous_quaternions(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` (frames) so consecutive quaternions lie in one hemisphere.

    q and -q are the same rotation, but Blender interpolates the four channels independently:
    a sign flip between two keys would spin the bone the long way round."""
    q = np.moveaxis(np.array(q, dtype=np.float64), axis, 0)
    if q.shape[0] > 1:
        dots = np.einsum("f...c,f...c->f...", q[1:], q[:-1])
        flips = np.cumsum(dots < 0, axis=0) % 2  # flip parity accumulates frame to frame
        q[1:] *= np.where(flips[..., None] == 1, -1.0, 1.0)
    return np.moveaxis(q, 0, axis)


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternions wxyz (series near zero angle)."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.sqrt(np.einsum("...c,...c->...", aa, aa))
    small = theta < 1e-6
    half = 0.5 * theta
    scale = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half)[..., None], aa * scale[..., None]], axis=-1)


def bone_pose_quaternions(poses: np.ndarray, bone_rest_rotations: np.ndarray) -> np.ndarray:
    """SMPL local rotations -> Blender pose-bone quaternions (wxyz), continuous over frames.

    poses: (F, J, 3) axis-angle or (F, J, 3, 3) matrices, core axes.
    bone_rest_rotations: (J, 3, 3) each bone's rest orientation in armature space (Blender axes).
    Returns (F, J, 4) float64.

    ``Q^T C R C^T Q`` is R conjugated by the rotation ``A = Q^T C``: the same angle about the
    axis ``A k``. So the quaternion is (w, A xyz) -- no matrices needed for axis-angle input.
    """
    poses = np.asarray(poses, dtype=np.float64)
    a = np.swapaxes(np.asarray(bone_rest_rotations, dtype=np.float64), -1, -2) @ CORE_TO_BLENDER  # (J, 3, 3)
    if poses.ndim == 4 and poses.shape[-2:] == (3, 3):
        q = matrix_to_quaternion(a @ poses @ np.swapaxes(a, -1, -2))
    else:
        q = axis_angle_to_quaternion(poses)
        q[..., 1:] = np.einsum("jab,fjb->fja", a, q[..., 1:])
    return continuous_quaternions(q, axis=0)


def root_bone_locations(trans: np.ndarray, root_rest_rotation: np.ndarray) -> np.ndarray:
    """Root translation (F, 3) in core axes -> the root pose bone's location (F, 3)."""
    return np.einsum("ba,fb->fa", np.asarray(root_rest_rotation, dtype=np.float64),
                     to_blender(np.asarray(trans, dtype=np.float64)))


def pose_rotations_from_bones(quaternions: np.ndarray, bone_rest_rotations: np.ndarray) -> np.ndarray:
    """Inverse of ``bone_pose_quaternions``: pose-bone quaternions (F, J, 4) -> core local rotation
    matrices (F, J, 3, 3). Used to read an edited action back into SMPL form."""
    q_rest = np.asarray(bone_rest_rotations, dtype=np.float64)
    local = quaternion_to_matrix(np.asarray(quaternions, dtype=np.float64))
    blender = np.einsum("jab,fjbc,jdc->fjad", q_rest, local, q_rest)  # Q L Q^T
    return BLENDER_TO_CORE @ blender @ CORE_TO_BLENDER


def sigma_colours(sigma: np.ndarray, low: float = 0.005, high: float = 0.05) -> np.ndarray:
    """Per-landmark uncertainty (metres) -> RGBA in [0, 1]: green (confident, <= low) through
    yellow to red (>= high); NaN sigma (unknown) is grey. Returns (..., 4) float32."""
    sigma = np.asarray(sigma, dtype=np.float64)
    t = np.clip((sigma - low) / max(high - low, 1e-9), 0.0, 1.0)
    rgba = np.empty(sigma.shape + (4,), dtype=np.float32)
    rgba[..., 0] = np.clip(2.0 * t, 0.0, 1.0)
    rgba[..., 1] = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    rgba[..., 2] = 0.1
    rgba[..., 3] = 1.0
    unknown = ~np.isfinite(sigma)
    rgba[unknown] = (0.5, 0.5, 0.5, 1.0)
    return rgba
