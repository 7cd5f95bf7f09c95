"""Calibration poses as a share of the training stream: T-pose, A-pose and the arms anywhere on
their way from the sides up to the T (every real take opens with one of them, and a model that
has hardly seen them puts the hands of a T-pose half a metre off).

The body's rest pose is the T-pose (SMPL convention: arms along +-x). The left shoulder lowers
its arm by a rotation about -z, the right about +z; ``ARM_DOWN`` is the arm hanging at the side.
Each calibration frame takes one lowering angle per side (the two close to each other, as people
raise both arms together), a little noise on every joint (nobody stands exactly in the template
pose), a random heading, and its floor position from the frame it replaces; shape and marker
placement vary through the synthesizer's own augmentation like every other sample.
"""

from __future__ import annotations

import numpy as np

from .motion import MotionFrames

LEFT_SHOULDER, RIGHT_SHOULDER = 16, 17  # SMPL joint order
LEFT_HIP, RIGHT_HIP = 1, 2
ARM_DOWN = 1.35  # radians below the T: the arm at the side (wrist ~0.45 m below the shoulder)
ARM_ABOVE_T = -0.2  # a little above the T, as a sloppy T-pose is
ARM_SIDE_SPREAD = 0.1  # radians: left and right angles differ by about this much
JOINT_NOISE = 0.04  # radians per axis-angle component on every body joint
STANCE_SPREAD = 0.06  # radians: legs a little apart or together


class CalibrationPoseMix:
    """Wraps a motion source: each sampled frame is replaced, with probability ``share``, by a
    calibration pose. Draws from the caller's generator only (checkpointed with the synthesizer)."""

    def __init__(self, base, share: float):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"calibration share must be in [0, 1], got {share}")
        self.base, self.share = base, float(share)
        self.clip_ids = getattr(base, "clip_ids", [])

    def __len__(self):
        return len(self.base)

    def __getattr__(self, name):  # everything else (frames(), clip tables, ...) is the base's
        return getattr(self.base, name)

    def sample(self, count: int, rng: np.random.Generator) -> MotionFrames:
        return self.apply(self.base.sample(count, rng), rng)[0]

    def apply(self, frames: MotionFrames, rng: np.random.Generator) -> tuple[MotionFrames, np.ndarray]:
        """Replace each of ``frames`` with probability ``share`` by a calibration pose; returns the
        frames and the indices replaced (a source that weights frames re-weights those)."""
        count = len(frames.poses)
        chosen = np.flatnonzero(rng.random(count) < self.share)
        if len(chosen):
            poses, trans = calibration_poses(len(chosen), rng)
            frames.poses = np.array(frames.poses, copy=True)
            frames.trans = np.array(frames.trans, copy=True)
            frames.poses[chosen] = poses
            frames.trans[chosen, 1] = trans[:, 1]  # standing height; floor position kept
            frames.frame = np.array(frames.frame, copy=True)
            frames.frame[chosen] = -1  # generated, not a corpus frame
        return frames, chosen


def calibration_poses(count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` standing calibration poses: (count, 24, 3) axis-angle, (count, 3) translation."""
    poses = rng.normal(0.0, JOINT_NOISE, (count, 24, 3))
    left = rng.uniform(ARM_ABOVE_T, ARM_DOWN, count)
    right = np.clip(left + rng.normal(0.0, ARM_SIDE_SPREAD, count), ARM_ABOVE_T, ARM_DOWN)
    poses[:, LEFT_SHOULDER, 2] += -left
    poses[:, RIGHT_SHOULDER, 2] += right
    stance = rng.normal(0.0, STANCE_SPREAD, count)
    poses[:, LEFT_HIP, 2] += stance
    poses[:, RIGHT_HIP, 2] -= stance
    poses[:, 0] = 0.0
    poses[:, 0, 1] = rng.uniform(-np.pi, np.pi, count)  # heading; the root stays upright
    trans = np.zeros((count, 3))
    return poses.astype(np.float32), trans.astype(np.float32)
