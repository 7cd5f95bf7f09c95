import numpy as np

from noisetail_addon.core.fit.frame_lm import PoseFitOptions, fit_poses
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker

from synthetic_body import NUM_BETAS, random_pose, synthetic_body


def _dense_layout(joints):
    # Three markers per joint's octahedron: enough to pin every segment's rotation.
    ids = [6 * j + k for j in range(24) for k in (0, 2, 4)]
    return Layout("dense", "synthetic", [LayoutMarker(f"M{v}", v, 0.01) for v in ids], joints)


def _problem(seed, batch=8, scale=0.2):
    body = synthetic_body(with_posedirs=False)
    rng = np.random.default_rng(seed)
    marks = LayoutLandmarks(body, _dense_layout(["pelvis", "left_wrist", "right_ankle"]))
    betas = rng.normal(size=NUM_BETAS)
    pose, trans = random_pose(rng, batch, scale), rng.normal(0, 0.5, (batch, 3))
    return body, marks, betas, pose, trans


def test_fit_poses_recovers_known_parameters():
    body, marks, betas, pose, trans = _problem(11)
    targets = marks(betas, pose, trans)
    fit = fit_poses(marks, targets, betas, options=PoseFitOptions(iterations=100, pose_prior_weight=1e-5))
    true_joints = body.forward(betas, pose, trans).joints
    fitted_joints = body.forward(betas, fit.rot_local, fit.trans).joints
    assert np.abs(fitted_joints - true_joints).max() < 1e-4
    assert np.nanmax(fit.residuals) < 1e-4


def test_fit_poses_ignores_missing_targets():
    body, marks, betas, pose, trans = _problem(12)
    targets = marks(betas, pose, trans)
    targets[:, 5] = np.nan  # one marker never seen
    targets[3, 40:] = 1e3  # garbage that is then hidden: must not leak into the fit
    targets[3, 40:] = np.nan
    fit = fit_poses(marks, targets, betas, options=PoseFitOptions(iterations=100, pose_prior_weight=1e-5))
    assert np.isnan(fit.residuals[:, 5]).all()
    assert np.nanmedian(fit.residuals) < 1e-4
