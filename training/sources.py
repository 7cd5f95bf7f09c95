"""Sample sources of the trainer: anything with ``sample(batch_size) -> SynthBatch``,
``state_dict()`` and ``load_state_dict()``, registered by kind in ``SAMPLE_SOURCES`` ("synth"
wraps ``training.synth.Synthesizer``; "balanced" is ``training/balance/source.py``)."""

from __future__ import annotations

from training.configs import TrainConfig
from training.models import model_config
from training.synth import MotionSource, RandomPoseSource, Synthesizer, SynthConfig, preset
from training.synth.config import AugmentConfig


class SynthSource:
    """Samples from ``training.synth.Synthesizer`` (on the training device); its numpy and torch
    generators are the state to checkpoint."""

    def __init__(self, synth: Synthesizer):
        self.synth = synth

    def sample(self, batch_size: int, timings: dict | None = None):
        return self.synth.sample(batch_size, timings)

    def state_dict(self) -> dict:
        return {"numpy": self.synth.rng.bit_generator.state, "torch": self.synth.gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.synth.rng.bit_generator.state = state["numpy"]
        self.synth.gen.set_state(state["torch"].cpu())


def synth_config_for(cfg: TrainConfig, preset_name: str, resolution: int, augment: bool = True,
                     render_views: bool = True) -> SynthConfig:
    base = preset(preset_name, resolution=resolution).to_dict()
    for key, value in cfg.source.synth.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key].update(value)
        else:
            base[key] = value
    base["render"] = {"resolution": resolution, **{k: v for k, v in base.get("render", {}).items() if k != "resolution"}}
    config = SynthConfig.from_dict(base)
    if not augment:
        config.augment = AugmentConfig.none()
    config.render_views = config.render_views and render_views
    return config


def motion_for(cfg: TrainConfig, split: str, body):
    if cfg.source.corpus:
        motion = MotionSource(cfg.source.corpus, split=split, fps=cfg.source.fps)
    else:
        motion = RandomPoseSource(body.num_betas)
    if cfg.source.calibration_share > 0 and split == cfg.source.split:
        from training.synth.calibration import CalibrationPoseMix

        motion = CalibrationPoseMix(motion, cfg.source.calibration_share)
    return motion


def make_synth_source(cfg: TrainConfig, body, layout, device, seed: int) -> SynthSource:
    mcfg = model_config(cfg.model)
    synth = Synthesizer(body, layout, synth_config_for(cfg, cfg.source.preset, mcfg.resolution,
                                                       render_views=mcfg.needs_depth),
                        motion=motion_for(cfg, cfg.source.split, body), device=device, seed=seed)
    return SynthSource(synth)


# kind -> factory(cfg, body, layout, device, seed) -> source. Later issues register theirs here.
SAMPLE_SOURCES = {"synth": make_synth_source}
# kind -> module that registers it on import (they import this module, so not imported up here).
SOURCE_MODULES = {"balanced": "training.balance.source"}


def register_source(kind: str, factory) -> None:
    SAMPLE_SOURCES[kind] = factory


def source_factory(kind: str):
    if kind not in SAMPLE_SOURCES and kind in SOURCE_MODULES:
        import importlib

        importlib.import_module(SOURCE_MODULES[kind])
    if kind not in SAMPLE_SOURCES:
        raise KeyError(f"unknown source.kind '{kind}' (registered: {', '.join(sorted(SAMPLE_SOURCES))})")
    return SAMPLE_SOURCES[kind]

