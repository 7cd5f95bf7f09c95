"""Measure whether a source convention's root translation is in scale with its skeleton.

A pipeline that rescaled the skeleton but not the root trajectory (or the reverse) makes planted
feet slide. For clips that travel, we retarget with the root translation scaled by k and find the
k that minimises foot skating on the target (``checks.foot_skate``); the median over a tag's clips
is what ``root_motion_scale`` in ``mappings/<tag>.json`` records. Run::

    python -m training.data root-scale --corpus ../shared/data/cmu --tag deepmimic
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from noisetail_addon.core.body import BodyModel

from .checks import foot_skate
from .retarget import Mapping, calibrate, retarget, sole_vertex_ids
from .skeleton import SourceMotion

SEARCH_RANGE = (0.6, 1.5)
SEARCH_STEPS = 14  # golden-section iterations: brackets k to ~0.5 % of the range
MIN_TRAVEL = 2.0  # metres of hip travel for a clip to say anything about skating


def hip_travel(motion: SourceMotion) -> float:
    xz = motion.root_translation[:, [0, 2]]
    return float(np.sum(np.linalg.norm(np.diff(xz, axis=0), axis=1)))


def best_root_scale(motion: SourceMotion, mapping: Mapping, body: BodyModel) -> float:
    """The root-translation scale that minimises foot skating for one clip (golden section)."""
    calibration = calibrate(motion, replace(mapping, root_motion_scale=1.0), body)
    sole_ids = sole_vertex_ids(body)

    def skate(k: float) -> float:
        result = retarget(motion, replace(mapping, root_motion_scale=k), body, calibration=calibration)
        sole = body.forward(None, result.poses, result.trans, vertex_ids=sole_ids).vertices
        return foot_skate(sole, result.fps)

    ratio = (np.sqrt(5) - 1) / 2
    lo, hi = SEARCH_RANGE
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = skate(a), skate(b)
    for _ in range(SEARCH_STEPS):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = skate(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = skate(b)
    return float((lo + hi) / 2)


def estimate_root_scale(motions: list[SourceMotion], mapping: Mapping, body: BodyModel,
                        progress=None) -> tuple[float, list[float]]:
    """(median best scale, per-clip best scales) over the clips that travel."""
    scales = []
    for motion in motions:
        if hip_travel(motion) >= MIN_TRAVEL:
            scales.append(best_root_scale(motion, mapping, body))
        if progress is not None:
            progress()
    if not scales:
        raise ValueError(f"no clip of '{mapping.tag}' travels {MIN_TRAVEL} m: cannot measure skating")
    return float(np.median(scales)), scales
