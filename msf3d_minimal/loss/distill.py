"""Set-to-set knowledge distillation: a teacher's detections become the student's targets.

MSF3DDETR (paper, +0.007 mAP) distils a teacher with the same head into a student by
treating the teacher's predicted set as a second set of ground truth, matched to the
student's queries with the same Hungarian matcher and trained with the same focal + L1 loss.
No implementation was released; this project's choices (documented, configurable):

1. Teacher set = the teacher's last decoder layer. A query enters the set when its best
   class score sigmoid(max_c logit) is above ``score_thr`` (``cfg.loss.distill_score_thr``,
   default 0.3); its label is that best class and its target code is the teacher's box code
   (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy), detached. (Hard labels, not soft
   scores: the paper reuses the GT losses unchanged, and those take one-hot targets.)
2. The student's every decoder layer is matched against the teacher set and gets the
   `SetCriterion` loss; every term is multiplied by ``weight`` (``cfg.loss.distill_weight``).
3. Keys carry the prefix ``distill.`` (``distill.loss_cls``, ``distill.d0.loss_bbox``, ...,
   ``distill.loss`` = their sum). With GT targets given, the GT loss keys are returned too
   and ``loss`` = GT loss + ``distill.loss``, so one ``loss.backward()`` trains on both.

A teacher set that is empty for a sample makes every student query background there, exactly
like a GT-free sample.
"""

from __future__ import annotations

import torch
from torch import nn

from msf3d_minimal.loss.criterion import SetCriterion


@torch.no_grad()
def teacher_targets(teacher_outputs: dict, score_thr: float = 0.3) -> list[dict]:
    """The teacher's confident detections as targets, one dict per sample.

    Args:
        teacher_outputs: dict with ``cls_logits`` [L, B, Q, C] and ``box_code`` [L, B, Q, 10]
            (or [B, Q, ...] for a single layer); only the last layer is used.
        score_thr: keep queries whose best sigmoid class score is > score_thr.
    Returns:
        B dicts with ``gt_labels`` [K_b] int64, ``gt_code`` [K_b, 10] and ``scores`` [K_b].
    """
    cls_logits, box_code = teacher_outputs["cls_logits"], teacher_outputs["box_code"]
    if cls_logits.dim() == 4:
        cls_logits, box_code = cls_logits[-1], box_code[-1]
    if cls_logits.dim() != 3 or box_code.shape[:2] != cls_logits.shape[:2]:
        raise ValueError(
            "teacher_targets: need cls_logits [L, B, Q, C] and box_code [L, B, Q, 10], got "
            f"{tuple(teacher_outputs['cls_logits'].shape)} and "
            f"{tuple(teacher_outputs['box_code'].shape)}"
        )
    scores, labels = cls_logits.sigmoid().max(dim=-1)  # (B, Q) each
    keep = scores > score_thr  # (B, Q)
    return [
        {
            "gt_labels": labels[b][keep[b]],
            "gt_code": box_code[b][keep[b]],
            "scores": scores[b][keep[b]],
        }
        for b in range(cls_logits.shape[0])
    ]


class DistillationLoss(nn.Module):
    """Set-to-set distillation loss (see the module docstring).

    Args:
        criterion: the `SetCriterion` whose matcher and losses are reused (default: reference).
        weight: multiplies every distillation term (``cfg.loss.distill_weight``).
        score_thr: teacher score threshold (``cfg.loss.distill_score_thr``).
    """

    def __init__(self, criterion: SetCriterion | None = None, weight: float = 1.0, score_thr=0.3):
        super().__init__()
        self.criterion = criterion if criterion is not None else SetCriterion()
        self.weight = float(weight)
        self.score_thr = float(score_thr)

    @classmethod
    def from_config(cls, loss_cfg, criterion: SetCriterion | None = None) -> DistillationLoss:
        """From ``cfg.loss`` or a whole `Config` (weight and threshold from the loss section)."""
        crit = criterion if criterion is not None else SetCriterion.from_config(loss_cfg)
        loss_cfg = getattr(loss_cfg, "loss", loss_cfg)
        return cls(crit, loss_cfg.distill_weight, loss_cfg.distill_score_thr)

    def forward(self, student_outputs: dict, teacher_outputs: dict, targets=None) -> dict:
        """Distillation loss, plus the GT loss when ``targets`` is given.

        Args:
            student_outputs, teacher_outputs: model outputs (``cls_logits`` [L, B, Q, C],
                ``box_code`` [L, B, Q, 10]); the teacher's are not differentiated.
            targets: optional GT targets for `SetCriterion`.
        Returns:
            ``distill.<key>`` for every key of `SetCriterion` (weighted; ``distill.loss`` their
            sum); with targets also the GT keys, and ``loss`` = GT ``loss`` + ``distill.loss``.
        """
        teacher = teacher_targets(teacher_outputs, self.score_thr)
        raw = self.criterion(student_outputs, teacher)
        out = {f"distill.{k}": self.weight * v for k, v in raw.items()}
        if targets is not None:
            gt = self.criterion(student_outputs, targets)
            out.update(gt)
            out["loss"] = gt["loss"] + out["distill.loss"]
        return out
