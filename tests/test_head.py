"""MSF3DDETR head: shapes, initialisation, refinement with detach, code assembly."""

import math

import pytest
import torch

from msf3d_minimal.config import HeadConfig
from msf3d_minimal.models.attention import inverse_sigmoid
from msf3d_minimal.models.head import MSF3DHead
from msf3d_minimal.utils import seed_everything

B, Q, C, L = 2, 7, 16, 3


def _cfg():
    return HeadConfig(embed_dims=C, num_queries=Q, num_layers=L, num_heads=2, ffn_dims=32)


def _feats(b=B, c=C):
    l2i = torch.eye(4).repeat(b, 6, 1, 1)
    l2i[..., 0, 2] = 40.0  # u = x / z * 1 + 40: points ahead land inside a 96 x 64 image
    l2i[..., 1, 2] = 30.0
    return dict(
        img_feats=[torch.randn(b, 6, c, 64 // s, 96 // s) for s in (4, 8, 16, 32)],
        lidar2img=l2i,
        pad_hw=(64, 96),
        bev_feats=[torch.randn(b, c, 16 // 2**i, 16 // 2**i) for i in range(4)],
    )


@pytest.mark.parametrize("modality", ["fusion", "camera", "lidar"])
def test_shapes_per_modality(modality):
    seed_everything(0)
    head = MSF3DHead(_cfg(), modality)
    feats = _feats()
    if modality == "camera":
        feats["bev_feats"] = None
    if modality == "lidar":
        feats.update(img_feats=None, lidar2img=None, pad_hw=None)
    out = head(**feats, return_aux=True)
    assert out["cls_logits"].shape == (L, B, Q, 10)
    assert out["box_code"].shape == (L, B, Q, 10)
    assert out["reference_points"].shape == (L + 1, B, Q, 3)
    if modality != "lidar":
        assert out["img_weights"].shape == (L, B, Q, 6, 1, 4)
        assert out["img_mask"].shape == (L, B, Q, 6)
        assert out["img_grid"].shape == (L, B, Q, 6, 2)
    if modality != "camera":
        assert out["bev_weights"].shape == (L, B, Q, 1, 4)
    assert ("img_weights" in out) == (modality != "lidar")
    assert ("bev_weights" in out) == (modality != "camera")


def test_initialisation():
    head = MSF3DHead(_cfg(), "fusion")
    for branch in head.cls_branches:
        torch.testing.assert_close(branch[-1].bias, torch.full((10,), -math.log(99.0)))
    layer = head.layers[0].cross_attn
    assert torch.all(layer.img_attention_weights.weight == 0)
    assert torch.all(layer.bev_attention_weights.bias == 0)
    assert head.query_embedding.weight.shape == (Q, 2 * C)
    # four regression branches with 3, 3, 2, 2 outputs per layer
    outs = [br[0][-1].out_features for br in (head.center_branches, head.size_branches,
                                              head.angle_branches, head.velocity_branches)]  # fmt: skip
    assert outs == [3, 3, 2, 2]
    assert len(head.center_branches) == L


def test_centers_follow_reference_and_code_layout():
    """The code's centres are sigmoid(t + inverse_sigmoid(ref)) in metres and equal the next
    reference point; sizes, angle and velocity land at their code indices."""
    seed_everything(0)
    head = MSF3DHead(_cfg(), "lidar").eval()
    feats = _feats()
    out = head(bev_feats=feats["bev_feats"], return_aux=True)
    ref = out["reference_points"]  # (L+1, B, Q, 3)
    lo, hi = torch.tensor([-51.2, -51.2, -5.0]), torch.tensor([51.2, 51.2, 3.0])
    xyz = ref[1:] * (hi - lo) + lo  # metres
    code = out["box_code"]
    torch.testing.assert_close(code[..., [0, 1, 4]], xyz)
    assert torch.all(inverse_sigmoid(ref).isfinite())
    # initial reference: sigmoid(Linear(query_pos))
    pos = head.query_embedding.weight[:, :C]
    torch.testing.assert_close(ref[0, 0], head.reference_points(pos).sigmoid())


def test_refined_reference_is_detached():
    seed_everything(0)
    head = MSF3DHead(_cfg(), "fusion")
    out = head(**_feats(), return_aux=True)
    # a loss on the later layers (classes and centres) does not reach layer 0's center
    # branch (only the detached refined reference could carry it there), but does reach the
    # reference-point Linear (the initial reference is not detached)
    (out["cls_logits"][1:].sum() + out["box_code"][1:, ..., :2].sum()).backward()
    g = head.center_branches[0][-1].weight.grad
    assert g is None or torch.all(g == 0)
    assert head.reference_points.weight.grad.abs().sum() > 0
    # control: layer 0's own centres do reach it
    head.zero_grad()
    out = head(**_feats())
    out["box_code"][0, ..., :2].sum().backward()
    assert head.center_branches[0][-1].weight.grad.abs().sum() > 0


def test_missing_features_raise():
    head = MSF3DHead(_cfg(), "fusion")
    feats = _feats()
    feats["bev_feats"] = None
    with pytest.raises(ValueError, match="bev_feats"):
        head(**feats)
    with pytest.raises(ValueError, match="none were given"):
        head()


def test_decoder_layer_is_post_norm_with_value_without_position():
    """One decoder layer equals the hand composition of the reference's post-norm order:
    h1 = LN1(x + SA(q=k=x+pos, v=x)), h2 = LN2(CrossAttn(h1) incl. its residual),
    out = LN3(h2 + FFN(h2)) (eval mode: no dropout)."""
    seed_everything(0)
    head = MSF3DHead(_cfg(), "lidar").eval()
    layer = head.layers[0]
    x, pos = torch.randn(B, Q, C), torch.randn(B, Q, C)
    ref = torch.rand(B, Q, 3)
    bev = _feats()["bev_feats"]
    out, _ = layer(x, pos, ref, bev_feats=bev)
    sa = layer.self_attn(x + pos, x + pos, x)[0]
    h1 = layer.norm1(x + sa)
    h2 = layer.norm2(layer.cross_attn(h1, pos, ref, bev_feats=bev)[0])
    torch.testing.assert_close(out, layer.norm3(h2 + layer.ffn(h2)))
    # the value really is x: feeding x + pos as the value changes the result
    wrong = layer.norm1(x + layer.self_attn(x + pos, x + pos, x + pos)[0])
    assert not torch.allclose(wrong, h1)


def test_structure_and_xavier_initialisation_of_the_decoder():
    """Position encoder [Linear(3, C), LN, ReLU, Linear(C, C), LN, ReLU]; FFN C -> ffn -> C;
    decoder matrices Xavier-uniform (variance 2 / (fan_in + fan_out), twice PyTorch's default
    1 / (3 fan_in) here), reference-point Linear bias 0, attention-weight Linears zero."""
    seed_everything(0)
    cfg = HeadConfig(embed_dims=64, num_queries=Q, num_layers=2, num_heads=2, ffn_dims=128)
    head = MSF3DHead(cfg, "fusion")
    block = head.layers[0].cross_attn
    kinds = [type(m).__name__ for m in block.position_encoder]
    assert kinds == ["Linear", "LayerNorm", "ReLU", "Linear", "LayerNorm", "ReLU"]
    assert block.position_encoder[0].in_features == 3
    assert (block.output_proj.in_features, block.output_proj.out_features) == (128, 64)
    ffn = head.layers[0].ffn
    assert (ffn[0].in_features, ffn[0].out_features, ffn[3].out_features) == (64, 128, 64)
    for w in (ffn[0].weight, block.position_encoder[3].weight, block.output_proj.weight):
        fan_out, fan_in = w.shape
        assert w.var().item() == pytest.approx(2 / (fan_in + fan_out), rel=0.15)
    assert torch.all(head.reference_points.bias == 0)
    for name in ("img_attention_weights", "bev_attention_weights"):
        lin = getattr(block, name)
        assert torch.all(lin.weight == 0) and torch.all(lin.bias == 0)


def test_each_layer_refines_its_own_input_reference():
    """r_{l+1} = sigmoid(t_l + inverse_sigmoid(r_l)) with t_l the output of layer l's own center
    branch (captured with hooks), for every layer (not e.g. always from r_0)."""
    seed_everything(0)
    head = MSF3DHead(_cfg(), "lidar").eval()
    offsets = []
    hooks = [br.register_forward_hook(lambda m, i, o: offsets.append(o)) for br in head.center_branches]  # fmt: skip
    out = head(bev_feats=_feats()["bev_feats"], return_aux=True)
    for h in hooks:
        h.remove()
    ref = out["reference_points"]  # (L + 1, B, Q, 3)
    assert len(offsets) == L
    for lid, t in enumerate(offsets):
        assert t.abs().max() > 1e-3  # a real offset, so the check below can fail
        torch.testing.assert_close(ref[lid + 1], (t + inverse_sigmoid(ref[lid])).sigmoid())
