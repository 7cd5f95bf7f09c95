"""The pose prior: GMM fitting (training/prior/gmm.py), file round trip, mirroring, the latent view;
the shipped priors (Gaussian mixture and the RVPoser VAE, core/fit/vae_prior.py) load without torch."""

import numpy as np
import pytest

from noisetail_addon.core.body import SMPL_JOINT_NAMES
from noisetail_addon.core.fit.prior import DEFAULT_PRIOR_FILE, GaussianPosePrior, load_pose_prior
from noisetail_addon.core.fit.vae_prior import VAEPosePrior
from training.prior.gmm import fit_gmm, mean_log_likelihood, mirror_poses


def test_gmm_fit_save_load_and_latent_view(tmp_path):
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 0.5, (2, 63))
    x = np.concatenate([c + rng.normal(0, 0.05, (400, 63)) for c in centres])
    weights, means, covs = fit_gmm(x, 2, rng)
    assert min(np.linalg.norm(means[:, None] - centres[None], axis=-1).min(0)) < 0.05
    assert mean_log_likelihood(x, weights, means, covs) > mean_log_likelihood(x, *fit_gmm(x, 1, rng))
    prior = GaussianPosePrior(means, covs, weights)
    prior.save(tmp_path / "p.npz")
    again = GaussianPosePrior.load(tmp_path / "p.npz")
    np.testing.assert_allclose(again.means, prior.means, atol=1e-6)
    np.testing.assert_allclose(again.precisions, prior.precisions, rtol=1e-3)
    theta = x[:5]
    z, component = again.encode(theta)
    np.testing.assert_allclose(again.decode(z, component), theta, atol=1e-4)
    assert set(component.tolist()) <= {0, 1}


def test_mirror_is_an_involution_and_swaps_sides():
    poses = np.random.default_rng(1).normal(size=(3, 24, 3))
    back = mirror_poses(mirror_poses(poses))
    np.testing.assert_allclose(back, poses)
    mirrored = mirror_poses(poses)
    left, right = SMPL_JOINT_NAMES.index("left_elbow"), SMPL_JOINT_NAMES.index("right_elbow")
    np.testing.assert_allclose(mirrored[:, right], poses[:, left] * [1, -1, -1])


def test_shipped_prior_loads_or_falls_back():
    prior = load_pose_prior()
    assert prior.dim == 63 and list(prior.joints) == list(range(1, 22))
    if DEFAULT_PRIOR_FILE.exists():
        assert "mocap.cs.cmu.edu" in prior.notice  # trained on CMU motion: the acknowledgement travels
    assert load_pose_prior("isotropic").num_components == 1


def test_gaussian_prior_ignores_the_pose_argument():
    prior = GaussianPosePrior(np.zeros((2, 63)), np.stack([np.eye(63) * 0.2, np.eye(63) * 0.1]), [0.6, 0.4])
    theta = np.random.default_rng(8).normal(0, 0.3, (4, 63))
    component = prior.select(theta)
    z = prior.residual(theta, component)
    np.testing.assert_array_equal(prior.gradient_direction(z, component, theta), prior.gradient_direction(z, component))
    np.testing.assert_array_equal(prior.precision_blocks(component, theta), prior.precision_blocks(component))


def test_shipped_vae_prior_loads_with_its_notice():
    from noisetail_addon.core.fit.vae_prior import DEFAULT_VAE_PRIOR_FILE

    if not DEFAULT_VAE_PRIOR_FILE.exists():
        pytest.skip("no shipped VAE prior")
    prior = load_pose_prior(DEFAULT_VAE_PRIOR_FILE)
    assert isinstance(prior, VAEPosePrior) and prior.latent_dim == 32 and list(prior.joints) == list(range(1, 22))
    assert "mocap.cs.cmu.edu" in prior.notice and "EIA-0196217" in prior.notice
    assert prior.decode(np.zeros((1, 32))).shape == (1, 63)


def test_shipped_priors_load_by_name():
    assert isinstance(load_pose_prior("rvposer"), VAEPosePrior)
    assert isinstance(load_pose_prior("pose_gmm"), GaussianPosePrior)
