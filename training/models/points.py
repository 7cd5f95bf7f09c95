"""The point-attention landmark model: the normalised marker cloud itself, each point a token.

    points (B, N, 3) normalised cube coordinates (``core.render.normalized_cloud``), mask (B, N)
      -> encoder: Fourier features of each point -> ``encoder_layers`` self-attention blocks over the
         points (padding masked out)
      -> decoder: one learned query per landmark; ``decoder_layers`` blocks of query self-attention,
         cross-attention to the points and a feed-forward layer
      -> head: per landmark a soft assignment over the N points plus one "no point" slot,
         landmark = sum_n w_n p_n + w_none r_l + o_l      (r_l a regressed position, o_l an offset)

The point-cloud analogue of the UNet's heatmap centre of mass: a marker's assignment is near one-hot
on its point (its argmax is the point's label), a joint's is spread over the markers around it and
its offset carries it inside the body, an occluded marker puts its weight on the "no point" slot
instead of grabbing a ghost. The spread of the assignment (the weighted variance of the points
about the landmark, the no-point slot contributing its own learned spread) is ``sigma``, the
per-landmark uncertainty the noise-aware fit weights by, as the heatmaps' spread is for the UNet.

Attention is written out with matmuls (no ``nn.MultiheadAttention``) so that the traced ONNX graph
is plain MatMul/Softmax with dynamic batch and point count.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

FAMILY = "points"
# Additive attention bias of a padded point: large enough that exp() underflows in float32 and
# bf16, small enough to stay finite in both.
MASKED_LOGIT = -1e4


@dataclass(frozen=True)
class PointConfig:
    """Architecture of a point-attention landmark model. ``width`` features per token, ``heads``
    attention heads, ``fourier``: octaves of the sin/cos position features (frequencies
    pi * 2^k, k < fourier, on the unit cube), ``sigma_floor``: the smallest spread a landmark
    reports (normalised units; about 2 cm on a 2 m cube), ``ffn_mult``: feed-forward width factor."""

    family: str = FAMILY
    width: int = 64
    heads: int = 4
    encoder_layers: int = 3
    decoder_layers: int = 2
    ffn_mult: int = 2
    fourier: int = 4
    sigma_floor: float = 0.01
    dropout: float = 0.0

    def __post_init__(self):
        if self.family != FAMILY:
            raise ValueError(f"PointConfig family must be '{FAMILY}'")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")

    # The synthesizer's depth rendering is not used by this family (see ``needs_depth``); the
    # value only sizes the (unused) target heatmap profiles.
    resolution: int = 8
    needs_depth = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "PointConfig":
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown point model config keys: {sorted(unknown)}")
        return cls(**data)

    def replace(self, **changes) -> "PointConfig":
        return dataclasses.replace(self, **changes)


POINT_PRESETS: dict[str, PointConfig] = {
    # The candidate CPU model: ~0.1 M parameters, a few MFLOP per frame of ~50 points.
    "points64": PointConfig(),
    "points96": PointConfig(width=96, heads=4, encoder_layers=4, decoder_layers=2),
    # Tests.
    "points_tiny": PointConfig(width=16, heads=2, encoder_layers=1, decoder_layers=1, fourier=2),
}


class Attention(nn.Module):
    """Multi-head attention from queries (B, Q, D) to keys/values (B, K, D) with an additive key
    bias (B, K) (0 for a real key, ``MASKED_LOGIT`` for padding)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads, self.head_dim = heads, width // heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, context: torch.Tensor, key_bias: torch.Tensor | None) -> torch.Tensor:
        b, nq, d = x.shape
        nk = context.shape[1]
        q = self.q(x).reshape(b, nq, self.heads, self.head_dim).transpose(1, 2)  # (B, H, Q, dh)
        k, v = self.kv(context).reshape(b, nk, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim))
        if key_bias is not None:
            scores = scores + key_bias[:, None, None, :].to(scores.dtype)
        attn = torch.softmax(scores.float(), dim=-1).to(v.dtype)
        return self.out(torch.matmul(attn, v).transpose(1, 2).reshape(b, nq, d))


class FeedForward(nn.Module):
    def __init__(self, width: int, mult: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, width * mult), nn.GELU(), nn.Linear(width * mult, width))

    def forward(self, x):
        return self.net(x)


class EncoderBlock(nn.Module):
    """Pre-norm self-attention + feed-forward over the point tokens."""

    def __init__(self, cfg: PointConfig):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(cfg.width), nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg.heads)
        self.ffn = FeedForward(cfg.width, cfg.ffn_mult)

    def forward(self, x, key_bias):
        h = self.norm1(x)
        x = x + self.attn(h, h, key_bias)
        return x + self.ffn(self.norm2(x))


class DecoderBlock(nn.Module):
    """Pre-norm: landmark queries attend to each other, then to the points, then feed-forward."""

    def __init__(self, cfg: PointConfig):
        super().__init__()
        self.norm_self, self.norm_cross, self.norm_ffn = (nn.LayerNorm(cfg.width) for _ in range(3))
        self.norm_context = nn.LayerNorm(cfg.width)
        self.self_attn = Attention(cfg.width, cfg.heads)
        self.cross_attn = Attention(cfg.width, cfg.heads)
        self.ffn = FeedForward(cfg.width, cfg.ffn_mult)

    def forward(self, q, points, key_bias):
        h = self.norm_self(q)
        q = q + self.self_attn(h, h, None)
        q = q + self.cross_attn(self.norm_cross(q), self.norm_context(points), key_bias)
        return q + self.ffn(self.norm_ffn(q))


def fourier_features(points: torch.Tensor, octaves: int) -> torch.Tensor:
    """(..., 3) in the unit cube -> (..., 3 + 6 * octaves): the coordinates (centred) and
    sin/cos at frequencies pi * 2^k (k < octaves)."""
    centred = points - 0.5
    if octaves == 0:
        return centred
    freqs = math.pi * (2.0 ** torch.arange(octaves, dtype=points.dtype, device=points.device))
    angles = (centred[..., None] * freqs).flatten(-2)  # (..., 3 * octaves)
    return torch.cat([centred, torch.sin(angles), torch.cos(angles)], dim=-1)


class PointLandmarkNet(nn.Module):
    """points (B, N, 3), mask (B, N) -> dict: ``landmarks`` (B, L, 3), ``sigma`` (B, L, 3) (both
    normalised), ``assign_logits`` (B, L, N + 1) (the last column: no point), ``assignment`` (its
    softmax, float32), ``mask`` (B, N) float: the points it read."""

    needs_depth = False

    def __init__(self, spec):
        super().__init__()
        cfg: PointConfig = spec.config
        self.spec = spec
        width, count = cfg.width, spec.num_landmarks
        self.embed = nn.Sequential(nn.Linear(3 + 6 * cfg.fourier, width), nn.GELU(), nn.Linear(width, width))
        self.encoder = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.encoder_layers))
        self.queries = nn.Parameter(torch.randn(count, width) * 0.5)
        self.decoder = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.decoder_layers))
        self.norm_q, self.norm_p = nn.LayerNorm(width), nn.LayerNorm(width)
        self.assign_q, self.assign_p = nn.Linear(width, width), nn.Linear(width, width)
        # Per landmark from its query: the no-point logit, the fallback position r (3), the offset
        # o (3) and the no-point slot's log-spread (1).
        self.landmark_head = nn.Linear(width, 8)
        with torch.no_grad():  # start: offsets 0, fallback at the cube centre, no-point unlikely
            self.landmark_head.weight.mul_(0.1)
            self.landmark_head.bias.copy_(torch.tensor([-2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, math.log(0.05)]))

    @property
    def config(self) -> PointConfig:
        return self.spec.config

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> dict:
        cfg = self.config
        points = points.float()
        valid = mask.to(points.dtype)  # (B, N)
        points = points * valid[..., None]  # padding never carries a value (NaN-free)
        key_bias = (1.0 - valid) * MASKED_LOGIT
        x = self.embed(fourier_features(points, cfg.fourier))
        for block in self.encoder:
            x = block(x, key_bias)
        q = self.queries[None].expand(points.shape[0], -1, -1).to(x.dtype)
        for block in self.decoder:
            q = block(q, x, key_bias)
        q = self.norm_q(q)
        head = self.landmark_head(q).float()  # (B, L, 8)
        keys = self.assign_p(self.norm_p(x))
        logits = torch.matmul(self.assign_q(q), keys.transpose(-1, -2)).float() * (1.0 / math.sqrt(cfg.width))
        logits = logits + key_bias[:, None, :].float()
        logits = torch.cat([logits, head[..., :1]], dim=-1)  # (B, L, N + 1)
        weights = torch.softmax(logits, dim=-1)
        w_points, w_none = weights[..., :-1], weights[..., -1:]
        fallback, offset = head[..., 1:4], head[..., 4:7]
        none_var = torch.exp(2.0 * head[..., 7:8])
        mean = torch.matmul(w_points, points) + w_none * fallback  # (B, L, 3)
        # Spread about the mean: sum_n w_n (p_n - m)^2 + w_none (r - m)^2 + w_none s^2, per axis.
        second = torch.matmul(w_points, points * points) + w_none * (fallback * fallback + none_var)
        var = (second - mean * mean).clamp(min=0.0) + cfg.sigma_floor ** 2
        return {"landmarks": mean + offset, "sigma": var.sqrt(), "assign_logits": logits, "assignment": weights,
                "mask": valid}


class PointExportWrapper(nn.Module):
    """The ONNX graph: (points (B, N, 3), mask (B, N)) -> (landmarks_norm, sigma_norm, assignment)."""

    def __init__(self, net: PointLandmarkNet):
        super().__init__()
        self.net = net

    def forward(self, points, mask):
        out = self.net(points, mask)
        return out["landmarks"], out["sigma"], out["assignment"]


def point_macs(cfg: PointConfig, num_landmarks: int, num_points: int = 48) -> float:
    """Multiply-accumulates of one frame of ``num_points`` points (the linear layers and attention
    matmuls; norms and activations ignored)."""
    d, n, q, f = cfg.width, num_points, num_landmarks, cfg.ffn_mult
    embed = n * ((3 + 6 * cfg.fourier) * d + d * d)
    attn_self = lambda t: t * 4 * d * d + 2 * t * t * d  # noqa: E731  projections + scores + mix
    ffn = lambda t: 2 * t * d * d * f  # noqa: E731
    enc = cfg.encoder_layers * (attn_self(n) + ffn(n))
    cross = q * 2 * d * d + n * 2 * d * d + 2 * q * n * d
    dec = cfg.decoder_layers * (attn_self(q) + cross + ffn(q))
    head = q * d * d + n * d * d + q * n * d + q * d * 8 + 2 * q * n * 3
    return float(embed + enc + dec + head)


def points_from_batch(batch) -> tuple[torch.Tensor, torch.Tensor]:
    """A ``SynthBatch`` -> the model's (points (B, N, 3), mask (B, N)): the torch mirror of
    ``core.render.normalized_cloud`` on the batch's own normalization (parity: tests/test_points_model)."""
    from noisetail_addon.core.render import CUBE_CENTRE, POINT_INPUT_MARGIN

    cloud, valid = batch.cloud, batch.mask
    norm = (torch.nan_to_num(cloud) - batch.centre[:, None, :]) / batch.scale[:, None, None] + CUBE_CENTRE
    inside = ((norm >= -POINT_INPUT_MARGIN) & (norm <= 1.0 + POINT_INPUT_MARGIN)).all(dim=-1)
    keep = valid & inside
    return torch.where(keep[..., None], norm, torch.zeros_like(norm)).float(), keep.float()


def marker_assignment_targets(batch, num_points: int) -> torch.Tensor:
    """(B, M) long: for each of the model's markers the index of its point in the cloud, or
    ``num_points`` (the no-point slot) where it is occluded or absent. Markers are matched to the
    cloud's ``input_labels`` by name (the input layout may differ from the model's)."""
    index = {label: i for i, label in enumerate(batch.input_labels)}
    markers = batch.landmark_labels[:batch.num_markers]
    ids = torch.tensor([index.get(label, -100) for label in markers], device=batch.cloud_labels.device)
    labels = batch.cloud_labels[:, :num_points]  # (B, N)
    hit = labels[:, None, :] == ids[None, :, None]  # (B, M, N)
    has = hit.any(dim=-1)
    first = hit.float().argmax(dim=-1)
    return torch.where(has, first, torch.full_like(first, num_points))
