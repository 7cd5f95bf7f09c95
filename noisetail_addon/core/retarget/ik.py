"""Two-bone limb IK, shared by the retarget's passes (hands and feet onto the solve's scaled
positions, planted feet held): one solver, vectorized over frames.

A limb is three mapped joints (root -> mid -> end: hip, knee, ankle or shoulder, elbow, wrist).
``two_bone_ik`` places the end at a distance along the root -> goal line with rigid bones (law of
cosines). The middle joint goes to the side of that line a *pole* points to: by default the
limb's current middle joint (its bending plane, which the rotation transfer made the source's);
the proportion pass gives the solve's own knee or elbow offset instead. Where the pole lies almost
on the line (a nearly straight limb) its side is noise, so a *pole hint* takes over: the way the
source's knee or elbow points at rest, turned by the source's upper bone (knees forward, elbows
back), so a straight limb that must bend bends the way a body does and does not flip. The hint is
faded in only as far as the limb must bend more than the pole stands off the line: a limb that
already reaches its goal is left exactly as it is. ``turn_limb`` turns the two bones' world
rotations accordingly; the end bone keeps its own (the hand or foot keeps its world rotation)."""

from __future__ import annotations

import numpy as np

from .transfer import JOINT, LEG_CHAINS, swing_rotations

# The limbs the passes move (root, mid, end joints).
LIMBS = {
    "left_leg": LEG_CHAINS["left"],
    "right_leg": LEG_CHAINS["right"],
    "left_arm": ("left_shoulder", "left_elbow", "left_wrist"),
    "right_arm": ("right_shoulder", "right_elbow", "right_wrist"),
}
# Where the middle joint points as the limb bends, at the source's T-pose rest (core axes: Y up,
# the body facing +Z): knees forward; elbows back (SMPL's forearms fold forward, the elbow behind).
REST_POLES = {
    "left_leg": np.array([0.0, 0.0, 1.0]),
    "right_leg": np.array([0.0, 0.0, 1.0]),
    "left_arm": np.array([0.0, 0.0, -1.0]),
    "right_arm": np.array([0.0, 0.0, -1.0]),
}
# The IK never stretches a limb beyond this share of its length unless given the distance to
# reach (a locked knee has no bending plane).
MAX_REACH = 0.9995
# Limbs folded closer than this (metres) beyond shut, and goals this near the root, are kept off
# the law of cosines' singular ends.
MIN_POLE = 1e-4
# A pole (metres) shorter than this has no direction left in float64 (positions of about a metre
# carry about 1e-16 m of rounding); only then is the hint used alone. Any longer pole is kept: a
# limb whose middle joint is 0.02 mm off its line (SMPL's rest arm) still bends where it bends.
ZERO_POLE = 1e-12
# The pole hint weighs as much as a middle joint this far off the limb's line (share of the limb's
# length: about 23 degrees of knee bend for equal bones). A limb bent more than that bends in its
# own plane alone; a straighter one that must bend more is drawn into the hint's plane. (A third
# of it let the rigs' arms, bent 25 degrees more than a nearly straight solve arm, swing their
# elbows 70 degrees in a frame as the solve's bending plane turned about its straight arm.)
POLE_HINT_SHARE = 0.1


def limb_pole_hints(source, limb: str) -> np.ndarray:
    """(F, 3) the source's knee or elbow direction of ``limb`` when straight: its rest pole turned by
    the upper bone's world rotation (so it follows the thigh's or upper arm's twist)."""
    return source.rotations[:, JOINT[LIMBS[limb][0]]] @ REST_POLES[limb]


def row_lengths(vectors: np.ndarray) -> np.ndarray:
    """(F,) lengths of (F, 3) rows (an einsum: 4-5x faster than ``np.linalg.norm`` over a long take)."""
    return np.sqrt(np.einsum("fi,fi->f", vectors, vectors))


def perpendicular(vectors: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The part of ``vectors`` (F, 3) across the unit ``axis`` (F, 3)."""
    return vectors - np.einsum("fi,fi->f", vectors, axis)[:, None] * axis


def two_bone_ik(root, mid, end, goal, pole_hint, distance=None, pole=None):
    """New mid and end positions (F, 3) with rigid upper and lower bones, the end on the root ->
    goal line at ``distance`` (F,) from the root (default: the goal's, clamped to ``MAX_REACH`` of
    the limb), the middle joint on the side of the line that ``pole`` (F, 3) points to (its part
    across the line; default ``mid - root``: the current bending plane), drawn towards
    ``pole_hint`` (F, 3) as far as the limb must bend more than the pole lies off the line (see the
    module docstring)."""
    upper = row_lengths(mid - root)
    lower = row_lengths(end - mid)
    length = upper + lower
    reach = goal - root
    shortest = np.abs(upper - lower) + MIN_POLE  # folded shut
    if distance is None:
        distance = np.clip(row_lengths(reach), shortest, MAX_REACH * length)
    else:
        distance = np.clip(distance, shortest, length)
    axis = reach / np.maximum(row_lengths(reach), MIN_POLE)[:, None]
    along = (upper ** 2 - lower ** 2 + distance ** 2) / (2 * distance)  # law of cosines
    height = np.sqrt(np.maximum(upper ** 2 - along ** 2, 0.0))
    pole = perpendicular(mid - root if pole is None else pole, axis)
    current = row_lengths(pole)
    hint = perpendicular(pole_hint, axis)
    hint /= np.maximum(row_lengths(hint), MIN_POLE)[:, None]
    # The hint's weight (metres): full for a straight limb that must bend by a hint's share or
    # more, none for a limb bent by that share already or one that need not bend further.
    unit = POLE_HINT_SHARE * length
    weight = unit * np.clip(1.0 - current / unit, 0.0, 1.0) * np.clip((height - current) / unit, 0.0, 1.0)
    pole += weight[:, None] * hint
    degenerate = row_lengths(pole) < ZERO_POLE
    pole[degenerate] = hint[degenerate]
    pole /= np.maximum(row_lengths(pole), ZERO_POLE)[:, None]
    return root + along[:, None] * axis + height[:, None] * pole, root + distance[:, None] * axis


def turn_limb(motion, limb, frames, goal, pole_hint, distance=None, pole=None) -> None:
    """Solve ``limb`` (root, mid, end joint names) of ``motion`` on ``frames`` towards ``goal``
    (len(frames), 3) by ``two_bone_ik`` and turn its upper and lower bones' world rotations there
    (edits ``motion.world``; the heads are the caller's to recompute, once for all limbs)."""
    plan = motion.plan
    root, mid, end = (plan.slot(name) for name in limb)
    root_at, mid_at, end_at = (motion.heads[s, frames] for s in (root, mid, end))
    new_mid, new_end = two_bone_ik(root_at, mid_at, end_at, goal, pole_hint, distance, pole)
    turn_upper = swing_rotations(mid_at - root_at, new_mid - root_at)
    lower_now = np.einsum("fij,fj->fi", turn_upper, end_at - mid_at)
    turn_lower = swing_rotations(lower_now, new_end - new_mid) @ turn_upper
    motion.world[root, frames] = turn_upper @ motion.world[root, frames]
    motion.world[mid, frames] = turn_lower @ motion.world[mid, frames]
