"""Set-to-set distillation: teacher set selection, matching through the same losses, keys."""

import pytest
import torch

from msf3d_minimal.config import preset
from msf3d_minimal.loss import DistillationLoss, SetCriterion, teacher_targets


def teacher_outputs(b=2, q=12, num_layers=3, seed=0):
    """A teacher with a few confident, well separated queries and many unsure ones."""
    g = torch.Generator().manual_seed(seed)
    cls = torch.full((num_layers, b, q, 10), -5.0)
    cls[-1, :, :3, :] = -5.0
    cls[-1, 0, 0, 2] = 3.0  # sample 0: queries 0 and 1 confident, class 2 and 7
    cls[-1, 0, 1, 7] = 1.0
    cls[-1, 0, 2, 4] = -0.5  # sigmoid 0.38: above 0.3
    cls[-1, 1, 5, 0] = -1.0  # sigmoid 0.27: below 0.3 -> sample 1 has an empty teacher set
    code = torch.randn(num_layers, b, q, 10, generator=g)
    code[..., :2] += torch.arange(q, dtype=torch.float32)[:, None] * 10.0  # separated centers
    return {"cls_logits": cls, "box_code": code}


def test_teacher_targets_keep_queries_above_threshold():
    t = teacher_outputs()
    sets = teacher_targets(t, score_thr=0.3)
    assert len(sets) == 2
    assert sets[0]["gt_labels"].tolist() == [2, 7, 4]
    assert torch.equal(sets[0]["gt_code"], t["box_code"][-1, 0, :3])
    assert sets[0]["scores"].min() > 0.3
    assert sets[1]["gt_labels"].numel() == 0 and sets[1]["gt_code"].shape == (0, 10)
    assert teacher_targets(t, score_thr=0.9)[0]["gt_labels"].tolist() == [2]


def test_student_equal_to_teacher_has_zero_box_distillation_loss():
    t = teacher_outputs()
    student = {k: v.clone().requires_grad_() for k, v in t.items()}
    out = DistillationLoss(weight=1.0)(student, t)
    assert out["distill.loss_bbox"].item() == pytest.approx(0.0, abs=1e-6)
    assert all(torch.isfinite(v) for v in out.values())


def test_distillation_is_the_set_criterion_on_the_teacher_set_times_weight():
    t = teacher_outputs()
    g = torch.Generator().manual_seed(5)
    student = {k: torch.randn(6, 2, 20, 10, generator=g).requires_grad_() for k in t}
    crit = SetCriterion()
    ref = crit(student, teacher_targets(t, 0.3))
    out = DistillationLoss(crit, weight=0.5, score_thr=0.3)(student, t)
    assert set(out) == {f"distill.{k}" for k in ref}
    for k in ref:
        assert out[f"distill.{k}"].item() == pytest.approx(0.5 * ref[k].item(), rel=1e-6)


def test_together_with_gt_loss_and_gradients_only_to_the_student():
    t = {k: v.clone().requires_grad_() for k, v in teacher_outputs().items()}
    g = torch.Generator().manual_seed(6)
    student = {k: torch.randn(6, 2, 20, 10, generator=g).requires_grad_() for k in t}
    targets = [
        {"gt_labels": torch.tensor([1, 3]), "gt_code": torch.randn(2, 10, generator=g)},
        {"gt_labels": torch.tensor([0]), "gt_code": torch.randn(1, 10, generator=g)},
    ]
    loss = DistillationLoss.from_config(preset("tiny", loss__distill_weight=0.7))
    assert loss.weight == 0.7 and loss.score_thr == 0.3
    out = loss(student, t, targets)
    gt = SetCriterion()(student, targets)
    assert out["loss"].item() == pytest.approx(
        gt["loss"].item() + out["distill.loss"].item(), rel=1e-6
    )
    assert out["loss_cls"].item() == pytest.approx(gt["loss_cls"].item())
    out["loss"].backward()
    assert student["cls_logits"].grad.abs().sum() > 0 and student["box_code"].grad.abs().sum() > 0
    assert t["cls_logits"].grad is None and t["box_code"].grad is None


def test_bad_teacher_shapes_raise():
    with pytest.raises(ValueError, match="teacher_targets"):
        teacher_targets({"cls_logits": torch.zeros(4, 10), "box_code": torch.zeros(4, 10)})
