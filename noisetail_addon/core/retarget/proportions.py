"""Hands and feet where the solve's are: the proportion pass ("match hands and feet").

The rotation transfer points every rig bone where the solve's points, so a rig with other
proportions (longer shins, wider shoulders, a taller torso) puts its wrists and ankles centimetres
away from where the solve's are even when its pose means the same. This pass brings each limb's
end (ankle, wrist) onto the solve's, height-scaled (``transfer.height_scaled``: the root's scale,
the ratio of leg lengths, about the armature's origin), with the two-bone IK of ``ik``: the knee
or elbow bends in the source's plane, the hand or foot keeps its world rotation (its bone is not
turned, so the toes and fingers follow the solve), and the hips and shoulders stay where the trunk
puts them (a rig with wider hips cannot match them with its own bone lengths).

The knee or elbow bends to the side the solve's own stands off its root -> end line (its
bending plane, scaled; ``source_pole``), not towards the solve's joint position: a rig whose
shoulder sits centimetres from the scaled solve's would otherwise see the solve's elbow cross its
arm's line and the elbow flip (the CMU FBX's, whose shoulders sit 6-19 cm off, turned over in a
frame that way).

Reach is clamped softly. Where the target asks the limb to be no straighter than the solve's own
limb is, or no straighter than ``SOFT_REACH_START`` of its length, it is reached exactly. Where it
asks for more, the limb's extension eases towards full length asymptotically (``soft_reach``), so
a rig whose limb is too short cannot snap straight; it is never less straight than the solve's
limb, so a straight solve arm stays straight (a T-pose stays a T-pose).

The head and neck are not moved: they sit on the spine, whose bones keep their lengths; a rig with
a longer or shorter trunk than the scaled solve's carries its head higher or lower, and bending
the spine to make up the height would change the posture, not the proportions.
"""

from __future__ import annotations

import numpy as np

from .ik import LIMBS, MIN_POLE, limb_pole_hints, perpendicular, row_lengths, turn_limb
from .transfer import JOINT, RigMotion, SourcePose, height_scaled

LEGS = ("left_leg", "right_leg")
ARMS = ("left_arm", "right_arm")
# A limb that must reach further than the source's own extension (end distance / limb length)
# reaches exactly up to this share of its length; beyond it the reach approaches full length
# asymptotically (Maya-style soft IK), so the knee or elbow cannot pop straight as the target
# passes out of reach. 0.95 is 36 degrees of bend for equal bones: past it a little more reach
# turns the joint a lot (the angle goes as the square root of what is left).
SOFT_REACH_START = 0.95


def soft_reach(extension: np.ndarray, start: float = SOFT_REACH_START) -> np.ndarray:
    """Extension (share of the limb's length) to reach for a wanted ``extension``: itself up to
    ``start``, then ``start + w (1 - exp(-(e - start) / w))`` with ``w = 1 - start``: continuous
    in value and slope, below 1 for every finite extension (float64 rounds it to 1 past about 1.8:
    the limb is then straight, still without a jump)."""
    extension = np.asarray(extension, dtype=np.float64)
    width = 1.0 - start
    eased = start + width * (1.0 - np.exp(-(extension - start) / width))
    return np.where(extension <= start, extension, eased)


def limb_extension(points: np.ndarray, limb: str) -> np.ndarray:
    """(F,) root-to-end distance over the limb's length, for SMPL-ordered points (F, 24, 3)."""
    root, mid, end = (points[:, JOINT[name]] for name in LIMBS[limb])
    return row_lengths(end - root) / (row_lengths(mid - root) + row_lengths(end - mid))


def source_pole(source: SourcePose, limb: str) -> np.ndarray:
    """(F, 3) how far and which way the solve's knee or elbow stands off its own root -> end line:
    the bending plane the rig's limb is given (see the module docstring)."""
    root, mid, end = (source.joints[:, JOINT[name]] for name in LIMBS[limb])
    return perpendicular(mid - root, (end - root) / np.maximum(row_lengths(end - root), MIN_POLE)[:, None])


def match_hands_and_feet(motion: RigMotion, source: SourcePose, limbs=LEGS + ARMS) -> None:
    """Bring the end of each of ``limbs`` onto the solve's, height-scaled (edits ``motion``; see
    the module docstring). The limbs hang off different bones, so they are solved from the same
    heads and the heads recomputed once."""
    plan = motion.plan
    for limb in limbs:
        root, mid, end = (plan.slot(name) for name in LIMBS[limb])
        goal = height_scaled(plan, source.joints[:, JOINT[LIMBS[limb][2]]])
        length = row_lengths(motion.heads[mid] - motion.heads[root]) + row_lengths(motion.heads[end] - motion.heads[mid])
        wanted = row_lengths(goal - motion.heads[root]) / length
        # at least as straight as the source's limb, softly clamped where it must be straighter
        extension = np.maximum(soft_reach(wanted), np.minimum(wanted, limb_extension(source.joints, limb)))
        turn_limb(motion, LIMBS[limb], slice(None), goal, limb_pole_hints(source, limb), extension * length,
                  plan.scale * source_pole(source, limb))
    motion.matched_limbs = motion.matched_limbs + tuple(limbs)
    motion.place_heads(source)
