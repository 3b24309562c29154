"""HungarianMatcher: optimality against brute force, batching, empty sets, the cost formula."""

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal.config import preset
from msf3d_minimal.loss import HungarianMatcher, focal_cost


def random_problem(q, m, seed, c=10):
    g = torch.Generator().manual_seed(seed)
    cls_logits = torch.randn(q, c, generator=g) * 2
    box_code = torch.randn(q, 10, generator=g) * 3
    gt_labels = torch.randint(0, c, (m,), generator=g)
    gt_code = torch.randn(m, 10, generator=g) * 3
    return cls_logits, box_code, gt_labels, gt_code


def match_one(matcher, cls_logits, box_code, gt_labels, gt_code):
    """The matching of one sample: a batch of one."""
    return matcher(cls_logits[None], box_code[None], [gt_labels], [gt_code])[0]


def cost_one(matcher, cls_logits, box_code, gt_labels, gt_code):
    """The [Q, M] cost of one sample."""
    return matcher.cost(cls_logits[None], box_code[None], gt_labels[None], gt_code[None])[0]


def brute_force_min(cost: np.ndarray) -> float:
    """Minimum total cost of a one-to-one assignment, by enumeration."""
    q, m = cost.shape
    if q >= m:  # choose an ordered set of m distinct queries for the m GT
        return min(cost[list(p), range(m)].sum() for p in itertools.permutations(range(q), m))
    return min(cost[range(q), list(p)].sum() for p in itertools.permutations(range(m), q))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(q=st.integers(1, 7), m=st.integers(1, 7), seed=st.integers(0, 10_000))
def test_matching_is_optimal_against_brute_force(q, m, seed):
    matcher = HungarianMatcher()
    problem = random_problem(q, m, seed)
    cost = cost_one(matcher, *problem).double().numpy()
    qi, gi = match_one(matcher, *problem)
    assert qi.dtype == gi.dtype == torch.int64
    assert len(qi) == len(gi) == min(q, m)
    assert torch.all(qi[1:] > qi[:-1]), "sorted by query, each query at most once"
    assert len(set(gi.tolist())) == len(gi), "each GT at most once"
    total = cost[qi.numpy(), gi.numpy()].sum()
    assert total == pytest.approx(brute_force_min(cost), rel=1e-9, abs=1e-9)


def test_rectangular_7x7_square_and_wide():
    matcher = HungarianMatcher()
    for q, m, seed in [(7, 7, 1), (3, 7, 2), (7, 2, 3), (1, 5, 4), (6, 1, 5)]:
        problem = random_problem(q, m, seed)
        cost = cost_one(matcher, *problem).double().numpy()
        qi, gi = match_one(matcher, *problem)
        assert cost[qi.numpy(), gi.numpy()].sum() == pytest.approx(brute_force_min(cost))
        if q <= m:
            assert qi.tolist() == list(range(q)), "with fewer queries than GT all are used"
        else:
            assert sorted(gi.tolist()) == list(range(m)), "with fewer GT than queries all are used"


def test_cost_equals_hand_formula():
    matcher = HungarianMatcher()
    cls_logits = torch.tensor([[0.0, 1.5, -2.0], [3.0, -1.0, 0.5]])
    box_code = torch.tensor([[1.0] * 10, [0.0] * 10])
    gt_labels = torch.tensor([1, 0])
    gt_code = torch.tensor([[0.5] * 8 + [100.0, 100.0], [2.0] * 10])
    cost = cost_one(matcher, cls_logits, box_code, gt_labels, gt_code)
    assert cost.shape == (2, 2)
    for q in range(2):
        for m in range(2):
            p = 1 / (1 + math.exp(-cls_logits[q, gt_labels[m]].item()))
            pos = 0.25 * (1 - p) ** 2 * -math.log(p + 1e-12)
            neg = 0.75 * p**2 * -math.log(1 - p + 1e-12)
            l1 = (box_code[q, :8] - gt_code[m, :8]).abs().sum().item()  # velocity excluded
            assert cost[q, m].item() == pytest.approx(2.0 * (pos - neg) + 0.25 * l1, rel=1e-5)


def test_velocity_does_not_enter_the_cost_and_weights_are_configurable():
    problem = list(random_problem(5, 4, 0))
    base = cost_one(HungarianMatcher(), *problem)
    problem[1] = problem[1].clone()
    problem[1][:, 8:] += 50.0
    assert torch.allclose(cost_one(HungarianMatcher(), *problem), base)
    cls_only = cost_one(HungarianMatcher(bbox_weight=0.0), *problem)
    assert torch.allclose(cls_only, 2.0 * focal_cost(problem[0], problem[2]))
    cfg = preset("tiny")
    cfg.loss.cls_weight = 1.0
    m = HungarianMatcher.from_config(cfg.loss)
    assert m.cls_weight == 1.0 and m.bbox_weight == cfg.loss.bbox_weight


def test_batched_matching_equals_per_sample_calls():
    matcher = HungarianMatcher()
    g = torch.Generator().manual_seed(0)
    b, q = 4, 30
    cls_logits = torch.randn(b, q, 10, generator=g)
    box_code = torch.randn(b, q, 10, generator=g) * 5
    sizes = [5, 0, 30, 41]  # fewer, none, equal and more GT than queries
    labels = [torch.randint(0, 10, (n,), generator=g) for n in sizes]
    codes = [torch.randn(n, 10, generator=g) * 5 for n in sizes]
    batched = matcher(cls_logits, box_code, labels, codes)
    assert len(batched) == b
    for i in range(b):
        qi, gi = match_one(matcher, cls_logits[i], box_code[i], labels[i], codes[i])
        assert torch.equal(batched[i][0], qi) and torch.equal(batched[i][1], gi)
        assert len(qi) == min(q, sizes[i])


def test_empty_gt_and_empty_predictions():
    matcher = HungarianMatcher()
    cls_logits, box_code, _, _ = random_problem(6, 0, 0)
    qi, gi = match_one(
        matcher, cls_logits, box_code, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 10)
    )
    assert qi.shape == gi.shape == (0,) and qi.dtype == torch.int64
    assert cost_one(
        matcher, cls_logits, box_code, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 10)
    ).shape == (6, 0)
    _, _, labels, codes = random_problem(0, 3, 0)
    qi, gi = match_one(matcher, torch.zeros(0, 10), torch.zeros(0, 10), labels, codes)
    assert qi.shape == gi.shape == (0,)
    # all samples empty in a batch
    out = matcher(torch.zeros(2, 4, 10), torch.zeros(2, 4, 10), [labels[:0]] * 2, [codes[:0]] * 2)
    assert [len(p[0]) for p in out] == [0, 0]


def test_duplicate_predictions_only_one_is_matched():
    matcher = HungarianMatcher()
    gt_labels = torch.tensor([0])
    gt_code = torch.tensor([[10.0, 5.0, 0.5, 1.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]])
    box_code = gt_code.repeat(3, 1) + torch.tensor([[0.0], [0.01], [5.0]])  # two near copies
    cls_logits = torch.full((3, 10), -4.0)
    cls_logits[:, 0] = 2.0
    qi, gi = match_one(matcher, cls_logits, box_code, gt_labels, gt_code)
    assert qi.tolist() == [0] and gi.tolist() == [0]


def test_non_finite_predictions_raise_a_clear_error():
    # (bad GT is refused where it enters the loss: test_loss_criterion)
    matcher = HungarianMatcher()
    cls_logits, box_code, labels, codes = random_problem(4, 3, 0)
    bad = box_code.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        match_one(matcher, cls_logits, bad, labels, codes)
