"""Forward kinematics of the prior's body joints in torch: the pose -> 24 joint positions that the
RVPoser loss (``rvposer``) and the sample metrics' feature space (``metrics``) both measure.

Below both of them (``kinematics`` <- ``metrics`` <- ``rvposer``); ``rvposer`` re-exports
``joints_from_body_pose``.
"""

from __future__ import annotations

import numpy as np
import torch

from noisetail_addon.core.body import BodyModel
from noisetail_addon.core.fit.prior import BODY_JOINTS
from training.synth.lbs_torch import TorchSkinner, axis_angle_to_matrix


def _rest_skeleton(skinner_or_body, dtype, device) -> tuple[torch.Tensor, list[int]]:
    """(rest joints (J, 3) at the mean shape, parents) of a TorchSkinner or a BodyModel."""
    if isinstance(skinner_or_body, TorchSkinner):
        return skinner_or_body.J_template.to(dtype=dtype, device=device), list(skinner_or_body.parents)
    if isinstance(skinner_or_body, BodyModel):
        return (torch.as_tensor(np.asarray(skinner_or_body.J_template), dtype=dtype, device=device),
                [int(p) for p in skinner_or_body.parents])
    raise TypeError(f"need a TorchSkinner or a BodyModel, got {type(skinner_or_body).__name__}")


def joints_from_body_pose(body_pose: torch.Tensor, skinner_or_body) -> torch.Tensor:
    """(B, 21, 3) axis-angle (or (B, 21, 3, 3) rotations) of the body joints -> (B, J, 3) joint
    positions by forward kinematics: root at identity, zero translation, mean shape (betas 0), the
    joints outside ``BODY_JOINTS`` (the hands) at rest. Differentiable, batched."""
    rest, parents = _rest_skeleton(skinner_or_body, body_pose.dtype, body_pose.device)
    rot = body_pose if body_pose.shape[-2:] == (3, 3) else axis_angle_to_matrix(body_pose)
    batch = rot.shape[0]
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand(batch, 3, 3)
    local = {int(j): rot[:, k] for k, j in enumerate(BODY_JOINTS)}
    rot_world = [eye]
    positions = [rest[0].expand(batch, 3)]
    for j in range(1, len(parents)):
        p = parents[j]
        positions.append(positions[p] + rot_world[p] @ (rest[j] - rest[p]))
        rot_world.append(rot_world[p] @ local[j] if j in local else rot_world[p])
    return torch.stack(positions, dim=1)
