"""Set criterion: the DETR-style loss over every decoder layer of MSF3DDETR.

For each decoder layer l and sample b (weights and constants of the reference code):

1. match the Q queries to the M GT boxes with the `HungarianMatcher`;
2. classification: sigmoid focal loss (alpha 0.25, gamma 2) over all Q x C logits, the
   target of a matched query being the one-hot of its GT class and of every other query the
   all-zero vector (background); weight 2.0;
3. regression: L1 between the matched queries' codes and their GT codes, with code weights
   (1, 1, 1, 1, 1, 1, 1, 1, 0.2, 0.2) (velocity down-weighted); weight 0.25;
4. both sums divided by N = max(number of matched queries in the batch, 1), where N is
   averaged over processes when torch.distributed is initialised (every process then uses
   the same normaliser, as DETR3D's reduce_mean does);
5. the layers are added with equal weight.

GT targets: each target gives ``gt_labels`` [M] int64 and either ``gt_code`` [M, 10]
(precomputed codes, used as they are) or ``gt_boxes`` [M, 9] (x, y, z, w, l, h, yaw, vx, vy
in LIDAR_TOP), encoded with the criterion's ``box_coder`` (default
`msf3d_minimal.models.BoxCoder`). ``gt_code`` wins when both are present.

Departures from the reference: empty GT gives a box loss of exactly 0 (still attached to the
graph) instead of a crash; GT codes with NaN raise an error instead of being masked (the
dataset already replaces NaN velocities by 0).
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn

from msf3d_minimal.loss.focal import sigmoid_focal_loss
from msf3d_minimal.loss.matcher import HungarianMatcher

CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)


class SetCriterion(nn.Module):
    """Hungarian set loss summed over decoder layers.

    Args:
        matcher: a `HungarianMatcher` (default: the reference weights).
        num_classes: number of classes C of the logits.
        cls_weight: weight of the focal loss (reference: 2.0).
        bbox_weight: weight of the L1 loss (reference: 0.25).
        alpha, gamma: focal loss parameters (reference: 0.25, 2.0).
        code_weights: per-dim weights of the L1 loss (reference: 1 x 8, 0.2 x 2).
        box_coder: encodes ``gt_boxes`` [M, 9] into codes when a target has no ``gt_code``.
    """

    def __init__(
        self,
        matcher: HungarianMatcher | None = None,
        num_classes: int = 10,
        cls_weight: float = 2.0,
        bbox_weight: float = 0.25,
        alpha: float = 0.25,
        gamma: float = 2.0,
        code_weights=CODE_WEIGHTS,
        box_coder=None,
    ):
        super().__init__()
        self.matcher = matcher if matcher is not None else HungarianMatcher()
        self.num_classes = int(num_classes)
        self.cls_weight = float(cls_weight)
        self.bbox_weight = float(bbox_weight)
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32))
        self.box_coder = box_coder

    @classmethod
    def from_config(cls, loss_cfg, num_classes: int = 10, box_coder=None) -> SetCriterion:
        """From a `msf3d_minimal.config.LossConfig` (``cfg.loss``) or a whole `Config` (then
        ``num_classes`` comes from ``cfg.head`` and the box coder uses ``cfg.data.pc_range``)."""
        if hasattr(loss_cfg, "loss"):
            cfg, loss_cfg = loss_cfg, loss_cfg.loss
            num_classes = cfg.head.num_classes
            if box_coder is None:
                box_coder = _default_coder(cfg.data.pc_range, cfg.head.post_center_range)
        return cls(
            matcher=HungarianMatcher.from_config(loss_cfg),
            num_classes=num_classes,
            cls_weight=loss_cfg.cls_weight,
            bbox_weight=loss_cfg.bbox_weight,
            alpha=loss_cfg.focal_alpha,
            gamma=loss_cfg.focal_gamma,
            code_weights=loss_cfg.code_weights,
            box_coder=box_coder,
        )

    # -- targets ---------------------------------------------------------------------------
    def gt_codes(self, targets, batch_size: int, device):
        """Normalise ``targets`` to (labels list [M_b] int64, codes list [M_b, 10]).

        ``targets``: a list of B dicts, or one dict of B-long lists (a collated batch), with
        ``gt_labels`` and ``gt_code`` or ``gt_boxes`` (see the module docstring).
        """
        if isinstance(targets, dict):
            keys = [k for k in ("gt_labels", "gt_code", "gt_boxes") if k in targets]
            targets = [{k: targets[k][b] for k in keys} for b in range(len(targets["gt_labels"]))]
        if len(targets) != batch_size:
            raise ValueError(
                f"SetCriterion: {batch_size} samples predicted, {len(targets)} targets"
            )
        labels, codes = [], []
        for b, t in enumerate(targets):
            if "gt_labels" not in t:
                raise KeyError(f"SetCriterion: target {b} has no 'gt_labels'")
            lab = torch.as_tensor(t["gt_labels"], device=device)  # (M,)
            if lab.dim() != 1 or lab.is_floating_point() or lab.is_complex():
                raise ValueError(
                    f"SetCriterion: target {b}: gt_labels must be an integer tensor [M], got "
                    f"{tuple(lab.shape)} {lab.dtype}"
                )
            lab = lab.long()
            if "gt_code" in t:
                code = torch.as_tensor(t["gt_code"], device=device).float()  # (M, 10)
            elif "gt_boxes" in t:
                coder = self.box_coder if self.box_coder is not None else _default_coder()
                boxes = torch.as_tensor(t["gt_boxes"], device=device).float()  # (M, 9)
                if boxes.dim() != 2 or boxes.shape[1] != 9:
                    raise ValueError(
                        f"SetCriterion: target {b} 'gt_boxes' must be [M, 9], got "
                        f"{tuple(boxes.shape)}"
                    )
                code = coder.encode(boxes)  # (M, 10)
            else:
                raise KeyError(f"SetCriterion: target {b} needs 'gt_code' [M, 10] or 'gt_boxes'")
            if code.dim() != 2 or code.shape[0] != lab.shape[0]:
                raise ValueError(
                    f"SetCriterion: target {b}: {lab.shape[0]} labels but GT codes of shape "
                    f"{tuple(code.shape)}"
                )
            if code.shape[1] != self.code_weights.numel():
                raise ValueError(
                    f"SetCriterion: target {b}: gt_code must be [M, {self.code_weights.numel()}]"
                    f", got {tuple(code.shape)}"
                )
            if not torch.isfinite(code).all():
                raise ValueError(f"SetCriterion: target {b}: GT codes contain NaN or inf")
            if lab.numel() and (lab.min() < 0 or lab.max() >= self.num_classes):
                raise ValueError(
                    f"SetCriterion: target {b}: gt_labels must lie in [0, {self.num_classes}),"
                    f" got [{int(lab.min())}, {int(lab.max())}]"
                )
            labels.append(lab)
            codes.append(code)
        return labels, codes

    # -- matching --------------------------------------------------------------------------
    def match(self, cls_logits, box_code, labels, codes):
        """Per layer and sample matches: a list of L lists of B (query_idx, gt_idx) pairs.

        All L x B cost matrices are computed in one batched call."""
        num_layers, b, q, c = cls_logits.shape
        flat = self.matcher(
            cls_logits.detach().reshape(num_layers * b, q, c),
            box_code.detach().reshape(num_layers * b, q, -1),
            labels * num_layers,
            codes * num_layers,
        )
        return [flat[layer * b : (layer + 1) * b] for layer in range(num_layers)]

    # -- loss ------------------------------------------------------------------------------
    def forward(self, outputs: dict, targets) -> dict:
        """Loss of every decoder layer.

        Args:
            outputs: dict with ``cls_logits`` [L, B, Q, C] and ``box_code`` [L, B, Q, 10]
                (a single layer [B, Q, ...] is accepted as L = 1).
            targets: B targets (see `gt_codes`).
        Returns:
            dict of scalar tensors: ``loss_cls``, ``loss_bbox`` (last layer), ``d{l}.loss_cls``,
            ``d{l}.loss_bbox`` for layers l = 0 .. L-2, and ``loss`` (sum of all of them).
        """
        cls_logits, box_code = outputs["cls_logits"], outputs["box_code"]
        if cls_logits.dim() == 3:
            cls_logits, box_code = cls_logits[None], box_code[None]
        if cls_logits.dim() != 4 or box_code.shape[:3] != cls_logits.shape[:3]:
            raise ValueError(
                "SetCriterion: need cls_logits [L, B, Q, C] and box_code [L, B, Q, 10], got "
                f"{tuple(cls_logits.shape)} and {tuple(box_code.shape)}"
            )
        if cls_logits.shape[-1] != self.num_classes:
            raise ValueError(
                f"SetCriterion: cls_logits has {cls_logits.shape[-1]} classes, expected "
                f"{self.num_classes}"
            )
        if box_code.shape[-1] != self.code_weights.numel():
            raise ValueError(
                f"SetCriterion: box_code has {box_code.shape[-1]} dims, code_weights has "
                f"{self.code_weights.numel()}"
            )
        num_layers, b, q, _ = cls_logits.shape
        labels, codes = self.gt_codes(targets, b, cls_logits.device)
        matches = self.match(cls_logits, box_code, labels, codes)
        norm = self.normaliser(sum(min(q, len(lab)) for lab in labels), cls_logits.device)

        losses = {}
        for layer in range(num_layers):
            prefix = "" if layer == num_layers - 1 else f"d{layer}."
            loss_cls, loss_bbox = self.layer_loss(
                cls_logits[layer], box_code[layer], labels, codes, matches[layer], norm
            )
            losses[prefix + "loss_cls"] = loss_cls
            losses[prefix + "loss_bbox"] = loss_bbox
        losses["loss"] = sum(losses.values())
        return losses

    def layer_loss(self, cls_logits, box_code, labels, codes, matches, norm):
        """(focal loss, L1 loss) of one layer: cls_logits [B, Q, C], box_code [B, Q, 10]."""
        batch_idx = torch.cat([torch.full_like(qi, i) for i, (qi, _) in enumerate(matches)])  # (N,)
        query_idx = torch.cat([qi for qi, _ in matches])  # (N,)
        target_labels = torch.cat([labels[i][gi] for i, (_, gi) in enumerate(matches)])  # (N,)
        target_codes = torch.cat([codes[i][gi] for i, (_, gi) in enumerate(matches)])  # (N, 10)

        # Classification: one-hot at the matched (sample, query, class), zeros elsewhere.
        onehot = torch.zeros_like(cls_logits)  # (B, Q, C)
        onehot[batch_idx, query_idx, target_labels] = 1.0
        focal = sigmoid_focal_loss(cls_logits, onehot, self.alpha, self.gamma)  # (B, Q, C)
        loss_cls = self.cls_weight * focal.sum() / norm

        # Regression on matched queries only; with no match the empty sum is an attached 0.
        pred = box_code[batch_idx, query_idx]  # (N, 10)
        l1 = (pred - target_codes.to(pred.dtype)).abs() * self.code_weights.to(pred)  # (N, 10)
        loss_bbox = self.bbox_weight * l1.sum() / norm
        return loss_cls, loss_bbox

    @staticmethod
    def normaliser(num_matched: int, device) -> torch.Tensor:
        """max(mean over processes of the number of matched queries, 1) as a float tensor."""
        n = torch.tensor(float(num_matched), device=device)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(n)
            n = n / dist.get_world_size()
        return n.clamp(min=1.0)


def _default_coder(*args):
    from msf3d_minimal.models.box_coder import BoxCoder

    return BoxCoder(*args)
