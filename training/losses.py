"""The training losses (paper, Eq. 3 and the supplement's Eq. 1) per model family.

UNet, per sample, summed over landmarks:

    rho * ( lambda * JS(H_gt, softmax(H_est)) + Welsch_nu(l_gt, l_est) ),
    Welsch_nu(x) = 1 - exp(-|x|^2 / (2 nu^2))  on normalized 3D coordinates, nu = 0.05,

with the JS divergence of each landmark averaged over the two views and ``rho`` the sample's weight.
The point-attention family keeps the Welsch term and replaces JS on heatmaps by the cross-entropy
of each marker's assignment over the cloud's points plus the no-point slot (the point-cloud form of
the same supervision: where the marker's mass must go); see ``point_landmark_loss``.
"""

from __future__ import annotations

import math

import torch

LN2 = math.log(2.0)


def js_divergence(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Jensen-Shannon divergence (nats) between target maps (..., R, R) (each summing to 1) and the
    spatial softmax of ``logits`` (..., R, R) -> (...). The reference form; training uses
    ``js_from_profiles`` (the same value, fewer passes over the maps)."""
    log_q = torch.log_softmax(logits.float().flatten(-2), dim=-1)
    p = target.float().flatten(-2)
    q = log_q.exp()
    log_m = _safe_log(0.5 * (p + q))
    kl_pm = torch.xlogy(p, p).sum(-1) - (p * log_m).sum(-1)
    kl_qm = (q * (log_q - log_m)).sum(-1)
    return 0.5 * (kl_pm + kl_qm)


def _safe_log(x: torch.Tensor) -> torch.Tensor:
    """log with a finite value (and zero gradient) at 0: where a softmax probability underflows to
    0 in the target's empty tail, M = 0 and xlogy's gradient (-inf) times dq/dlog q (= 0) is NaN."""
    return torch.log(x.clamp(min=torch.finfo(x.dtype).tiny))


def js_from_profiles(log_q: torch.Tensor, q: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
    """JS(P, Q) for separable targets P = gy (x) gx (profiles (..., R), each summing to 1) and the
    predicted maps Q (..., R, R) with their logs, as 1/2 (sum P log P + sum Q log Q) - sum M log M,
    M = (P + Q) / 2. The target's entropy is separable (sum gx log gx + sum gy log gy), so the dense
    maps are touched only to form M: a handful of passes instead of a dozen (the loss is ~a third of
    a CPU training step otherwise)."""
    p_ent = torch.xlogy(gx, gx).sum(-1) + torch.xlogy(gy, gy).sum(-1)
    q_ent = (q * log_q).sum(dim=(-2, -1))
    m = 0.5 * (gy[..., :, None] * gx[..., None, :] + q)
    return 0.5 * (p_ent + q_ent) - (m * _safe_log(m)).sum(dim=(-2, -1))


def welsch(pred: torch.Tensor, target: torch.Tensor, nu: float) -> torch.Tensor:
    """1 - exp(-|pred - target|^2 / (2 nu^2)) over the last axis."""
    return 1.0 - torch.exp(-((pred.float() - target.float()) ** 2).sum(-1) / (2.0 * nu * nu))


def landmark_loss(out: dict, batch, loss_cfg, bmse=None) -> tuple[torch.Tensor, dict]:
    """The paper's supervision; returns the batch loss and its parts (detached means). ``bmse``: a
    ``training.balance.bmse.BalancedMSE`` adds ``loss_cfg.bmse_weight`` x its BMC loss. A point
    model's output (it has ``assign_logits``) takes ``point_landmark_loss``."""
    if "assign_logits" in out:
        return point_landmark_loss(out, batch, loss_cfg, bmse)
    if out.get("log_probs") is not None:
        js = js_from_profiles(out["log_probs"], out["probs"], batch.heatmap_x.float(), batch.heatmap_y.float())
    else:
        js = js_divergence(out["logits"], batch.heatmaps)  # (B, V, L)
    if loss_cfg.mask_out_of_view:
        js = js * batch.target_in_view[:, None, :].to(js.dtype)
    js = js.mean(dim=1)  # (B, L): the two views' heatmaps of a landmark
    wl = welsch(out["landmarks"], batch.targets_norm, loss_cfg.welsch_nu)  # (B, L)
    per_sample = (loss_cfg.js_weight * js + loss_cfg.welsch_weight * wl).sum(dim=-1)
    return _weighted_batch_loss(per_sample, out, batch, loss_cfg, bmse, {"js": js, "welsch": wl})


def _weighted_batch_loss(per_sample, out: dict, batch, loss_cfg, bmse, terms: dict) -> tuple[torch.Tensor, dict]:
    """Both families' batch loss from per-sample sums: ``rho``-weighted mean, plus Balanced MSE
    when ``bmse`` is given; parts: each term of ``terms`` (B, L) summed over landmarks, the
    normalized RMSE, BMSE's value and sigma."""
    rho = batch.weights.to(per_sample.dtype)
    loss = (rho * per_sample).mean()
    with torch.no_grad():
        err = (out["landmarks"].float() - batch.targets_norm.float()).norm(dim=-1)
        parts = {name: float(term.sum(-1).mean()) for name, term in terms.items()}
        parts["rmse_norm"] = float(err.pow(2).mean(-1).sqrt().mean())
    if bmse is not None:
        balanced = bmse(out["landmarks"], batch.targets_norm, batch.num_markers)
        loss = loss + loss_cfg.bmse_weight * balanced
        parts.update(bmse=float(balanced.detach()), bmse_sigma=float(bmse.noise_sigma.detach()))
    return loss, parts


def point_landmark_loss(out: dict, batch, loss_cfg, bmse=None) -> tuple[torch.Tensor, dict]:
    """Point-attention supervision, per sample, summed over landmarks:

        rho * ( assign_weight * CE(marker's point | no point, assignment)       markers only
              + welsch_weight * Welsch_nu(l_gt, l_est)
              + coarse_welsch_weight * Welsch_nu_coarse(l_gt, l_est) ),

    the cross-entropy's target the marker's own point in the cloud, or the no-point slot where the
    marker is occluded (so it learns not to grab a ghost); joints are supervised by position only.
    The coarse Welsch term (a wide nu) keeps a gradient on landmarks that are still far off, which
    the narrow one (nu = 0.05, ~10 cm) all but loses; the UNet gets that early pull from JS."""
    from training.models.points import marker_assignment_targets

    logits = out["assign_logits"].float()  # (B, L, N + 1)
    num_points = logits.shape[-1] - 1
    markers = batch.num_markers
    target = marker_assignment_targets(batch, num_points)  # (B, M)
    keep = out["mask"]  # (B, N) the points the model read (models.points.points_from_batch)
    kept = torch.gather(torch.cat([keep, torch.ones_like(keep[:, :1])], dim=1), 1, target) > 0
    target = torch.where(kept, target, torch.full_like(target, num_points))  # a dropped point: no point
    log_p = torch.log_softmax(logits[:, :markers], dim=-1)
    ce = -torch.gather(log_p, 2, target[..., None])[..., 0]  # (B, M)
    wl = welsch(out["landmarks"], batch.targets_norm, loss_cfg.welsch_nu)  # (B, L)
    coarse = welsch(out["landmarks"], batch.targets_norm, loss_cfg.coarse_welsch_nu)
    per_sample = (loss_cfg.assign_weight * ce.sum(-1) + loss_cfg.welsch_weight * wl.sum(-1)
                  + loss_cfg.coarse_welsch_weight * coarse.sum(-1))
    # The assignment cross-entropy goes in the "js" column: the logs and curves keep one layout.
    loss, parts = _weighted_batch_loss(per_sample, out, batch, loss_cfg, bmse, {"js": ce, "welsch": wl})
    with torch.no_grad():
        parts["assign_acc"] = float((log_p.argmax(-1) == target).float().mean())
    return loss, parts
