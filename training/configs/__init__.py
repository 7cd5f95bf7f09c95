"""Training configurations: JSON files in this folder (``paper``, ``realtime``, ``cpu_default``,
``gpu_paper``, ``gpu_realtime``, ``smoke``), read into ``TrainConfig``.

    from training.configs import load_config
    cfg = load_config("cpu_default", overrides={"epochs": 2, "source.corpus": "/tmp/nt_corpus"})

A JSON file holds any subset of the ``TrainConfig`` fields (nested dicts for ``source``, ``loss``,
``val``); ``"base": "other"`` first loads another config and applies the file on top. ``model`` is
a preset of ``training.models.MODEL_PRESETS`` or a dict (``{"preset": "realtime", "widths": ...}``).
An "epoch" is ``epoch_samples`` synthetic samples (the data are generated, so an epoch is a unit of
schedule, not a pass over a fixed set); the learning rate is multiplied by ``lr_gamma`` every
``lr_step_epochs`` epochs (paper: 2e-4, x0.95 every 4 epochs, batch 16, 30 epochs).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent


@dataclass
class SourceConfig:
    """Where training samples come from. ``kind`` names a factory registered in
    ``training.train.SAMPLE_SOURCES`` ("synth": ``training.synth.Synthesizer``; "balanced":
    ``training.balance.source``, relevance weights and tail oversampling, set in ``balance``)."""

    kind: str = "synth"
    corpus: str | None = None  # prepared motion corpus (training/data); None: random poses
    split: str = "train"
    fps: float | None = None  # keep about this many frames per second of each clip
    preset: str = "paper"  # corruption preset of training.synth.config
    # Share of training frames replaced by calibration poses (T, A and between: training/synth/calibration.py).
    calibration_share: float = 0.0
    synth: dict = field(default_factory=dict)  # SynthConfig.from_dict overrides (augment, corruption, ...)
    # kind "balanced" (training/balance/source.py BalanceSettings): relevance table, prior, rho weights,
    # anchor exclusion, oversampling share and method
    balance: dict = field(default_factory=dict)


@dataclass
class LossConfig:
    """rho * (js_weight * JS(H_gt, softmax(H_est)) + welsch_weight * Welsch_nu(l_gt, l_est)) summed over
    landmarks (JS averaged over the two views), averaged over the batch; plus bmse_weight * BMC
    (Balanced MSE) when bmse_weight > 0."""

    js_weight: float = 1.0  # lambda (the paper does not give its value)
    welsch_weight: float = 1.0
    welsch_nu: float = 0.05  # normalized units (paper)
    mask_out_of_view: bool = True  # no JS term for a landmark outside the cube (its target map is truncated)
    # Balanced MSE (training/balance/bmse.py), the competing balancing method: + bmse_weight * BMC.
    bmse_weight: float = 0.0  # 0: off (default runs unchanged)
    bmse_init_sigma: float = 0.1  # initial sigma_n, normalized units (learnt)
    bmse_sigma_lr: float = 1e-2  # sigma_n's learning rate (its own optimizer group)
    bmse_landmarks: str = "joints"  # "joints" | "all"
    # Point models (training/losses.py point_landmark_loss): the markers' assignment cross-entropy
    # and a wide Welsch term that keeps far-off landmarks pulled in.
    assign_weight: float = 1.0
    coarse_welsch_weight: float = 0.5
    coarse_welsch_nu: float = 0.25


@dataclass
class ValConfig:
    """Validation: a fixed benchset directory (``python -m training.data benchset``) or, without
    one, a fixed synthetic set drawn once from the source's corpus split ``split`` (seeded)."""

    bench: str | None = None
    frames: int = 512  # at most this many frames (the first ones) of the set
    split: str = "val"
    preset: str = "paper"
    seed: int = 12345
    every_samples: int | None = None  # None: once per epoch
    batch_size: int = 64


@dataclass
class TrainConfig:
    name: str = "unnamed"
    model: object = "realtime"
    layout: str = "cmu41"
    body: str | None = None
    source: SourceConfig = field(default_factory=SourceConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    val: ValConfig = field(default_factory=ValConfig)
    batch_size: int = 16
    lr: float = 2e-4
    lr_gamma: float = 0.95
    lr_step_epochs: int = 4
    epoch_samples: int = 16000
    epochs: int = 30
    max_steps: int | None = None  # stop earlier (resumable): steps in total
    max_time_s: float | None = None  # stop earlier (resumable): wall seconds in total over resumes
    max_cpu_s: float | None = None  # stop earlier (resumable): process CPU seconds (all threads) over resumes
    snapshot_cpu_s: list = field(default_factory=list)  # also keep the model as cpu_<min>min.pt at these CPU seconds
    seed: int = 0
    amp: str = "none"  # "none" | "bf16" (autocast on CPU or GPU)
    channels_last: bool = False
    device: str = "auto"  # "auto": cuda if available, else cpu
    threads: int | None = None  # torch intra-op threads on CPU (None: leave torch's default)
    log_every: int = 25  # steps
    checkpoint_every: int = 250  # steps (and at every validation and at the end)
    plots: bool = True  # write curves.png at the end of a run

    @property
    def total_steps(self) -> int:
        steps = -(-self.epochs * self.epoch_samples // self.batch_size)
        return min(steps, self.max_steps) if self.max_steps is not None else steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        data = dict(data)
        nested = {"source": SourceConfig, "loss": LossConfig, "val": ValConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown training config keys: {sorted(unknown)}")
        for key, kind in nested.items():
            if key in data and isinstance(data[key], dict):
                sub_known = {f.name for f in dataclasses.fields(kind)}
                bad = set(data[key]) - sub_known
                if bad:
                    raise ValueError(f"unknown {key} config keys: {sorted(bad)}")
                data[key] = kind(**data[key])
        return cls(**data)


def _read(name_or_path: str) -> dict:
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.json"
    if not path.exists():
        available = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
        raise FileNotFoundError(f"training config not found: {name_or_path} (shipped: {available})")
    data = json.loads(path.read_text())
    data.pop("comment", None)
    base = data.pop("base", None)
    if base is None:
        return data
    merged = _read(base)
    merged.pop("name", None)
    return _merge(merged, data)


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "model":
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def apply_overrides(data: dict, overrides: dict | None) -> dict:
    """``{"source.corpus": "/x", "epochs": 3}``: dotted keys reach into the nested sections."""
    data = json.loads(json.dumps(data))
    for key, value in (overrides or {}).items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return data


def load_config(name_or_path: str | dict | TrainConfig, overrides: dict | None = None) -> TrainConfig:
    if isinstance(name_or_path, TrainConfig):
        data = name_or_path.to_dict()
    elif isinstance(name_or_path, dict):
        data = dict(name_or_path)
    else:
        data = _read(str(name_or_path))
        data.setdefault("name", Path(str(name_or_path)).stem)
    return TrainConfig.from_dict(apply_overrides(data, overrides))


def parse_override(text: str) -> tuple[str, object]:
    """``key=value`` with a JSON value (bare words are strings)."""
    if "=" not in text:
        raise ValueError(f"override '{text}' is not key=value")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value
