"""Training-data synthesis (torch, batched, CPU or GPU): body parameters -> augmented, skinned,
corrupted marker clouds, their two depth-map views and heatmap targets. See ``README.md``.

    from training.synth import Synthesizer, preset
    synth = Synthesizer(load_body(), load_layout("cmu41"), preset("paper"), motion=MotionSource(dir))
    batch = synth.sample(64)   # SynthBatch
"""

from .config import (  # noqa: F401
    PRESET_NAMES, AugmentConfig, CorruptionConfig, LayoutRandomizationConfig, PlacementConfig, SynthConfig, preset,
)
from .motion import MotionFrames, MotionSource, RandomPoseSource  # noqa: F401
from .synth import GHOST_LABEL, PAD_LABEL, SynthBatch, Synthesizer  # noqa: F401
