"""Exactness of the fitter's derivatives: sparse/normal-equation Jacobians, shape Jacobian,
SO(3) Jacobians, Barron's loss and the L-BFGS energy gradient, all against finite differences."""

import numpy as np
import pytest

from noisetail_addon.core.fit.jacobians import LandmarkJacobian
from noisetail_addon.core.fit.noise_aware import BodyFitter, FitOptions, _Problem, _State
from noisetail_addon.core.fit.prior import GaussianPosePrior
from noisetail_addon.core.fit.robust import barron
from noisetail_addon.core.fit.so3 import left_jacobian, left_jacobian_inverse
from noisetail_addon.core.fit.sparse_jacobian import ShapeJacobian, SparseLandmarkJacobian
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker
from noisetail_addon.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

from synthetic_body import NUM_BETAS, random_pose, synthetic_body


def _landmarks(with_posedirs=False):
    body = synthetic_body(with_posedirs=with_posedirs)
    markers = [LayoutMarker(f"M{i}", int(v), 0.012, (0.004, -0.003, 0.002)) for i, v in
               enumerate([2, 31, 64, 97, 122, 140, 7, 50, 77])]
    layout = Layout("t", "synthetic", markers, ["pelvis", "left_knee", "right_wrist", "head", "left_hand"])
    return body, LayoutLandmarks(body, layout)


def test_landmark_forward_matches_the_full_mesh_and_its_shape_cache_follows_the_shape():
    """The support-only forward (cached shaped support, one BLAS skinning product) puts the markers'
    vertices where the full-mesh forward puts them; switching shapes never reuses a stale cache."""
    for posedirs in (False, True):
        body, marks = _landmarks(posedirs)
        rng = np.random.default_rng(1)
        pose, trans = random_pose(rng, 3, 0.5), rng.normal(size=(3, 3))
        shapes = [rng.normal(size=NUM_BETAS), rng.normal(size=NUM_BETAS)]
        for betas in (shapes[0], shapes[1], shapes[0], np.stack([shapes[0], shapes[1], shapes[0]])):
            result = marks.compute(betas, pose, trans)
            full = body.forward(betas, pose, trans, vertex_ids="all")
            np.testing.assert_allclose(result.body.vertices, full.vertices[:, marks.support_vertices], atol=1e-12)
            surface = result.markers - marks.distances[None, :, None] * result.normals
            offsets = np.einsum("bmrc,mc->bmr", np.einsum("mj,bjrc->bmrc", body.weights[marks.marker_vertices],
                                                          full.skinning[..., :3]), marks.offsets)
            np.testing.assert_allclose(surface - offsets, full.vertices[:, marks.marker_vertices], atol=1e-12)


def test_sparse_jacobian_equals_dense_and_normal_equations():
    body, marks = _landmarks()
    rng = np.random.default_rng(2)
    for betas in (rng.normal(size=NUM_BETAS), rng.normal(size=(3, NUM_BETAS))):
        pose, trans = random_pose(rng, 3, 0.6), rng.normal(size=(3, 3))
        result = marks.compute(betas, pose, trans)
        sparse_jac = SparseLandmarkJacobian(marks)
        dense = LandmarkJacobian(marks)(result, betas)
        np.testing.assert_allclose(sparse_jac(result, betas), dense, atol=1e-12)
        shape = ShapeJacobian(marks)(result, betas)
        full = np.concatenate([dense, shape], axis=-1).reshape(3, -1, dense.shape[-1] + NUM_BETAS)
        weights = rng.uniform(0, 2, (3, marks.layout.num_landmarks))
        gvec = rng.normal(size=(3, marks.layout.num_landmarks, 3))
        hessian, gradient = sparse_jac.normal_equations(result, betas, weights, gvec, shape)
        w3 = np.repeat(weights, 3, axis=1)
        np.testing.assert_allclose(hessian, np.einsum("bip,bi,biq->bpq", full, w3, full), atol=1e-10)
        np.testing.assert_allclose(gradient, np.einsum("bip,bi->bp", full, gvec.reshape(3, -1)), atol=1e-10)


def test_shape_jacobian_matches_finite_differences():
    body, marks = _landmarks()
    rng = np.random.default_rng(3)
    betas, pose, trans = rng.normal(size=NUM_BETAS), random_pose(rng, 2, 0.5), rng.normal(size=(2, 3))
    analytic = ShapeJacobian(marks)(marks.compute(betas, pose, trans), betas)
    eps = 1e-6
    numeric = np.stack([(marks(betas + eps * e, pose, trans) - marks(betas - eps * e, pose, trans)) / (2 * eps)
                        for e in np.eye(NUM_BETAS)], axis=-1)
    np.testing.assert_allclose(analytic, numeric, atol=1e-7)


def test_so3_left_jacobian_and_inverse():
    rng = np.random.default_rng(4)
    a = rng.normal(0, 1.0, (5, 3))
    a[0] = 1e-7  # the series branch
    eps = 1e-6
    base = axis_angle_to_matrix(a)
    for k in range(3):
        da = np.zeros(3)
        da[k] = eps
        moved = axis_angle_to_matrix(a + da) @ np.swapaxes(base, -1, -2)  # = exp(J_l da)
        numeric = matrix_to_axis_angle(moved) / eps
        np.testing.assert_allclose(left_jacobian(a)[..., k], numeric, atol=1e-5)
    np.testing.assert_allclose(left_jacobian(a) @ left_jacobian_inverse(a), np.broadcast_to(np.eye(3), (5, 3, 3)),
                               atol=1e-9)


def test_barron_derivatives():
    x2 = np.array([0.0, 1e-6, 4e-4, 1e-2, 0.3])
    for alpha in (-7.0, -4.5, -2.0, 0.0, 1.0, 2.0, 3.5):
        rho, d_x2, d_alpha = barron(x2, alpha, 0.01)
        eps = 1e-7
        h = 1e-4 * np.maximum(x2, 1e-6)
        numeric_x2 = ((barron(x2 + h, alpha, 0.01)[0] - barron(x2 - h, alpha, 0.01)[0]) / (2 * h))[1:]
        np.testing.assert_allclose(d_x2[1:], numeric_x2, rtol=1e-4, atol=1e-6 * np.abs(numeric_x2).max())
        if abs(alpha) > 1e-3 and abs(alpha - 2) > 1e-3:
            numeric = (barron(x2, alpha + 1e-6, 0.01)[0] - barron(x2, alpha - 1e-6, 0.01)[0]) / 2e-6
            np.testing.assert_allclose(d_alpha, numeric, rtol=1e-4, atol=1e-8)
    # alpha = 2 is L2 / 2, alpha = 0 Cauchy
    np.testing.assert_allclose(barron(x2, 2.0, 0.01)[0], 0.5 * x2 / 1e-4, rtol=1e-3)
    np.testing.assert_allclose(barron(x2, 0.0, 0.01)[0], np.log(0.5 * x2 / 1e-4 + 1), rtol=1e-3, atol=1e-8)


@pytest.mark.parametrize("method", ["noise_aware", "barron", "plain"])
def test_lbfgs_energy_gradient_matches_finite_differences(method):
    body, marks = _landmarks()
    rng = np.random.default_rng(5)
    batch, num_landmarks = 2, marks.layout.num_landmarks
    pose, trans, betas = random_pose(rng, batch, 0.3), rng.normal(size=(batch, 3)), rng.normal(size=(batch, NUM_BETAS))
    targets = marks(betas, pose, trans) + rng.normal(0, 0.01, (batch, num_landmarks, 3))
    targets[0, 2] = np.nan
    prior = GaussianPosePrior(rng.normal(0, 0.1, (2, 63)), np.stack([np.eye(63) * 0.2, np.eye(63) * 0.1]), [0.6, 0.4])
    options = FitOptions(method=method, smooth_weight=0.2, hand_weight=0.5, prior_weight=0.3)
    fitter = BodyFitter(marks, prior, options)
    problem = _Problem(fitter, targets, None, options, None, marks(betas, pose + 0.01, trans))
    problem.shape_in_energy = True
    state = _State(axis_angle_to_matrix(pose), trans.copy(), betas.copy(), np.full((batch, num_landmarks), 0.01),
                   np.zeros(batch, int), np.full(batch, -4.5))
    slots = [("pose", 72), ("trans", 3), ("shape", NUM_BETAS)]
    slots += [("log_sigma", num_landmarks)] if method == "noise_aware" else []
    slots += [("alpha", 1)] if method == "barron" else []
    offsets = np.cumsum([0] + [s for _, s in slots])
    slot = {n: slice(offsets[i], offsets[i + 1]) for i, (n, _) in enumerate(slots)}
    x = np.zeros((batch, offsets[-1]))
    x[:, slot["pose"]] = (pose + rng.normal(0, 0.05, pose.shape)).reshape(batch, -1)
    x[:, slot["trans"]], x[:, slot["shape"]] = trans, betas
    if "log_sigma" in slot:
        x[:, slot["log_sigma"]] = np.log(rng.uniform(0.005, 0.03, (batch, num_landmarks)))
    if "alpha" in slot:
        x[:, slot["alpha"]] = -1.3
    rows = np.arange(batch)
    energy, grad = problem.energy_and_gradient(rows, state, x, slot, problem.active)
    eps = 1e-6
    numeric = np.zeros_like(grad)
    for k in range(x.shape[1]):
        step = np.zeros_like(x)
        step[:, k] = eps
        numeric[:, k] = (problem.energy_and_gradient(rows, state, x + step, slot, problem.active)[0]
                         - problem.energy_and_gradient(rows, state, x - step, slot, problem.active)[0]) / (2 * eps)
    assert np.abs(grad - numeric).max() <= 1e-5 * np.abs(numeric).max()
