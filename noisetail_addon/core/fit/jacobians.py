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
from ..rotations import axis_angle_to_matrix, skew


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
        faces = landmarks.support_faces
        # incidence[m, f]: face f (local) touches marker m's vertex.
        self.incidence = (faces[None, :, :] == landmarks.marker_in_support[:, None, None]).any(-1).astype(np.float64)
        self.num_params = 3 * body.num_joints + 3

    def _levers(self, skin, rest_points, point_weights, joints):
        """(B, K, J, 3): sum_{k in sub(j)} w_k (P_k - c_j) for K points with weights (K, J)."""
        carried = np.einsum("bkrc,bpc->bpkr", skin[..., :3], rest_points) + skin[:, None, :, :, 3]
        sub_sum = np.einsum("jk,pk,bpkr->bpjr", self.subtree, point_weights, carried)
        mass = point_weights @ self.subtree.T  # (K, J)
        return sub_sum - mass[None, :, :, None] * joints[:, None]

    def _point_jacobian(self, levers):
        """(B, K, 3, P) from levers (B, K, J, 3); translation moves every skinned point rigidly."""
        batch, num_points, num_joints = levers.shape[:3]
        jac = np.empty((batch, num_points, 3, self.num_params))
        jac[..., :3 * num_joints] = (-skew(levers)).transpose(0, 1, 3, 2, 4).reshape(batch, num_points, 3, 3 * num_joints)
        jac[..., 3 * num_joints:] = np.eye(3)
        return jac

    def __call__(self, result: LandmarkResult, betas=None) -> np.ndarray:
        """(B, L, 3, 3J + 3) Jacobian at the pose that produced ``result``."""
        lm = self.landmarks
        body = lm.body
        out = result.body
        batch = out.joints.shape[0]

        def rest(ids, extra=0.0):
            points = body.shaped_vertices(betas, ids) + extra
            return np.broadcast_to(points, (batch,) + points.shape[1:])

        base = self._point_jacobian(self._levers(out.skinning, rest(lm.marker_vertices, lm.offsets[None]),
                                                 self.marker_weights, out.joints))
        # Normal derivative through the one-ring faces.
        support = self._point_jacobian(self._levers(out.skinning, rest(lm.support_vertices), self.support_weights, out.joints))
        faces = lm.support_faces
        posed = out.vertices  # (B, S, 3): the forward pass skinned exactly the support
        e1 = posed[:, faces[:, 1]] - posed[:, faces[:, 0]]
        e2 = posed[:, faces[:, 2]] - posed[:, faces[:, 0]]
        de1 = support[:, faces[:, 1]] - support[:, faces[:, 0]]
        de2 = support[:, faces[:, 2]] - support[:, faces[:, 0]]
        face_normal = np.cross(e1, e2)
        d_face_normal = skew(e1) @ de2 - skew(e2) @ de1  # (B, F, 3, P)
        normal = np.einsum("mf,bfc->bmc", self.incidence, face_normal)
        d_normal = np.einsum("mf,bfcp->bmcp", self.incidence, d_face_normal)
        length = np.linalg.norm(normal, axis=-1)[..., None, None]
        unit = normal / length[..., 0]
        projector = (np.eye(3) - unit[..., :, None] * unit[..., None, :]) / length
        markers = base + lm.distances[None, :, None, None] * (projector @ d_normal)

        joint_ids = lm.joint_ids
        lever_joints = (out.joints[:, joint_ids, None] - out.joints[:, None]) * self.subtree.T[joint_ids][None, :, :, None]
        joints = self._point_jacobian(lever_joints)
        return np.concatenate([markers, joints], axis=1)


def update_local_rotations(body: BodyModel, rot_local: np.ndarray, rot_world: np.ndarray,
                           omega: np.ndarray) -> np.ndarray:
    """Local rotations after world-frame increments omega (B, J, 3) about each joint.

    R_local_j <- P_j^T exp(omega_j) P_j R_local_j with P_j the old parent world rotation, so that to
    first order the change matches ``LandmarkJacobian``."""
    increments = axis_angle_to_matrix(omega)
    parent_world = rot_world[:, np.maximum(body.parents, 0)]
    parent_world[:, 0] = np.eye(3)
    conj = np.swapaxes(parent_world, -1, -2) @ increments @ parent_world
    return conj @ rot_local
