"""Hard voxelization: points -> fixed-size voxels, vectorised, no loop over points or voxels.

The rule (DESIGN.md "LiDAR ops", identical to spconv's ``PointToVoxel`` and mmdetection3d's
hard voxelization):

1. cell = floor((p - min) / voxel_size), computed in float32, per axis x, y, z;
   grid = round((max - min) / voxel_size); a point with any cell < 0 or >= grid is dropped;
2. voxels are numbered in the order of their first point in the input;
3. points keep their input order inside a voxel; points past ``max_points`` in a voxel are
   dropped;
4. voxels past ``max_voxels`` (numbered by step 2) are dropped with all their points.

How it is vectorised: one stable sort of the points by their linear cell key groups the points
of each voxel together in input order (step 3 is the rank inside a group); the first point of
each group (its smallest index, thanks to the stable sort) gives the voxel order of step 2 by a
prefix sum over the input rows. spconv does the same with a hash table and a serial
loop in C++; the sort gives the same numbering.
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
    device, C = points.device, points.shape[1]
    vs = torch.tensor(voxel_size, dtype=torch.float32, device=device)
    lo = torch.tensor(point_cloud_range[:3], dtype=torch.float32, device=device)
    nx, ny, nz = grid_size(voxel_size, point_cloud_range)
    gridf = torch.tensor([nx, ny, nz], dtype=torch.float32, device=device)
    # int32 keys sort about twice as fast as int64; fall back for grids past 2**31 cells
    key_dtype = torch.int32 if nx * ny * nz < 2**31 - 1 else torch.int64
    outside_key = torch.iinfo(key_dtype).max  # sorts after every cell

    # 1. cell per point in float32 (the reference rule); outside points get the largest key
    cell = torch.floor((points[:, :3].float() - lo) / vs)  # (P, 3) x, y, z, float
    inside = ((cell >= 0) & (cell < gridf)).all(1)  # (P,)
    cell = cell.to(key_dtype)  # (P, 3); rows of outside points are garbage, never read
    key = (cell[:, 2] * ny + cell[:, 1]) * nx + cell[:, 0]  # (P,) z-major linear key
    key = torch.where(inside, key, outside_key)

    # 2. group points by cell; the stable sort keeps input order inside a group
    key_sorted, order = torch.sort(key, stable=True)  # (P,)
    n_in = int(inside.sum())
    key_sorted, order = key_sorted[:n_in], order[:n_in]  # (P_in,) drop the outside points
    new_group = torch.ones(n_in, dtype=torch.bool, device=device)
    new_group[1:] = key_sorted[1:] != key_sorted[:-1]
    group_start = new_group.nonzero()[:, 0]  # (G,) sorted position of each group's first point
    group_of = torch.cumsum(new_group, 0) - 1  # (P_in,) group id of each sorted point
    rank_in_group = torch.arange(n_in, device=device) - group_start[group_of]  # (P_in,)

    # 3. voxels numbered by their first point: a group's voxel number is the count of groups
    #    whose first point comes before its own (a prefix sum over input rows, no second sort)
    first_point = order[group_start]  # (G,) smallest input index of each group (stable sort)
    is_first = torch.zeros(len(points), dtype=torch.int32, device=device)
    is_first[first_point] = 1
    voxel_of_group = (torch.cumsum(is_first, 0, dtype=torch.int64) - 1)[first_point]  # (G,)
    voxel_order = torch.empty_like(voxel_of_group)  # (G,) group of each voxel
    voxel_order[voxel_of_group] = torch.arange(len(first_point), device=device)
    num_voxels = min(len(first_point), max_voxels)

    # 4. apply both caps and copy the kept points into their slots
    voxel_id = voxel_of_group[group_of]  # (P_in,) voxel of each sorted point
    keep = ((voxel_id < num_voxels) & (rank_in_group < max_points)).nonzero()[:, 0]
    slot = voxel_id[keep] * max_points + rank_in_group[keep]  # flat slot in (V * max_points)
    voxels = points.new_zeros(num_voxels * max_points, C)
    voxels.index_copy_(0, slot, points.index_select(0, order[keep]))
    voxels = voxels.view(num_voxels, max_points, C)

    first_of_voxel = first_point[voxel_order[:num_voxels]]  # (V,) input row of each voxel
    coords = cell.index_select(0, first_of_voxel).flip(1).int()  # (V, 3) z, y, x
    group_size = torch.diff(group_start, append=group_start.new_tensor([n_in]))  # (G,)
    num_points = group_size[voxel_order[:num_voxels]].clamp(max=max_points).int()  # (V,)
    return voxels, coords, num_points
