"""The subject calibration stage: MoSh's placement step on the frames tracking labeled
confidently, and the check that undoes label swaps a calibration would learn."""

from __future__ import annotations

from dataclasses import dataclass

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
                m = calibrated.markers[i]
                markers[j] = type(m)(calibrated.markers[j].label, m.vertex, m.distance_from_skin, m.offset)
            relabeled.append([calibrated.markers[i].label for i in cycle])
    if not relabeled:
        return calibrated, []
    return Layout(calibrated.name, calibrated.body, markers, list(calibrated.joints), calibrated.description,
                  calibrated.source_path, dict(calibrated.extra)), relabeled

