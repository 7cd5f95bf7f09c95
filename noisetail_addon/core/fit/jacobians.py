"""Analytic Jacobians of layout landmarks with respect to pose and translation.

Pose is perturbed by a world-frame rotation increment ``omega_j`` per joint, applied about the
joint's posed position to its whole subtree (see ``update_local_rotations``). For a skinned point
``p = sum_k w_k P_k`` with ``P_k`` the point carried rigidly by joint k,

    dp / d omega_j = -[ sum_{k in sub(j)} w_k (P_k - c_j) ]_x      dp / dT = I

and a joint landmark ``c_i`` gives ``-[c_i - c_j]_x`` for every ancestor-or-self j of i. The
stand-off ``d n`` is differentiated through the one-ring's face normals. Pose correctives
(posedirs) are left out of the Jacobian: they move a landmark by millimetres and the solvers only
need a descent direction there.
"""

from __future__ import annotations

import numpy as np

from ..body.model import BodyModel
from ..layouts.landmarks import LandmarkResult, LayoutLandmarks
from ..rotations import axis_angle_to_matrix, orthonormalize


def subtree_matrix(parents: np.ndarray) -> np.ndarray:
    """(J, J) bool: D[j, k] is True when k is j or a descendant of j (parents[j] < j)."""
    num_joints = len(parents)
    inside = np.eye(num_joints, dtype=bool)
    for k in range(num_joints - 1, 0, -1):  # children before parents in reverse order
        inside[parents[k]] |= inside[k]
    return inside


class LandmarkJacobian:
    """d landmarks / d (omega (J,3), translation (3,)) for a layout on a body, exact for LBS.

    Markers are ``base + d * n`` with ``base`` the skinned ``vertex + offset`` and ``n`` the posed
    area-weighted vertex normal; the normal's derivative comes from the derivatives of the one-ring
    vertices through the face cross products, so stand-offs of several centimetres (wrist bars) are
    as exact as the rest."""

    def __init__(self, landmarks: LayoutLandmarks):
        self.landmarks = landmarks
        body: BodyModel = landmarks.body
        self.subtree = subtree_matrix(body.parents).astype(np.float64)  # (J, J)
        self.marker_weights = body.weights[landmarks.marker_vertices]  # (M, J)
        self.support_weights = body.weights[landmarks.support_vertices]  # (S, J)
        self.num_params = 3 * body.num_joints + 3

    def _levers(self, skin, rest_points, point_weights, joints):
        """(B, K, J, 3): sum_{k in sub(j)} w_k (P_k - c_j) for K points with weights (K, J)."""
        carried = np.einsum("bkrc,bpc->bpkr", skin[..., :3], rest_points) + skin[:, None, :, :, 3]
        subtree_weights = self.subtree[None] * point_weights[:, None, :]  # (K, J, J): w_k for k in sub(j)
        mass = subtree_weights.sum(-1)  # (K, J)
        return np.matmul(subtree_weights[None], carried) - mass[None, :, :, None] * joints[:, None]

    def __call__(self, result: LandmarkResult, betas=None) -> np.ndarray:
        """(B, L, 3, 3J + 3) Jacobian at the pose that produced ``result``.

        Column (j, a) of a point with lever L_j is e_a x L_j (= -[L_j]_x e_a), built with
        component shuffles and elementwise cross products: no small-matrix products."""
        lm = self.landmarks
        body = lm.body
        out = result.body
        batch, num_joints = out.joints.shape[:2]

        def rest(ids, extra=0.0):
            points = body.shaped_vertices(betas, ids) + extra
            return np.broadcast_to(points, (batch,) + points.shape[1:])

        marker_levers = self._levers(out.skinning, rest(lm.marker_vertices, lm.offsets[None]), self.marker_weights, out.joints)
        support_levers = self._levers(out.skinning, rest(lm.support_vertices), self.support_weights, out.joints)
        faces = lm.support_faces
        posed = out.vertices  # (B, S, 3): the forward pass skinned exactly the support
        e1 = (posed[:, faces[:, 1]] - posed[:, faces[:, 0]])[:, :, None]
        e2 = (posed[:, faces[:, 2]] - posed[:, faces[:, 0]])[:, :, None]
        lever1 = support_levers[:, faces[:, 1]] - support_levers[:, faces[:, 0]]  # (B, F, J, 3)
        lever2 = support_levers[:, faces[:, 2]] - support_levers[:, faces[:, 0]]
        d_face = np.stack([np.cross(_axis_cross(a, lever1), e2) + np.cross(e1, _axis_cross(a, lever2))
                           for a in range(3)], axis=3)  # (B, F, J, 3 axes, 3 coords)
        d_normal = lm.sum_over_marker_faces(d_face)  # (B, M, J, a, c)
        normal = lm.sum_over_marker_faces(np.cross(e1[:, :, 0], e2[:, :, 0]))  # (B, M, 3)
        length = np.linalg.norm(normal, axis=-1)
        unit = normal / length[..., None]
        along = np.einsum("bmjac,bmc->bmja", d_normal, unit)
        d_unit = (d_normal - along[..., None] * unit[:, :, None, None]) / length[:, :, None, None, None]
        marker_rot = np.stack([_axis_cross(a, marker_levers) for a in range(3)], axis=3)
        marker_rot += lm.distances[None, :, None, None, None] * d_unit

        joint_ids = lm.joint_ids
        lever_joints = (out.joints[:, joint_ids, None] - out.joints[:, None]) * self.subtree.T[joint_ids][None, :, :, None]
        joint_rot = np.stack([_axis_cross(a, lever_joints) for a in range(3)], axis=3)
        rot = np.concatenate([marker_rot, joint_rot], axis=1)  # (B, L, J, a, c)
        num_landmarks = rot.shape[1]
        jac = np.empty((batch, num_landmarks, 3, self.num_params))
        jac[..., :3 * num_joints] = rot.transpose(0, 1, 4, 2, 3).reshape(batch, num_landmarks, 3, 3 * num_joints)
        jac[..., 3 * num_joints:] = np.eye(3)
        return jac


def _axis_cross(axis: int, v: np.ndarray) -> np.ndarray:
    """e_axis x v for vectors v (..., 3), by component shuffles."""
    out = np.zeros_like(v)
    i, j, k = axis, (axis + 1) % 3, (axis + 2) % 3
    out[..., j] = -v[..., k]
    out[..., k] = v[..., j]
    return out


def update_local_rotations(body: BodyModel, rot_local: np.ndarray, rot_world: np.ndarray,
                           omega: np.ndarray) -> np.ndarray:
    """Local rotations after world-frame increments omega (B, J, 3) about each joint.

    R_local_j <- P_j^T exp(omega_j) P_j R_local_j with P_j the old parent world rotation, so that to
    first order the change matches ``LandmarkJacobian``."""
    increments = axis_angle_to_matrix(omega)
    parent_world = rot_world[:, np.maximum(body.parents, 0)]
    parent_world[:, 0] = np.eye(3)
    conj = np.swapaxes(parent_world, -1, -2) @ increments @ parent_world
    # Re-orthonormalised: chains of warm-started updates otherwise drift off SO(3).
    return orthonormalize(conj @ rot_local)
