"""Two views -> one UNet pass (views flattened into the batch) -> heatmaps -> 3D landmarks.

Per view and landmark the heatmap logits go through a spatial softmax; its centre of mass gives
the landmark's un-quantized view coordinates (u, v) and its spread (standard deviation of the
marginals) a sigma estimate. The views are fused as ``core.render.fuse_views`` defines them
(x from xy, z from yz through the yz convention ``(1 - z, y, x)``, y the mean of both views: the
torch mirror ``training.synth.render_torch.fuse_views`` does the arithmetic, so the convention
lives in one place). The variance of an axis seen by two views is the mean of the two variances.

Everything here is in normalized cube units; the inverse normalization back to metres
(``core.render.NormalizationParams.invert``) stays outside the network (numpy at run time).
"""

from __future__ import annotations

import torch
from torch import nn

from noisetail_addon.core.render import NUM_VIEWS, PIXEL_CENTRE, VIEW_AXES
from training.synth.render_torch import fuse_views

from .points import PointConfig, PointLandmarkNet
from .unet import ModelSpec, UNet, UNetConfig


def spatial_softmax(logits: torch.Tensor) -> torch.Tensor:
    """(..., R, R) logits -> probabilities over the R*R pixels, in float32."""
    shape = logits.shape
    return torch.softmax(logits.float().flatten(-2), dim=-1).view(shape)


def spatial_log_softmax(logits: torch.Tensor) -> torch.Tensor:
    """(..., R, R) logits -> log-probabilities over the R*R pixels, in float32."""
    shape = logits.shape
    return torch.log_softmax(logits.float().flatten(-2), dim=-1).view(shape)


def centre_of_mass(probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., R, R) probability maps (rows top to bottom) -> (u, v) (..., 2) in normalized view
    units (as ``core.render.expected_uv``) and their standard deviations (..., 2), same units."""
    res = probs.shape[-1]
    centres = torch.arange(res, device=probs.device, dtype=probs.dtype) + PIXEL_CENTRE
    col_p = probs.sum(dim=-2)  # (..., R): marginal over rows -> distribution of the column
    row_p = probs.sum(dim=-1)
    col = (col_p * centres).sum(dim=-1)
    row = (row_p * centres).sum(dim=-1)
    col_var = (col_p * (centres - col[..., None]) ** 2).sum(dim=-1)
    row_var = (row_p * (centres - row[..., None]) ** 2).sum(dim=-1)
    uv = torch.stack([col / res, 1.0 - row / res], dim=-1)
    sigma = torch.stack([col_var, row_var], dim=-1).clamp(min=1e-12).sqrt() / res  # finite gradient at 0
    return uv, sigma


def fuse_sigma(sigma_uv: torch.Tensor) -> torch.Tensor:
    """(B, V, L, 2) per-view spreads -> (B, L, 3) per cube axis (variances of the views showing an
    axis averaged, mirroring does not change a spread)."""
    parts: list[list[torch.Tensor]] = [[], [], []]
    for view, axes in enumerate(VIEW_AXES):
        for image_axis, (axis, _mirrored) in enumerate(axes[:2]):
            parts[axis].append(sigma_uv[:, view, :, image_axis] ** 2)
    return torch.stack([torch.stack(p, 0).mean(0) for p in parts], dim=-1).sqrt()


class LandmarkNet(nn.Module):
    """depth (B, V=2, R, R) -> dict with ``logits`` (B, V, L, R, R); ``log_probs`` and ``probs`` (the
    spatial softmax, float32; training only: the exported graph takes the plain softmax), ``uv``
    (B, V, L, 2), ``landmarks`` (B, L, 3) and ``sigma`` (B, L, 3), all normalized."""

    needs_depth = True  # the trainer feeds it ``SynthBatch.depth`` (point models: the cloud)

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.unet = UNet(spec.config, spec.num_landmarks)

    @property
    def config(self) -> UNetConfig:
        return self.spec.config

    def forward(self, depth: torch.Tensor) -> dict:
        batch, views, res = depth.shape[0], depth.shape[1], depth.shape[-1]
        logits = self.unet(depth.reshape(batch * views, 1, res, res))  # both passes as one batch
        logits = logits.view(batch, views, -1, res, res)
        if self.training:  # the loss needs log-probabilities too: one log-softmax, one exp
            log_probs = spatial_log_softmax(logits)
            probs = log_probs.exp()
        else:
            log_probs, probs = None, spatial_softmax(logits)
        uv, sigma_uv = centre_of_mass(probs)
        return {"logits": logits, "log_probs": log_probs, "probs": probs, "uv": uv, "landmarks": fuse_views(uv),
                "sigma": fuse_sigma(sigma_uv)}


class ExportWrapper(nn.Module):
    """The graph that goes into ONNX: depth (B, 2, R, R) -> (landmarks_norm (B, L, 3), sigma_norm (B, L, 3))."""

    def __init__(self, net: LandmarkNet):
        super().__init__()
        self.net = net

    def forward(self, depth):
        out = self.net(depth)
        return out["landmarks"], out["sigma"]


def build_model(spec: ModelSpec) -> "LandmarkNet | PointLandmarkNet":
    """The network of a spec's family: the UNet (``UNetConfig``) or point attention (``PointConfig``)."""
    if spec.num_landmarks == 0:
        raise ValueError("a model needs landmark labels")
    if isinstance(spec.config, PointConfig):
        return PointLandmarkNet(spec)
    return LandmarkNet(spec)


assert NUM_VIEWS == 2, "the fusion assumes the paper's two views"
