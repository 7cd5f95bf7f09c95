"""Corruption of the input markers (paper supplement, "Corruption"), batched in torch.

In order, each firing per sample with its own probability:

1. occlusion: k ~ U{m, n'} of the markers are removed (chosen uniformly; k is capped so at least
   ``min_visible`` stay);
2. ghosts: g ~ U{lo, hi} points drawn from N(mu, Sigma), mu the per-axis median and Sigma the sample
   covariance of the frame's (still visible) markers, appended (following SOMA);
3. shift: U{1, N} visible markers each offset by o ~ U(-M, M) per axis;
4. jitter (not in the paper; 0 there): N(0, sigma^2) per axis on every visible real marker.

Ghosts are not shifted or jittered: they are random already.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from noisetail_addon.core.render import MEDIAN

from .augment import bernoulli, random_subset, uniform_int
from .config import CorruptionConfig
from .render_torch import masked_quantile

# Added to the ghost covariance (m^2) so its Cholesky factor exists for degenerate clouds.
COVARIANCE_FLOOR = 1e-8


@dataclass
class Corrupted:
    markers: torch.Tensor  # (B, M, 3) shifted / jittered real markers (occluded ones keep values)
    visible: torch.Tensor  # (B, M) bool: present and not occluded
    ghosts: torch.Tensor  # (B, G, 3)
    ghost_valid: torch.Tensor  # (B, G) bool
    occluded: torch.Tensor  # (B,) markers removed
    ghost_count: torch.Tensor  # (B,)
    shifted: torch.Tensor  # (B,) markers shifted


def occlude(present: torch.Tensor, config: CorruptionConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """-> visible (B, M), occluded count (B,)."""
    batch, device = present.shape[0], present.device
    fires = bernoulli(config.occlusion_prob, batch, gen, device)
    count = uniform_int(*config.occlusion_count, batch, gen, device)
    room = (present.sum(dim=1) - config.min_visible).clamp(min=0)
    count = torch.where(fires, torch.minimum(count, room), torch.zeros_like(count))
    removed = random_subset(present, count, gen)
    return present & ~removed, removed.sum(dim=1)


def marker_statistics(markers: torch.Tensor, visible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis median (B, 3) and sample covariance (B, 3, 3) of the visible markers."""
    axis_visible = visible[:, None, :].expand(-1, 3, -1)
    median = masked_quantile(markers.transpose(1, 2), axis_visible, MEDIAN)
    weight = visible.to(markers.dtype)[..., None]
    count = weight.sum(dim=1)  # (B, 1)
    mean = (markers.nan_to_num() * weight).sum(dim=1) / count.clamp(min=1)
    centred = (markers.nan_to_num() - mean[:, None]) * weight
    cov = centred.transpose(1, 2) @ centred / (count[..., None] - 1).clamp(min=1)
    return median, cov


def make_ghosts(markers, visible, config: CorruptionConfig, gen: torch.Generator):
    """-> ghosts (B, G, 3), valid (B, G), count (B,) with G = ``config.max_ghosts``."""
    batch, device, dtype = markers.shape[0], markers.device, markers.dtype
    capacity = config.max_ghosts
    if capacity == 0:
        return markers.new_zeros((batch, 0, 3)), torch.zeros((batch, 0), dtype=torch.bool, device=device), \
            torch.zeros(batch, dtype=torch.long, device=device)
    fires = bernoulli(config.ghost_prob, batch, gen, device)
    none = torch.zeros(batch, dtype=torch.long, device=device)
    count = torch.where(fires, uniform_int(*config.ghost_count, batch, gen, device), none)
    median, cov = marker_statistics(markers, visible)
    chol, _ = torch.linalg.cholesky_ex(cov + COVARIANCE_FLOOR * torch.eye(3, device=device, dtype=dtype))
    normal = torch.randn((batch, capacity, 3), generator=gen, device=device, dtype=dtype)
    ghosts = median[:, None] + normal @ chol.transpose(1, 2)
    valid = torch.arange(capacity, device=device)[None] < count[:, None]
    return ghosts, valid, count


def shift(markers, visible, config: CorruptionConfig, gen: torch.Generator):
    """-> markers with U{1, N} visible ones offset by U(-M, M)^3, shifted count (B,)."""
    batch, device = markers.shape[0], markers.device
    fires = bernoulli(config.shift_prob, batch, gen, device) & (config.shift_count > 0)
    count = torch.where(fires, uniform_int(1, max(config.shift_count, 1), batch, gen, device),
                        torch.zeros(batch, dtype=torch.long, device=device))
    chosen = random_subset(visible, count, gen)
    unit = torch.rand(markers.shape, generator=gen, device=device, dtype=markers.dtype)
    offset = (2.0 * unit - 1.0) * config.shift_max
    return torch.where(chosen[..., None], markers + offset, markers), chosen.sum(dim=1)


def corrupt(markers: torch.Tensor, present: torch.Tensor, config: CorruptionConfig, gen: torch.Generator) -> Corrupted:
    """Corrupt (B, M, 3) markers of which ``present`` (B, M) exist in this sample's layout."""
    visible, occluded = occlude(present, config, gen)
    ghosts, ghost_valid, ghost_count = make_ghosts(markers, visible, config, gen)
    markers, shifted = shift(markers, visible, config, gen)
    if config.jitter_sigma > 0:
        noise = torch.randn(markers.shape, generator=gen, device=markers.device, dtype=markers.dtype)
        markers = torch.where(visible[..., None], markers + config.jitter_sigma * noise, markers)
    return Corrupted(markers, visible, ghosts, ghost_valid, occluded, ghost_count, shifted)
