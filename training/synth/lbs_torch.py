"""Batched torch LBS of just the vertices a marker layout needs (CPU or GPU).

Mirrors ``BodyModel.forward`` + ``LayoutLandmarks.compute`` (numpy, the reference): only the query
vertices and their one-ring ("support", from ``BodyModel.normal_support``) are skinned, normals
are area-weighted face normals of the posed support, and a marker is
``skin(vertex + offset) + distance_from_skin * posed_normal``. Parity with ``LayoutLandmarks`` is
pinned in ``tests/test_synth.py`` (<= 1e-5 m in float32).

Also holds the small rotation helpers the augmentations need (axis-angle <-> quaternion).
"""

from __future__ import annotations

import numpy as np
import torch

from noisetail_addon.core.body import BodyModel
from noisetail_addon.core.rotations import SMALL_ANGLE


# ---------------------------------------------------------------------------------------- rotations
def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues (..., 3) -> (..., 3, 3), with the same small-angle series as ``core.rotations``."""
    theta = aa.norm(dim=-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta < SMALL_ANGLE
    safe = torch.where(small, torch.ones_like(theta), theta)
    theta2 = theta * theta
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).view(aa.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def axis_angle_to_quaternion(aa: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 4) wxyz."""
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < SMALL_ANGLE
    # sin(angle/2)/angle with its series near zero.
    safe = torch.where(small, torch.ones_like(angle), angle)
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / safe)
    return torch.cat([torch.cos(half), aa * k], dim=-1)


def quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz -> (..., 3), shortest rotation (angle in [0, pi])."""
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, q[..., :1])
    small = sin_half < SMALL_ANGLE
    safe = torch.where(small, torch.ones_like(sin_half), sin_half)
    scale = torch.where(small, 2.0 / q[..., :1].clamp(min=SMALL_ANGLE), angle / safe)
    return q[..., 1:] * scale


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b (apply b, then a) of wxyz quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def yaw_matrix(angle: torch.Tensor) -> torch.Tensor:
    """(B,) angles -> (B, 3, 3) rotations about +y."""
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c], dim=-1).view(-1, 3, 3)


# ---------------------------------------------------------------------------------------- skinning
class TorchSkinner:
    """A body's LBS restricted to ``query_vertices`` (positions, normals) plus all joints.

    ``forward`` returns joints (B, J, 3), query vertex positions and unit normals (B, Q, 3) and,
    when asked, the blended rest->posed rotation at each query vertex (B, Q, 3, 3) for offsets."""

    def __init__(self, body: BodyModel, query_vertices, device="cpu", dtype=torch.float32):
        query = np.asarray(query_vertices, dtype=np.int64)
        support, local_faces = body.normal_support(query)
        as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
        self.body = body
        self.device, self.dtype = torch.device(device), dtype
        self.query_vertices = query
        self.num_joints = body.num_joints
        self.num_betas = body.num_betas
        self.parents = [int(p) for p in body.parents]
        self.v_template = as_t(body.v_template[support])
        self.shapedirs = as_t(body.shapedirs[support])  # (S_v, 3, betas)
        self.weights = as_t(body.weights[support])  # (S_v, J)
        self.posedirs = None if body.posedirs is None else as_t(body.posedirs[support])
        self.J_template = as_t(body.J_template)
        self.jointdirs = as_t(body.jointdirs)
        self.faces = torch.as_tensor(local_faces, dtype=torch.long, device=device)
        self.query_in_support = torch.as_tensor(np.searchsorted(support, query), dtype=torch.long, device=device)

    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        return self.J_template + torch.einsum("jcs,bs->bjc", self.jointdirs, betas)

    def forward(self, betas: torch.Tensor, pose: torch.Tensor, trans: torch.Tensor | None = None,
                blended_rotations: bool = False):
        """betas (B, S), pose (B, J, 3) axis-angle or (B, J, 3, 3), trans (B, 3) or None."""
        rot_local = pose if pose.shape[-2:] == (3, 3) else axis_angle_to_matrix(pose)
        batch = rot_local.shape[0]
        rest = self.rest_joints(betas)
        rot_world = [rot_local[:, 0]]
        pos_world = [rest[:, 0]]
        for j in range(1, self.num_joints):
            p = self.parents[j]
            rot_world.append(rot_world[p] @ rot_local[:, j])
            pos_world.append(pos_world[p] + (rot_world[p] @ (rest[:, j] - rest[:, p])[..., None])[..., 0])
        rot_world = torch.stack(rot_world, dim=1)  # (B, J, 3, 3)
        joints = torch.stack(pos_world, dim=1)
        if trans is not None:
            joints = joints + trans[:, None, :]
        # Skinning transform of joint j: x -> R_j (x - rest_j) + joints_j.
        skin_t = joints - (rot_world @ rest[..., None])[..., 0]
        skin = torch.cat([rot_world, skin_t[..., None]], dim=-1).reshape(batch, self.num_joints, 12)

        verts = self.v_template + torch.einsum("vcs,bs->bvc", self.shapedirs, betas)
        if self.posedirs is not None:
            feature = (rot_local[:, 1:] - torch.eye(3, dtype=self.dtype, device=self.device)).reshape(batch, -1)
            verts = verts + torch.einsum("vcp,bp->bvc", self.posedirs, feature)
        blended = (self.weights @ skin).view(batch, -1, 3, 4)  # (B, S_v, 3, 4)
        posed = (blended[..., :3] @ verts[..., None])[..., 0] + blended[..., 3]

        tri = posed[:, self.faces]  # (B, F, 3, 3)
        face_normals = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
        normals = torch.zeros_like(posed)
        for corner in range(3):
            normals.index_add_(1, self.faces[:, corner], face_normals)
        normals = normals / normals.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        q = self.query_in_support
        rotations = blended[:, q, :, :3] if blended_rotations else None
        return joints, posed[:, q], normals[:, q], rotations


class TorchLandmarks:
    """Torch counterpart of ``LayoutLandmarks`` for one layout: (B, L, 3) markers then joints."""

    def __init__(self, body: BodyModel, layout, device="cpu", dtype=torch.float32):
        layout.check_against(body)
        self.layout = layout
        self.skinner = TorchSkinner(body, layout.vertex_ids, device, dtype)
        self.distances = torch.as_tensor(layout.distances, dtype=dtype, device=device)
        self.offsets = torch.as_tensor(layout.offsets, dtype=dtype, device=device)
        self.has_offsets = bool(np.any(layout.offsets))
        self.joint_ids = torch.as_tensor([body.joint_index(n) for n in layout.joints], dtype=torch.long, device=device)

    def __call__(self, betas, pose, trans=None) -> torch.Tensor:
        joints, verts, normals, rot = self.skinner.forward(betas, pose, trans, blended_rotations=self.has_offsets)
        markers = markers_on_skin(verts, normals, self.distances, self.offsets if self.has_offsets else None, rot)
        return torch.cat([markers, joints[:, self.joint_ids]], dim=1)


def markers_on_skin(verts, normals, distances, offsets=None, rotations=None) -> torch.Tensor:
    """The layout rule: skinned vertex + skinned rest offset + stand-off along the posed normal."""
    markers = verts + distances[..., None] * normals
    if offsets is not None:
        markers = markers + (rotations @ offsets[..., None])[..., 0]
    return markers
