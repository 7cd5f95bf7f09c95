"""Augmentations of body parameters (paper supplement, "Augmentations"), batched in torch.

Shape: with ``shape_prob``, beta' = beta + u with u ~ U(-1, 1) per coefficient, then 0-2 randomly
chosen coefficients are redrawn from N(0, 1).

Handedness flip: the motion is mirrored through the body's sagittal plane (x -> -x). For a
mirror-symmetric body, mirroring every posed point equals posing the *parameters*
``theta'_j = M(theta_{partner(j)})``, where partner swaps left_* and right_* joints and ``M`` maps an
axis-angle (a, b, c) to (a, -b, -c) (conjugation by diag(-1, 1, 1)); the root translation becomes
``t' = S (J0 + t) - J0`` (S = diag(-1, 1, 1), J0 the rest pelvis: t_x -> -t_x when the pelvis is
on the symmetry plane, as on every SMPL-family body).

Because the flip acts on the parameters and the landmarks are then skinned from them, every
target is labelled correctly by construction: LFHD is wherever the left forehead of the mirrored
motion is. This is the same as mirroring the points and swapping L*/R* labels
(``mirror_label_permutation``; ``tests/test_synth.py`` checks the equivalence on a symmetric
layout), but it also handles *non-symmetric* layouts right: a marker with no partner (CMU's RBAC,
placed on the right only so a solver can tell left from right) stays on the body's right in the
flipped sample too, exactly as it would be in a real capture of the mirrored motion. No layout
has to be symmetric.

Yaw: the whole motion is turned about +y through the world origin: root rotation R_y R_0 and
``t' = R_y (J0 + t) - J0``.
"""

from __future__ import annotations

import math

import torch

from noisetail_addon.core.infer.real_check import mirror_partners

from .config import AugmentConfig
from .lbs_torch import axis_angle_to_quaternion, quaternion_multiply, quaternion_to_axis_angle, yaw_matrix

# Reflection x -> -x applied to axis-angle vectors: (a, b, c) -> (a, -b, -c).
MIRROR_AXIS_ANGLE = (1.0, -1.0, -1.0)
MIRROR_POINT = (-1.0, 1.0, 1.0)


def mirror_label_permutation(labels) -> list[int]:
    """Index of each label's mirror partner (itself if it has none): joints ``left_*``/``right_*``,
    markers ``L*``/``R*`` by name (LFHD <-> RFHD). A label is paired only if its partner exists,
    so an unpaired side marker (e.g. RBAC without LBAC) maps to itself. The rule is
    ``core.infer.real_check.mirror_partners`` (the real-take metrics pair labels the same way)."""
    return [int(i) for i in mirror_partners(labels)]


def mirror_points(points: torch.Tensor, perm) -> torch.Tensor:
    """Point-level mirror: reflect x and swap the partner labels (landmarks (B, L, 3))."""
    return points[:, perm] * points.new_tensor(MIRROR_POINT)


def flip_pose(pose: torch.Tensor, trans: torch.Tensor, pelvis_rest: torch.Tensor,
              joint_perm) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror (B, J, 3) axis-angle poses and (B, 3) translations; ``pelvis_rest`` (B, 3) is J0."""
    sign = pose.new_tensor(MIRROR_AXIS_ANGLE)
    point = pose.new_tensor(MIRROR_POINT)
    return pose[:, joint_perm] * sign, (pelvis_rest + trans) * point - pelvis_rest


def yaw_pose(pose: torch.Tensor, trans: torch.Tensor, pelvis_rest: torch.Tensor,
             angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Turn (B, J, 3) poses and (B, 3) translations by ``angle`` (B,) radians about +y."""
    half = 0.5 * angle
    q_yaw = torch.stack([torch.cos(half), torch.zeros_like(half), torch.sin(half), torch.zeros_like(half)], dim=-1)
    root = quaternion_to_axis_angle(quaternion_multiply(q_yaw, axis_angle_to_quaternion(pose[:, 0])))
    pose = torch.cat([root[:, None], pose[:, 1:]], dim=1)
    trans = (yaw_matrix(angle) @ (pelvis_rest + trans)[..., None])[..., 0] - pelvis_rest
    return pose, trans


def bernoulli(prob: float, batch: int, gen: torch.Generator, device) -> torch.Tensor:
    return torch.rand(batch, generator=gen, device=device) < prob


def uniform_int(low: int, high: int, batch: int, gen: torch.Generator, device) -> torch.Tensor:
    """(B,) integers uniform on {low, ..., high} inclusive."""
    return torch.randint(int(low), int(high) + 1, (batch,), generator=gen, device=device)


def random_subset(valid: torch.Tensor, count: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """(B, N) bool: ``count`` (B,) entries chosen uniformly among the True entries of ``valid``
    (all of them when fewer)."""
    keys = torch.rand(valid.shape, generator=gen, device=valid.device)
    keys = torch.where(valid, keys, torch.full_like(keys, 2.0))  # invalid entries rank last
    rank = keys.argsort(dim=-1).argsort(dim=-1)
    return valid & (rank < count[:, None])


def augment_shape(betas: torch.Tensor, config: AugmentConfig,
                  gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (augmented betas (B, S), applied (B,) bool)."""
    batch, dims = betas.shape
    applied = bernoulli(config.shape_prob, batch, gen, betas.device)
    shifted = betas + (2.0 * torch.rand(betas.shape, generator=gen, device=betas.device) - 1.0) * config.shape_shift
    redraw_count = uniform_int(*config.shape_redraw, batch, gen, betas.device)
    redraw = random_subset(torch.ones_like(betas, dtype=torch.bool), redraw_count, gen)
    shifted = torch.where(redraw, torch.randn(betas.shape, generator=gen, device=betas.device), shifted)
    return torch.where(applied[:, None], shifted, betas), applied


def augment_pose(pose, trans, pelvis_rest, config: AugmentConfig, joint_perm, gen: torch.Generator):
    """Handedness flip (``flip_prob``) then random yaw. -> pose, trans, flipped (B,), yaw (B,)."""
    batch, device = pose.shape[0], pose.device
    flipped = bernoulli(config.flip_prob, batch, gen, device)
    mirrored_pose, mirrored_trans = flip_pose(pose, trans, pelvis_rest, joint_perm)
    pose = torch.where(flipped[:, None, None], mirrored_pose, pose)
    trans = torch.where(flipped[:, None], mirrored_trans, trans)
    angle = torch.zeros(batch, device=device, dtype=pose.dtype)
    if config.yaw:
        angle = (2.0 * torch.rand(batch, generator=gen, device=device, dtype=pose.dtype) - 1.0) * math.pi
        pose, trans = yaw_pose(pose, trans, pelvis_rest, angle)
    return pose, trans, flipped, angle
