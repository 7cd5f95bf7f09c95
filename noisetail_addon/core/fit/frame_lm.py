"""Per-frame pose fitting by Levenberg-Marquardt, vectorised over frames.

Given a shape and target landmarks (NaN where missing), find each frame's joint rotations and
root translation. Every frame is an independent 75-parameter least-squares problem; they are
solved side by side (one batched 75x75 solve per iteration), each with its own damping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .linsolve import solve_spd
from ..layouts.landmarks import LayoutLandmarks
from ..rotations import matrix_to_axis_angle
from .jacobians import LandmarkJacobian, update_local_rotations
from .landmark_rows import merge_rows, row_where, take_rows


@dataclass
class PoseFitOptions:
    iterations: int = 25
    # Weight (per metre of landmark error, i.e. 1/σ) of the pull of each non-root joint angle toward
    # rest: keeps joints that no marker constrains (e.g. hand roll) still.
    pose_prior_weight: float = 0.02
    initial_damping: float = 1e-3
    damping_up: float = 4.0
    damping_down: float = 3.0
    # A frame is done when an accepted step improves its cost by less than this fraction, or when
    # its damping passes max_damping (no step helps any more).
    relative_tolerance: float = 1e-6
    max_damping: float = 1e8
    # "sparse" (sparse_jacobian, the same numbers ~16x faster) or "dense" (jacobians.LandmarkJacobian:
    # the plain-LM baseline that training/fit_compare.py --timing measures the fitter against).
    jacobian: str = "sparse"


@dataclass
class PoseFitResult:
    rot_local: np.ndarray  # (B, J, 3, 3)
    trans: np.ndarray  # (B, 3)
    residuals: np.ndarray  # (B, L) landmark error norms in metres (NaN where no target)
    iterations: int

    @property
    def pose(self) -> np.ndarray:
        """(B, J, 3) axis-angle."""
        return matrix_to_axis_angle(self.rot_local)


def rigid_align(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Kabsch, batched: R (B,3,3), t (B,3) minimising sum w |R s + t - x|^2."""
    w = weights / np.maximum(weights.sum(-1, keepdims=True), 1e-12)
    mu_s = np.einsum("bl,blc->bc", w, source)
    mu_t = np.einsum("bl,blc->bc", w, target)
    cov = np.einsum("bl,bli,blj->bij", w, target - mu_t[:, None], source - mu_s[:, None])
    u, _, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    d = np.ones((len(cov), 3))
    d[:, 2] = sign
    rot = u @ (d[..., None] * vt)
    return rot, mu_t - np.einsum("bij,bj->bi", rot, mu_s)


def initial_root_alignment(landmarks: LayoutLandmarks, targets: np.ndarray, betas=None):
    """Rest-pose body rigidly aligned to each frame's visible landmarks: (rot_local, trans)."""
    batch = targets.shape[0]
    body = landmarks.body
    rest = landmarks(betas)[0]  # (L, 3) at zero pose, zero translation
    visible = np.isfinite(targets).all(-1)
    filled = np.where(visible[..., None], targets, 0.0)
    rot, t = rigid_align(np.broadcast_to(rest, targets.shape), filled, visible.astype(float))
    pelvis = body.rest_joints(betas)[0, 0]
    rot_local = np.broadcast_to(np.eye(3), (batch, body.num_joints, 3, 3)).copy()
    rot_local[:, 0] = rot
    # The root rotates about the pelvis: x -> R (x - pelvis) + pelvis + trans.
    trans = t + np.einsum("bij,j->bi", rot, pelvis) - pelvis
    return rot_local, trans


def fit_poses(landmarks: LayoutLandmarks, targets: np.ndarray, betas=None, rot_local=None, trans=None,
              weights: np.ndarray | None = None, options: PoseFitOptions | None = None) -> PoseFitResult:
    """Fit rotations and translation per frame to ``targets`` (B, L, 3) (NaN = missing).

    ``weights`` (B, L) scale each landmark's residual (e.g. 1/σ, or 0 to ignore it)."""
    options = options or PoseFitOptions()
    body = landmarks.body
    batch, num_landmarks = targets.shape[:2]
    num_joints = body.num_joints
    if rot_local is None or trans is None:
        rot_local, trans = initial_root_alignment(landmarks, targets, betas)
    rot_local, trans = np.array(rot_local, dtype=np.float64), np.array(trans, dtype=np.float64)
    visible = np.isfinite(targets).all(-1)
    w = visible.astype(np.float64) if weights is None else np.where(visible, weights, 0.0)
    filled = np.where(visible[..., None], targets, 0.0)
    if options.jacobian not in ("sparse", "dense"):
        raise ValueError(f"PoseFitOptions.jacobian must be 'sparse' or 'dense', got {options.jacobian!r}")
    # The LayoutLandmarks passed in keeps its sparse Jacobian between calls (the calibrator's rounds).
    fast = landmarks
    jac_fn = fast.pose_jacobian if options.jacobian == "sparse" else LandmarkJacobian(fast)
    prior = options.pose_prior_weight

    per_frame_betas = betas is not None and np.ndim(betas) == 2 and np.shape(betas)[0] == batch

    def evaluate(rows, rot, tr):
        """Landmarks, weighted residuals, joint angles and cost for the frames ``rows``."""
        result = landmarks.compute(betas[rows] if per_frame_betas else betas, rot, tr)
        diff = (result.landmarks - filled[rows]) * w[rows][..., None]
        angles = matrix_to_axis_angle(rot[:, 1:])
        cost = (diff ** 2).sum((1, 2)) + prior ** 2 * (angles ** 2).sum((1, 2))
        return result, diff, angles, cost

    everything = np.arange(batch)
    # The evaluation at each frame's current pose, for the frames still improving (``rows``):
    # a step's trial evaluation where it was accepted, the one before where not.
    rows = everything
    result, diff, angles, cost = evaluate(everything, rot_local, trans)
    damping = np.full(batch, options.initial_damping)
    done = np.zeros(batch, dtype=bool)
    num_params = jac_fn.num_params
    eye = np.eye(num_params)
    iteration = 0
    for iteration in range(1, options.iterations + 1):
        keep = np.flatnonzero(~done[rows])  # frames still improving: converged ones cost nothing
        if len(keep) < len(rows):
            rows, result, diff, angles = rows[keep], take_rows(result, keep), diff[keep], angles[keep]
        count = len(rows)
        jac = jac_fn(result, betas[rows] if per_frame_betas else betas) * w[rows][..., None, None]
        jac = jac.reshape(count, 3 * num_landmarks, num_params)
        jac_t = np.swapaxes(jac, 1, 2)
        hessian = np.matmul(jac_t, jac)
        gradient = np.matmul(jac_t, diff.reshape(count, -1, 1))[..., 0]
        # Prior residual prior * angle_j with d angle_j / d omega_j ~ P_j^T (parent world rotation).
        parent_world = result.body.rotations[:, body.parents[1:]]
        prior_jac = prior * np.swapaxes(parent_world, -1, -2)  # (n, J-1, 3, 3)
        for j in range(1, num_joints):
            block = slice(3 * j, 3 * j + 3)
            pj = prior_jac[:, j - 1]
            hessian[:, block, block] += np.swapaxes(pj, -1, -2) @ pj
            gradient[:, block] += np.einsum("bji,bj->bi", pj, prior * angles[:, j - 1])
        diag = np.einsum("bii->bi", hessian)
        damped = hessian + (damping[rows, None] * (diag + 1e-9))[..., None] * eye
        step = -solve_spd(damped, gradient)
        omega = step[:, :3 * num_joints].reshape(count, num_joints, 3)
        new_rot = update_local_rotations(body, rot_local[rows], result.body.rotations, omega)
        new_trans = trans[rows] + step[:, 3 * num_joints:]
        trial, trial_diff, trial_angles, new_cost = evaluate(rows, new_rot, new_trans)
        better = new_cost < cost[rows]
        result, diff, angles = (merge_rows(result, trial, better), row_where(better, diff, trial_diff),
                                row_where(better, angles, trial_angles))
        improvement = (cost[rows] - new_cost) / np.maximum(cost[rows], 1e-300)
        accepted = rows[better]
        rot_local[accepted], trans[accepted], cost[accepted] = new_rot[better], new_trans[better], new_cost[better]
        damping[rows] = np.where(better, damping[rows] / options.damping_down, damping[rows] * options.damping_up)
        done[rows] |= (better & (improvement < options.relative_tolerance)) | (damping[rows] > options.max_damping)
        if done.all():
            break
    result = landmarks.compute(betas, rot_local, trans)
    errors = np.linalg.norm(result.landmarks - filled, axis=-1)
    return PoseFitResult(rot_local, trans, np.where(visible, errors, np.nan), iteration)

