"""The two training objectives of the paper, on the model's training outputs.

Stage 1 (`matching_loss`): negative log-likelihood of the ground-truth assignment at every
layer (deep supervision), plus the unmatchable terms with weight 1/2 per image:
    L = -1/N sum_n ( mean_{(i,j) in M} log P_ij + 1/2 mean_{i in A~} log(1 - sigma_i)
                     + 1/2 mean_{j in B~} log(1 - sigma_j) )
Stage 2 (`confidence_loss`): binary cross-entropy of each layer's confidence, label = "the
match of this point at layer n equals its match at the last layer", the rare points whose
match still changes weighted `change_weight` times (a stage's `loss_options`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the last dims per pair; pairs without any element contribute zero."""
    dims = tuple(range(1, values.ndim))
    return (values * mask).sum(dims) / mask.sum(dims).clamp(min=1)


def assignment_nll(
    log_assignment: torch.Tensor,
    gt_matches0: torch.Tensor,
    gt_matches1: torch.Tensor,
    unmatchable_weight: float = 0.5,
) -> tuple[torch.Tensor, dict]:
    """Per-pair NLL of one layer's B x (M+1) x (N+1) log assignment. gt: index, -1 = unmatchable,
    -2 = ignored. Each image's unmatchable term weighs `unmatchable_weight` (LightGlue: 1/2)."""
    m, n = log_assignment.shape[1] - 1, log_assignment.shape[2] - 1
    positive0 = gt_matches0 >= 0
    matched = log_assignment[:, :m, :n].gather(2, gt_matches0.clamp(min=0)[..., None])[..., 0]
    nll_pos = -_masked_mean(matched, positive0.float())
    unmatchable0 = (gt_matches0 == -1).float()
    unmatchable1 = (gt_matches1 == -1).float()
    nll_neg0 = -_masked_mean(log_assignment[:, :m, -1], unmatchable0)
    nll_neg1 = -_masked_mean(log_assignment[:, -1, :n], unmatchable1)
    nll_neg = unmatchable_weight * (nll_neg0 + nll_neg1)
    return nll_pos + nll_neg, {"nll_pos": nll_pos.detach(), "nll_neg": nll_neg.detach()}


def soft_assignment_nll(
    log_assignment: torch.Tensor, teacher: torch.Tensor, unmatchable_weight: float = 0.5
) -> torch.Tensor:
    """`assignment_nll` with a teacher's assignment probabilities as soft labels: its matches
    weigh each entry of the M x N part, its unmatchable probabilities each dustbin entry."""
    weights = teacher.exp()
    m, n = log_assignment.shape[1] - 1, log_assignment.shape[2] - 1
    nll_pos = -_masked_mean(log_assignment[:, :m, :n], weights[:, :m, :n])
    nll_neg0 = -_masked_mean(log_assignment[:, :m, -1], weights[:, :m, -1])
    nll_neg1 = -_masked_mean(log_assignment[:, -1, :n], weights[:, -1, :n])
    return nll_pos + unmatchable_weight * (nll_neg0 + nll_neg1)


def matching_loss(
    outputs: dict, batch: dict, unmatchable_weight: float = 0.5, distill_weight: float = 0.0
) -> tuple[torch.Tensor, dict]:
    """Stage 1: the NLL averaged over all layers; with `distill_weight` and a teacher's last
    log assignment in the batch (`teacher_log_assignment`, training only), plus that weight
    times the NLL of the teacher's soft assignment, so that what the teacher knows is kept."""
    per_layer = [
        assignment_nll(la, batch["gt_matches0"], batch["gt_matches1"], unmatchable_weight)
        for la in outputs["log_assignments"]
    ]
    loss = torch.stack([nll for nll, _ in per_layer]).mean(0).mean()
    metrics = {"last_layer_nll": per_layer[-1][0].detach().mean()}
    metrics.update({k: v.mean() for k, v in per_layer[-1][1].items()})
    teacher = batch.get("teacher_log_assignment")
    if distill_weight and teacher is not None:
        layers, w = outputs["log_assignments"], unmatchable_weight
        distill = torch.stack([soft_assignment_nll(la, teacher, w) for la in layers])
        distill = distill.mean()
        loss = loss + distill_weight * distill
        metrics["distill_nll"] = distill.detach()
    metrics["loss"] = loss.detach()
    return loss, metrics


def ranking_auc(scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Probability that a random positive scores above a random negative, ties counting half
    (0.5: no ranking, as for a constant score; NaN without both classes)."""
    scores, labels = scores.float().flatten(), labels.bool().flatten()
    positives, negatives = int(labels.sum()), int((~labels).sum())
    if positives == 0 or negatives == 0:
        return torch.tensor(float("nan"))
    _, inverse, counts = torch.unique(scores, return_inverse=True, return_counts=True)
    last = counts.cumsum(0).to(scores.dtype)
    ranks = (last - (counts - 1) / 2)[inverse]  # ties share their mean rank
    return (ranks[labels].sum() - positives * (positives + 1) / 2) / (positives * negatives)


def confidence_loss(
    outputs: dict, batch: dict, change_weight: float = 1.0
) -> tuple[torch.Tensor, dict]:
    """Stage 2: BCE on 'this layer's match (or no-match) already equals the last layer's'.
    Points whose match still changes are rare (about 2% here): their terms weigh
    `change_weight` times more, so that the heads learn to single them out rather than
    calling every point final (docs/model_card.md). Metrics: accuracy, the share of points
    labelled final (the accuracy of a head that calls every point final), and the ranking AUC
    of final against changing points."""
    final = outputs["log_assignments"][-1].detach()
    final0, final1 = final[:, :-1, :].argmax(2), final[:, :, :-1].argmax(1)
    mask0 = batch["image0"]["mask"]
    valid0, valid1 = mask0.float(), batch["image1"]["mask"].float()
    losses, accuracies, final_shares, aucs = [], [], [], []
    for layer, (logits0, logits1) in enumerate(
        zip(outputs["confidence_logits0"], outputs["confidence_logits1"], strict=True)
    ):
        now = outputs["log_assignments"][layer].detach()
        same0 = (now[:, :-1, :].argmax(2) == final0).float()
        same1 = (now[:, :, :-1].argmax(1) == final1).float()
        weight0, weight1 = (change_weight - (change_weight - 1) * same for same in (same0, same1))
        bce0 = F.binary_cross_entropy_with_logits(
            logits0.float(), same0, weight=weight0, reduction="none"
        )
        bce1 = F.binary_cross_entropy_with_logits(
            logits1.float(), same1, weight=weight1, reduction="none"
        )
        losses.append((_masked_mean(bce0, valid0) + _masked_mean(bce1, valid1)) / 2)
        correct0 = ((logits0 > 0).float() == same0).float()
        accuracies.append(_masked_mean(correct0, valid0))
        final_shares.append(_masked_mean(same0, valid0))
        aucs.append(ranking_auc(logits0.detach()[mask0], same0[mask0]))
    loss = torch.stack(losses).mean()
    return loss, {
        "loss": loss.detach(),
        "confidence_accuracy": torch.stack(accuracies).mean(),
        "confidence_final_share": torch.stack(final_shares).mean(),
        "confidence_auc": torch.stack(aucs).nanmean(),
    }


LOSSES = {"matching": matching_loss, "confidence": confidence_loss}
