"""sct_core.crop with known geometry: the cylinder crops of equation 1, point clusters, the nearest cluster."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sct_core.anchors import ANCHORS_CAM
from sct_core.crop import PointGrid, crop_cylinders, crop_cylinders_bruteforce, nearest_cluster, point_clusters

from .scenes import ANCHORS, box_surface_points


def test_crop_grid_equals_bruteforce() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3000, 3, generator=g) * torch.tensor([20.0, 3.0, 30.0]) - torch.tensor([10.0, 1.5, 0.0])
    centres = torch.rand(40, 3, generator=g) * torch.tensor([20.0, 1.0, 30.0]) - torch.tensor([10.0, 0.5, 0.0])
    # centres beyond the points on every side, some close enough that a crop reaches the edge of the points' grid
    beyond = torch.tensor([[-11.5, 0.0, 5.0], [11.0, 0.0, 5.0], [0.0, 0.0, -2.0], [0.0, 0.0, 31.5], [-40, 0, -40]])
    centres = torch.cat([centres, beyond])
    for cell in (0.3, 0.5, 2.0):
        fast = crop_cylinders(pts, centres, ANCHORS, cell_m=cell, max_pairs_per_chunk=5000)
        ref = crop_cylinders_bruteforce(pts, centres, ANCHORS)
        assert torch.equal(fast.set_id, ref.set_id) and torch.equal(fast.point, ref.point)
    assert ref.n_sets == 135 and len(ref.set_id) > 100
    assert ref.counts[120:132].sum() > 0 and ref.counts[132:].sum() == 0


def test_crop_is_the_cylinder_of_equation_1() -> None:
    a = ANCHORS[2]  # vehicle: half height 0.815, radius ||(1.88, 4.58)|| / 2 = 2.4755
    r = float(torch.linalg.norm(a[[0, 2]]) / 2)
    pts = torch.tensor([[r - 1e-3, 0.0, 0.0], [r + 1e-3, 0.0, 0.0], [0.0, 0.8, 0.0], [0.0, 0.82, 0.0], [1.0, 0.0, 1.0]])
    crops = crop_cylinders(pts, torch.zeros(1, 3), a[None])
    assert crops.members(0).tolist() == [0, 2, 4]


def test_point_clusters_split_at_gaps_and_keep_sparse_scan_lines_together() -> None:
    """Two cars 0.7 m apart fall into two clusters at 0.3 m voxels; scan lines 0.28 m apart (a car at 40 m) stay
    one; points the same distance apart as the voxel never split."""
    rng = np.random.default_rng(5)
    a = box_surface_points(np.array([0.0, 0.8, 10.0]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 2000, rng)
    b = box_surface_points(np.array([0.0, 0.8, 14.9]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 2000, rng)
    labels = point_clusters(torch.tensor(np.concatenate([a, b]), dtype=torch.float32), 0.3)
    assert len(set(labels[:2000].tolist())) == 1 and len(set(labels[2000:].tolist())) == 1
    assert labels[0] != labels[2000]
    rows = torch.stack(torch.meshgrid(torch.arange(0, 4, 0.05), torch.arange(0, 1.4, 0.28), indexing="ij"), -1)
    lines = torch.cat(
        [rows.reshape(-1, 2)[:, :1], rows.reshape(-1, 2)[:, 1:], torch.full((rows[..., 0].numel(), 1), 40.0)], 1
    )
    assert point_clusters(lines, 0.3).unique().numel() == 1
    assert point_clusters(torch.zeros(0, 3), 0.3).shape == (0,)
    with pytest.raises(ValueError, match="voxel_m"):
        point_clusters(lines, 0.0)


def test_nearest_cluster_drops_the_neighbour_a_crop_caught() -> None:
    """A car anchor's cylinder about the middle car of a parked row also holds the ends of the cars before and
    behind it; cut to the nearest cluster it holds exactly the middle car's points."""
    rng = np.random.default_rng(6)
    cars = [
        box_surface_points(np.array([-4.0, 0.8, z]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 1500, rng)
        for z in (10.0, 15.0, 20.0)
    ]
    pts = torch.tensor(np.concatenate(cars), dtype=torch.float32)
    centre = torch.tensor([[-4.0, 0.8, 15.0]])
    anchor = torch.tensor([ANCHORS_CAM[2]]) + torch.tensor([1.0, 0.0, 1.0])
    crops = crop_cylinders(pts, centre, anchor)
    assert (crops.point < 1500).any() and (crops.point >= 3000).any()  # both neighbours caught
    cut = nearest_cluster(crops, pts, centre, point_clusters(pts, 0.3))
    assert cut.point.tolist() == list(range(1500, 3000)) and cut.n_sets == crops.n_sets


def test_a_grid_built_once_crops_exactly_what_each_crop_finds_alone() -> None:
    """PointGrid.build of a frame's points, passed to crop_cylinders, gives the same pairs in the same order as the
    crop that bins the points itself (over its centres' height band only), for many centres and for a few; a
    grid of other points is refused."""
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(5000, 3, generator=g) * torch.tensor([40.0, 6.0, 40.0]) - torch.tensor([20.0, 3.0, 0.0])
    anchors = torch.tensor([[0.45, 1.70, 0.27], [0.54, 1.90, 1.75], [1.88, 1.63, 4.58]])
    grid = PointGrid.build(pts)
    for n in (7, 400):
        centres = torch.rand(n, 3, generator=g) * torch.tensor([40.0, 2.0, 40.0]) - torch.tensor([20.0, 0.0, 0.0])
        alone = crop_cylinders(pts, centres, anchors)
        shared = crop_cylinders(pts, centres, anchors, grid=grid)
        assert alone.set_id.numel() > 0
        assert torch.equal(alone.set_id, shared.set_id) and torch.equal(alone.point, shared.point)
    with pytest.raises(ValueError, match="grid holds"):
        crop_cylinders(pts[:10], centres, anchors, grid=grid)


def test_crops_left_in_grid_order_hold_the_same_members_sorted_by_set() -> None:
    """``by_point=False``: the same (set, point) pairs, grouped by set in increasing order, only each set's members
    in the grid's order (which differs from the points' order somewhere in a crop of many cells)."""
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(4000, 3, generator=g) * torch.tensor([30.0, 2.0, 30.0]) - torch.tensor([15.0, 1.0, 0.0])
    cen = torch.rand(300, 3, generator=g) * torch.tensor([30.0, 0.5, 30.0]) - torch.tensor([15.0, 0.25, 0.0])
    sorted_crops = crop_cylinders(pts, cen, ANCHORS)
    loose = crop_cylinders(pts, cen, ANCHORS, by_point=False)
    assert bool((loose.set_id[1:] >= loose.set_id[:-1]).all())
    assert not torch.equal(loose.point, sorted_crops.point)
    key = lambda c: torch.sort(c.set_id * (len(pts) + 1) + c.point).values  # noqa: E731
    assert torch.equal(key(loose), key(sorted_crops))
    # The grid's order is cell by cell in increasing cell id, each cell's points as PointGrid.order holds them.
    grid = PointGrid.build(pts)
    in_grid = crop_cylinders(pts, cen, ANCHORS, grid=grid, by_point=False)
    rank = torch.empty_like(grid.order)
    rank[grid.order] = torch.arange(len(pts))
    walk = in_grid.set_id * len(pts) + rank[in_grid.point]
    assert bool((walk[1:] > walk[:-1]).all()) and torch.equal(key(in_grid), key(sorted_crops))


def test_point_clusters_number_the_clusters_as_the_dense_grid_labelling_does() -> None:
    """The occupied-voxel graph gives the labels (and numbers) of scipy.ndimage.label on the dense voxel grid, for
    clumps that touch along faces, edges and corners only."""
    from scipy import ndimage

    rng = np.random.default_rng(5)
    centres = rng.uniform([-30, -2, 0], [30, 2, 60], (40, 3))
    pts = np.concatenate([c + rng.normal(0, 0.4, (150, 3)) for c in centres] + [rng.uniform(-30, 30, (500, 3))])
    for voxel in (0.3, 0.7):
        cell = np.floor((pts - pts.min(axis=0)) / voxel).astype(np.int64)
        grid = np.zeros(tuple(cell.max(axis=0) + 1), dtype=bool)
        grid[tuple(cell.T)] = True
        dense, n = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        got = point_clusters(torch.tensor(pts, dtype=torch.float32).double(), voxel).numpy()
        np.testing.assert_array_equal(got, dense[tuple(cell.T)])
        assert 1 < n < len(pts)
