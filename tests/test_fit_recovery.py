"""The noise-aware fitter on the free body: recovery of known parameters, robustness to outliers,
LM vs L-BFGS agreement, the take fitter and the pose prior."""

import numpy as np
import pytest

from noisetail_addon.core.body import load_body
from noisetail_addon.core.fit.noise_aware import BodyFitter, FitOptions
from noisetail_addon.core.fit.prior import GaussianPosePrior, load_pose_prior
from noisetail_addon.core.fit.synthetic import model_noise, replace_with_outliers, smooth_motion
from noisetail_addon.core.fit.take_fit import STATUS_CANCELLED, TakeFitOptions, fit_take
from noisetail_addon.core.layouts import LayoutLandmarks, load_layout


@pytest.fixture(scope="module")
def free_body():
    body = load_body()
    marks = LayoutLandmarks(body, load_layout("cmu41_anatomical", body))
    return body, marks


def _frames(body, rng, count, scale=0.25):
    prior = GaussianPosePrior.isotropic(scale)
    pose = np.zeros((count, 24, 3))
    pose[:, prior.joints] = prior.sample(count, rng).reshape(count, -1, 3)
    pose[:, 0] = rng.normal(0, 0.8, (count, 3))
    return pose, rng.normal(0, 0.4, (count, 3)), rng.normal(0, 1, (count, body.num_betas))


def _joint_error(body, fit, betas, pose, trans):
    return np.linalg.norm(body.forward(fit.betas, fit.rot_local, fit.trans).joints
                          - body.forward(betas, pose, trans).joints, axis=-1)


def test_recovers_known_parameters_from_clean_landmarks(free_body):
    body, marks = free_body
    rng = np.random.default_rng(0)
    pose, trans, betas = _frames(body, rng, 6)
    fitter = BodyFitter(marks, load_pose_prior(), FitOptions())
    targets = marks(betas, pose, trans)
    fit = fitter.fit(targets, betas=betas)  # pose and translation, cold (rigid alignment of the rest pose)
    assert _joint_error(body, fit, betas, pose, trans).max() < 0.005
    fit = fitter.fit(targets)  # shape too, from each frame alone
    error = _joint_error(body, fit, betas, pose, trans)
    assert error.mean() < 0.002 and error.max() < 0.01
    assert np.nanmedian(fit.residuals) < 0.002


def test_shared_shape_recovered_over_frames(free_body):
    body, marks = free_body
    rng = np.random.default_rng(1)
    pose, trans, _ = _frames(body, rng, 8)
    betas = rng.normal(0, 1, body.num_betas)
    fitter = BodyFitter(marks, load_pose_prior(), FitOptions(stage1_iterations=30, stage2_iterations=10))
    shape, fit = fitter.fit_shared_shape(marks(betas, pose, trans), rounds=2)
    assert _joint_error(body, fit, np.broadcast_to(betas, (8, len(betas))), pose, trans).max() < 0.005


def test_noise_aware_beats_plain_with_30_percent_outliers(free_body):
    body, marks = free_body
    rng = np.random.default_rng(2)
    pose, trans, betas = _frames(body, rng, 10)
    clean = marks(betas, pose, trans)
    noisy, _, _ = model_noise(clean, rng, sigma_range=(0.002, 0.006), outlier_prob=0.0, num_markers=41)
    noisy, _ = replace_with_outliers(noisy, 0.3, rng)
    errors = {}
    for method in ("plain", "noise_aware"):
        fit = BodyFitter(marks, load_pose_prior(), FitOptions(method=method)).fit(noisy, betas=betas)
        errors[method] = np.sqrt((_joint_error(body, fit, betas, pose, trans) ** 2).mean(1))  # per frame
    assert errors["noise_aware"].mean() < 0.5 * errors["plain"].mean(), errors
    assert np.median(errors["noise_aware"]) < 0.015 < np.median(errors["plain"]), errors


def test_lm_and_lbfgs_reach_the_same_energy(free_body):
    body, marks = free_body
    rng = np.random.default_rng(3)
    pose, trans, betas = _frames(body, rng, 2, scale=0.15)
    noisy, _, _ = model_noise(marks(betas, pose, trans), rng, num_markers=41)
    prior = load_pose_prior()
    base = FitOptions(method="noise_aware", sigma_floor_relative=0.0, stage1_iterations=30, stage2_iterations=30)
    lm = BodyFitter(marks, prior, base).fit(noisy, betas=betas)
    lbfgs_options = FitOptions(**{**base.__dict__, "solver": "lbfgs", "lbfgs_chunk": 1, "lbfgs_iterations": 300})
    # Stage 2 by L-BFGS-B (sigma a bounded variable) from LM's solution finds (almost) nothing lower:
    # LM-IRLS stopped at a minimum of the same energy.
    lbfgs = BodyFitter(marks, prior, lbfgs_options).fit(noisy, betas=betas, init=(lm.rot_local, lm.trans), stages=(2,))
    assert np.all(lbfgs.energy > lm.energy - 0.01 * np.abs(lm.energy))
    assert np.median(_joint_error(body, lbfgs, betas, *(lm.pose, lm.trans))) < 0.003
    # Both stages by L-BFGS from the same cold start land close to LM's fit.
    cold = BodyFitter(marks, prior, lbfgs_options).fit(noisy, betas=betas)
    assert np.all(cold.energy < lm.energy + 0.05 * np.abs(lm.energy))


def test_fit_take_tracks_a_synthetic_take_and_cancels(free_body):
    body, marks = free_body
    rng = np.random.default_rng(4)
    prior = load_pose_prior()
    poses, trans = smooth_motion(GaussianPosePrior.isotropic(0.3), 90, 60.0, rng, pose_scale=0.5)
    betas = rng.normal(0, 1, body.num_betas)
    noisy, _, _ = model_noise(marks(betas, poses, trans), rng, sigma_range=(0.001, 0.004), outlier_prob=0.02,
                              num_markers=41)
    noisy[10] = np.nan  # a frame with nothing
    fitter = BodyFitter(marks, prior, FitOptions())
    options = TakeFitOptions(shape_frames=12, min_lane_frames=30, cold_stage1=25, cold_stage2=10)
    fit = fit_take(fitter, noisy, options=options)
    assert fit.status[10] == "too_few_landmarks" and fit.solved.sum() == 89
    err = np.linalg.norm(body.forward(fit.betas, fit.rot_local, fit.trans).joints
                         - body.forward(betas, poses, trans).joints, axis=-1)[fit.solved]
    assert np.median(err) < 0.012

    class StopAfterFirst:
        def __init__(self):
            self.calls = 0

        def is_set(self):
            return self.calls > 0

    stop = StopAfterFirst()

    def progress(done, total):
        stop.calls += 1

    partial = fit_take(fitter, noisy, options=options, progress=progress, cancel=stop)
    assert 0 < partial.solved.sum() < 89
    assert (partial.status == STATUS_CANCELLED).sum() == 89 - partial.solved.sum()
