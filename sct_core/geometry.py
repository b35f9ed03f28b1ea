"""Rigid transforms, 3D boxes, BEV / 3D / 2D IoU: the geometry every stage of SCT shares.

Paper sections (``../shared/paper/sct_paper.tex``) that use it:

- "Overview" (``Sec:overview``): predicted boxes live in the LiDAR (``velo``) frame; the BEV grid is
  axis-aligned.
- "Cropping" (``subsec:cropping``): points go from LiDAR to camera space with ``S_L^C`` (``T_cam_velo``,
  ``transform_points``).
- "Tracking" (``subsec:tracking``): the ego motion ``T_{t+k}^t`` is an SE(3) matrix (``se3``,
  ``se3_inverse``).
- "Box Fitting and Selection" (``subsec:boxselection``): a box fitted in camera space is converted back to
  LiDAR space with ``S_C^L`` (``boxes_cam_to_velo``); ``points_in_boxes_velo``.
- "Loss Formulation" (``subsec:loss``) and "Object Discovery" (experiments): BEV IoU (``bev_iou_velo``,
  ``bev_iou_cam``), 3D IoU, and the "2D" evaluation that projects the 8 vertices of a box into the image and
  takes their axis-aligned bounding box (``boxes_cam_to_image``, ``iou2d``).

Frames and layouts follow ``docs/conventions.md`` (binding). A transform ``T_a_b`` (4, 4) maps points of frame
``b`` into frame ``a``: ``points_a = T_a_b @ points_b``.

Box layouts, (N, 7) float, never mixed::

    boxes_cam   x, y, z, h, w, l, ry    bottom-face centre, rectified cam frame (x right, y down, z forward);
                                        ry about cam +y, length axis (cos ry, 0, -sin ry), "up" is cam -y
    boxes_velo  x, y, z, l, w, h, yaw   geometric centre, velodyne frame (x forward, y left, z up);
                                        yaw about velo +z, length axis (cos yaw, sin yaw, 0)

Corner order (both layouts), in the box's own right-handed frame: +x front (length), +y left (width), +z up::

        4 -------- 5           0: front-left-bottom    4: front-left-top
       /|         /|           1: front-right-bottom   5: front-right-top
      7 -------- 6 |  (top)    2: rear-right-bottom    6: rear-right-top
      | |        | |           3: rear-left-bottom     7: rear-left-top
      | 0 -------|-1
      |/         |/     front = +length direction
      3 -------- 2

In ``cam`` the box frame is (front, left, up) = ((cos ry, 0, -sin ry), (sin ry, 0, cos ry), (0, -1, 0)), so
corners 0-3 have ``y = y_bottom`` and 4-7 ``y = y_bottom - h``.

BEV rectangles are (N, 5) ``(cx, cy, dx, dy, angle)``: corners ``c + Rot(angle) @ (+-dx/2, +-dy/2)`` in the
order front-left, front-right, rear-right, rear-left (= box corners 0-3 dropped into the plane).
``boxes_velo`` use the velo x-y plane (``angle = yaw``); ``boxes_cam`` use the cam x-z plane with
``(cx, cy) = (x, z)``, ``(dx, dy) = (l, w)`` and ``angle = -ry`` (the length axis is (cos ry, -sin ry) in
(x, z)). 2D image boxes are (N, 4) ``(left, top, right, bottom)`` in continuous pixels with integer values at
pixel centres.

Everything is vectorised over boxes (N) and pairs (N x M); pairwise IoUs are computed in chunks of pairs so
that 1000 x 1000 stays within a few hundred MB.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "se3",
    "se3_inverse",
    "transform_points",
    "rot_x",
    "rot_y",
    "rot_z",
    "wrap_angle",
    "box_corners_velo",
    "box_corners_cam",
    "boxes_cam_to_velo",
    "boxes_velo_to_cam",
    "boxes_velo_to_bev",
    "boxes_cam_to_bev",
    "rect_corners",
    "points_in_boxes_velo",
    "bev_intersection_area",
    "bev_iou",
    "bev_iou_velo",
    "bev_iou_cam",
    "iou3d_velo",
    "iou3d_cam",
    "project_corners",
    "boxes_cam_to_image",
    "iou2d",
]

# Tolerance (metres) of the point-in-rectangle and segment tests in the BEV intersection: points on a shared
# edge must count as inside for both rectangles, or touching/identical boxes lose vertices to rounding. It
# bounds the area error by about eps x perimeter.
_BEV_EPS_M = 1e-9
# Pairs of rectangles handled per chunk in bev_intersection_area: each pair holds 24 candidate points
# (x, y, angle, masks), so 2**16 pairs is ~50 MB of temporaries.
_PAIRS_PER_CHUNK = 1 << 16
# Entries of the (rows, M) candidate-pair mask built per chunk of rows.
_MASK_ENTRIES_PER_CHUNK = 1 << 22
# Corners closer than this to the image plane (metres of depth) are ignored when projecting boxes.
_MIN_DEPTH_M = 0.1

# Unit-box corner signs in the box frame (front, left, up), in the documented corner order.
_CORNER_SIGNS = np.array(
    [
        [1, 1, -1],
        [1, -1, -1],
        [-1, -1, -1],
        [-1, 1, -1],
        [1, 1, 1],
        [1, -1, 1],
        [-1, -1, 1],
        [-1, 1, 1],
    ],
    dtype=np.float64,
)
# Up axis of a boxes_cam box, in cam coordinates: KITTI labels are upright in the rectified camera.
_UP_CAM = np.array([0.0, -1.0, 0.0])


# ----------------------------------------------------------------------------------------------------
# SE(3) and rotations
# ----------------------------------------------------------------------------------------------------


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform from a rotation and a translation.

    Args:
        R: (..., 3, 3) rotation (not checked for orthonormality).
        t: (..., 3) translation, in the target frame.

    Returns:
        (..., 4, 4) ``[[R, t], [0, 1]]``; leading dimensions broadcast.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ValueError(f"se3 expects R (..., 3, 3) and t (..., 3), got {R.shape} and {t.shape}")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of rigid transforms: ``[[R^T, -R^T t], [0, 1]]``.

    Exact only when ``R`` is orthonormal; KITTI's printed calibration matrices are orthonormal to ~5e-8, so
    use ``np.linalg.inv`` where a round trip must hold to better than that.

    Args:
        T: (..., 4, 4) transforms ``T_a_b``.

    Returns:
        (..., 4, 4) transforms ``T_b_a``.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"se3_inverse expects (..., 4, 4), got {T.shape}")
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    t_inv = -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3])
    return se3(R_inv, t_inv)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to points of frame ``b``.

    Args:
        T: (4, 4) or (B, 4, 4) transform(s) ``T_a_b``.
        points: (N, 3) or (B, N, 3) points in frame ``b``; a (B, 4, 4) batch needs (B, N, 3) points.

    Returns:
        Points in frame ``a``, the same shape as ``points``.
    """
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if T.shape[-2:] != (4, 4) or points.shape[-1:] != (3,) or points.ndim < 2:
        raise ValueError(
            f"transform_points expects T (..., 4, 4) and points (..., N, 3), got {T.shape}, {points.shape}"
        )
    # p @ R^T + t rather than padding to homogeneous coordinates: no (N, 4) copy.
    out = points @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]
    if out.shape != points.shape:
        raise ValueError(f"transform batch {T.shape} does not match points {points.shape}")
    return out


def _rot(angle_rad: np.ndarray | float, axis: int) -> np.ndarray:
    a = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]  # the plane rotated by a positive angle about `axis`
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(angle_rad: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation about +x: (..., 3, 3) for an angle of shape (...) (a scalar gives (3, 3))."""
    return _rot(angle_rad, 0)


def rot_y(angle_rad: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation about +y: ``rot_y(ry) @ (1, 0, 0) = (cos ry, 0, -sin ry)``, the KITTI heading."""
    return _rot(angle_rad, 1)


def rot_z(angle_rad: np.ndarray | float) -> np.ndarray:
    """Right-handed rotation about +z: ``rot_z(yaw) @ (1, 0, 0) = (cos yaw, sin yaw, 0)``."""
    return _rot(angle_rad, 2)


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles (any shape) to ``[-pi, pi)``."""
    a = np.asarray(angle_rad, dtype=np.float64)
    w = a - 2.0 * np.pi * np.floor((a + np.pi) / (2.0 * np.pi))
    # Rounding can land exactly on +pi (e.g. -pi - 1e-17); fold it to the closed end of the interval.
    return np.where(w >= np.pi, w - 2.0 * np.pi, w)


# ----------------------------------------------------------------------------------------------------
# Boxes: corners and conversions
# ----------------------------------------------------------------------------------------------------


def _check_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name} must be (N, 7), got {boxes.shape}")
    return boxes


def _check_T(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be (4, 4), got {T.shape}")
    return T


def box_corners_velo(boxes_velo: np.ndarray) -> np.ndarray:
    """Corners of velo boxes.

    Args:
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw``, geometric centre, velo frame.

    Returns:
        (N, 8, 3) corners in the velo frame, in the module's corner order.
    """
    boxes_velo = _check_boxes(boxes_velo, "boxes_velo")
    half = 0.5 * boxes_velo[:, None, 3:6] * _CORNER_SIGNS  # (N, 8, 3) in (front, left, up)
    R = rot_z(boxes_velo[:, 6])  # columns: front, left, up
    return half @ np.swapaxes(R, -1, -2) + boxes_velo[:, None, 0:3]


def box_corners_cam(boxes_cam: np.ndarray) -> np.ndarray:
    """Corners of KITTI camera boxes.

    Args:
        boxes_cam: (N, 7) ``x, y, z, h, w, l, ry``, bottom-face centre, rectified cam frame.

    Returns:
        (N, 8, 3) corners in the cam frame, in the module's corner order (0-3 at ``y``, 4-7 at ``y - h``).
    """
    boxes_cam = _check_boxes(boxes_cam, "boxes_cam")
    h, w, l = boxes_cam[:, 3], boxes_cam[:, 4], boxes_cam[:, 5]
    s = _CORNER_SIGNS
    # Local cam-aligned offsets before rotating about y: front -> +x, left -> +z, up -> -y, bottom at y = 0.
    local = np.stack(
        [
            0.5 * l[:, None] * s[:, 0],
            -h[:, None] * (s[:, 2] > 0),
            0.5 * w[:, None] * s[:, 1],
        ],
        axis=-1,
    )  # (N, 8, 3)
    R = rot_y(boxes_cam[:, 6])  # maps (1,0,0) to the length axis and (0,0,1) to the left axis
    return local @ np.swapaxes(R, -1, -2) + boxes_cam[:, None, 0:3]


def boxes_cam_to_velo(boxes_cam: np.ndarray, T_velo_cam: np.ndarray) -> np.ndarray:
    """KITTI camera boxes to velo boxes through the full calibration.

    The geometric centre (bottom centre moved ``h / 2`` along the cam box's up axis, cam -y) is transformed
    by ``T_velo_cam``. The heading: the cam box's vertical plane, spanned by its length axis and cam up, is
    mapped into velo and intersected with the velo ground (x-y) plane. ``boxes_velo_to_cam`` projects along
    the same cam up axis, so the two are exact inverses (to rounding) whenever the two transforms are, even
    though a box cannot be upright in both frames (KITTI's calibration tilts them by ~1 degree). Sizes are
    kept.

    Args:
        boxes_cam: (N, 7) ``x, y, z, h, w, l, ry`` in the rectified cam frame.
        T_velo_cam: (4, 4) maps cam points to velo (``inv(R_rect @ Tr_velo_cam)``).

    Returns:
        (N, 7) ``x, y, z, l, w, h, yaw`` in the velo frame, yaw in ``[-pi, pi)``.
    """
    boxes_cam = _check_boxes(boxes_cam, "boxes_cam")
    T_velo_cam = _check_T(T_velo_cam, "T_velo_cam")
    h, w, l, ry = boxes_cam[:, 3], boxes_cam[:, 4], boxes_cam[:, 5], boxes_cam[:, 6]
    centre_cam = boxes_cam[:, 0:3] + 0.5 * h[:, None] * _UP_CAM
    centre_velo = transform_points(T_velo_cam, centre_cam)

    A = T_velo_cam[:3, :3]
    front_cam = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=-1)
    front_velo = front_cam @ A.T
    up_velo = A @ _UP_CAM
    # Normal of the mapped vertical plane (image of span(front, up)); its line of intersection with z = 0 is
    # z x normal. A cross product of mapped vectors is valid for any invertible A, not only rotations.
    normal = np.cross(front_velo, up_velo)
    heading = np.stack([-normal[:, 1], normal[:, 0]], axis=-1)
    # The intersection line has two directions: keep the one on the side of the mapped front.
    flip = np.sum(heading * front_velo[:, :2], axis=-1) < 0
    heading[flip] *= -1.0
    yaw = wrap_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    return np.concatenate([centre_velo, l[:, None], w[:, None], h[:, None], yaw[:, None]], axis=1)


def boxes_velo_to_cam(boxes_velo: np.ndarray, T_cam_velo: np.ndarray) -> np.ndarray:
    """Velo boxes to KITTI camera boxes through the full calibration (exact inverse of ``boxes_cam_to_velo``).

    The geometric centre is transformed by ``T_cam_velo`` and moved ``h / 2`` down (cam +y) to the bottom
    face; the heading vector is transformed by the linear part and projected onto the cam x-z ground plane
    along cam y.

    Args:
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw`` in the velo frame.
        T_cam_velo: (4, 4) maps velo points to the rectified cam frame (``R_rect @ Tr_velo_cam``).

    Returns:
        (N, 7) ``x, y, z, h, w, l, ry`` in the cam frame, ry in ``[-pi, pi)``.
    """
    boxes_velo = _check_boxes(boxes_velo, "boxes_velo")
    T_cam_velo = _check_T(T_cam_velo, "T_cam_velo")
    l, w, h, yaw = boxes_velo[:, 3], boxes_velo[:, 4], boxes_velo[:, 5], boxes_velo[:, 6]
    centre_cam = transform_points(T_cam_velo, boxes_velo[:, 0:3])
    bottom_cam = centre_cam - 0.5 * h[:, None] * _UP_CAM
    front_velo = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    front_cam = front_velo @ T_cam_velo[:3, :3].T
    # Dropping the y component is the projection along cam up; length axis (cos ry, 0, -sin ry).
    ry = wrap_angle(np.arctan2(-front_cam[:, 2], front_cam[:, 0]))
    return np.concatenate([bottom_cam, h[:, None], w[:, None], l[:, None], ry[:, None]], axis=1)


def boxes_velo_to_bev(boxes_velo: np.ndarray) -> np.ndarray:
    """(N, 7) velo boxes to (N, 5) BEV rectangles ``(x, y, l, w, yaw)`` in the velo x-y plane."""
    boxes_velo = _check_boxes(boxes_velo, "boxes_velo")
    return boxes_velo[:, [0, 1, 3, 4, 6]].copy()


def boxes_cam_to_bev(boxes_cam: np.ndarray) -> np.ndarray:
    """(N, 7) cam boxes to (N, 5) BEV rectangles ``(x, z, l, w, -ry)`` in the cam x-z plane.

    ``rect_corners`` of the result equal the (x, z) of ``box_corners_cam`` corners 0-3: the length axis is
    (cos ry, -sin ry) in (x, z), i.e. at angle ``-ry``.
    """
    boxes_cam = _check_boxes(boxes_cam, "boxes_cam")
    rects = boxes_cam[:, [0, 2, 5, 4, 6]].copy()
    rects[:, 4] = wrap_angle(-rects[:, 4])
    return rects


def _check_rects(rects: np.ndarray, name: str) -> np.ndarray:
    rects = np.asarray(rects, dtype=np.float64)
    if rects.ndim != 2 or rects.shape[1] != 5:
        raise ValueError(f"{name} must be (N, 5), got {rects.shape}")
    return rects


def rect_corners(rects: np.ndarray) -> np.ndarray:
    """Corners of BEV rectangles.

    Args:
        rects: (N, 5) ``(cx, cy, dx, dy, angle)``.

    Returns:
        (N, 4, 2) front-left, front-right, rear-right, rear-left (``+dx`` front, ``+dy`` left).
    """
    rects = _check_rects(rects, "rects")
    half = 0.5 * rects[:, None, 2:4] * _CORNER_SIGNS[None, :4, :2]  # (N, 4, 2)
    c, s = np.cos(rects[:, 4])[:, None], np.sin(rects[:, 4])[:, None]
    x = c * half[..., 0] - s * half[..., 1] + rects[:, 0:1]
    y = s * half[..., 0] + c * half[..., 1] + rects[:, 1:2]
    return np.stack([x, y], axis=-1)


def points_in_boxes_velo(points_velo: np.ndarray, boxes_velo: np.ndarray) -> np.ndarray:
    """Which points lie in which box (faces included).

    Args:
        points_velo: (P, 3) (or (P, C >= 3), extra columns ignored) points in the velo frame.
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw``.

    Returns:
        (N, P) bool, ``[i, j]`` true when point ``j`` is inside box ``i``.
    """
    points_velo = np.asarray(points_velo, dtype=np.float64)
    if points_velo.ndim != 2 or points_velo.shape[1] < 3:
        raise ValueError(f"points_velo must be (P, 3), got {points_velo.shape}")
    boxes_velo = _check_boxes(boxes_velo, "boxes_velo")
    d = points_velo[None, :, :3] - boxes_velo[:, None, :3]  # (N, P, 3)
    c, s = np.cos(boxes_velo[:, 6])[:, None], np.sin(boxes_velo[:, 6])[:, None]
    along = c * d[..., 0] + s * d[..., 1]  # coordinate along the length axis
    across = -s * d[..., 0] + c * d[..., 1]  # along the width (left) axis
    half = 0.5 * boxes_velo[:, None, 3:6]
    return (np.abs(along) <= half[..., 0]) & (np.abs(across) <= half[..., 1]) & (np.abs(d[..., 2]) <= half[..., 2])


# ----------------------------------------------------------------------------------------------------
# IoU
# ----------------------------------------------------------------------------------------------------


def _inside_rects(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """(K, Q, 2) points vs (K, 5) rectangles -> (K, Q) inside (within _BEV_EPS_M), in the rectangle's axes."""
    d = points - rects[:, None, 0:2]
    c, s = np.cos(rects[:, 4])[:, None], np.sin(rects[:, 4])[:, None]
    u = c * d[..., 0] + s * d[..., 1]
    v = -s * d[..., 0] + c * d[..., 1]
    return (np.abs(u) <= 0.5 * rects[:, 2:3] + _BEV_EPS_M) & (np.abs(v) <= 0.5 * rects[:, 3:4] + _BEV_EPS_M)


def bev_intersection_area_pairs(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Exact intersection area of K aligned pairs of rectangles: ``ra[k]`` with ``rb[k]``, (K, 5) x (K, 5) -> (K,).

    The kernel behind :func:`bev_intersection_area`; call it directly when the pairs are already known (the
    evaluation batches the candidate pairs of many frames into one call).
    """
    K = ra.shape[0]
    ca, cb = rect_corners(ra), rect_corners(rb)  # (K, 4, 2)

    # Edge i of a quad runs from corner i to corner i + 1.
    pa, ea = ca, np.roll(ca, -1, axis=1) - ca  # (K, 4, 2)
    pb, eb = cb, np.roll(cb, -1, axis=1) - cb
    # All 16 edge pairs: pa[i] + t ea[i] == pb[j] + u eb[j].
    r = ea[:, :, None, :]  # (K, 4, 1, 2)
    s = eb[:, None, :, :]  # (K, 1, 4, 2)
    qp = pb[:, None, :, :] - pa[:, :, None, :]  # (K, 4, 4, 2)
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # (K, 4, 4)
    # Parallel (and zero-length) edges contribute no crossing point; their overlaps, if any, are corners of
    # one rectangle lying on the other, which the inside tests below already collect.
    ok = np.abs(denom) > 1e-12
    safe = np.where(ok, denom, 1.0)
    t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / safe
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / safe
    # Tolerance as a fraction of the edge: the length-eps of _BEV_EPS_M relative to each edge.
    len_a = np.maximum(np.linalg.norm(r, axis=-1), 1e-12)
    len_b = np.maximum(np.linalg.norm(s, axis=-1), 1e-12)
    eps_t, eps_u = _BEV_EPS_M / len_a, _BEV_EPS_M / len_b
    ok &= (t >= -eps_t) & (t <= 1 + eps_t) & (u >= -eps_u) & (u <= 1 + eps_u)
    cross_pts = pa[:, :, None, :] + t[..., None] * r  # (K, 4, 4, 2)

    pts = np.concatenate([ca, cb, cross_pts.reshape(K, 16, 2)], axis=1)  # (K, 24, 2)
    valid = np.concatenate([_inside_rects(ca, rb), _inside_rects(cb, ra), ok.reshape(K, 16)], axis=1)  # (K, 24)

    n_valid = valid.sum(axis=1)
    centre = (pts * valid[..., None]).sum(axis=1) / np.maximum(n_valid, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    # Invalid points sort last and are then replaced by the first vertex: the edge last -> first closes the
    # polygon and first -> first adds nothing, so a fixed-size shoelace handles every vertex count.
    ang = np.where(valid, ang, np.inf)
    order = np.argsort(ang, axis=1)
    poly = np.take_along_axis(pts, order[..., None], axis=1)
    valid_sorted = np.take_along_axis(valid, order, axis=1)
    poly = np.where(valid_sorted[..., None], poly, poly[:, :1, :])
    # Shoelace about the centre (not the origin) to avoid cancellation far from the sensor.
    x = poly[..., 0] - centre[:, None, 0]
    y = poly[..., 1] - centre[:, None, 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1))
    area = np.where(n_valid >= 3, area, 0.0)
    # The eps-inside tests may admit points a hair outside; never exceed the smaller rectangle.
    max_area = np.minimum(ra[:, 2] * ra[:, 3], rb[:, 2] * rb[:, 3])
    return np.clip(area, 0.0, np.maximum(max_area, 0.0))


def bev_intersection_area(rects_a: np.ndarray, rects_b: np.ndarray) -> np.ndarray:
    """Exact area of intersection of every pair of rotated rectangles.

    Args:
        rects_a: (N, 5) ``(cx, cy, dx, dy, angle)``.
        rects_b: (M, 5) the same, in the same plane.

    Returns:
        (N, M) areas (plane units squared), computed in chunks of pairs.
    """
    rects_a = _check_rects(rects_a, "rects_a")
    rects_b = _check_rects(rects_b, "rects_b")
    N, M = rects_a.shape[0], rects_b.shape[0]
    out = np.zeros((N, M))
    if N == 0 or M == 0:
        return out
    # Only pairs whose circumscribed circles overlap can intersect; in a driving scene that is a small
    # fraction of N x M, so the exact (~8 us per pair) computation runs on those alone.
    radius_a = 0.5 * np.hypot(rects_a[:, 2], rects_a[:, 3])
    radius_b = 0.5 * np.hypot(rects_b[:, 2], rects_b[:, 3])
    rows = max(1, _MASK_ENTRIES_PER_CHUNK // M)
    for start in range(0, N, rows):  # chunks of rows bound the (rows, M) mask; pairs inside are vectorised
        stop = min(N, start + rows)
        dist = np.hypot(
            rects_a[start:stop, None, 0] - rects_b[None, :, 0],
            rects_a[start:stop, None, 1] - rects_b[None, :, 1],
        )
        ia, ib = np.nonzero(dist <= radius_a[start:stop, None] + radius_b[None, :] + _BEV_EPS_M)
        ia += start
        for k in range(0, ia.size, _PAIRS_PER_CHUNK):
            sa, sb = ia[k : k + _PAIRS_PER_CHUNK], ib[k : k + _PAIRS_PER_CHUNK]
            out[sa, sb] = bev_intersection_area_pairs(rects_a[sa], rects_b[sb])
    return out


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    # Zero-size boxes give 0 / 0: report IoU 0, never NaN.
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def bev_iou(rects_a: np.ndarray, rects_b: np.ndarray) -> np.ndarray:
    """IoU of every pair of rotated rectangles: (N, 5) x (M, 5) -> (N, M) in [0, 1], 0 for zero-size boxes."""
    rects_a = _check_rects(rects_a, "rects_a")
    rects_b = _check_rects(rects_b, "rects_b")
    inter = bev_intersection_area(rects_a, rects_b)
    area_a = np.abs(rects_a[:, 2] * rects_a[:, 3])
    area_b = np.abs(rects_b[:, 2] * rects_b[:, 3])
    return _safe_ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def bev_iou_pairs(rects_a: np.ndarray, rects_b: np.ndarray, pairs_per_call: int = 1 << 15) -> np.ndarray:
    """IoU of K aligned pairs of rotated rectangles, ``rects_a[k]`` with ``rects_b[k]``: (K, 5) x (K, 5) -> (K,),
    exactly the diagonal of :func:`bev_iou` without the K x K others; ``pairs_per_call`` bounds the memory of one
    call of the intersection kernel (each pair holds ~24 candidate vertices)."""
    inter = np.zeros(len(rects_a))
    for start in range(0, len(rects_a), pairs_per_call):
        a, b = rects_a[start : start + pairs_per_call], rects_b[start : start + pairs_per_call]
        inter[start : start + len(a)] = bev_intersection_area_pairs(a, b)
    union = np.abs(rects_a[:, 2] * rects_a[:, 3]) + np.abs(rects_b[:, 2] * rects_b[:, 3]) - inter
    return _safe_ratio(inter, union)


def bev_iou_velo(boxes_velo_a: np.ndarray, boxes_velo_b: np.ndarray) -> np.ndarray:
    """BEV IoU in the velo x-y plane: (N, 7) x (M, 7) velo boxes -> (N, M)."""
    return bev_iou(boxes_velo_to_bev(boxes_velo_a), boxes_velo_to_bev(boxes_velo_b))


def bev_iou_cam(boxes_cam_a: np.ndarray, boxes_cam_b: np.ndarray) -> np.ndarray:
    """BEV IoU in the cam x-z plane (the evaluation protocol's BEV): (N, 7) x (M, 7) cam boxes -> (N, M)."""
    return bev_iou(boxes_cam_to_bev(boxes_cam_a), boxes_cam_to_bev(boxes_cam_b))


def _iou3d(
    rects_a: np.ndarray,
    rects_b: np.ndarray,
    lo_a: np.ndarray,
    hi_a: np.ndarray,
    lo_b: np.ndarray,
    hi_b: np.ndarray,
) -> np.ndarray:
    """(N, 5) x (M, 5) BEV rectangles with vertical extents [lo, hi] (N,), (M,) -> (N, M) 3D IoU."""
    inter_bev = bev_intersection_area(rects_a, rects_b)
    overlap = np.clip(np.minimum(hi_a[:, None], hi_b[None, :]) - np.maximum(lo_a[:, None], lo_b[None, :]), 0.0, None)
    inter = inter_bev * overlap
    vol_a = np.abs(rects_a[:, 2] * rects_a[:, 3] * (hi_a - lo_a))
    vol_b = np.abs(rects_b[:, 2] * rects_b[:, 3] * (hi_b - lo_b))
    return _safe_ratio(inter, vol_a[:, None] + vol_b[None, :] - inter)


def iou3d_velo(boxes_velo_a: np.ndarray, boxes_velo_b: np.ndarray) -> np.ndarray:
    """3D IoU of velo boxes (upright along velo z): (N, 7) x (M, 7) -> (N, M)."""
    a = _check_boxes(boxes_velo_a, "boxes_velo_a")
    b = _check_boxes(boxes_velo_b, "boxes_velo_b")
    return _iou3d(
        boxes_velo_to_bev(a),
        boxes_velo_to_bev(b),
        a[:, 2] - 0.5 * a[:, 5],
        a[:, 2] + 0.5 * a[:, 5],
        b[:, 2] - 0.5 * b[:, 5],
        b[:, 2] + 0.5 * b[:, 5],
    )


def iou3d_cam(boxes_cam_a: np.ndarray, boxes_cam_b: np.ndarray) -> np.ndarray:
    """3D IoU of KITTI cam boxes (upright along cam -y, over ``[y - h, y]``): (N, 7) x (M, 7) -> (N, M)."""
    a = _check_boxes(boxes_cam_a, "boxes_cam_a")
    b = _check_boxes(boxes_cam_b, "boxes_cam_b")
    return _iou3d(boxes_cam_to_bev(a), boxes_cam_to_bev(b), a[:, 1] - a[:, 3], a[:, 1], b[:, 1] - b[:, 3], b[:, 1])


# ----------------------------------------------------------------------------------------------------
# Image projection and 2D boxes
# ----------------------------------------------------------------------------------------------------


def project_corners(corners_cam: np.ndarray, P2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project cam-frame points into the image: ``[u d, v d, d] = P2 @ [x, y, z, 1]``.

    Args:
        corners_cam: (N, 8, 3) (any (..., 3) works) points in the rectified cam frame.
        P2: (3, 4) projection matrix of image_02.

    Returns:
        uv: (N, 8, 2) pixel coordinates (u column, v row; integers at pixel centres), NaN where ``d == 0``.
        depth: (N, 8) ``d`` (z plus P2's small z offset); uv is only meaningful where ``d > 0``.
    """
    corners_cam = np.asarray(corners_cam, dtype=np.float64)
    P2 = np.asarray(P2, dtype=np.float64)
    if P2.shape != (3, 4) or corners_cam.shape[-1:] != (3,):
        raise ValueError(f"project_corners expects (..., 3) points and P2 (3, 4), got {corners_cam.shape}, {P2.shape}")
    hom = corners_cam @ P2[:, :3].T + P2[:, 3]
    depth = hom[..., 2]
    safe = np.where(depth != 0.0, depth, np.nan)
    return hom[..., :2] / safe[..., None], depth


def boxes_cam_to_image(
    boxes_cam: np.ndarray, P2: np.ndarray, image_size: tuple[int, int] = (1242, 375)
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned image boxes of the projected 8 corners of cam boxes (the paper's "2D" evaluation).

    Corners with depth below 0.1 m are ignored; the box of the rest is clipped to the pixel-centre range
    ``[0, W - 1] x [0, H - 1]``. A box with no corner in front of the camera, or with nothing left inside the
    image after clipping (zero width or height), is invalid and gets the zero box.

    Args:
        boxes_cam: (N, 7) ``x, y, z, h, w, l, ry`` in the rectified cam frame.
        P2: (3, 4) projection matrix of image_02.
        image_size: ``(width, height)`` in pixels.

    Returns:
        boxes2d: (N, 4) ``(left, top, right, bottom)`` in pixels.
        valid: (N,) bool.
    """
    uv, depth = project_corners(box_corners_cam(boxes_cam), P2)
    front = depth >= _MIN_DEPTH_M  # (N, 8)
    u, v = uv[..., 0], uv[..., 1]
    left = np.where(front, u, np.inf).min(axis=1)
    right = np.where(front, u, -np.inf).max(axis=1)
    top = np.where(front, v, np.inf).min(axis=1)
    bottom = np.where(front, v, -np.inf).max(axis=1)
    width, height = image_size
    boxes2d = np.stack(
        [
            np.clip(left, 0.0, width - 1.0),
            np.clip(top, 0.0, height - 1.0),
            np.clip(right, 0.0, width - 1.0),
            np.clip(bottom, 0.0, height - 1.0),
        ],
        axis=1,
    )
    valid = front.any(axis=1) & (boxes2d[:, 2] > boxes2d[:, 0]) & (boxes2d[:, 3] > boxes2d[:, 1])
    boxes2d[~valid] = 0.0
    return boxes2d, valid


def iou2d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of axis-aligned image boxes (continuous areas, no +1 pixel), 0 for zero-area pairs.

    Args:
        boxes_a: (N, 4) ``(left, top, right, bottom)``.
        boxes_b: (M, 4) the same.

    Returns:
        (N, M) IoU in [0, 1].
    """
    a = np.asarray(boxes_a, dtype=np.float64)
    b = np.asarray(boxes_b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 4 or b.ndim != 2 or b.shape[1] != 4:
        raise ValueError(f"iou2d expects (N, 4) and (M, 4), got {a.shape} and {b.shape}")
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0.0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0.0, None)
    inter = iw * ih
    area_a = np.clip(a[:, 2] - a[:, 0], 0.0, None) * np.clip(a[:, 3] - a[:, 1], 0.0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None)
    return _safe_ratio(inter, area_a[:, None] + area_b[None, :] - inter)
