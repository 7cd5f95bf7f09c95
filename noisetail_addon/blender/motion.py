"""What the Blender layer needs from a solve, independent of how it was produced (numpy, no bpy).

``SolvedMotion`` is read from ``core.pipeline.SolveResult`` (or anything with the same fields:
``poses (F, J, 3)`` axis-angle SMPL local rotations in core axes, ``trans (F, 3)``, ``betas``,
``mocap_framerate``, and optionally ``landmarks (F, L, 3)``, ``sigma (F, L)``, ``frames`` (take
frame indices of the F solved frames), per-frame residuals, ``report``, and a tracking solve's
``point_labels`` / ``marker_points`` / ``marker_filled``). Frames whose pose is not finite count as
unsolved and get no keys.

``synthetic_motion`` makes a plausible random-walk motion for tests, the bake benchmark and the
preview while (or where) the pipeline is not available.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Per-frame statuses (``core.fit.take_fit``) that count as solved; any other status gets no keys.
SOLVED_STATUSES = ("ok", "poor_fit")


@dataclass
class SolvedMotion:
    poses: np.ndarray                 # (F, J, 3) float64 axis-angle, core axes
    trans: np.ndarray                 # (F, 3) root translation, core axes, metres
    betas: np.ndarray                 # (S,)
    fps: float
    frames: np.ndarray                # (F,) int, take frame index of each solved frame
    landmarks: np.ndarray | None = None   # (F, L, 3) core axes, NaN where absent
    sigma: np.ndarray | None = None       # (F, L) metres
    residuals: np.ndarray | None = None   # (F,) metres (RMS per frame), NaN where unsolved
    landmark_names: list[str] | None = None
    report: dict = field(default_factory=dict)
    # A tracking solve's labeling (None when the solve did not label the take's points):
    point_labels: np.ndarray | None = None    # (F, N) int: layout marker of each take point, -1 unassigned
    marker_points: np.ndarray | None = None   # (F, M, 3) labeled trajectories, core axes (NaN: unsolved)
    marker_filled: np.ndarray | None = None   # (F, M) bool: marker_points is gap-filled from the body

    @property
    def num_frames(self) -> int:
        return self.poses.shape[0]

    @property
    def num_markers(self) -> int:
        """Layout markers the labeling refers to (0 without labeling)."""
        if self.marker_points is not None:
            return int(self.marker_points.shape[1])
        if self.point_labels is not None and self.point_labels.size:
            return int(self.point_labels.max()) + 1
        return 0

    @property
    def solved(self) -> np.ndarray:
        """(F,) bool: frames with a finite pose and translation."""
        return np.isfinite(self.poses).all(axis=(1, 2)) & np.isfinite(self.trans).all(axis=1)


def _first(obj, *names):
    for name in names:
        value = obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)
        if value is not None:
            return value
    return None


def as_solved_motion(result, first_frame: int | None = 0) -> SolvedMotion:
    """Read a ``SolveResult`` (or a dict / object with the same field names) into ``SolvedMotion``.

    ``SolveResult.frames`` are the take's own frame numbers (``take.first_frame`` + index);
    ``SolvedMotion.frames`` are indices into the take, so ``first_frame`` is subtracted (pass
    ``take.first_frame``; None: the first solved frame becomes index 0). A ``SolvedMotion`` is
    returned as it is."""
    if isinstance(result, SolvedMotion):
        return result
    poses = _first(result, "poses")
    if poses is None and _first(result, "rot_local") is not None:  # (F, J, 3, 3) local rotations
        from ..core.rotations import matrix_to_axis_angle

        rot = np.asarray(_first(result, "rot_local"), dtype=np.float64)
        finite = np.isfinite(rot).all(axis=(-1, -2))
        poses = np.full(rot.shape[:-2] + (3,), np.nan)
        poses[finite] = matrix_to_axis_angle(rot[finite])
    poses = np.array(poses, dtype=np.float64)
    if poses.ndim == 2:  # (F, 3J) flat axis-angle, as AMASS stores it
        poses = poses.reshape(poses.shape[0], -1, 3)
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"poses must be (F, J, 3) axis-angle, got {poses.shape}")
    num_frames = poses.shape[0]
    trans = np.asarray(_first(result, "trans"), dtype=np.float64).reshape(num_frames, 3)
    betas = np.asarray(_first(result, "betas") if _first(result, "betas") is not None else [], dtype=np.float64)
    betas = betas.reshape(-1) if betas.ndim <= 1 else betas.reshape(-1, betas.shape[-1])[0]
    fps = float(_first(result, "mocap_framerate", "fps") or 30.0)
    frames = _first(result, "frames", "frame_indices")
    if frames is None or isinstance(frames, slice) or np.ndim(frames) == 0:
        if isinstance(frames, slice):
            start = frames.start or 0
        else:
            start = 0 if frames is None else int(frames)  # a scalar: the first solved frame
        frames = np.arange(num_frames) + int(start)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if frames.size:
        frames = frames - (int(frames.min()) if first_frame is None else int(first_frame))
    if frames.shape[0] != num_frames:
        raise ValueError(f"frames has {frames.shape[0]} entries for {num_frames} solved frames")
    landmarks = _first(result, "landmarks")
    if landmarks is not None:
        landmarks = np.asarray(landmarks, dtype=np.float64)
        if landmarks.ndim != 3 or landmarks.shape[0] != num_frames or landmarks.shape[2] != 3:
            raise ValueError(f"landmarks must be ({num_frames}, L, 3), got {landmarks.shape}")
    sigma = _first(result, "sigma")
    if sigma is not None:
        sigma = np.asarray(sigma, dtype=np.float64)
        if landmarks is None or sigma.shape != landmarks.shape[:2]:
            sigma = None
    residuals = _first(result, "frame_residuals", "rms", "residuals", "residual")
    if residuals is not None:
        residuals = np.asarray(residuals, dtype=np.float64)
        if residuals.ndim == 2 and residuals.shape[0] == num_frames:  # (F, L) per landmark -> RMS per frame
            squared = np.where(np.isfinite(residuals), residuals ** 2, 0.0)
            count = np.isfinite(residuals).sum(axis=1)
            residuals = np.where(count > 0, np.sqrt(squared.sum(axis=1) / np.maximum(count, 1)), np.nan)
        residuals = residuals.reshape(-1)
        if residuals.shape[0] != num_frames:
            residuals = None
    status = _first(result, "status", "frame_status")
    if status is not None and np.shape(status) == (num_frames,):
        unsolved = ~np.isin(np.asarray(status).astype(str), list(SOLVED_STATUSES))
        poses[unsolved] = np.nan
    names = _first(result, "landmark_names", "landmark_labels")
    report = _first(result, "report") or {}
    return SolvedMotion(poses=poses, trans=trans, betas=betas, fps=fps, frames=frames,
                        landmarks=landmarks, sigma=sigma, residuals=residuals,
                        landmark_names=None if names is None else [str(n) for n in names],
                        report=dict(report), **_labeling(result, num_frames))


def _labeling(result, num_frames: int) -> dict:
    """A tracking solve's point_labels / marker_points / marker_filled, shape-checked."""
    labels, points, filled = (_first(result, name) for name in ("point_labels", "marker_points", "marker_filled"))
    out = {}
    if labels is not None:
        labels = np.asarray(labels).astype(np.int64)
        if labels.ndim != 2 or labels.shape[0] != num_frames:
            raise ValueError(f"point_labels must be ({num_frames}, N), got {labels.shape}")
        out["point_labels"] = labels
    if points is not None and filled is not None:
        points, filled = np.asarray(points, dtype=np.float64), np.asarray(filled, dtype=bool)
        if points.ndim != 3 or points.shape[0] != num_frames or points.shape[2] != 3 \
                or filled.shape != points.shape[:2]:
            raise ValueError(f"marker_points / marker_filled must be ({num_frames}, M, 3) / ({num_frames}, M), "
                             f"got {points.shape} / {filled.shape}")
        out["marker_points"], out["marker_filled"] = points, filled
    return out


# Arms-down offsets (core axes, axis-angle about +Z) for a relaxed synthetic pose.
_RELAXED = {"left_shoulder": (0.0, 0.0, -1.1), "right_shoulder": (0.0, 0.0, 1.1),
            "left_elbow": (0.0, -0.3, 0.0), "right_elbow": (0.0, 0.3, 0.0)}


def synthetic_motion(body, num_frames: int = 120, fps: float = 120.0, seed: int = 0,
                     num_landmarks: int = 0, step: float = 0.02, layout=None,
                     relaxed: bool = False) -> SolvedMotion:
    """A smooth random-walk motion on ``body`` (SMPL local axis-angles, core axes), for tests,
    benchmarks and previews. Angles stay within about +-0.6 rad, the root walks forward (+Z)
    while turning. With ``num_landmarks`` > 0, landmarks are the posed joints (and random
    vertices) with a made-up sigma; with a ``layout`` they are the layout's landmarks (markers
    then joints). ``relaxed`` lowers the arms from the T-pose."""
    rng = np.random.default_rng(seed)
    num_joints = body.num_joints
    walk = np.cumsum(rng.normal(scale=step, size=(num_frames, num_joints, 3)), axis=0)
    poses = 0.6 * np.tanh(walk / 0.6)
    if relaxed:
        for name, offset in _RELAXED.items():
            if name in body.joint_names:
                poses[:, body.joint_names.index(name)] += offset
    t = np.arange(num_frames) / fps
    poses[:, 0] = np.stack([0.1 * np.sin(t), 0.8 * np.sin(0.5 * t), np.zeros_like(t)], axis=-1)
    betas = rng.normal(scale=0.8, size=min(10, body.num_betas))
    trans = np.stack([0.2 * np.sin(0.7 * t), 0.05 * np.sin(3 * t), 0.5 * t], axis=-1)
    frames = np.arange(num_frames)
    landmarks = sigma = names = None
    if layout is not None:
        from ..core.layouts import LayoutLandmarks

        landmarks = LayoutLandmarks(body, layout)(betas, poses, trans)
        names = list(layout.landmark_labels)
        sigma = np.abs(rng.normal(scale=0.012, size=landmarks.shape[:2])) + 0.002
        landmarks = landmarks + rng.normal(size=landmarks.shape) * sigma[..., None] * 0.3
    elif num_landmarks:
        extra = max(0, num_landmarks - num_joints)
        vertex_ids = rng.choice(body.num_vertices, size=extra, replace=False)
        out = body.forward(betas, pose=poses, trans=trans, vertex_ids=vertex_ids)
        landmarks = np.concatenate([out.vertices, out.joints], axis=1)[:, :num_landmarks]
        sigma = np.abs(rng.normal(scale=0.02, size=landmarks.shape[:2])) + 0.002
        landmarks = landmarks + rng.normal(size=landmarks.shape) * sigma[..., None] * 0.3
        names = [f"v{v}" for v in vertex_ids] + list(body.joint_names)
        names = names[:num_landmarks]
    residuals = np.abs(rng.normal(scale=0.01, size=num_frames))
    return SolvedMotion(poses=poses, trans=trans, betas=betas, fps=fps, frames=frames,
                        landmarks=landmarks, sigma=sigma, residuals=residuals, landmark_names=names,
                        report={"synthetic": True, "frames": num_frames})
