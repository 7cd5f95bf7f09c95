"""A limb the tracking lost while the rest of the body holds, searched for among the points
left over.

A frame holds on most of its markers (``TrackOptions.hold_fraction``), so a track can go on
with one lower leg unassigned: the leg moved faster than the prediction, its points fell outside
the gates for a frame or two, the fit then left the leg where the pose prior puts it, and from
there every later gate is drawn around the wrong leg. With the paper's corruption (markers
hidden and shifted every frame) HDM05's right lower leg was unassigned in 40 % of the frames and
its fitted markers 20-34 cm off, for up to a second at a time, while the frames held; the
network that re-acquisition asks is no help there (on those frames it sees the body half
turned). The points are still in the cloud, unassigned: the limb's markers are associated with
them within wide gates and the body fitted to them, round by round with narrower gates, and the
whole body associated again from there. The search is kept only where the body
then explains more markers (``Tracker.score``, which also weighs the pose's plausibility) by
``LIMB_SEARCH_MARGIN``: a ghost taken for the limb moves it where the next association finds
nothing, and the frame keeps what it had.
"""

from __future__ import annotations

import numpy as np

from .associate import associate
from .frames import Frames

# Lower limbs, by the body joints that drive their markers (a marker's joint: the one weighting
# its skin vertex most): below the hip and below the shoulder. The thigh and upper-arm markers
# are left out: they hang off the trunk's joints and stay assigned when the lower limb is lost.
LIMB_JOINTS = {
    "left_lower_leg": ("left_knee", "left_ankle", "left_foot"),
    "right_lower_leg": ("right_knee", "right_ankle", "right_foot"),
    "left_forearm": ("left_elbow", "left_wrist", "left_hand"),
    "right_forearm": ("right_elbow", "right_wrist", "right_hand"),
}
# The joint each limb hangs from: with the limb's own, it is set to rest for the search's second
# start (a lost leg left bent by a wrong stretch is searched for from a straight one too; an ICP
# from the bent leg alone can lock onto the points one marker down the leg).
LIMB_ROOT = {"left_lower_leg": "left_hip", "right_lower_leg": "right_hip", "left_forearm": "left_shoulder",
             "right_forearm": "right_shoulder"}
# A limb is lost where at most this many of its markers are assigned (one may still hold a point
# that happens to lie near the wrong limb) and it has at least
# ``LIMB_MIN_MARKERS`` markers in the layout (fewer: too little shape to move onto the points).
LIMB_LOST_ASSIGNED = 1
LIMB_MIN_MARKERS = 3
# How far the limb is searched for, round by round: its markers are associated with the points left
# over within each gate in turn and the body fitted to them (an ICP with the body in the loop, so
# the leg bends as well as moves; a lower leg swings 30-40 cm in the tenth of a second before its
# gates lose it); after the last, every marker is associated within its own body gate again.
LIMB_SEARCH_GATES_M = (0.6, 0.3)
LIMB_SEARCH_MARGIN = 1.0  # explained markers the found limb must add (as a relabeled seed must)
# A limb is searched for once it has been lost this many frames running (this one and the tracks'
# two before): a limb lost for a frame or two is found again by the tracking itself (and by the
# other pass over the gap), where a search from so near can lock onto the points one marker down
# the foot (HDM05 clean, searched on every lost frame: the left foot read shifted for 4 s).
LIMB_LOST_FRAMES = 3


def limb_groups(body, layout) -> dict[str, np.ndarray]:
    """{limb: marker indices} for the limbs of ``LIMB_JOINTS`` with enough markers in ``layout``."""
    from .seed import landmark_joints

    names = np.array(body.joint_names)[landmark_joints(body, layout)[:layout.num_markers]]
    groups = {limb: np.flatnonzero(np.isin(names, joints)) for limb, joints in LIMB_JOINTS.items()}
    return {limb: markers for limb, markers in groups.items() if len(markers) >= LIMB_MIN_MARKERS}


def lost_limbs(groups: dict[str, np.ndarray], assigned: np.ndarray) -> np.ndarray:
    """(B, G) bool: each limb of ``groups`` lost in each of B frames whose markers ``assigned``
    (B, M) bool (``LIMB_LOST_ASSIGNED``)."""
    if not groups:
        return np.zeros((len(assigned), 0), dtype=bool)
    return np.stack([assigned[:, markers].sum(1) <= LIMB_LOST_ASSIGNED for markers in groups.values()], axis=1)


def _associate_lost(assign: np.ndarray, body_markers: np.ndarray, cloud: np.ndarray, lost_groups, gate: float) -> bool:
    """Associate each lost group's markers (their body positions ``body_markers`` (M, 3)) with the
    points of ``cloud`` no other marker holds, within ``gate``; ``assign`` (M,) is edited.
    Returns whether any group took more than ``LIMB_LOST_ASSIGNED`` points."""
    took = False
    for markers in lost_groups:
        assign[markers] = -1
        free = np.setdiff1d(np.flatnonzero(np.isfinite(cloud).all(-1)), assign[assign >= 0])
        if len(free) < 2:
            continue
        found = associate(body_markers[markers], cloud[free], gate)
        taken = found.point_of_marker >= 0
        assign[markers[taken]] = free[found.point_of_marker[taken]]
        took |= int(taken.sum()) > LIMB_LOST_ASSIGNED
    return took


def recover_lost_limbs(tracker, points_now: np.ndarray, out, betas, before=()) -> int:
    """Search the points left over for each frame's lost limbs (see the module text); ``out``
    (a ``Frames`` of B tracked frames, fitted) takes the search's body where it scores better.
    ``before``: which markers the tracks' earlier frames assigned ((B, M) bool each); a limb is
    searched for only where it was lost in them too (``LIMB_LOST_FRAMES``). Returns the number of
    frames changed."""
    groups = getattr(tracker, "limb_groups", None)
    if not groups:
        return 0
    lost = lost_limbs(groups, out.assign >= 0) & out.done[:, None]
    for assigned in tuple(before)[:LIMB_LOST_FRAMES - 1]:
        lost &= lost_limbs(groups, assigned)
    rows = np.flatnonzero(lost.any(1))
    if not len(rows):
        return 0
    markers_of, names = list(groups.values()), list(groups)
    body = tracker.fitter.body
    # two starts per frame: the body as tracked, and with its lost limbs at rest
    starts = np.concatenate([rows, rows])
    lost_groups = [[markers_of[g] for g in np.flatnonzero(lost[row])] for row in starts]
    trial = Frames(len(starts), tracker.num_markers, tracker.num_landmarks, out.rot.shape[1])
    trial.copy_rows(out, np.arange(len(starts)), starts)
    at_rest = np.arange(len(rows), len(starts))
    for k, row in zip(at_rest, rows):
        for g in np.flatnonzero(lost[row]):
            for joint in (LIMB_ROOT[names[g]],) + LIMB_JOINTS[names[g]]:
                trial.rot[k, body.joint_index(joint)] = np.eye(3)
    trial.body[at_rest] = tracker.body_markers(betas, trial.rot[at_rest], trial.trans[at_rest])
    searching = np.ones(len(starts), dtype=bool)
    for gate in LIMB_SEARCH_GATES_M:
        for k in np.flatnonzero(searching):
            searching[k] = _associate_lost(trial.assign[k], trial.body[k], points_now[starts[k]], lost_groups[k], gate)
        local = np.flatnonzero(searching)
        if not len(local):
            return 0
        tracker.fit_assigned(points_now[starts[local]], trial, local, betas, (trial.rot[local], trial.trans[local]),
                             tracker.refit)
    local = np.flatnonzero(searching)
    # associated again from the found body: every marker within its body gate (the limb's other
    # markers; points the search took from where another marker's gate would have them)
    tracker.associate_batch(trial.body[local], tracker.body_gate(trial.sigma[local]), points_now[starts[local]], trial,
                            local)
    tracker.fit_assigned(points_now[starts[local]], trial, local, betas, (trial.rot[local], trial.trans[local]),
                         tracker.refit)
    score = np.full(len(starts), -np.inf)
    score[local] = tracker.score(trial, local)
    pick = np.where(score[at_rest] > score[:len(rows)], at_rest, np.arange(len(rows)))
    better = score[pick] > tracker.score(out, rows) + LIMB_SEARCH_MARGIN
    out.copy_rows(trial, rows[better], pick[better])
    return int(better.sum())
