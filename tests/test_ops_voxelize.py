"""Hard voxelization: equal to a Python-loop oracle (always) and to spconv's PointToVoxel."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import DATA_SAMPLES, need_reference
from hypothesis import given, settings
from hypothesis import strategies as st

from msf3d_minimal.ops import grid_size, voxelize

PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
SETTINGS = {  # name: (voxel_size, max_points, max_voxels), the paper's pillar and voxel rows
    "pillar": ((0.2, 0.2, 8.0), 20, 40000),
    "voxel": ((0.1, 0.1, 0.2), 10, 120000),
}

try:
    from spconv.pytorch.utils import PointToVoxel

    HAVE_SPCONV = True
except ImportError:  # test-only extra
    HAVE_SPCONV = False


def oracle(points: np.ndarray, voxel_size, pc_range, max_points, max_voxels):
    """Obviously correct loop over points: the rule of docs/design.md ("4. Points, voxels, BEV maps"), written out."""
    f32 = np.float32
    lo = [f32(v) for v in pc_range[:3]]
    vs = [f32(v) for v in voxel_size]
    grid = [round(float((f32(pc_range[i + 3]) - lo[i]) / vs[i])) for i in range(3)]
    voxels: dict[tuple, list] = {}  # insertion order = order of first point
    for p in points:
        cell = [math.floor(float((f32(p[i]) - lo[i]) / vs[i])) for i in range(3)]
        if any(c < 0 or c >= g for c, g in zip(cell, grid)):
            continue
        key = (cell[2], cell[1], cell[0])  # z, y, x
        if key not in voxels:
            if len(voxels) == max_voxels:
                continue
            voxels[key] = []
        if len(voxels[key]) < max_points:
            voxels[key].append(p)
    C = points.shape[1]
    out = np.zeros((len(voxels), max_points, C), np.float32)
    for v, pts in enumerate(voxels.values()):
        out[v, : len(pts)] = pts
    coords = np.array(list(voxels.keys()), np.int32).reshape(-1, 3)
    nums = np.array([len(p) for p in voxels.values()], np.int32)
    return out, coords, nums


def realistic_cloud(n: int, sweeps: int = 1, seed: int = 0) -> torch.Tensor:
    """A LiDAR-like cloud [n, 5]: a ground ring pattern denser near the sensor, a few box-shaped
    clusters, points beyond the range; sweeps shifted along x with their time lag."""
    g = torch.Generator().manual_seed(seed)
    per = n // sweeps
    parts = []
    for s in range(sweeps):
        r = 1.0 + 70.0 * torch.rand(per, generator=g) ** 2  # dense near the sensor
        a = 2 * math.pi * torch.rand(per, generator=g)
        z = -1.8 + 0.3 * torch.randn(per, generator=g)
        objects = torch.rand(per, generator=g) < 0.3  # points on a few upright clusters
        k = torch.randint(0, 12, (per,), generator=g)
        r = torch.where(objects, 5.0 + 4.0 * k + 0.5 * torch.rand(per, generator=g), r)
        a = torch.where(objects, 0.5 * k + 0.05 * torch.rand(per, generator=g), a)
        z = torch.where(objects, -1.5 + 2.0 * torch.rand(per, generator=g), z)
        xyz = torch.stack([r * torch.cos(a) + 0.5 * s, r * torch.sin(a), z], 1)
        feats = torch.stack([torch.rand(per, generator=g), torch.full((per,), 0.05 * s)], 1)
        parts.append(torch.cat([xyz, feats], 1))
    return torch.cat(parts)


def check_equal(ours, ref):
    (v1, c1, n1), (v2, c2, n2) = ours, ref
    assert c1.dtype == torch.int32 and n1.dtype == torch.int32
    assert torch.equal(c1, torch.as_tensor(c2)), "coords / voxel order differ"
    assert torch.equal(n1, torch.as_tensor(n2)), "points per voxel differ"
    assert torch.equal(v1, torch.as_tensor(v2)), "per-voxel points differ"


# ---- oracle (always runs) -----------------------------------------------------------------

SMALL_RANGE = (-1.0, -1.0, -0.5, 1.0, 1.0, 0.5)
SMALL_VOXEL = (0.5, 0.5, 0.5)  # 4 x 4 x 2 grid
# coordinates hitting cell boundaries, the range edges, just inside/outside, and beyond
EDGES = [-1.5, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 0.999, 1.0, 1.5, np.nextafter(1.0, 0)]
coord = st.one_of(st.sampled_from(EDGES), st.floats(-1.25, 1.25, width=32))
point = st.tuples(coord, coord, st.sampled_from([-0.6, -0.5, -0.1, 0.0, 0.49, 0.5]), coord)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    pool=st.lists(point, min_size=1, max_size=12),
    picks=st.lists(st.integers(0, 11), max_size=60),  # indices into the pool: duplicates
    max_points=st.integers(1, 4),
    max_voxels=st.integers(1, 12),
)
def test_equals_loop_oracle(pool, picks, max_points, max_voxels):
    pts = np.array([pool[i % len(pool)] for i in picks], np.float32).reshape(-1, 4)
    ours = voxelize(torch.from_numpy(pts), SMALL_VOXEL, SMALL_RANGE, max_points, max_voxels)
    ref = oracle(pts, SMALL_VOXEL, SMALL_RANGE, max_points, max_voxels)
    check_equal(ours, ref)


def test_edge_cases_against_oracle():
    cases = {
        "empty": np.zeros((0, 4), np.float32),
        "all out of range": np.array([[5, 0, 0, 1], [0, -3, 0, 1], [0, 0, 0.5, 1]], np.float32),
        "boundaries": np.array([[x, y, 0, 1] for x in EDGES for y in EDGES], np.float32),
        "duplicates": np.tile(np.array([[0.1, 0.1, 0.1, 2.0]], np.float32), (9, 1)),
    }
    for name, pts in cases.items():
        for mp, mv in [(1, 1), (3, 2), (10, 100)]:
            ours = voxelize(torch.from_numpy(pts), SMALL_VOXEL, SMALL_RANGE, mp, mv)
            check_equal(ours, oracle(pts, SMALL_VOXEL, SMALL_RANGE, mp, mv))
            assert ours[0].shape[1:] == (mp, 4), name
    v, c, n = voxelize(torch.from_numpy(cases["empty"]), SMALL_VOXEL, SMALL_RANGE, 3, 5)
    assert v.shape == (0, 3, 4) and c.shape == (0, 3) and n.shape == (0,)


def test_caps_drop_what_they_should():
    pts = realistic_cloud(20000, seed=3)
    vs, mp, mv = (0.8, 0.8, 8.0), 5, 300
    v, c, n = voxelize(pts, vs, PC_RANGE, mp, mv)
    v_all, c_all, n_all = voxelize(pts, vs, PC_RANGE, 400, 10**6)
    assert len(c) == mv < len(n_all)  # max_voxels drops the later voxels ...
    assert torch.equal(c, c_all[:mv])  # ... and keeps the first ones
    assert int(n_all.max()) > mp and torch.equal(n, n_all[:mv].clamp(max=mp))
    assert torch.equal(v, v_all[:mv, :mp])  # max_points keeps each voxel's first points
    assert torch.equal(voxelize(pts, vs, PC_RANGE, mp, mv)[0], v)  # deterministic
    assert grid_size(vs, PC_RANGE) == (128, 128, 1)


def test_realistic_cloud_against_oracle():
    pts = realistic_cloud(3000, sweeps=2, seed=1)
    for vs, mp, _ in SETTINGS.values():
        ours = voxelize(pts, vs, PC_RANGE, mp, 500)
        check_equal(ours, oracle(pts.numpy(), vs, PC_RANGE, mp, 500))


def test_huge_grid_uses_int64_keys_against_oracle():
    # 0.5 mm cells over the full range: 204800 x 204800 x 16 cells, past 2**31, so the linear
    # keys fall back to int64; the result must not change
    vs = (0.0005, 0.0005, 0.5)
    nx, ny, nz = grid_size(vs, PC_RANGE)
    assert nx * ny * nz > 2**31
    g = torch.Generator().manual_seed(4)
    pts = torch.cat([(torch.rand(300, 3, generator=g) - 0.5) * 120, torch.rand(300, 1)], 1)
    pts = torch.cat([pts, pts[:50], pts[:5] + 1e-4])  # duplicates and near-duplicates
    pts[:, 2] = pts[:, 2].clamp(-6, 4)
    for mp, mv in [(2, 1000), (1, 40)]:
        check_equal(voxelize(pts, vs, PC_RANGE, mp, mv), oracle(pts.numpy(), vs, PC_RANGE, mp, mv))


@pytest.mark.parametrize("n", [1, 2, 500])
def test_input_points_are_never_modified(n):
    # (a (1, 3) slice transposed is already "contiguous": a copy must still be made)
    points = torch.rand(n, 4, generator=torch.Generator().manual_seed(n)) * 4 - 2
    before = points.clone()
    voxels, coords, num = voxelize(points, (1.0, 1.0, 1.0), (-2, -2, -2, 2, 2, 2), 3, 100)
    assert torch.equal(points, before) and int(num.sum()) >= 1
    assert coords.is_contiguous() and voxels.is_contiguous()


def test_float64_points_keep_their_dtype():
    pts = realistic_cloud(2000, seed=5)
    vs, mp, _ = SETTINGS["pillar"]
    v64, c64, n64 = voxelize(pts.double(), vs, PC_RANGE, mp, 300)
    v32, c32, n32 = voxelize(pts, vs, PC_RANGE, mp, 300)
    assert v64.dtype == torch.float64  # cells follow the float32 rule, the features are kept
    assert torch.equal(c64, c32) and torch.equal(n64, n32) and torch.equal(v64.float(), v32)


@pytest.mark.parametrize(
    "points, match",
    [
        (torch.zeros(10, 2), r"\[P, C\] with C >= 3"),
        (torch.zeros(10), r"\[P, C\]"),
        (torch.tensor([[0.0, 0, 0, 1], [float("nan"), 0, 0, 1]]), "NaN or inf.*row 1"),
        (torch.tensor([[0.0, float("inf"), 0, 1]]), "NaN or inf.*row 0"),
        (torch.zeros(3, 4, dtype=torch.int64), "floating point"),
    ],
)
def test_bad_points_raise(points, match):
    with pytest.raises((ValueError, TypeError), match=match):
        voxelize(points, SMALL_VOXEL, SMALL_RANGE, 4, 10)


def test_bad_arguments_raise():
    pts = torch.zeros(4, 4)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(pts, (0.5, 0.0, 0.5), SMALL_RANGE, 4, 10)
    with pytest.raises(ValueError, match="point_cloud_range"):
        voxelize(pts, SMALL_VOXEL, (1, 0, 0, 0, 1, 1), 4, 10)
    with pytest.raises(ValueError, match="max_points"):
        voxelize(pts, SMALL_VOXEL, SMALL_RANGE, 0, 10)


# ---- spconv's PointToVoxel (reference) ----------------------------------------------------


def spconv_voxelize(points, voxel_size, max_points, max_voxels):
    gen = PointToVoxel(
        vsize_xyz=list(voxel_size),
        coors_range_xyz=list(PC_RANGE),
        num_point_features=points.shape[1],
        max_num_voxels=max_voxels,
        max_num_points_per_voxel=max_points,
    )
    return gen(points)


def data_sample_clouds() -> list[torch.Tensor]:
    """Real clouds from data_samples: each key frame alone, and all LiDAR files stacked (a
    multi-sweep-sized cloud)."""
    files = sorted(DATA_SAMPLES.glob("**/LIDAR_TOP/*.pcd.bin"))
    if not files:
        return []
    from msf3d_minimal.data.points import load_points_file

    clouds = [torch.from_numpy(load_points_file(f)) for f in files[:2]]
    clouds.append(torch.cat([torch.from_numpy(load_points_file(f)) for f in files[:10]]))
    return clouds


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_equals_spconv_on_realistic_clouds(setting):
    need_reference(HAVE_SPCONV, "spconv")
    vs, mp, mv = SETTINGS[setting]
    for seed, (n, sweeps) in enumerate([(40000, 1), (120000, 10)]):
        pts = realistic_cloud(n, sweeps, seed)
        check_equal(voxelize(pts, vs, PC_RANGE, mp, mv), spconv_voxelize(pts, vs, mp, mv))
        # tight caps: both overflow paths active
        check_equal(voxelize(pts, vs, PC_RANGE, 3, 2000), spconv_voxelize(pts, vs, 3, 2000))


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_equals_spconv_on_data_samples(setting):
    need_reference(HAVE_SPCONV, "spconv")
    clouds = data_sample_clouds()
    if not clouds:
        pytest.skip("data_samples has no LiDAR files yet")
    vs, mp, mv = SETTINGS[setting]
    for pts in clouds:
        check_equal(voxelize(pts, vs, PC_RANGE, mp, mv), spconv_voxelize(pts, vs, mp, mv))
        check_equal(voxelize(pts, vs, PC_RANGE, 2, 1000), spconv_voxelize(pts, vs, 2, 1000))
