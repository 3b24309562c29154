"""Box code of MSF3DDETR and NMS-free top-K decoding.

Box tensor (9, LIDAR_TOP frame): x, y, z, w, l, h, yaw, vx, vy (z = geometric center, l along
the heading, yaw counter-clockwise from +x, velocity in m/s).
Box code (10): cx, cy, log w, log l, cz, log h, sin(yaw), cos(yaw), vx, vy, centers in metres.

Decoding at inference follows the reference code (NMSFreeCoder of DETR3D / MSF3DDETR): sigmoid
scores of one decoder layer, flattened over queries x classes, top-K with K = min(topk, Q x C)
(a query may therefore appear once per class, never twice for the same class), then boxes whose
center lies outside ``post_center_range`` (boundaries inclusive, as in the reference) are
dropped. No score threshold and no NMS.

Departure from the reference: none in behaviour; the reference puts the code assembly in the
head and the decoding in a separate "bbox coder" with the same arithmetic.
"""

from __future__ import annotations

import torch

from msf3d_minimal.constants import PC_RANGE, POST_CENTER_RANGE


class BoxCoder:
    """Encode box tensors [..., 9] into codes [..., 10] and back; decode detections.

    Args:
        pc_range: (x0, y0, z0, x1, y1, z1) model range in metres; normalised reference points
            in [0, 1]^3 map onto it (`denormalize` / `normalize`).
        post_center_range: (x0, y0, z0, x1, y1, z1); decoded centers outside are dropped.
    """

    def __init__(self, pc_range=PC_RANGE, post_center_range=POST_CENTER_RANGE):
        if len(pc_range) != 6 or len(post_center_range) != 6:
            raise ValueError(
                f"pc_range and post_center_range need 6 values, got {len(pc_range)} and "
                f"{len(post_center_range)}"
            )
        self.pc_range = tuple(float(v) for v in pc_range)
        self.post_center_range = tuple(float(v) for v in post_center_range)

    # -- encode / decode -----------------------------------------------------------------
    @staticmethod
    def encode(boxes: torch.Tensor) -> torch.Tensor:
        """boxes [..., 9] (x, y, z, w, l, h, yaw, vx, vy) -> code [..., 10]
        (cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)."""
        if boxes.shape[-1] != 9:
            raise ValueError(f"BoxCoder.encode: boxes must be [..., 9], got {tuple(boxes.shape)}")
        x, y, z, w, l, h, yaw, vx, vy = boxes.unbind(-1)
        code = [x, y, w.log(), l.log(), z, h.log(), yaw.sin(), yaw.cos(), vx, vy]
        return torch.stack(code, dim=-1)  # (..., 10)

    @staticmethod
    def decode(code: torch.Tensor) -> torch.Tensor:
        """code [..., 10] -> boxes [..., 9]; yaw = atan2(sin, cos), sizes = exp(log size)."""
        if code.shape[-1] != 10:
            raise ValueError(f"BoxCoder.decode: code must be [..., 10], got {tuple(code.shape)}")
        cx, cy, lw, ll, cz, lh, s, c, vx, vy = code.unbind(-1)
        yaw = torch.atan2(s, c)
        return torch.stack([cx, cy, cz, lw.exp(), ll.exp(), lh.exp(), yaw, vx, vy], dim=-1)

    # -- normalised <-> metric centers ----------------------------------------------------
    def denormalize(self, ref: torch.Tensor) -> torch.Tensor:
        """Normalised points [..., 3] in [0, 1]^3 -> metres in pc_range."""
        lo = ref.new_tensor(self.pc_range[:3])
        hi = ref.new_tensor(self.pc_range[3:])
        return ref * (hi - lo) + lo

    def normalize(self, xyz: torch.Tensor) -> torch.Tensor:
        """Metres [..., 3] -> normalised [0, 1]^3 over pc_range (not clamped)."""
        lo = xyz.new_tensor(self.pc_range[:3])
        hi = xyz.new_tensor(self.pc_range[3:])
        return (xyz - lo) / (hi - lo)

    # -- NMS-free decoding ---------------------------------------------------------------
    def decode_topk(self, cls_logits: torch.Tensor, box_code: torch.Tensor, topk: int = 300):
        """Detections of one sample from one decoder layer.

        Args:
            cls_logits: [Q, C] classification logits.
            box_code: [Q, 10] box codes (centers in metres).
            topk: number of (query, class) pairs kept before the range filter; clamped to Q * C.
        Returns:
            dict with ``boxes`` [N, 9] (LIDAR_TOP), ``scores`` [N] (sigmoid, descending),
            ``labels`` [N] int64, ``query_index`` [N] int64; N <= min(topk, Q * C).
        """
        if cls_logits.dim() != 2 or box_code.dim() != 2 or box_code.shape[-1] != 10:
            raise ValueError(
                "decode_topk: need cls_logits [Q, C] and box_code [Q, 10], got "
                f"{tuple(cls_logits.shape)} and {tuple(box_code.shape)}"
            )
        if cls_logits.shape[0] != box_code.shape[0]:
            raise ValueError(
                f"decode_topk: {cls_logits.shape[0]} queries of logits vs {box_code.shape[0]} codes"
            )
        num_q, num_c = cls_logits.shape
        k = max(0, min(int(topk), num_q * num_c))
        scores, flat = cls_logits.sigmoid().flatten().topk(k)  # (K,) each (query, class) once
        labels = flat % num_c  # (K,)
        query = torch.div(flat, num_c, rounding_mode="floor")  # (K,)
        boxes = self.decode(box_code[query])  # (K, 9)
        lo = boxes.new_tensor(self.post_center_range[:3])
        hi = boxes.new_tensor(self.post_center_range[3:])
        keep = ((boxes[:, :3] >= lo) & (boxes[:, :3] <= hi)).all(dim=1)  # (K,)
        return {
            "boxes": boxes[keep],
            "scores": scores[keep],
            "labels": labels[keep],
            "query_index": query[keep],
        }
