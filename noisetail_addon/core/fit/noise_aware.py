"""The paper's noise-aware body fit and its baselines, frame-batched.

Objective (Albanis et al. 2023, "Noise-aware fitting"), per frame, over shape beta, pose theta,
translation T and one uncertainty sigma_i per landmark:

    E = sum_i |l~_i - l_i(beta, theta, T)|^2 / (2 sigma_i^2) + c log sigma_i
        + lambda_beta |beta|^2 + lambda_z |z(theta)|^2 (+ hands, + temporal smoothness)

with ``z`` the latent code of the pose prior (``prior.py``; c = 1 as in the paper). Staged as in
the paper: stage 1 over beta, theta, T with sigma fixed at its seed (model confidences, or
``sigma_init``); stage 2 with beta and T fixed, over theta and sigma. ``sigma_min`` floors sigma:
without it a landmark fitted exactly would send log sigma to -inf. For a fixed pose the optimal
sigma has the closed form sigma_i^2 = max(sigma_min^2, |r_i|^2 / c) (or the window mean of
|r_i|^2 when sigma is shared over ``groups`` of frames), which makes stage 2 an iteratively
re-weighted least squares: the profile loss is quadratic below sigma_min and logarithmic above,
so outliers lose their pull.

Methods behind the same interface (``FitOptions.method``):

* ``plain`` — MoSh-like: sigma fixed at its seed in both stages (least squares);
* ``barron`` — Barron's general robust loss on each landmark's residual norm, its shape alpha
  optimised per frame in [-7, 4] from -4.5 (the paper's supplement), scale = ``sigma_init``;
* ``noise_aware`` — ours.

Solvers: ``lm`` (default) — frame-batched Levenberg-Marquardt on the Gauss-Newton system built
from the exact sparse Jacobians, with sigma updated in closed form between steps; ``lbfgs`` —
scipy's L-BFGS-B on the same energy with analytic gradients (g = J^T dE/dl through the SO(3) left
Jacobian to axis-angle), sigma as a bounded variable (log sigma >= log sigma_min). Barron's stage
2 always uses L-BFGS-B (alpha is bounded). Both reach the same minima (tested); LM is ~10x faster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, sparse

from .linsolve import solve_spd
from .rowstats import row_nanmedian
from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle
from ..layouts.landmarks import LayoutLandmarks
from .frame_lm import rigid_align
from .landmark_rows import merge_rows, row_where, take_rows
from .jacobians import update_local_rotations
from .prior import GaussianPosePrior, load_pose_prior
from .robust import barron
from .so3 import left_jacobian, left_jacobian_inverse
from .vae_prior import VAEPosePrior

METHODS = ("plain", "barron", "noise_aware")
USES = ("markers", "joints", "both")
SOLVERS = ("lm", "lbfgs")
# Confidence below this counts as this (a zero confidence would give an infinite seed sigma).
MIN_CONFIDENCE = 0.05


@dataclass
class FitOptions:
    method: str = "noise_aware"
    use: str = "both"  # which landmarks enter the data term
    solver: str = "lm"
    sigma_init: float = 0.01  # m: seed sigma (plain's fixed sigma, Barron's scale)
    sigma_min: float = 0.003  # m: absolute floor of sigma
    # The floor also follows the data: at least this times the frame's (window's) median residual,
    # a robust noise scale, so that sigma neither collapses on clean landmarks nor stays below
    # the noise of a poor model (0 = the fixed floor alone).
    sigma_floor_relative: float = 1.5
    sigma_max: float = 1.0  # m
    sigma_log_weight: float = 1.0  # c in c log sigma (the paper: 1; a 3-D Gaussian: 3)
    shape_weight: float = 0.5  # lambda_beta (beta ~ N(0, I) gives 0.5)
    prior_weight: float = 0.01  # lambda_z on the prior's |z|^2 (tuned on the val benchset, fitted GMM prior)
    hand_weight: float = 2.0  # per rad^2 on joints outside the prior (the hands)
    smooth_weight: float = 0.0  # temporal term on landmark motion, relative to 1/sigma_init^2
    stage1_iterations: int = 25
    stage2_iterations: int = 25
    # The paper fixes T in stage 2 (False). T then keeps stage 1's least-squares error, which is
    # what outliers bias most: freeing it is NoiseTail's default (see training/fit_compare.py).
    stage2_translation: bool = True
    barron_alpha_init: float = -4.5
    barron_alpha_range: tuple[float, float] = (-7.0, 4.0)
    initial_damping: float = 1e-3
    damping_up: float = 4.0
    damping_down: float = 3.0
    relative_tolerance: float = 1e-7
    absolute_tolerance: float = 1e-9  # energy units: a step that gains less ends a frame's iterations
    max_damping: float = 1e8
    lbfgs_chunk: int = 16  # frames per L-BFGS problem
    lbfgs_iterations: int = 300

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got '{self.method}'")
        if self.use not in USES:
            raise ValueError(f"use must be one of {USES}, got '{self.use}'")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got '{self.solver}'")
        if not 0 < self.sigma_min <= self.sigma_init <= self.sigma_max:
            raise ValueError("need 0 < sigma_min <= sigma_init <= sigma_max")


@dataclass
class FrameFit:
    rot_local: np.ndarray  # (B, J, 3, 3)
    trans: np.ndarray  # (B, 3)
    betas: np.ndarray  # (B, S)
    sigma: np.ndarray  # (B, L) metres (NaN where the landmark is unused)
    residuals: np.ndarray  # (B, L) |l~ - l| metres (NaN where no target)
    energy: np.ndarray  # (B,) objective at the solution
    iterations: int
    alpha: np.ndarray | None = None  # (B,) Barron's shape
    landmarks: np.ndarray | None = None  # (B, L, 3) the fitted body's landmarks (its forward pass at the solution)

    @property
    def pose(self) -> np.ndarray:
        return matrix_to_axis_angle(self.rot_local)


@dataclass
class _State:
    rot: np.ndarray
    trans: np.ndarray
    betas: np.ndarray  # (B, S)
    sigma: np.ndarray  # (B, L)
    # (B,) prior component: the fitters leave it at zero and never read it, since every energy
    # evaluation selects the max-mixture component at its own pose (``_Problem.evaluate``,
    # ``energy_and_gradient``); selecting one for the state as well was work thrown away.
    component: np.ndarray
    alpha: np.ndarray  # (B,)

    def take(self, rows) -> "_State":
        return _State(self.rot[rows], self.trans[rows], self.betas[rows], self.sigma[rows], self.component[rows],
                      self.alpha[rows])


class BodyFitter:
    """Fits a body (via a layout's landmarks) to target landmarks with one of the methods above."""

    def __init__(self, landmarks, prior: GaussianPosePrior | VAEPosePrior | None = None,
                 options: FitOptions | None = None):
        self.fl: LayoutLandmarks = landmarks
        self.body = self.fl.body
        self.prior = prior if prior is not None else load_pose_prior()
        self.options = options or FitOptions()
        num_joints = self.body.num_joints
        self.prior_joints = self.prior.joints
        self.hand_joints = np.array([j for j in range(1, num_joints) if j not in set(self.prior_joints.tolist())],
                                    dtype=np.int64)
        num_markers = self.fl.num_markers
        is_marker = np.arange(self.fl.num_landmarks) < num_markers
        self.use_masks = {"markers": is_marker, "joints": ~is_marker, "both": np.ones_like(is_marker)}
        self.num_betas = self.body.num_betas

    # ------------------------------------------------------------------ public API
    def seed_sigma(self, confidences: np.ndarray | None, shape, options: FitOptions | None = None) -> np.ndarray:
        """Seed sigma per landmark: sigma_init / sqrt(confidence), clipped to [sigma_min, sigma_max]."""
        o = options or self.options
        if confidences is None:
            return np.full(shape, o.sigma_init)
        conf = np.clip(np.nan_to_num(np.asarray(confidences, dtype=np.float64), nan=MIN_CONFIDENCE), MIN_CONFIDENCE, 1.0)
        return np.clip(o.sigma_init / np.sqrt(conf), o.sigma_min, o.sigma_max)

    def initial_alignment(self, targets: np.ndarray, betas: np.ndarray, active: np.ndarray | None = None,
                          iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Rest-pose body rigidly aligned to each frame's landmarks, re-weighted (L1-like) so that
        outliers pull less: (rot_local (B, J, 3, 3), trans (B, 3))."""
        batch = targets.shape[0]
        visible = np.isfinite(targets).all(-1) if active is None else active
        rest = np.broadcast_to(self.fl(self._betas_arg(betas)), targets.shape)
        filled = np.where(visible[..., None], targets, 0.0)
        weights = visible.astype(np.float64)
        for _ in range(iterations):
            rot, t = rigid_align(rest, filled, weights)
            moved = np.einsum("bij,blj->bli", rot, rest) + t[:, None]
            error = np.linalg.norm(moved - filled, axis=-1)
            weights = visible / np.maximum(error, 0.02)
        pelvis = np.broadcast_to(self.body.rest_joints(self._betas_arg(betas))[:, 0], (batch, 3))
        rot_local = np.broadcast_to(np.eye(3), (batch, self.body.num_joints, 3, 3)).copy()
        rot_local[:, 0] = rot
        trans = t + np.einsum("bij,bj->bi", rot, pelvis) - pelvis
        return rot_local, trans

    def fit(self, targets: np.ndarray, confidences: np.ndarray | None = None, betas=None, init=None,
            groups: np.ndarray | None = None, previous_landmarks: np.ndarray | None = None,
            options: FitOptions | None = None, stages=(1, 2), sigma_seed: np.ndarray | None = None) -> FrameFit:
        """Fit B frames to ``targets`` (B, L, 3), NaN = missing.

        betas: None to estimate a shape per frame in stage 1, else (S,) / (B, S) held fixed.
        init: (rot_local (B, J, 3, 3), trans (B, 3)) warm start, else a robust rigid alignment.
        groups: (B,) ints: frames with the same id share one sigma per landmark (windows).
        previous_landmarks: (B, L, 3) the previous frame's fitted landmarks for the temporal term.
        confidences (B, L) in (0, 1] or sigma_seed (B, L) metres (e.g. a model's own sigma) seed sigma.
        """
        o = options or self.options
        targets = np.asarray(targets, dtype=np.float64)
        batch = targets.shape[0]
        problem = _Problem(self, targets, confidences, o, groups, previous_landmarks, sigma_seed)
        fit_shape = betas is None
        betas_arr = np.zeros((batch, self.num_betas)) if betas is None else np.broadcast_to(
            self.body._betas(betas), (batch, self.num_betas)).copy()
        if init is None:
            rot, trans = self.initial_alignment(targets, betas_arr, problem.active)
        else:
            rot, trans = np.array(init[0], dtype=np.float64), np.array(init[1], dtype=np.float64)
        state = _State(rot, trans, betas_arr, problem.sigma0.copy(), np.zeros(batch, dtype=np.int64),
                       np.full(batch, o.barron_alpha_init))
        iterations = 0
        if 1 in stages:
            free = {"pose", "trans"} | ({"shape"} if fit_shape else set())
            iterations += self._run(problem, state, free, sigma_free=False, alpha_free=False,
                                    iterations=o.stage1_iterations, options=o)
        if 2 in stages:
            free = {"pose"} | ({"trans"} if o.stage2_translation else set())
            iterations += self._run(problem, state, free, sigma_free=o.method == "noise_aware",
                                    alpha_free=o.method == "barron", iterations=o.stage2_iterations, options=o)
        return problem.finish(state, iterations)

    def fit_shared_shape(self, targets: np.ndarray, confidences: np.ndarray | None = None, rounds: int = 4,
                         options: FitOptions | None = None, init=None,
                         sigma_seed: np.ndarray | None = None) -> tuple[np.ndarray, FrameFit]:
        """One shape for all B frames (a take's spread of frames): stage 1 is a joint LM over every
        frame's pose and translation and the shared beta; for ``noise_aware`` stage 2 follows and
        the shape is re-estimated under the stage-2 sigmas (so outliers do not bend it), twice.
        Returns (betas (S,), fit)."""
        o = options or self.options
        targets = np.asarray(targets, dtype=np.float64)
        batch = targets.shape[0]
        problem = _Problem(self, targets, confidences, o, None, None, sigma_seed)
        betas = np.zeros(self.num_betas)
        rot, trans = self.initial_alignment(targets, betas, problem.active) if init is None else init
        state = _State(np.array(rot, dtype=np.float64), np.array(trans, dtype=np.float64),
                       np.zeros((batch, self.num_betas)), problem.sigma0.copy(), np.zeros(batch, dtype=np.int64),
                       np.full(batch, o.barron_alpha_init))
        self._shared_shape_lm(problem, state, o.stage1_iterations, o)
        if o.method == "noise_aware":
            # Stage 2 on these frames, then the shape again under the stage-2 sigmas (held fixed).
            for _ in range(max(1, rounds // 2)):
                self._run(problem, state, {"pose", "trans"}, True, False, o.stage2_iterations, o)
                self._shared_shape_lm(problem, state, max(5, o.stage1_iterations // 2), o)
            self._run(problem, state, {"pose", "trans"}, True, False, o.stage2_iterations, o)
        fit = problem.finish(state, 0)
        return state.betas[0].copy(), fit

    def _shared_shape_lm(self, problem, state, iterations: int, options) -> int:
        """Joint Levenberg-Marquardt over every frame's (theta, T) and one shared beta.

        The normal equations are block-arrow shaped (per-frame blocks coupled only through beta);
        beta's step comes from the Schur complement, then each frame's step by back-substitution.
        One damping for the whole problem; a step is kept if the total energy drops."""
        batch = len(state.rot)
        rows = np.arange(batch)
        size = 3 * self.body.num_joints + 3
        nb = self.num_betas
        # The shape prior counts once per frame the shared shape explains: counted once for the
        # whole take it is swamped by the data term and beta drifts to implausible bodies
        # (|beta| ~ 20 on CMU 01_01), absorbing marker-placement error.
        per_frame = 2 * options.shape_weight
        lam = per_frame * batch
        damping = options.initial_damping

        def total(ev, betas):
            return ev.total.sum() + batch * options.shape_weight * betas @ betas

        ev = problem.evaluate(rows, state)
        energy = total(ev, state.betas[0])
        for iteration in range(1, iterations + 1):
            hessian, gradient = problem.system(rows, state, ev, {"pose", "trans", "shape"})
            # system() adds the shape prior per frame: keep it once, for the shared beta.
            hessian[:, size:, size:] -= per_frame * np.eye(nb)
            gradient[:, size:] -= per_frame * state.betas
            improved = False
            while damping < options.max_damping:
                diag = np.einsum("bii->bi", hessian)
                a = hessian[:, :size, :size] + (damping * (diag[:, :size] + 1e-9))[..., None] * np.eye(size)
                b = hessian[:, :size, size:]
                c = hessian[:, size:, size:].sum(0) + lam * np.eye(nb)
                c = c + damping * np.diag(np.diag(c))
                ga, gb = gradient[:, :size], gradient[:, size:].sum(0) + lam * state.betas[0]
                solved = solve_spd(a, np.concatenate([ga[..., None], b], axis=-1))  # A^-1 [a | B]
                a_inv_g, a_inv_b = solved[..., 0], solved[..., 1:]
                schur = c - np.einsum("bps,bpt->st", b, a_inv_b)
                rhs = -gb + np.einsum("bps,bp->s", b, a_inv_g)
                d_beta = solve_spd(schur, rhs)
                d_frames = -(a_inv_g + np.einsum("bps,s->bp", a_inv_b, d_beta))
                step = np.concatenate([d_frames, np.broadcast_to(d_beta, (batch, nb))], axis=1)
                rot, trans, betas = problem._apply(rows, state, ev, step, {"pose", "trans", "shape"})
                trial = problem.evaluate(rows, state, rot=rot, trans=trans, betas=betas)
                trial_energy = total(trial, betas[0])
                if trial_energy < energy:
                    gain = energy - trial_energy
                    state.rot[:], state.trans[:], state.betas[:] = rot, trans, betas
                    ev, energy = trial, trial_energy
                    damping /= options.damping_down
                    improved = True
                    break
                damping *= options.damping_up
            if not improved or gain < max(options.absolute_tolerance, options.relative_tolerance * abs(energy)):
                return iteration
        return iterations

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _betas_arg(betas: np.ndarray):
        """Pass a shared shape as (S,) so that the forward pass can cache its rest points."""
        betas = np.asarray(betas)
        if betas.ndim == 2 and len(betas) > 1 and np.all(betas == betas[:1]):
            return betas[0]
        return betas

    def _run(self, problem, state, free, sigma_free, alpha_free, iterations, options) -> int:
        if iterations <= 0:
            return 0
        if alpha_free or options.solver == "lbfgs":
            return problem.lbfgs(state, free, sigma_free, alpha_free, iterations)
        return problem.lm(state, free, sigma_free, iterations)


@dataclass
class _Evaluation:
    result: object
    residual: np.ndarray  # (n, L, 3) model - target (0 where no target)
    smooth_residual: np.ndarray | None
    angles: np.ndarray  # (n, J, 3) local axis-angles
    z: np.ndarray  # (n, D) prior latent residual
    data: np.ndarray  # (n,) 0.5 sum W |r|^2 (or Barron's sum rho)
    total: np.ndarray  # (n,) data + priors (+ c sum log sigma for noise-aware)
    component: np.ndarray  # (n,) the prior component in use (max-mixture)
    prior_energy: np.ndarray  # (n,) lambda_z (|z|^2 + the component's cost): the pose prior's share of total
    hand_energy: np.ndarray  # (n,) the hands' share of total


def _take_evaluation(ev: _Evaluation, idx) -> _Evaluation:
    return _Evaluation(take_rows(ev.result, idx), ev.residual[idx],
                       None if ev.smooth_residual is None else ev.smooth_residual[idx], ev.angles[idx], ev.z[idx],
                       ev.data[idx], ev.total[idx], ev.component[idx], ev.prior_energy[idx], ev.hand_energy[idx])


def _merge_evaluation(old: _Evaluation, new: _Evaluation, use_new: np.ndarray) -> _Evaluation:
    """Row-wise: ``new`` where ``use_new`` else ``old`` (same rows)."""
    def pick(a, b):
        return row_where(use_new, a, b)
    return _Evaluation(merge_rows(old.result, new.result, use_new), pick(old.residual, new.residual),
                       pick(old.smooth_residual, new.smooth_residual),
                       pick(old.angles, new.angles), pick(old.z, new.z), pick(old.data, new.data),
                       pick(old.total, new.total), pick(old.component, new.component),
                       pick(old.prior_energy, new.prior_energy), pick(old.hand_energy, new.hand_energy))


class _Problem:
    """Targets, masks and weights of one fit call; the LM and L-BFGS loops."""

    def __init__(self, fitter: BodyFitter, targets, confidences, options: FitOptions, groups, previous,
                 sigma_seed=None):
        self.f = fitter
        self.o = options
        self.targets = targets
        self.visible = np.isfinite(targets).all(-1)
        self.filled = np.where(self.visible[..., None], targets, 0.0)
        self.active = self.visible & fitter.use_masks[options.use][None]
        if sigma_seed is not None:
            seed = np.clip(np.nan_to_num(np.asarray(sigma_seed, dtype=np.float64), nan=options.sigma_max),
                           options.sigma_min, options.sigma_max)
        else:
            seed = fitter.seed_sigma(confidences, self.active.shape, options)
        self.sigma0 = np.where(self.active, seed, np.nan)
        self.previous = None if previous is None else np.asarray(previous, dtype=np.float64)
        self.smooth_w = options.smooth_weight / options.sigma_init ** 2
        self.shape_in_energy = False  # per-frame shape is free: lambda_beta |beta|^2 joins the energy
        if groups is not None:
            groups = np.unique(np.asarray(groups), return_inverse=True)[1]
            self.group_matrix = sparse.csr_matrix((np.ones(len(groups)), (groups, np.arange(len(groups)))))
            self.groups = groups
        else:
            self.group_matrix = self.groups = None
        # The last full evaluation of a stage-2 LM (taken for its sigma update) and the pose it was
        # taken at: ``finish`` evaluates the same pose again and takes its forward pass from it.
        self.settled: tuple[_Evaluation, np.ndarray, np.ndarray, np.ndarray] | None = None

    # -------------------------------------------------------------- energy pieces
    def weights(self, state: _State, rows=None) -> np.ndarray:
        sigma = state.sigma if rows is None else state.sigma[rows]
        active = self.active if rows is None else self.active[rows]
        return np.where(active, 1.0 / np.where(active, sigma, 1.0) ** 2, 0.0)

    def update_sigma(self, state: _State, residual: np.ndarray, rows):
        """Closed-form optimal sigma for the current residuals (floored; window-averaged with groups)."""
        o = self.o
        squared = (residual ** 2).sum(-1)  # (n, L)
        active = self.active[rows]
        if self.group_matrix is None:
            variance = squared / o.sigma_log_weight
        else:
            full = np.zeros(self.active.shape)
            full[rows] = np.where(active, squared, 0.0)
            sums = self.group_matrix @ full
            counts = self.group_matrix @ self.active.astype(np.float64)
            variance = (sums / np.maximum(counts, 1) / o.sigma_log_weight)[self.groups[rows]]
        floor = np.full(len(rows), o.sigma_min ** 2)
        if o.sigma_floor_relative > 0:
            norms = np.where(active, np.sqrt(squared), np.nan)
            if self.group_matrix is None:
                scale = row_nanmedian(norms)
            else:
                scale = np.zeros(len(rows))
                group_ids = self.groups[rows]
                for g in np.unique(group_ids):
                    members = group_ids == g
                    scale[members] = np.nanmedian(norms[members])
            floor = np.maximum(floor, (o.sigma_floor_relative * np.nan_to_num(scale)) ** 2)
        sigma = np.sqrt(np.clip(variance, floor[:, None], o.sigma_max ** 2))
        state.sigma[rows] = np.where(active, sigma, np.nan)

    def evaluate(self, rows, state: _State, betas_override=None, rot=None, trans=None, betas=None,
                 sigma=None, alpha=None, same_pose: _Evaluation | None = None) -> _Evaluation:
        """The energy of ``rows`` at the state (or at the given pose, shape, sigma, alpha).
        ``same_pose``: an evaluation of the same rows at the same pose, translation and shape
        (only sigma or alpha differ): its forward pass, residuals and prior terms are taken as
        they are (the same inputs would give the same numbers) and only the energy is summed
        again, term by term in the same order."""
        f, o = self.f, self.o
        if betas_override is None:
            betas = state.betas[rows] if betas is None else betas
        if same_pose is None:
            rot = state.rot[rows] if rot is None else rot
            trans = state.trans[rows] if trans is None else trans
            betas_arg = betas_override if betas_override is not None else f._betas_arg(betas)
            result = f.fl.compute(betas_arg, rot, trans)
            residual = np.where(self.visible[rows][..., None], result.landmarks - self.filled[rows], 0.0)
            angles = matrix_to_axis_angle(rot)
            theta = f.prior.body_pose(angles)
            component = f.prior.select(theta)  # max-mixture: the best component at this pose
            z = f.prior.residual(theta, component)
            prior_energy = o.prior_weight * ((z ** 2).sum(-1) + 2 * f.prior.component_cost[component])
            hand_energy = o.hand_weight * (angles[:, f.hand_joints] ** 2).sum((1, 2))
            smooth = None
            if self.previous is not None and o.smooth_weight > 0:
                smooth = result.landmarks - self.previous[rows]
        else:
            result, residual, angles, z, component = (same_pose.result, same_pose.residual, same_pose.angles,
                                                      same_pose.z, same_pose.component)
            prior_energy, hand_energy, smooth = same_pose.prior_energy, same_pose.hand_energy, same_pose.smooth_residual
        sigma = state.sigma[rows] if sigma is None else sigma
        active = self.active[rows]
        squared = (residual ** 2).sum(-1)
        if o.method == "barron" and alpha is not None:
            rho = barron(squared, alpha[:, None], o.sigma_init)[0]
            data = np.where(active, rho, 0.0).sum(-1)
        else:
            w = np.where(active, 1.0 / np.where(active, sigma, 1.0) ** 2, 0.0)
            data = 0.5 * (w * squared).sum(-1)
            if o.method == "noise_aware":
                data = data + o.sigma_log_weight * np.where(active, np.log(np.where(active, sigma, 1.0)), 0.0).sum(-1)
        total = data + prior_energy + hand_energy
        if smooth is not None:
            total = total + 0.5 * self.smooth_w * (smooth ** 2).sum((1, 2))
        if betas_override is None and self.shape_in_energy:
            total = total + o.shape_weight * (betas ** 2).sum(-1)
        return _Evaluation(result, residual, smooth, angles, z, data, total, component, prior_energy, hand_energy)

    def rescore(self, rows, state: _State, ev: _Evaluation):
        """Recompute ``ev``'s energy after a change of sigma (no forward pass)."""
        o = self.o
        active = self.active[rows]
        sigma = np.where(active, state.sigma[rows], 1.0)
        w = np.where(active, 1.0 / sigma ** 2, 0.0)
        data = 0.5 * (w * (ev.residual ** 2).sum(-1)).sum(-1)
        if o.method == "noise_aware":
            data = data + o.sigma_log_weight * np.where(active, np.log(sigma), 0.0).sum(-1)
        ev.total = ev.total - ev.data + data
        ev.data = data

    # -------------------------------------------------------------- Levenberg-Marquardt
    def _columns(self, free) -> np.ndarray:
        num_joints = self.f.body.num_joints
        cols = list(range(3 * num_joints))
        if "trans" in free:
            cols += [3 * num_joints + c for c in range(3)]
        if "shape" in free:
            cols += [3 * num_joints + 3 + s for s in range(self.f.num_betas)]
        return np.array(cols)

    def _prior_chain(self, ev: _Evaluation, joints: np.ndarray) -> np.ndarray:
        """(n, len(joints), 3, 3): d a_j / d omega_j = J_l(a_j)^-1 P_j^T."""
        parents = self.f.body.parents[joints]
        parent_world = ev.result.body.rotations[:, parents]
        return left_jacobian_inverse(ev.angles[:, joints]) @ np.swapaxes(parent_world, -1, -2)

    def system(self, rows, state: _State, ev: _Evaluation, free) -> tuple[np.ndarray, np.ndarray]:
        f, o = self.f, self.o
        n = len(rows)
        num_joints = f.body.num_joints
        betas_arg = f._betas_arg(state.betas[rows])
        jac = f.fl.pose_jacobian(ev.result, betas_arg)  # (n, L, 3, 75)
        if "shape" in free:
            jac = np.concatenate([jac, f.fl.shape_jacobian(ev.result, betas_arg)], axis=-1)
        weights = self.weights(state, rows)
        gvec = weights[..., None] * ev.residual
        if ev.smooth_residual is not None:
            weights = weights + self.smooth_w
            gvec = gvec + self.smooth_w * ev.smooth_residual
        num_params = jac.shape[-1]
        jac = jac.reshape(n, -1, num_params)
        jw = jac * np.repeat(np.sqrt(weights), 3, axis=1)[..., None]
        hessian = np.matmul(np.swapaxes(jw, 1, 2), jw)
        gradient = np.matmul(gvec.reshape(n, 1, -1), jac)[:, 0]

        # Pose prior lambda_z |A (a - mu)|^2 and hands, through d a / d omega = D (block diagonal).
        pj = f.prior_joints
        npj = len(pj)
        chain = self._prior_chain(ev, pj)  # (n, P, 3, 3)
        lam = 2 * o.prior_weight
        theta = f.prior.body_pose(ev.angles)  # a learned prior linearises at the pose; a Gaussian ignores it
        u = f.prior.gradient_direction(ev.z, ev.component, theta).reshape(n, npj, 3)  # A^T z
        g_prior = lam * np.matmul(np.swapaxes(chain, -1, -2), u[..., None])[..., 0]  # (n, P, 3)
        precision = f.prior.precision_blocks(ev.component, theta)  # (1|n, P(j), 3P(r), 3(d))
        lam_d = np.matmul(precision, chain)  # (n, P(j), 3P(r), 3(a)): (Lambda D)[r, (j, a)]
        lam_d = lam_d.reshape(n, npj, npj, 3, 3).transpose(0, 2, 3, 1, 4).reshape(n, npj, 3, 3 * npj)  # [i, c, (j a)]
        h_prior = lam * np.matmul(np.swapaxes(chain, -1, -2), lam_d)  # (n, P(i), 3(e), 3P)
        idx = (3 * pj[:, None] + np.arange(3)[None]).reshape(-1)
        if np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
            # The prior's joints are one run (SMPL's body joints 1-21): the same additions on a
            # block of the arrays, without gathering and scattering it through an index grid.
            block = slice(int(idx[0]), int(idx[0]) + len(idx))
            gradient[:, block] += g_prior.reshape(n, -1)
            hessian[:, block, block] += h_prior.reshape(n, 3 * npj, 3 * npj)
        else:
            gradient[:, idx] += g_prior.reshape(n, -1)
            hessian[:, idx[:, None], idx[None, :]] += h_prior.reshape(n, 3 * npj, 3 * npj)
        hj = f.hand_joints
        if len(hj):
            chain_h = self._prior_chain(ev, hj)
            lam_h = 2 * o.hand_weight
            for k, j in enumerate(hj):
                block = slice(3 * j, 3 * j + 3)
                c = chain_h[:, k]
                gradient[:, block] += lam_h * np.einsum("bca,bc->ba", c, ev.angles[:, j])
                hessian[:, block, block] += lam_h * np.swapaxes(c, -1, -2) @ c
        if "shape" in free:
            sb = slice(3 * num_joints + 3, 3 * num_joints + 3 + f.num_betas)
            gradient[:, sb] += 2 * o.shape_weight * state.betas[rows]
            hessian[:, sb, sb] += 2 * o.shape_weight * np.eye(f.num_betas)
        cols = self._columns(free)
        # Gathered even where every parameter is free: the gather lays the batch innermost in
        # memory, and the sums over frames downstream (the shared shape's Schur complement) add
        # in the order that layout gives.
        return hessian[:, cols[:, None], cols[None, :]], gradient[:, cols]

    def _apply(self, rows, state: _State, ev: _Evaluation, step: np.ndarray, free):
        f = self.f
        num_joints = f.body.num_joints
        n = len(rows)
        omega = step[:, :3 * num_joints].reshape(n, num_joints, 3)
        rot = update_local_rotations(f.body, state.rot[rows], ev.result.body.rotations, omega)
        trans, betas = state.trans[rows], state.betas[rows]
        k = 3 * num_joints
        if "trans" in free:
            trans = trans + step[:, k:k + 3]
            k += 3
        if "shape" in free:
            betas = betas + step[:, k:k + f.num_betas]
        return rot, trans, betas

    def lm(self, state: _State, free, sigma_free: bool, iterations: int) -> int:
        o = self.o
        batch = len(state.rot)
        self.shape_in_energy = "shape" in free
        damping = np.full(batch, o.initial_damping)
        done = np.zeros(batch, dtype=bool)
        everything = np.arange(batch)
        iteration = 0
        rows = everything
        ev = self.evaluate(rows, state)
        for iteration in range(1, iterations + 1):
            if not (self.groups is not None and sigma_free):
                keep = ~done[rows]
                if not keep.all():
                    rows, ev = rows[keep], _take_evaluation(ev, np.flatnonzero(keep))
            if len(rows) == 0:
                break
            if sigma_free:
                self.update_sigma(state, ev.residual, rows)
                self.rescore(rows, state, ev)
            hessian, gradient = self.system(rows, state, ev, free)
            diag = np.einsum("bii->bi", hessian)
            damped = hessian + (damping[rows, None] * (diag + 1e-9))[..., None] * np.eye(hessian.shape[-1])
            step_free = -solve_spd(damped, gradient)
            step = np.zeros((len(rows), 3 * self.f.body.num_joints + 3 + self.f.num_betas))
            step[:, self._columns(free)] = step_free
            rot, trans, betas = self._apply(rows, state, ev, step, free)
            trial = self.evaluate(rows, state, rot=rot, trans=trans, betas=betas)
            better = trial.total < ev.total
            improvement = (ev.total - trial.total) / np.maximum(np.abs(ev.total), 1e-300)
            gain = ev.total - trial.total
            accepted = rows[better]
            state.rot[accepted], state.trans[accepted], state.betas[accepted] = rot[better], trans[better], betas[better]
            damping[rows] = np.where(better, damping[rows] / o.damping_down, damping[rows] * o.damping_up)
            finished = (better & ((improvement < o.relative_tolerance) | (gain < o.absolute_tolerance))) | (
                damping[rows] > o.max_damping)
            done[rows] |= finished
            ev = _merge_evaluation(ev, trial, better)
            if done.all():
                break
        if sigma_free:
            ev = self.evaluate(everything, state)
            self.update_sigma(state, ev.residual, everything)
            if not self.shape_in_energy:  # finish's energy has no shape term
                self.settled = (ev, state.rot.copy(), state.trans.copy(), state.betas.copy())
        self.shape_in_energy = False
        return iteration

    # -------------------------------------------------------------- L-BFGS-B
    def lbfgs(self, state: _State, free, sigma_free: bool, alpha_free: bool, iterations: int) -> int:
        o = self.o
        batch = len(state.rot)
        chunk = batch if self.groups is not None else max(1, o.lbfgs_chunk)
        for start in range(0, batch, chunk):
            rows = np.arange(start, min(batch, start + chunk))
            self._lbfgs_chunk(rows, state, free, sigma_free, alpha_free, min(iterations * 12, o.lbfgs_iterations))
        return iterations

    def _lbfgs_chunk(self, rows, state: _State, free, sigma_free, alpha_free, maxiter):
        f, o = self.f, self.o
        n = len(rows)
        num_joints, nb, num_landmarks = f.body.num_joints, f.num_betas, self.active.shape[1]
        layout = [("pose", 3 * num_joints)]
        if "trans" in free:
            layout.append(("trans", 3))
        if "shape" in free:
            layout.append(("shape", nb))
        if sigma_free:
            layout.append(("log_sigma", num_landmarks))
        if alpha_free:
            layout.append(("alpha", 1))
        sizes = [s for _, s in layout]
        width = sum(sizes)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        slot = {name: slice(offsets[i], offsets[i + 1]) for i, (name, _) in enumerate(layout)}
        sub = state.take(rows)
        active = self.active[rows]
        x0 = np.zeros((n, width))
        x0[:, slot["pose"]] = matrix_to_axis_angle(sub.rot).reshape(n, -1)
        if "trans" in slot:
            x0[:, slot["trans"]] = sub.trans
        if "shape" in slot:
            x0[:, slot["shape"]] = sub.betas
        if "log_sigma" in slot:
            x0[:, slot["log_sigma"]] = np.log(np.where(active, sub.sigma, o.sigma_init))
        if "alpha" in slot:
            x0[:, slot["alpha"]] = sub.alpha[:, None]
        lower = np.full((n, width), -np.inf)
        upper = np.full((n, width), np.inf)
        if "log_sigma" in slot:
            # The relative floor is taken at the start (a bound cannot follow the pose).
            floor = np.full(n, o.sigma_min)
            if o.sigma_floor_relative > 0:
                start = self.evaluate(rows, state)
                norms = np.where(active, np.linalg.norm(start.residual, axis=-1), np.nan)
                floor = np.maximum(floor, o.sigma_floor_relative * np.nan_to_num(row_nanmedian(norms)))
            floor = np.minimum(floor, o.sigma_max * 0.999)
            lower[:, slot["log_sigma"]] = np.log(floor)[:, None]
            upper[:, slot["log_sigma"]] = np.log(o.sigma_max)
            x0[:, slot["log_sigma"]] = np.clip(x0[:, slot["log_sigma"]], lower[:, slot["log_sigma"]],
                                               upper[:, slot["log_sigma"]])
        if "alpha" in slot:
            lower[:, slot["alpha"]], upper[:, slot["alpha"]] = o.barron_alpha_range
        # Diagonal preconditioning: variables scaled by sqrt of the Gauss-Newton diagonal at the start
        # (rotations in radians, translation in metres and sigma differ by orders of magnitude).
        scale = np.ones((n, width))
        ev = self.evaluate(rows, state)
        hessian, _ = self.system(rows, state, ev, {k for k in free if k in ("trans", "shape")} | {"pose"})
        diag = np.einsum("bii->bi", hessian)
        known = offsets[len([k for k in layout if k[0] in ("pose", "trans", "shape")])]
        scale[:, :known] = np.sqrt(np.maximum(diag, 1e-6 * diag.max(axis=1, keepdims=True) + 1e-12))
        if "log_sigma" in slot:
            scale[:, slot["log_sigma"]] = np.sqrt(2 * o.sigma_log_weight)
        bounds = list(zip(np.where(np.isinf(lower), None, lower * scale).reshape(-1),
                          np.where(np.isinf(upper), None, upper * scale).reshape(-1)))

        def fun(y):
            x = y.reshape(n, width) / scale
            energy, grad = self.energy_and_gradient(rows, sub, x, slot, active)
            return energy.sum(), (grad / scale).reshape(-1)

        res = optimize.minimize(fun, (x0 * scale).reshape(-1), jac=True, method="L-BFGS-B", bounds=bounds,
                                options={"maxiter": maxiter, "maxcor": 20, "ftol": 1e-14, "gtol": 1e-10})
        x = res.x.reshape(n, width) / scale
        state.rot[rows] = axis_angle_to_matrix(x[:, slot["pose"]].reshape(n, num_joints, 3))
        if "trans" in slot:
            state.trans[rows] = x[:, slot["trans"]]
        if "shape" in slot:
            state.betas[rows] = x[:, slot["shape"]]
        if "log_sigma" in slot:
            state.sigma[rows] = np.where(active, np.exp(x[:, slot["log_sigma"]]), np.nan)
        if "alpha" in slot:
            state.alpha[rows] = x[:, slot["alpha"]][:, 0]

    def energy_and_gradient(self, rows, sub: _State, x: np.ndarray, slot: dict, active: np.ndarray):
        """Energy (n,) and its gradient (n, width) in the L-BFGS variables (axis-angle pose)."""
        f, o = self.f, self.o
        n = len(rows)
        num_joints = f.body.num_joints
        a = x[:, slot["pose"]].reshape(n, num_joints, 3)
        rot = axis_angle_to_matrix(a)
        trans = x[:, slot["trans"]] if "trans" in slot else sub.trans
        betas = x[:, slot["shape"]] if "shape" in slot else sub.betas
        betas_arg = f._betas_arg(betas)
        result = f.fl.compute(betas_arg, rot, trans)
        residual = np.where(self.visible[rows][..., None], result.landmarks - self.filled[rows], 0.0)
        squared = (residual ** 2).sum(-1)
        grad = np.zeros_like(x)
        if "alpha" in slot:
            alpha = x[:, slot["alpha"]]
            rho, d_x2, d_alpha = barron(squared, alpha, o.sigma_init)
            energy = np.where(active, rho, 0.0).sum(-1)
            d_landmarks = 2 * np.where(active, d_x2, 0.0)[..., None] * residual
            grad[:, slot["alpha"]] = np.where(active, d_alpha, 0.0).sum(-1, keepdims=True)
        else:
            if "log_sigma" in slot:
                log_sigma = x[:, slot["log_sigma"]]
                sigma = np.exp(log_sigma)
            else:
                sigma = np.where(active, sub.sigma, 1.0)
                log_sigma = np.log(sigma)
            w = np.where(active, 1.0 / sigma ** 2, 0.0)
            energy = 0.5 * (w * squared).sum(-1)
            d_landmarks = w[..., None] * residual
            if o.method == "noise_aware":
                energy = energy + o.sigma_log_weight * np.where(active, log_sigma, 0.0).sum(-1)
            if "log_sigma" in slot:
                grad[:, slot["log_sigma"]] = np.where(active, -w * squared + o.sigma_log_weight, 0.0)
        if self.previous is not None and o.smooth_weight > 0:
            smooth = result.landmarks - self.previous[rows]
            energy = energy + 0.5 * self.smooth_w * (smooth ** 2).sum((1, 2))
            d_landmarks = d_landmarks + self.smooth_w * smooth
        jac = f.fl.pose_jacobian(result, betas_arg)
        g_omega = np.einsum("blcp,blc->bp", jac, d_landmarks)  # (n, 75)
        # d omega_j = P_j J_l(a_j) d a_j  =>  dE/da_j = J_l(a_j)^T P_j^T dE/domega_j.
        parent_world = result.body.rotations[:, np.maximum(f.body.parents, 0)]
        parent_world[:, 0] = np.eye(3)
        chain = parent_world @ left_jacobian(a)  # (n, J, 3, 3)
        g_pose = np.einsum("bjca,bjc->bja", chain, g_omega[:, :3 * num_joints].reshape(n, num_joints, 3))
        theta = f.prior.body_pose(a)
        component = f.prior.select(theta)
        z = f.prior.residual(theta, component)
        energy = energy + o.prior_weight * ((z ** 2).sum(-1) + 2 * f.prior.component_cost[component])
        g_theta = 2 * o.prior_weight * f.prior.gradient_direction(z, component, theta)
        g_pose[:, f.prior_joints] += g_theta.reshape(n, -1, 3)
        hands = f.hand_joints
        energy = energy + o.hand_weight * (a[:, hands] ** 2).sum((1, 2))
        g_pose[:, hands] += 2 * o.hand_weight * a[:, hands]
        grad[:, slot["pose"]] = g_pose.reshape(n, -1)
        if "trans" in slot:
            grad[:, slot["trans"]] = g_omega[:, 3 * num_joints:]
        if "shape" in slot:
            shape_jac = f.fl.shape_jacobian(result, betas_arg)
            grad[:, slot["shape"]] = np.einsum("blcs,blc->bs", shape_jac, d_landmarks) + 2 * o.shape_weight * betas
            energy = energy + o.shape_weight * (betas ** 2).sum(-1)
        return energy, grad

    # -------------------------------------------------------------- result
    def finish(self, state: _State, iterations: int) -> FrameFit:
        o = self.o
        everything = np.arange(len(state.rot))
        alpha = state.alpha.copy() if o.method == "barron" else None
        ev = self.evaluate(everything, state, alpha=alpha, same_pose=self._settled_at(state))
        residuals = np.where(self.visible, np.linalg.norm(ev.result.landmarks - self.filled, axis=-1), np.nan)
        sigma = np.where(self.active, state.sigma, np.nan)
        return FrameFit(state.rot.copy(), state.trans.copy(), state.betas.copy(), sigma, residuals, ev.total,
                        iterations, alpha, ev.result.landmarks)

    def _settled_at(self, state: _State) -> _Evaluation | None:
        """The last stage-2 LM's full evaluation if ``state`` is still at its pose, else None."""
        if self.settled is None:
            return None
        ev, rot, trans, betas = self.settled
        same = (np.array_equal(rot, state.rot) and np.array_equal(trans, state.trans)
                and np.array_equal(betas, state.betas))
        return ev if same else None
