"""The learned VAE pose prior ("RVPoser", Albanis et al. 2023) at run time: numpy only, no torch.

The fitter uses a VAE the way VPoser is used as a prior: the pose is optimised directly and
penalised by ``lambda_z |z(theta)|^2`` with ``z(theta)`` the *encoder mean* of the body pose
(SMPL joints 1..21). That keeps the fitter's variables (local rotations) and its Gauss-Newton
structure; the prior term's Jacobian ``dz/dtheta`` (B, 32, 63) comes analytically through the
encoder MLP and the axis-angle -> rotation-matrix derivative ``dR/dtheta_i = [J_l(theta) e_i]x R``
(``so3.left_jacobian``). The decoder ``theta(z)`` (6D per joint, Gram-Schmidt, log map) and its
Jacobian ``dtheta/dz`` (B, 63, 32) serve the latent view (sampling, warm starts).

The decoder serves the fitter too: with ``reconstruction_weight`` c > 0 the prior residual is
``[z(theta), c (theta - G(z(theta)))]`` -- the latent code *and* how far the pose lies off the
decoder's manifold. The encoder alone is insensitive to some directions (it maps a forearm twist
and its absence to nearly one z), so |z|^2 cannot penalise them; the reconstruction residual can.
Its Jacobian is ``c (I - dG/dz dz/dtheta)``.

``VAEPosePrior`` is a drop-in for ``prior.GaussianPosePrior`` in ``noise_aware.BodyFitter``: one
"component" (``select`` -> 0, ``component_cost`` 0), ``residual`` = z, ``gradient_direction`` =
J^T z and ``precision_blocks`` = J^T J per frame in the Gaussian prior's block layout.

File format (``assets/priors/rvposer.npz``, written by ``python -m training.prior.rvposer export``),
``format = "noisetail-vae-prior-1"``: ``encoder_layers`` / ``decoder_layers`` (counts),
``encoder_weight_{i}``, ``encoder_bias_{i}`` (hidden layers, each followed by LeakyReLU; training's
batch norms are folded into the following linear layer), ``encoder_mean_weight`` / ``_bias`` (the
mean head), ``decoder_weight_{i}`` / ``decoder_bias_{i}`` (LeakyReLU after every one but the last,
which is linear and outputs 6D per joint), ``activation_slope``, ``latent_dim``, ``input_repr``
("matrix": 9 entries per joint row-major, or "6d": the first two columns), ``joints`` (21,) SMPL
joint indices, ``joint_names``, ``notice`` and ``source`` strings.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle, skew
from .prior_common import ASSET_PRIORS, BODY_JOINTS, PosePriorError, read_prior_arrays
from .so3 import left_jacobian, left_jacobian_inverse

VAE_PRIOR_FORMAT = "noisetail-vae-prior-1"
DEFAULT_VAE_PRIOR_FILE = ASSET_PRIORS / "rvposer.npz"
INPUT_REPRS = ("matrix", "6d")
# Gram-Schmidt divides by the column norms: keep them off zero (a degenerate 6D output).
MIN_COLUMN_NORM = 1e-8
# c of the reconstruction residual c (theta - G(z(theta))) (1/rad), chosen on 100 val-benchset frames
# (training.fit_compare, both noises, ours_mj; see training/README.md "The pose prior").
RECONSTRUCTION_WEIGHT = 30.0


# ---------------------------------------------------------------------------- rotation pieces
def rotation_features(rot: np.ndarray, input_repr: str) -> np.ndarray:
    """(..., 3, 3) -> (..., 9) row-major entries or (..., 6) the first two columns.

    Linear in ``rot``, so applying it to a derivative dR gives the features' derivative."""
    if input_repr == "matrix":
        return rot.reshape(rot.shape[:-2] + (9,))
    return np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def sixd_to_matrix(six: np.ndarray) -> np.ndarray:
    """(..., 6) two column vectors -> (..., 3, 3) rotation by Gram-Schmidt (columns b1, b2, b1 x b2)."""
    a1, a2 = six[..., 0:3], six[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), MIN_COLUMN_NORM)
    u = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    b2 = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), MIN_COLUMN_NORM)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def sixd_to_matrix_derivative(six: np.ndarray, d_six: np.ndarray) -> np.ndarray:
    """Directional derivatives of ``sixd_to_matrix``: six (..., 6), d_six (..., 6, K) -> (..., 3, 3, K)."""
    a1, a2 = six[..., 0:3, None], six[..., 3:6, None]  # (..., 3, 1)
    da1, da2 = d_six[..., 0:3, :], d_six[..., 3:6, :]  # (..., 3, K)
    n1 = np.maximum(np.linalg.norm(a1, axis=-2, keepdims=True), MIN_COLUMN_NORM)
    b1 = a1 / n1
    db1 = (da1 - b1 * (b1 * da1).sum(-2, keepdims=True)) / n1
    dot = (b1 * a2).sum(-2, keepdims=True)
    u = a2 - dot * b1
    du = da2 - ((db1 * a2).sum(-2, keepdims=True) + (b1 * da2).sum(-2, keepdims=True)) * b1 - dot * db1
    nu = np.maximum(np.linalg.norm(u, axis=-2, keepdims=True), MIN_COLUMN_NORM)
    b2 = u / nu
    db2 = (du - b2 * (b2 * du).sum(-2, keepdims=True)) / nu
    db3 = np.cross(db1, b2, axis=-2) + np.cross(b1, db2, axis=-2)
    return np.stack([db1, db2, db3], axis=-2)  # column index before K


class VAEPosePrior:
    """The exported RVPoser encoder mean and decoder as a latent pose prior (see the module text)."""

    def __init__(self, encoder_layers, encoder_mean, decoder_layers, activation_slope: float,
                 joints=BODY_JOINTS, input_repr: str = "matrix", name: str = "rvposer", notice: str = "",
                 source: str = "", reconstruction_weight: float = RECONSTRUCTION_WEIGHT):
        as64 = lambda pair: (np.asarray(pair[0], np.float64), np.asarray(pair[1], np.float64))  # noqa: E731
        self.encoder_layers = [as64(p) for p in encoder_layers]
        self.encoder_mean = as64(encoder_mean)
        self.decoder_layers = [as64(p) for p in decoder_layers]
        self.activation_slope = float(activation_slope)
        self.joints = np.asarray(joints, dtype=np.int64)
        if input_repr not in INPUT_REPRS:
            raise PosePriorError(f"input_repr must be one of {INPUT_REPRS}, got '{input_repr}'")
        self.input_repr = input_repr
        features = 9 if input_repr == "matrix" else 6
        first = self.encoder_layers[0][0] if self.encoder_layers else self.encoder_mean[0]
        if first.shape[1] != features * len(self.joints):
            raise PosePriorError(f"encoder takes {first.shape[1]} inputs, not {features} x {len(self.joints)} joints")
        if self.decoder_layers[-1][0].shape[0] != 6 * len(self.joints):
            raise PosePriorError("decoder must output 6D per joint")
        self.name, self.notice, self.source = name, notice, source
        self.reconstruction_weight = float(reconstruction_weight)
        # One discrete state, no per-state cost: the fitter's max-mixture code then reduces to |z|^2.
        self.component_cost = np.zeros(1)
        self._jacobian_cache: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ file
    @classmethod
    def load(cls, path: str | Path, reconstruction_weight: float = RECONSTRUCTION_WEIGHT) -> "VAEPosePrior":
        path = Path(path)
        arrays = read_prior_arrays(path, VAE_PRIOR_FORMAT, "VAE pose prior")
        pairs = lambda part, count: [(arrays[f"{part}_weight_{i}"], arrays[f"{part}_bias_{i}"])  # noqa: E731
                                     for i in range(count)]
        return cls(pairs("encoder", int(arrays["encoder_layers"])),
                   (arrays["encoder_mean_weight"], arrays["encoder_mean_bias"]),
                   pairs("decoder", int(arrays["decoder_layers"])), float(arrays["activation_slope"]),
                   arrays["joints"], str(arrays["input_repr"]), name=path.stem, notice=str(arrays.get("notice", "")),
                   source=str(arrays.get("source", "")), reconstruction_weight=reconstruction_weight)

    def save(self, path: str | Path, joint_names=None) -> None:
        """Float32 weights (the network trains in float32: nothing is lost but the BN folding's rounding)."""
        arrays = {"format": np.array(VAE_PRIOR_FORMAT), "encoder_layers": np.array(len(self.encoder_layers)),
                  "decoder_layers": np.array(len(self.decoder_layers)),
                  "encoder_mean_weight": self.encoder_mean[0].astype(np.float32),
                  "encoder_mean_bias": self.encoder_mean[1].astype(np.float32),
                  "activation_slope": np.array(self.activation_slope), "latent_dim": np.array(self.latent_dim),
                  "input_repr": np.array(self.input_repr), "joints": self.joints.astype(np.int32),
                  "joint_names": np.array(joint_names if joint_names is not None else [str(j) for j in self.joints]),
                  "notice": np.array(self.notice), "source": np.array(self.source)}
        for part, layers in (("encoder", self.encoder_layers), ("decoder", self.decoder_layers)):
            for i, (weight, bias) in enumerate(layers):
                arrays[f"{part}_weight_{i}"] = weight.astype(np.float32)
                arrays[f"{part}_bias_{i}"] = bias.astype(np.float32)
        np.savez_compressed(path, **arrays)

    # ------------------------------------------------------------------ sizes
    @property
    def dim(self) -> int:
        return 3 * len(self.joints)

    @property
    def latent_dim(self) -> int:
        return self.encoder_mean[0].shape[0]

    @property
    def num_components(self) -> int:
        return 1

    @property
    def means(self) -> np.ndarray:
        """(1, 63) the decoded latent origin: the prior's "mean pose" (what ``smooth_motion`` blends to)."""
        return self.decode(np.zeros((1, self.latent_dim)))

    def body_pose(self, pose: np.ndarray) -> np.ndarray:
        """(B, 24, 3) axis-angle -> (B, 63) the prior's coordinates."""
        return np.asarray(pose)[:, self.joints].reshape(len(pose), -1)

    # ------------------------------------------------------------------ networks
    def _leaky(self, pre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        slope = np.where(pre > 0, 1.0, self.activation_slope)
        return pre * slope, slope

    def _encode_features(self, features: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        hidden, slopes = features, []
        for weight, bias in self.encoder_layers:
            hidden, slope = self._leaky(hidden @ weight.T + bias)
            slopes.append(slope)
        return hidden @ self.encoder_mean[0].T + self.encoder_mean[1], slopes

    def _decode_raw(self, z: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """(B, D) -> (B, P, 6) the decoder's last (linear) layer, and the hidden layers' slopes."""
        hidden, slopes = z, []
        for weight, bias in self.decoder_layers[:-1]:
            hidden, slope = self._leaky(hidden @ weight.T + bias)
            slopes.append(slope)
        weight, bias = self.decoder_layers[-1]
        return (hidden @ weight.T + bias).reshape(len(z), len(self.joints), 6), slopes

    def encode_mean(self, theta: np.ndarray) -> np.ndarray:
        """(B, 63) body axis-angles -> (B, D) the encoder mean."""
        rot = axis_angle_to_matrix(np.asarray(theta, np.float64).reshape(len(theta), -1, 3))
        return self._encode_features(rotation_features(rot, self.input_repr).reshape(len(theta), -1))[0]

    def decode_matrices(self, z: np.ndarray) -> np.ndarray:
        """(B, D) -> (B, P, 3, 3)."""
        return sixd_to_matrix(self._decode_raw(np.asarray(z, np.float64))[0])

    def decode(self, z: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        """(B, D) -> (B, 63) body axis-angles (``component`` is ignored: one decoder)."""
        return matrix_to_axis_angle(self.decode_matrices(z)).reshape(len(z), -1)

    def encoder_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """dz/dtheta (B, D, 63) of the encoder mean w.r.t. the 63 body axis-angles."""
        return self._encoder_mean_and_jacobian(theta)[1]

    def _encoder_mean_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The encoder mean z (B, D) and dz/dtheta (B, D, 63) from one forward pass."""
        theta = np.asarray(theta, np.float64)
        batch, joints = len(theta), len(self.joints)
        angles = theta.reshape(batch, joints, 3)
        rot = axis_angle_to_matrix(angles)
        z, slopes = self._encode_features(rotation_features(rot, self.input_repr).reshape(batch, -1))
        # Reverse mode through the MLP: G = W_mean diag(s_n) W_n ... diag(s_1) W_1.
        grad = np.broadcast_to(self.encoder_mean[0], (batch,) + self.encoder_mean[0].shape)
        for (weight, _), slope in zip(reversed(self.encoder_layers), reversed(slopes)):
            grad = (grad * slope[:, None, :]) @ weight  # (B, D, inputs of this layer)
        # dR/dtheta_i = [J_l(theta) e_i]x R: (B, P, 3(i), 3, 3) -> features (B, P, 3(i), F).
        d_rot = skew(np.swapaxes(left_jacobian(angles), -1, -2)) @ rot[:, :, None]
        d_features = rotation_features(d_rot, self.input_repr)
        grad = grad.reshape(batch, self.latent_dim, joints, -1)
        return z, np.einsum("bzjf,bjif->bzji", grad, d_features).reshape(batch, self.latent_dim, 3 * joints)

    def decoder_jacobian(self, z: np.ndarray) -> np.ndarray:
        """dtheta/dz (B, 63, D) of ``decode``: MLP, Gram-Schmidt, then the log map (d theta = J_l^-1 omega)."""
        z = np.asarray(z, np.float64)
        batch, joints = len(z), len(self.joints)
        six, slopes = self._decode_raw(z)
        grad = np.broadcast_to(np.eye(self.latent_dim), (batch, self.latent_dim, self.latent_dim))
        for (weight, _), slope in zip(self.decoder_layers[:-1], slopes):
            grad = slope[:, :, None] * (weight @ grad)  # forward mode: (B, hidden, D)
        grad = (self.decoder_layers[-1][0] @ grad).reshape(batch, joints, 6, self.latent_dim)
        rot = sixd_to_matrix(six)
        d_rot = sixd_to_matrix_derivative(six, grad)  # (B, P, 3, 3, D)
        spin = np.einsum("bjrmk,bjcm->bjrck", d_rot, rot)  # dR R^T: skew-symmetric
        omega = np.stack([spin[:, :, 2, 1], spin[:, :, 0, 2], spin[:, :, 1, 0]], axis=2)  # (B, P, 3, D)
        angles = matrix_to_axis_angle(rot)
        return (left_jacobian_inverse(angles) @ omega).reshape(batch, 3 * joints, self.latent_dim)

    def prior_residual_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """d residual / d theta: the encoder Jacobian (B, D, 63), with the reconstruction rows
        c (I - dG/dz dz/dtheta) below it when ``reconstruction_weight`` > 0 (B, D + 63, 63)."""
        z, jac = self._encoder_mean_and_jacobian(theta)
        if self.reconstruction_weight <= 0:
            return jac
        through = np.matmul(self.decoder_jacobian(z), jac)  # (B, 63, 63)
        rows = self.reconstruction_weight * (np.eye(self.dim)[None] - through)
        return np.concatenate([jac, rows], axis=1)

    def _jacobian(self, theta: np.ndarray) -> np.ndarray:
        """The residual's Jacobian at ``theta``, reused while the fitter asks at the same pose (its
        gradient and Gauss-Newton blocks come from one linearisation)."""
        cache = self._jacobian_cache
        if cache is not None and cache[0].shape == theta.shape and np.array_equal(cache[0], theta):
            return cache[1]
        jac = self.prior_residual_jacobian(theta)
        self._jacobian_cache = (np.array(theta, copy=True), jac)
        return jac

    @staticmethod
    def _need_theta(theta):
        if theta is None:
            raise PosePriorError("the VAE prior's derivatives depend on the pose: pass theta")
        return np.asarray(theta, np.float64)

    # ------------------------------------------------------------------ the fitter's interface
    def select(self, theta: np.ndarray) -> np.ndarray:
        return np.zeros(len(theta), dtype=np.int64)

    def residual(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        """z(theta) (B, D), the encoder mean, then c (theta - G(z)) (B, 63) when c > 0."""
        z = self.encode_mean(theta)
        if self.reconstruction_weight <= 0:
            return z
        off_manifold = np.asarray(theta, np.float64).reshape(len(theta), -1) - self.decode(z)
        return np.concatenate([z, self.reconstruction_weight * off_manifold], axis=1)

    def residual_jacobian(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        return self._jacobian(self._need_theta(theta))

    def gradient_direction(self, z: np.ndarray, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """J(theta)^T z (B, 63): half the gradient of |z(theta)|^2."""
        return np.einsum("bzi,bz->bi", self._jacobian(self._need_theta(theta)), z)

    def precision(self, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """(B, 63, 63) J^T J: the Gauss-Newton matrix of |z(theta)|^2."""
        jac = self._jacobian(self._need_theta(theta))
        return np.matmul(np.swapaxes(jac, 1, 2), jac)

    def precision_blocks(self, component: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """J^T J as column blocks per joint: (B, P, 63, 3) with [b, j, r, d] = Lambda_b[r, 3j + d]."""
        lam = self.precision(component, theta)
        batch, dim = lam.shape[:2]
        return lam.reshape(batch, dim, dim // 3, 3).transpose(0, 2, 1, 3)

    def energy(self, theta: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
        return (self.residual(theta) ** 2).sum(-1)

    def encode(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.encode_mean(theta), self.select(theta)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 63) poses decoded from z ~ N(0, I)."""
        return self.decode(rng.standard_normal((count, self.latent_dim)))
