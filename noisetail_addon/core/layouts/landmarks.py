"""Landmarks of a layout on a body: marker positions (surface + stand-off) and joints."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..body.model import BodyModel, BodyOutput, vertex_normals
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
        self.distances = layout.distances
        self.offsets = layout.offsets
        self.joint_ids = np.array([body.joint_index(name) for name in layout.joints], dtype=np.int64)

    @property
    def labels(self) -> list[str]:
        return self.layout.landmark_labels

    def compute(self, betas=None, pose=None, trans=None) -> LandmarkResult:
        out = self.body.forward(betas, pose, trans, vertex_ids=self.support_vertices)
        normals = vertex_normals(out.vertices, self.support_faces)[:, self.marker_in_support]
        markers = out.vertices[:, self.marker_in_support] + self.distances[None, :, None] * normals
        if np.any(self.offsets):
            blended_rot = np.einsum("mj,bjrc->bmrc", self.body.weights[self.marker_vertices], out.skinning[..., :3])
            markers = markers + np.einsum("bmrc,mc->bmr", blended_rot, self.offsets)
        joints = out.joints[:, self.joint_ids]
        return LandmarkResult(np.concatenate([markers, joints], axis=1), markers, joints, normals, out)

    def __call__(self, betas=None, pose=None, trans=None) -> np.ndarray:
        """(B, L, 3) landmarks for a batch of parameters."""
        return self.compute(betas, pose, trans).landmarks
