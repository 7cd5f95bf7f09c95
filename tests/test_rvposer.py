"""RVPoser (training/prior/rvposer.py), its sample metrics and the run-time VAE prior
(core/fit/vae_prior.py) in the fitter: architecture rules, training and exact resume, export
parity, analytic Jacobians, the fitter with the VAE prior. (The shipped VAE prior's loading, which
needs no torch, is tested in test_fit_prior.py.)"""

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the training extra is not installed (torch): pip install -e '.[training]'")
from torch import nn  # noqa: E402

from noisetail_addon.core.body import load_body
from noisetail_addon.core.fit.noise_aware import BodyFitter, FitOptions, _Problem, _State
from noisetail_addon.core.fit.prior import BODY_JOINTS, load_pose_prior
from noisetail_addon.core.fit.vae_prior import VAE_PRIOR_FORMAT, VAEPosePrior
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker, load_layout
from noisetail_addon.core.rotations import axis_angle_to_matrix
from training.prior.metrics import diversity, frechet_distance, pose_features
from training.prior.rvposer import (RVPoser, RVPoserConfig, TrainConfig, evaluate, export, joints_from_body_pose,
                                    load_rvposer, matrix_to_axis_angle, to_numpy_prior, train_rvposer)

from synthetic_body import NUM_BETAS, random_pose, synthetic_body

torch.set_num_threads(1)
SMALL = RVPoserConfig(hidden=48, latent_dim=8)
# Training losses fall to this fraction of the untrained model's, at most. Measured on the 80-step
# run below (seeds 0..2, one or two threads): 0.12-0.15 for the val and the train set alike; the
# first validation (step 20) is already at 0.30. So 0.3 has 2x headroom and still needs learning.
LOSS_FRACTION = 0.3


def _pose_set(rng, count, modes=3, spread=0.08):
    """(count, 21, 3) body poses around a few random modes: a learnable toy distribution."""
    centres = rng.normal(0, 0.5, (modes, 21, 3))
    return (centres[rng.integers(0, modes, count)] + rng.normal(0, spread, (count, 21, 3))).astype(np.float32)


def _perturbed_model(config=SMALL, seed=0) -> RVPoser:
    """A model whose batch norms hold non-trivial running statistics (so export must fold them)."""
    torch.manual_seed(seed)
    model = RVPoser(config)
    for module in model.modules():
        if isinstance(module, nn.BatchNorm1d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


def test_architecture_follows_the_paper():
    model = RVPoser()
    assert model.config.latent_dim == 32 and model.config.hidden == 512
    encoder = list(model.encoder)
    assert isinstance(encoder[0], nn.Linear), "no batch norm (or anything) before the encoder's first FC"
    assert encoder[0].in_features == 21 * 9
    assert not any(isinstance(m, nn.Dropout) for m in model.decoder.modules()), "no dropout in the decoder"
    assert isinstance(list(model.decoder)[-1], nn.Linear), "no activation after the decoder's last layer"
    assert list(model.decoder)[-1].out_features == 21 * 6
    assert any(isinstance(m, nn.BatchNorm1d) for m in model.encoder)
    model.eval()
    pose = torch.as_tensor(_pose_set(np.random.default_rng(0), 4))
    q = model.encode(pose)
    assert isinstance(q, torch.distributions.Normal) and q.loc.shape == (4, 32) and (q.scale > 0).all()
    torch.testing.assert_close(model.encode_mean(pose), q.loc)
    out = model(pose)
    assert set(out) == {"mean", "std", "z", "matrices", "pose"}
    rot = model.decode_matrices(out["z"])
    eye = torch.eye(3).expand(4, 21, 3, 3)
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.det(rot), torch.ones(4, 21), atol=1e-5)
    assert model.decode(out["z"]).shape == (4, 21, 3)
    assert RVPoserConfig.from_dict(SMALL.to_dict()) == SMALL


def test_torch_log_map_and_forward_kinematics_match_numpy():
    rng = np.random.default_rng(1)
    aa = rng.normal(0, 1.2, (50, 3))
    aa[0] = 0.0
    aa[1] = [np.pi - 1e-4, 0, 0]  # near the half turn the log map switches branches
    rot = torch.as_tensor(axis_angle_to_matrix(aa))
    back = matrix_to_axis_angle(rot).numpy()
    np.testing.assert_allclose(axis_angle_to_matrix(back), rot.numpy(), atol=1e-9)
    body = load_body()
    pose = rng.normal(0, 0.4, (3, 21, 3))
    full = np.zeros((3, 24, 3))
    full[:, BODY_JOINTS] = pose
    expected = body.forward(np.zeros(body.num_betas), full, np.zeros(3)).joints
    np.testing.assert_allclose(joints_from_body_pose(torch.as_tensor(pose), body).numpy(), expected, atol=1e-9)


@pytest.fixture
def deterministic_torch():
    """One thread and deterministic kernels for this test, restored after: other tests' trainers set their
    own thread count, and the summation order (so the last bits of every loss) follows the threads."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(deterministic)
    torch.set_num_threads(threads)


def _training_poses():
    rng = np.random.default_rng(2)
    return _pose_set(rng, 512), _pose_set(np.random.default_rng(2), 64)


def _untrained(cfg: TrainConfig) -> RVPoser:
    """The model train_rvposer starts from (its initial weights come from torch.manual_seed(cfg.seed))."""
    torch.manual_seed(cfg.seed)
    return RVPoser(SMALL)


def test_training_reduces_the_loss(tmp_path, deterministic_torch):
    train, val = _training_poses()
    body = synthetic_body()
    cfg = TrainConfig(steps=80, batch_size=64, lr=3e-3, warmup_steps=5, log_every=10, val_every=20,
                      checkpoint_every=20)
    before = {name: evaluate(_untrained(cfg), torch.as_tensor(poses), body, cfg.loss_weights, cfg.seed)["total"]
              for name, poses in (("train", train), ("val", val))}
    summary = train_rvposer(train, val, tmp_path, body, SMALL, cfg, progress=False)
    assert summary["steps"] == 80
    for name in ("last.pt", "best.pt", "log.csv", "curves.png"):
        assert (tmp_path / name).exists()
    # Same measure before and after (eval mode, fixed noise): the loss must fall well below the start.
    after = {"train": evaluate(load_rvposer(tmp_path / "last.pt"), torch.as_tensor(train), body, cfg.loss_weights,
                               cfg.seed)["total"],
             "val": summary["final_val"]["total"]}
    for name in ("train", "val"):
        assert after[name] < LOSS_FRACTION * before[name], (name, before[name], after[name])


def _assert_same(a, b, where="checkpoint"):
    """Bit-identical nested checkpoint content (tensors, numbers, containers)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


def test_resumed_training_matches_an_uninterrupted_run(tmp_path, deterministic_torch):
    train, val = _training_poses()
    body = synthetic_body()
    # A row per step (log_every 1), so every logged training loss is one step's loss.
    cfg = TrainConfig(steps=12, batch_size=64, lr=3e-3, warmup_steps=5, log_every=1, val_every=4,
                      checkpoint_every=20)
    train_rvposer(train, val, tmp_path / "straight", body, SMALL, cfg, progress=False)
    train_rvposer(train, val, tmp_path / "resumed", body, SMALL, cfg, stop_step=5, progress=False)
    stopped = torch.load(tmp_path / "resumed" / "last.pt", weights_only=False)
    assert stopped["step"] == 5
    train_rvposer(train, val, tmp_path / "resumed", body, SMALL, cfg, resume=True, progress=False)
    straight, resumed = (torch.load(tmp_path / run / "last.pt", weights_only=False) for run in ("straight", "resumed"))
    assert straight["step"] == resumed["step"] == 12
    # The same weights, batch-norm statistics and optimizer state, bit for bit.
    _assert_same(straight["state_dict"], resumed["state_dict"], "state_dict")
    _assert_same(straight["optimizer"], resumed["optimizer"], "optimizer")
    # The same loss at every step and at every validation. The stop added one validation row (step 5,
    # no training terms) that the straight run does not have; wall times differ.
    interruption = [row for row in resumed["history"] if row["step"] == 5 and "train_total" not in row]
    assert len(interruption) == 1 and "val_total" in interruption[0]
    rows = [{k: v for k, v in row.items() if k != "elapsed_s"} for row in resumed["history"] if row not in interruption]
    expected = [{k: v for k, v in row.items() if k != "elapsed_s"} for row in straight["history"]]
    assert [row["step"] for row in expected] == list(range(1, 13))
    assert rows == expected
    # ...and training did move the weights.
    assert not torch.equal(straight["state_dict"]["mean_head.weight"], _untrained(cfg).state_dict()["mean_head.weight"])


@pytest.mark.parametrize("input_repr", ["matrix", "6d"])
def test_export_matches_torch_in_float64(tmp_path, input_repr):
    config = RVPoserConfig(hidden=48, latent_dim=8, input_repr=input_repr)
    model = _perturbed_model(config).double()
    prior = to_numpy_prior(model)
    rng = np.random.default_rng(3)
    theta = rng.normal(0, 0.6, (6, 63))
    z_torch = model.encode_mean(torch.as_tensor(theta.reshape(6, 21, 3))).detach().numpy()
    z_numpy = prior.encode_mean(theta)
    assert np.abs(z_numpy - z_torch).max() <= 1e-5 * np.abs(z_torch).max()
    latent = rng.normal(size=(6, config.latent_dim))
    rot_torch = model.decode_matrices(torch.as_tensor(latent)).detach().numpy()
    assert np.abs(prior.decode_matrices(latent) - rot_torch).max() <= 1e-5
    pose_torch = model.decode(torch.as_tensor(latent)).detach().numpy().reshape(6, -1)
    np.testing.assert_allclose(prior.decode(latent), pose_torch, atol=1e-6)
    # Through the file (float32 weights) and the format dispatch of load_pose_prior.
    checkpoint = tmp_path / "best.pt"
    torch.save({"format": "noisetail-rvposer-checkpoint-1", "config": config.to_dict(),
                "state_dict": model.float().state_dict(), "step": 0}, checkpoint)
    export(checkpoint, tmp_path / "vae.npz")
    with np.load(tmp_path / "vae.npz") as data:
        assert str(data["format"]) == VAE_PRIOR_FORMAT and "mocap.cs.cmu.edu" in str(data["notice"])
    loaded = load_pose_prior(tmp_path / "vae.npz")
    assert isinstance(loaded, VAEPosePrior) and loaded.latent_dim == config.latent_dim
    assert np.abs(loaded.encode_mean(theta) - z_torch).max() <= 1e-5 * np.abs(z_torch).max()


def test_jacobians_match_finite_differences():
    prior = to_numpy_prior(_perturbed_model().double())
    rng = np.random.default_rng(4)
    theta, latent, eps = rng.normal(0, 0.6, (3, 63)), rng.normal(size=(3, 8)), 1e-6
    jac = prior.encoder_jacobian(theta)
    numeric = np.stack([(prior.encode_mean(theta + eps * e) - prior.encode_mean(theta - eps * e)) / (2 * eps)
                        for e in np.eye(63)], axis=-1)
    assert jac.shape == (3, 8, 63) and np.abs(jac - numeric).max() <= 1e-6 * np.abs(numeric).max()
    jac = prior.decoder_jacobian(latent)
    numeric = np.stack([(prior.decode(latent + eps * e) - prior.decode(latent - eps * e)) / (2 * eps)
                        for e in np.eye(8)], axis=-1)
    assert jac.shape == (3, 63, 8) and np.abs(jac - numeric).max() <= 1e-6 * np.abs(numeric).max()
    # The fitter's view: J^T z and J^T J in the Gaussian prior's block layout.
    z = prior.residual(theta)
    np.testing.assert_allclose(prior.gradient_direction(z, prior.select(theta), theta),
                               np.einsum("bzi,bz->bi", prior.residual_jacobian(theta), z))
    blocks = prior.precision_blocks(prior.select(theta), theta)
    full = prior.precision(prior.select(theta), theta)
    assert blocks.shape == (3, 21, 63, 3)
    np.testing.assert_allclose(blocks[:, 4, :, 1], full[:, :, 3 * 4 + 1])
    # The full prior residual [z, c (theta - G(z))] (the decoder's part) against finite differences.
    assert prior.reconstruction_weight > 0 and z.shape == (3, 8 + 63)
    numeric = np.stack([(prior.residual(theta + eps * e) - prior.residual(theta - eps * e)) / (2 * eps)
                        for e in np.eye(63)], axis=-1)
    full_jac = prior.residual_jacobian(theta)
    assert full_jac.shape == (3, 8 + 63, 63) and np.abs(full_jac - numeric).max() <= 1e-5 * np.abs(numeric).max()


def test_fitter_energy_gradient_with_the_vae_prior():
    body = synthetic_body(with_posedirs=False)
    markers = [LayoutMarker(f"M{i}", int(v), 0.012, (0.0, 0.0, 0.0)) for i, v in enumerate([2, 31, 64, 97, 122, 140])]
    marks = LayoutLandmarks(body, Layout("t", "synthetic", markers, ["pelvis", "left_knee", "head"]))
    rng = np.random.default_rng(5)
    batch, num_landmarks = 2, marks.layout.num_landmarks
    pose, trans, betas = random_pose(rng, batch, 0.3), rng.normal(size=(batch, 3)), rng.normal(size=(batch, NUM_BETAS))
    targets = marks(betas, pose, trans) + rng.normal(0, 0.01, (batch, num_landmarks, 3))
    prior = to_numpy_prior(_perturbed_model().double())
    options = FitOptions(prior_weight=0.3, hand_weight=0.5)
    problem = _Problem(BodyFitter(marks, prior, options), targets, None, options, None, None)
    problem.shape_in_energy = False
    state = _State(axis_angle_to_matrix(pose), trans.copy(), betas.copy(), np.full((batch, num_landmarks), 0.01),
                   np.zeros(batch, int), np.full(batch, -4.5))
    slot = {"pose": slice(0, 72), "trans": slice(72, 75)}
    x = np.concatenate([(pose + rng.normal(0, 0.05, pose.shape)).reshape(batch, -1), trans], axis=1)
    rows = np.arange(batch)
    energy, grad = problem.energy_and_gradient(rows, state, x, slot, problem.active)
    eps = 1e-6
    numeric = np.stack([(problem.energy_and_gradient(rows, state, x + eps * e, slot, problem.active)[0]
                         - problem.energy_and_gradient(rows, state, x - eps * e, slot, problem.active)[0]) / (2 * eps)
                        for e in np.eye(x.shape[1])], axis=-1)
    assert np.abs(grad - numeric).max() <= 1e-5 * np.abs(numeric).max()


def test_fitter_recovers_a_pose_with_the_vae_prior():
    body = load_body()
    marks = LayoutLandmarks(body, load_layout("cmu41_anatomical", body))
    rng = np.random.default_rng(6)
    pose = np.zeros((3, 24, 3))
    pose[:, BODY_JOINTS] = rng.normal(0, 0.25, (3, 21, 3))
    pose[:, 0] = rng.normal(0, 0.8, (3, 3))
    trans, betas = rng.normal(0, 0.4, (3, 3)), rng.normal(0, 1, (3, body.num_betas))
    targets = marks(betas, pose, trans)
    prior = to_numpy_prior(_perturbed_model().double())
    fit = BodyFitter(marks, prior, FitOptions(prior_weight=1e-3)).fit(targets, betas=betas)
    error = np.linalg.norm(body.forward(betas, fit.rot_local, fit.trans).joints
                           - body.forward(betas, pose, trans).joints, axis=-1)
    assert error.max() < 0.005, error.max()
    # The prior pulls: a heavy weight moves the fit towards the encoder's origin (|z| shrinks).
    heavy = BodyFitter(marks, prior, FitOptions(prior_weight=10.0)).fit(targets, betas=betas)
    light_z = prior.energy(prior.body_pose(fit.pose))
    heavy_z = prior.energy(prior.body_pose(heavy.pose))
    assert np.all(heavy_z < light_z)


def test_fid_and_diversity_sanity():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(500, 8))
    assert abs(frechet_distance(a, a)) < 1e-8
    shift = np.full(8, 0.5)
    assert frechet_distance(a, a + shift) == pytest.approx((shift ** 2).sum(), rel=1e-6)
    assert frechet_distance(a, 2 * a) > 0.5
    assert diversity(a) == pytest.approx(4.0, rel=0.1)  # E|x - y| for N(0, I_8) ~ sqrt(2 * 8)
    assert diversity(np.zeros((10, 8))) == 0.0
    poses = _pose_set(rng, 40).astype(np.float64)
    features = pose_features(poses, load_body())
    assert features.shape == (40, 32)
    np.testing.assert_allclose(pose_features(poses, load_body()), features)  # fixed projection
    assert frechet_distance(features, pose_features(poses + 0.3, load_body())) > 1e-3
