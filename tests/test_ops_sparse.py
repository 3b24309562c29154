"""Sparse 3D convolution: equal to F.conv3d on the dense grid (forward and backward), rulebook
reuse, errors; and equal to spconv (reference) on a larger grid."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from conftest import need_reference

from msf3d_minimal.ops.sparse import SparseConv3d, SparseTensor, SubMConv3d, build_rulebook

try:
    import spconv.pytorch as spconv
    import spconv.pytorch.ops as spconv_ops

    HAVE_SPCONV = True
except ImportError:  # test-only extra
    HAVE_SPCONV = False


def random_sparse(B=2, shape=(7, 9, 8), C=3, density=0.2, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    active = torch.rand(B, *shape, generator=g) < density
    coords = active.nonzero().int()  # (V, 4) b, z, y, x
    perm = torch.randperm(len(coords), generator=g)  # sites in no particular order
    feats = torch.randn(len(coords), C, generator=g, dtype=dtype)
    return SparseTensor(feats, coords[perm], shape, B)


def at_sites(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    c = coords.long()
    return dense.permute(0, 2, 3, 4, 1)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]  # (V, C)


CASES = [  # (layer, F.conv3d kwargs)
    (lambda: SubMConv3d(3, 4, 3), dict(padding=1)),
    (lambda: SubMConv3d(3, 4, (3, 1, 1), bias=False), dict(padding=(1, 0, 0))),
    (lambda: SubMConv3d(3, 4, (1, 3, 5)), dict(padding=(0, 1, 2))),
    (lambda: SparseConv3d(3, 4, 3, 2, 1), dict(stride=2, padding=1)),
    (lambda: SparseConv3d(3, 4, (3, 1, 1), (2, 1, 1), 0), dict(stride=(2, 1, 1), padding=0)),
    (lambda: SparseConv3d(3, 4, 3, 2, (0, 1, 1), bias=False), dict(stride=2, padding=(0, 1, 1))),
    (lambda: SparseConv3d(3, 4, 2, 1, 0), dict(stride=1, padding=0)),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_equals_dense_conv3d_forward_and_backward(case):
    make, kw = CASES[case]
    torch.manual_seed(case)
    conv = make().double()
    if conv.bias is not None:
        torch.nn.init.normal_(conv.bias)
    x = random_sparse(seed=case)
    x.features.requires_grad_(True)
    y = conv(x)

    dense_in = x.dense().detach().requires_grad_(True)  # (B, C, D, H, W)
    ref = F.conv3d(dense_in, conv.weight, conv.bias, **kw)
    assert y.spatial_shape == tuple(ref.shape[2:]) and y.dense().shape == ref.shape
    assert len(torch.unique(y.keys())) == len(y.coords)  # output sites are unique
    torch.testing.assert_close(y.features, at_sites(ref, y.coords), rtol=0, atol=1e-5)
    if not conv.subm:  # every site where the dense conv sees an input is active
        touched = F.conv3d(
            (x.dense().abs().sum(1, keepdim=True) > 0).double(),
            torch.ones(1, 1, *conv.kernel_size, dtype=torch.float64),
            **kw,
        )
        assert int((touched > 0).sum()) == len(y.coords)

    g = torch.randn_like(y.features)
    (y.features * g).sum().backward()
    (at_sites(ref, y.coords) * g).sum().backward()
    grad_w_ref = conv.weight.grad.clone()  # accumulated: sparse + dense
    conv.weight.grad = None
    y2 = conv(x)
    (y2.features * g).sum().backward()
    torch.testing.assert_close(2 * conv.weight.grad, grad_w_ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(
        x.features.grad / 2, at_sites(dense_in.grad, x.coords), rtol=0, atol=1e-5
    )
    assert x.features.grad.abs().sum() > 0


def test_float32_and_batch_independence():
    x = random_sparse(B=3, C=4, seed=5, dtype=torch.float32)
    conv = SubMConv3d(4, 6, 3)
    y = conv(x)
    ref = F.conv3d(x.dense(), conv.weight, conv.bias, padding=1)
    torch.testing.assert_close(y.features, at_sites(ref, y.coords), rtol=1e-5, atol=1e-5)
    # sample 1 alone gives the same features as inside the batch: no leak across samples
    one = x.coords[:, 0] == 1
    x1 = SparseTensor(x.features[one], x.coords[one].clone(), x.spatial_shape, 3)
    torch.testing.assert_close(conv(x1).features, y.features[one], rtol=1e-6, atol=1e-6)


def test_rulebook_shared_by_key_and_checked():
    x = random_sparse(seed=2, dtype=torch.float32)
    a, b = SubMConv3d(3, 3, 3, key="subm1"), SubMConv3d(3, 3, 3, key="subm1")
    y = a(x)
    assert "subm1" in y.rulebooks and y.rulebooks is x.rulebooks
    rb = y.rulebooks["subm1"]
    b(y)
    assert y.rulebooks["subm1"] is rb  # reused, not rebuilt
    with pytest.raises(ValueError, match="indice_key 'subm1' was built for kernel"):
        SubMConv3d(3, 3, (3, 1, 1), key="subm1")(y)
    # the rulebook pairs: the center offset pairs every site with itself
    rb2 = build_rulebook(x, 3, 1, 1, subm=True)
    ci, co = rb2.pairs[13]
    assert torch.equal(ci, co) and len(ci) == len(x.coords)
    assert sum(len(i) for i, _ in rb2.pairs) == sum(len(i) for i, _ in rb.pairs)


@pytest.mark.parametrize("case", ["dense", "crowded", "beyond int32"])
def test_neighbour_lookup_equals_a_dictionary(case, monkeypatch):
    from msf3d_minimal.ops import sparse

    g = torch.Generator().manual_seed(3)
    keys = torch.randperm(5000, generator=g)[:1200]  # (V,) unique
    if case == "crowded":  # a 16-slot table: most keys lose their slot, found again by search
        monkeypatch.setattr(sparse, "table_bits", lambda n: 4)
    if case == "beyond int32":  # keys the hash truncates to 31 bits: they all collide
        keys = keys * 2**33 + 7
    queries = torch.cat([keys[torch.randint(0, len(keys), (400,), generator=g)], keys[:200] + 1,
                         torch.randint(0, int(keys.max()) + 5, (600,), generator=g)])  # fmt: skip
    queries = queries.view(3, -1)
    shared = len(keys) - sparse._slots(keys, sparse.table_bits(len(keys))).unique().numel()
    assert (shared > 0) == (case != "dense")  # (near keys spread with no collision at all)
    rows, found = sparse._find(keys, queries)
    where = {int(k): i for i, k in enumerate(keys)}
    expect = torch.tensor([int(q) in where for q in queries.view(-1)]).view(queries.shape)
    assert torch.equal(found, expect) and found.any() and not found.all()
    assert all(where[int(q)] == int(r) for q, r in zip(queries[found], rows[found]))
    if case != "beyond int32":  # int32 keys, as the rulebook uses them
        rows32, found32 = sparse._find(keys.int(), queries.int())
        assert torch.equal(found32, found) and torch.equal(rows32[found], rows[found])
    empty_rows, none = sparse._find(keys[:0], queries)
    assert not none.any() and empty_rows.shape == queries.shape


def test_dense_and_errors():
    x = random_sparse(B=2, shape=(3, 4, 5), C=2, seed=1, dtype=torch.float32)
    d = x.dense()
    assert d.shape == (2, 2, 3, 4, 5)
    assert int((d.abs().sum(1) > 0).sum()) == len(x.coords)
    with pytest.raises(TypeError, match="features are torch.float64"):
        SubMConv3d(2, 2, 3)(x.replace_features(x.features.double()))
    with pytest.raises(ValueError, match="odd kernel"):
        SubMConv3d(2, 2, 2)
    with pytest.raises(ValueError, match="expected 3 input channels"):
        SubMConv3d(3, 2, 3)(x)
    with pytest.raises(ValueError, match="coords"):
        SparseTensor(torch.zeros(4, 2), torch.zeros(4, 3, dtype=torch.int32), (3, 4, 5), 1)
    with pytest.raises(ValueError, match="output shape"):
        SparseConv3d(2, 2, 5, 1, 0)(x)
    empty = SparseTensor(torch.zeros(0, 2), torch.zeros(0, 4, dtype=torch.int32), (3, 4, 5), 1)
    assert SubMConv3d(2, 3, 3)(empty).features.shape == (0, 3)
    assert SparseConv3d(2, 3, 3, 2, 1)(empty).features.shape == (0, 3)


@pytest.mark.filterwarnings("ignore:Using a non-tuple sequence")  # inside spconv
@pytest.mark.parametrize("subm", [True, False])
def test_equals_spconv(subm, monkeypatch):
    need_reference(HAVE_SPCONV, "spconv")
    monkeypatch.setattr(spconv_ops, "get_current_stream", lambda: 0)  # CPU backward
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv CPU can sum wrongly with several threads
    try:
        torch.manual_seed(0)
        B, shape, C = 2, (21, 64, 64), 8
        x = random_sparse(B, shape, C, density=0.02, seed=7, dtype=torch.float32)
        ours = SubMConv3d(C, 16, 3, bias=False) if subm else SparseConv3d(C, 16, 3, 2, 1, False)
        ref_cls = spconv.SubMConv3d if subm else spconv.SparseConv3d
        kw = dict(bias=False) if subm else dict(stride=2, padding=1, bias=False)
        ref = ref_cls(C, 16, 3, indice_key="k", **kw)
        with torch.no_grad():  # spconv weight layout: (cout, kD, kH, kW, cin)
            ref.weight.copy_(ours.weight.permute(0, 2, 3, 4, 1))
        f1 = x.features.clone().requires_grad_(True)
        f2 = x.features.clone().requires_grad_(True)
        y1 = ours(SparseTensor(f1, x.coords, shape, B))
        y2 = ref(spconv.SparseConvTensor(f2, x.coords, list(shape), B))
        torch.testing.assert_close(y1.dense(), y2.dense(), rtol=1e-5, atol=1e-5)
        g = torch.randn_like(y1.dense())
        (y1.dense() * g).sum().backward()
        (y2.dense() * g).sum().backward()
        torch.testing.assert_close(f1.grad, f2.grad, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            ours.weight.grad, ref.weight.grad.permute(0, 4, 1, 2, 3), rtol=1e-4, atol=1e-4
        )
    finally:
        torch.set_num_threads(threads)
