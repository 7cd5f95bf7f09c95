"""Landmarks of a layout on a body: marker positions (surface + stand-off) and joints."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from ..body.model import BodyModel, BodyOutput
from ..rotations import as_rotation_matrices
from .layout import Layout


@dataclass
class LandmarkResult:
    landmarks: np.ndarray  # (B, L, 3): markers then joints, in layout order
    markers: np.ndarray  # (B, M, 3)
    joints: np.ndarray  # (B, J_layout, 3)
    normals: np.ndarray  # (B, M, 3) posed unit normals at the marker vertices
    body: BodyOutput


class LayoutLandmarks:
    """A layout bound to a body. Skins only the marker vertices and their one-ring (for normals):
    solving never pays for the full mesh."""

    def __init__(self, body: BodyModel, layout: Layout):
        layout.check_against(body)
        self.body = body
        self.layout = layout
        self.marker_vertices = layout.vertex_ids
        self.support_vertices, self.support_faces = body.normal_support(self.marker_vertices)
        self.marker_in_support = np.searchsorted(self.support_vertices, self.marker_vertices)
        # marker_faces[m, f]: support face f touches marker m's vertex; a marker's normal (and its
        # derivatives, in the fitters) is the sum over exactly these faces.
        self.marker_faces = (self.support_faces[None] == self.marker_in_support[:, None, None]).any(-1)
        self._marker_faces_matrix = sparse.csr_matrix(self.marker_faces.astype(np.float64))
        self.distances = layout.distances
        self.offsets = layout.offsets
        self.has_offsets = bool(np.any(self.offsets))
        self.marker_weights = body.weights[self.marker_vertices]  # (M, J): skins the markers' offsets
        self.joint_ids = np.array([body.joint_index(name) for name in layout.joints], dtype=np.int64)
        # The shaped rest support of the last shape asked for: a take's frames (and a fitter's
        # iterations) share one shape, so the shape blend is paid once, not per call.
        self._shape_key: np.ndarray | None = None
        self._shaped_support_cache: np.ndarray | None = None

    @property
    def labels(self) -> list[str]:
        return self.layout.landmark_labels

    def sum_over_marker_faces(self, per_face: np.ndarray) -> np.ndarray:
        """(B, F, ...) values per support face -> (B, M, ...) sums over each marker's faces."""
        batch, num_faces = per_face.shape[:2]
        flat = per_face.transpose(1, 0, *range(2, per_face.ndim)).reshape(num_faces, -1)
        summed = (self._marker_faces_matrix @ flat).reshape((-1, batch) + per_face.shape[2:])
        return np.swapaxes(summed, 0, 1)

    def face_cross(self, vertices: np.ndarray) -> np.ndarray:
        """(B, F, 3) edge cross products (twice the area-weighted normals) of the support faces."""
        faces = self.support_faces
        return np.cross(vertices[:, faces[:, 1]] - vertices[:, faces[:, 0]],
                        vertices[:, faces[:, 2]] - vertices[:, faces[:, 0]])

    def marker_normals(self, support_vertices: np.ndarray) -> np.ndarray:
        """(B, M, 3) area-weighted unit normals at the marker vertices from posed support vertices."""
        normal = self.sum_over_marker_faces(self.face_cross(support_vertices))
        return normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)

    def shaped_support(self, betas=None) -> np.ndarray:
        """(1 or B, S, 3) rest-pose support vertices for ``betas`` (cached for a single shape)."""
        key = None if betas is None else np.asarray(betas, dtype=np.float64)
        if key is not None and key.ndim == 2 and key.shape[0] > 1:  # per-frame shapes: no cache
            return self.body.shaped_vertices(key, self.support_vertices)
        flat = None if key is None else key.reshape(-1)
        cached = self._shaped_support_cache
        if cached is not None and ((flat is None and self._shape_key is None) or (
                flat is not None and self._shape_key is not None and np.array_equal(flat, self._shape_key))):
            return cached
        value = self.body.shaped_vertices(key, self.support_vertices)
        self._shape_key = None if flat is None else flat.copy()
        self._shaped_support_cache = value
        return value

    def compute(self, betas=None, pose=None, trans=None) -> LandmarkResult:
        body = self.body
        rot_local = None if pose is None else as_rotation_matrices(pose, body.num_joints)
        out = body.forward(betas, rot_local, trans)  # the kinematic chain; the support is skinned below
        batch = out.joints.shape[0]
        rest = np.broadcast_to(self.shaped_support(betas), (batch,) + (len(self.support_vertices), 3))
        out.vertices = body.skin_points(out.skinning, rest, self.support_vertices, rot_local)
        out.vertex_ids = self.support_vertices
        normals = self.marker_normals(out.vertices)
        markers = out.vertices[:, self.marker_in_support] + self.distances[None, :, None] * normals
        if self.has_offsets:
            num_joints = body.num_joints
            rot = out.skinning[..., :3].reshape(batch, num_joints, 9)
            blended_rot = np.matmul(self.marker_weights, rot).reshape(batch, -1, 3, 3)
            markers = markers + np.einsum("bmrc,mc->bmr", blended_rot, self.offsets)
        joints = out.joints[:, self.joint_ids]
        return LandmarkResult(np.concatenate([markers, joints], axis=1), markers, joints, normals, out)

    def __call__(self, betas=None, pose=None, trans=None) -> np.ndarray:
        """(B, L, 3) landmarks for a batch of parameters."""
        return self.compute(betas, pose, trans).landmarks

    # ------------------------------------------------------------------ the fitters' Jacobians
    # Built once per layout on first use (they precompute per-layout structure; a fitter asks for
    # them every iteration). They live in core.fit, which depends on this module, hence the
    # imports inside.
    @property
    def num_landmarks(self) -> int:
        return self.layout.num_landmarks

    @property
    def num_markers(self) -> int:
        return self.layout.num_markers

    @property
    def pose_jacobian(self):
        """The layout's ``core.fit.sparse_jacobian.SparseLandmarkJacobian`` (built once)."""
        if getattr(self, "_pose_jacobian", None) is None:
            from ..fit.sparse_jacobian import SparseLandmarkJacobian
            self._pose_jacobian = SparseLandmarkJacobian(self)
        return self._pose_jacobian

    @property
    def shape_jacobian(self):
        """The layout's ``core.fit.sparse_jacobian.ShapeJacobian`` (built once)."""
        if getattr(self, "_shape_jacobian", None) is None:
            from ..fit.sparse_jacobian import ShapeJacobian
            self._shape_jacobian = ShapeJacobian(self)
        return self._shape_jacobian
