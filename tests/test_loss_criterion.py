"""SetCriterion and the focal loss: hand-computed values, keys, empty GT, gradients, DDP."""

import math
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from msf3d_minimal.config import preset
from msf3d_minimal.loss import HungarianMatcher, SetCriterion, sigmoid_focal_loss


def sig(x):
    return 1 / (1 + math.exp(-x))


def hand_focal(logit, target, alpha=0.25, gamma=2.0):
    p = sig(logit)
    if target:
        return alpha * (1 - p) ** gamma * -math.log(p)
    return (1 - alpha) * p**gamma * -math.log(1 - p)


def test_focal_loss_equals_hand_computed_value():
    logits = torch.tensor([[0.0, 2.0, -1.0], [-3.0, 0.5, 4.0]])
    targets = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    loss = sigmoid_focal_loss(logits, targets)
    assert loss.shape == (2, 3)
    # e.g. logit 0, positive: 0.25 * 0.5^2 * log 2 = 0.0433217
    assert loss[0, 0].item() == pytest.approx(0.25 * 0.25 * math.log(2), rel=1e-6)
    for i in range(2):
        for j in range(3):
            expected = hand_focal(logits[i, j].item(), targets[i, j].item() == 1)
            assert loss[i, j].item() == pytest.approx(expected, rel=1e-5)
    # gamma = 0 and no alpha is plain binary cross-entropy
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    assert torch.allclose(sigmoid_focal_loss(logits, targets, alpha=-1, gamma=0), bce)


def test_focal_loss_is_finite_for_huge_logits():
    logits = torch.tensor([[-200.0, 200.0]], requires_grad=True)
    loss = sigmoid_focal_loss(logits, torch.tensor([[1.0, 0.0]])).sum()
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()


def test_criterion_equals_hand_computed_value_on_a_small_case():
    # one layer, one sample, 2 queries, 2 classes, 1 GT (class 1) that query 1 clearly fits
    cls_logits = torch.tensor([[[[0.5, -1.0], [-2.0, 1.0]]]])  # (1, 1, 2, 2)
    box_code = torch.zeros(1, 1, 2, 10)
    box_code[0, 0, 0] = 20.0
    box_code[0, 0, 1, :] = torch.arange(10) * 0.1
    gt_code = torch.ones(1, 10)
    crit = SetCriterion(num_classes=2)
    out = crit(
        {"cls_logits": cls_logits, "box_code": box_code},
        [{"gt_labels": torch.tensor([1]), "gt_code": gt_code}],
    )
    assert set(out) == {"loss_cls", "loss_bbox", "loss"}
    targets = [[0, 0], [0, 1]]  # query 1 <- GT class 1
    focal = sum(
        hand_focal(cls_logits[0, 0, i, j].item(), targets[i][j]) for i in range(2) for j in range(2)
    )
    assert out["loss_cls"].item() == pytest.approx(2.0 * focal / 1, rel=1e-5)
    w = [1.0] * 8 + [0.2, 0.2]
    l1 = sum(w[d] * abs(0.1 * d - 1.0) for d in range(10))
    assert out["loss_bbox"].item() == pytest.approx(0.25 * l1 / 1, rel=1e-5)
    assert out["loss"].item() == pytest.approx(out["loss_cls"].item() + out["loss_bbox"].item())


def make_outputs(num_layers=6, b=2, q=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "cls_logits": torch.randn(num_layers, b, q, 10, generator=g).requires_grad_(),
        "box_code": (torch.randn(num_layers, b, q, 10, generator=g) * 5).requires_grad_(),
    }


def make_targets(sizes, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [
        {
            "gt_labels": torch.randint(0, 10, (n,), generator=g),
            "gt_code": torch.randn(n, 10, generator=g) * 5,
        }
        for n in sizes
    ]


def test_keys_per_layer_and_sum():
    out = SetCriterion()(make_outputs(), make_targets([3, 7]))
    expected = {f"d{i}.loss_{k}" for i in range(5) for k in ("cls", "bbox")}
    assert set(out) == expected | {"loss_cls", "loss_bbox", "loss"}
    assert out["loss"].item() == pytest.approx(
        sum(v.item() for k, v in out.items() if k != "loss"), rel=1e-6
    )


def test_layer_losses_use_each_layers_own_matching():
    outputs, targets = make_outputs(num_layers=2), make_targets([4, 5])
    crit = SetCriterion()
    full = crit(outputs, targets)
    last = crit({k: v[1:] for k, v in outputs.items()}, targets)
    first = crit({k: v[:1] for k, v in outputs.items()}, targets)
    assert full["loss_cls"].item() == pytest.approx(last["loss_cls"].item())
    assert full["d0.loss_bbox"].item() == pytest.approx(first["loss_bbox"].item())


def test_empty_gt_gives_all_background_and_a_finite_loss():
    outputs = make_outputs(num_layers=2, b=1, q=8)
    out = SetCriterion()(outputs, make_targets([0]))
    assert all(torch.isfinite(v) for v in out.values())
    assert out["loss_bbox"].item() == 0.0
    background = sigmoid_focal_loss(outputs["cls_logits"][1], torch.zeros(1, 8, 10)).sum()
    assert out["loss_cls"].item() == pytest.approx(2.0 * background.item(), rel=1e-6)  # norm = 1
    out["loss"].backward()
    assert outputs["cls_logits"].grad.abs().sum() > 0
    assert outputs["box_code"].grad is not None and outputs["box_code"].grad.abs().sum() == 0


def test_gradients_reach_logits_and_matched_boxes_only():
    outputs, targets = make_outputs(num_layers=3), make_targets([3, 6])
    crit = SetCriterion()
    out = crit(outputs, targets)
    out["loss"].backward()
    g_cls, g_box = outputs["cls_logits"].grad, outputs["box_code"].grad
    assert (g_cls != 0).all(), "focal loss reaches every logit"
    labels, codes = crit.gt_codes(targets, 2, torch.device("cpu"))
    matches = crit.match(outputs["cls_logits"], outputs["box_code"], labels, codes)
    for layer in range(3):
        for b in range(2):
            moved = g_box[layer, b].abs().sum(-1) > 0  # (Q,)
            matched = torch.zeros(40, dtype=torch.bool)
            matched[matches[layer][b][0]] = True
            assert torch.equal(moved, matched)


def test_gt_boxes_with_box_coder_equal_precomputed_codes():
    from msf3d_minimal.models.box_coder import BoxCoder

    g = torch.Generator().manual_seed(3)
    boxes = torch.cat(
        [
            torch.randn(5, 3, generator=g) * 10,
            torch.rand(5, 3, generator=g) * 4 + 0.5,
            torch.randn(5, 3, generator=g),
        ],
        dim=1,
    )  # (5, 9) x, y, z, w, l, h, yaw, vx, vy
    labels = torch.randint(0, 10, (5,), generator=g)
    outputs = make_outputs(b=1)
    crit = SetCriterion(box_coder=BoxCoder())
    a = crit(outputs, [{"gt_labels": labels, "gt_boxes": boxes}])
    b = crit(outputs, [{"gt_labels": labels, "gt_code": BoxCoder.encode(boxes)}])
    c = crit(outputs, {"gt_labels": [labels], "gt_boxes": [boxes]})  # collated batch
    for k in a:
        assert a[k].item() == b[k].item() == c[k].item()


def test_from_config_and_determinism():
    cfg = preset("tiny")
    crit = SetCriterion.from_config(cfg.loss)
    assert isinstance(crit.matcher, HungarianMatcher)
    assert crit.code_weights.tolist() == pytest.approx(list(cfg.loss.code_weights))
    a = crit(make_outputs(), make_targets([2, 9]))
    b = crit(make_outputs(), make_targets([2, 9]))
    assert all(a[k].item() == b[k].item() for k in a)


def test_bad_inputs_raise_clear_errors():
    crit = SetCriterion()
    outputs = make_outputs(b=1)
    with pytest.raises(ValueError, match="1 samples predicted, 2 targets"):
        crit(outputs, make_targets([1, 1]))
    with pytest.raises(KeyError, match="gt_code"):
        crit(outputs, [{"gt_labels": torch.tensor([1])}])
    with pytest.raises(ValueError, match="NaN"):
        crit(
            outputs,
            [{"gt_labels": torch.tensor([1]), "gt_code": torch.full((1, 10), float("nan"))}],
        )
    with pytest.raises(ValueError, match=r"\[M, 9\]"):
        crit(outputs, [{"gt_labels": torch.tensor([1]), "gt_boxes": torch.zeros(1, 7)}])
    with pytest.raises(ValueError, match="classes"):
        crit(
            {"cls_logits": outputs["cls_logits"][..., :3], "box_code": outputs["box_code"]},
            make_targets([1]),
        )
    # the GT is validated once, here, where it enters the loss (the matcher trusts it)
    one = make_targets([3])[0]
    with pytest.raises(ValueError, match="gt_code"):
        crit(outputs, [dict(one, gt_code=one["gt_code"][:, :9])])
    with pytest.raises(ValueError, match="gt_labels"):
        crit(outputs, [dict(one, gt_labels=one["gt_labels"].float())])
    with pytest.raises(ValueError, match=r"\[0, 10\)"):
        crit(outputs, [dict(one, gt_labels=one["gt_labels"] + 10)])
    with pytest.raises(ValueError, match=r"box_code \[L, B, Q, 10\]"):
        crit(
            {"cls_logits": outputs["cls_logits"], "box_code": outputs["box_code"][:, :, :2]}, [one]
        )


# -- DDP: the normaliser is the mean number of matches over processes ------------------------


def _ddp_worker(rank, world, port, results):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        sizes = [[3], [1]][rank]  # 3 matches on rank 0, 1 on rank 1 -> normaliser 2
        outputs, targets = (
            make_outputs(num_layers=1, b=1, seed=rank),
            make_targets(sizes, seed=rank),
        )
        results[rank] = SetCriterion()(outputs, targets)["loss_bbox"].item()
    finally:
        dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_normaliser_is_averaged_across_two_gloo_processes():
    with mp.Manager() as manager:
        shared = manager.dict()
        mp.spawn(_ddp_worker, args=(2, _free_port(), shared), nprocs=2, join=True)
        results = dict(shared)
    for rank, n_local in enumerate([3, 1]):
        outputs, targets = (
            make_outputs(num_layers=1, b=1, seed=rank),
            make_targets([n_local], seed=rank),
        )
        single = SetCriterion()(outputs, targets)["loss_bbox"].item()  # normalised by n_local
        assert results[rank] == pytest.approx(single * n_local / 2.0, rel=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_same_losses_and_matches_on_cuda():
    outputs, targets = make_outputs(num_layers=2), make_targets([3, 0])
    cpu = SetCriterion()(outputs, targets)
    dev = {k: v.detach().cuda().requires_grad_() for k, v in outputs.items()}
    cuda_targets = [{k: v.cuda() for k, v in t.items()} for t in targets]
    gpu = SetCriterion().cuda()(dev, cuda_targets)
    gpu["loss"].backward()
    for k in cpu:
        assert gpu[k].device.type == "cuda"
        assert gpu[k].item() == pytest.approx(cpu[k].item(), rel=1e-4)


def test_equals_a_literal_transcription_of_the_reference_loss():
    """Every layer's loss against an independent, literal transcription of the reference
    (FocalLossCost + BBox3DL1Cost -> linear_sum_assignment; mmdet's py_sigmoid_focal_loss
    weight 2; L1 with code weights, weight 0.25), with the normaliser = matched queries of the
    WHOLE batch: here 4 + 0 + 12 (a sample with more GT than queries matches only Q)."""
    import torch.nn.functional as F
    from scipy.optimize import linear_sum_assignment

    g = torch.Generator().manual_seed(3)
    num_layers, q, k = 3, 12, 10
    cls = torch.randn(num_layers, 3, q, k, generator=g)
    code = torch.randn(num_layers, 3, q, 10, generator=g) * 3
    targets = []
    for m in (4, 0, 15):
        xyz, size = torch.randn(m, 3, generator=g) * 10, torch.rand(m, 3, generator=g) + 0.5
        rest = torch.randn(m, 3, generator=g)  # yaw, vx, vy
        boxes = torch.cat([xyz, size, rest], -1)
        targets.append({"gt_boxes": boxes, "gt_labels": torch.randint(0, k, (m,), generator=g)})
    out = SetCriterion()({"cls_logits": cls, "box_code": code}, targets)

    cw = torch.tensor([1.0] * 8 + [0.2, 0.2])
    num_pos = 4 + 0 + 12
    total = 0.0
    for layer in range(num_layers):
        loss_cls = loss_bbox = 0.0
        for b, t in enumerate(targets):
            bx = t["gt_boxes"]
            gt = torch.stack([bx[:, 0], bx[:, 1], bx[:, 3].log(), bx[:, 4].log(), bx[:, 2],
                              bx[:, 5].log(), bx[:, 6].sin(), bx[:, 6].cos(), bx[:, 7], bx[:, 8]],
                             -1)  # fmt: skip
            p = cls[layer, b].sigmoid()
            onehot = torch.zeros(q, k)
            if len(gt):
                neg = -(1 - p + 1e-12).log() * 0.75 * p.pow(2)
                pos = -(p + 1e-12).log() * 0.25 * (1 - p).pow(2)
                lab = t["gt_labels"]
                cost = (pos[:, lab] - neg[:, lab]) * 2.0
                cost = cost + torch.cdist(code[layer, b, :, :8], gt[:, :8], p=1) * 0.25
                rows, cols = linear_sum_assignment(cost.numpy())
                onehot[rows, lab[cols]] = 1.0
                loss_bbox += ((code[layer, b, rows] - gt[cols]).abs() * cw).sum().item()
            pt = (1 - p) * onehot + p * (1 - onehot)
            weight = (0.25 * onehot + 0.75 * (1 - onehot)) * pt.pow(2)
            bce = F.binary_cross_entropy_with_logits(cls[layer, b], onehot, reduction="none")
            loss_cls += (bce * weight).sum().item()
        prefix = "" if layer == num_layers - 1 else f"d{layer}."
        assert out[prefix + "loss_cls"].item() == pytest.approx(2.0 * loss_cls / num_pos, rel=1e-5)
        assert out[prefix + "loss_bbox"].item() == pytest.approx(
            0.25 * loss_bbox / num_pos, rel=1e-5
        )
        total += (2.0 * loss_cls + 0.25 * loss_bbox) / num_pos
    assert out["loss"].item() == pytest.approx(total, rel=1e-5)
