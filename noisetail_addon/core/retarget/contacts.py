"""Feet that stand still in the solve stand still on the rig.

A different leg length, a scaled root and other proportions make a rig's planted foot drift
even where the solve's does not. Contacts are read from the solve (the ankle low and slow, see
the thresholds below); over each contact the rig's ankle is held over one spot of the floor (where
it stood on average; its height follows the solve): first by shifting the whole rig over the floor
(a root correction: the mean pull of the planted feet), then by the two-bone leg IK of ``ik`` for
what is left (hip -> knee -> ankle, the knee kept in its bending plane), eased in and out over
``BLEND_SECONDS`` so the leg does not pop. The foot keeps its world rotation, so the toes follow
the solve. After the proportion pass (``proportions``), the feet already stand where the scaled
solve's do, so this pass only takes out the solve's own slide over the contact: the contact wins.
"""

from __future__ import annotations

import numpy as np

from .ik import limb_pole_hints, turn_limb
from .transfer import JOINT, LEG_CHAINS, RigMotion, SourcePose

# A foot is planted where its ankle is within this height (metres) of the take's floor for that
# ankle (a low percentile of its height over the take: robust to a few bad frames) ...
CONTACT_HEIGHT = 0.05
CONTACT_FLOOR_PERCENTILE = 5
# ... and moves slower than this over the floor (m/s): a standing foot's solve jitters at a few
# cm/s, a walking foot swings at well over 1 m/s.
CONTACT_SPEED = 0.25
# Shorter contacts (seconds) are a foot passing low through its swing, not a step.
MIN_CONTACT_SECONDS = 0.1
# The IK eases in and out over this long (seconds) around a contact.
BLEND_SECONDS = 0.1
# Only the floor-plane coordinates (core x, z) are held: holding the height too would make a nearly
# straight standing leg fold its knee by centimetres for every millimetre the pelvis bobs.
HORIZONTAL = np.array([0, 2])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop)) of the True runs of a (F,) mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def detect_contacts(source: SourcePose) -> dict[str, np.ndarray]:
    """side -> (F,) bool: frames where the solve's foot is planted."""
    out = {}
    min_frames = max(int(round(MIN_CONTACT_SECONDS * source.fps)), 1)
    for side, (_, _, ankle_name) in LEG_CHAINS.items():
        ankle = source.joints[:, JOINT[ankle_name]]
        height = ankle[:, 1] - np.percentile(ankle[:, 1], CONTACT_FLOOR_PERCENTILE)
        if len(ankle) > 1:
            speed = np.linalg.norm(np.gradient(ankle[:, [0, 2]], axis=0), axis=1) * source.fps
        else:
            speed = np.zeros(len(ankle))
        planted = (height < CONTACT_HEIGHT) & (speed < CONTACT_SPEED)
        for start, stop in _runs(planted):
            if stop - start < min_frames:
                planted[start:stop] = False
        out[side] = planted
    return out


def _anchor_targets(ankle: np.ndarray, planted: np.ndarray, blend_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame where the rig's ankle (F, 3) is pulled to, and the pull's weight in [0, 1].

    Over a contact the rig's ankle is held over one spot of the floor, where it stood on average:
    the drift that proportions add goes, and a foot the solve keeps still stays still. Its height
    is left to the solve. Around a contact the foot moves as it does, offset by what the contact
    moved it at its first (or last) frame, eased out: the correction the contact needs, not a pull
    of the swinging foot onto the spot (with the feet matched that shifted the example take's rig by
    up to 49 mm and left its ankle 6 cm off the solve's around a contact)."""
    frames = len(ankle)
    target = ankle.copy()
    weight = np.zeros(frames)
    distance = np.full(frames, np.inf)
    for start, stop in _runs(planted):
        spot = ankle[start:stop].mean(axis=0)
        lo, hi = max(start - blend_frames, 0), min(stop + blend_frames, frames)
        span = np.arange(lo, hi)
        gap = np.maximum(np.maximum(start - span, span - (stop - 1)), 0)
        closer = gap < distance[span]  # between two contacts, the nearer one pulls
        span, gap = span[closer], gap[closer]
        distance[span] = gap
        weight[span] = 1.0 - gap / (blend_frames + 1)
        boundary = np.clip(span, start, stop - 1)  # the contact's frame nearest each (itself inside it)
        target[span[:, None], HORIZONTAL] = (ankle[span] + spot - ankle[boundary])[:, HORIZONTAL]
    return target, weight


def plant_feet(motion: RigMotion, source: SourcePose) -> None:
    """Keep the rig's planted feet where the solve's are (edits ``motion``).

    First the root: the rig is shifted over the floor by the pull of its planted feet (the mean of
    both where both stand), so a leg need not bend for a drift the whole body can take; then each
    leg's IK takes what is left (the two feet disagree)."""
    plan = motion.plan
    motion.contacts = detect_contacts(source)
    blend_frames = int(round(BLEND_SECONDS * source.fps))
    goals, weights = {}, {}
    for side, (_, _, ankle_name) in LEG_CHAINS.items():
        goals[side], weights[side] = _anchor_targets(motion.heads[plan.slot(ankle_name)], motion.contacts[side],
                                                     blend_frames)
    if not any(w.any() for w in weights.values()):
        motion.root_shift = np.zeros((source.num_frames, 3))
        return
    pull = sum(weights[side][:, None] * (goals[side] - motion.heads[plan.slot(chain[2])])
               for side, chain in LEG_CHAINS.items())
    root_shift = np.zeros_like(pull)
    root_shift[:, HORIZONTAL] = (pull / np.maximum(sum(weights.values()), 1.0)[:, None])[:, HORIZONTAL]
    motion.root_shift = root_shift
    motion.place_heads(source)
    for side, chain in LEG_CHAINS.items():
        frames = np.flatnonzero(weights[side] > 0)
        if not len(frames):
            continue
        ankle_at = motion.heads[plan.slot(chain[2]), frames]
        wanted = ankle_at + weights[side][frames, None] * (goals[side][frames] - ankle_at)
        turn_limb(motion, chain, frames, wanted, limb_pole_hints(source, f"{side}_leg")[frames])
    # the ankles' own rotations stay: only the heads below the thighs move
    motion.place_heads(source)
