"""Training-data synthesis and the input representation (core.render + training.synth).

Statistical checks use batches of a few thousand and 5-sigma binomial tolerances, so they are
deterministic for the fixed seeds and would only fail on a real change of behaviour."""

import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")

from noisetail_addon.core import render
from noisetail_addon.core.body import load_body
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker
from synthetic_body import synthetic_body
from training.synth import render_torch as rt
from training.synth.augment import (
    augment_shape, flip_pose, mirror_label_permutation, mirror_points, yaw_pose,
)
from training.synth.config import (
    CMU_ALONG_SEGMENT, AugmentConfig, CorruptionConfig, PlacementConfig, SynthConfig, preset,
)
from training.synth.corrupt import make_ghosts, marker_statistics, occlude, shift
from training.synth.lbs_torch import TorchLandmarks
from training.synth.motion import MotionSource, RandomPoseSource
from training.synth.synth import GHOST_LABEL, PAD_LABEL, PlacementJitter, Synthesizer

SIGMAS = 5.0  # binomial / sampling tolerance


def binomial_ok(hits, n, p):
    return abs(hits - n * p) <= SIGMAS * math.sqrt(n * p * (1 - p)) + 1


@pytest.fixture(scope="module")
def body():
    return load_body()


def _nearest(tree, point):
    return int(tree.query(point)[1])


@pytest.fixture(scope="module")
def layout(body):
    """A small mirror-symmetric layout built from vertex ids: L*/R* pairs and midline markers."""
    rest, joints = body.v_template, body.rest_joints()[0]
    tree = cKDTree(rest)
    j = lambda name: joints[body.joint_index(name)]  # noqa: E731
    sites = {"FHD": j("head") + [0.04, 0.08, 0.1], "SHO": j("left_shoulder") + [0, 0.08, 0],
             "ELB": j("left_elbow") + [0, 0, -0.06], "WRA": j("left_wrist") + [0, 0, 0.05],
             "FIN": j("left_hand") + [0.05, 0, 0], "ASI": j("left_hip") + [0.03, 0.05, 0.12],
             "KNE": j("left_knee") + [0, 0, 0.08], "ANK": j("left_ankle") + [0.05, 0, 0],
             "TOE": j("left_foot") + [0, 0, 0.1], "BAK": j("spine2") + [0.1, 0, -0.15]}
    markers = []
    for name, site in sites.items():
        left = _nearest(tree, site)
        markers.append(LayoutMarker("L" + name, left))
        markers.append(LayoutMarker("R" + name, _nearest(tree, rest[left] * [-1, 1, 1])))
    for name, site in {"C7": j("neck") + [0, 0, -0.1], "STRN": j("spine3") + [0, 0, 0.15],
                       "HEAD": j("head") + [0, 0.15, 0]}.items():
        midline = np.flatnonzero(np.abs(rest[:, 0]) < 1e-6)
        markers.append(LayoutMarker(name, int(midline[np.argmin(np.linalg.norm(rest[midline] - site, axis=1))])))
    return Layout("test_symmetric", body.name, markers, list(body.joint_names))


def _frames(rng, count, num_betas=16, joint_sigma=0.35):
    return RandomPoseSource(num_betas, joint_sigma=joint_sigma).sample(count, rng)


# ------------------------------------------------------------------------------ normalization
def test_normalization_is_invertible_batched_and_single():
    rng = np.random.default_rng(0)
    cloud = rng.normal(0, 0.5, (7, 50, 3)) + [0, 1, 0]
    cloud[rng.random((7, 50)) < 0.2] = np.nan
    params = render.normalization_params(cloud)
    assert params.centre.shape == (7, 3) and params.scale.shape == (7,)
    back = params.invert(params.apply(cloud))
    assert np.nanmax(np.abs(back - cloud)) <= 1e-9
    one = render.normalization_params(cloud[3])
    assert np.allclose(one.centre, params.centre[3]) and np.isclose(one.scale, params.scale[3])
    assert np.nanmax(np.abs(one.invert(one.apply(cloud[3])) - cloud[3])) <= 1e-9


def test_normalization_fills_the_cube_and_ignores_outliers_and_missing(body, layout):
    markers = LayoutLandmarks(body, layout).compute(np.zeros(16), np.zeros((1, 24, 3))).markers[0]
    params = render.normalization_params(markers)
    norm = params.apply(markers)
    assert norm.min() >= 0 and norm.max() <= 1
    extent = (norm.max(0) - norm.min(0)).max()
    assert render.FILL - 0.02 <= extent <= 1.0  # the body fills the image tightly
    junk = np.vstack([markers, [[10.0, 0.0, 0.0]], [[np.nan] * 3]])
    other = render.normalization_params(junk)
    assert np.allclose(other.centre, params.centre) and np.isclose(other.scale, params.scale)
    masked = render.normalization_params(junk, mask=np.r_[np.ones(len(markers), bool), True, False])
    assert np.allclose(masked.centre, params.centre)


def test_torch_normalization_matches_numpy():
    rng = np.random.default_rng(1)
    cloud = rng.normal(0, 0.6, (64, 45, 3)) + rng.normal(0, 2, (64, 1, 3))
    cloud[rng.random((64, 45)) < 0.15] = np.nan
    cloud[0, 0] = [30.0, 0, 0]  # a gated outlier
    params = render.normalization_params(cloud)
    t = torch.as_tensor(cloud, dtype=torch.float32)
    centre, scale = rt.normalization_params(t)
    ref = params.apply(cloud)
    got = rt.normalize(t, centre, scale).double().numpy()
    assert np.nanmax(np.abs(got - ref)) <= 1e-5
    assert np.max(np.abs(centre.double().numpy() - params.centre) / params.scale[:, None]) <= 1e-5
    back = rt.denormalize(rt.normalize(t, centre, scale), centre, scale)
    assert torch.nanmean((back - t).abs()).item() < 1e-5


# ------------------------------------------------------------------------------ views
def test_views_are_proper_rotations_and_yz_is_the_turned_xy_view():
    for view in range(render.NUM_VIEWS):
        assert np.isclose(np.linalg.det(render.view_rotation(view)), 1.0)
    rng = np.random.default_rng(2)
    pts = rng.uniform(0.05, 0.95, (3, 40, 3))
    # Turn by -90 deg about y around the cube centre: x' = -z, z' = x (centred coordinates).
    turned = np.stack([1.0 - pts[..., 2], pts[..., 1], pts[..., 0]], axis=-1)
    direct = render.render_depth(pts, 32)[:, 1]
    via_turn = render.render_depth(turned, 32)[:, 0]
    assert np.array_equal(direct, via_turn)
    assert (direct > 0).any()
    # Nearer is larger: in the xy view the point with larger z wins a shared pixel.
    two = np.array([[0.5, 0.5, 0.2], [0.5, 0.5, 0.7]])
    image = render.render_depth(two, 16)[0]
    assert np.isclose(image.max(), np.float32(0.7))


def test_fuse_views_inverts_the_view_coordinates():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (5, 30, 3))
    uv = render.landmark_uv(pts)  # (5, V, 30, 2)
    assert np.allclose(render.fuse_views(uv[:, 0], uv[:, 1]), pts, atol=1e-12)
    tuv = torch.as_tensor(uv)
    assert torch.allclose(rt.fuse_views(tuv), torch.as_tensor(pts), atol=1e-12)
    params = render.normalization_params(pts * 2 + 1)
    assert np.allclose(params.invert(render.fuse_views(*render.landmark_uv(params.apply(pts * 2 + 1)).swapaxes(0, 1))),
                       pts * 2 + 1)


def test_heatmap_targets_peak_at_the_landmarks_and_decode_back():
    rng = np.random.default_rng(4)
    res, sigma = 64, 1.0
    uv = torch.as_tensor(rng.uniform(0.1, 0.9, (3, 2, 20, 2)))
    maps = rt.gaussian_heatmaps(rt.uv_to_pixels(uv, res), res, sigma)
    assert maps.shape == (3, 2, 20, res, res)
    assert torch.allclose(maps.sum(dim=(-2, -1)), torch.ones(3, 2, 20, dtype=maps.dtype))
    decoded = render.expected_uv(maps.numpy())
    assert np.abs(decoded - uv.numpy()).max() * res < 1e-3  # sub-pixel: same pixel convention
    peak = maps.flatten(-2).argmax(-1).numpy()
    pix = render.uv_to_pixels(uv.numpy(), res)
    assert np.all(peak // res == np.floor(pix[..., 1])) and np.all(peak % res == np.floor(pix[..., 0]))
    assert torch.allclose(rt.expected_uv(maps), uv, atol=1e-5)


def test_torch_depth_maps_match_numpy():
    rng = np.random.default_rng(5)
    cloud = rng.normal(0, 0.5, (64, 50, 3)) + [0, 1, 0]
    cloud[rng.random((64, 50)) < 0.1] = np.nan
    for resolution in (64, 160):
        config = render.RenderConfig(resolution)
        renderer = rt.DepthRenderer(config)
        ref, params = render.render_input(cloud, config=config)
        norm = np.where(np.isfinite(cloud), params.apply(cloud), np.nan)
        same_input = renderer(torch.as_tensor(norm, dtype=torch.float32)).numpy()
        assert np.array_equal(same_input, ref)  # identical arithmetic on identical input
        t = torch.as_tensor(cloud, dtype=torch.float32)
        centre, scale = rt.normalization_params(t)
        end_to_end = renderer(rt.normalize(t, centre, scale)).numpy()
        differ = np.abs(end_to_end - ref) > 1e-5
        assert differ.sum() <= 5, f"{differ.sum()} pixels differ at {resolution}"  # splat-edge rounding


# ------------------------------------------------------------------------------ LBS
@pytest.mark.parametrize("which", ["anny24", "synthetic_with_posedirs"])
def test_torch_lbs_matches_layout_landmarks(body, which):
    model = body if which == "anny24" else synthetic_body()
    ids = [0, 7, 31, 64, 100, 130] if which != "anny24" else [10, 2000, 5000, 8000, 11000, 13000]
    markers = [LayoutMarker(f"M{i}", v, 0.004 * i, (0.01, -0.02, 0.005) if i % 2 else (0.0, 0.0, 0.0))
               for i, v in enumerate(ids)]
    lay = Layout("parity", model.name, markers, ["pelvis", "left_wrist", "right_foot"])
    rng = np.random.default_rng(6)
    batch = 12
    betas = rng.normal(size=(batch, model.num_betas))
    pose = rng.normal(0, 0.5, (batch, 24, 3))
    trans = rng.normal(size=(batch, 3))
    ref = np.concatenate([LayoutLandmarks(model, lay).compute(betas[i], pose[i:i + 1], trans[i]).landmarks
                          for i in range(batch)])
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    got = TorchLandmarks(model, lay)(f(betas), f(pose), f(trans)).double().numpy()
    assert np.abs(got - ref).max() <= 1e-5


# ------------------------------------------------------------------------------ augmentation
def test_mirror_label_permutation():
    labels = ["LFHD", "RFHD", "C7", "RBAC", "LeftArm", "RightArm", "left_hip", "right_hip", "pelvis"]
    perm = mirror_label_permutation(labels)
    assert [labels[i] for i in perm] == ["RFHD", "LFHD", "C7", "RBAC", "RightArm", "LeftArm", "right_hip",
                                         "left_hip", "pelvis"]
    assert [perm[i] for i in perm] == list(range(len(labels)))


def _landmarks(body, layout, pose, trans, betas):
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return TorchLandmarks(body, layout)(f(betas), f(pose), f(trans))


def test_flip_twice_is_identity(body):
    rng = np.random.default_rng(7)
    frames = _frames(rng, 50)
    pose, trans = torch.as_tensor(frames.poses), torch.as_tensor(frames.trans)
    pelvis = torch.as_tensor(body.rest_joints(frames.betas)[:, 0], dtype=torch.float32)
    perm = mirror_label_permutation(body.joint_names)
    twice = flip_pose(*flip_pose(pose, trans, pelvis, perm), pelvis, perm)
    assert torch.equal(twice[0], pose) and torch.allclose(twice[1], trans, atol=1e-6)


def test_flip_turns_a_raised_left_arm_into_a_raised_right_arm(body, layout):
    pose = np.zeros((1, 24, 3), np.float32)
    pose[0, body.joint_index("left_shoulder"), 2] = 1.2  # about +z: the left arm (+x) swings up
    betas, trans = np.zeros((1, 16)), np.zeros((1, 3))
    lw, rw = len(layout.markers) + body.joint_index("left_wrist"), len(layout.markers) + body.joint_index("right_wrist")
    before = _landmarks(body, layout, pose, trans, betas)[0]
    assert before[lw, 1] > before[rw, 1] + 0.3
    pelvis = torch.as_tensor(body.rest_joints(betas)[:, 0], dtype=torch.float32)
    perm = mirror_label_permutation(body.joint_names)
    fpose, ftrans = flip_pose(torch.as_tensor(pose), torch.zeros(1, 3), pelvis, perm)
    after = _landmarks(body, layout, fpose, ftrans, betas)[0]
    assert after[rw, 1] > after[lw, 1] + 0.3
    assert torch.allclose(after[rw, 1], before[lw, 1], atol=1e-4)


def test_parameter_flip_equals_mirroring_points_and_swapping_labels(body, layout):
    """On a symmetric layout the parameter flip (what the synthesizer does) gives exactly the
    point mirror with L/R targets swapped."""
    rng = np.random.default_rng(8)
    frames = _frames(rng, 20)
    betas = frames.betas * 0.5
    pelvis = torch.as_tensor(body.rest_joints(betas)[:, 0], dtype=torch.float32)
    fpose, ftrans = flip_pose(torch.as_tensor(frames.poses), torch.as_tensor(frames.trans), pelvis,
                              mirror_label_permutation(body.joint_names))
    flipped = _landmarks(body, layout, fpose, ftrans, betas)
    mirrored = mirror_points(_landmarks(body, layout, frames.poses, frames.trans, betas),
                             mirror_label_permutation(layout.landmark_labels))
    assert (flipped - mirrored).abs().max().item() < 2e-3  # the body is symmetric to ~0.1 mm/sd


def test_yaw_turns_every_landmark_about_y(body, layout):
    rng = np.random.default_rng(9)
    frames = _frames(rng, 10)
    angle = torch.as_tensor(rng.uniform(-np.pi, np.pi, 10), dtype=torch.float32)
    pelvis = torch.as_tensor(body.rest_joints(frames.betas)[:, 0], dtype=torch.float32)
    ypose, ytrans = yaw_pose(torch.as_tensor(frames.poses), torch.as_tensor(frames.trans), pelvis, angle)
    turned = _landmarks(body, layout, ypose, ytrans, frames.betas)
    base = _landmarks(body, layout, frames.poses, frames.trans, frames.betas)
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    expect = torch.stack([c * base[..., 0] + s * base[..., 2], base[..., 1], -s * base[..., 0] + c * base[..., 2]], -1)
    assert (turned - expect).abs().max().item() < 1e-4


def test_shape_augmentation_statistics():
    n, dims = 4000, 16
    gen = torch.Generator().manual_seed(10)
    betas = torch.full((n, dims), 10.0)
    out, applied = augment_shape(betas, AugmentConfig(), gen)
    assert binomial_ok(int(applied.sum()), n, 0.5)
    assert torch.equal(out[~applied], betas[~applied])
    changed = out[applied]
    redrawn = (changed - 10.0).abs() > 1.0 + 1e-6  # shifted coefficients stay in 10 +- 1; N(0,1) is far
    counts = redrawn.sum(dim=1)
    assert counts.max() <= 2
    for k in range(3):
        assert binomial_ok(int((counts == k).sum()), len(counts), 1 / 3)
    kept = changed[~redrawn] - 10.0
    assert kept.abs().max() <= 1.0 and abs(kept.mean().item()) < 0.05


# ------------------------------------------------------------------------------ corruption
def test_occlusion_statistics():
    n, m = 4000, 41
    config = CorruptionConfig(occlusion_prob=0.7, occlusion_count=(1, 8))
    visible, count = occlude(torch.ones(n, m, dtype=torch.bool), config, torch.Generator().manual_seed(11))
    assert torch.equal(count, m - visible.sum(1))
    hit = count > 0
    assert binomial_ok(int(hit.sum()), n, 0.7)
    assert count[hit].min() >= 1 and count.max() <= 8
    for k in range(1, 9):
        assert binomial_ok(int((count == k).sum()), int(hit.sum()), 1 / 8)
    per_marker = (~visible).float().mean(0)  # the indices are uniform over markers
    assert (per_marker - per_marker.mean()).abs().max() < 0.03
    greedy = CorruptionConfig(occlusion_prob=1.0, occlusion_count=(40, 40), min_visible=8)
    visible, _ = occlude(torch.ones(100, m, dtype=torch.bool), greedy, torch.Generator().manual_seed(12))
    assert torch.all(visible.sum(1) == 8)


def test_ghost_statistics():
    gen = torch.Generator().manual_seed(13)
    n, m = 3000, 41
    markers = torch.randn(n, m, 3, generator=gen) * torch.tensor([0.3, 0.5, 0.15]) + torch.tensor([1.0, 1.0, -2.0])
    visible = torch.rand(n, m, generator=gen) > 0.1
    config = CorruptionConfig(ghost_prob=0.7, ghost_count=(1, 4))
    ghosts, valid, count = make_ghosts(markers, visible, config, gen)
    assert ghosts.shape == (n, 4, 3) and torch.equal(valid.sum(1), count)
    assert binomial_ok(int((count > 0).sum()), n, 0.7) and count.max() <= 4 and count[count > 0].min() >= 1
    many = CorruptionConfig(ghost_prob=1.0, ghost_count=(400, 400))
    ghosts, valid, _ = make_ghosts(markers[:20], visible[:20], many, gen)
    median, cov = marker_statistics(markers[:20], visible[:20])
    std = cov.diagonal(dim1=1, dim2=2).sqrt()
    assert ((ghosts.mean(1) - median).abs() <= SIGMAS * std / math.sqrt(400)).all()
    vis = markers[0][visible[0]].double().numpy()
    assert np.allclose(median[0].numpy(), np.median(vis, 0), atol=1e-6)
    assert np.allclose(cov[0].numpy(), np.cov(vis.T), atol=1e-5)


def test_shift_statistics():
    n, m = 4000, 41
    gen = torch.Generator().manual_seed(14)
    config = CorruptionConfig(shift_prob=0.8, shift_count=8, shift_max=0.02)
    markers = torch.zeros(n, m, 3)
    visible = torch.ones(n, m, dtype=torch.bool)
    visible[:, :5] = False
    moved, count = shift(markers, visible, config, gen)
    displaced = (moved != 0).any(-1)
    assert torch.equal(displaced.sum(1), count) and not displaced[:, :5].any()
    assert binomial_ok(int((count > 0).sum()), n, 0.8) and count.max() <= 8 and count[count > 0].min() >= 1
    offsets = moved[displaced]
    assert offsets.abs().max() <= 0.02 and offsets.abs().max() > 0.0199
    assert abs(offsets.std().item() - 0.02 / math.sqrt(3)) < 0.001  # uniform on [-M, M]


def test_presets_and_jitter(body, layout):
    heavy = preset("heavy", resolution=32)
    assert heavy.corruption.shift_max == 0.04 and heavy.corruption.jitter_sigma == 0.005
    assert preset("clean").corruption.occlusion_prob == 0.0 and preset("paper").corruption.jitter_sigma == 0.0
    assert SynthConfig.from_dict(json.loads(json.dumps(heavy.to_dict()))) == heavy
    config = preset("clean", resolution=32)
    config.corruption.jitter_sigma = 0.005
    config.augment = AugmentConfig.none()
    synth = Synthesizer(body, layout, config, seed=15)
    batch = synth.sample(200)
    labels = batch.cloud_labels.clamp(min=0)
    clean = torch.gather(batch.targets_world, 1, labels[..., None].expand(-1, -1, 3))
    noise = (batch.cloud - clean)[batch.mask]
    assert abs(noise.std().item() - 0.005) < 0.0003


# ------------------------------------------------------------------------------ the pipeline
def test_synth_batch_is_consistent(body, layout):
    config = preset("paper", resolution=32)
    synth = Synthesizer(body, layout, config, seed=16)
    b = synth.sample(300)
    num_l, num_m = layout.num_landmarks, layout.num_markers
    assert b.depth.shape == (300, 2, 32, 32) and b.heatmaps.shape == (300, 2, num_l, 32, 32)
    assert b.views_in_batch()[0].shape == (600, 1, 32, 32) and b.views_in_batch()[1].shape == (600, num_l, 32, 32)
    assert b.cloud.shape[1] == synth.cloud_capacity == num_m + config.corruption.ghost_count[1]
    assert torch.equal(b.mask.sum(1), num_m - b.occluded + b.ghosts)
    assert torch.equal(b.mask, torch.isfinite(b.cloud).all(-1))
    assert torch.equal(b.mask.sum(1), (b.cloud_labels >= 0).sum(1) + (b.cloud_labels == GHOST_LABEL).sum(1))
    assert (b.cloud_labels[~b.mask] == PAD_LABEL).all()
    first_pad = (~b.mask).float().argmax(1)  # real points first
    assert all(not b.mask[i, int(first_pad[i]):].any() for i in range(300) if not b.mask[i].all())
    assert torch.allclose(b.targets_norm, rt.normalize(b.targets_world, b.centre, b.scale))
    assert torch.allclose(b.heatmaps.sum((-2, -1))[b.target_in_view[:, None].expand(-1, 2, -1)], torch.tensor(1.0))
    # Occluding up to 8 of this sparse layout's 23 markers often hides an extremity from the
    # normalization; the landmark is then outside the cube (flagged). The clean case is below.
    assert b.target_in_view.float().mean() > 0.98
    assert torch.equal(b.weights, torch.ones(300))
    assert binomial_ok(int(b.flipped.sum()), 300, 0.5) and binomial_ok(int(b.shape_augmented.sum()), 300, 0.5)
    assert b.yaw.abs().max() <= math.pi and b.yaw.std() > 1.5
    assert binomial_ok(int((b.occluded > 0).sum()), 300, 0.7) and binomial_ok(int((b.ghosts > 0).sum()), 300, 0.7)
    # The input is the targets' markers, shuffled: real cloud points are exactly (shifted) markers.
    real = b.cloud_labels >= 0
    picked = torch.gather(b.markers_clean, 1, b.cloud_labels.clamp(min=0)[..., None].expand(-1, -1, 3))
    assert ((b.cloud - picked)[real].abs() <= config.corruption.shift_max + 1e-6).all()
    assert torch.equal(b.markers_clean, b.targets_world[:, :num_m])
    # Every input point inside the cube has ink in its pixel, in both views.
    norm = rt.normalize(b.cloud, b.centre, b.scale)
    inside = b.mask & ((norm > 0) & (norm < 1)).all(-1)
    assert inside.sum() > 0.95 * b.mask.sum()
    pix = rt.uv_to_pixels(rt.view_coordinates(norm)[..., :2], 32)
    col, row = pix[..., 0].long().clamp(0, 31), pix[..., 1].long().clamp(0, 31)
    ink = b.depth[torch.arange(300)[:, None, None], torch.arange(2)[None, :, None], row, col]
    assert (ink[inside[:, None].expand(-1, 2, -1)] > 0).all()


def test_same_seed_same_batch_and_clean_input_is_the_targets(body, layout):
    config = preset("clean", resolution=16)
    one, two = (Synthesizer(body, layout, config, seed=17).sample(8) for _ in range(2))
    assert torch.equal(one.depth, two.depth) and torch.equal(one.cloud, two.cloud)
    assert one.target_in_view.all()
    sorted_cloud = one.cloud[:, :layout.num_markers].sort(dim=1).values
    assert torch.allclose(sorted_cloud, one.targets_world[:, :layout.num_markers].sort(dim=1).values)


def test_layout_randomization(body, layout):
    jitter = PlacementJitter(body, layout, radius=0.02)
    rest = body.v_template
    distance = np.linalg.norm(rest[jitter.candidates] - rest[layout.vertex_ids][:, None], axis=-1)
    assert distance.max() <= 0.02 + 1e-9 and (jitter.counts >= 1).all() and jitter.counts.mean() > 3
    config = preset("clean", resolution=16)
    config.layout_randomization.enabled = True
    config.layout_randomization.count = (10, 15)
    frames = _frames(np.random.default_rng(18), 400)
    rand = Synthesizer(body, layout, config, seed=18, input_layout=layout).synthesize(frames)
    fixed = Synthesizer(body, layout, preset("clean", resolution=16), seed=18).synthesize(frames)
    assert torch.allclose(rand.targets_world, fixed.targets_world)  # targets stay canonical
    counts = rand.mask.sum(1)
    assert counts.min() >= 10 and counts.max() <= 15 and torch.equal(counts, rand.marker_present.sum(1))
    own = torch.gather(fixed.targets_world, 1, rand.cloud_labels.clamp(min=0)[..., None].expand(-1, -1, 3))
    moved = rand.cloud - own
    moved = moved[rand.mask].norm(dim=-1)
    assert moved.max() < 0.06 and (moved > 1e-3).float().mean() > 0.5  # jittered, but nearby


def test_layout_randomization_canonical_share(body, layout):
    """A share of the samples keeps the canonical layout's own markers, exactly; the rest are random."""
    extra = [LayoutMarker(f"X{i}", int(v)) for i, v in enumerate(range(100, 2100, 100))]
    wider = Layout("wider", layout.body, list(layout.markers) + extra, list(layout.joints))
    frames = _frames(np.random.default_rng(21), 400)

    def synth(share):
        config = preset("clean", resolution=16)
        config.layout_randomization.enabled = True
        config.layout_randomization.count = (10, 15)
        config.layout_randomization.canonical_share = share
        return Synthesizer(body, layout, config, seed=21, input_layout=wider).synthesize(frames)

    every = synth(1.0)
    num = layout.num_markers
    assert torch.equal(every.mask.sum(1), torch.full((400,), num))
    assert torch.allclose(every.cloud[:, :num].sort(dim=1).values, every.targets_world[:, :num].sort(dim=1).values)
    labels = [wider.marker_labels[i] for i in every.cloud_labels[0, :num].tolist()]
    assert sorted(labels) == sorted(layout.marker_labels)  # cloud labels name input-layout slots

    half = synth(0.5)
    canonical = (half.mask.sum(1) == num) & (half.cloud_labels[:, :num] < num).all(1)
    assert 0.4 < canonical.float().mean() < 0.6
    counts = half.mask.sum(1)[~canonical]
    assert counts.min() >= 10 and counts.max() <= 15

    narrow = Layout("narrow", layout.body, list(layout.markers)[1:], list(layout.joints))
    config = preset("clean", resolution=16)
    config.layout_randomization.enabled = True
    config.layout_randomization.canonical_share = 0.5
    with pytest.raises(ValueError, match=f"missing: {layout.marker_labels[0]}"):
        Synthesizer(body, layout, config, input_layout=narrow)


def test_motion_source_and_benchset(tmp_path, body, layout):
    from training.data import benchset

    corpus = tmp_path / "corpus"
    corpus.mkdir()
    rng = np.random.default_rng(19)
    for i, frames in enumerate((30, 20, 25)):
        sample = _frames(rng, frames)
        np.savez(corpus / f"clip{i}.npz", poses=sample.poses, trans=sample.trans, betas=sample.betas[0],
                 fps=np.array(30.0), source=np.array("test"), clip_id=np.array(f"c{i}"))
    everything = MotionSource(corpus, split="val")  # no splits.json: every clip
    assert len(everything) == 75 and everything.clip_ids == ["c0", "c1", "c2"]
    (corpus / "splits.json").write_text(json.dumps({"train": ["clip0.npz", "clip1"], "val": ["clip2.npz"], "test": []}))
    val = MotionSource(corpus, split="val")
    assert len(val) == 25 and val.clip_ids == ["c2"]
    got = val.frames([3, 4])
    assert np.array_equal(got.frame, [3, 4]) and got.betas.shape == (2, 16)
    assert len(MotionSource(corpus, split="train", fps=15)) == 25  # every second frame

    layout_path = tmp_path / "layout.json"
    layout.save(layout_path)
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        benchset.main(["--corpus", str(corpus), "--out", str(out), "--noise", "paper", "--frames", "40",
                       "--split", "train", "--layout", str(layout_path)])
        outs.append(benchset.load_benchset(out))
    (meta, arrays), (_, again) = outs
    assert meta["preset"] == "paper" and meta["frames"] == 40 and meta["layout"]["name"] == layout.name
    assert meta["split"] == "train" and meta["corpus"] == str(corpus.resolve())
    assert arrays["cloud"].shape == (40, meta["cloud_capacity"], 3)
    assert arrays["landmarks"].shape == (40, layout.num_landmarks, 3)
    assert set(arrays["clip_ids"]) <= {"c0", "c1"}
    for key in arrays:
        assert np.array_equal(arrays[key], again[key], equal_nan=arrays[key].dtype.kind == "f"), key
    # Ground truth is self-consistent: the landmarks are the stored parameters skinned.
    i = 7
    ref = LayoutLandmarks(body, layout).compute(arrays["betas"][i], arrays["poses"][i:i + 1], arrays["trans"][i])
    ref = ref.landmarks[0]
    assert np.abs(ref - arrays["landmarks"][i]).max() < 1e-4
    clip = int(arrays["clip_ids"][i][1:])
    with np.load(corpus / f"clip{clip}.npz") as data:
        assert np.allclose(data["poses"][arrays["frame_ids"][i]], arrays["poses"][i])


# ------------------------------------------------------------------------------ wide placement (issue 23)
def _rest_frames(count, num_betas=16):
    """``count`` frames of the rest pose (zero rotations, zero translation)."""
    from training.synth.motion import MotionFrames
    return MotionFrames(betas=np.zeros((count, num_betas), np.float32),
                        poses=np.zeros((count, 24, 3), np.float32), trans=np.zeros((count, 3), np.float32),
                        clip=np.zeros(count, np.int64), frame=np.zeros(count, np.int64))


def _placement_synth(body, prob, seed=5, **placement):
    from noisetail_addon.core.layouts import load_layout
    config = preset("clean", resolution=16, render_views=False)
    config.augment = AugmentConfig.none()
    config.placement = PlacementConfig(prob=prob, **placement)
    return Synthesizer(body, load_layout("cmu41", body), config, seed=seed)


def _segment_fraction(body, points, start, end):
    joints = body.J_template
    a, c = joints[body.joint_index(start)], joints[body.joint_index(end)]
    return (points - a) @ (c - a) / float((c - a) @ (c - a))


def test_placement_off_keeps_the_stream_bit_for_bit(body):
    """prob 0 (the default) draws nothing: the same batch as a config without the section."""
    from noisetail_addon.core.layouts import load_layout
    cmu = load_layout("cmu41", body)
    frames = _frames(np.random.default_rng(4), 64)
    plain = SynthConfig.from_dict(preset("paper", resolution=16, render_views=False).to_dict() | {"placement": {}})
    zero = SynthConfig.from_dict(plain.to_dict() | {"placement": {"prob": 0.0, "missing_prob": 0.5}})
    one, two = (Synthesizer(body, cmu, c, seed=4).synthesize(frames) for c in (plain, zero))
    assert one.placed is None and two.placed is None
    assert torch.equal(one.cloud.nan_to_num(7.0), two.cloud.nan_to_num(7.0))
    assert torch.equal(one.targets_world, two.targets_world) and torch.equal(one.cloud_labels, two.cloud_labels)


def test_placement_draws_the_asymmetry_markers_per_side_either_side_higher(body):
    count = 2000
    synth = _placement_synth(body, prob=1.0, skin_offset_sigma=0.0)
    batch = synth.synthesize(_rest_frames(count))
    labels = batch.landmark_labels
    assert batch.placed.all()
    fractions = {}
    for label, start, end in CMU_ALONG_SEGMENT:
        t = _segment_fraction(body, batch.targets_world[:, labels.index(label)].double().numpy(), start, end)
        fractions[label] = t
        # the range, and spread over it (uniform: a quarter of the draws in each quarter of the range)
        assert t.min() > 0.25 - 0.02 and t.max() < 0.75 + 0.02, label
        assert binomial_ok(int((t < 0.375).sum()), count, 0.25), label
    for left, right in (("LTHI", "RTHI"), ("LSHN", "RSHN"), ("LFRM", "RFRM")):
        higher = int((fractions[left] < fractions[right]).sum())  # nearer the hip / knee / elbow
        assert binomial_ok(higher, count, 0.5), (left, right, higher)  # either side higher, equally often
        assert abs(np.corrcoef(fractions[left], fractions[right])[0, 1]) < 0.1  # drawn independently
    # the layout's own sites: the left thigh marker is the higher one (issue 23's cue)
    own = _placement_synth(body, prob=0.0).synthesize(_rest_frames(1))
    at_rest = own.targets_world[0].double().numpy()
    t_left = _segment_fraction(body, at_rest[labels.index("LTHI")], "left_hip", "left_knee")
    t_right = _segment_fraction(body, at_rest[labels.index("RTHI")], "right_hip", "right_knee")
    assert t_left < t_right


def test_placement_slides_every_marker_in_the_skin_independently_per_side(body):
    count, sigma, limit = 1000, 0.015, 0.04
    frames = _frames(np.random.default_rng(6), count)
    wide = _placement_synth(body, prob=0.5, skin_offset_sigma=sigma, skin_offset_max=limit).synthesize(frames)
    own = _placement_synth(body, prob=0.0).synthesize(frames)
    num = wide.num_markers
    assert torch.allclose(wide.targets_world[:, num:], own.targets_world[:, num:])  # joints do not move
    sorted_cloud = wide.cloud[:, :num].sort(dim=1).values  # clean: the input is the (moved) targets
    assert torch.allclose(sorted_cloud, wide.targets_world[:, :num].sort(dim=1).values)
    assert binomial_ok(int(wide.placed.sum()), count, 0.5)
    move = (wide.targets_world[:, :num] - own.targets_world[:, :num]).norm(dim=-1)
    assert move[~wide.placed].max() < 1e-6  # the others keep the layout's sites
    labels = wide.landmark_labels
    still = [i for i, label in enumerate(labels[:num]) if label not in {m for m, _, _ in CMU_ALONG_SEGMENT}]
    slid = move[wide.placed][:, still]
    assert slid.max() <= limit + 2e-3  # clamped (the posed skin frame may stretch a little)
    rayleigh_mean = sigma * math.sqrt(math.pi / 2.0)  # mean length of a 2-D N(0, sigma^2) offset
    assert abs(float(slid.mean()) - rayleigh_mean) < 0.2 * rayleigh_mean
    left, right = labels.index("LFHD"), labels.index("RFHD")
    offset = wide.targets_world[:, :num] - own.targets_world[:, :num]
    dx_left, dx_right = offset[wide.placed, left, 1], offset[wide.placed, right, 1]  # vertical slides
    assert abs(np.corrcoef(dx_left.numpy(), dx_right.numpy())[0, 1]) < 0.15  # not mirrored


def test_placement_drops_asymmetry_markers_from_the_input_only(body):
    count = 2000
    batch = _placement_synth(body, prob=1.0, missing_prob=0.3).synthesize(_rest_frames(count))
    moved = [batch.landmark_labels.index(m) for m, _, _ in CMU_ALONG_SEGMENT]
    gone = ~batch.marker_present[:, moved]
    assert binomial_ok(int(gone.sum()), count * len(moved), 0.3)
    others = [i for i in range(batch.num_markers) if i not in moved]
    assert batch.marker_present[:, others].all()
    assert torch.equal(batch.mask.sum(1), batch.marker_present.sum(1))  # the missing ones are not in the cloud
    assert torch.isfinite(batch.targets_world).all()  # their targets stay


def test_placement_config_errors(body):
    with pytest.raises(ValueError, match="along_range"):
        PlacementConfig(prob=1.0, along_range=(0.8, 0.2))
    with pytest.raises(ValueError, match="missing_prob"):
        PlacementConfig(missing_prob=1.5)
    with pytest.raises(ValueError, match="'LTHI' names joint 'left_thigh'"):
        _placement_synth(body, prob=1.0, along_segment=(("LTHI", "left_thigh", "left_knee"),))
    from noisetail_addon.core.layouts import load_layout
    config = preset("clean", resolution=16)
    config.placement.prob = 0.5
    config.layout_randomization.enabled = True
    with pytest.raises(ValueError, match="enable one of them"):
        Synthesizer(body, load_layout("cmu41", body), config)
    from_json = SynthConfig.from_dict({"placement": {"prob": 0.5, "along_segment": [["LTHI", "left_hip", "left_knee"]],
                                                     "along_range": [0.3, 0.7]}})
    assert from_json.placement.along_segment == (("LTHI", "left_hip", "left_knee"),)
    assert from_json.placement.along_range == (0.3, 0.7)


def test_cpu_points_wide_config_turns_the_placement_on():
    from training.configs import load_config
    from training.sources import synth_config_for

    cfg = load_config("cpu_points_wide")
    synth = synth_config_for(cfg, cfg.source.preset, 64)
    assert synth.placement.enabled and synth.placement.prob == 0.8 and synth.placement.along_range == (0.25, 0.75)
    assert synth.placement.along_segment == CMU_ALONG_SEGMENT and synth.placement.missing_prob == 0.1
    plain = load_config("cpu_points")
    assert not synth_config_for(plain, plain.source.preset, 64).placement.enabled
