"""Balanced MSE (Ren et al. 2022, "Balanced MSE for Imbalanced Visual Regression"): the ablation's
competing method, in its batch Monte-Carlo (BMC) form adapted to landmark positions.

For a batch of predictions l_i and targets l*_j (normalized coordinates, the layout's joints or all
landmarks, ``loss.bmse_landmarks``), with the isotropic Gaussian noise sigma_n:

    logits_ij = - sum_k |l_ik - l*_jk|^2 / (2 sigma_n^2)
    BMC       = cross_entropy(logits, diagonal) * (2 sigma_n^2).detach()

The cross entropy makes each prediction explain its own target better than the batch's other
targets: a prediction pulled towards the common targets (the bias towards the head of the
distribution) is penalized by exactly the targets it was pulled towards. The detached factor gives
the loss the gradient scale of the summed squared error at small errors (the paper's choice, so
that learning rates carry over); sigma_n is learnt by the cross entropy alone.

Training (``training/train.py``): ``loss.bmse_weight`` > 0 adds ``bmse_weight * BMC`` to the paper's
loss; sigma_n starts at ``loss.bmse_init_sigma`` (default ``DEFAULT_INIT_SIGMA``) and is trained by
the same optimizer in its own parameter group (``loss.bmse_sigma_lr``), checkpointed with the model.
At small errors the Welsch term's gradient is 1 / (2 nu^2) (200 at nu = 0.05) times that of the
summed squared error, so the ablation's ``balanced_bmse`` config uses ``bmse_weight = 200`` to give
BMC the same footing. Off by default (weight 0): default runs are unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Normalized units (the cube is 1 wide): between the per-joint error of an untrained model (~0.3)
# and the Welsch scale nu = 0.05; sigma_n is learnt from there.
DEFAULT_INIT_SIGMA = 0.1
DEFAULT_SIGMA_LR = 1e-2  # sigma_n's own learning rate (Ren et al. train it in a separate group)
LANDMARK_SETS = ("joints", "all")


def bmc_loss(pred: torch.Tensor, target: torch.Tensor, noise_var: torch.Tensor) -> torch.Tensor:
    """BMC loss of predictions and targets (B, K, 3) with noise variance sigma_n^2 (a scalar tensor)."""
    pred, target = pred.float().flatten(1), target.float().flatten(1)
    squared = (pred[:, None] - target[None]).pow(2).sum(-1)  # (B, B): |l_i - l*_j|^2 summed over landmarks
    logits = -squared / (2.0 * noise_var)
    labels = torch.arange(pred.shape[0], device=pred.device)
    return F.cross_entropy(logits, labels) * (2.0 * noise_var).detach()


class BalancedMSE(torch.nn.Module):
    """BMC with a learnable noise scale sigma_n (a parameter: optimize and checkpoint it)."""

    def __init__(self, init_sigma: float = DEFAULT_INIT_SIGMA, landmarks: str = "joints"):
        super().__init__()
        if landmarks not in LANDMARK_SETS:
            raise ValueError(f"bmse landmarks must be one of {LANDMARK_SETS}, got '{landmarks}'")
        self.landmarks = landmarks
        self.noise_sigma = torch.nn.Parameter(torch.tensor(float(init_sigma)))

    def forward(self, pred: torch.Tensor, target: torch.Tensor, num_markers: int = 0) -> torch.Tensor:
        """pred, target (B, L, 3) in landmark order (markers then joints)."""
        if self.landmarks == "joints":
            pred, target = pred[:, num_markers:], target[:, num_markers:]
        return bmc_loss(pred, target, self.noise_sigma.float() ** 2)
