"""Configuration of training-data synthesis: augmentation, corruption, layout randomization, images.

The paper (supplement, "Pre-processing") gives the *probabilities* (shape and handedness
augmentation 0.5 each, occlusion and ghosts 0.7, shift 0.8), the shape-shift law
(u ~ U(-1, 1), then 0-2 coefficients redrawn from N(0, 1)) and the forms of the corruptions,
but not their magnitudes; those marked "ours" below are our choices. See ``README.md`` for the
presets ``clean``, ``paper`` and ``heavy``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from noisetail_addon.core.render import RenderConfig

# A frame keeps at least this many real markers however hard it is occluded: the input
# normalization and the ghost statistics need a body-shaped cloud (ours).
MIN_VISIBLE_MARKERS = 8
# Default heatmap sigma as a fraction of the image edge (1 px at 64, 2.5 px at 160), at least
# one pixel (a narrower Gaussian is all in one pixel and says nothing sub-pixel), ours.
HEATMAP_SIGMA_FRACTION = 1.0 / 64.0
MIN_DEFAULT_HEATMAP_SIGMA = 1.0


@dataclass
class AugmentConfig:
    """Augmentations of the body parameters (applied before skinning)."""

    shape_prob: float = 0.5  # paper
    shape_shift: float = 1.0  # beta' = beta + u, u ~ U(-shape_shift, shape_shift): paper U(-1, 1)
    shape_redraw: tuple[int, int] = (0, 2)  # this many coefficients redrawn from N(0, 1): paper [0, 2]
    flip_prob: float = 0.5  # handedness flip: paper
    yaw: bool = True  # uniform random facing about +y, so the model sees all facings (ours)

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(shape_prob=0.0, flip_prob=0.0, yaw=False)


@dataclass
class CorruptionConfig:
    """Corruption of the input markers, in the paper's order: occlusion, ghosts, shift (+ jitter).

    Counts are inclusive integer ranges drawn uniformly per sample when the corruption fires."""

    occlusion_prob: float = 0.7  # paper
    occlusion_count: tuple[int, int] = (1, 8)  # k ~ U{m, n'} markers removed: ours (paper: symbols only)
    ghost_prob: float = 0.7  # paper
    ghost_count: tuple[int, int] = (1, 4)  # ghosts ~ N(median, covariance of the frame's markers): ours
    shift_prob: float = 0.8  # paper
    shift_count: int = 8  # N: U{1, N} markers shifted: ours
    shift_max: float = 0.02  # M metres: offset o ~ U(-M, M) per axis: ours
    jitter_sigma: float = 0.0  # metres, Gaussian noise on every real marker; 0 in the paper
    min_visible: int = MIN_VISIBLE_MARKERS

    @property
    def max_ghosts(self) -> int:
        return self.ghost_count[1] if self.ghost_prob > 0 else 0

    @classmethod
    def none(cls) -> "CorruptionConfig":
        return cls(occlusion_prob=0.0, ghost_prob=0.0, shift_prob=0.0, jitter_sigma=0.0)


@dataclass
class LayoutRandomizationConfig:
    """Input markers drawn from a random subset of a larger layout with placement jitter; the
    targets stay the canonical layout. Off by default (the paper trains on one fixed layout)."""

    enabled: bool = False
    layout: str = "superset"
    count: tuple[int, int] = (30, 60)  # markers drawn per sample (clamped to the layout's size)
    radius: float = 0.02  # metres: each marker moves to a random rest-pose vertex this close
    # Share of the samples whose input markers are the canonical layout itself (all of its markers,
    # its own placement), so a model for that layout learns other placements without unlearning it.
    # Needs every canonical label in ``layout``; 0 keeps the stream of earlier runs bit for bit.
    canonical_share: float = 0.0


# The asymmetry markers of the CMU set and the segment each sits on (marker, from joint, to joint):
# the position along the segment is 0 at the first joint and 1 at the second. Labs place these at
# other heights than the layout's, either side higher (issue 23's table: 0.26-0.72 measured).
CMU_ALONG_SEGMENT = (("LTHI", "left_hip", "left_knee"), ("RTHI", "right_hip", "right_knee"),
                     ("LSHN", "left_knee", "left_ankle"), ("RSHN", "right_knee", "right_ankle"),
                     ("LFRM", "left_elbow", "left_wrist"), ("RFRM", "right_elbow", "right_wrist"))


@dataclass
class PlacementConfig:
    """Per-sample marker placement as wide as real subjects (``training/synth/placement.py``):
    with probability ``prob`` a sample's markers (inputs and targets alike: they are where this
    subject wears them) are placed anew, each marker independently (no left/right mirroring).
    Off by default (prob 0 draws nothing, so earlier streams stay bit for bit)."""

    prob: float = 0.0
    # Every marker slides in the skin's tangent plane by N(0, sigma^2) per axis (metres), clamped
    # to ``skin_offset_max``: real placement differs by a few centimetres between sessions (ours).
    skin_offset_sigma: float = 0.015
    skin_offset_max: float = 0.04
    # Markers placed anew along their segment, at a position drawn U(along_range) per marker.
    along_segment: tuple = CMU_ALONG_SEGMENT
    along_range: tuple[float, float] = (0.25, 0.75)
    # Each along-segment marker is missing from the input with this probability (its target stays).
    missing_prob: float = 0.0

    def __post_init__(self):
        self.along_segment = tuple(tuple(entry) for entry in self.along_segment)  # JSON gives lists
        self.along_range = tuple(self.along_range)
        for entry in self.along_segment:
            if len(entry) != 3:
                raise ValueError(f"placement.along_segment: {list(entry)} is not [marker, from_joint, to_joint]")
        low, high = self.along_range
        if not 0.0 <= low <= high <= 1.0:
            raise ValueError(f"placement.along_range: {list(self.along_range)} is not 0 <= low <= high <= 1")
        for name in ("prob", "missing_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"placement.{name}: {getattr(self, name)} is not a probability")

    @property
    def enabled(self) -> bool:
        return self.prob > 0


@dataclass
class SynthConfig:
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    corruption: CorruptionConfig = field(default_factory=CorruptionConfig)
    layout_randomization: LayoutRandomizationConfig = field(default_factory=LayoutRandomizationConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    heatmap_sigma: float | None = None  # pixels; None: HEATMAP_SIGMA_FRACTION * resolution, >= 1 px
    # False: no depth views and no target heatmaps (a point model reads the cloud; the batch's
    # ``depth`` and heatmap profiles are then zero-sized placeholders).
    render_views: bool = True

    @property
    def sigma(self) -> float:
        if self.heatmap_sigma is not None:
            return float(self.heatmap_sigma)
        return max(self.render.resolution * HEATMAP_SIGMA_FRACTION, MIN_DEFAULT_HEATMAP_SIGMA)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "SynthConfig":
        def build(kind, values):
            values = dict(values)
            for f in dataclasses.fields(kind):  # JSON turns tuples into lists
                if f.name in values and isinstance(values[f.name], list):
                    values[f.name] = tuple(values[f.name])
            return kind(**values)
        return cls(augment=build(AugmentConfig, data.get("augment", {})),
                   corruption=build(CorruptionConfig, data.get("corruption", {})),
                   layout_randomization=build(LayoutRandomizationConfig, data.get("layout_randomization", {})),
                   placement=build(PlacementConfig, data.get("placement", {})),
                   render=build(RenderConfig, data.get("render", {})),
                   heatmap_sigma=data.get("heatmap_sigma"), render_views=bool(data.get("render_views", True)))


def _clean() -> CorruptionConfig:
    return CorruptionConfig.none()


def _paper() -> CorruptionConfig:
    return CorruptionConfig()


def _heavy() -> CorruptionConfig:
    """Consumer depth sensors (the paper's 3-Kinect system): markers are lost and doubled far more
    often, cluster centres are off by centimetres and every marker jitters by millimetres."""
    return CorruptionConfig(occlusion_prob=0.9, occlusion_count=(3, 20), ghost_prob=0.9, ghost_count=(2, 12),
                            shift_prob=0.9, shift_count=20, shift_max=0.04, jitter_sigma=0.005)


CORRUPTION_PRESETS = {"clean": _clean, "paper": _paper, "heavy": _heavy}
PRESET_NAMES = tuple(CORRUPTION_PRESETS)


def preset(name: str, resolution: int | None = None, **overrides) -> SynthConfig:
    """A full config with the named corruption; augmentation stays the paper's in every preset
    (it is not noise). ``resolution`` sets the image size; other keywords replace SynthConfig fields."""
    if name not in CORRUPTION_PRESETS:
        raise ValueError(f"unknown preset '{name}' (choose from {', '.join(PRESET_NAMES)})")
    config = SynthConfig(corruption=CORRUPTION_PRESETS[name]())
    if resolution is not None:
        config.render = RenderConfig(resolution=resolution)
    return dataclasses.replace(config, **overrides)
