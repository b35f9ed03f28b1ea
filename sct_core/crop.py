"""Cropping vertical cylinders of points around predicted centres, one per anchor (paper: "Cropping", equation 1).

For a centre c = (c_x, c_y, c_z) and an anchor a = (a_x, a_y, a_z) (rectified camera axes: x right, y down,
z forward), the crop keeps the points p with

    |p_y - c_y| < a_y / 2   and   ||(p_x - c_x, p_z - c_z)||_2 < ||(a_x, a_z)||_2 / 2,

a cylinder, so the object's yaw need not be known. Sets are indexed ``s * A + a`` for centre s and anchor a.

Membership is returned as pairs (set, point) sorted by set, found through a uniform grid over the camera x-z plane
so that the cost grows with the number of pairs, not with sets x points: the dense mode (every output pixel, every
anchor) crops 23,104 x 3 cylinders per frame.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse
from scipy.sparse import csgraph

from sct_core.segments import CHUNK_VALUES, set_ranges


@dataclass(frozen=True)
class Crops:
    """Members of S * A cylinders: ``set_id`` (P,) int64 sorted, ``point`` (P,) int64 index into the points.

    ``n_sets`` = S * A; ``counts`` (n_sets,) number of points in each set.
    """

    set_id: torch.Tensor
    point: torch.Tensor
    n_sets: int

    @property
    def counts(self) -> torch.Tensor:
        return torch.bincount(self.set_id, minlength=self.n_sets)

    def members(self, s: int) -> torch.Tensor:
        """Point indices of set ``s`` (for the viewer and tests)."""
        return self.point[self.set_id == s]


@dataclass(frozen=True)
class PointGrid:
    """Points binned on a uniform grid over the camera x-z plane, each cell's points one contiguous run of
    ``order``: what :func:`crop_cylinders` searches. Built once per point set (:meth:`build`) when it is cropped
    many times (a frame's crops, re-crops and static crops), so that each crop costs only its candidates."""

    points: torch.Tensor  # (N, 3) float32, the points binned
    cell_m: float
    origin: torch.Tensor  # (2,) x, z of cell (0, 0)
    n_cx: int
    n_cz: int
    order: torch.Tensor  # (N,) point rows sorted by cell
    starts: torch.Tensor  # (n_cx * n_cz + 1,) first row of ``order`` of each cell
    sorted_points: torch.Tensor  # (N, 3) ``points[order]``: a cell's candidates are read as one contiguous run

    @staticmethod
    def build(points_cam: torch.Tensor, cell_m: float = 0.5) -> PointGrid:
        """The grid of ``points_cam`` (N >= 1, 3), camera frame, with cells of ``cell_m`` metres."""
        pts = points_cam.to(torch.float32)
        origin = pts[:, [0, 2]].min(dim=0).values - 1.0
        cells = torch.floor((pts[:, [0, 2]] - origin) / cell_m).long()
        n_cz = int(cells[:, 1].max()) + 3
        n_cx = int(cells[:, 0].max()) + 3
        key = cells[:, 0] * n_cz + cells[:, 1]
        order = torch.argsort(key)
        starts = torch.searchsorted(key[order], torch.arange(n_cx * n_cz + 1, device=pts.device))
        return PointGrid(pts, cell_m, origin, n_cx, n_cz, order, starts, pts.index_select(0, order))


@functools.lru_cache(maxsize=64)
def _span_table(radii: tuple[float, ...], cell_m: float, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, 3) spans of cells ``(dx, dz_first, dz_last)`` about the centre's cell and (T,) their anchor: anchor a's
    spans cover the cells within ``radii[a]`` of some point of the centre's cell, one span per column offset dx in
    increasing order. A span's cells are consecutive in the grid's cell order (cell id ``cx * n_cz + cz``), so its
    points are one contiguous run of :attr:`PointGrid.order`, in the order the cells one by one would give them. The
    same few anchors are cropped many times a frame (re-crops, static crops), so the table is kept; callers never
    write to it."""
    spans, owners = [], []
    for a, r in enumerate(radii):
        m = int(np.ceil(r / cell_m))
        for i in range(-m, m + 1):
            gap_x = max(abs(i) - 1, 0) * cell_m  # distance between the centre's column of cells and column i
            if gap_x**2 > r**2:
                continue
            # the largest |j| with ((|j| - 1)+ * cell)^2 + gap_x^2 <= r^2: the disc's cells in column i are -w .. w
            w = max(j for j in range(m + 1) if (max(j - 1, 0) * cell_m) ** 2 + gap_x**2 <= r**2)
            spans.append((i, -w, w))
            owners.append(a)
    return (
        torch.tensor(spans, dtype=torch.long, device=device).reshape(-1, 3),
        torch.tensor(owners, dtype=torch.long, device=device),
    )


def crop_cylinders(
    points_cam: torch.Tensor,
    centres_cam: torch.Tensor,
    anchors: torch.Tensor,
    cell_m: float = 0.5,
    max_pairs_per_chunk: int = 4_000_000,
    grid: PointGrid | None = None,
    by_point: bool = True,
    anchor_of: torch.Tensor | None = None,
) -> Crops:
    """All (set, point) memberships of equation 1.

    Args:
        points_cam: (N, 3) points, rectified camera frame of t.
        centres_cam: (S, 3) predicted box centres, same frame.
        anchors: (A, 3) anchor sizes (a_x, a_y, a_z) in metres, camera axes.
        cell_m: grid cell of the candidate search (any positive value gives the same result).
        max_pairs_per_chunk: bound on the candidate pairs materialised at once (memory: a few tens of MB; the
            dense mode's two large crops are 1.1 times faster than with 1 M and 1.4 times than with 250 k, 2-core
            CPU, freed memory kept for reuse as the commands run).
        grid: :meth:`PointGrid.build` of ``points_cam``, when the caller crops the same points again (its
            ``cell_m`` is used); None: built here over the points within the centres' height band.
        by_point: sort each set's members by point, so that they come in the same order whichever grid found
            them; False leaves them in the grid's cell order and saves a sort of every pair, for callers that the
            order of a set's members changes by float rounding at most.
        anchor_of: (S,) one anchor row per centre: each centre is cropped with that anchor alone (its other sets
            stay empty), the candidates of the others never formed.

    Returns:
        :class:`Crops` with set ids ``s * A + a``, sorted by set (and then point with ``by_point``).
    """
    device = points_cam.device
    n_sets = centres_cam.shape[0] * anchors.shape[0]
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if points_cam.shape[0] == 0 or n_sets == 0:
        return Crops(empty, empty.clone(), n_sets)
    cen = centres_cam.to(torch.float32)
    anc = anchors.to(device=device, dtype=torch.float32)
    half_h = anc[:, 1] / 2
    radius = torch.linalg.norm(anc[:, [0, 2]], dim=1) / 2

    keep: torch.Tensor | None = None
    if grid is None:
        # Points above or below every cylinder's height band can never be members (facades, tree crowns): drop them
        # before the search. ``keep`` maps the remaining rows back to the caller's indices.
        pts = points_cam.to(torch.float32)
        band_lo = cen[:, 1].min() - half_h.max()
        band_hi = cen[:, 1].max() + half_h.max()
        keep = torch.nonzero((pts[:, 1] > band_lo) & (pts[:, 1] < band_hi), as_tuple=True)[0]
        if keep.numel() == 0:
            return Crops(empty, empty.clone(), n_sets)
        grid = PointGrid.build(pts[keep], cell_m)
    elif grid.points.shape != points_cam.shape:
        raise ValueError(f"grid holds {tuple(grid.points.shape)} points, the crop is of {tuple(points_cam.shape)}")
    cell_m, sorted_pts = grid.cell_m, grid.sorted_points
    origin, n_cx, n_cz, order, starts = grid.origin, grid.n_cx, grid.n_cz, grid.order, grid.starts

    # One table of cell spans for all anchors, relative to the cell holding the centre: anchor a's spans cover the
    # cells within radius_a of some point of that cell (a disc of cells, not its bounding square: ~20 % fewer
    # candidates), one run of consecutive cells per column. Every (centre, span) pair is then one run of candidates,
    # all anchors in one pass; a run per span rather than per cell makes these rows seven times fewer.
    span, off_anchor = _span_table(tuple(radius.tolist()), float(cell_m), str(device))  # (T, 3), (T,)
    radius2 = radius**2
    one_anchor = anc.shape[0] == 1  # thresholds are then scalars, not gathered per candidate
    n_rows = span.shape[0]
    set_chunks, point_chunks = [], []
    s_per_chunk = max(1, max_pairs_per_chunk // max(1, n_rows * 8 * 7))  # ~7 cells a span
    centre_cell = torch.floor((cen[:, [0, 2]] - origin) / cell_m).long()  # (S, 2)
    for s0 in range(0, cen.shape[0], s_per_chunk):  # memory bound on the candidates, not a loop over pixels
        s_idx = torch.arange(s0, min(s0 + s_per_chunk, cen.shape[0]), device=device)
        base = centre_cell[s0 : s0 + s_idx.numel()]
        cx = base[:, None, 0] + span[None, :, 0]  # (s, T)
        z_first = (base[:, None, 1] + span[None, :, 1]).clamp_(min=0)  # the grid's cells alone: outside, none
        z_last = (base[:, None, 1] + span[None, :, 2]).clamp_(max=n_cz - 1)
        ok = (cx >= 0) & (cx < n_cx) & (z_first <= z_last)
        if anchor_of is not None:
            ok &= off_anchor[None, :] == anchor_of[s0 : s0 + s_idx.numel(), None]
        first = (cx * n_cz + z_first).masked_fill_(~ok, 0).reshape(-1)
        lo = starts.index_select(0, first)
        flat_cnt = starts.index_select(0, (cx * n_cz + z_last + 1).masked_fill_(~ok, 0).reshape(-1)) - lo
        flat_cnt.masked_fill_(~ok.reshape(-1), 0)
        total = int(flat_cnt.sum())
        if total == 0:
            continue
        # Each candidate's row (centre, span), from which it takes its set id s * A + a, its centre and its anchor's
        # bounds, and its row of ``sorted_pts``: a running index shifted by its run's start.
        row = torch.repeat_interleave(torch.arange(flat_cnt.numel(), device=device), flat_cnt, output_size=total)
        shift = lo - (torch.cumsum(flat_cnt, 0) - flat_cnt)
        cand = torch.arange(total, device=device) + shift.index_select(0, row)
        row_centre = cen[s0 : s0 + s_idx.numel()].repeat_interleave(n_rows, dim=0)  # (s * T, 3)
        d = sorted_pts.index_select(0, cand) - row_centre.index_select(0, row)
        if one_anchor:
            inside = (d[:, 1].abs() < half_h[0]) & (d[:, 0].square() + d[:, 2].square() < radius2[0])
        else:
            row_anchor = off_anchor.repeat(s_idx.numel())  # (s * T,)
            inside = (d[:, 1].abs() < half_h.index_select(0, row_anchor).index_select(0, row)) & (
                d[:, 0].square() + d[:, 2].square() < radius2.index_select(0, row_anchor).index_select(0, row)
            )
        hit = torch.nonzero(inside, as_tuple=True)[0]
        set_row = (s_idx[:, None] * anc.shape[0] + off_anchor[None, :]).reshape(-1)  # (s * T,) set id of each row
        set_chunks.append(set_row.index_select(0, row.index_select(0, hit)))
        point_chunks.append(order.index_select(0, cand.index_select(0, hit)))
    if not set_chunks:
        return Crops(empty, empty.clone(), n_sets)
    set_id = torch.cat(set_chunks)
    point = torch.cat(point_chunks)
    if keep is not None:
        point = keep.index_select(0, point)
    if not by_point:  # the candidates come centre by centre, anchor by anchor: already sorted by set
        return Crops(set_id, point, n_sets)
    # By set, then point: a deterministic order. The keys are distinct, so any sort gives this permutation; int32
    # keys, where they fit, sort twice as fast as int64 (the dense mode's 1.9 M pairs: 25 against 49 ms).
    key = set_id * (points_cam.shape[0] + 1) + point
    if n_sets * (points_cam.shape[0] + 1) < 2**31:
        key = key.to(torch.int32)
    perm = torch.argsort(key, stable=True)
    return Crops(set_id.index_select(0, perm), point.index_select(0, perm), n_sets)


def crop_band_y(centres_cam: torch.Tensor, heights: torch.Tensor) -> torch.Tensor:
    """(S, 2) camera-y band (upper, lower bound; y points down) that :func:`crop_cylinders` admits about each of
    ``centres_cam`` (S, 3) for anchor heights ``heights`` (S,): ``|p_y - c_y| < a_y / 2``."""
    return torch.stack([centres_cam[:, 1] - heights / 2, centres_cam[:, 1] + heights / 2], dim=-1)


def crop_cylinders_bruteforce(points_cam: torch.Tensor, centres_cam: torch.Tensor, anchors: torch.Tensor) -> Crops:
    """Reference implementation of equation 1 by an (S, A, N) mask (tests; small inputs only)."""
    d = points_cam[None, :, :].float() - centres_cam[:, None, :].float()  # (S, N, 3)
    half_h = anchors[:, 1].float() / 2
    r = torch.linalg.norm(anchors[:, [0, 2]].float(), dim=1) / 2
    inside = (d[None, :, :, 1].abs() < half_h[:, None, None]) & (
        d[None, :, :, 0] ** 2 + d[None, :, :, 2] ** 2 < (r**2)[:, None, None]
    )  # (A, S, N)
    a_idx, s_idx, p_idx = torch.nonzero(inside, as_tuple=True)
    set_id = s_idx * anchors.shape[0] + a_idx
    perm = torch.argsort(set_id * (points_cam.shape[0] + 1) + p_idx)
    return Crops(set_id[perm], p_idx[perm], centres_cam.shape[0] * anchors.shape[0])


# ------------------------------------------------------------------------------------------------ clusters
def point_clusters(points_cam: torch.Tensor, voxel_m: float) -> torch.Tensor:
    """Connected clusters of a frame's points: (M,) int64 label of each of ``points_cam`` (M, 3), any frame.

    The points are binned into cubic voxels of side ``voxel_m`` and the occupied voxels that touch (26-connected:
    faces, edges or corners) form one cluster (connected components of the occupied voxels, numbered as
    ``scipy.ndimage.label`` numbers those of the dense grid). Two points less than ``voxel_m`` apart
    always share a cluster, and a gap of ``2 * voxel_m`` or more along some axis always separates two clusters: the
    ground is not among the candidate points (track.candidate_points), so two cars parked bumper to bumper with a
    0.6 m gap, or a car under a tree's crown, fall apart at 0.3 m, while a car's own scan lines, about 0.3 m apart
    at 40 m, hold together.
    """
    if voxel_m <= 0:
        raise ValueError(f"voxel_m must be positive, got {voxel_m}")
    n = points_cam.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=points_cam.device)
    p = points_cam.detach().to("cpu", torch.float64)
    # One empty layer of voxels on each side: a neighbour's key is then the voxel's key plus a constant step, and
    # no step wraps from one row of the raster to the next. (torch for the arithmetic: numpy's reductions along
    # the rows of an (M, 3) array are ten times slower.)
    cell_t = torch.floor((p - p.min(dim=0).values) / voxel_m).long() + 1
    shape = tuple(int(s) for s in cell_t.max(dim=0).values + 2)
    if np.prod(shape, dtype=np.float64) > 2**62:
        raise ValueError(f"point_clusters: {n} points span {shape} voxels of {voxel_m} m; use a larger voxel_m")
    # The occupied voxels alone, as a graph (a dense grid of a real scan's 160 x 160 m is tens of millions of
    # voxels): an edge to each of the 13 neighbours after a voxel in raster order, found among the sorted keys.
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    voxels, of_point = np.unique(cell_t.numpy() @ strides, return_inverse=True)  # raster keys, sorted
    steps = [int(np.dot(d, strides)) for d in itertools.product((-1, 0, 1), repeat=3) if d > (0, 0, 0)]
    src, dst = [], []
    last = len(voxels) - 1
    for step in steps:
        at = np.searchsorted(voxels, voxels + step)  # the shifted keys are sorted too
        hit = voxels[np.minimum(at, last)] == voxels + step
        src.append(np.nonzero(hit)[0])
        dst.append(at[hit])
    i, j = np.concatenate(src), np.concatenate(dst)
    graph = sparse.coo_matrix((np.ones(len(i), dtype=np.int8), (i, j)), shape=(len(voxels), len(voxels)))
    _, comp = csgraph.connected_components(graph, directed=False)
    # Numbered 1, 2, ... in the raster order of each cluster's first voxel, as scipy.ndimage.label numbers them.
    _, first = np.unique(comp, return_index=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(1, len(first) + 1)
    return torch.from_numpy(rank[comp][of_point]).to(points_cam.device)


def nearest_cluster(crops: Crops, points_cam: torch.Tensor, centres_cam: torch.Tensor, labels: torch.Tensor) -> Crops:
    """Each set of ``crops`` cut down to the members in one cluster: that of its member nearest (camera x-z plane)
    to the set's centre, so that a crop centred on a car drops the neighbour its cylinder also caught.

    Args:
        crops: memberships of S * A sets, sorted by set (:func:`crop_cylinders`).
        points_cam: (M, 3) the cropped points, rectified camera frame.
        centres_cam: (S, 3) the crops' centres, same frame.
        labels: (M,) cluster of each point (:func:`point_clusters`).
    """
    if crops.set_id.numel() == 0:
        return crops
    A = crops.n_sets // max(1, centres_cam.shape[0])
    # index_select on the x-z columns taken first: a third of the data of gathering whole points (hot in the dense
    # mode, millions of pairs).
    xz_points, xz_centres = points_cam[:, [0, 2]].float(), centres_cam[:, [0, 2]].float()
    # A set's cut depends on its own members alone: runs of sets whose temporaries stay in the cache (the dense
    # mode's 5.8 M context pairs at once: 1.5 times slower on a 2-core CPU).
    lengths = torch.bincount(crops.set_id, minlength=crops.n_sets)
    kept = []
    for s0, s1, p0, p1 in set_ranges(lengths, CHUNK_VALUES // 4, crops.set_id.device):  # ~4 values a pair
        set_id, point = crops.set_id[p0:p1], crops.point[p0:p1]
        local = set_id - s0
        d = xz_points.index_select(0, point) - xz_centres.index_select(0, set_id // A)
        dist = d.pow_(2).sum(dim=1)
        nearest = torch.full((s1 - s0,), float("inf"), device=dist.device).scatter_reduce(0, local, dist, reduce="amin")
        lab = labels.index_select(0, point)
        # The nearest member's label (the largest among ties, so that the choice does not depend on the order).
        own = torch.full((s1 - s0,), -1, dtype=torch.long, device=dist.device).scatter_reduce(
            0, local, torch.where(dist == nearest.index_select(0, local), lab, -1), reduce="amax"
        )
        kept.append(torch.nonzero(lab == own.index_select(0, local), as_tuple=True)[0] + p0)
    keep = torch.cat(kept)
    return Crops(crops.set_id.index_select(0, keep), crops.point.index_select(0, keep), crops.n_sets)
