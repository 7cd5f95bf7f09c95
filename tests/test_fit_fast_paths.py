"""The fitters' fast paths give the numbers of the plain ones, bit for bit (issue 22, speed):
LAPACK called directly in ``solve_spd``, the Levenberg-Marquardt loops carrying each frame's
evaluation instead of running the forward pass again at a pose already evaluated, and a fit's
own forward pass at its solution standing in for another."""

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from noisetail_addon.core.fit.landmark_rows import merge_rows, take_rows
from noisetail_addon.core.fit.linsolve import solve_spd
from noisetail_addon.core.fit.noise_aware import BodyFitter, FitOptions, _Problem, _State
from noisetail_addon.core.fit.prior import GaussianPosePrior
from noisetail_addon.core.layouts import Layout, LayoutLandmarks, LayoutMarker

from synthetic_body import NUM_BETAS, random_pose, synthetic_body


def _reference_solve_spd(matrices, rhs):
    """What ``solve_spd`` did through SciPy's wrappers."""
    n = matrices.shape[-1]
    a = matrices.reshape(-1, n, n)
    b = rhs.reshape(len(a), n, -1)
    out = np.empty_like(b)
    for i in range(len(a)):
        try:
            out[i] = cho_solve(cho_factor(a[i], check_finite=False), b[i], check_finite=False)
        except (LinAlgError, ValueError):
            out[i] = np.linalg.lstsq(a[i], b[i], rcond=None)[0]
    return out.reshape(rhs.shape)


def test_solve_spd_equals_scipys_cholesky_with_its_fallback():
    rng = np.random.default_rng(0)
    for size, columns, batch in [(75, None, 12), (75, 17, 6), (91, None, 3), (16, None, 1), (6, 3, 9)]:
        m = rng.normal(size=(batch, size, size))
        a = m @ np.swapaxes(m, 1, 2) + 1e-3 * np.eye(size)
        a[0] = -np.eye(size)  # not positive definite: the general solve
        if batch > 2:
            a[1] = 0.0
            a[1, 0, 0] = 1.0  # singular
        b = rng.normal(size=(batch, size) if columns is None else (batch, size, columns))
        np.testing.assert_array_equal(solve_spd(a, b), _reference_solve_spd(a, b))


def _landmarks(seed=3):
    body = synthetic_body(with_posedirs=True)
    ids = [6 * j + k for j in range(24) for k in (0, 2, 4)]
    layout = Layout("dense", "synthetic", [LayoutMarker(f"M{v}", v, 0.01) for v in ids],
                    ["pelvis", "left_wrist", "right_ankle"])
    return body, LayoutLandmarks(body, layout), np.random.default_rng(seed)


def test_a_forward_passs_rows_do_not_depend_on_their_batch():
    """What carrying evaluations rests on (``fit_poses`` and the noise-aware LM keep each frame's
    evaluation at its current pose instead of evaluating it again): rows taken from one pass and
    merged with another's are the pass at the merged poses."""
    body, marks, rng = _landmarks()
    betas = rng.normal(size=NUM_BETAS)
    pose_a, pose_b = random_pose(rng, 9, 0.3), random_pose(rng, 9, 0.3)
    trans_a, trans_b = rng.normal(0, 0.5, (9, 3)), rng.normal(0, 0.5, (9, 3))
    rows = np.array([0, 2, 3, 5, 8])
    use_b = rng.random(len(rows)) < 0.5
    merged = merge_rows(take_rows(marks.compute(betas, pose_a, trans_a), rows),
                        marks.compute(betas, pose_b[rows], trans_b[rows]), use_b)
    pose = np.where(use_b[:, None, None], pose_b[rows], pose_a[rows])
    trans = np.where(use_b[:, None], trans_b[rows], trans_a[rows])
    fresh = marks.compute(betas, pose, trans)
    for name in ("landmarks", "markers", "joints", "normals"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(fresh, name))
    for name in ("joints", "vertices", "rotations", "skinning"):
        np.testing.assert_array_equal(getattr(merged.body, name), getattr(fresh.body, name))


def test_a_fit_reports_its_own_forward_pass_and_energy():
    """``FrameFit.landmarks`` is the body at the fitted pose, and its energy is a fresh
    evaluation's, though both come from the last LM evaluation (its sigma update then only
    changes the energy's data term)."""
    body, marks, rng = _landmarks(7)
    prior = GaussianPosePrior(rng.normal(0, 0.1, (2, 63)), np.stack([np.eye(63) * 0.2, np.eye(63) * 0.1]), [0.6, 0.4])
    options = FitOptions(stage1_iterations=3, stage2_iterations=3)
    fitter = BodyFitter(marks, prior, options)
    betas = rng.normal(size=NUM_BETAS)
    pose, trans = random_pose(rng, 5, 0.3), rng.normal(0, 0.5, (5, 3))
    targets = marks(betas, pose, trans) + rng.normal(0, 0.01, (5, marks.num_landmarks, 3))
    targets[1, 3:9] = np.nan
    fit = fitter.fit(targets, betas=betas)
    np.testing.assert_array_equal(fit.landmarks, marks(betas, fit.rot_local, fit.trans))
    problem = _Problem(fitter, np.asarray(targets, dtype=np.float64), None, options, None, None)
    state = _State(fit.rot_local, fit.trans, fit.betas, np.where(problem.active, fit.sigma, np.nan),
                   np.zeros(5, dtype=np.int64), np.zeros(5))
    np.testing.assert_array_equal(problem.evaluate(np.arange(5), state).total, fit.energy)
