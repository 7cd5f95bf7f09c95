"""The solve's inputs resolved: body, layout, frame range, the landmark model and its outputs,
the labeled targets of a labeled take, and the fitter for a body and layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..body import BodyModel, load_body
from ..fit.noise_aware import BodyFitter
from ..fit.prior import load_pose_prior
from ..io.take import MarkerTake
from ..layouts import Layout, LayoutLandmarks, load_layout
from ..layouts.layout import ASSET_LAYOUTS
from .result import SolveError, SolveOptions

DEFAULT_LAYOUTS = ("cmu41", "cmu41_anatomical")  # the first shipped one is the default


def default_layout_name() -> str:
    for name in DEFAULT_LAYOUTS:
        if (ASSET_LAYOUTS / f"{name}.json").exists():
            return name
    raise SolveError(f"no default layout shipped ({', '.join(DEFAULT_LAYOUTS)}); pass a layout")


def resolve_body(body) -> BodyModel:
    return body if isinstance(body, BodyModel) else load_body(body)


def resolve_layout(layout, body: BodyModel, model) -> Layout:
    if isinstance(layout, Layout):
        return layout.check_against(body)
    if layout is None and model is not None:
        name = getattr(getattr(model, "metadata", None), "layout", None) or getattr(model, "layout", None)
        if isinstance(name, Layout):
            return name.check_against(body)
        if name:
            layout = name
    return load_layout(layout or default_layout_name(), body)


def frame_slice(frames, num_frames: int) -> slice:
    if frames is None:
        return slice(0, num_frames)
    if isinstance(frames, slice):
        return frames
    if isinstance(frames, str):
        return parse_frames(frames)
    start, stop = frames
    return slice(start, stop)


def parse_frames(text: str) -> slice:
    """'a:b' (either may be empty; b exclusive), like Python slicing of the take's frames."""
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise SolveError(f"--frames takes 'start:stop' (e.g. 0:600), got '{text}'")
    values = [int(p) if p.strip() else None for p in parts]
    return slice(*values)


def labeled_targets(take: MarkerTake, layout: Layout) -> np.ndarray:
    """(F, L, 3): the take's markers in layout order by label (NaN where absent); joints NaN."""
    from ..layouts.matching import match_markers

    markers = match_markers(layout, take)
    joints = np.full((take.num_frames, len(layout.joints), 3), np.nan)
    return np.concatenate([markers, joints], axis=1)


def model_landmarks(model, points: np.ndarray, valid: np.ndarray, batch: int, layout: Layout, progress=None,
                    cancel=None):
    """Run the landmark model on the valid frames in batches: (landmarks, sigma, confidence)."""
    num_frames = points.shape[0]
    labels = list(getattr(model, "labels", []) or [])
    if labels and labels != layout.landmark_labels:
        raise SolveError(f"the model's landmarks ({len(labels)}) do not match layout '{layout.name}' "
                         f"({layout.num_landmarks}); use the model's own layout")
    num_landmarks = layout.num_landmarks
    out = np.full((num_frames, num_landmarks, 3), np.nan)
    sigma = np.full((num_frames, num_landmarks), np.nan)
    confidence = np.full((num_frames, num_landmarks), np.nan)
    rows = np.flatnonzero(valid)
    for start in range(0, len(rows), batch):
        idx = rows[start:start + batch]
        est = model.predict(points[idx])
        positions = getattr(est, "positions", None)
        if positions is None:  # a (landmarks, confidences) pair
            positions, conf = est
            spread = None
        else:
            conf = getattr(est, "confidence", None)
            spread = getattr(est, "sigma_rms", None)
        out[idx] = positions
        if conf is not None:
            confidence[idx] = conf
        if spread is not None:
            sigma[idx] = spread
        if cancel is not None and cancel.is_set():
            break
    return out, (sigma if np.isfinite(sigma).any() else None), (confidence if np.isfinite(confidence).any() else None)



def make_fitter(body: BodyModel, layout: Layout, opts: "SolveOptions") -> BodyFitter:
    return BodyFitter(LayoutLandmarks(body, layout), load_pose_prior(opts.prior), opts.fit_options())



def open_landmark_model(path=None):
    """The landmark model at ``path`` or, with None, the shipped one; a ``SolveError`` (not a
    traceback) when ONNX Runtime is missing or no model is there."""
    try:
        from ..infer import LandmarkModel, default_model_path
    except ImportError as exc:
        raise SolveError(f"landmark inference is not available ({exc})") from exc
    if path is None:
        try:
            path = default_model_path()
        except FileNotFoundError as exc:
            raise SolveError(f"{exc}; or --labeled to solve a labeled take from its own markers") from exc
    if not Path(path).is_file():
        raise SolveError(f"{path}: landmark model not found")
    try:
        return LandmarkModel(path)
    except Exception as exc:  # ONNX Runtime raises its own types for a file that is not a model
        raise SolveError(f"{path}: not a usable landmark model ({exc})") from exc

