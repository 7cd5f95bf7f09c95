"""Where body parameters come from: a prepared motion corpus, or random poses for tests.

Corpus format (a directory; written by ``training/data``): one ``.npz`` per clip with

=========  ===============  ===================================================
poses      (F, 24, 3) f32   axis-angle, SMPL joint order, NoiseTail frame (Y up)
trans      (F, 3)           root translation, metres
betas      (16,)            the clip's body shape (for NoiseTail's body)
fps        ()               frame rate
source     ()  str          dataset of origin
clip_id    ()  str          unique clip name
=========  ===============  ===================================================

and optionally ``splits.json``: ``{"train": [...], "val": [...], "test": [...]}`` listing clip
files (paths relative to the directory, with or without ``.npz``, or clip ids). Without it every
clip belongs to every split.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SPLITS_FILE = "splits.json"
NUM_SMPL_JOINTS = 24


@dataclass
class MotionFrames:
    """A batch of frames: poses (B, 24, 3), trans (B, 3), betas (B, S) float32; clip (B,) index
    into the source's ``clip_ids``; frame (B,) index within the clip (-1 for generated poses);
    weights (B,) float32 per-sample loss weights (``SynthBatch.weights``; ones when not given, the
    relevance weights of ``training/balance`` otherwise)."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    clip: np.ndarray
    frame: np.ndarray
    weights: np.ndarray | None = None

    def __post_init__(self):
        if self.weights is None:
            self.weights = np.ones(len(self.poses), dtype=np.float32)


class MotionSource:
    """All frames of one split of a corpus, held in memory as flat float32 arrays.

    ``fps``: keep about that many frames per second of each clip (neighbouring frames are nearly
    identical, and large corpora then fit in memory); None keeps every frame."""

    def __init__(self, corpus_dir: str | Path, split: str | None = "train", fps: float | None = None,
                 max_clips: int | None = None):
        self.root = Path(corpus_dir)
        if not self.root.is_dir():
            raise FileNotFoundError(f"corpus directory not found: {self.root}")
        self.split = split
        files = clip_files(self.root, split)
        if max_clips is not None:
            files = files[:max_clips]
        poses, trans, betas, clip, frame, self.clip_ids, self.files = [], [], [], [], [], [], []
        for path in files:
            with np.load(path, allow_pickle=False) as data:
                if "poses" not in data.files:  # some other array file in the folder, not a clip
                    continue
                p = np.asarray(data["poses"], dtype=np.float32).reshape(-1, NUM_SMPL_JOINTS, 3)
                t = np.asarray(data["trans"], dtype=np.float32).reshape(-1, 3)
                if len(p) != len(t):
                    raise ValueError(f"{path}: {len(p)} poses but {len(t)} translations")
                keep = np.arange(len(p))
                if fps is not None and "fps" in data.files and float(data["fps"]) > fps:
                    keep = keep[::max(int(round(float(data["fps"]) / fps)), 1)]
                clip_id = str(data["clip_id"]) if "clip_id" in data.files else path.stem
                shape = np.asarray(data["betas"], dtype=np.float32).reshape(-1)
            poses.append(p[keep])
            trans.append(t[keep])
            betas.append(shape)
            clip.append(np.full(len(keep), len(self.clip_ids), dtype=np.int32))
            frame.append(keep.astype(np.int32))
            self.clip_ids.append(clip_id)
            self.files.append(str(path.relative_to(self.root)))
        if not self.clip_ids:
            raise ValueError(f"{self.root}: no clips for split '{split}'")
        width = max(len(b) for b in betas)
        self.clip_betas = np.stack([np.pad(b, (0, width - len(b))) for b in betas])
        self.poses = np.concatenate(poses)
        self.trans = np.concatenate(trans)
        self.clip_of_frame = np.concatenate(clip)
        self.frame_in_clip = np.concatenate(frame)

    def __len__(self) -> int:
        return len(self.poses)

    def frames(self, indices) -> MotionFrames:
        indices = np.asarray(indices, dtype=np.int64)
        clip = self.clip_of_frame[indices]
        return MotionFrames(self.poses[indices], self.trans[indices], self.clip_betas[clip], clip,
                            self.frame_in_clip[indices])

    def sample(self, count: int, rng: np.random.Generator) -> MotionFrames:
        """Frames drawn uniformly (with replacement) from the whole split."""
        return self.frames(rng.integers(0, len(self), count))


class RandomPoseSource:
    """Random, not necessarily plausible, poses: for tests and benchmarks without a corpus.

    Every joint gets axis-angle ~ N(0, joint_sigma^2) per component; the root faces a random
    direction (yaw) with a slight tilt and stands somewhere on a few square metres of floor."""

    clip_ids = ["random"]

    def __init__(self, num_betas: int = 16, joint_sigma: float = 0.35, tilt_sigma: float = 0.1,
                 floor_sigma: float = 1.0, beta_sigma: float = 1.0):
        self.num_betas, self.joint_sigma, self.tilt_sigma = num_betas, joint_sigma, tilt_sigma
        self.floor_sigma, self.beta_sigma = floor_sigma, beta_sigma

    def sample(self, count: int, rng: np.random.Generator) -> MotionFrames:
        poses = rng.normal(0.0, self.joint_sigma, (count, NUM_SMPL_JOINTS, 3))
        poses[:, 0] = rng.normal(0.0, self.tilt_sigma, (count, 3))
        poses[:, 0, 1] = rng.uniform(-np.pi, np.pi, count)  # near-pure yaw: an upright root
        trans = np.zeros((count, 3))
        trans[:, [0, 2]] = rng.normal(0.0, self.floor_sigma, (count, 2))
        betas = rng.normal(0.0, self.beta_sigma, (count, self.num_betas))
        return MotionFrames(poses.astype(np.float32), trans.astype(np.float32), betas.astype(np.float32),
                            np.zeros(count, dtype=np.int32), np.full(count, -1, dtype=np.int32))


def clip_files(root: Path, split: str | None) -> list[Path]:
    """The clip files of a split (``splits.json``), or every ``.npz`` under ``root`` without one."""
    root = Path(root)
    splits_path = root / SPLITS_FILE
    every = sorted(p for p in root.rglob("*.npz"))
    if split is None or not splits_path.exists():
        return every
    splits = json.loads(splits_path.read_text())
    if split not in splits:
        raise KeyError(f"{splits_path}: no split '{split}' (has {', '.join(sorted(splits))})")
    by_stem = {p.stem: p for p in every}
    by_relative = {str(p.relative_to(root)): p for p in every}
    files = []
    for entry in splits[split]:
        entry = str(entry)
        path = by_relative.get(entry) or by_relative.get(entry + ".npz") or by_stem.get(Path(entry).stem)
        if path is None:
            raise FileNotFoundError(f"{splits_path}: split '{split}' lists '{entry}', which is not under {root}")
        files.append(path)
    return files
