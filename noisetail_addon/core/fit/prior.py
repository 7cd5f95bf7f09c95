"""Pose priors behind one latent interface: ``theta_body = G(z)``, penalised by ``lambda_z |z|^2``.

The paper regularises the pose through a latent code ``z`` of a learned prior (a VAE, "RVPoser").
Until one is trained, NoiseTail uses a Gaussian mixture over the axis-angles of the 21 body joints
(SMPL joints 1..21: no root, no hands) fitted to the training corpus (``training/prior/gmm.py``),
or a weak isotropic Gaussian when no fitted prior is shipped. For a Gaussian component
``k`` the decoder is linear, ``G(z) = mu_k + C_k z`` (``C_k`` the Cholesky factor of its
covariance), so ``|z|^2`` is the Mahalanobis distance; a mixture uses, per frame, the component
that explains the current pose best (the max-mixture approximation of SMPLify).

What a prior must provide (a VAE decoder exported to ONNX can fill it):

* ``select(theta) -> component (B,)`` — any per-frame discrete state (0 for a single decoder);
* ``residual(theta, component) -> z (B, D)`` and ``residual_jacobian(theta, component) ->
  dz/dtheta (B, D, 63)``: the fitters minimise ``lambda_z |z(theta)|^2`` in pose space;
* ``encode`` / ``decode`` for the latent view (warm starts, sampling);
* for the fitters' Gauss-Newton steps, ``gradient_direction(z, component, theta)`` = (dz/dtheta)^T z
  and ``precision_blocks(component, theta)`` = (dz/dtheta)^T (dz/dtheta) as per-joint column blocks,
  and ``component_cost`` (K,) the per-component constant of the energy. A Gaussian's are constant
  per component (``theta`` unused); the learned VAE prior's (``vae_prior.VAEPosePrior``, the
  paper's RVPoser, ``z(theta)`` its encoder mean) depend on the pose.

``load_pose_prior`` reads either file by its ``format`` field.

File format (``assets/priors/pose_gmm.npz``, ``format = "noisetail-pose-prior-1"``): ``means``
(K, 63), ``covariances`` (K, 63, 63), ``weights`` (K,), ``joints`` (21,) SMPL joint indices,
``joint_names``, ``notice`` and ``source`` strings.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# The shared pieces live below both priors (re-exported here: callers import them from this module).
from .prior_common import ASSET_PRIORS, BODY_JOINTS, PosePriorError, prior_file_format, read_prior_arrays  # noqa: F401
from .vae_prior import VAE_PRIOR_FORMAT, VAEPosePrior

PRIOR_FORMAT = "noisetail-pose-prior-1"
DEFAULT_PRIOR_FILE = ASSET_PRIORS / "pose_gmm.npz"
# Standard deviation (radians) of the fallback isotropic prior: weak, it only keeps joints that no
# landmark constrains from wandering.
ISOTROPIC_SIGMA = 0.5
# Ridge added to fitted covariances (rad^2) so that near-locked joint axes stay invertible.
COVARIANCE_RIDGE = 1e-4


class GaussianPosePrior:
    """Gaussian mixture over the body-joint axis-angles, as a latent prior (see the module text)."""

    def __init__(self, means, covariances, weights=None, joints=BODY_JOINTS, name: str = "gmm",
                 notice: str = "", source: str = ""):
        means = np.atleast_2d(np.asarray(means, dtype=np.float64))
        covariances = np.asarray(covariances, dtype=np.float64).reshape(means.shape[0], means.shape[1], means.shape[1])
        self.joints = np.asarray(joints, dtype=np.int64)
        if means.shape[1] != 3 * len(self.joints):
            raise PosePriorError(f"prior means have {means.shape[1]} dims for {len(self.joints)} joints")
        dim = means.shape[1]
        self.raw_covariances = covariances
        covariances = covariances + COVARIANCE_RIDGE * np.eye(dim)
        self.means = means
        self.covariances = covariances
        self.weights = np.full(len(means), 1.0 / len(means)) if weights is None else np.asarray(weights, np.float64)
        self.weights = self.weights / self.weights.sum()
        self.cholesky = np.linalg.cholesky(covariances)  # C_k: decoder G(z) = mu_k + C_k z
        eye = np.eye(dim)
        self.whitening = np.stack([np.linalg.solve(c, eye) for c in self.cholesky])  # A_k = C_k^-1
        self.precisions = np.einsum("kji,kjl->kil", self.whitening, self.whitening)  # A^T A
        # -log(weight) + log det C_k: the per-component constant of the mixture's negative log density.
        self.component_cost = -np.log(self.weights) + np.log(np.diagonal(self.cholesky, axis1=1, axis2=2)).sum(-1)
        self.name, self.notice, self.source = name, notice, source
        self._blocks = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def isotropic(cls, sigma: float = ISOTROPIC_SIGMA) -> "GaussianPosePrior":
        dim = 3 * len(BODY_JOINTS)
        return cls(np.zeros((1, dim)), (sigma ** 2 - COVARIANCE_RIDGE) * np.eye(dim)[None], name="isotropic",
                   notice=f"isotropic Gaussian, sigma {sigma} rad (no fitted prior)")

    @classmethod
    def load(cls, path: str | Path) -> "GaussianPosePrior":
        path = Path(path)
        arrays = read_prior_arrays(path, PRIOR_FORMAT, "pose prior")
        return cls(arrays["means"], arrays["covariances"], arrays["weights"], arrays["joints"],
                   name=path.stem, notice=str(arrays.get("notice", "")), source=str(arrays.get("source", "")))

    def save(self, path: str | Path, joint_names=None) -> None:
        np.savez(path, format=np.array(PRIOR_FORMAT), means=self.means.astype(np.float32),
                 covariances=self.raw_covariances.astype(np.float32),
                 weights=self.weights.astype(np.float32), joints=self.joints.astype(np.int32),
                 joint_names=np.array(joint_names if joint_names is not None else [str(j) for j in self.joints]),
                 notice=np.array(self.notice), source=np.array(self.source))

    # ------------------------------------------------------------------ interface
    @property
    def dim(self) -> int:
        return self.means.shape[1]

    @property
    def latent_dim(self) -> int:
        return self.dim

    @property
    def num_components(self) -> int:
        return len(self.means)

    def body_pose(self, pose: np.ndarray) -> np.ndarray:
        """(B, 24, 3) axis-angle -> (B, 63) the prior's coordinates."""
        return np.asarray(pose)[:, self.joints].reshape(len(pose), -1)

    def select(self, theta: np.ndarray) -> np.ndarray:
        """(B, 63) -> (B,) the component with the lowest negative log density."""
        if self.num_components == 1:
            return np.zeros(len(theta), dtype=np.int64)
        diff = theta[:, None, :] - self.means[None]  # (B, K, D)
        z = np.einsum("kij,bkj->bki", self.whitening, diff)
        return np.argmin(0.5 * (z ** 2).sum(-1) + self.component_cost[None], axis=1)

    def residual(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        """z = A_k (theta - mu_k): (B, D)."""
        if self.num_components == 1:
            return (theta - self.means[0]) @ self.whitening[0].T
        component = self.select(theta) if component is None else component
        return np.einsum("bij,bj->bi", self.whitening[component], theta - self.means[component])

    def gradient_direction(self, z: np.ndarray, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """A_k^T z (B, 63): half the gradient of |z|^2 in theta (``theta`` unused: A_k is constant)."""
        if self.num_components == 1:
            return z @ self.whitening[0]
        return np.einsum("bji,bj->bi", self.whitening[component], z)

    def precision_blocks(self, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """Precision A^T A as column blocks per joint: (1 or B, P, 63, 3) with [j, r, d] = Lambda[r, 3j + d]."""
        if self._blocks is None:
            k, dim = self.precisions.shape[:2]
            self._blocks = self.precisions.reshape(k, dim, dim // 3, 3).transpose(0, 2, 1, 3).copy()
        return self._blocks[:1] if self.num_components == 1 else self._blocks[component]

    def residual_jacobian(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        """dz/dtheta: (B, D, 63) (constant per component for a Gaussian)."""
        component = self.select(theta) if component is None else component
        return self.whitening[component]

    def precision(self, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """(B, 63, 63) A_k^T A_k: the Gauss-Newton matrix of |z|^2 in theta."""
        return self.precisions[component]

    def energy(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        return (self.residual(theta, component) ** 2).sum(-1)

    def encode(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        component = self.select(theta)
        return self.residual(theta, component), component

    def decode(self, z: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        component = np.zeros(len(z), dtype=np.int64) if component is None else component
        return self.means[component] + np.einsum("bij,bj->bi", self.cholesky[component], z)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 63) poses drawn from the mixture."""
        component = rng.choice(self.num_components, size=count, p=self.weights)
        return self.decode(rng.standard_normal((count, self.dim)), component)


def load_pose_prior(path: str | Path | None = None):
    """The prior at ``path`` or a shipped one by name ("pose_gmm", "rvposer"; default: the shipped
    ``pose_gmm.npz``, else the isotropic one).

    A Gaussian mixture file (``noisetail-pose-prior-1``) gives a ``GaussianPosePrior``, a VAE
    file (``noisetail-vae-prior-1``) a ``vae_prior.VAEPosePrior``; "isotropic" the fallback."""
    if path is None:
        if not DEFAULT_PRIOR_FILE.exists():
            return GaussianPosePrior.isotropic()
        path = DEFAULT_PRIOR_FILE
    if str(path) == "isotropic":
        return GaussianPosePrior.isotropic()
    shipped = ASSET_PRIORS / f"{path}.npz"
    if not Path(path).suffix and shipped.exists():  # a shipped prior by name: "pose_gmm", "rvposer"
        path = shipped
    if prior_file_format(path) == VAE_PRIOR_FORMAT:
        return VAEPosePrior.load(path)
    return GaussianPosePrior.load(path)
