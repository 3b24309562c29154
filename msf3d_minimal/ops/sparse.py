"""Sparse 3D convolution in pure PyTorch: `SparseTensor`, `SubMConv3d`, `SparseConv3d`.

A LiDAR voxel grid is >99% empty, so SECOND (Yan et al., 2018) convolves only the *active*
sites. The computation has two halves, as in spconv:

1. the **rulebook**: for every kernel offset k, the pairs (input row, output row) such that
   output site o reads input site i = o * stride - padding + k. Every active site becomes one
   integer key ((b * D + z) * H + y) * W + x; a SubM conv looks each candidate neighbour's key
   up in a hash table of the site keys, a strided conv finds its output sites with
   `torch.unique` over the keys every (input site, offset) pair proposes (no Python loop
   over sites);
2. **gather - matmul - scatter**: for each kernel offset (27 for 3 x 3 x 3), gather the input
   rows, multiply by that offset's (cin, cout) weight, and add them into the output rows.

Two kinds of convolution:

- `SubMConv3d` (submanifold, Graham et al., 2018): outputs only at the input's active sites,
  stride 1, "same" padding; the set of active sites never grows, so sparsity survives many
  layers. Its rulebook depends only on the sites, so layers sharing an ``indice_key`` reuse it.
- `SparseConv3d` (regular sparse conv, usually strided): an output site is active when any
  input site falls under its kernel window; this is what downsamples the grid.

Both hold ``.weight`` in `torch.nn.Conv3d` layout [cout, cin, kD, kH, kW], so results compare
directly with `F.conv3d` on `SparseTensor.dense()`. Departures from spconv: no dilation, no
transposed / inverse convolution, SubM kernels must be odd; the output sites of `SparseConv3d`
are ordered by their key (b, z, y, x) rather than in spconv's order (values are identical).
The backward pass is a hand-written `torch.autograd.Function` (same loop, transposed), which
avoids autograd's one zero-filled gradient buffer per kernel offset. Results are deterministic
on CPU; on CUDA `index_add_` accumulates with atomics, so sums may differ in the last bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn


def _triple(v) -> tuple[int, int, int]:
    t = tuple(int(x) for x in v) if isinstance(v, (tuple, list)) else (int(v),) * 3
    if len(t) != 3:
        raise ValueError(f"expected an int or 3 ints, got {v}")
    return t


class SparseTensor:
    """Active sites of a batch of 3D grids and their features.

    Args:
        features: [V, C] float features of the active sites.
        coords: int32 [V, 4] site coordinates (b, z, y, x), unique.
        spatial_shape: (D, H, W) grid size.
        batch_size: B (samples may have no active site).
        rulebooks: dict key -> `Rulebook`, shared by every tensor derived from this one so that
            later layers with the same ``indice_key`` find the rulebook.
    """

    def __init__(self, features, coords, spatial_shape, batch_size: int, rulebooks=None):
        if features.dim() != 2 or coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError(
                f"SparseTensor: features must be [V, C] and coords [V, 4] (b, z, y, x), got "
                f"{tuple(features.shape)} and {tuple(coords.shape)}"
            )
        if features.shape[0] != coords.shape[0]:
            raise ValueError(
                f"SparseTensor: {features.shape[0]} feature rows but {coords.shape[0]} coords"
            )
        self.features = features
        self.coords = coords.int()
        self.spatial_shape = _triple(spatial_shape)
        self.batch_size = int(batch_size)
        self.rulebooks = {} if rulebooks is None else rulebooks

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """Same sites (and shared rulebooks), new features [V, C']."""
        return SparseTensor(
            features, self.coords, self.spatial_shape, self.batch_size, self.rulebooks
        )

    def keys(self) -> torch.Tensor:
        """int64 [V] linear key ((b * D + z) * H + y) * W + x of every site."""
        return _keys(self.coords.long(), self.spatial_shape)

    def dense(self) -> torch.Tensor:
        """[B, C, D, H, W] dense grid, zeros at inactive sites."""
        D, H, W = self.spatial_shape
        B, C = self.batch_size, self.features.shape[1]
        out = self.features.new_zeros(B * D * H * W, C)
        out = out.index_copy(0, self.keys(), self.features)
        return out.view(B, D, H, W, C).permute(0, 4, 1, 2, 3)  # (B, C, D, H, W)

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={self.coords.shape[0]}, channels={self.features.shape[1]}, "
            f"spatial_shape={self.spatial_shape}, batch_size={self.batch_size})"
        )


def _keys(coords: torch.Tensor, shape) -> torch.Tensor:
    D, H, W = shape
    return ((coords[:, 0] * D + coords[:, 1]) * H + coords[:, 2]) * W + coords[:, 3]


@dataclass
class Rulebook:
    """Which input row feeds which output row through which kernel offset.

    ``pairs[k] = (in_rows, out_rows)`` for kernel offset k (row-major over kD, kH, kW);
    ``out_coords`` [V_out, 4] and ``out_shape`` describe the output sites.
    """

    kernel_size: tuple
    stride: tuple
    padding: tuple
    subm: bool
    num_in: int
    pairs: list
    out_coords: torch.Tensor
    out_shape: tuple


def _offsets(kernel_size, device) -> torch.Tensor:
    """int64 [K, 3] kernel offsets (kd, kh, kw), row-major like the weight's last 3 dims."""
    kd, kh, kw = kernel_size
    grids = torch.meshgrid(
        torch.arange(kd, device=device),
        torch.arange(kh, device=device),
        torch.arange(kw, device=device),
        indexing="ij",
    )
    return torch.stack([g.reshape(-1) for g in grids], 1)


def _split_pairs(k_of_pair, in_rows, out_rows, K):
    counts = torch.bincount(k_of_pair, minlength=K).tolist()  # pairs sorted by k already
    return list(zip(in_rows.split(counts), out_rows.split(counts)))


def build_rulebook(x: SparseTensor, kernel_size, stride, padding, subm: bool) -> Rulebook:
    """Rulebook of a convolution over the active sites of ``x`` (see the module docstring)."""
    ks, st, pd = _triple(kernel_size), _triple(stride), _triple(padding)
    if subm:
        return _subm_rulebook(x, ks)
    coords = x.coords.long()  # (V, 4) b, z, y, x
    dev, V = coords.device, coords.shape[0]
    K = ks[0] * ks[1] * ks[2]
    # regular conv: o = (i + padding - k) / stride must be an integer inside the output grid
    out_shape = tuple((n + 2 * p - k) // s + 1 for n, k, s, p in zip(x.spatial_shape, ks, st, pd))
    if min(out_shape) < 1:
        raise ValueError(
            f"SparseConv3d: output shape {out_shape} is empty for input {x.spatial_shape}, "
            f"kernel {ks}, stride {st}, padding {pd}"
        )
    # per axis first ((k_a, V) arrays, 3 + 3 + 3 rows instead of 27 x 3), then combined
    axis_o, axis_ok = [], []
    for a in range(3):
        num = coords[None, :, 1 + a] + pd[a] - torch.arange(ks[a], device=dev)[:, None]  # (k_a, V)
        o_a = torch.div(num, st[a], rounding_mode="floor")
        axis_o.append(o_a.view(-1))  # (k_a * V,) flat, read by index_select below
        axis_ok.append((o_a * st[a] == num) & (o_a >= 0) & (o_a < out_shape[a]))
    ok = axis_ok[0][:, None, None] & axis_ok[1][None, :, None] & axis_ok[2][None, None]
    kd, kh, kw, in_rows = ok.nonzero(as_tuple=True)  # (N_pairs,) sorted by offset
    k_idx = (kd * ks[1] + kh) * ks[2] + kw  # row-major offset index, like the weight
    at = lambda axis, k: axis_o[axis].index_select(0, k * V + in_rows)  # noqa: E731 (o of a pair)
    b = coords[:, 0].index_select(0, in_rows)  # (N_pairs,)
    cand = torch.stack([b, at(0, kd), at(1, kh), at(2, kw)], 1)  # (N_pairs, 4) b, z, y, x
    out_keys, out_rows = torch.unique(_keys(cand, out_shape), return_inverse=True)
    first = torch.full((out_keys.numel(),), cand.shape[0], dtype=torch.long, device=dev)
    first.scatter_reduce_(0, out_rows, torch.arange(cand.shape[0], device=dev), "amin")
    out_coords = cand.index_select(0, first).int()  # (V_out, 4), ordered by key
    pairs = _split_pairs(k_idx, in_rows, out_rows, K)
    return Rulebook(ks, st, pd, False, V, pairs, out_coords, out_shape)


def _subm_rulebook(x: SparseTensor, ks) -> Rulebook:
    """Submanifold rulebook: output sites = input sites, o reads i = o + k - center.

    Three tricks keep it fast: keys are computed in a grid padded by the kernel radius, so a
    neighbour key is the site key plus one constant per offset and an out-of-grid neighbour
    lands in the padding, where no site lives (no bounds checks); neighbours are found in a
    hash table (`_find`); and only half of the offsets are looked up, since (i, o) pairs
    offset k exactly when (o, i) pairs the mirrored offset K - 1 - k. The center offset pairs
    every site with itself.
    """
    dev, V = x.coords.device, x.coords.shape[0]
    D, H, W = x.spatial_shape
    r = [k // 2 for k in ks]
    Dp, Hp, Wp = D + 2 * r[0], H + 2 * r[1], W + 2 * r[2]
    c = x.coords.long()
    keys = ((c[:, 0] * Dp + c[:, 1] + r[0]) * Hp + c[:, 2] + r[1]) * Wp + c[:, 3] + r[2]  # (V,)
    if x.batch_size * Dp * Hp * Wp < 2**31 - 1:
        keys = keys.int()  # int32 arithmetic and compares are faster
    offs = _offsets(ks, dev) - torch.tensor(r, device=dev)  # (K, 3) dz, dy, dx
    K = offs.shape[0]
    half = K // 2  # offsets before the center; the rest are their mirrors
    delta = (offs[:half, 0] * Hp + offs[:half, 1]) * Wp + offs[:half, 2]  # (half,)
    rows, found = _find(keys, keys[None, :] + delta.to(keys.dtype)[:, None])  # (half, V) each
    k_idx, out_rows = found.nonzero(as_tuple=True)  # sorted by k
    in_rows = rows[k_idx, out_rows].long()  # offset k: out site out_rows reads in_rows
    counts = torch.bincount(k_idx, minlength=half).tolist()
    ins, outs = in_rows.split(counts), out_rows.split(counts)
    center = torch.arange(V, device=dev)
    pairs = list(zip(ins, outs)) + [(center, center)] + list(zip(outs, ins))[::-1]
    return Rulebook(ks, (1, 1, 1), tuple(r), True, V, pairs, x.coords, x.spatial_shape)


def _gather(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``t[index]`` for a 1-D ``t``, by index_select: about 3x faster on CPU."""
    return t.index_select(0, index.reshape(-1)).view(index.shape)


def table_bits(num_keys: int) -> int:
    """log2 of the hash table size of `_find` for ``num_keys`` keys: 16 to 32 slots per key."""
    return max(12, (16 * num_keys - 1).bit_length())


def _slots(keys: torch.Tensor, bits: int) -> torch.Tensor:
    """int64 slot in [0, 2^bits) of every key: the top ``bits`` of the low 32 bits of the key's
    low 31 bits times 2^32 / golden ratio (Fibonacci hashing; < 2^63, so no overflow)."""
    return (((keys.long() & 0x7FFFFFFF) * 0x9E3779B1) & 0xFFFFFFFF) >> (32 - bits)


def _find(keys: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of the unique integer ``keys`` [V] that equal ``queries`` [...]: (rows, found),
    both shaped like ``queries``; ``rows`` is meaningful only where ``found``.

    A hash table of 16 to 32 slots per key (`_slots`: a multiplicative hash, which spreads
    keys that differ by the grid's strides) holds in each slot the row of one key that hashes
    there (the last). A query reads its slot and is found when that row's key equals it. A
    key that lost its slot to another can only be found that way by luck, so the queries whose
    slot is shared are looked up again among the few lost keys (sorted).
    """
    V, dev = keys.numel(), keys.device
    if V == 0:
        return torch.zeros_like(queries), torch.zeros_like(queries, dtype=torch.bool)
    bits = table_bits(V)
    slot = _slots(keys, bits)  # (V,)
    row = torch.arange(V, dtype=torch.int32, device=dev)
    table = torch.full((1 << bits,), -1, dtype=torch.int32, device=dev)
    table.scatter_reduce_(0, slot, row, "amax")  # (slots,) the last row in each slot, or -1
    rows = _gather(table, _slots(queries, bits)).clamp_(min=0)
    found = _gather(keys, rows) == queries  # (an empty slot's 0 is row 0, whose key is elsewhere)
    lost = _gather(table, slot) != row  # (V,) keys whose slot holds another row
    if lost.any():
        shared = torch.zeros(V, dtype=torch.bool, device=dev)
        shared[_gather(table, slot[lost]).long()] = True  # rows that hold a shared slot
        again = (~found & _gather(shared, rows)).nonzero(as_tuple=True)
        lost_keys, order = torch.sort(keys[lost])
        q = queries[again]
        pos = torch.searchsorted(lost_keys, q).clamp_(max=lost_keys.numel() - 1)
        ok = lost_keys[pos] == q
        lost_rows = row[lost][order[pos]]
        rows[again] = torch.where(ok, lost_rows, rows[again])
        found[again] = ok
    return rows, found


class _RulebookConv(torch.autograd.Function):
    """out[o] = sum_k sum_(i, o) in rulebook[k] features[i] @ W[k]; W: (K, cin, cout)."""

    @staticmethod
    def forward(ctx, features, weight, pairs, num_out):
        out = features.new_zeros(num_out, weight.shape[2])
        for k, (i_rows, o_rows) in enumerate(pairs):
            if i_rows is o_rows:  # SubM center offset: every site reads itself
                out += features @ weight[k]
            elif i_rows.numel():
                out.index_add_(0, o_rows, features.index_select(0, i_rows) @ weight[k])
        ctx.save_for_backward(features, weight)
        ctx.pairs = pairs
        return out

    @staticmethod
    def backward(ctx, grad_out):
        features, weight = ctx.saved_tensors
        grad_in = torch.zeros_like(features) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros_like(weight) if ctx.needs_input_grad[1] else None
        for k, (i_rows, o_rows) in enumerate(ctx.pairs):
            if not i_rows.numel():
                continue
            if i_rows is o_rows:  # SubM center offset
                if grad_in is not None:
                    grad_in += grad_out @ weight[k].t()
                if grad_w is not None:
                    grad_w[k] = features.t() @ grad_out
                continue
            g = grad_out.index_select(0, o_rows)  # (n_k, cout)
            if grad_in is not None:
                grad_in.index_add_(0, i_rows, g @ weight[k].t())
            if grad_w is not None:
                grad_w[k] = features.index_select(0, i_rows).t() @ g
        return grad_in, grad_w, None, None


class _SparseConvBase(nn.Module):
    subm = False

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, bias=True, indice_key=None):
        super().__init__()
        self.in_channels, self.out_channels = int(cin), int(cout)
        self.kernel_size, self.stride = _triple(kernel_size), _triple(stride)
        self.padding = _triple(padding)
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(cout, cin, *self.kernel_size))  # Conv3d layout
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        # same init as nn.Conv3d (kaiming-uniform with a = sqrt(5))
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)

    def _rulebook(self, x: SparseTensor) -> Rulebook:
        rb = x.rulebooks.get(self.indice_key) if self.indice_key is not None else None
        if rb is not None:
            same = (rb.kernel_size, rb.stride, rb.padding, rb.subm) == (
                self.kernel_size,
                self.stride,
                self.padding,
                self.subm,
            )
            if not same or rb.num_in != x.coords.shape[0]:
                raise ValueError(
                    f"{type(self).__name__}: indice_key {self.indice_key!r} was built for "
                    f"kernel {rb.kernel_size}, stride {rb.stride}, padding {rb.padding}, subm "
                    f"{rb.subm} on {rb.num_in} sites; this layer has kernel {self.kernel_size}, "
                    f"stride {self.stride}, padding {self.padding} on {x.coords.shape[0]} sites"
                )
            return rb
        rb = build_rulebook(x, self.kernel_size, self.stride, self.padding, self.subm)
        if self.indice_key is not None:
            x.rulebooks[self.indice_key] = rb
        return rb

    def forward(self, x: SparseTensor) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x)}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__}: expected {self.in_channels} input channels, got "
                f"features {tuple(x.features.shape)}"
            )
        if x.features.dtype != self.weight.dtype:
            raise TypeError(
                f"{type(self).__name__}: features are {x.features.dtype} but the weight is "
                f"{self.weight.dtype}"
            )
        rb = self._rulebook(x)
        w = self.weight.flatten(2).permute(2, 1, 0).contiguous()  # (K, cin, cout)
        out = _RulebookConv.apply(x.features, w, rb.pairs, rb.out_coords.shape[0])  # (V', cout)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(out, rb.out_coords, rb.out_shape, x.batch_size, x.rulebooks)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, bias={self.bias is not None}, "
            f"indice_key={self.indice_key!r}"
        )


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse conv: outputs at the input's active sites only (stride 1, padding
    kernel // 2, odd kernels). Equal to `F.conv3d(x.dense(), weight, padding=k // 2)` at the
    active sites. Layers sharing ``key`` reuse one rulebook."""

    subm = True

    def __init__(self, cin, cout, kernel_size, bias=True, key=None):
        ks = _triple(kernel_size)
        if any(k % 2 == 0 for k in ks):
            raise ValueError(f"SubMConv3d needs odd kernel sizes, got {ks}")
        super().__init__(cin, cout, ks, 1, tuple(k // 2 for k in ks), bias, key)


class SparseConv3d(_SparseConvBase):
    """Regular sparse conv: an output site is active when its kernel window covers an active
    input site. Equal to `F.conv3d(x.dense(), weight, stride=stride, padding=padding)` at the
    output's active sites (zero elsewhere)."""

    def __init__(self, cin, cout, kernel_size, stride=1, padding=0, bias=True, key=None):
        super().__init__(cin, cout, kernel_size, stride, padding, bias, key)


class SparseBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over the active features [V, C] (statistics over active sites only)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_features(super().forward(x.features))


class SparseReLU(nn.ReLU):
    """ReLU on the active features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_features(super().forward(x.features))
