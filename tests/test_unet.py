"""The landmark UNet and its heatmap -> 3D head (training/models)."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

from noisetail_addon.core import render
from training.models import (
    MODEL_PRESETS, ModelSpec, UNet, UNetConfig, build_model, centre_of_mass, count_macs, fuse_sigma, gflops,
    model_config,
)
from training.models.unet import MaxBlurPool
from training.synth.render_torch import gaussian_profiles, heatmaps_from_profiles

LABELS = [f"l{i}" for i in range(7)]


def spec(name="tiny", **changes):
    return ModelSpec(model_config(name).replace(**changes), LABELS, 4, "test")


def test_paper_and_realtime_costs_match_the_reference_figures():
    # Paper: ~22 GFLOP for both views at 160^2; the prototype's 64^2 16-256: ~0.9 GFLOP.
    assert gflops(MODEL_PRESETS["paper"], 65) == pytest.approx(22.0, rel=0.01)
    assert gflops(MODEL_PRESETS["rt64_16"], 65) == pytest.approx(0.89, rel=0.01)
    paper = MODEL_PRESETS["paper"]
    assert paper.resolution == 160 and paper.widths == (32, 64, 128, 256, 512)
    macs = count_macs(MODEL_PRESETS["rt64_8"], 65)
    assert macs["total"] == sum(v for k, v in macs.items() if k != "total")


def test_paper_architecture_structure():
    net = UNet(MODEL_PRESETS["paper"], 65)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    three = [c for c in convs if c.kernel_size == (3, 3) and c.groups == 1]
    assert len(three) == 2 * 5 + 2 * 4  # 4 encoder blocks + bottleneck, 4 decoder blocks, two convs each
    assert all(c.stride == (1, 1) and c.padding == (1, 1) for c in three)
    assert [c.out_channels for c in three[:10:2]] == [32, 64, 128, 256, 512]
    assert net.head.kernel_size == (1, 1) and net.head.out_channels == 65 and net.head_relu
    pools = [m for m in net.modules() if isinstance(m, MaxBlurPool)]
    assert len(pools) == 4
    # paper order: conv -> ReLU -> BN
    block = net.encoders[0].layers
    assert isinstance(block[0], torch.nn.Conv2d) and isinstance(block[1], torch.nn.ReLU)
    assert isinstance(block[2], torch.nn.BatchNorm2d)


@pytest.mark.parametrize("name", ["tiny", "rt64_16_light"])
def test_shapes_and_non_negative_logits(name):
    cfg = model_config(name)
    net = UNet(cfg, 5).eval()
    x = torch.rand(3, 1, cfg.resolution, cfg.resolution)
    y = net(x)
    assert y.shape == (3, 5, cfg.resolution, cfg.resolution)
    assert (y >= 0).all()


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError):
        UNetConfig(resolution=60, widths=(8, 16, 32, 64, 128))  # 60 not divisible by 16
    with pytest.raises(ValueError):
        UNetConfig(widths=(8, 16, 32), decoder_widths=(8,))
    cfg = model_config({"preset": "realtime", "widths": [8, 16, 32, 64, 128]})
    assert cfg.widths == (8, 16, 32, 64, 128) and cfg.resolution == 64
    assert UNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError):
        model_config({"preset": "tiny", "bogus": 1})


def test_blur_pool_halves_and_is_anti_aliased():
    pool = MaxBlurPool(2)
    x = torch.ones(1, 2, 16, 16)
    assert torch.allclose(pool(x), torch.ones(1, 2, 8, 8))  # constants pass unchanged
    # A one-pixel shift of a checkerboard changes plain max pooling completely, the blurred one little.
    board = (torch.arange(16)[:, None] + torch.arange(16)[None]) % 2
    board = board.float()[None, None].expand(1, 2, 16, 16)
    shifted = torch.roll(board, 1, dims=-1)
    plain = torch.nn.functional.max_pool2d
    blurred_change = (pool(board) - pool(shifted)).abs().mean()
    assert blurred_change < 0.2 * (plain(board, 2) - plain(shifted, 2)).abs().mean() + 1e-6


def test_kaiming_init():
    net = UNet(MODEL_PRESETS["rt64_16"], 65)
    conv = net.encoders[3].layers[0]  # 64 -> 128, 3x3
    expected = math.sqrt(2.0 / (conv.out_channels * 9))  # fan_out
    assert conv.weight.std().item() == pytest.approx(expected, rel=0.05)
    assert torch.all(conv.bias == 0)


def test_centre_of_mass_and_spread():
    res = 32
    pixels = torch.tensor([[10.3, 20.7], [5.5, 5.5]])  # (col, row)
    gx, gy = gaussian_profiles(pixels, res, 1.5)
    maps = heatmaps_from_profiles(gx, gy)
    uv, sigma = centre_of_mass(maps)
    expected = torch.stack([pixels[:, 0] / res, 1 - pixels[:, 1] / res], -1)
    assert torch.allclose(uv, expected, atol=1e-4)
    assert torch.allclose(sigma, torch.full_like(sigma, 1.5 / res), rtol=1e-3)
    # matches the numpy core's expected_uv
    assert np.allclose(render.expected_uv(maps.numpy()), uv.numpy(), atol=1e-6)


def test_fusion_inverts_the_views_with_the_yz_convention():
    """Heatmaps peaked where core.render says each landmark appears in each view -> the model's
    fusion gives the 3D points back (x from xy, z from yz's mirrored u, y averaged)."""
    rng = np.random.default_rng(0)
    points = rng.uniform(0.15, 0.85, (2, 6, 3))
    res = 48
    uv = render.landmark_uv(points)  # (B, V, L, 2)
    pix = torch.as_tensor(render.uv_to_pixels(uv, res), dtype=torch.float32)
    gx, gy = gaussian_profiles(pix, res, 1.0)
    logits = torch.log(heatmaps_from_profiles(gx, gy).clamp(min=1e-30))  # softmax(log p) = p
    net = build_model(ModelSpec(UNetConfig(resolution=res, widths=(2, 4)), LABELS[:6], 3, "t"))
    probs = torch.softmax(logits.flatten(-2), -1).view(logits.shape)
    got_uv, sig = centre_of_mass(probs)
    from training.synth.render_torch import fuse_views

    fused = fuse_views(got_uv)
    assert np.allclose(fused.numpy(), points, atol=1e-4)
    assert np.allclose(render.fuse_views(got_uv[:, 0].numpy(), got_uv[:, 1].numpy()), points, atol=1e-4)
    assert fuse_sigma(sig).shape == (2, 6, 3)
    assert net is not None


def test_landmark_net_outputs():
    net = build_model(spec()).train()
    depth = torch.rand(2, 2, 32, 32) * (torch.rand(2, 2, 32, 32) < 0.05)
    out = net(depth)
    assert out["logits"].shape == (2, 2, len(LABELS), 32, 32)
    assert out["landmarks"].shape == (2, len(LABELS), 3) and out["sigma"].shape == (2, len(LABELS), 3)
    assert torch.allclose(out["probs"].flatten(-2).sum(-1), torch.ones(2, 2, len(LABELS)), atol=1e-5)
    assert torch.allclose(out["log_probs"].exp(), out["probs"])
    assert ((out["landmarks"] >= 0) & (out["landmarks"] <= 1)).all()
    net.eval()
    ev = net(depth)
    assert ev["log_probs"] is None and ev["landmarks"].shape == (2, len(LABELS), 3)


def test_views_share_one_network_pass():
    """Both views go through the same weights as one batch: swapping the views swaps the per-view
    outputs exactly."""
    net = build_model(spec()).eval()
    depth = torch.rand(1, 2, 32, 32)
    a = net(depth)["uv"]
    b = net(depth.flip(1))["uv"]
    assert torch.allclose(a.flip(1), b, atol=1e-6)
