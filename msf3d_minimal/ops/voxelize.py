"""Hard voxelization: points -> fixed-size voxels, vectorised, no loop over points or voxels.

The rule (docs/design.md, "4. Points, voxels, BEV maps"; identical to spconv's ``PointToVoxel`` and mmdetection3d's
hard voxelization):

1. cell = floor((p - min) / voxel_size), computed in float32, per axis x, y, z;
   grid = round((max - min) / voxel_size); a point with any cell < 0 or >= grid is dropped;
2. voxels are numbered in the order of their first point in the input;
3. points keep their input order inside a voxel; points past ``max_points`` in a voxel are
   dropped;
4. voxels past ``max_voxels`` (numbered by step 2) are dropped with all their points.

How it is vectorised: one stable sort of the points by their linear cell key groups the points
of each voxel together in input order (step 3 is the rank inside a group); the first point of
each group (its smallest index, thanks to the stable sort) gives the voxel order of step 2, by
a second, small sort of the groups by that first row. Every input row then gets the flat slot
(voxel * max_points + rank) its point goes to, or one spare slot for the points dropped, and
one copy in input order moves all points at once. spconv does the same with a hash table and
a serial loop in C++; the sorts give the same numbering. The float32 cell rule and every output
are exactly spconv's; only the route differs.
"""

from __future__ import annotations

import torch


def grid_size(voxel_size, point_cloud_range) -> tuple[int, int, int]:
    """Number of cells (nx, ny, nz) of the grid: round((max - min) / voxel_size) per axis."""
    vs = torch.tensor(voxel_size, dtype=torch.float32)
    pr = torch.tensor(point_cloud_range, dtype=torch.float32)
    g = torch.round((pr[3:] - pr[:3]) / vs).long()
    return tuple(int(v) for v in g)


def _check(points, voxel_size, point_cloud_range, max_points, max_voxels):
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"voxelize: points must be a torch.Tensor, got {type(points).__name__}")
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(
            f"voxelize: points must be [P, C] with C >= 3 (x, y, z, ...), got {tuple(points.shape)}"
        )
    if not points.is_floating_point():
        raise TypeError(f"voxelize: points must be floating point, got {points.dtype}")
    # one cheap reduction first; the exact (slower) check only when the sum is not finite
    if points.numel() and not torch.isfinite(points.sum()) and not torch.isfinite(points).all():
        bad = (~torch.isfinite(points)).any(1).nonzero()[:, 0]
        raise ValueError(
            f"voxelize: points contain NaN or inf in {bad.numel()} row(s), first at row "
            f"{int(bad[0])}: {points[bad[0]].tolist()}"
        )
    if len(voxel_size) != 3 or min(voxel_size) <= 0:
        raise ValueError(f"voxelize: voxel_size must be 3 positive numbers, got {voxel_size}")
    if len(point_cloud_range) != 6 or any(
        point_cloud_range[i + 3] <= point_cloud_range[i] for i in range(3)
    ):
        raise ValueError(
            "voxelize: point_cloud_range must be (x0, y0, z0, x1, y1, z1) with max > min, "
            f"got {point_cloud_range}"
        )
    if max_points < 1 or max_voxels < 1:
        raise ValueError(
            f"voxelize: max_points and max_voxels must be >= 1, got {max_points}, {max_voxels}"
        )


def voxelize(
    points: torch.Tensor,
    voxel_size,
    point_cloud_range,
    max_points: int,
    max_voxels: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Hard voxelization of one point cloud.

    Args:
        points: [P, C] float points, the first three columns x, y, z (metres).
        voxel_size: (vx, vy, vz) metres.
        point_cloud_range: (x0, y0, z0, x1, y1, z1) metres.
        max_points: points kept per voxel (later ones dropped).
        max_voxels: voxels kept (later ones, by first point, dropped).

    Returns:
        voxels: [V, max_points, C] points of each voxel in input order, zero-padded;
        coords: int32 [V, 3] voxel cell (z, y, x);
        num_points: int32 [V] number of points kept in each voxel (1..max_points).
    """
    _check(points, voxel_size, point_cloud_range, max_points, max_voxels)
    device, P, C = points.device, points.shape[0], points.shape[1]
    vs = torch.tensor(voxel_size, dtype=torch.float32, device=device)
    lo = torch.tensor(point_cloud_range[:3], dtype=torch.float32, device=device)
    nx, ny, nz = grid_size(voxel_size, point_cloud_range)
    # int32 keys sort about twice as fast as int64; fall back for grids past 2**31 cells
    key_dtype = torch.int32 if nx * ny * nz < 2**31 - 1 else torch.int64
    outside_key = nx * ny * nz  # one past the last cell: outside points sort last

    # 1. cell per point in float32 (the reference rule), then one linear key per point
    #    (axis-major (3, P): each axis contiguous, so every pass below is a plain one)
    xyz = points[:, :3].t().to(torch.float32, memory_format=torch.contiguous_format, copy=True)
    cell = xyz.sub_(lo[:, None]).div_(vs[:, None]).floor_()  # (3, P) x, y, z, float; a copy
    grid = torch.tensor([nx, ny, nz], dtype=torch.float32, device=device)[:, None]
    outside = (cell.amin(0) < 0).logical_or_((cell - grid).amax(0) >= 0)  # (P,) (fewest passes)
    cell = cell.to(key_dtype)  # (3, P); columns of outside points are garbage, never read
    key = (cell[2] * ny + cell[1]).mul_(nx).add_(cell[0])  # (P,) z-major linear key
    key.masked_fill_(outside, outside_key)

    # 2. group points by cell; the stable sort keeps input order inside a group, so a group's
    #    first sorted point is also its first point in the input
    key_sorted, order = torch.sort(key, stable=True)  # (P,)
    n_in = int(torch.searchsorted(key_sorted, outside_key))  # points inside the grid
    key_sorted, order = key_sorted[:n_in], order[:n_in]  # (P_in,) drop the outside points
    new_group = torch.ones(n_in, dtype=torch.bool, device=device)
    torch.ne(key_sorted[1:], key_sorted[:-1], out=new_group[1:])
    group_start = new_group.nonzero()[:, 0]  # (G,) sorted position of each group's first point
    group_size = torch.diff(group_start, append=group_start.new_tensor([n_in]))  # (G,)
    first_row = order.index_select(0, group_start)  # (G,) input row of each group's first point

    # 3. voxels numbered by their first point: the groups sorted by their first input row
    #    (distinct rows: any sort will do; int32 sorts faster)
    row_dtype = torch.int32 if P < 2**31 else torch.int64
    first_row, group = torch.sort(first_row.to(row_dtype))  # (G,) rising first rows, groups
    voxel_row, group = first_row[:max_voxels], group[:max_voxels]  # (V,) each
    start = group_start.index_select(0, group)  # (V,) sorted position of its first point
    num_points = group_size.index_select(0, group).clamp_(max=max_points)  # (V,) points kept
    coords = torch.stack(
        [cell[a].index_select(0, voxel_row) for a in (2, 1, 0)], 1
    ).int()  # (V, 3) z, y, x

    # 4. the slot of every kept point: the k-th kept point overall is point r of voxel v, at
    #    sorted position start[v] + r, and goes to flat slot v * max_points + r
    #    (r = k - first_kept[v]); every other point goes to one spare slot past the end
    num_voxels, kept = len(voxel_row), int(num_points.sum())
    first_kept = torch.cumsum(num_points, 0) - num_points  # (V,) index k of each voxel's point 0
    rank = torch.arange(kept, device=device)  # (K,) turned into r by subtracting first_kept
    per_kept = lambda v: torch.repeat_interleave(v, num_points, output_size=kept)  # noqa: E731
    src = order.index_select(0, per_kept(start - first_kept) + rank)  # (K,) input row
    slot = per_kept(torch.arange(num_voxels, device=device) * max_points - first_kept) + rank
    spare = num_voxels * max_points
    slot_of_row = torch.full((P,), spare, dtype=torch.int64, device=device)  # (P,)
    slot_of_row.index_copy_(0, src, slot)

    # 5. one copy in input order (sequential reads: faster than gathering the kept rows);
    #    the spare slot takes every dropped point and is cut off, empty slots stay zero
    voxels = points.new_zeros(spare + 1, C)
    voxels.index_copy_(0, slot_of_row, points)
    return voxels[:spare].view(num_voxels, max_points, C), coords, num_points.int()
