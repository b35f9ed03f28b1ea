"""Oriented box fitting to cropped point sets, for every set and every tracked frame (paper: "Box Fitting and
Selection", first paragraph).

For each point set Q (rectified camera frame: x right, y down, z forward):

- centre c = mean of the points (``centre="mean"``, the paper) or the middle of the fitted extents (``"extent"``);
- yaw from the first principal axis e: the paper's r = arctan(e_z / e_x). With ``pca="ground"`` (default) the
  principal axis is taken in the ground (x-z) plane, closed form, so that tall objects (pedestrians) still get the
  yaw of their footprint rather than that of a vertical axis; ``pca="3d"`` uses the full 3x3 covariance as written;
- dims = extents of the points after translating c to the origin and rotating by -r about y.

Yaw is reported in KITTI's convention, ``ry = -r`` (the box's length axis is (cos ry, 0, -sin ry)), in
(-pi/2, pi/2]; dims are (length along the principal axis, height, width) = (d_x, d_y, d_z) of the paper. The
fitted boxes stay in that form, the paper's (c, d, r) of equations 3-5, as long as they are scored, completed and
refitted; everything that leaves the fit (targets, traces, predictions) is in one of the two layouts of
:mod:`sct_core.geometry`, by :func:`fit_to_boxes_cam` and :func:`fit_to_boxes_velo`.

Batched over all sets (segment reductions over the sorted (set, point) pairs of :mod:`sct_core.crop`) and all K+1
frames at once, on whatever device the inputs are. Sets with 0 points get the crop centre and zero dims, 1 point
zero dims and yaw 0, collinear or coincident points a defined yaw (atan2(0, 0) = 0): never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from sct_core.segments import CHUNK_VALUES, segment_bounds, segment_sum, set_ranges, sorted_by_set


@dataclass(frozen=True)
class FittedBoxes:
    """Boxes of S sets over K+1 frames: ``centre`` (S, K+1, 3), ``dims`` (S, K+1, 3) = (length, height, width),
    ``ry`` (S, K+1) KITTI yaw, ``n_points`` (S,) int64; all in the rectified camera frame of t."""

    centre: torch.Tensor
    dims: torch.Tensor
    ry: torch.Tensor
    n_points: torch.Tensor


def fit_to_boxes_cam(centre_cam: torch.Tensor, dims: torch.Tensor, ry: torch.Tensor) -> torch.Tensor:
    """Fitted boxes (centre (..., 3), dims (length, height, width) (..., 3), ry (...)) -> (..., 7) ``boxes_cam``
    ``x, y, z, h, w, l, ry`` of :mod:`sct_core.geometry`: y at the bottom face (camera y points down)."""
    x, y, z = centre_cam.unbind(-1)
    length, height, width = dims.unbind(-1)
    return torch.stack([x, y + height / 2, z, height, width, length, ry], dim=-1)


def fit_to_boxes_velo(
    centre_cam: torch.Tensor, dims: torch.Tensor, ry: torch.Tensor, T_velo_cam: torch.Tensor
) -> torch.Tensor:
    """Fitted boxes (centre (U, 3), dims (U, 3), ry (U,), camera frame) -> (U, 7) ``boxes_velo`` x, y, z, l, w, h,
    yaw of :mod:`sct_core.geometry` (geometric centre) by ``T_velo_cam`` (4, 4), yaw wrapped to [-pi/2, pi/2)
    since a fitted box has no front."""
    centre = centre_cam @ T_velo_cam[:3, :3].T + T_velo_cam[:3, 3]
    heading_cam = torch.stack([torch.cos(ry), torch.zeros_like(ry), -torch.sin(ry)], dim=-1)
    heading = heading_cam @ T_velo_cam[:3, :3].T
    yaw = torch.atan2(heading[:, 1], heading[:, 0])
    yaw = torch.remainder(yaw + torch.pi / 2, torch.pi) - torch.pi / 2
    length, height, width = dims.unbind(-1)
    return torch.cat([centre, torch.stack([length, width, height, yaw], dim=-1)], dim=-1)


def fit_boxes(
    positions: torch.Tensor,
    set_id: torch.Tensor,
    point: torch.Tensor,
    n_sets: int,
    fallback_centre: torch.Tensor,
    pca: Literal["ground", "3d"] = "ground",
    centre: Literal["mean", "extent"] = "mean",
) -> FittedBoxes:
    """Fit one oriented box per set and frame.

    Args:
        positions: (K+1, M, 3) tracked positions Q^(t~>k) of the candidate points, camera frame of t.
        set_id, point: (P,) membership pairs (set, point) sorted by set, as :func:`sct_core.crop.crop_cylinders`
            returns them (segment reductions over contiguous runs are ~4x faster than scatters).
        n_sets: number of sets S.
        fallback_centre: (S, 3) centre reported for empty sets (the crop centre).
        pca: principal axis in the ground plane ("ground") or in 3D ("3d", the paper's text).
        centre: box centre as the points' mean ("mean", the paper) or the middle of the extents ("extent").

    Returns:
        :class:`FittedBoxes`.
    """
    if pca not in ("ground", "3d"):
        raise ValueError(f"pca must be 'ground' or '3d', got {pca!r}")
    if centre not in ("mean", "extent"):
        raise ValueError(f"centre must be 'mean' or 'extent', got {centre!r}")
    set_id, point = sorted_by_set(set_id, point)
    lengths = torch.bincount(set_id, minlength=n_sets)  # (S,)
    by_point = positions.permute(1, 0, 2).to(torch.float32).contiguous()  # (M, K+1, 3): a pair's frames in one row
    # Two passes over runs of sets (the pairs' temporaries of a run stay in the cache): each set's mean and second
    # moments, then its extents about the mean at the yaw found in between. The yaw is computed for all sets at
    # once: a vectorised atan2 or cos and its scalar tail differ in the last bit, so each set's yaw must not
    # depend on where a run cut the array.
    ranges = set_ranges(lengths, CHUNK_VALUES // (3 * positions.shape[0]), positions.device)
    means, seconds, kept = [], [], None
    for s0, s1, p0, p1 in ranges:
        m, second, d = _set_moments(by_point, point[p0:p1], lengths[s0:s1], pca)
        means.append(m)
        seconds.append(second)
        kept = d if len(ranges) == 1 else None  # more runs take their offsets again below, in the cache
    mean = _cat(means)  # (S, K+1, 3)
    phi = _principal_yaw(_cat(seconds), pca)  # (S, K+1)
    cos, sin = torch.cos(phi), torch.sin(phi)
    his, los = [], []
    for s0, s1, p0, p1 in ranges:
        n = lengths[s0:s1]
        d = kept if kept is not None else _offsets(by_point.index_select(0, point[p0:p1]), mean[s0:s1], n)
        hi, lo = _set_extents(d, n, cos[s0:s1], sin[s0:s1])
        his.append(hi)
        los.append(lo)
    hi, lo = _cat(his), _cat(los)  # (S, K+1, 3) in the box frame, about the mean
    dims = hi - lo
    ctr = mean
    if centre == "extent":
        mid = (hi + lo) / 2  # in the rotated frame: rotate back and add to the mean
        ctr = mean + torch.stack(
            [cos * mid[..., 0] - sin * mid[..., 2], mid[..., 1], sin * mid[..., 0] + cos * mid[..., 2]], dim=-1
        )
    n = lengths.to(torch.float32)
    empty = n == 0
    ctr = torch.where(empty[:, None, None], fallback_centre.to(ctr.dtype)[:, None, :].expand_as(ctr), ctr)
    return FittedBoxes(centre=ctr.float(), dims=dims.float(), ry=(-phi).float(), n_points=n.long())


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _offsets(q: torch.Tensor, mean: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """The pairs' positions ``q`` (P, K+1, 3), sorted by set, less their set's ``mean`` (S, K+1, 3), in place."""
    return q.sub_(torch.repeat_interleave(mean, lengths, dim=0, output_size=q.shape[0]))


def _set_moments(
    by_point: torch.Tensor, point: torch.Tensor, lengths: torch.Tensor, pca: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean (S, K+1, 3) of each set's positions ``by_point`` (M, K+1, 3) at its pairs' ``point`` (P,) (sorted by
    set, ``lengths`` (S,) each), the second moments about it: (S, K+1, 3) sxx, szz, sxz in the ground plane, or
    (S, K+1, 3, 3) with ``pca="3d"``, and the pairs' offsets from it (P, K+1, 3). float32 is enough: the moments
    are taken about the mean (two passes), never as raw squares."""
    k1 = by_point.shape[1]
    q = by_point.index_select(0, point)  # (P, K+1, 3), one gather
    n_safe = lengths.to(torch.float32).clamp(min=1.0)[:, None, None]
    mean = segment_sum(q, lengths) / n_safe
    d = _offsets(q, mean, lengths)  # in place, and into preallocated outputs: fewer passes over (P, K+1, 3)
    if pca == "3d":
        outer = d[..., :, None] * d[..., None, :]  # (P, K+1, 3, 3)
        return mean, segment_sum(outer.reshape(outer.shape[0], k1, 9), lengths).reshape(-1, k1, 3, 3), d
    # The three second moments in one reduction (each column is summed on its own, in the same order).
    dx, dz = d[..., 0], d[..., 2]
    moments = torch.empty_like(d)
    torch.mul(dx, dx, out=moments[..., 0])
    torch.mul(dz, dz, out=moments[..., 1])
    torch.mul(dx, dz, out=moments[..., 2])
    return mean, segment_sum(moments, lengths), d


def _principal_yaw(second: torch.Tensor, pca: str) -> torch.Tensor:
    """(S, K+1) angle phi of each set's first principal axis in the x-z plane, in (-pi/2, pi/2], from its second
    moments (:func:`_set_moments`); atan2(0, 0) = 0 for degenerate sets."""
    if pca == "ground":
        sxx, szz, sxz = second.unbind(-1)
        phi = 0.5 * torch.atan2(2.0 * sxz, sxx - szz)
    else:
        cov = second + torch.eye(3, dtype=second.dtype, device=second.device) * 1e-12
        _, vecs = torch.linalg.eigh(cov)
        e = vecs[..., :, 2]  # eigenvector of the largest eigenvalue
        ex = torch.where(e[..., 0] < 0, -e[..., 0], e[..., 0])
        ez = torch.where(e[..., 0] < 0, -e[..., 2], e[..., 2])
        phi = torch.atan2(ez, ex)
        phi = torch.where(phi > torch.pi / 2, phi - torch.pi, phi)
        phi = torch.where(phi <= -torch.pi / 2, phi + torch.pi, phi)
    # Keep yaw in (-pi/2, pi/2]: a box is the same under a half turn.
    return torch.where(phi <= -torch.pi / 2, phi + torch.pi, phi)


def _set_extents(
    d: torch.Tensor, lengths: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Largest and smallest (S, [K+1,] 3) offsets ``d`` (P, [K+1,] 3) of each set's points from its mean in its box
    frame, rotated by -phi about y (``cos``, ``sin`` (S, [K+1]) of phi) so that the principal axis maps onto +x."""
    c = torch.repeat_interleave(cos, lengths, dim=0, output_size=d.shape[0])  # (P, K+1)
    s = torch.repeat_interleave(sin, lengths, dim=0, output_size=d.shape[0])
    local = torch.empty_like(d)  # (c dx + s dz, dy, c dz - s dx)
    torch.mul(c, d[..., 0], out=local[..., 0]).add_(s * d[..., 2])
    local[..., 1] = d[..., 1]
    torch.mul(c, d[..., 2], out=local[..., 2]).sub_(s * d[..., 0])
    lo, hi = segment_bounds(local, lengths)
    return hi, lo


def set_means(
    positions: torch.Tensor, set_id: torch.Tensor, point: torch.Tensor, n_sets: int, frames: list[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean position of each set in some of the tracked frames, as :func:`fit_boxes` computes its centres
    (``centre="mean"``), without the rest of the fit: (S, len(frames), 3) and (S,) int64 points per set; empty
    sets get 0.

    Args:
        positions: (K+1, M, 3) tracked positions, camera frame of t.
        set_id, point: (P,) membership pairs sorted by set.
        n_sets: S.
        frames: which of the K+1 frames, e.g. [0, K] for the motion of each set.
    """
    set_id, point = sorted_by_set(set_id, point)
    q = positions[frames].permute(1, 0, 2).to(torch.float32).contiguous().index_select(0, point)  # (P, F, 3)
    lengths = torch.bincount(set_id, minlength=n_sets)
    mean = segment_sum(q, lengths) / lengths.to(torch.float32).clamp(min=1.0)[:, None, None]
    return mean, lengths


def motion_yaw(centre_first: torch.Tensor, centre_last: torch.Tensor) -> torch.Tensor:
    """Angle phi (S,) of the displacement ``centre_last - centre_first`` (S, 3) in the camera x-z plane, folded to
    (-pi/2, pi/2], in the convention of :func:`fit_boxes` (length axis (cos phi, 0, sin phi); KITTI ry = -phi).

    A moving object travels along its length axis (cars, cyclists; pedestrians mostly), and the displacement over
    K frames is measured on the whole set, so it is far steadier than the principal axis of a partial view: the
    rear of a car gives a principal axis along its width.
    """
    d = centre_last - centre_first
    phi = torch.atan2(d[:, 2], d[:, 0])
    phi = torch.where(phi > torch.pi / 2, phi - torch.pi, phi)
    return torch.where(phi <= -torch.pi / 2, phi + torch.pi, phi)


def lshape_yaw(
    points: torch.Tensor, set_id: torch.Tensor, point: torch.Tensor, n_sets: int, steps: int = 90
) -> torch.Tensor:
    """Edge direction of each set's footprint by L-shape fitting: (S,) angle phi in [0, pi/2), camera x-z plane.

    A LiDAR sees a parked car as one or two of its faces; the principal axis of such an L runs between the two
    faces, not along either. The closeness criterion of L-shape fitting (Zhang et al., "Efficient L-shape fitting
    for vehicle detection using laser scanners", IV 2017) scores each candidate rectangle orientation by how near
    the points lie to its nearest edge, sum of 1 / max(d, 0.01 m), over ``steps`` angles in [0, pi/2) (a rectangle
    repeats every quarter turn); the best angle is an edge direction, either the length or the width.

    Args:
        points: (M, 3) positions, camera frame (x right, y down, z forward).
        set_id, point: (P,) membership pairs sorted by set (see :func:`fit_boxes`).
        n_sets: S.
        steps: candidate angles.

    Returns:
        (S,) phi, edge axis (cos phi, 0, sin phi); 0 for empty sets.
    """
    dev = points.device
    set_id, point = sorted_by_set(set_id, point)
    theta = torch.arange(steps, device=dev, dtype=torch.float32) * (torch.pi / 2 / steps)  # (T,)
    lengths = torch.bincount(set_id, minlength=n_sets)
    if not bool((lengths > 0).any()):
        return torch.zeros(n_sets, device=dev)
    xz = points.to(torch.float32).index_select(0, point)[:, [0, 2]]  # (P, 2)
    x, z = xz[:, :1], xz[:, 1:]
    # Blocks of angles: each angle's score is computed on its own (the same arithmetic in any block), and the
    # (P, block) temporaries of the dense mode's hundreds of thousands of pairs stay a few tens of MB (all 90
    # angles of 300k pairs: 108 MB apiece, mapped afresh for every operation; 1.6x slower, 2-core CPU).
    block = max(1, _LSHAPE_ELEMENTS // max(1, point.numel()))
    # cos and sin of every angle at once (a vectorised cos and its scalar tail differ in the last bit).
    cos_all, sin_all = torch.cos(theta), torch.sin(theta)
    scores = []
    for a in range(0, steps, block):
        cos, sin = cos_all[a : a + block], sin_all[a : a + block]
        c1 = x * cos + z * sin  # (P, t) along the edge
        c2 = -x * sin + z * cos  # (P, t) across it
        # Distance of each point to its nearest rectangle edge, min over the four edges; computed in place (the
        # same arithmetic as out of place, without a (P, t) allocation per step).
        d: torch.Tensor | None = None
        for c in (c1, c2):
            lo, hi = (b.index_select(0, set_id) for b in segment_bounds(c, lengths))  # (P, t) the set's extent
            near = torch.minimum(hi.sub_(c), torch.sub(c, lo, out=lo), out=hi)
            d = near if d is None else torch.minimum(d, near, out=d)
        assert d is not None
        scores.append(segment_sum(d.clamp_(min=0.01).reciprocal_(), lengths))  # (S, t)
    score = torch.cat(scores, dim=1)  # (S, T)
    return theta[score.argmax(dim=1)] * (lengths > 0)


_LSHAPE_ELEMENTS = 1 << 23
"""Pairs x angles that :func:`lshape_yaw` holds at once (32 MB per temporary)."""


GROUND_GAP_M = 0.2
"""Height above the road plane under which candidate points are removed (``sct_core.track.candidate_points``'s
``ground_m``): the lowest point of an object standing on the road lies about this far above its bottom."""

WINDOW_EDGE_M = 0.1
"""A set whose lowest point lies within this of its crop's lower bound was cut there (:func:`fit_amodal`)."""


@dataclass(frozen=True)
class AmodalBoxes:
    """Boxes of S sets in one frame: ``centre`` (S, 3), ``dims`` (S, 3) = (length, height, width), ``ry`` (S,),
    ``visible_dims`` (S, 3) extents of the points themselves, ``completed_by`` (S,) int64 anchor row used to
    complete the box (-1: none); rectified camera frame of t."""

    centre: torch.Tensor
    dims: torch.Tensor
    ry: torch.Tensor
    visible_dims: torch.Tensor
    completed_by: torch.Tensor


def fit_amodal(
    points: torch.Tensor,
    set_id: torch.Tensor,
    point: torch.Tensor,
    n_sets: int,
    phi: torch.Tensor,
    anchor_dims: torch.Tensor | None,
    sensor: torch.Tensor | None = None,
    fit_margin: float = 1.25,
    min_seen: float = 0.6,
    window_y: torch.Tensor | None = None,
) -> AmodalBoxes:
    """Box of each set at a given yaw, completed to an anchor's size where a side was not seen.

    A LiDAR sees at most the two faces of an object turned towards it: a car from behind gives a segment as wide
    as the car and a few centimetres long. When ``anchor_dims`` is given, a horizontal extent under ``min_seen``
    times the completing anchor's is taken as unseen and set to the anchor's, growing away from the sensor (the
    visible face stays where it was measured); an extent seen at least that long is kept, so a car seen from the
    side keeps its measured length. Vertically, the lowest :data:`GROUND_GAP_M` are removed with the ground, so the
    bottom is never seen as such. With ``anchor_dims`` and ``window_y`` (the height band each set's crop
    admitted), a set whose lowest point is not at the band's lower bound stands on the road: its bottom is put
    :data:`GROUND_GAP_M` below that point and the box grows upwards to at least the anchor's height. A set cut by
    the band's lower bound, or any set without ``window_y``, keeps its highest point (the roof) and grows
    downwards to at least the anchor's height. (Growing down from the highest point alone has no fixed point when
    the crop's band sits too low on an object: the band's upper bound then is the highest point, and the box is
    the band itself whatever the height of the object.) The completing anchor is the smallest of the set's rows
    (in increasing size) whose length and width are at least the visible ones divided by ``fit_margin``; a set
    larger than each of them is left as measured. The pseudo-GT passes one row per set, the anchor whose crop was
    chosen.

    Args:
        points: (M, 3) point positions, camera frame of t (x right, y down, z forward).
        set_id, point: (P,) membership pairs sorted by set (see :func:`fit_boxes`).
        n_sets: S.
        phi: (S,) yaw of each box (length axis (cos phi, 0, sin phi)).
        anchor_dims: (A, 3) anchor (length, height, width), smallest first, shared by every set, or (S, A, 3)
            per set; None: no completion.
        sensor: (3,) sensor position in the same frame (default: the origin, the camera of t).
        fit_margin: tolerance of the visible extents over an anchor's.
        min_seen: fraction of an anchor's length or width under which that extent counts as unseen.
        window_y: (S, 2) camera-y bounds (upper, lower; y points down) of each set's crop, or None.

    Returns:
        :class:`AmodalBoxes`; empty sets get zero dims at the origin.
    """
    dev = points.device
    set_id, point = sorted_by_set(set_id, point)
    q = points.to(torch.float32).index_select(0, point)  # (P, 3)
    lengths = torch.bincount(set_id, minlength=n_sets)
    n_safe = lengths.clamp(min=1).to(torch.float32)[:, None]
    mean = segment_sum(q, lengths) / n_safe  # (S, 3)
    c, s = torch.cos(phi), torch.sin(phi)
    hi, lo = _set_extents(_offsets(q, mean, lengths), lengths, c, s)  # (S, 3) in the box frame, about the mean
    visible = hi - lo

    def to_camera(local: torch.Tensor) -> torch.Tensor:  # (S, 3) box-frame offsets about the mean -> camera
        return mean + torch.stack(
            [c * local[:, 0] - s * local[:, 2], local[:, 1], s * local[:, 0] + c * local[:, 2]], dim=-1
        )

    completed_by = torch.full((n_sets,), -1, dtype=torch.long, device=dev)
    if anchor_dims is not None and anchor_dims.numel():
        a = anchor_dims.to(dev, torch.float32)
        a = (a[None] if a.dim() == 2 else a).expand(n_sets, -1, -1)  # (S, A, 3)
        fits = (visible[:, None, 0] <= a[..., 0] * fit_margin) & (visible[:, None, 2] <= a[..., 2] * fit_margin)
        first = torch.argmax(fits.to(torch.int8), dim=1)  # smallest fitting anchor (argmax takes the first True)
        has = fits.any(dim=1) & (lengths > 0)
        completed_by = torch.where(has, first, completed_by)
        picked = a[torch.arange(n_sets, device=dev), first]  # (S, 3)
        want = torch.where(has[:, None], picked, torch.zeros_like(visible))
        o = (sensor.to(dev, torch.float32) if sensor is not None else torch.zeros(3, device=dev)) - mean
        o_local = torch.stack([c * o[:, 0] + s * o[:, 2], o[:, 1], -s * o[:, 0] + c * o[:, 2]], dim=-1)
        unseen = visible < min_seen * want
        unseen[:, 1] = True  # the height always reaches the anchor's: its bottom is never seen
        grow = torch.where(unseen, (want - visible).clamp(min=0), torch.zeros_like(visible))
        # Horizontal axes: grow away from the sensor, i.e. keep the face nearer to it.
        near_low = o_local < (hi + lo) / 2
        new_hi = torch.where(near_low, hi + grow, hi)
        new_lo = torch.where(near_low, lo, lo - grow)
        # Height (camera y points down): the top stays, the box grows downwards ...
        new_hi[:, 1] = hi[:, 1] + grow[:, 1]
        new_lo[:, 1] = lo[:, 1]
        if window_y is not None:
            # ... unless the bottom is in the crop: then the box stands on the road and grows upwards.
            lowest = mean[:, 1] + hi[:, 1]
            on_road = (lowest < window_y.to(dev, torch.float32)[:, 1] - WINDOW_EDGE_M) & (lengths > 0)
            bottom = hi[:, 1] + GROUND_GAP_M
            top = torch.minimum(lo[:, 1], bottom - want[:, 1])
            new_hi[:, 1] = torch.where(on_road, bottom, new_hi[:, 1])
            new_lo[:, 1] = torch.where(on_road, top, new_lo[:, 1])
        hi, lo = new_hi, new_lo
    return AmodalBoxes(
        centre=to_camera((hi + lo) / 2).float(),
        dims=(hi - lo).float(),
        ry=(-phi).float(),
        visible_dims=visible.float(),
        completed_by=completed_by,
    )


def consistent_members(
    positions: torch.Tensor, set_id: torch.Tensor, point: torch.Tensor, n_sets: int, max_residual_m: float
) -> torch.Tensor:
    """Which (set, point) pairs moved with their set: (P,) bool.

    A point's displacement from frame t to t+K is compared with the mean displacement of its set; pairs more than
    ``max_residual_m`` away are dropped, then the mean is taken again over the survivors and the test repeated
    (two rounds, so that a large minority does not drag the first mean). A track that slid onto the background
    at a depth edge (the nearest depth pixel of a thin object is often behind it) jumps by metres while its set
    moves by centimetres; left in, it stretches the set's boxes frame to frame and the inconsistency of
    equation 4 rejects a real object.

    Args:
        positions: (K+1, M, 3) tracked positions, camera frame of t.
        set_id, point: (P,) membership pairs sorted by set.
        n_sets: S.
        max_residual_m: largest distance between a point's and its set's displacement over the K frames.
    """
    disp = (positions[-1] - positions[0]).to(torch.float32).index_select(0, point)  # (P, 3)
    lengths = torch.bincount(set_id, minlength=n_sets)

    def near_mean(total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:  # (S, 3) sums, (S,) counts -> (P,)
        mean = (total / count.clamp(min=1.0)[:, None]).index_select(0, set_id)
        return torch.linalg.norm(disp - mean, dim=1) <= max_residual_m

    # Round one over every member: the sums of the weighted form with weights of one, without the weights.
    w = near_mean(segment_sum(disp, lengths), lengths.to(torch.float32)).to(torch.float32)
    return near_mean(segment_sum(disp * w[:, None], lengths), segment_sum(w, lengths))
