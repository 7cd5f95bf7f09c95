import numpy as np

from noisetail_addon.core.fit.jacobians import LandmarkJacobian, subtree_matrix, update_local_rotations
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker
from noisetail_addon.core.rotations import axis_angle_to_matrix

from synthetic_body import NUM_BETAS, random_pose, synthetic_body


def test_subtree_matrix():
    body = synthetic_body()
    sub = subtree_matrix(body.parents)
    assert sub[0].all()  # everything hangs off the pelvis
    assert sub[16, 20] and sub[16, 22] and not sub[16, 17]  # left shoulder holds left wrist/hand only


def test_landmark_jacobian_matches_finite_differences():
    body = synthetic_body(with_posedirs=False)
    rng = np.random.default_rng(0)
    layout = Layout("t", "synthetic", [LayoutMarker(f"M{i}", int(v), 0.012, (0.004, -0.003, 0.002))
                                       for i, v in enumerate([2, 31, 64, 97, 122, 140])],
                    ["pelvis", "left_knee", "right_wrist", "head"])
    marks = LayoutLandmarks(body, layout)
    jac_fn = LandmarkJacobian(marks)
    betas = rng.normal(size=NUM_BETAS)
    rot_local = axis_angle_to_matrix(random_pose(rng, 2, 0.5))
    trans = rng.normal(size=(2, 3))
    result = marks.compute(betas, rot_local, trans)
    analytic = jac_fn(result, betas)
    eps = 1e-6
    numeric = np.zeros_like(analytic)
    for p in range(jac_fn.num_params):
        delta = np.zeros((2, jac_fn.num_params))
        delta[:, p] = eps
        omega = delta[:, :72].reshape(2, 24, 3)
        plus = marks(betas, update_local_rotations(body, rot_local, result.body.rotations, omega), trans + delta[:, 72:])
        minus = marks(betas, update_local_rotations(body, rot_local, result.body.rotations, -omega), trans - delta[:, 72:])
        numeric[..., p] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)
