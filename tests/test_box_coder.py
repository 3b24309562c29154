"""BoxCoder: encode/decode round trip and NMS-free top-K decoding."""

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal.models import BoxCoder


def _random_boxes(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([100.0, 100.0, 6.0])
    size = torch.rand(n, 3, generator=g) * 10 + 0.1
    yaw = (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi * 0.999
    vel = torch.randn(n, 2, generator=g) * 5
    return torch.cat([xyz, size, yaw, vel], dim=1).double()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 50))
def test_round_trip(seed, n):
    boxes = _random_boxes(n, seed)
    code = BoxCoder.encode(boxes)
    assert code.shape == (n, 10)
    torch.testing.assert_close(code[:, 2], boxes[:, 3].log())  # log w at index 2
    torch.testing.assert_close(code[:, 6], boxes[:, 6].sin())
    torch.testing.assert_close(BoxCoder.decode(code), boxes)


def test_code_layout_and_batch_dims():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, 7.0, 8.0]])
    code = BoxCoder.encode(box.view(1, 1, 9))
    assert code.shape == (1, 1, 10)
    expect = [1, 2, math.log(4), math.log(5), 3, math.log(6), math.sin(0.5), math.cos(0.5), 7, 8]
    torch.testing.assert_close(code.view(10), torch.tensor(expect, dtype=torch.float32))


def test_yaw_wraps_into_pi():
    box = torch.tensor([[0.0, 0, 0, 1, 1, 1, 3 * math.pi / 2, 0, 0]])
    yaw = BoxCoder.decode(BoxCoder.encode(box))[0, 6]
    assert abs(float(yaw) + math.pi / 2) < 1e-5


def test_normalize_denormalize():
    coder = BoxCoder()
    ref = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [1.0, 1.0, 1.0]])
    xyz = coder.denormalize(ref)
    torch.testing.assert_close(xyz[0], torch.tensor([-51.2, -51.2, -5.0]))
    torch.testing.assert_close(xyz[1], torch.tensor([0.0, 0.0, -1.0]))
    torch.testing.assert_close(coder.normalize(xyz), ref)


def test_topk_query_once_per_class():
    coder = BoxCoder()
    torch.manual_seed(0)
    q, c = 7, 10
    logits = torch.randn(q, c)
    code = BoxCoder.encode(_random_boxes(q).float())
    out = coder.decode_topk(logits, code, topk=300)  # clamped to Q * C = 70
    assert out["scores"].shape == (70,)
    pairs = set(zip(out["query_index"].tolist(), out["labels"].tolist()))
    assert len(pairs) == 70  # every (query, class) pair once
    assert torch.all(out["scores"][:-1] >= out["scores"][1:])
    torch.testing.assert_close(out["scores"], logits.sigmoid()[out["query_index"], out["labels"]])
    torch.testing.assert_close(out["boxes"], BoxCoder.decode(code[out["query_index"]]))
    # with topk 5 the best 5 pairs are kept
    top5 = coder.decode_topk(logits, code, topk=5)
    torch.testing.assert_close(
        top5["scores"], logits.sigmoid().flatten().sort(descending=True)[0][:5]
    )


def test_topk_range_filter():
    coder = BoxCoder(post_center_range=(-10, -10, -2, 10, 10, 2))
    boxes = torch.tensor(
        [
            [0.0, 0, 0, 1, 1, 1, 0, 0, 0],  # inside
            [10.0, -10, 2, 1, 1, 1, 0, 0, 0],  # on the boundary: kept (inclusive)
            [10.5, 0, 0, 1, 1, 1, 0, 0, 0],  # x outside
            [0.0, 0, -2.5, 1, 1, 1, 0, 0, 0],  # z outside
        ]
    )
    logits = torch.full((4, 2), -5.0)
    logits[:, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    out = coder.decode_topk(logits, BoxCoder.encode(boxes), topk=4)
    assert out["query_index"].tolist() == [1, 0]
    assert out["labels"].tolist() == [0, 0]


def test_bad_shapes_raise():
    import pytest

    with pytest.raises(ValueError, match=r"\[\.\.\., 9\]"):
        BoxCoder.encode(torch.zeros(3, 7))
    with pytest.raises(ValueError, match=r"\[\.\.\., 10\]"):
        BoxCoder.decode(torch.zeros(3, 9))
