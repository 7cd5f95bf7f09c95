"""Layout calibration (MoSh's marker-placement step) on a labeled take.

Fit one shape for the take and a pose per frame to the labeled markers, then move each marker
to the surface placement that best explains it over the take, and repeat. A placement is a
vertex, a stand-off along its normal and (optionally) a small rest-frame offset skinned with the
vertex's weights. Robust statistics (medians, per-marker outlier frames) keep stretches where a
marker slipped (e.g. a head band) from pulling the placement.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body.model import BodyModel, vertex_normals
from ..fit.frame_lm import PoseFitOptions, fit_poses
from ..fit.linsolve import solve_spd
from ..io.take import MarkerTake
from .landmarks import LayoutLandmarks
from .layout import Layout, LayoutMarker
from .matching import match_markers

PLACEMENT_MODES = ("vertex", "standoff", "offset")
# A marker moves only if its new placement lowers its mean squared error by this fraction.
MIN_IMPROVEMENT = 1e-3


@dataclass
class CalibrationOptions:
    rounds: int = 6
    frame_step: int = 4  # use every n-th frame of the take
    frame_offset: int = 0  # start the every-n-th sampling here (evaluate on frames calibration did not use)
    max_frames: int = 700  # at most this many frames (spread evenly) for speed
    min_visible_fraction: float = 0.75  # frames with fewer matched markers visible are not used
    min_matched_fraction: float = 0.5  # refuse a take that has fewer of the layout's labels
    placement: str = "offset"  # "vertex": slide on the surface at fixed stand-off; "standoff": +own stand-off
    standoff_range: tuple[float, float] = (0.0, 0.08)  # metres; wrist bars stand ~7 cm off the skin
    max_offset: float = 0.03  # metres of free rest-frame offset (mode "offset")
    # A marker's new vertex lies within this of its vertex in the layout given, in the rest pose
    # (None: anywhere on the body). A blind solve's labels can be wrong for a stretch (a foot's
    # heel and toe swapped); left free, the placement step moves a marker to wherever its wrongly
    # labeled points are, and the swap is then learned for good. Labs place a marker within a
    # segment's length of where a layout puts it, not on another part of the body.
    max_move: float | None = None
    # Pull of each shape coefficient toward 0, per frame, in metres of marker error per unit of beta:
    # the shape is one for the whole take, so its prior is counted once per frame it explains. Weak
    # priors let the shape absorb marker placement (betas of 20-30, absurd bodies).
    shape_weight: float = 0.01
    shape_iterations: int = 3  # Gauss-Newton steps on the shape per round
    outlier_mad: float = 4.0  # a marker's frame is an outlier beyond median + k * MAD of its error
    # A weak pull to rest: arms hanging down are ~1.2 rad from the T-pose rest, which a strong prior
    # would bias (shoulder markers); labeled markers constrain every joint that matters here.
    pose: PoseFitOptions = field(default_factory=lambda: PoseFitOptions(iterations=20, pose_prior_weight=0.005))

    def __post_init__(self):
        if self.placement not in PLACEMENT_MODES:
            raise ValueError(f"placement must be one of {PLACEMENT_MODES}, got '{self.placement}'")


@dataclass
class CalibrationResult:
    layout: Layout
    labels: list[str]
    rmse_before: np.ndarray  # (M,) per-marker RMSE (m) with the starting layout, shape fitted
    rmse_after: np.ndarray
    errors_after: np.ndarray  # (F_used, M) per-frame errors (m), NaN where not visible
    inliers_after: np.ndarray  # (F_used, M) bool
    frames: np.ndarray  # take frame indices used
    betas: np.ndarray
    seconds: float

    def summary(self, errors=None, inliers=None) -> dict:
        """Inlier statistics, plus the RMSE over every visible sample (outliers included)."""
        errors = self.errors_after if errors is None else errors
        inliers = self.inliers_after if inliers is None else inliers
        good = errors[inliers & np.isfinite(errors)]
        visible = errors[np.isfinite(errors)]
        return {"rmse_mm": float(np.sqrt(np.mean(good ** 2)) * 1e3), "median_mm": float(np.median(good) * 1e3),
                "p95_mm": float(np.percentile(good, 95) * 1e3), "samples": int(good.size),
                "rmse_all_visible_mm": float(np.sqrt(np.mean(visible ** 2)) * 1e3), "visible_samples": int(visible.size)}

    def table(self) -> str:
        rows = [f"{'marker':8s} {'before mm':>10s} {'after mm':>9s}"]
        for label, before, after in zip(self.labels, self.rmse_before, self.rmse_after):
            rows.append(f"{label:8s} {before * 1e3:10.1f} {after * 1e3:9.1f}")
        s = self.summary()
        before_all = float(np.sqrt(np.nanmean(self.rmse_before ** 2)) * 1e3)
        rows.append(f"{'ALL':8s} {before_all:10.1f} {s['rmse_mm']:9.1f}   (after: median {s['median_mm']:.1f} mm, "
                    f"p95 {s['p95_mm']:.1f} mm over {s['samples']} inlier samples, {len(self.frames)} frames)")
        outlier_share = 1 - self.inliers_after[np.isfinite(self.errors_after)].mean()
        rows.append(f"outlier samples excluded: {outlier_share:.1%} (RMSE over all visible samples "
                    f"{s['rmse_all_visible_mm']:.1f} mm); time {self.seconds:.1f} s")
        return "\n".join(rows)

    def report(self) -> dict:
        return {"layout": self.layout.name, "frames": self.frames.tolist(), "betas": self.betas.tolist(),
                "summary_after": self.summary(), "seconds": self.seconds,
                "rmse_before_all_mm": float(np.sqrt(np.nanmean(self.rmse_before ** 2)) * 1e3),
                "markers": {label: {"rmse_before_mm": float(b * 1e3), "rmse_after_mm": float(a * 1e3)}
                            for label, b, a in zip(self.labels, self.rmse_before, self.rmse_after)}}


def _select_frames(observed: np.ndarray, valid: np.ndarray, options: CalibrationOptions) -> np.ndarray:
    matched = np.isfinite(observed).all(-1).any(0)
    seen = np.isfinite(observed).all(-1)[:, matched].mean(1)
    candidates = np.flatnonzero(valid & (seen >= options.min_visible_fraction))[options.frame_offset::options.frame_step]
    if len(candidates) > options.max_frames:
        candidates = candidates[np.linspace(0, len(candidates) - 1, options.max_frames).round().astype(int)]
    if len(candidates) == 0:
        raise ValueError("no frame of the take has enough labeled markers visible to calibrate")
    return candidates


def _robust_inliers(errors: np.ndarray, k: float) -> np.ndarray:
    med = np.nanmedian(errors, axis=0)
    mad = np.nanmedian(np.abs(errors - med), axis=0)
    return np.isfinite(errors) & (errors <= med + k * 1.4826 * mad + 1e-4)


class _Calibrator:
    def __init__(self, body: BodyModel, layout: Layout, observed: np.ndarray, options: CalibrationOptions,
                 progress: bool):
        self.body, self.options, self.observed = body, options, observed
        self.layout = layout.with_joints([])
        self.home = [m.vertex for m in self.layout.markers]  # each marker's vertex in the layout given
        self.betas = np.zeros(body.num_betas)
        self.rot = self.trans = None
        self.weights = np.isfinite(observed).all(-1).astype(np.float64)
        self.progress = progress
        self._landmarks: LayoutLandmarks | None = None

    def log(self, text: str):
        if self.progress:
            print(text, file=sys.stderr, flush=True)

    def landmarks(self) -> LayoutLandmarks:
        """The current layout's landmarks with their Jacobians, built once per layout (a placement
        round makes a new layout): the shaped-support cache and the Jacobians' precomputation then
        serve every pose and shape pass of the round."""
        if self._landmarks is None or self._landmarks.layout is not self.layout:
            self._landmarks = LayoutLandmarks(self.body, self.layout)
        return self._landmarks

    def fit_poses(self):
        fit = fit_poses(self.landmarks(), self.observed, self.betas, self.rot, self.trans, self.weights, self.options.pose)
        self.rot, self.trans = fit.rot_local, fit.trans
        return fit.residuals

    def fit_shape(self):
        """Gauss-Newton on the shared shape with poses fixed (the exact shape Jacobian)."""
        lm = self.landmarks()
        shape_jacobian = lm.shape_jacobian
        visible = self.weights > 0
        target = np.where(visible[..., None], self.observed, 0.0)
        reg = self.options.shape_weight * np.sqrt(len(self.observed))
        for _ in range(self.options.shape_iterations):
            result = lm.compute(self.betas, self.rot, self.trans)
            residual = ((result.landmarks - target) * self.weights[..., None]).reshape(-1)
            jac = (shape_jacobian(result, self.betas) * self.weights[..., None, None]).reshape(-1, self.body.num_betas)
            hessian = jac.T @ jac + reg ** 2 * np.eye(self.body.num_betas)
            gradient = jac.T @ residual + reg ** 2 * self.betas
            self.betas = self.betas - solve_spd(hessian, gradient)

    def errors(self) -> np.ndarray:
        pred = self.landmarks()(self.betas, self.rot, self.trans)
        return np.where(self.weights > 0, np.linalg.norm(pred - np.nan_to_num(self.observed), axis=-1), np.nan)

    def place_markers(self, inliers: np.ndarray):
        """Move each marker to the placement that best explains its inlier observations."""
        body, options = self.body, self.options
        rest_all = body.shaped_vertices(self.betas)[0]
        normals_all = vertex_normals(rest_all[None], body.faces)[0]
        out = body.forward(self.betas, self.rot, self.trans)
        low, high = options.standoff_range
        markers = []
        for m, marker in enumerate(self.layout.markers):
            use = inliers[:, m]
            if use.sum() < 3:
                markers.append(marker)
                continue
            # Observations carried back to the rest pose by the marker vertex's blended transform.
            blended = np.einsum("j,bjrc->brc", body.weights[marker.vertex], out.skinning[use])
            local = np.linalg.solve(blended[:, :, :3], (self.observed[use, m] - blended[:, :, 3])[..., None])[..., 0]
            target = np.median(local, axis=0)
            if options.placement == "vertex":
                standoff = np.full(body.num_vertices, marker.distance_from_skin)
            else:
                standoff = np.clip(np.einsum("vc,vc->v", target - rest_all, normals_all), low, high)
            miss = target - rest_all - standoff[:, None] * normals_all
            cost = np.einsum("vc,vc->v", miss, miss)
            if options.max_move is not None:
                far = np.linalg.norm(rest_all - rest_all[self.home[m]], axis=1) > options.max_move
                cost = np.where(far, np.inf, cost)
            vertex = int(np.argmin(cost))
            offset = (0.0, 0.0, 0.0)
            if options.placement == "offset":
                vec = miss[vertex]
                norm = np.linalg.norm(vec)
                offset = tuple(float(c) for c in (vec if norm <= options.max_offset else vec * options.max_offset / norm))
            markers.append(LayoutMarker(marker.label, vertex, float(standoff[vertex]), offset))
        # Block coordinate descent: with shape and poses fixed, a marker keeps its old placement
        # unless the new one explains its inlier observations better, so a round never gets worse
        # by moving a marker (e.g. onto a neighbouring segment whose skinning fits it worse).
        old_errors = self.errors()
        candidate = Layout(self.layout.name, self.layout.body, markers, [], self.layout.description,
                           self.layout.source_path, dict(self.layout.extra))
        previous, self.layout = self.layout, candidate
        new_errors = self.errors()
        keep_old = ~(_mean_square(new_errors, inliers) < (1 - MIN_IMPROVEMENT) * _mean_square(old_errors, inliers))
        self.layout.markers = [old if keep else new for old, new, keep in zip(previous.markers, markers, keep_old)]
        return int((~keep_old).sum())


def calibrate_layout(body: BodyModel, layout: Layout, take: MarkerTake, options: CalibrationOptions | None = None,
                     progress: bool = False, init=None) -> CalibrationResult:
    """MoSh's placement step: poses, one shape and each marker's placement fitted to the take's
    labeled markers in rounds. ``init``: (rot (F, J, 3, 3), trans (F, 3), betas) per take frame to
    start from (the tracking solve's bodies: the poses are then refined, not found from a rigid
    alignment, which is most of a cold calibration's time)."""
    options = options or CalibrationOptions()
    started = time.perf_counter()
    layout.check_against(body)
    observed_all = match_markers(layout, take, options.min_matched_fraction)
    valid = np.ones(take.num_frames, bool) if take.valid is None else np.asarray(take.valid, bool)
    frames = _select_frames(observed_all, valid, options)
    cal = _Calibrator(body, layout, observed_all[frames], options, progress)
    if init is not None:
        rot, trans, betas = init
        cal.rot, cal.trans = np.array(rot[frames], dtype=np.float64), np.array(trans[frames], dtype=np.float64)
        cal.betas = np.array(betas, dtype=np.float64)
    cal.log(f"calibrating '{layout.name}' on {len(frames)} frames of {take.source_path} ({options.placement} placement)")

    def fit_body(label: str):
        for _ in range(2):
            cal.fit_poses()
            cal.fit_shape()
        cal.fit_poses()
        errors = cal.errors()
        inliers = _robust_inliers(errors, options.outlier_mad)
        rms = np.sqrt(np.mean(errors[inliers] ** 2))
        cal.log(f"  {label}: marker RMSE {rms * 1e3:.1f} mm over inliers ({time.perf_counter() - started:.0f} s)")
        return errors, inliers, rms

    errors, inliers, rms = fit_body("starting layout")
    rmse_before = _per_marker_rmse(errors, inliers)
    best = None
    for round_index in range(options.rounds):
        moved = cal.place_markers(inliers)
        errors, inliers, rms = fit_body(f"round {round_index + 1}/{options.rounds}, moved {moved} markers")
        if best is None or rms < best[0]:
            best = (rms, list(cal.layout.markers), errors, inliers, cal.betas.copy())
        if moved == 0:
            break
    if best is not None:  # the refits re-select inliers, so keep the round that explained the take best
        _, cal.layout.markers, errors, inliers, cal.betas = best
    description = (f"{layout.description} Calibrated on {Path(take.source_path).name} "
                   f"({len(frames)} frames, {options.placement} placement).").strip()
    calibrated = Layout(layout.name, layout.body, cal.layout.markers, list(layout.joints), description,
                        "", dict(layout.extra))
    return CalibrationResult(calibrated, layout.marker_labels, rmse_before, _per_marker_rmse(errors, inliers),
                             errors, inliers, frames, cal.betas, time.perf_counter() - started)


def _mean_square(errors: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """(M,) mean squared error of each marker over its inlier frames."""
    squared = np.where(inliers, errors, 0.0) ** 2
    return squared.sum(0) / np.maximum(inliers.sum(0), 1)


def _per_marker_rmse(errors: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    squared = np.where(inliers, errors, np.nan) ** 2
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.nanmean(squared, axis=0))
