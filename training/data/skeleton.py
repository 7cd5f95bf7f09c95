"""Source skeletons and their motion: the corpus ``.npz`` layout, forward kinematics, resampling.

A :class:`SourceMotion` is what every reader (the shared CMU corpus, a user's BVH) produces and what
the retargeter consumes. Conventions (``/work/shared/data/cmu/FORMAT.txt``): metres, Y up; local
rotations are wxyz quaternions relative to the source's zero pose; ``offsets[j]`` is joint j's rest
offset in its parent's frame; FK: ``world_rot[j] = world_rot[parent] @ rot[j]``,
``world_pos[j] = world_pos[parent] + world_rot[parent] @ offsets[j]``, root position =
``root_translation``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from noisetail_addon.core.rotations import quaternion_to_matrix

# Corpus string fields copied into SourceMotion.meta when present.
CORPUS_TEXT_FIELDS = ("source", "description", "notes", "source_repo", "source_path", "resample",
                      "cmu_clip_guess")


@dataclass
class SourceMotion:
    """One clip on its own skeleton.

    ``rotations`` (F, J, 4) wxyz local rotations; ``root_translation`` (F, 3) world root position;
    ``end_sites`` maps a leaf name to ``(parent joint index, offset)`` (BVH End Sites), which gives
    direction to bones that end in a leaf (toes, head top) without adding joints.
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray
    root_translation: np.ndarray
    fps: float
    end_sites: dict[str, tuple[int, np.ndarray]] = field(default_factory=dict)
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return self.rotations.shape[0]

    def index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"source skeleton has no joint '{name}'") from None

    def frames(self, keep: np.ndarray) -> "SourceMotion":
        """The same clip with only the frames selected by ``keep`` (a mask or index array)."""
        return replace(self, rotations=self.rotations[keep], root_translation=self.root_translation[keep])

    def forward(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (F, J, 3, 3) and positions (F, J, 3) of every joint."""
        local = quaternion_to_matrix(self.rotations)
        return forward_kinematics(local, self.offsets, self.parents, self.root_translation)

    def point_positions(self, world_rot: np.ndarray, world_pos: np.ndarray, name: str) -> np.ndarray:
        """(F, 3) position of a joint or an end site by name."""
        if name in self.end_sites:
            parent, offset = self.end_sites[name]
            return world_pos[:, parent] + world_rot[:, parent] @ np.asarray(offset, dtype=np.float64)
        return world_pos[:, self.index(name)]


def forward_kinematics(local_rot: np.ndarray, offsets: np.ndarray, parents: np.ndarray,
                       root_translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FK for local rotation matrices (F, J, 3, 3); parents must precede their children."""
    frames, joints = local_rot.shape[:2]
    world_rot = np.empty((frames, joints, 3, 3))
    world_pos = np.empty((frames, joints, 3))
    offsets = np.asarray(offsets, dtype=np.float64)
    for j in range(joints):
        p = parents[j]
        if p < 0:
            world_rot[:, j] = local_rot[:, j]
            world_pos[:, j] = root_translation
        else:
            world_rot[:, j] = world_rot[:, p] @ local_rot[:, j]
            world_pos[:, j] = world_pos[:, p] + world_rot[:, p] @ offsets[j]
    return world_rot, world_pos


def load_corpus_clip(path: str | Path) -> SourceMotion:
    """Read one clip of the shared CMU corpus (``<clip>__<tag>.npz``)."""
    with np.load(path, allow_pickle=False) as data:
        names = tuple(str(n) for n in data["joint_names"])
        parents = data["parents"].astype(np.int64)
        if np.any(parents[1:] >= np.arange(1, len(parents))) or parents[0] != -1:
            raise ValueError(f"{path}: parents must precede children with the root first")
        end_sites = {}
        if "end_site_parents" in data.files:
            for k, (parent, offset) in enumerate(zip(data["end_site_parents"], data["end_site_offsets"])):
                end_sites[f"{names[int(parent)]}_end"] = (int(parent), offset.astype(np.float64))
        meta = {key: str(data[key]) for key in CORPUS_TEXT_FIELDS if key in data.files}
        return SourceMotion(
            joint_names=names, parents=parents, offsets=data["offsets"].astype(np.float64),
            rotations=data["rotations"].astype(np.float64),
            root_translation=data["root_translation"].astype(np.float64),
            fps=float(data["fps"]), end_sites=end_sites, meta=meta,
        )


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation of wxyz quaternions (..., 4) with weights t broadcast to (..., 1)."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # shortest arc
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6  # nearly equal: linear blend is exact enough and avoids 0/0
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def resample_times(num_frames: int, fps_in: float, fps_out: float) -> np.ndarray:
    """Fractional source frame indices of the output frames (same duration, new rate)."""
    duration = (num_frames - 1) / fps_in
    count = int(np.floor(duration * fps_out + 1e-6)) + 1
    return np.arange(count) * (fps_in / fps_out)


def resample_quaternions(q: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Slerp (F, ..., 4) quaternion tracks at fractional frame indices ``times``."""
    lo = np.clip(np.floor(times).astype(int), 0, len(q) - 1)
    hi = np.clip(lo + 1, 0, len(q) - 1)
    t = (times - lo).reshape((-1,) + (1,) * (q.ndim - 1))
    return slerp(q[lo], q[hi], t)


def resample_linear(x: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of (F, ...) tracks at fractional frame indices ``times``."""
    lo = np.clip(np.floor(times).astype(int), 0, len(x) - 1)
    hi = np.clip(lo + 1, 0, len(x) - 1)
    t = (times - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[lo] * (1 - t) + x[hi] * t


def resample_motion(motion: SourceMotion, fps_out: float, playback_fps: float | None = None) -> SourceMotion:
    """The clip at ``fps_out``; ``playback_fps`` is the rate the frames really were captured at when
    it differs from ``motion.fps`` (a clip that plays too fast has a true rate below its label)."""
    fps_in = motion.fps if playback_fps is None else playback_fps
    if abs(fps_in - fps_out) < 1e-9:
        return replace(motion, fps=fps_out)
    times = resample_times(motion.num_frames, fps_in, fps_out)
    return replace(motion, rotations=resample_quaternions(motion.rotations, times),
                   root_translation=resample_linear(motion.root_translation, times), fps=fps_out)
