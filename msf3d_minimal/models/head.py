"""MSF3DDETR transformer head: object queries, decoder with iterative refinement, branches.

Steps, following the paper and its reference code (DETR3D head + MSF3DDETR branches):

1. Queries: an embedding of Q x 2C split into query_pos (first C) and content (last C).
2. Initial reference points: r_0 = sigmoid(Linear(C -> 3)(query_pos)) in [0, 1]^3.
3. L post-norm decoder layers: self-attention (Q = K = x + query_pos, V = x) -> LN ->
   MSF3DDETR cross-attention (`attention.MSF3DCrossAttention`, carries its own residual) ->
   LN -> FFN -> LN.
4. After layer l, its center branch gives an offset t and refines the reference point,
   r_{l+1} = sigmoid(t + inverse_sigmoid(r_l)), detached before the next layer (r_0 is not).
5. Per layer (own weights): a classification branch ([Linear, LN, ReLU] x 2 -> Linear -> 10,
   bias logit(0.01)) and MSF3DDETR's four regression branches ([Linear, ReLU] x 2 -> Linear):
   center (3), size (3), angle (2), velocity (2), assembled into the code
   [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy] with
   centers = denormalise(sigmoid(t + inverse_sigmoid(r_l))) in metres.

Initialisation as the reference: decoder matrices (self-attention, FFN, cross-attention,
reference-point Linear) Xavier-uniform, then the cross-attention's own init (zero weight
layers); branches keep PyTorch's default Linear init except the classification bias.

Departures: batch-first tensors; DETR3D's single 10-output regression branch is replaced by the
four MSF3DDETR branches (as the paper), whose center branch drives the refinement. The reference
builds the per-layer branches as deep copies of one branch (`_get_clones`), so all layers start
from the same weights; here each layer's branches are initialised independently (separate
weights either way; only the starting point differs).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from msf3d_minimal.constants import PC_RANGE
from msf3d_minimal.models.attention import (
    MSF3DCrossAttention,
    denormalize_points,
    inverse_sigmoid,
)


class DecoderLayer(nn.Module):
    """Post-norm decoder layer: self-attn -> LN -> cross-attn -> LN -> FFN -> LN."""

    def __init__(self, embed_dims, num_heads, ffn_dims, dropout, cross_attn: nn.Module):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout, batch_first=True)
        self.self_attn_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.cross_attn = cross_attn
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, ffn_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(ffn_dims, embed_dims),
            nn.Dropout(dropout),
        )
        self.norm3 = nn.LayerNorm(embed_dims)

    def forward(self, x, query_pos, reference_points, **feats):
        """x, query_pos: [B, Q, C]; reference_points [B, Q, 3] -> ([B, Q, C], aux dict)."""
        qk = x + query_pos  # (B, Q, C)
        x = self.norm1(x + self.self_attn_drop(self.self_attn(qk, qk, x, need_weights=False)[0]))
        y, aux = self.cross_attn(x, query_pos, reference_points, **feats)  # residual inside
        x = self.norm2(y)
        x = self.norm3(x + self.ffn(x))
        return x, aux


def _cls_branch(c: int, num_classes: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(c, c), nn.LayerNorm(c), nn.ReLU(inplace=True),
        nn.Linear(c, c), nn.LayerNorm(c), nn.ReLU(inplace=True),
        nn.Linear(c, num_classes),
    )  # fmt: skip


def _reg_branch(c: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(c, c), nn.ReLU(inplace=True),
        nn.Linear(c, c), nn.ReLU(inplace=True),
        nn.Linear(c, out),
    )  # fmt: skip


class MSF3DHead(nn.Module):
    """Queries + decoder + per-layer branches.

    Args:
        head_cfg: `msf3d_minimal.config.HeadConfig`.
        modality: "fusion" | "camera" | "lidar" (branches of the cross-attention).
        pc_range: model range in metres.
        num_cams: cameras per sample.
    """

    def __init__(self, head_cfg, modality: str = "fusion", pc_range=PC_RANGE, num_cams: int = 6):
        super().__init__()
        h = head_cfg
        c = h.embed_dims
        self.embed_dims, self.num_layers, self.num_classes = c, h.num_layers, h.num_classes
        self.pc_range = tuple(pc_range)
        self.query_embedding = nn.Embedding(h.num_queries, 2 * c)  # [pos | content]
        self.reference_points = nn.Linear(c, 3)
        self.layers = nn.ModuleList(
            DecoderLayer(
                c,
                h.num_heads,
                h.ffn_dims,
                h.dropout,
                MSF3DCrossAttention(
                    c, num_cams, h.num_levels, h.num_points, modality, h.dropout, pc_range
                ),
            )
            for _ in range(h.num_layers)
        )
        self.cls_branches = nn.ModuleList(
            _cls_branch(c, h.num_classes) for _ in range(h.num_layers)
        )
        self.center_branches = nn.ModuleList(_reg_branch(c, 3) for _ in range(h.num_layers))
        self.size_branches = nn.ModuleList(_reg_branch(c, 3) for _ in range(h.num_layers))
        self.angle_branches = nn.ModuleList(_reg_branch(c, 2) for _ in range(h.num_layers))
        self.velocity_branches = nn.ModuleList(_reg_branch(c, 2) for _ in range(h.num_layers))
        self.init_weights()

    def init_weights(self) -> None:
        for p in list(self.layers.parameters()) + list(self.reference_points.parameters()):
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        nn.init.zeros_(self.reference_points.bias)
        for layer in self.layers:
            layer.cross_attn.init_weights()
        prior = 0.01  # focal-loss prior: every class starts at probability 0.01
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, -math.log((1 - prior) / prior))

    def forward(
        self, img_feats=None, lidar2img=None, pad_hw=None, bev_feats=None, return_aux=False
    ):
        """Run the decoder.

        Args:
            img_feats: list of 4 [B, N, C, h, w] or None; lidar2img [B, N, 4, 4]; pad_hw (H, W);
            bev_feats: list of 4 [B, C, h, w] or None (what the modality needs must be given).
        Returns:
            dict: ``cls_logits`` [L, B, Q, K], ``box_code`` [L, B, Q, 10] (centers in metres,
            sizes log); with ``return_aux`` also ``reference_points`` [L + 1, B, Q, 3]
            (normalised: before each layer and after the last) and the stacked cross-attention
            aux entries (``img_weights`` [L, B, Q, N, P, Lv], ``img_mask`` [L, B, Q, N],
            ``img_grid`` [L, B, Q, N, 2], ``bev_weights`` [L, B, Q, P, Lv]).
        """
        if img_feats is None and bev_feats is None:
            raise ValueError("MSF3DHead: give img_feats and/or bev_feats (none were given)")
        b = (img_feats if img_feats is not None else bev_feats)[0].shape[0]
        query_pos, x = self.query_embedding.weight.split(self.embed_dims, dim=1)  # (Q, C) each
        query_pos = query_pos.unsqueeze(0).expand(b, -1, -1)  # (B, Q, C)
        x = x.unsqueeze(0).expand(b, -1, -1)  # (B, Q, C)
        ref = self.reference_points(query_pos).sigmoid()  # (B, Q, 3), not detached
        feats = dict(img_feats=img_feats, lidar2img=lidar2img, pad_hw=pad_hw, bev_feats=bev_feats)

        refs, cls_out, code_out, auxes = [ref], [], [], []
        for lid, layer in enumerate(self.layers):
            x, aux = layer(x, query_pos, ref, **feats)  # (B, Q, C)
            center = (self.center_branches[lid](x) + inverse_sigmoid(ref)).sigmoid()  # (B, Q, 3)
            size = self.size_branches[lid](x)  # (B, Q, 3) log w, log l, log h
            angle = self.angle_branches[lid](x)  # (B, Q, 2) sin, cos
            vel = self.velocity_branches[lid](x)  # (B, Q, 2)
            xyz = denormalize_points(center, self.pc_range)  # (B, Q, 3) metres
            code = torch.cat(
                [xyz[..., :2], size[..., :2], xyz[..., 2:3], size[..., 2:3], angle, vel], dim=-1
            )  # (B, Q, 10)
            cls_out.append(self.cls_branches[lid](x))  # (B, Q, K)
            code_out.append(code)
            ref = center.detach()  # refined reference for the next layer, no gradient path
            refs.append(ref)
            auxes.append(aux)

        out = {"cls_logits": torch.stack(cls_out), "box_code": torch.stack(code_out)}
        if return_aux:
            out["reference_points"] = torch.stack(refs)  # (L + 1, B, Q, 3)
            for key in auxes[0]:
                out[key] = torch.stack([a[key] for a in auxes])
        return out
