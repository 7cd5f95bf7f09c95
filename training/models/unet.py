"""The landmark UNet of the paper's supplement ("MoCap Solving Model"), widths/depth/resolution as config.

Paper: 5 levels of 32, 64, 128, 256, 512 features (4 encoder blocks and a bottleneck block at
1/16 of the input resolution), each block two 3x3 convolutions (stride 1, padding 1) each followed
by ReLU and batch norm; anti-aliased max pooling (Zhang 2019: max pool 2x2 with stride 1, then a
3x3 binomial blur with stride 2) going down; bilinear upsampling and concatenation with the
encoder's output of the same level going up, then a block of the same form; a 1x1 prediction
convolution with ReLU giving one heatmap per landmark; Kaiming initialization. At 160 x 160 that is
~22 GFLOP for the two views (1 MAC = 2 FLOP), as the paper's model.

``UNetConfig`` also allows what the real-time CPU models need (``training/bench_models.py``
measures them): any widths and number of levels, a decoder of its own widths with one or two
convolutions per block, and the order of normalization and activation. ``"relu_bn"`` is the
paper's wording (conv -> ReLU -> BN); ``"bn_relu"`` (conv -> BN -> ReLU) lets ONNX Runtime fold every
batch norm into its convolution at export, which is what the shipped CPU models use.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .points import FAMILY as POINT_FAMILY, POINT_PRESETS, PointConfig, point_macs

NORM_ORDERS = ("relu_bn", "bn_relu")
# Binomial blur of the anti-aliased pooling (Zhang 2019, filter size 3).
BLUR_KERNEL = (1.0, 2.0, 1.0)


@dataclass(frozen=True)
class UNetConfig:
    """Architecture and input contract of a landmark UNet.

    ``widths``: features per level, the last one the bottleneck (``len(widths) - 1`` poolings, so
    ``resolution`` must be divisible by ``2 ** (len(widths) - 1)``). ``decoder_widths``: features of
    the decoder blocks from the deepest up (``len(widths) - 1`` of them); None mirrors the encoder."""

    resolution: int = 64
    widths: tuple[int, ...] = (16, 32, 64, 128, 256)
    decoder_widths: tuple[int, ...] | None = None
    decoder_convs: int = 2  # convolutions per decoder block (the paper: 2; a lighter decoder: 1)
    norm_order: str = "relu_bn"
    head_relu: bool = True  # the paper's ReLU on the 1x1 prediction convolution
    # Heatmap logits are multiplied by this before the spatial softmax (1: the paper). Adam moves
    # each weight by ~lr per step, so with scale 1 the head needs ~10^4 steps before its logits
    # can out-weigh the R^2-pixel background of the softmax; a larger scale gets there sooner.
    logit_scale: float = 1.0
    antialias: bool = True  # max pool stride 1 + blur stride 2 (False: plain 2x2 max pool)
    in_channels: int = 1
    needs_depth = True  # (class attribute) the input is the two depth views

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if self.decoder_widths is not None:
            object.__setattr__(self, "decoder_widths", tuple(int(w) for w in self.decoder_widths))
        if len(self.widths) < 2:
            raise ValueError("a UNet needs at least two levels")
        if self.resolution % (2 ** (len(self.widths) - 1)):
            raise ValueError(f"resolution {self.resolution} is not divisible by 2^{len(self.widths) - 1}")
        if len(self.decoder) != len(self.widths) - 1:
            raise ValueError(f"decoder_widths needs {len(self.widths) - 1} entries, got {len(self.decoder)}")
        if self.norm_order not in NORM_ORDERS:
            raise ValueError(f"norm_order must be one of {NORM_ORDERS}")
        if self.decoder_convs not in (1, 2):
            raise ValueError("decoder_convs must be 1 or 2")

    @property
    def decoder(self) -> tuple[int, ...]:
        return self.decoder_widths if self.decoder_widths is not None else tuple(reversed(self.widths[:-1]))

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["widths"] = list(self.widths)
        data["decoder_widths"] = None if self.decoder_widths is None else list(self.decoder_widths)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "UNetConfig":
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        for key in ("widths", "decoder_widths"):
            if data.get(key) is not None:
                data[key] = tuple(data[key])
        return cls(**data)

    def replace(self, **changes) -> "UNetConfig":
        return dataclasses.replace(self, **changes)


# Named architectures. "paper" is the supplement's model; "realtime" is the CPU model we ship
# (chosen with training/bench_models.py: see training/models/README.md for the table).
MODEL_PRESETS: dict[str, UNetConfig] = {
    "paper": UNetConfig(resolution=160, widths=(32, 64, 128, 256, 512)),
    # head_relu=False: with the paper's ReLU head, 5 of 65 heatmap channels died within 750 CPU steps
    # (all-zero logits, uniform softmax, centre of mass stuck at the cube centre: ankles off by 75 cm).
    "realtime": UNetConfig(resolution=64, widths=(16, 32, 64, 128, 256), norm_order="bn_relu", logit_scale=4.0,
                           head_relu=False),
    # Candidates measured against each other by bench_models.py.
    "rt64_16": UNetConfig(resolution=64, widths=(16, 32, 64, 128, 256)),
    "rt64_8": UNetConfig(resolution=64, widths=(8, 16, 32, 64, 128)),
    "rt64_24": UNetConfig(resolution=64, widths=(24, 48, 96, 192, 384)),
    "rt64_16_light": UNetConfig(resolution=64, widths=(16, 32, 64, 128, 256), decoder_widths=(64, 32, 16, 16),
                                decoder_convs=1),
    "rt80_16": UNetConfig(resolution=80, widths=(16, 32, 64, 128, 256)),
    "rt80_16_light": UNetConfig(resolution=80, widths=(16, 32, 64, 128, 256), decoder_widths=(64, 32, 16, 16),
                                decoder_convs=1),
    "rt96_16": UNetConfig(resolution=96, widths=(16, 32, 64, 128, 256)),
    "rt96_12_light": UNetConfig(resolution=96, widths=(12, 24, 48, 96, 192), decoder_widths=(48, 24, 12, 12),
                                decoder_convs=1),
    # Tests.
    "tiny": UNetConfig(resolution=32, widths=(4, 8, 16), norm_order="bn_relu"),
}


def model_config(spec) -> "UNetConfig | PointConfig":
    """A model config (``UNetConfig``, or ``PointConfig`` of the point-attention family) from a
    preset name (``MODEL_PRESETS``, ``POINT_PRESETS``), a dict (optionally with ``"preset"`` plus
    overrides; ``"family": "points"`` for a point model) or a config."""
    if isinstance(spec, (UNetConfig, PointConfig)):
        return spec
    if isinstance(spec, str):
        if spec in POINT_PRESETS:
            return POINT_PRESETS[spec]
        if spec not in MODEL_PRESETS:
            raise ValueError(f"unknown model preset '{spec}' (choose from {', '.join([*MODEL_PRESETS, *POINT_PRESETS])})")
        return MODEL_PRESETS[spec]
    spec = dict(spec)
    base = spec.pop("preset", None)
    if base is None:
        return config_from_dict(spec)
    merged = model_config(base).to_dict()
    merged.update(spec)
    return config_from_dict(merged)


def config_from_dict(data: dict) -> "UNetConfig | PointConfig":
    """A config dict (``to_dict()`` of either family) -> its config; a UNet's dict has no ``family``."""
    if data.get("family") == POINT_FAMILY:
        return PointConfig.from_dict(data)
    return UNetConfig.from_dict(data)


class ConvBlock(nn.Module):
    """``convs`` x (3x3 conv, stride 1, padding 1; ReLU and batch norm in the configured order)."""

    def __init__(self, in_channels: int, out_channels: int, norm_order: str, convs: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(convs):
            # The conv bias is redundant right before a batch norm (bn_relu); kept otherwise.
            layers.append(nn.Conv2d(in_channels if i == 0 else out_channels, out_channels, 3, 1, 1,
                                    bias=norm_order != "bn_relu"))
            if norm_order == "bn_relu":
                layers += [nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True)]
            else:
                layers += [nn.ReLU(inplace=True), nn.BatchNorm2d(out_channels)]
        self.layers = nn.Sequential(*layers)

    def forward(self, x):
        return self.layers(x)


class MaxBlurPool(nn.Module):
    """Anti-aliased max pooling (Zhang 2019): 2x2 max pool with stride 1, then a 3x3 binomial blur
    with stride 2 (reflect padding), as a fixed depthwise convolution. Halves even sizes."""

    def __init__(self, channels: int):
        super().__init__()
        k = torch.tensor(BLUR_KERNEL)
        k = torch.outer(k, k)
        self.register_buffer("kernel", (k / k.sum()).expand(channels, 1, 3, 3).contiguous(), persistent=False)
        self.channels = channels

    def forward(self, x):
        x = F.max_pool2d(x, kernel_size=2, stride=1)
        x = F.pad(x, (1, 1, 1, 1), mode="reflect")
        return F.conv2d(x, self.kernel, stride=2, groups=self.channels)


class UNet(nn.Module):
    """(N, in_channels, R, R) -> (N, out_channels, R, R) heatmap logits (non-negative with ``head_relu``)."""

    def __init__(self, config: UNetConfig, out_channels: int):
        super().__init__()
        self.config = config
        widths, order = config.widths, config.norm_order
        self.encoders = nn.ModuleList()
        self.pools = nn.ModuleList()
        previous = config.in_channels
        for level, width in enumerate(widths):
            self.encoders.append(ConvBlock(previous, width, order))
            if level < len(widths) - 1:
                self.pools.append(MaxBlurPool(width) if config.antialias else nn.MaxPool2d(2))
            previous = width
        self.decoders = nn.ModuleList()
        skips = list(reversed(widths[:-1]))
        for skip, width in zip(skips, config.decoder):
            self.decoders.append(ConvBlock(previous + skip, width, order, config.decoder_convs))
            previous = width
        self.head = nn.Conv2d(previous, out_channels, 1, 1, 0)
        self.head_relu = config.head_relu
        self.logit_scale = float(config.logit_scale)
        self.reset_parameters()

    def reset_parameters(self):
        """Kaiming (He) initialization for every convolution, unit/zero batch norms."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d) and module.weight.requires_grad:
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, x):
        skips = []
        for level, encoder in enumerate(self.encoders):
            x = encoder(x)
            if level < len(self.pools):
                skips.append(x)
                x = self.pools[level](x)
        for decoder, skip in zip(self.decoders, reversed(skips)):
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = decoder(torch.cat([x, skip], dim=1))
        # The 1x1 head runs in float32 even under bf16 autocast: bf16 logits (8-bit mantissa) would
        # cost the softmax's centre of mass its sub-pixel precision, and the head is cheap.
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = self.head(x.float())
        x = F.relu(x) if self.head_relu else x
        return x * self.logit_scale if self.logit_scale != 1.0 else x


def count_macs(config: UNetConfig, num_landmarks: int, views: int = 2) -> dict:
    """Multiply-accumulates of one forward pass over ``views`` images (convolutions, blur, head; the
    elementwise ops, pooling, resizing and softmax are left out: < 2% here). GFLOP = 2 * MACs / 1e9."""
    res, widths = config.resolution, config.widths
    macs = {"encoder": 0, "decoder": 0, "head": 0, "blur": 0}
    previous, size = config.in_channels, res
    for level, width in enumerate(widths):
        macs["encoder"] += size * size * 9 * (previous * width + width * width)
        if level < len(widths) - 1:
            size //= 2
            macs["blur"] += size * size * 9 * width
        previous = width
    for skip, width in zip(reversed(widths[:-1]), config.decoder):
        size *= 2
        convs = [(previous + skip, width)] + [(width, width)] * (config.decoder_convs - 1)
        macs["decoder"] += sum(size * size * 9 * cin * cout for cin, cout in convs)
        previous = width
    macs["head"] = res * res * previous * num_landmarks
    out = {k: v * views for k, v in macs.items()}
    out["total"] = sum(out.values())
    return out


def gflops(config, num_landmarks: int, views: int = 2) -> float:
    if isinstance(config, PointConfig):
        return 2.0 * point_macs(config, num_landmarks) / 1e9
    return 2.0 * count_macs(config, num_landmarks, views)["total"] / 1e9


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@dataclass
class ModelSpec:
    """What a checkpoint needs to rebuild its network: architecture and landmark count/labels."""

    config: UNetConfig
    landmark_labels: list[str] = field(default_factory=list)
    num_markers: int = 0
    layout: str = ""

    @property
    def num_landmarks(self) -> int:
        return len(self.landmark_labels)

    def to_dict(self) -> dict:
        return {"config": self.config.to_dict(), "landmark_labels": list(self.landmark_labels),
                "num_markers": int(self.num_markers), "layout": self.layout}

    @classmethod
    def from_dict(cls, data: dict) -> "ModelSpec":
        return cls(config_from_dict(data["config"]), list(data["landmark_labels"]), int(data["num_markers"]),
                   data.get("layout", ""))
