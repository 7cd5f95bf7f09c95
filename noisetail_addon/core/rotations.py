"""Batched rotation conversions in numpy (axis-angle, matrices, quaternions wxyz).

Every function takes arrays with any leading batch shape; the trailing dimensions are the
rotation itself. Small angles use Taylor expansions so gradients and values stay exact near zero.
"""

from __future__ import annotations

import numpy as np

# Below this angle (radians) the closed forms lose precision; use series expansions instead.
SMALL_ANGLE = 1e-6


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x for vectors (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v)
    out = np.zeros(v.shape[:-1] + (3, 3), dtype=v.dtype if v.dtype.kind == "f" else np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: (..., 3) axis-angle -> (..., 3, 3) rotation matrices."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)[..., None]  # (..., 1, 1)
    small = theta < SMALL_ANGLE
    safe_theta = np.where(small, 1.0, theta)
    theta2 = theta * theta
    # sin(t)/t and (1 - cos(t))/t^2 with their series near zero.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe_theta) / safe_theta)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe_theta)) / (safe_theta * safe_theta))
    k = skew(aa)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle, angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(rot))


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions wxyz with w >= 0 (Shepperd's method)."""
    rot = np.asarray(rot, dtype=np.float64)
    m = rot.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Candidate magnitudes 4*w^2, 4*x^2, 4*y^2, 4*z^2; pick the largest for stability.
    cands = np.stack(
        [1 + trace, 1 + 2 * m[:, 0, 0] - trace, 1 + 2 * m[:, 1, 1] - trace, 1 + 2 * m[:, 2, 2] - trace],
        axis=-1,
    )
    choice = np.argmax(cands, axis=-1)
    q = np.empty((m.shape[0], 4))
    s = np.sqrt(np.maximum(cands[np.arange(len(m)), choice], 1e-300))  # = 2 * |largest component|
    for idx in range(4):
        sel = choice == idx
        if not np.any(sel):
            continue
        r, ss = m[sel], s[sel]
        if idx == 0:
            q[sel] = np.stack([ss / 2, (r[:, 2, 1] - r[:, 1, 2]) / (2 * ss),
                               (r[:, 0, 2] - r[:, 2, 0]) / (2 * ss), (r[:, 1, 0] - r[:, 0, 1]) / (2 * ss)], -1)
        elif idx == 1:
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / (2 * ss), ss / 2,
                               (r[:, 0, 1] + r[:, 1, 0]) / (2 * ss), (r[:, 0, 2] + r[:, 2, 0]) / (2 * ss)], -1)
        elif idx == 2:
            q[sel] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / (2 * ss), (r[:, 0, 1] + r[:, 1, 0]) / (2 * ss),
                               ss / 2, (r[:, 1, 2] + r[:, 2, 1]) / (2 * ss)], -1)
        else:
            q[sel] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / (2 * ss), (r[:, 0, 2] + r[:, 2, 0]) / (2 * ss),
                               (r[:, 1, 2] + r[:, 2, 1]) / (2 * ss), ss / 2], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(rot.shape[:-2] + (4,))


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz -> (..., 3) axis-angle (shortest rotation)."""
    q = np.asarray(q, dtype=np.float64)
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    w = np.clip(q[..., 0], -1.0, 1.0)
    xyz = q[..., 1:]
    sin_half = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(sin_half, w)
    small = sin_half < SMALL_ANGLE
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, sin_half))
    return xyz * scale[..., None]


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz (normalised here) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def orthonormalize(rot: np.ndarray) -> np.ndarray:
    """One Newton step of the polar decomposition, R <- (3 R - R R^T R) / 2: rounding errors of
    repeated updates (a take warm-starts every frame from the last) otherwise compound."""
    return 1.5 * rot - 0.5 * (rot @ np.swapaxes(rot, -1, -2) @ rot)


def as_rotation_matrices(pose: np.ndarray, num_joints: int) -> np.ndarray:
    """Accept pose as (B, J, 3) axis-angle, (B, J*3) flat axis-angle or (B, J, 3, 3) matrices."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-2:] == (3, 3) and pose.ndim >= 3 and pose.shape[-3] == num_joints:
        return pose.reshape((-1, num_joints, 3, 3))
    if pose.shape[-1] == 3 and pose.ndim >= 2 and pose.shape[-2] == num_joints:
        return axis_angle_to_matrix(pose.reshape((-1, num_joints, 3)))
    if pose.shape[-1] == 3 * num_joints:
        return axis_angle_to_matrix(pose.reshape((-1, num_joints, 3)))
    raise ValueError(
        f"pose has shape {pose.shape}; expected (B,{num_joints},3) axis-angle, "
        f"(B,{3 * num_joints}) flat axis-angle or (B,{num_joints},3,3) matrices"
    )
