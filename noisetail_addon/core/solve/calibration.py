"""The subject calibration stage: MoSh's placement step on the frames tracking labeled
confidently, and the check that undoes label swaps a calibration would learn."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from ..body import BodyModel
from ..io.take import MarkerTake
from ..layouts import Layout, LayoutLandmarks
from .result import SolveOptions


@dataclass
class Calibration:
    betas: np.ndarray
    report_summary: dict


# The calibration learns from frames whose points are labeled confidently: frames tracking held
# with at least this share of the take's typical marker count assigned. Gated on the labeling,
# not on how well the layout being replaced explains the points: a new subject's markers sit
# further from the shipped sites than any such radius (CMU 02_05, HDM05: no frame passed one).
CALIBRATION_COUNT_FRACTION = 0.9
CALIBRATION_MIN_FRAMES = 20  # fewer confident frames than this: too little to place 41 markers
# How far the subject calibration may move a marker from its layout site (rest pose): the
# asymmetry markers of the CMU set sit up to 0.3 of a segment (about 13 cm of a shin) from where
# another subject wears them; a marker further away is a label the first labeling got wrong
# (a foot's heel and toe: 20-25 cm apart), which the calibration must not learn.
CALIBRATION_MAX_MOVE_M = 0.15


def confident_frames(tracked) -> np.ndarray:
    """(F,) bool: the frames the calibration may learn from (see ``CALIBRATION_COUNT_FRACTION``)."""
    return tracked.holds & (tracked.count >= CALIBRATION_COUNT_FRACTION * max(tracked.typical_count, 1))


def frame_ranges(mask: np.ndarray, first_frame: int = 0) -> list[list[int]]:
    """[[start, stop], ...] (the take's frame numbers, stop exclusive) of each run of True."""
    padded = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [[int(a) + first_frame, int(b) + first_frame] for a, b in zip(edges[::2], edges[1::2])]


def calibrate_subject(take: MarkerTake, tracked, body: BodyModel, layout: Layout, opts: "SolveOptions"):
    """The MoSh placement step on the frames tracking labeled confidently. Returns
    ((layout, betas, summary) or None, a note: the frames used or why it was skipped)."""
    from ..layouts.calibrate import CalibrationOptions, calibrate_layout

    labeled = tracked.labeled_points(np.asarray(take.points, dtype=np.float64))
    confident = confident_frames(tracked)
    gate = (f"held by tracking with >= {CALIBRATION_COUNT_FRACTION:.0%} of the take's typical "
            f"{tracked.typical_count} markers assigned")
    if confident.sum() < CALIBRATION_MIN_FRAMES:
        return None, {"skipped": f"only {int(confident.sum())} of {len(confident)} frames labeled confidently "
                                 f"({gate}); {CALIBRATION_MIN_FRAMES} needed"}
    options = CalibrationOptions(rounds=opts.calibration_rounds, frame_step=1, max_frames=opts.calibration_frames,
                                 min_matched_fraction=0.25, max_move=CALIBRATION_MAX_MOVE_M)
    labeled_take = MarkerTake(points=labeled, fps=take.fps, valid=confident, labels=layout.marker_labels,
                              source_path=take.source_path or "take", first_frame=take.first_frame)
    try:
        # Cold, not from the tracked bodies (``init``): warm-started, CMU 01_01's calibration ended
        # worse than it began (marker RMSE 7.5 -> 7.7 mm; RSHO and RSHN 40-46 mm off; blind
        # 13.7 mm, cold 12.4 mm) -- the tracking fit's shape and poses are a poorer start for the
        # placement step than its own rigid alignment.
        result = calibrate_layout(body, layout, labeled_take, options)
    except ValueError as exc:
        return None, {"skipped": f"the placement step failed on {int(confident.sum())} confident frames: {exc}"}
    calibrated, relabeled = relabel_swapped_placements(body, layout, result.layout, result.betas)
    used = np.zeros(take.num_frames, dtype=bool)
    used[np.asarray(result.frames, dtype=np.int64)] = True
    summary = {"relabeled": relabeled, "frames": int(len(result.frames)), "seconds": result.seconds,
               "confident_frames": int(confident.sum()), "gate": gate,
               "frames_used": [int(f) + take.first_frame for f in result.frames],
               "frame_ranges_used": frame_ranges(used, take.first_frame),
               "rmse_before_mm": float(np.sqrt(np.nanmean(result.rmse_before ** 2)) * 1e3),
               "rmse_after_mm": float(np.sqrt(np.nanmean(result.rmse_after ** 2)) * 1e3),
               "betas": [float(b) for b in result.betas]}
    return (calibrated, result.betas, summary), summary


# A marker the layout lists as worn on the midline ("midline": the spine, the sternum) whose labeled
# points sit further than this from the body's midline is taken for another label's marker; one
# whose points sit within it is on the midline. Labs' midline markers sit within 2 cm of it (CMU
# 01_01, 02_05, HDM05: T10, C7, CLAV, STRN 0-21 mm); the CMU set's asymmetry marker RBAC 87-102 mm.
# HDM05 labeled the wrong way round, off the other midline markers' plane: T10 88 mm, RBAC 16 mm.
MIDLINE_TOLERANCE_M = 0.04
MIDLINE_JOINTS = ("pelvis", "spine1", "spine2", "spine3", "neck", "head")
MIDLINE_SAMPLE_FRAMES = 240  # confident frames the lateral offsets are read from (spread over the take)


def swap_labels(tracked, layout: Layout, swaps) -> Layout:
    """Apply ``swaps`` ([(a, b), ...] marker indices) to a labeling and the layout it was made
    with: the points labeled a become b's and the other way round, and so do the placements
    learned from them (the labeling and the placements stay one pair; only the names move).
    ``tracked`` is changed in place; returns the layout with the placements swapped."""
    markers = list(layout.markers)
    for a, b in swaps:
        for name in ("point_of_marker", "confidence", "distance", "sigma"):
            array = getattr(tracked, name)
            array[:, [a, b]] = array[:, [b, a]]
        markers[a] = replace(layout.markers[b], label=layout.markers[a].label)
        markers[b] = replace(layout.markers[a], label=layout.markers[b].label)
    return replace(layout, markers=markers, joints=list(layout.joints), extra=dict(layout.extra))


def _rest_midline_x(body: BodyModel, betas) -> float:
    """The body's midline at rest (X is its lateral axis there): where its spine's joints lie."""
    spine = [body.joint_index(name) for name in MIDLINE_JOINTS if name in body.joint_names]
    return float(np.median(body.rest_joints(betas)[0][spine, 0]))


def labeled_rest_positions(body: BodyModel, layout: Layout, tracked, labeled: np.ndarray, confident: np.ndarray,
                           joint: int | None = None):
    """((M, 3) each marker's labeled points carried into the rest pose by the joint that drives it
    (or by ``joint`` for every marker: 0, the pelvis) in the tracked bodies, median over up to ``MIDLINE_SAMPLE_FRAMES`` confident frames; (M,) bool:
    markers seen on enough of them)."""
    from ..track.seed import landmark_joints

    num_markers = layout.num_markers
    frames = np.flatnonzero(confident)
    if len(frames) == 0:
        return np.full((num_markers, 3), np.nan), np.zeros(num_markers, dtype=bool)
    frames = frames[np.linspace(0, len(frames) - 1, min(MIDLINE_SAMPLE_FRAMES, len(frames))).round().astype(int)]
    joints = landmark_joints(body, layout)[:num_markers] if joint is None else np.full(num_markers, joint)
    skin = body.forward(tracked.betas, tracked.rot[frames], tracked.trans[frames]).skinning[:, joints]  # (F, M, 3, 4)
    points = labeled[frames]
    seen = np.isfinite(points).all(-1)
    rest_points = np.einsum("fmji,fmj->fmi", skin[..., :3], np.nan_to_num(points) - skin[..., 3])  # R^T (x - t)
    rest_points[~seen] = np.nan
    counted = seen.sum(0) >= CALIBRATION_MIN_FRAMES
    with warnings.catch_warnings():  # a marker never seen: an all-NaN median, not counted
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(rest_points, axis=0), counted


def side_relabeling(body: BodyModel, reference: Layout, layout: Layout, tracked, labeled: np.ndarray,
                    confident: np.ndarray):
    """Left/right partners labeled the wrong way round: [(a, b), ...] marker indices whose points
    sit the wrong way round across the body (a's on b's side of b's). A marker's side is its ``reference`` site's (the
    layout the solve started from: a calibration that learned a swap moves the sites across);
    partners are each other's mirror image there (``track.seed.mirror_partners``); a marker's
    points are read in the rest pose through the pelvis, so that the right toe's point labeled
    LTOE lands right of the left toe's. The suite's NexGen test1 take (Plug-in Gait): LTOE and
    RTOE read the wrong way round in every frame, the fitted feet turned in to reach them."""
    from ..track.seed import mirror_partners

    num_markers = layout.num_markers
    spine_x = _rest_midline_x(body, tracked.betas)
    sites = LayoutLandmarks(body, reference.with_joints([]))(tracked.betas)[0][:num_markers]
    side = np.where(np.abs(sites[:, 0] - spine_x) > MIDLINE_TOLERANCE_M, np.sign(sites[:, 0] - spine_x), 0.0)
    partner = mirror_partners(sites, num_markers)[:num_markers]
    # Read through the pelvis, not the marker's own joint: a fit that follows swapped toes turns each
    # foot in towards the other (test1), and in the foot's own frame the toe then looks at home.
    where, counted = labeled_rest_positions(body, layout, tracked, labeled, confident, joint=0)
    lateral = where[:, 0] - spine_x
    swaps = []
    for a in range(num_markers):
        b = int(partner[a])
        if b <= a or partner[b] != a or side[a] == 0 or side[b] != -side[a] or not (counted[a] and counted[b]):
            continue
        # a's points further to b's side than b's own, by more than the tolerance (read as an order
        # across the body, not against the midline: a pelvis fitted to swapped feet sits off-centre)
        if side[a] * (lateral[a] - lateral[b]) < -MIDLINE_TOLERANCE_M:
            swaps.append((a, b))
    return swaps


def midline_relabeling(body: BodyModel, layout: Layout, tracked, labeled: np.ndarray, confident: np.ndarray):
    """Label swaps that put the layout's midline markers back on the midline: [(a, b), ...] marker
    indices whose labels the first labeling swapped. A lab that wears a back marker elsewhere
    than the layout (HDM05: the CMU set's RBAC on the left of the back, its T10 higher than
    CMU's) gets the two labeled the wrong way round from the first labeling on (every frame of
    the take): both placements then explain the points, and nothing in the residuals tells them
    apart. The midline does: each marker's labeled points are carried into the rest pose by
    the joint that drives it (the tracked bodies) and their median offset across the body read;
    a midline marker off the midline whose points lie within ``RELABEL_GATE_M`` of a marker's
    that sits on it (and is not a midline marker itself) swaps labels with the nearest such (at
    most one swap a call)."""
    midline = [layout.marker_labels.index(label) for label in layout.extra.get("midline", [])
               if label in layout.marker_labels]
    if not midline:
        return []
    where, counted = labeled_rest_positions(body, layout, tracked, labeled, confident)
    if not counted.any():
        return []
    # The midline, where a marker is checked against it: the plane (lateral X as a function of
    # height Y and depth Z) through the other midline markers' points, so that a tracked body
    # that a swap has turned or shifted against the points (HDM05: the spine 5 cm to one side
    # of the back markers) measures from where the points say the midline is; with fewer than
    # three others, the spine's joints at rest.
    spine_x = _rest_midline_x(body, tracked.betas)

    def lateral_offsets(m) -> np.ndarray:
        others = [k for k in midline if k != m and counted[k]]
        if len(others) < 3:
            return np.abs(where[:, 0] - spine_x)
        design = np.column_stack([np.ones(len(others)), where[others, 1], where[others, 2]])
        plane = np.linalg.lstsq(design, where[others, 0], rcond=None)[0]
        return np.abs(where[:, 0] - (plane[0] + plane[1] * where[:, 1] + plane[2] * where[:, 2]))

    # One swap at a time, the midline marker furthest off first: a swapped one also tilts the plane
    # the others are measured from, so theirs would be read off a wrong plane.
    offsets = {m: lateral_offsets(m) for m in midline if counted[m]}
    for m in sorted(offsets, key=lambda k: -offsets[k][k]):
        off = offsets[m]
        if off[m] <= MIDLINE_TOLERANCE_M:
            break
        distance = np.linalg.norm(where - where[m], axis=1)
        on_midline = counted & (off <= MIDLINE_TOLERANCE_M) & (distance < RELABEL_GATE_M)
        on_midline[midline] = False
        if on_midline.any():
            candidates = np.flatnonzero(on_midline)
            return [(int(m), int(candidates[np.argmin(distance[candidates])]))]
    return []


# A marker pair worn across a segment (a wrist bar's thumb and little-finger ends) is told apart
# by handedness, which no placement height changes: the side of the plane through the segment's
# axis and the pair on which a third marker beyond it sits (the hand's FIN on the back of the
# hand). The labeled points must put it on the other side than the layout does on this share of
# the confident frames where all four are seen, by at least ``HANDEDNESS_MIN_OFFSET_M`` (median),
# for the two to swap names. Labs' FIN sits 7-21 mm off the bar's plane on the side the layout
# says (CMU 01_01, 02_05, HDM05's left, NexGen test1, Vicon zerowire's left, every frame of most);
# nearer than 5 mm (zerowire's right: 2 mm, HDM05's right: 4 mm) it tells nothing.
HANDEDNESS_MIN_SHARE = 0.9
HANDEDNESS_MIN_OFFSET_M = 0.005


def handedness_offsets(pair_a: np.ndarray, pair_b: np.ndarray, axis_from: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """(...,) metres: how far ``towards`` sits off the plane through the segment's axis (from
    ``axis_from`` to the pair's centre) and the pair (from b to a), signed by the normal
    axis x (a - b). NaN where a point is missing or the plane is degenerate."""
    centre = 0.5 * (pair_a + pair_b)
    normal = np.cross(centre - axis_from, pair_a - pair_b)
    length = np.linalg.norm(normal, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("...i,...i->...", normal, towards - centre) / np.where(length > 0, length, np.nan)


def handedness_relabeling(body: BodyModel, reference: Layout, layout: Layout, betas, labeled: np.ndarray,
                          confident: np.ndarray):
    """Pairs across a segment labeled the wrong way round: [(a, b), ...] marker indices, from the
    layout's ``"handedness"`` entries ({"pair": [A, B], "axis_from": ELB, "towards": FIN}). The
    sign the ``reference`` layout's rest sites give is the anatomy's; the labeled points' sign,
    frame by frame, is the labeling's (see ``HANDEDNESS_MIN_SHARE``). Vicon's zerowire take
    (Plug-in Gait): its left wrist's two bar markers, 44 mm apart where the layout's CMU bar is
    15 cm, read the wrong way round in every frame; the fitted forearm twisted to follow them."""
    labels = layout.marker_labels
    entries = [e for e in layout.extra.get("handedness", [])
               if all(k in labels for k in (*e["pair"], e["axis_from"], e["towards"]))]
    if not entries:
        return []
    sites = LayoutLandmarks(body, reference.with_joints([]))(betas)[0]
    rows = labeled[np.flatnonzero(confident)]
    swaps = []
    for entry in entries:
        a, b = (labels.index(k) for k in entry["pair"])
        from_, towards = labels.index(entry["axis_from"]), labels.index(entry["towards"])
        at_rest = float(handedness_offsets(sites[a], sites[b], sites[from_], sites[towards]))
        if not abs(at_rest) >= HANDEDNESS_MIN_OFFSET_M:
            continue  # the layout's own sites do not tell the two ends apart
        seen = handedness_offsets(rows[:, a], rows[:, b], rows[:, from_], rows[:, towards])
        seen = seen[np.isfinite(seen)] * np.sign(at_rest)  # > 0: the side the layout says
        if (len(seen) >= CALIBRATION_MIN_FRAMES and np.mean(seen < 0) >= HANDEDNESS_MIN_SHARE
                and np.median(seen) <= -HANDEDNESS_MIN_OFFSET_M):
            swaps.append((a, b))
    return swaps


# A cycle of labels is re-assigned when the placements it needs lie this much closer (each, and in
# all) to the shipped placements of the labels it takes.
RELABEL_GAIN_FRACTION = 0.5
RELABEL_MIN_GAIN_M = 0.03
RELABEL_GATE_M = 0.15


def relabel_swapped_placements(body: BodyModel, reference: Layout, calibrated: Layout, betas: np.ndarray):
    """Undo label swaps that a calibration learned. When a first labeling swaps two nearby markers
    (a wrist bar's two ends, say) over the whole take, the calibration moves each marker to the
    other's site and the swap then explains the take perfectly. Compared in the rest pose, each
    swapped marker's calibrated placement lies near the *other* label's reference placement: an
    optimal assignment of calibrated placements to reference sites finds such cycles, and the
    labels are given the placements of their own sites. Returns (layout, [relabelled cycles])."""
    from scipy.optimize import linear_sum_assignment

    def rest(layout):
        return LayoutLandmarks(body, layout.with_joints([]))(betas)[0]

    ours, theirs = rest(calibrated), rest(reference)
    distance = np.linalg.norm(ours[:, None] - theirs[None], axis=-1)
    cost = np.where(distance < RELABEL_GATE_M, distance, 10.0)
    rows, cols = linear_sum_assignment(cost)
    target = np.arange(len(ours))
    target[rows] = cols
    markers = list(calibrated.markers)
    relabeled, seen = [], set()
    for start in range(len(target)):
        if start in seen or target[start] == start:
            continue
        cycle, i = [], start
        while i not in seen:
            seen.add(i)
            cycle.append(i)
            i = int(target[i])
        before = distance[cycle, cycle].sum()
        after = distance[cycle, target[cycle]].sum()
        if after < RELABEL_GAIN_FRACTION * before and before - after > RELABEL_MIN_GAIN_M * len(cycle):
            # the points labelled i are marker target[i]: that label takes i's placement
            for i in cycle:
                j = int(target[i])
                markers[j] = replace(calibrated.markers[i], label=calibrated.markers[j].label)
            relabeled.append([calibrated.markers[i].label for i in cycle])
    if not relabeled:
        return calibrated, []
    return Layout(calibrated.name, calibrated.body, markers, list(calibrated.joints), calibrated.description,
                  calibrated.source_path, dict(calibrated.extra)), relabeled

