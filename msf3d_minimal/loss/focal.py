"""Sigmoid focal loss (Lin et al., RetinaNet) and the focal matching cost of DETR3D / MSF3DDETR.

Both work on independent per-class sigmoids (no softmax, no "no object" class): a background
query is a query whose target is the all-zero one-hot vector.

    p_t = p if y = 1 else 1 - p,   alpha_t = alpha if y = 1 else 1 - alpha
    FL(p_t) = -alpha_t (1 - p_t)^gamma log(p_t)

The loss is computed from the logits through `binary_cross_entropy_with_logits` (stable for
large |logit|), which is what mmdetection's `py_sigmoid_focal_loss` does; the matching cost
follows the reference's `FocalLossCost` literally, with ``eps`` inside the logs.

Departure from the reference: none in arithmetic.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Element-wise sigmoid focal loss.

    Args:
        logits: [..., C] raw classification scores.
        targets: [..., C] 0/1 targets (one-hot of the matched GT class, all-zero background).
        alpha: weight of the positives (1 - alpha for the negatives); negative value: no alpha.
        gamma: focusing exponent (0 gives alpha-weighted binary cross-entropy).
    Returns:
        [..., C] loss per element (not reduced).
    """
    if logits.shape != targets.shape:
        raise ValueError(
            f"sigmoid_focal_loss: logits {tuple(logits.shape)} and targets "
            f"{tuple(targets.shape)} differ in shape"
        )
    targets = targets.to(logits.dtype)
    p = logits.sigmoid()
    p_t = p * targets + (1 - p) * (1 - targets)  # probability of the true outcome
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")  # -log(p_t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = loss * (alpha * targets + (1 - alpha) * (1 - targets))
    return loss


def focal_cost_table(
    logits: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0, eps: float = 1e-12
) -> torch.Tensor:
    """Per-class focal matching cost: [..., C] -> [..., C], entry c = the cost of calling the
    query "class c" (see `focal_cost`, which picks the GT classes' columns out of this table)."""
    p = logits.sigmoid()
    neg = (1 - alpha) * p.pow(gamma) * -(1 - p + eps).log()  # cost of "background"
    pos = alpha * (1 - p).pow(gamma) * -(p + eps).log()  # cost of "this class"
    return pos - neg


def focal_cost(
    logits: torch.Tensor,
    labels: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Classification cost of assigning each query to each GT (the reference's FocalLossCost).

    cost[q, m] = alpha (1-p)^gamma (-log(p + eps)) - (1-alpha) p^gamma (-log(1-p + eps)),
    p = sigmoid(logits[q, labels[m]]): the focal loss of calling query q "class labels[m]"
    minus the focal loss of calling it background, so that the cost only measures what the
    assignment changes. (Not multiplied by the cost weight: the matcher does that.)

    Args:
        logits: [B, Q, C] (or [Q, C]) classification logits.
        labels: [B, M] (or [M]) int64 GT classes in [0, C).
    Returns:
        [B, Q, M] (or [Q, M]) cost.
    """
    table = focal_cost_table(logits, alpha, gamma, eps)  # (B, Q, C) or (Q, C)
    if logits.dim() == 2:
        return table[:, labels]  # (Q, M)
    return torch.stack([t[:, lab] for t, lab in zip(table, labels)])  # (B, Q, M)
