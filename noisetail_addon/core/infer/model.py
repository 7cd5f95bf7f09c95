"""``LandmarkModel``: raw marker clouds -> landmarks (markers then joints) in world units + sigma.

    model = LandmarkModel()                       # the shipped model (assets/models), 2 threads
    est = model.predict(clouds)                   # list of (N_i, 3) arrays, or (B, N, 3) NaN-padded
    est.positions  # (B, L, 3) metres      est.sigma (B, L, 3) metres     est.confidence (B, L)

Per frame: normalization from the input cloud alone and the two orthographic depth views, both
by ``core.render`` (the very code the training data mirror in torch), then the ONNX graph (UNet,
spatial softmax, centre of mass, fusion: ``training/export.py``), then the inverse normalization.
A point-attention model (metadata ``noisetail.input`` = "points") reads the normalized cloud itself
(``core.render.normalized_cloud``) and also returns each landmark's soft assignment over the
points (``LandmarkEstimate.assignment``); everything else is the same.
Offline takes run in batches (``batch_size``), live frames at batch 1 (``predict_frame``).

The ONNX file carries the input contract in its metadata (layout, labels, resolution, splat
radius, normalization constants); loading refuses a model whose constants differ from this
build's ``core.render``, since it would see differently prepared images than it was trained on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import render

MODEL_FORMAT = "noisetail-landmarks-1"
INPUT_NAME = "depth"
OUTPUT_NAMES = ("landmarks_norm", "sigma_norm")
# A point-attention model (``training/models/points.py``) reads the normalized cloud itself and
# also returns each landmark's soft assignment over the points (last column: no point).
POINT_INPUT_NAMES = ("points", "mask")
POINT_OUTPUT_NAMES = ("landmarks_norm", "sigma_norm", "assignment")
ASSET_MODELS = Path(__file__).resolve().parents[2] / "assets" / "models"
DEFAULT_MODEL_NAME = "landmarks_cmu41.onnx"
# ``confidence = exp(-1/2 (sigma_rms / CONFIDENCE_SCALE)^2)``: 0.61 at a 30 mm spread (PCK3's
# threshold). A display/threshold convenience; the fitter should weight by ``sigma`` itself.
CONFIDENCE_SCALE_M = 0.03
DEFAULT_BATCH = 64


class ModelFormatError(ValueError):
    pass


def default_model_path() -> Path:
    """The shipped model: ``assets/models/landmarks_cmu41.onnx``, else the only ``.onnx`` there."""
    preferred = ASSET_MODELS / DEFAULT_MODEL_NAME
    if preferred.exists():
        return preferred
    found = sorted(ASSET_MODELS.glob("*.onnx"))
    if len(found) == 1:
        return found[0]
    raise FileNotFoundError(f"no shipped landmark model in {ASSET_MODELS} (expected {DEFAULT_MODEL_NAME}); "
                            "pass a model path")


@dataclass
class ModelMetadata:
    """The metadata_props of a NoiseTail landmark model (``training/export.py`` writes them)."""

    layout: str
    landmark_labels: list[str]
    num_markers: int
    resolution: int
    splat_radius: float
    normalization: dict
    model: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    version: str = ""
    quantization: str = "none"
    input_kind: str = "depth"  # "depth" (UNet views) or "points" (the normalized cloud)
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_props(cls, props: dict[str, str]) -> "ModelMetadata":
        if props.get("noisetail.format") != MODEL_FORMAT:
            raise ModelFormatError(f"not a NoiseTail landmark model (format {props.get('noisetail.format')!r}, "
                                   f"expected {MODEL_FORMAT!r})")
        render_cfg = json.loads(props["noisetail.render"])
        return cls(layout=props.get("noisetail.layout", ""),
                   landmark_labels=list(json.loads(props["noisetail.landmark_labels"])),
                   num_markers=int(props["noisetail.num_markers"]), resolution=int(props["noisetail.resolution"]),
                   splat_radius=float(render_cfg["splat_radius"]),
                   normalization=json.loads(props["noisetail.normalization"]),
                   model=json.loads(props.get("noisetail.model", "{}")),
                   training=json.loads(props.get("noisetail.training", "{}")),
                   version=props.get("noisetail.version", ""),
                   quantization=props.get("noisetail.quantization", "none"),
                   input_kind=props.get("noisetail.input", "depth"), raw=dict(props))

    @property
    def render_config(self) -> render.RenderConfig:
        return render.RenderConfig(resolution=self.resolution, splat_radius=self.splat_radius)

    def check_normalization(self) -> None:
        """Refuse a model trained with a different input preparation than this build's core.render."""
        current = {"fill": render.FILL, "robust_quantile": render.ROBUST_QUANTILE,
                   "outlier_gate_m": render.OUTLIER_GATE, "min_scale_m": render.MIN_SCALE,
                   "cube_centre": render.CUBE_CENTRE, "median": render.MEDIAN,
                   "view_names": list(render.VIEW_NAMES), "view_axes": [[list(a) for a in v] for v in render.VIEW_AXES],
                   "empty_depth": render.EMPTY_DEPTH, "pixel_centre": render.PIXEL_CENTRE}
        bad = []
        for key, value in current.items():
            stored = self.normalization.get(key)
            same = (stored == value if not isinstance(value, float)
                    else stored is not None and math.isclose(float(stored), value, rel_tol=1e-9, abs_tol=1e-12))
            if not same:
                bad.append(f"{key}: model {stored!r}, core {value!r}")
        if bad:
            raise ModelFormatError("model was trained with another input normalization/rendering: " + "; ".join(bad))


@dataclass
class LandmarkEstimate:
    """Landmarks of B frames: ``positions`` and ``sigma`` (B, L, 3) in metres (world frame of the
    input), ``confidence`` (B, L) in (0, 1]; landmarks [0, num_markers) are markers, then joints."""

    positions: np.ndarray
    sigma: np.ndarray
    confidence: np.ndarray
    labels: list[str]
    num_markers: int
    # Point models only: (B, L, N + 1) soft assignment of each landmark over the input points in
    # the caller's order (the last column: no point); None for a UNet.
    assignment: np.ndarray | None = None

    @property
    def markers(self) -> np.ndarray:
        return self.positions[:, :self.num_markers]

    @property
    def joints(self) -> np.ndarray:
        return self.positions[:, self.num_markers:]

    @property
    def sigma_rms(self) -> np.ndarray:
        """(B, L) metres: sqrt of the mean per-axis variance."""
        return np.sqrt(np.mean(self.sigma ** 2, axis=-1))

    def __len__(self) -> int:
        return len(self.positions)


def confidence_from_sigma(sigma: np.ndarray) -> np.ndarray:
    rms = np.sqrt(np.mean(np.asarray(sigma, dtype=np.float64) ** 2, axis=-1))
    return np.exp(-0.5 * (rms / CONFIDENCE_SCALE_M) ** 2)


def pad_clouds(clouds) -> tuple[np.ndarray, np.ndarray | None]:
    """A list of (N_i, 3) arrays, one (N, 3) frame or a (B, N, 3) batch -> (B, N, 3) float64 with NaN
    padding (the mask is folded into NaNs by ``core.render``)."""
    if isinstance(clouds, np.ndarray) or (not isinstance(clouds, (list, tuple))):
        arr = np.asarray(clouds, dtype=np.float64)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(f"expected (N, 3) or (B, N, 3) points, got {arr.shape}")
        return arr, None
    frames = [np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in clouds]
    width = max([len(f) for f in frames] + [1])
    out = np.full((len(frames), width, 3), np.nan)
    for i, f in enumerate(frames):
        out[i, :len(f)] = f
    return out, None


class LandmarkModel:
    """An ONNX landmark model and its input contract. ``threads``: ONNX Runtime intra-op threads;
    ``spinning``: let idle ORT threads busy-wait between ops. Off by default: on a machine where
    anything else runs (Blender's UI, a capture stream) spinning threads fight it for the cores --
    measured on 2 busy cores, batch 1: 9.1 ms median / 18 ms p99 without, 19 ms / 156 ms with. On
    idle cores spinning saves a little latency. ``batch_size``: frames per ORT call in ``predict``."""

    def __init__(self, path: str | Path | None = None, threads: int = 2, batch_size: int = DEFAULT_BATCH,
                 spinning: bool = False, providers: list[str] | None = None):
        import onnxruntime as ort

        self.path = Path(path) if path is not None else default_model_path()
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        self.session = ort.InferenceSession(str(self.path), options, providers=providers or ["CPUExecutionProvider"])
        self.metadata = ModelMetadata.from_props(self.session.get_modelmeta().custom_metadata_map)
        self.metadata.check_normalization()
        self.threads, self.batch_size = int(threads), int(batch_size)
        inputs = [i.name for i in self.session.get_inputs()]
        expected = list(POINT_INPUT_NAMES) if self.is_point_model else [INPUT_NAME]
        if inputs != expected:
            raise ModelFormatError(f"{self.path.name}: unexpected model inputs {inputs} for a "
                                   f"{self.metadata.input_kind} model (expected {expected})")

    # ------------------------------------------------------------------------------ properties
    @property
    def labels(self) -> list[str]:
        return self.metadata.landmark_labels

    @property
    def num_markers(self) -> int:
        return self.metadata.num_markers

    @property
    def resolution(self) -> int:
        return self.metadata.resolution

    @property
    def render_config(self) -> render.RenderConfig:
        return self.metadata.render_config

    @property
    def is_point_model(self) -> bool:
        return self.metadata.input_kind == "points"

    # ------------------------------------------------------------------------------ inference
    def prepare(self, clouds, mask=None) -> tuple[np.ndarray, render.NormalizationParams]:
        """Clouds -> depth maps (B, 2, R, R) float32 and their normalization (core.render)."""
        points, _ = pad_clouds(clouds)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool).reshape(points.shape[:2])
        depth, params = render.render_input(points, mask, self.render_config)
        return np.ascontiguousarray(depth, dtype=np.float32), params

    def run_depth(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth maps (B, 2, R, R) -> normalized landmarks and sigmas (B, L, 3), in chunks."""
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        if depth.ndim != 4 or depth.shape[1:] != (render.NUM_VIEWS, self.resolution, self.resolution):
            raise ValueError(f"depth must be (B, {render.NUM_VIEWS}, {self.resolution}, {self.resolution}), "
                             f"got {depth.shape}")
        outs, sigmas = [], []
        for start in range(0, len(depth), self.batch_size):
            lm, sg = self.session.run(list(OUTPUT_NAMES), {INPUT_NAME: depth[start:start + self.batch_size]})
            outs.append(lm)
            sigmas.append(sg)
        if not outs:
            empty = np.zeros((0, len(self.labels), 3), np.float32)
            return empty, empty
        return np.concatenate(outs), np.concatenate(sigmas)

    def prepare_points(self, clouds, mask=None) -> tuple[np.ndarray, np.ndarray, render.NormalizationParams]:
        """Clouds -> a point model's inputs: normalized points (B, N, 3), mask (B, N) (core.render)."""
        points, _ = pad_clouds(clouds)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool).reshape(points.shape[:2])
        if points.shape[1] == 0:  # no point at all: one masked slot keeps the graph's shapes valid
            points = np.full((points.shape[0], 1, 3), np.nan)
            mask = None
        return render.normalized_cloud(points, mask)

    def run_points(self, points: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalized points (B, N, 3) and mask (B, N) -> landmarks, sigmas (B, L, 3) and the
        assignment (B, L, N + 1), in chunks."""
        points = np.ascontiguousarray(points, dtype=np.float32)
        mask = np.ascontiguousarray(mask, dtype=np.float32)
        if points.ndim != 3 or points.shape[-1] != 3 or mask.shape != points.shape[:2]:
            raise ValueError(f"points must be (B, N, 3) with a (B, N) mask, got {points.shape} and {mask.shape}")
        parts = []
        for start in range(0, len(points), self.batch_size):
            feed = {POINT_INPUT_NAMES[0]: points[start:start + self.batch_size],
                    POINT_INPUT_NAMES[1]: mask[start:start + self.batch_size]}
            parts.append(self.session.run(list(POINT_OUTPUT_NAMES), feed))
        if not parts:
            empty = np.zeros((0, len(self.labels), 3), np.float32)
            return empty, empty, np.zeros((0, len(self.labels), points.shape[1] + 1), np.float32)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))

    def predict(self, clouds, mask=None) -> LandmarkEstimate:
        """Marker clouds (list of (N_i, 3), or (B, N, 3) with NaN for missing points, world metres,
        Y up) -> ``LandmarkEstimate`` of B frames."""
        assignment = None
        if self.is_point_model:
            points, keep, params = self.prepare_points(clouds, mask)
            lm_norm, sigma_norm, assignment = self.run_points(points, keep)
        else:
            depth, params = self.prepare(clouds, mask)
            lm_norm, sigma_norm = self.run_depth(depth)
        positions = params.invert(lm_norm.astype(np.float64))
        sigma = sigma_norm.astype(np.float64) * np.asarray(params.scale, dtype=np.float64)[..., None, None]
        return LandmarkEstimate(positions, sigma, confidence_from_sigma(sigma), list(self.labels), self.num_markers,
                                assignment=assignment)

    def predict_frame(self, points) -> LandmarkEstimate:
        """One live frame (N, 3) -> an estimate of one frame (batch 1)."""
        return self.predict(np.asarray(points, dtype=np.float64)[None])

    def warmup(self, runs: int = 3) -> None:
        for _ in range(runs):
            if self.is_point_model:
                self.run_points(np.full((1, 48, 3), 0.5, np.float32), np.ones((1, 48), np.float32))
            else:
                zeros = np.zeros((1, render.NUM_VIEWS, self.resolution, self.resolution), np.float32)
                self.session.run(list(OUTPUT_NAMES), {INPUT_NAME: zeros})
