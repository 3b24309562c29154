"""Hungarian matcher: the one-to-one assignment of queries to ground-truth boxes.

DETR-style detectors predict a fixed set of Q boxes and are trained against a set of M GT
boxes. Before any loss is computed, each GT box is assigned to exactly one query by solving
the assignment problem (minimum total cost, every GT used once, every query at most once);
the Q - M unassigned queries are trained as background. Because duplicates of one object
cannot both be matched, the network learns to predict each object once and needs no NMS.

Cost of assigning query q to GT m (weights of the reference code):

    C[q, m] = 2.0 * focal_cost(logit[q, label_m]) + 0.25 * || code[q, :8] - gt_code[m, :8] ||_1

(velocity excluded from the cost, no code weights). The assignment is solved per sample with
scipy's `linear_sum_assignment` (the reference's choice), on the CPU; costs are computed with
torch, batched over samples (and decoder layers), on the inputs' device.

One entry point, in DETR's shape: ``matcher(cls_logits [B, Q, C], box_code [B, Q, 10],
gt_labels, gt_code)`` with per-sample GT lists, returning one (query_idx, gt_idx) pair per
sample; a single sample is a batch of one.

Departures from the reference: empty ground truth or zero queries return empty index tensors
(the reference code crashes); the indices come back sorted by query, on the inputs' device;
non-finite costs raise a clear error instead of scipy's.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from msf3d_minimal.loss.focal import focal_cost_table


class HungarianMatcher:
    """One-to-one matching of Q predicted boxes to M GT boxes, per sample.

    Args:
        cls_weight: weight of the focal classification cost (reference: 2.0).
        bbox_weight: weight of the L1 box cost (reference: 0.25).
        alpha, gamma, eps: focal cost parameters (reference: 0.25, 2.0, 1e-12).
        box_dims: code dims in the L1 cost (reference: 8 = cx, cy, log w, log l, cz, log h,
            sin, cos; velocity excluded).
    """

    def __init__(
        self,
        cls_weight: float = 2.0,
        bbox_weight: float = 0.25,
        alpha: float = 0.25,
        gamma: float = 2.0,
        eps: float = 1e-12,
        box_dims: int = 8,
    ):
        self.cls_weight = float(cls_weight)
        self.bbox_weight = float(bbox_weight)
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.eps = float(eps)
        self.box_dims = int(box_dims)

    @classmethod
    def from_config(cls, loss_cfg) -> HungarianMatcher:
        """From a `msf3d_minimal.config.LossConfig` (``cfg.loss``) or a whole `Config`."""
        loss_cfg = getattr(loss_cfg, "loss", loss_cfg)
        return cls(
            cls_weight=loss_cfg.cls_weight,
            bbox_weight=loss_cfg.bbox_weight,
            alpha=loss_cfg.focal_alpha,
            gamma=loss_cfg.focal_gamma,
        )

    def __repr__(self) -> str:
        return (
            f"HungarianMatcher(cls_weight={self.cls_weight}, bbox_weight={self.bbox_weight}, "
            f"alpha={self.alpha}, gamma={self.gamma}, box_dims={self.box_dims})"
        )

    # -- the one entry point ----------------------------------------------------------------
    @torch.no_grad()
    def __call__(self, cls_logits, box_code, gt_labels, gt_code) -> list[tuple[Tensor, Tensor]]:
        """Match the queries of B samples to their GT boxes.

        Args:
            cls_logits: [B, Q, C] classification logits.
            box_code: [B, Q, 10] predicted box codes (cx, cy, log w, log l, cz, log h, sin,
                cos, vx, vy; centers in metres).
            gt_labels: list of B int64 tensors [M_b], classes in [0, C).
            gt_code: list of B tensors [M_b, 10] GT box codes (same encoding).
        Returns:
            list of B pairs (query_idx, gt_idx): int64 tensors of length min(Q, M_b), sorted
            by query, on the inputs' device; query query_idx[k] is assigned to GT gt_idx[k].

        The costs of all samples come from one batched `cost` call (GT padded to the largest
        M_b); each assignment is solved on its own. The GT are validated where they enter the
        loss (`SetCriterion.gt_codes`), not here.
        """
        b, q, _ = cls_logits.shape
        assert box_code.shape[:2] == (b, q) and len(gt_labels) == len(gt_code) == b
        sizes = [int(lab.shape[0]) for lab in gt_labels]
        dev = cls_logits.device
        m = max(sizes, default=0)
        if q == 0 or m == 0:
            empty = torch.empty(0, dtype=torch.int64, device=dev)
            return [(empty, empty.clone()) for _ in range(b)]
        labels = cls_logits.new_zeros((b, m), dtype=torch.int64)  # (B, M), padded
        codes = box_code.new_zeros((b, m, box_code.shape[-1]))  # (B, M, D), padded
        for i, n in enumerate(sizes):
            labels[i, :n] = gt_labels[i].to(dev)
            codes[i, :n] = gt_code[i].to(device=dev, dtype=box_code.dtype)
        cost = self.cost(cls_logits, box_code, labels, codes).cpu().double().numpy()  # (B, Q, M)
        return [self._assign(cost[i, :, :n], dev, i) for i, n in enumerate(sizes)]

    @torch.no_grad()
    def cost(self, cls_logits, box_code, gt_labels, gt_code) -> Tensor:
        """Cost matrices of B samples whose GT are padded to a common M.

        Args:
            cls_logits: [B, Q, C]; box_code: [B, Q, D]; gt_labels: [B, M] int64;
            gt_code: [B, M, D] (D >= box_dims). Padded GT columns give arbitrary costs.
        Returns:
            [B, Q, M] float cost C[b, q, m].
        """
        table = focal_cost_table(cls_logits, self.alpha, self.gamma, self.eps)  # (B, Q, C)
        # Picking the GT classes' columns as a product with the one-hot labels is exact (one
        # term of 1 * x, the others 0 * finite) and much faster than a gather over (B, Q, M).
        onehot = torch.nn.functional.one_hot(gt_labels, table.shape[-1]).to(table)  # (B, M, C)
        d = self.box_dims
        box = torch.cdist(box_code[..., :d], gt_code[..., :d].to(box_code.dtype), p=1)  # (B, Q, M)
        # bbox_weight * box + cls_weight * table @ onehot^T, in one fused call
        return torch.baddbmm(
            box, table, onehot.transpose(1, 2), beta=self.bbox_weight, alpha=self.cls_weight
        )  # (B, Q, M)

    @staticmethod
    def _assign(cost: np.ndarray, device, sample: int):
        """Solve one [Q, M] assignment; indices sorted by query (scipy returns them so)."""
        empty = torch.empty(0, dtype=torch.int64, device=device)
        if cost.shape[0] == 0 or cost.shape[1] == 0:
            return empty, empty.clone()
        if not np.isfinite(cost).all():  # NaN predictions: a training failure, said clearly
            raise ValueError(
                f"HungarianMatcher: sample {sample}: the cost matrix has non-finite entries "
                "(NaN or inf in cls_logits or box_code)"
            )
        rows, cols = linear_sum_assignment(cost)
        return (
            torch.as_tensor(rows, dtype=torch.int64, device=device),
            torch.as_tensor(cols, dtype=torch.int64, device=device),
        )
