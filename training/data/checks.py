"""Per-clip quality checks of retargeted motion (what ``report.json`` / ``report.md`` hold).

A clip passes or is excluded with its reasons. The measures:

- ``nan``: any non-finite pose or translation.
- ``bone_length_error_mm``: largest deviation of a posed bone from its rest length (constant by
  construction on the target; measured on the posed joints anyway).
- ``sole_p5_cm``: 5th percentile over frames of the lowest sole vertex (the plantar surface of
  the mesh); the feet must be on the floor within +-3 cm.
- ``max_joint_speed``: fastest joint (m/s) between frames; above 15 m/s is a glitch.
- ``inverted_frames``: frames whose trunk points down (handstands, cartwheels) - real motion when
  reached smoothly; ``flip_frames``: frames where the pelvis turns faster than a body can
  (a frame-to-frame orientation flip is a capture or conversion glitch).
- ``penetration_fraction``: frames where two non-adjacent limb capsules interpenetrate.
- ``foot_skate``: mean horizontal speed (m/s) of sole vertices touching the floor.
- ``facing_travel``: mean cosine between the pelvis's forward axis and the direction of travel
  (frames moving faster than 0.5 m/s); about 1 for walks, near 0 for dancing in place.
- ``flat_root``: the source's hips never move vertically although the clip travels (a converter
  dropped the vertical root channel: feet then sink and float through every step).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from noisetail_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel

from .retarget import JOINT_INDEX, sole_vertex_ids

FLOOR_TOLERANCE_M = 0.03
SOLE_PERCENTILE = 5
MAX_JOINT_SPEED = 15.0  # m/s: faster than any limb moves (a fast punch/kick tip is ~10-14 m/s)
# A pelvis turning faster than this (rad/s; 30 rad/s = 60 degrees in one 30 fps frame) is a flip.
MAX_PELVIS_TURN_RATE = 30.0
BONE_LENGTH_TOLERANCE_MM = 1.0
MIN_DURATION_S = 0.5
# Source hips moving less than this vertically (m) over a clip that travels at least
# FLAT_ROOT_MIN_TRAVEL (m) have lost their vertical root channel.
FLAT_ROOT_RANGE = 0.002
FLAT_ROOT_MIN_TRAVEL = 1.0
# A source whose lowest foot joint stays this high (m, 5th percentile) never stands on its floor.
MAX_SOURCE_FLOOR_GAP = 0.3
# Sole vertices lower than this (m) count as touching the floor (foot skate).
CONTACT_HEIGHT = 0.02
MOVING_SPEED = 0.5  # m/s, for facing vs travel
MAX_PENETRATION_FRACTION = 0.2
# Limb capsules: (start joint, end joint, radius in metres) - inner radii, so that a distance
# below the sum of two radii means the limbs really pass through one another.
CAPSULES = {
    "left_thigh": ("left_hip", "left_knee", 0.06), "right_thigh": ("right_hip", "right_knee", 0.06),
    "left_shin": ("left_knee", "left_ankle", 0.04), "right_shin": ("right_knee", "right_ankle", 0.04),
    "left_upper_arm": ("left_shoulder", "left_elbow", 0.035), "right_upper_arm": ("right_shoulder", "right_elbow", 0.035),
    "left_forearm": ("left_elbow", "left_wrist", 0.03), "right_forearm": ("right_elbow", "right_wrist", 0.03),
}
CAPSULE_PAIRS = (
    ("left_thigh", "right_thigh"), ("left_shin", "right_shin"), ("left_thigh", "right_shin"),
    ("right_thigh", "left_shin"), ("left_forearm", "right_forearm"), ("left_forearm", "right_upper_arm"),
    ("right_forearm", "left_upper_arm"), ("left_upper_arm", "right_upper_arm"),
)


@dataclass
class ClipCheck:
    measures: dict = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.reasons


def segment_distance(p1, q1, p2, q2) -> np.ndarray:
    """Closest distance between segments p1-q1 and p2-q2, batched over leading dims (..., 3)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    denom = a * e - b * b
    eps = 1e-12
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, eps)
    # Clamp t to the segment and recompute s for the clamped t.
    t_clamped = np.clip(t, 0, 1)
    s = np.where(t != t_clamped, np.clip((b * t_clamped - c) / np.maximum(a, eps), 0, 1), s)
    closest1 = p1 + d1 * s[..., None]
    closest2 = p2 + d2 * t_clamped[..., None]
    return np.linalg.norm(closest1 - closest2, axis=-1)


def penetration_frames(joints: np.ndarray) -> np.ndarray:
    """(F,) bool: some pair of non-adjacent limb capsules interpenetrates."""
    hit = np.zeros(len(joints), dtype=bool)
    for a, b in CAPSULE_PAIRS:
        (sa, ea, ra), (sb, eb, rb) = CAPSULES[a], CAPSULES[b]
        dist = segment_distance(joints[:, JOINT_INDEX[sa]], joints[:, JOINT_INDEX[ea]],
                                joints[:, JOINT_INDEX[sb]], joints[:, JOINT_INDEX[eb]])
        hit |= dist < ra + rb
    return hit


def foot_skate(sole: np.ndarray, fps: float) -> float:
    """Mean horizontal speed (m/s) of sole vertices (F, K, 3) that touch the floor in two frames."""
    if len(sole) < 2:
        return 0.0
    touching = (sole[:-1, :, 1] < CONTACT_HEIGHT) & (sole[1:, :, 1] < CONTACT_HEIGHT)
    step = np.linalg.norm(sole[1:, :, [0, 2]] - sole[:-1, :, [0, 2]], axis=-1) * fps
    return float(np.sum(step * touching) / max(int(touching.sum()), 1))


def _turn_rates(rotations: np.ndarray, fps: float) -> np.ndarray:
    """(F-1,) angular speed (rad/s) of frames (F, 3, 3)."""
    rel = np.einsum("fji,fjk->fik", rotations[:-1], rotations[1:])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.arccos(cos) * fps


def check_clip(body: BodyModel, poses: np.ndarray, trans: np.ndarray, fps: float, betas=None,
               source_hips: np.ndarray | None = None, source_floor_gap: float = 0.0,
               exclude_inverted: bool = False) -> ClipCheck:
    """Run every check on one retargeted clip (see the module docstring)."""
    check = ClipCheck()
    m = check.measures
    frames = len(poses)
    m["frames"] = int(frames)
    m["seconds"] = round(frames / fps, 3)
    finite = bool(np.isfinite(poses).all() and np.isfinite(trans).all())
    m["nan"] = not finite
    if not finite:
        check.reasons.append("non-finite poses or translation")
        return check
    if frames / fps < MIN_DURATION_S:
        check.reasons.append(f"shorter than {MIN_DURATION_S} s")

    sole_ids = sole_vertex_ids(body)
    out = body.forward(betas, poses, trans, vertex_ids=sole_ids)
    joints = out.joints
    rest = body.rest_joints(betas)[0]
    parents = np.array(SMPL_PARENTS[1:])
    rest_len = np.linalg.norm(rest[1:] - rest[parents], axis=-1)
    posed_len = np.linalg.norm(joints[:, 1:] - joints[:, parents], axis=-1)
    m["bone_length_error_mm"] = round(float(np.abs(posed_len - rest_len).max() * 1000), 4)
    if m["bone_length_error_mm"] > BONE_LENGTH_TOLERANCE_MM:
        check.reasons.append(f"bone lengths vary by {m['bone_length_error_mm']:.1f} mm")

    lowest = out.vertices[..., 1].min(axis=1)
    m["sole_p5_cm"] = round(float(np.percentile(lowest, SOLE_PERCENTILE) * 100), 2)
    if abs(m["sole_p5_cm"]) > FLOOR_TOLERANCE_M * 100:
        check.reasons.append(f"feet off the floor: 5th percentile sole height {m['sole_p5_cm']:.1f} cm")
    m["source_floor_gap_cm"] = round(source_floor_gap * 100, 2)
    if source_floor_gap > MAX_SOURCE_FLOOR_GAP:
        check.reasons.append(f"source feet never on its floor (lowest foot joint p5 {source_floor_gap:.2f} m)")
    m["foot_skate"] = round(foot_skate(out.vertices, fps), 3)

    if frames > 1:
        speed = np.linalg.norm(np.diff(joints, axis=0), axis=-1) * fps
        worst = np.unravel_index(np.argmax(speed), speed.shape)
        m["max_joint_speed"] = round(float(speed[worst]), 2)
        m["max_joint_speed_at"] = {"frame": int(worst[0]) + 1, "joint": SMPL_JOINT_NAMES[worst[1]]}
        if speed[worst] > MAX_JOINT_SPEED:
            check.reasons.append(f"glitch: {SMPL_JOINT_NAMES[worst[1]]} moves at {speed[worst]:.1f} m/s "
                                 f"(frame {worst[0] + 1})")
        flips = _turn_rates(out.rotations[:, 0], fps) > MAX_PELVIS_TURN_RATE
        m["flip_frames"] = int(flips.sum())
        if flips.any():
            check.reasons.append(f"orientation flips in {int(flips.sum())} frames")
        travel = np.diff(trans[:, [0, 2]], axis=0) * fps
        moving = np.linalg.norm(travel, axis=1) > MOVING_SPEED
        forward = out.rotations[1:, 0][:, [0, 2], 2]
        cos = np.sum(forward * travel, 1) / np.maximum(np.linalg.norm(forward, axis=1) * np.linalg.norm(travel, axis=1), 1e-9)
        m["facing_travel"] = round(float(cos[moving].mean()), 3) if moving.any() else None
        m["moving_fraction"] = round(float(moving.mean()), 3)
    trunk = joints[:, JOINT_INDEX["neck"]] - joints[:, JOINT_INDEX["pelvis"]]
    m["inverted_frames"] = int(np.sum(trunk[:, 1] < 0))
    if exclude_inverted and m["inverted_frames"]:
        check.reasons.append(f"{m['inverted_frames']} inverted (upside-down) frames")
    pen = penetration_frames(joints)
    m["penetration_fraction"] = round(float(pen.mean()), 4)
    if pen.mean() > MAX_PENETRATION_FRACTION:
        check.reasons.append(f"limbs interpenetrate in {pen.mean():.0%} of frames")

    if source_hips is not None:
        vertical = float(np.ptp(source_hips[:, 1]))
        path = float(np.sum(np.linalg.norm(np.diff(source_hips[:, [0, 2]], axis=0), axis=1)))
        m["flat_root"] = vertical < FLAT_ROOT_RANGE and path > FLAT_ROOT_MIN_TRAVEL
        if m["flat_root"]:
            check.reasons.append(f"source hips never move vertically ({vertical * 1000:.1f} mm) over "
                                 f"{path:.1f} m of travel: the vertical root channel is missing")
    return check
