"""The fitters' view of a ``LayoutLandmarks``: the same forward pass, plus its pose and shape
Jacobians built once (they precompute per-layout structure; a fitter asks for them every
iteration). The forward pass itself -- one BLAS product for the support's skinning, the shaped
rest support cached for a take's shared shape -- lives in ``LayoutLandmarks.compute``.
"""

from __future__ import annotations

from ..layouts.landmarks import LandmarkResult, LayoutLandmarks


def as_fast(landmarks) -> "FastLandmarks":
    """A ``FastLandmarks`` for a ``LayoutLandmarks`` (or the object itself)."""
    return landmarks if isinstance(landmarks, FastLandmarks) else FastLandmarks(landmarks)


class FastLandmarks:
    def __init__(self, landmarks: LayoutLandmarks):
        self.landmarks = landmarks
        self.body = landmarks.body
        self.layout = landmarks.layout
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

    def compute(self, betas=None, pose=None, trans=None) -> LandmarkResult:
        return self.landmarks.compute(betas, pose, trans)

    def __call__(self, betas=None, pose=None, trans=None):
        return self.compute(betas, pose, trans).landmarks
