"""The landmark forward pass of ``LayoutLandmarks.compute``, restructured for the fitters' inner loop.

Same numbers (tested against ``LayoutLandmarks``), but: blended skinning of the support vertices
is one matrix product instead of an einsum contraction, the shaped rest points are cached for the
last shape (a take's frames share one), and it builds its pose and shape Jacobians once.
"""

from __future__ import annotations

import numpy as np

from ..layouts.landmarks import LandmarkResult, LayoutLandmarks
from ..rotations import as_rotation_matrices


def as_fast(landmarks) -> "FastLandmarks":
    """A ``FastLandmarks`` for a ``LayoutLandmarks`` (or the object itself)."""
    return landmarks if isinstance(landmarks, FastLandmarks) else FastLandmarks(landmarks)


class FastLandmarks:
    def __init__(self, landmarks: LayoutLandmarks):
        self.landmarks = lm = landmarks
        self.body = body = lm.body
        self.layout = lm.layout
        self.support_weights = body.weights[lm.support_vertices]  # (S, J)
        self.marker_weights = body.weights[lm.marker_vertices]
        self.posedirs = None if body.posedirs is None else body.posedirs[lm.support_vertices].reshape(-1, body.posedirs.shape[-1])
        self.has_offsets = bool(np.any(lm.offsets))
        self._cache_key = None
        self._cache_value = None
        self._pose_jacobian = None
        self._shape_jacobian = None

    @property
    def num_landmarks(self) -> int:
        return self.layout.num_landmarks

    @property
    def num_markers(self) -> int:
        return self.layout.num_markers

    @property
    def pose_jacobian(self):
        """The layout's ``SparseLandmarkJacobian`` (built once)."""
        if self._pose_jacobian is None:
            from .sparse_jacobian import SparseLandmarkJacobian
            self._pose_jacobian = SparseLandmarkJacobian(self.landmarks)
        return self._pose_jacobian

    @property
    def shape_jacobian(self):
        if self._shape_jacobian is None:
            from .sparse_jacobian import ShapeJacobian
            self._shape_jacobian = ShapeJacobian(self.landmarks)
        return self._shape_jacobian

    def _shaped_support(self, betas) -> np.ndarray:
        key = None if betas is None else np.asarray(betas, dtype=np.float64)
        if key is not None and key.ndim == 2 and key.shape[0] > 1:
            return self.body.shaped_vertices(key, self.landmarks.support_vertices)  # per-frame shapes: no cache
        if self._cache_value is not None and (
                (key is None and self._cache_key is None)
                or (key is not None and self._cache_key is not None and np.array_equal(key.reshape(-1), self._cache_key))):
            return self._cache_value
        value = self.body.shaped_vertices(key, self.landmarks.support_vertices)
        self._cache_key = None if key is None else key.reshape(-1).copy()
        self._cache_value = value
        return value

    def compute(self, betas=None, pose=None, trans=None) -> LandmarkResult:
        lm, body = self.landmarks, self.body
        num_joints = body.num_joints
        rot_local = None if pose is None else as_rotation_matrices(pose, num_joints)
        out = body.forward(betas, rot_local, trans)  # kinematic chain only
        batch = out.joints.shape[0]
        rest = self._shaped_support(betas)
        if self.posedirs is not None and rot_local is not None:
            feature = (rot_local[:, 1:] - np.eye(3)).reshape(batch, -1)
            rest = rest + (feature @ self.posedirs.T).reshape(batch, -1, 3)
        skin = out.skinning.reshape(batch, num_joints, 12)
        blended = np.matmul(self.support_weights, skin).reshape(batch, -1, 3, 4)
        vertices = np.einsum("bvrc,bvc->bvr", blended[..., :3], np.broadcast_to(rest, (batch,) + rest.shape[1:])) + blended[..., 3]
        out.vertices = vertices
        out.vertex_ids = lm.support_vertices

        normals = lm.marker_normals(vertices)
        markers = vertices[:, lm.marker_in_support] + lm.distances[None, :, None] * normals
        if self.has_offsets:
            blended_rot = blended[:, lm.marker_in_support, :, :3]
            markers = markers + np.einsum("bmrc,mc->bmr", blended_rot, lm.offsets)
        joints = out.joints[:, lm.joint_ids]
        return LandmarkResult(np.concatenate([markers, joints], axis=1), markers, joints, normals, out)

    def __call__(self, betas=None, pose=None, trans=None) -> np.ndarray:
        return self.compute(betas, pose, trans).landmarks
