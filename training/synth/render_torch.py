"""Torch mirror of ``noisetail_addon.core.render`` (batched, CPU or GPU, no gradients needed).

The numpy core is the source of truth used at run time; this file repeats its arithmetic in torch
(float32) so training sees exactly the images inference will render. Constants and view
definitions are imported from the core, never restated. ``tests/test_synth.py`` pins parity:
normalization within 1e-5 normalized units, depth maps equal for the same normalized input.

Shapes: clouds (B, N, 3) with NaN for missing points (and/or a (B, N) bool mask); views V = 2.
"""

from __future__ import annotations

import torch

from noisetail_addon.core.render import (
    CUBE_CENTRE, EMPTY_DEPTH, FILL, MEDIAN, MIN_SCALE, NUM_VIEWS, OUTLIER_GATE, PIXEL_CENTRE, ROBUST_QUANTILE,
    VIEW_AXES,
    RenderConfig, splat_offsets, splat_radius_squared,
)

# Below this exponent a Gaussian profile is set to 0 (exp(-80) ~ 2e-35: nothing for a heatmap).
EXP_FLOOR = -80.0


def visible_mask(points: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    valid = torch.isfinite(points).all(dim=-1)
    return valid if mask is None else valid & mask.bool()


def masked_quantile(values: torch.Tensor, valid: torch.Tensor, q: float) -> torch.Tensor:
    """Mirror of ``core.render.normalize.masked_quantile`` (sort + linear interpolation)."""
    count = valid.sum(dim=-1)
    ordered = torch.sort(torch.where(valid, values, torch.full_like(values, float("inf"))), dim=-1).values
    last = (count - 1).clamp(min=0)
    position = q * last.to(values.dtype)
    below = torch.floor(position)
    frac = position - below
    below = below.long()
    above = torch.minimum(below + 1, last)
    low = torch.gather(ordered, -1, below[..., None])[..., 0]
    high = torch.gather(ordered, -1, above[..., None])[..., 0]
    has_any = count > 0
    zero = torch.zeros_like(low)
    low, high = torch.where(has_any, low, zero), torch.where(has_any, high, zero)
    return low + frac * (high - low)


def normalization_params(points: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) cloud -> centre (B, 3), scale (B,); see ``core.render.normalize``."""
    valid = visible_mask(points, mask)
    coords = points.transpose(-1, -2)  # (B, 3, N)
    median = masked_quantile(coords, valid[..., None, :].expand_as(coords), MEDIAN)
    valid = valid & ((points - median[..., None, :]).abs().amax(dim=-1) <= OUTLIER_GATE)
    axis_valid = valid[..., None, :].expand_as(coords)
    low = masked_quantile(coords, axis_valid, ROBUST_QUANTILE)
    high = masked_quantile(coords, axis_valid, 1.0 - ROBUST_QUANTILE)
    centre = 0.5 * (low + high)
    scale = ((high - low).amax(dim=-1) / FILL).clamp(min=MIN_SCALE)
    return centre, scale


def normalize(points: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """World (B, N, 3) -> normalized cube coordinates."""
    return (points - centre[:, None, :]) / scale[:, None, None] + CUBE_CENTRE


def denormalize(points_norm: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return (points_norm - CUBE_CENTRE) * scale[:, None, None] + centre[:, None, :]


def view_coordinates(points_norm: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) normalized -> (B, V, N, 3) view coordinates (u, v, depth)."""
    pick = lambda a, mirrored: 1.0 - points_norm[..., a] if mirrored else points_norm[..., a]  # noqa: E731
    views = [torch.stack([pick(a, mirrored) for a, mirrored in axes], dim=-1) for axes in VIEW_AXES]
    return torch.stack(views, dim=-3)


def uv_to_pixels(uv: torch.Tensor, resolution: int) -> torch.Tensor:
    return torch.stack([uv[..., 0] * resolution, (1.0 - uv[..., 1]) * resolution], dim=-1)


def fuse_views(uv: torch.Tensor) -> torch.Tensor:
    """(B, V, L, 2) per-view coordinates -> normalized (B, L, 3); mirror of ``core.render.fuse_views``."""
    parts: list[list[torch.Tensor]] = [[], [], []]
    for view, axes in enumerate(VIEW_AXES):
        for image_axis, (axis, mirrored) in enumerate(axes[:2]):
            value = uv[:, view, :, image_axis]
            parts[axis].append(1.0 - value if mirrored else value)
    return torch.stack([torch.stack(p, 0).mean(0) for p in parts], dim=-1)


class DepthRenderer:
    """Splats normalized clouds into (B, V, R, R) depth maps; holds the offsets on the device."""

    def __init__(self, config: RenderConfig = RenderConfig(), device: torch.device | str = "cpu"):
        self.config = config
        self.resolution = config.resolution
        self.radius_sq = splat_radius_squared(config.radius)
        self.offsets = torch.as_tensor(splat_offsets(config.radius), device=device)  # (K, 2) float32

    def __call__(self, points_norm: torch.Tensor) -> torch.Tensor:
        res = self.resolution
        batch = points_norm.shape[0]
        coords = view_coordinates(points_norm.float())  # (B, V, N, 3)
        pix = uv_to_pixels(coords[..., :2], res)
        depth = coords[..., 2]
        present = (depth >= 0) & (depth <= 1) & torch.isfinite(pix).all(dim=-1)  # NaN compares False
        # Points not drawn are parked off the image (never covered) so the splat stays one dense op.
        col = torch.where(present, pix[..., 0], torch.full_like(pix[..., 0], -res))[..., None]
        row = torch.where(present, pix[..., 1], torch.full_like(pix[..., 1], -res))[..., None]
        depth = torch.where(present, depth, torch.zeros_like(depth))
        cols = torch.floor(col) + self.offsets[:, 0]
        rows = torch.floor(row) + self.offsets[:, 1]
        dc = cols + PIXEL_CENTRE - col
        dr = rows + PIXEL_CENTRE - row
        covered = ((dc * dc + dr * dr <= self.radius_sq)
                   & (cols >= 0) & (cols < res) & (rows >= 0) & (rows < res) & present[..., None])
        image_id = torch.arange(batch * NUM_VIEWS, device=points_norm.device).view(batch, NUM_VIEWS, 1, 1)
        flat = (image_id * res + rows.long().clamp(0, res - 1)) * res + cols.long().clamp(0, res - 1)
        values = torch.where(covered, depth[..., None], torch.full_like(dc, EMPTY_DEPTH))
        image = torch.full((batch * NUM_VIEWS * res * res,), EMPTY_DEPTH, device=points_norm.device)
        image.scatter_reduce_(0, flat.reshape(-1), values.reshape(-1), reduce="amax", include_self=True)
        return image.view(batch, NUM_VIEWS, res, res)


def gaussian_profiles(pixels: torch.Tensor, resolution: int, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Column and row profiles (..., R) of normalized Gaussians at continuous pixels (..., 2).

    A Gaussian heatmap is separable: ``heatmaps_from_profiles`` takes the outer product. Each
    profile is normalized over the image, so the product sums to 1 exactly (a landmark partly
    outside the image is renormalized over what is left; one far outside gives an all-zero map,
    see ``SynthBatch.target_in_view``). Keeping the profiles (V*L*2R numbers per sample instead
    of V*L*R^2) makes synthesis cheap and lets the dense maps be built on the training device."""
    centres = torch.arange(resolution, device=pixels.device, dtype=pixels.dtype) + PIXEL_CENTRE
    inv = -0.5 / (sigma * sigma)
    tiny = torch.finfo(pixels.dtype).tiny
    gx = _exp_or_zero(inv * (centres - pixels[..., 0:1]) ** 2)
    gy = _exp_or_zero(inv * (centres - pixels[..., 1:2]) ** 2)
    return gx / gx.sum(dim=-1, keepdim=True).clamp(min=tiny), gy / gy.sum(dim=-1, keepdim=True).clamp(min=tiny)


def _exp_or_zero(exponent: torch.Tensor) -> torch.Tensor:
    """exp, with exact zeros far in the tail (vectorized exp takes a ~10x slower path there)."""
    return torch.where(exponent > EXP_FLOOR, torch.exp(exponent.clamp(min=EXP_FLOOR)), 0.0)


def heatmaps_from_profiles(gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """(..., R) column and row profiles -> (..., R, R) heatmaps (rows top to bottom)."""
    return gy[..., :, None] * gx[..., None, :]


def gaussian_heatmaps(pixels: torch.Tensor, resolution: int, sigma: float) -> torch.Tensor:
    """Normalized Gaussian heatmaps (..., R, R) (each sums to 1) at continuous pixels (..., 2)."""
    return heatmaps_from_profiles(*gaussian_profiles(pixels, resolution, sigma))


def expected_uv(heatmaps: torch.Tensor) -> torch.Tensor:
    """Centre of mass of (..., R, R) heatmaps -> normalized (u, v); mirror of ``core.render.expected_uv``."""
    res = heatmaps.shape[-1]
    centres = torch.arange(res, device=heatmaps.device, dtype=heatmaps.dtype) + PIXEL_CENTRE
    mass = heatmaps.sum(dim=(-2, -1)).clamp(min=torch.finfo(heatmaps.dtype).tiny)
    col = (heatmaps.sum(dim=-2) * centres).sum(dim=-1) / mass
    row = (heatmaps.sum(dim=-1) * centres).sum(dim=-1) / mass
    return torch.stack([col / res, 1.0 - row / res], dim=-1)
