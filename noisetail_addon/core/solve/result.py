"""What a solve is given and gives back: its options, its result (AMASS-style arrays plus the
labeling), and the error it raises for input it cannot solve."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..fit.noise_aware import FitOptions
from ..fit.take_fit import TakeFitOptions
from ..layouts import Layout

RESULT_FORMAT = "noisetail-solve-1"
INFERENCE_BATCH = 256
SOLVED_STATUSES = ("ok", "poor_fit")
# The tracking solve's arrays in a saved result, with their stored dtypes.
LABELING_ARRAYS = {"point_labels": np.int16, "marker_points": np.float32, "marker_filled": np.bool_,
                   "label_confidence": np.float32, "frame_track": str}


class SolveError(ValueError):
    pass


@dataclass
class SolveOptions:
    """Options of a solve (flat, by name, so that the Blender add-on can pass a dict)."""

    method: str = "noise_aware"  # noise_aware | plain | barron
    use: str = "both"  # landmarks in the data term: both | markers | joints
    solver: str = "lm"  # lm | lbfgs (slow, the paper's quasi-Newton)
    sigma_init: float = 0.01
    sigma_min: float = 0.003
    sigma_floor_relative: float = 1.5
    prior_weight: float = 0.01
    shape_weight: float = 0.5
    smooth_weight: float = 0.0  # temporal smoothness (off by default)
    stage2_translation: bool = True
    prior: str | None = None  # pose prior file, "isotropic", or None for the shipped one
    shape_frames: int = 40
    lanes: int = 64
    window: int = 1  # frames sharing one sigma per landmark
    warm_stage1: int = 2
    warm_stage2: int = 3
    min_landmarks: int = 12
    betas: list | None = None  # a known shape (skips the shape stage)
    inference_batch: int = INFERENCE_BATCH
    interruptible: bool = False  # Ctrl-C returns the partial result instead of raising
    # The tracking solve (raw clouds with a model): label the points by tracking the body, then
    # fit the recorded points; off = the network's landmarks fitted frame by frame.
    track: bool = True
    # Subject calibration after the first labeling: the MoSh-style placement step on the
    # confidently labeled frames, then the solve again with that layout.
    calibrate: bool = True
    calibration_frames: int = 120  # at most this many labeled frames (spread over the take)
    calibration_rounds: int = 3
    # Label -> calibrate -> label again with the subject's placement, this many times: a first
    # labeling with another subject's placement is right for most markers; the calibration on
    # its confident frames moves the rest toward where this subject wears them.
    calibration_passes: int = 2
    calibration_window_s: float = 30.0  # the opening seconds the calibration learns from (0: the whole take)
    # Fit the network's joint landmarks too, beside the recorded markers (the network then runs on
    # every frame, ~6 ms a frame batched). Measured on CMU 01_01, 600 frames, tracked without
    # calibration (20-frame blocks' RMSE): clean 16.5 -> 17.5 mm mean (worse); at the paper's
    # corruption 24.8 -> 22.9 mm mean and the worst block 336 -> 81 mm (the joints hold a limb
    # whose markers are all hidden longer than the gap bridge). Off by default for its cost and
    # the clean case; on for heavily occluded takes.
    network_joints: bool = False
    # Gaps of a labeled marker up to this long are bridged from its own motion before the final fit
    # (core.track.gapfill); the bridged samples stay flagged as filled. 0: off.
    bridge_gaps_s: float = 0.25
    track_options: dict | None = None  # core.track.TrackOptions fields by name (tuning, experiments)

    def fit_options(self) -> FitOptions:
        return FitOptions(method=self.method, use=self.use, solver=self.solver, sigma_init=self.sigma_init,
                          sigma_min=self.sigma_min, sigma_floor_relative=self.sigma_floor_relative,
                          prior_weight=self.prior_weight, shape_weight=self.shape_weight,
                          smooth_weight=self.smooth_weight, stage2_translation=self.stage2_translation)

    def take_options(self) -> TakeFitOptions:
        return TakeFitOptions(fit=self.fit_options(), shape_frames=self.shape_frames, lanes=self.lanes,
                              window=self.window, warm_stage1=self.warm_stage1, warm_stage2=self.warm_stage2,
                              min_landmarks=self.min_landmarks,
                              betas=None if self.betas is None else np.asarray(self.betas, dtype=np.float64))

    @classmethod
    def from_any(cls, options) -> "SolveOptions":
        if options is None:
            return cls()
        if isinstance(options, cls):
            return options
        if isinstance(options, dict):
            known = {f.name for f in fields(cls)}
            return cls(**{k: v for k, v in options.items() if k in known})
        raise TypeError(f"options must be SolveOptions or a dict, got {type(options).__name__}")


@dataclass
class SolveResult:
    """A solved take. AMASS-style: ``poses`` (F, 24, 3) local axis-angle (SMPL joint order; frames
    that were not solved hold the nearest solved pose, see ``status``), ``trans`` (F, 3),
    ``betas`` (S,), ``mocap_framerate``; NoiseTail's frame: metres, Y up (AMASS is Z up)."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    mocap_framerate: float
    frames: np.ndarray  # (F,) the take's own frame numbers
    landmarks: np.ndarray  # (F, L, 3) the landmarks the body was fitted to (NaN: missing)
    fitted_landmarks: np.ndarray  # (F, L, 3) the solved body's landmarks
    landmark_labels: list[str]
    sigma: np.ndarray  # (F, L) fitted sigma per landmark (m)
    residuals: np.ndarray  # (F, L) |landmark - fitted| (m)
    status: np.ndarray  # (F,) str: ok, poor_fit, invalid_frame, too_few_landmarks, cancelled
    report: dict = field(default_factory=dict)
    body_name: str = ""
    body_path: str = ""
    layout_name: str = ""
    joint_names: list[str] = field(default_factory=list)
    source_path: str = ""
    confidences: np.ndarray | None = None  # (F, L) model confidence, when a model was used
    # The tracking solve's labeling (None for a solve that did not label the raw points):
    point_labels: np.ndarray | None = None  # (F, N) int: layout marker index of each input point, -1 unassigned
    marker_points: np.ndarray | None = None  # (F, M, 3) labeled trajectories: observed where assigned, else the body
    marker_filled: np.ndarray | None = None  # (F, M) bool: marker_points comes from the solved body (gap-filled)
    label_confidence: np.ndarray | None = None  # (F, M) in [0, 1]: the assignment's confidence, NaN unassigned
    frame_track: np.ndarray | None = None  # (F,) str: how the frame was labeled (see core.track.TRACK_STATES)
    calibrated_layout: Layout | None = None  # the subject's placement, when the solve calibrated one (not saved)

    @property
    def solved(self) -> np.ndarray:
        return np.isin(self.status, SOLVED_STATUSES)

    @property
    def frame_residuals(self) -> np.ndarray:
        """(F,) RMS landmark residual per frame over the landmarks that were fitted (m)."""
        used = np.isfinite(self.sigma) & np.isfinite(self.residuals)
        squared = np.where(used, self.residuals, 0.0) ** 2
        count = used.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, np.sqrt(squared.sum(1) / np.maximum(count, 1)), np.nan)

    def save(self, path: str | Path) -> None:
        arrays = {
            "format": np.array(RESULT_FORMAT), "poses": self.poses.astype(np.float32),
            "trans": self.trans.astype(np.float32), "betas": self.betas.astype(np.float32),
            "mocap_framerate": np.array(self.mocap_framerate), "gender": np.array("neutral"),
            "up_axis": np.array("y"), "units": np.array("m"),
            "frames": self.frames.astype(np.int64), "landmarks": self.landmarks.astype(np.float32),
            "fitted_landmarks": self.fitted_landmarks.astype(np.float32),
            "landmark_labels": np.array(self.landmark_labels), "sigma": self.sigma.astype(np.float32),
            "residuals": self.residuals.astype(np.float32), "status": np.array(self.status).astype(str),
            "report": np.array(json.dumps(self.report)), "body_name": np.array(self.body_name),
            "body_path": np.array(self.body_path), "layout_name": np.array(self.layout_name),
            "joint_names": np.array(self.joint_names), "source_path": np.array(self.source_path),
        }
        if self.confidences is not None:
            arrays["confidences"] = self.confidences.astype(np.float32)
        for name in LABELING_ARRAYS:
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value.astype(LABELING_ARRAYS[name])
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "SolveResult":
        with np.load(path, allow_pickle=False) as data:
            if str(data.get("format", "")) != RESULT_FORMAT:
                raise SolveError(f"{path}: not a NoiseTail solve result")
            text = lambda key: str(data[key]) if key in data.files else ""  # noqa: E731
            return cls(poses=data["poses"].astype(np.float64), trans=data["trans"].astype(np.float64),
                       betas=data["betas"].astype(np.float64), mocap_framerate=float(data["mocap_framerate"]),
                       frames=data["frames"], landmarks=data["landmarks"].astype(np.float64),
                       fitted_landmarks=data["fitted_landmarks"].astype(np.float64),
                       landmark_labels=[str(s) for s in data["landmark_labels"]],
                       sigma=data["sigma"].astype(np.float64), residuals=data["residuals"].astype(np.float64),
                       status=data["status"].astype(str), report=json.loads(text("report") or "{}"),
                       body_name=text("body_name"), body_path=text("body_path"), layout_name=text("layout_name"),
                       joint_names=[str(s) for s in data["joint_names"]], source_path=text("source_path"),
                       confidences=data["confidences"].astype(np.float64) if "confidences" in data.files else None,
                       **{name: (data[name].astype(np.float64) if kind == np.float32 else data[name].astype(kind))
                          for name, kind in LABELING_ARRAYS.items() if name in data.files})

