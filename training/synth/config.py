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


@dataclass
class SynthConfig:
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    corruption: CorruptionConfig = field(default_factory=CorruptionConfig)
    layout_randomization: LayoutRandomizationConfig = field(default_factory=LayoutRandomizationConfig)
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
