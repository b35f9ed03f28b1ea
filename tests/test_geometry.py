"""Tests of sct_core.geometry: SE(3), box layouts and corners, cam <-> velo conversion, BEV / 3D / 2D IoU."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sct_core import geometry as g

# Calibration of KITTI tracking sequence 0000 (hard-coded so the test runs without the data).
R_RECT_0000 = np.array(
    [
        [9.999239000000e-01, 9.837760000000e-03, -7.445048000000e-03],
        [-9.869795000000e-03, 9.999421000000e-01, -4.278459000000e-03],
        [7.402527000000e-03, 4.351614000000e-03, 9.999631000000e-01],
    ]
)
TR_VELO_CAM_0000 = np.array(
    [
        [7.533745000000e-03, -9.999714000000e-01, -6.166020000000e-04, -4.069766000000e-03],
        [1.480249000000e-02, 7.280733000000e-04, -9.998902000000e-01, -7.631618000000e-02],
        [9.998621000000e-01, 7.523790000000e-03, 1.480755000000e-02, -2.717806000000e-01],
    ]
)
CALIB_0000 = Path("/work/shared/data/kitti_samples/tracking/training/calib/0000.txt")

# Simple pinhole projection: f = 700, (cx, cy) = (600, 180), no offset.
P2_SIMPLE = np.array([[700.0, 0.0, 600.0, 0.0], [0.0, 700.0, 180.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def kitti_T_cam_velo() -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = R_RECT_0000
    Tr = np.eye(4)
    Tr[:3, :] = TR_VELO_CAM_0000
    return R @ Tr


def permutation_T_cam_velo() -> np.ndarray:
    """An exactly orthonormal velo -> cam calibration: cam x = -velo y, cam y = -velo z, cam z = velo x."""
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return g.se3(R, np.array([0.1, -0.2, 0.3]))


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(g.wrap_angle(np.asarray(a) - np.asarray(b)))


def quat_to_R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
quats = hnp.arrays(np.float64, 4, elements=st.floats(-1.0, 1.0)).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = hnp.arrays(np.float64, 3, elements=finite)


def boxes_strategy(n: int = 5) -> st.SearchStrategy[np.ndarray]:
    """(n, 7) boxes with centres in +-50 m, sizes 0.2..6 m, angles in [-pi, pi]."""
    centre = hnp.arrays(np.float64, (n, 3), elements=finite)
    size = hnp.arrays(np.float64, (n, 3), elements=st.floats(0.2, 6.0))
    angle = hnp.arrays(np.float64, (n, 1), elements=st.floats(-math.pi, math.pi))
    return st.tuples(centre, size, angle).map(lambda t: np.concatenate(t, axis=1))


def rects_strategy(n: int = 4, spread: float = 3.0) -> st.SearchStrategy[np.ndarray]:
    centre = hnp.arrays(np.float64, (n, 2), elements=st.floats(-spread, spread))
    size = hnp.arrays(np.float64, (n, 2), elements=st.floats(0.1, 5.0))
    angle = hnp.arrays(np.float64, (n, 1), elements=st.floats(-math.pi, math.pi))
    return st.tuples(centre, size, angle).map(lambda t: np.concatenate(t, axis=1))


# ----------------------------------------------------------------------------------------------------
# Reference polygon clipping (Sutherland-Hodgman, pure Python) for exact BEV areas
# ----------------------------------------------------------------------------------------------------


def _polygon_area(poly: list[np.ndarray]) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.array(poly)
    return 0.5 * abs(float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])))


def reference_intersection_area(ca: np.ndarray, cb: np.ndarray) -> float:
    """Area of the intersection of two convex quads (4, 2), by clipping ca against each edge of cb."""
    # Make the clipping polygon counter-clockwise so "inside" is the left side of every edge.
    sign = np.sum(cb[:, 0] * np.roll(cb[:, 1], -1) - np.roll(cb[:, 0], -1) * cb[:, 1])
    clip = cb if sign > 0 else cb[::-1]
    poly = [p for p in ca]
    for i in range(4):
        a, b = clip[i], clip[(i + 1) % 4]
        e = b - a

        def side(p: np.ndarray, a: np.ndarray = a, e: np.ndarray = e) -> float:
            return e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])

        out: list[np.ndarray] = []
        for j in range(len(poly)):
            cur, nxt = poly[j], poly[(j + 1) % len(poly)]
            sc, sn = side(cur), side(nxt)
            # A tolerance keeps vertices lying on a shared edge (rounding puts them a hair either side).
            if sc >= -1e-12:
                out.append(cur)
            if (sc > 1e-12 and sn < -1e-12) or (sc < -1e-12 and sn > 1e-12):
                out.append(cur + (nxt - cur) * (sc / (sc - sn)))
        poly = out
        if not poly:
            return 0.0
    return _polygon_area(poly)


def reference_iou(ra: np.ndarray, rb: np.ndarray) -> float:
    inter = reference_intersection_area(g.rect_corners(ra[None])[0], g.rect_corners(rb[None])[0])
    union = ra[2] * ra[3] + rb[2] * rb[3] - inter
    return inter / union if union > 0 else 0.0


def inside_rect(points: np.ndarray, rect: np.ndarray) -> np.ndarray:
    d = points - rect[:2]
    c, s = math.cos(rect[4]), math.sin(rect[4])
    u = c * d[:, 0] + s * d[:, 1]
    v = -s * d[:, 0] + c * d[:, 1]
    return (np.abs(u) <= rect[2] / 2) & (np.abs(v) <= rect[3] / 2)


# ----------------------------------------------------------------------------------------------------
# SE(3), rotations, angles
# ----------------------------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(quats, translations)
def test_se3_inverse_times_T_is_identity(q: np.ndarray, t: np.ndarray) -> None:
    T = g.se3(quat_to_R(q), t)
    np.testing.assert_allclose(g.se3_inverse(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ g.se3_inverse(T), np.eye(4), atol=1e-12)


def test_se3_layout_and_batched_inverse() -> None:
    rng = np.random.default_rng(0)
    R = np.stack([quat_to_R(q) for q in rng.normal(size=(6, 4))])
    t = rng.normal(size=(6, 3))
    T = g.se3(R, t)
    assert T.shape == (6, 4, 4)
    np.testing.assert_array_equal(T[:, :3, :3], R)
    np.testing.assert_array_equal(T[:, :3, 3], t)
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (6, 1)))
    np.testing.assert_allclose(g.se3_inverse(T), np.linalg.inv(T), atol=1e-12)


def test_transform_points_batched_matches_loop() -> None:
    rng = np.random.default_rng(1)
    T = g.se3(np.stack([quat_to_R(q) for q in rng.normal(size=(3, 4))]), rng.normal(size=(3, 3)))
    points = rng.normal(size=(3, 10, 3))
    batched = g.transform_points(T, points)
    assert batched.shape == (3, 10, 3)
    for b in range(3):
        single = g.transform_points(T[b], points[b])
        np.testing.assert_allclose(batched[b], single, atol=1e-12)
        hom = np.concatenate([points[b], np.ones((10, 1))], axis=1) @ T[b].T
        np.testing.assert_allclose(single, hom[:, :3], atol=1e-12)


def test_transform_points_known_value_and_bad_input() -> None:
    T = g.se3(g.rot_z(math.pi / 2), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(g.transform_points(T, np.array([[1.0, 0.0, 0.0]])), [[1.0, 3.0, 3.0]], atol=1e-15)
    with pytest.raises(ValueError):
        g.transform_points(np.eye(3), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        g.transform_points(np.eye(4), np.zeros((4, 2)))
    with pytest.raises(ValueError):
        g.transform_points(np.tile(np.eye(4), (2, 1, 1)), np.zeros((5, 3)))  # batch without point batch
    with pytest.raises(ValueError):
        g.se3(np.eye(3), np.zeros(2))
    with pytest.raises(ValueError):
        g.se3_inverse(np.eye(3))


def test_rotations_right_handed() -> None:
    x, y, z = np.eye(3)
    np.testing.assert_allclose(g.rot_z(math.pi / 2) @ x, y, atol=1e-15)
    np.testing.assert_allclose(g.rot_x(math.pi / 2) @ y, z, atol=1e-15)
    np.testing.assert_allclose(g.rot_y(math.pi / 2) @ z, x, atol=1e-15)
    ry = 0.3
    np.testing.assert_allclose(g.rot_y(ry) @ x, [math.cos(ry), 0.0, -math.sin(ry)], atol=1e-15)
    for rot in (g.rot_x, g.rot_y, g.rot_z):
        R = rot(0.7)
        assert R.shape == (3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0)
    assert g.rot_z(np.zeros(5)).shape == (5, 3, 3)


def test_wrap_angle() -> None:
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, 2 * math.pi + 0.5, -2 * math.pi - 0.5, -math.pi - 1e-17])
    w = g.wrap_angle(a)
    np.testing.assert_allclose(w, [0.0, -math.pi, -math.pi, -math.pi, 0.5, -0.5, -math.pi], atol=1e-12)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)


@given(st.floats(-1e3, 1e3))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = float(g.wrap_angle(a))
    assert -math.pi <= w < math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


# ----------------------------------------------------------------------------------------------------
# Box corners
# ----------------------------------------------------------------------------------------------------


def test_box_corners_velo_by_hand() -> None:
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.0]])  # l = 4 along x, w = 2 along y, h = 1.5
    expected = np.array(
        [
            [3.0, 3.0, -0.25],  # 0 front-left-bottom
            [3.0, 1.0, -0.25],  # 1 front-right-bottom
            [-1.0, 1.0, -0.25],  # 2 rear-right-bottom
            [-1.0, 3.0, -0.25],  # 3 rear-left-bottom
            [3.0, 3.0, 1.25],
            [3.0, 1.0, 1.25],
            [-1.0, 1.0, 1.25],
            [-1.0, 3.0, 1.25],
        ]
    )
    corners = g.box_corners_velo(box)
    assert corners.shape == (1, 8, 3)
    np.testing.assert_allclose(corners[0], expected, atol=1e-12)


def test_box_corners_velo_yaw_quarter_turn() -> None:
    # yaw = pi/2: front is +y, left is -x.
    corners = g.box_corners_velo(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2]]))[0]
    np.testing.assert_allclose(corners[0], [-1.0, 2.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(corners[1], [1.0, 2.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(corners[2], [1.0, -2.0, -1.0], atol=1e-12)


def test_box_corners_cam_by_hand() -> None:
    # x, y, z, h, w, l, ry: bottom centre (1, 1.5, 10), h = 1.5, w = 2, l = 4.
    box0 = np.array([[1.0, 1.5, 10.0, 1.5, 2.0, 4.0, 0.0]])
    # ry = 0: front = +x, left = +z, up = -y.
    expected0 = np.array(
        [
            [3.0, 1.5, 11.0],
            [3.0, 1.5, 9.0],
            [-1.0, 1.5, 9.0],
            [-1.0, 1.5, 11.0],
            [3.0, 0.0, 11.0],
            [3.0, 0.0, 9.0],
            [-1.0, 0.0, 9.0],
            [-1.0, 0.0, 11.0],
        ]
    )
    np.testing.assert_allclose(g.box_corners_cam(box0)[0], expected0, atol=1e-12)
    # ry = pi/2: front = (0, 0, -1) (towards the camera), left = +x.
    box90 = box0.copy()
    box90[0, 6] = math.pi / 2
    expected90 = np.array(
        [
            [2.0, 1.5, 8.0],
            [0.0, 1.5, 8.0],
            [0.0, 1.5, 12.0],
            [2.0, 1.5, 12.0],
            [2.0, 0.0, 8.0],
            [0.0, 0.0, 8.0],
            [0.0, 0.0, 12.0],
            [2.0, 0.0, 12.0],
        ]
    )
    np.testing.assert_allclose(g.box_corners_cam(box90)[0], expected90, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(boxes_strategy())
def test_corner_frame_is_right_handed(boxes: np.ndarray) -> None:
    for corners in (g.box_corners_velo(boxes), g.box_corners_cam(boxes)):
        front = corners[:, 0] - corners[:, 3]
        left = corners[:, 0] - corners[:, 1]
        up = corners[:, 4] - corners[:, 0]
        # front x left points up, and each corner i + 4 sits above corner i.
        assert np.all(np.sum(np.cross(front, left) * up, axis=1) > 0)
        np.testing.assert_allclose(corners[:, 4:] - corners[:, :4], np.repeat(up[:, None], 4, axis=1), atol=1e-9)


def test_box_input_shape_errors() -> None:
    with pytest.raises(ValueError):
        g.box_corners_velo(np.zeros((3, 6)))
    with pytest.raises(ValueError):
        g.box_corners_cam(np.zeros(7))
    with pytest.raises(ValueError):
        g.boxes_cam_to_velo(np.zeros((1, 7)), np.eye(3))
    assert g.box_corners_velo(np.zeros((0, 7))).shape == (0, 8, 3)


# ----------------------------------------------------------------------------------------------------
# cam <-> velo
# ----------------------------------------------------------------------------------------------------


def test_hard_coded_calibration_matches_file() -> None:
    if not CALIB_0000.exists():
        pytest.skip("KITTI sample calibration not present")
    values = {}
    for line in CALIB_0000.read_text().splitlines():
        key, _, rest = line.partition(":") if ":" in line else line.partition(" ")
        if rest.strip():
            values[key.strip()] = np.array(rest.split(), dtype=np.float64)
    R_rect = values.get("R0_rect", values.get("R_rect"))
    Tr = values.get("Tr_velo_to_cam", values.get("Tr_velo_cam"))
    np.testing.assert_array_equal(R_rect.reshape(3, 3), R_RECT_0000)
    np.testing.assert_array_equal(Tr.reshape(3, 4), TR_VELO_CAM_0000)


def test_permutation_calibration_converts_exactly() -> None:
    # With an exact axis permutation, yaw = -ry - pi/2 and corners coincide exactly, in the same order.
    T_cam_velo = permutation_T_cam_velo()
    T_velo_cam = g.se3_inverse(T_cam_velo)
    boxes_cam = np.array([[1.0, 1.5, 10.0, 1.5, 2.0, 4.0, 0.0], [-3.0, 1.7, 25.0, 1.8, 0.6, 0.8, 2.5]])
    boxes_velo = g.boxes_cam_to_velo(boxes_cam, T_velo_cam)
    np.testing.assert_allclose(angle_diff(boxes_velo[:, 6], -boxes_cam[:, 6] - math.pi / 2), 0.0, atol=1e-12)
    np.testing.assert_allclose(boxes_velo[:, 3:6], boxes_cam[:, [5, 4, 3]], atol=0)
    corners_velo_of_cam = g.transform_points(T_velo_cam, g.box_corners_cam(boxes_cam).reshape(-1, 3))
    np.testing.assert_allclose(g.box_corners_velo(boxes_velo).reshape(-1, 3), corners_velo_of_cam, atol=1e-12)
    # Geometric centre: (1, 1.5 - 0.75, 10) in cam -> velo (x = z, y = -x, z = -y) after removing t.
    np.testing.assert_allclose(boxes_velo[0, :3], [10.0 - 0.3, -1.0 + 0.1, -0.75 - 0.2], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(boxes_strategy())
def test_cam_velo_round_trip_real_calibration(boxes: np.ndarray) -> None:
    T_cam_velo = kitti_T_cam_velo()
    T_velo_cam = np.linalg.inv(T_cam_velo)  # KITTI's R is orthonormal only to ~5e-8: invert exactly
    # cam -> velo -> cam (the array is read as x, y, z, h, w, l, ry).
    back_cam = g.boxes_velo_to_cam(g.boxes_cam_to_velo(boxes, T_velo_cam), T_cam_velo)
    np.testing.assert_allclose(back_cam[:, :6], boxes[:, :6], atol=1e-9)
    assert np.all(angle_diff(back_cam[:, 6], boxes[:, 6]) < 1e-9)
    # velo -> cam -> velo (read as x, y, z, l, w, h, yaw).
    back_velo = g.boxes_cam_to_velo(g.boxes_velo_to_cam(boxes, T_cam_velo), T_velo_cam)
    np.testing.assert_allclose(back_velo[:, :6], boxes[:, :6], atol=1e-9)
    assert np.all(angle_diff(back_velo[:, 6], boxes[:, 6]) < 1e-9)


@settings(max_examples=50, deadline=None)
@given(boxes_strategy())
def test_cam_to_velo_real_calibration_yaw_and_corners(boxes_cam: np.ndarray) -> None:
    T_velo_cam = np.linalg.inv(kitti_T_cam_velo())
    boxes_velo = g.boxes_cam_to_velo(boxes_cam, T_velo_cam)
    assert boxes_velo.shape == boxes_cam.shape
    assert np.all(angle_diff(boxes_velo[:, 6], -boxes_cam[:, 6] - math.pi / 2) < 0.02)
    assert np.all((boxes_velo[:, 6] >= -math.pi) & (boxes_velo[:, 6] < math.pi))
    # A box cannot be upright in both frames: the corners differ by at most the tilt between cam up and velo
    # up times the distance of a corner from the (exactly transformed) geometric centre.
    up_in_velo = T_velo_cam[:3, :3] @ np.array([0.0, -1.0, 0.0])
    tilt = math.acos(up_in_velo[2] / np.linalg.norm(up_in_velo))
    assert 0.005 < tilt < 0.03
    corners_a = g.transform_points(T_velo_cam, g.box_corners_cam(boxes_cam).reshape(-1, 3)).reshape(-1, 8, 3)
    corners_b = g.box_corners_velo(boxes_velo)
    radius = 0.5 * np.linalg.norm(boxes_cam[:, 3:6], axis=1)
    err = np.linalg.norm(corners_a - corners_b, axis=-1).max(axis=1)
    assert np.all(err <= 1.01 * tilt * radius + 1e-6)


# ----------------------------------------------------------------------------------------------------
# BEV rectangles and points in boxes
# ----------------------------------------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(boxes_strategy())
def test_bev_rect_corners_match_box_corners(boxes: np.ndarray) -> None:
    np.testing.assert_allclose(
        g.rect_corners(g.boxes_velo_to_bev(boxes)), g.box_corners_velo(boxes)[:, :4, :2], atol=1e-9
    )
    np.testing.assert_allclose(
        g.rect_corners(g.boxes_cam_to_bev(boxes)), g.box_corners_cam(boxes)[:, :4][..., [0, 2]], atol=1e-9
    )


def test_boxes_to_bev_layout() -> None:
    np.testing.assert_allclose(
        g.boxes_velo_to_bev(np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5]])), [[1.0, 2.0, 4.0, 5.0, 0.5]]
    )
    np.testing.assert_allclose(
        g.boxes_cam_to_bev(np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5]])), [[1.0, 3.0, 6.0, 5.0, -0.5]]
    )


def test_points_in_boxes_velo() -> None:
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2], [10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    points = np.array(
        [
            [0.0, 1.9, 0.0],  # inside box 0 (length along y)
            [1.9, 0.0, 0.0],  # outside box 0 (width is 2 along x)
            [0.0, 0.0, 1.0],  # on the top face of box 0
            [10.2, -0.2, 0.4],  # inside box 1
            [10.0, 0.0, 0.6],  # above box 1
        ]
    )
    mask = g.points_in_boxes_velo(points, boxes)
    assert mask.shape == (2, 5) and mask.dtype == bool
    np.testing.assert_array_equal(mask, [[True, False, True, False, False], [False, False, False, True, False]])
    with pytest.raises(ValueError):
        g.points_in_boxes_velo(np.zeros((3, 2)), boxes)


def test_points_sampled_in_box_are_inside() -> None:
    rng = np.random.default_rng(2)
    box = np.array([[5.0, -3.0, 0.2, 4.2, 1.8, 1.5, 0.7]])
    local = rng.uniform(-0.499, 0.499, size=(500, 3)) * box[0, 3:6]
    points = local @ g.rot_z(box[0, 6]).T + box[0, :3]
    assert g.points_in_boxes_velo(points, box).all()
    assert not g.points_in_boxes_velo(points * 0.0 + [5.0, -3.0, 2.0], box).any()


# ----------------------------------------------------------------------------------------------------
# BEV IoU
# ----------------------------------------------------------------------------------------------------


def square(cx: float = 0.0, cy: float = 0.0, side: float = 2.0, angle: float = 0.0) -> list[float]:
    return [cx, cy, side, side, angle]


def test_bev_iou_known_values() -> None:
    a = np.array([square()])
    b = np.array(
        [
            square(),  # identical
            square(cx=1.0),  # shifted by half: 2 / (8 - 2)
            square(angle=math.pi / 4),  # regular octagon
            square(cx=5.0),  # disjoint
            square(cx=2.0),  # shares an edge
            square(cx=2.0, cy=2.0),  # shares a corner
            square(side=1.0, angle=0.3),  # contained: 1 / 4
            square(angle=math.pi),  # the same square, corners permuted
            square(angle=math.pi / 2),
        ]
    )
    octagon = 8 * (math.sqrt(2) - 1)
    expected = [1.0, 1 / 3, octagon / (8 - octagon), 0.0, 0.0, 0.0, 0.25, 1.0, 1.0]
    iou = g.bev_iou(a, b)
    assert iou.shape == (1, len(b))
    np.testing.assert_allclose(iou[0], expected, atol=1e-12)


def test_bev_iou_zero_size_is_zero_without_nan() -> None:
    a = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0, 0.3], square()])
    with np.errstate(all="raise"):
        iou = g.bev_iou(a, a)
    assert not np.isnan(iou).any()
    np.testing.assert_allclose(iou, np.diag([0.0, 0.0, 1.0]), atol=1e-12)


def test_bev_iou_nearly_identical_and_empty() -> None:
    a = np.array([[12.3, -4.5, 4.1, 1.7, 0.4]])
    b = a.copy()
    b[0, 4] += 1e-10
    assert g.bev_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert g.bev_iou(np.zeros((0, 5)), a).shape == (0, 1)
    assert g.bev_iou(a, np.zeros((0, 5))).shape == (1, 0)
    with pytest.raises(ValueError):
        g.bev_iou(np.zeros((2, 4)), a)


@settings(max_examples=100, deadline=None)
@given(rects_strategy(), rects_strategy())
def test_bev_iou_matches_polygon_clipping_and_is_symmetric(ra: np.ndarray, rb: np.ndarray) -> None:
    iou = g.bev_iou(ra, rb)
    assert iou.shape == (4, 4)
    np.testing.assert_allclose(iou, g.bev_iou(rb, ra).T, atol=1e-12)
    expected = np.array([[reference_iou(a, b) for b in rb] for a in ra])
    # geometry's 1e-9 m inside tolerance bounds the area error by ~1e-9 x perimeter.
    np.testing.assert_allclose(iou, expected, atol=1e-8)
    assert np.all((iou >= 0) & (iou <= 1))


@settings(max_examples=50, deadline=None)
@given(rects_strategy(n=3))
def test_bev_iou_of_a_box_with_itself_is_one(rects: np.ndarray) -> None:
    np.testing.assert_allclose(np.diag(g.bev_iou(rects, rects)), 1.0, atol=1e-9)


def test_bev_iou_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    ra = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(0.5, 4, (50, 2)), rng.uniform(-3, 3, 50)])
    rb = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(0.5, 4, (50, 2)), rng.uniform(-3, 3, 50)])
    iou = np.diag(g.bev_iou(ra, rb))
    for k in range(50):
        # Uniform samples over a square that holds both rectangles.
        samples = rng.uniform(-4.0, 4.0, size=(100_000, 2))
        in_a, in_b = inside_rect(samples, ra[k]), inside_rect(samples, rb[k])
        estimate = (in_a & in_b).sum() / max((in_a | in_b).sum(), 1)
        assert iou[k] == pytest.approx(estimate, abs=0.02)


def test_bev_iou_against_opencv() -> None:
    # An independent implementation: OpenCV's rotated-rectangle intersection (float32 inside, hence the tolerance).
    import cv2

    rng = np.random.default_rng(4)
    ra = np.column_stack([rng.uniform(-1, 1, (30, 2)), rng.uniform(0.5, 4, (30, 2)), rng.uniform(-3, 3, 30)])
    rb = np.column_stack([rng.uniform(-1, 1, (30, 2)), rng.uniform(0.5, 4, (30, 2)), rng.uniform(-3, 3, 30)])

    def cv_rect(r: np.ndarray) -> tuple:
        return ((float(r[0]), float(r[1])), (float(r[2]), float(r[3])), float(np.degrees(r[4])))

    expected = np.zeros((30, 30))
    for i, p in enumerate(ra):
        for j, q in enumerate(rb):
            _, pts = cv2.rotatedRectangleIntersection(cv_rect(p), cv_rect(q))
            inter = 0.0 if pts is None else cv2.contourArea(cv2.convexHull(pts))
            expected[i, j] = inter / (p[2] * p[3] + q[2] * q[3] - inter)
    np.testing.assert_allclose(g.bev_iou(ra, rb), expected, atol=5e-4)


def test_bev_iou_large_chunked() -> None:
    # More pairs than one chunk, all overlapping: the chunked result equals the per-row result.
    rng = np.random.default_rng(5)
    ra = np.column_stack([rng.uniform(-1, 1, (300, 2)), rng.uniform(1, 4, (300, 2)), rng.uniform(-3, 3, 300)])
    rb = ra[:250] + np.array([0.2, -0.1, 0.0, 0.0, 0.1])
    iou = g.bev_iou(ra, rb)
    assert iou.shape == (300, 250)
    for i in (0, 137, 299):
        np.testing.assert_allclose(iou[i], g.bev_iou(ra[i : i + 1], rb)[0], atol=1e-12)


def test_bev_iou_wrappers_use_their_planes() -> None:
    boxes_velo = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0], [1.0, 0.0, 50.0, 2.0, 2.0, 1.0, 0.0]])
    np.testing.assert_allclose(g.bev_iou_velo(boxes_velo[:1], boxes_velo[1:]), [[1 / 3]], atol=1e-12)
    # cam: x-z plane, y (height) is ignored; shift by 1 along z.
    boxes_cam = np.array([[0.0, 1.0, 10.0, 1.5, 2.0, 2.0, 0.3], [0.0, -40.0, 11.0, 1.5, 2.0, 2.0, 0.3]])
    expected = reference_iou(g.boxes_cam_to_bev(boxes_cam)[0], g.boxes_cam_to_bev(boxes_cam)[1])
    np.testing.assert_allclose(g.bev_iou_cam(boxes_cam[:1], boxes_cam[1:]), [[expected]], atol=1e-12)


# ----------------------------------------------------------------------------------------------------
# 3D IoU
# ----------------------------------------------------------------------------------------------------


def test_iou3d_known_values() -> None:
    a = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.3]])
    b = np.array(
        [
            [0.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.3],  # same BEV, half of the height overlaps: 1 / 3
            [0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.3],
            [0.0, 0.0, 5.0, 4.0, 2.0, 2.0, 0.3],  # stacked, no vertical overlap
        ]
    )
    np.testing.assert_allclose(g.iou3d_velo(a, b), [[1 / 3, 1.0, 0.0]], atol=1e-12)
    # cam boxes span [y - h, y]: bottoms at y = 1 and y = 0 with h = 2 overlap by 1.
    ca = np.array([[0.0, 1.0, 10.0, 2.0, 2.0, 4.0, 0.3]])
    cb = np.array([[0.0, 0.0, 10.0, 2.0, 2.0, 4.0, 0.3], [0.0, 1.0, 10.0, 0.0, 2.0, 4.0, 0.3]])
    np.testing.assert_allclose(g.iou3d_cam(ca, cb), [[1 / 3, 0.0]], atol=1e-12)


def test_iou3d_bounded_by_bev_for_equal_heights() -> None:
    rng = np.random.default_rng(6)
    boxes = np.column_stack(
        [rng.uniform(-2, 2, (20, 2)), np.zeros(20), rng.uniform(1, 4, (20, 3)), rng.uniform(-3, 3, 20)]
    )
    boxes[:, 5] = 1.5  # same height and z: 3D IoU equals BEV IoU
    np.testing.assert_allclose(g.iou3d_velo(boxes, boxes), g.bev_iou_velo(boxes, boxes), atol=1e-12)


# ----------------------------------------------------------------------------------------------------
# Image projection and 2D IoU
# ----------------------------------------------------------------------------------------------------


def test_project_known_point() -> None:
    uv, depth = g.project_corners(np.array([[[1.0, 0.5, 10.0]]]), P2_SIMPLE)
    np.testing.assert_allclose(uv, [[[670.0, 215.0]]], atol=1e-12)
    np.testing.assert_allclose(depth, [[10.0]], atol=1e-12)
    with pytest.raises(ValueError):
        g.project_corners(np.zeros((1, 8, 3)), np.eye(3))


def test_boxes_cam_to_image_by_hand() -> None:
    # A 2 m cube, bottom centre (0, 1, 10): x in [-1, 1], y in [-1, 1], z in [9, 11]; extremes at z = 9.
    boxes = np.array(
        [
            [0.0, 1.0, 10.0, 2.0, 2.0, 2.0, 0.0],
            [-8.0, 1.0, 10.0, 2.0, 2.0, 2.0, 0.0],  # crosses the left edge: x in [-9, -7]
            [0.0, 1.0, -5.0, 2.0, 2.0, 2.0, 0.0],  # behind the camera
            [0.0, 1.0, 0.5, 2.0, 2.0, 2.0, 0.0],  # straddles the camera: only z = 1.5 corners count
            [-100.0, 1.0, 10.0, 2.0, 2.0, 2.0, 0.0],  # entirely left of the image
        ]
    )
    boxes2d, valid = g.boxes_cam_to_image(boxes, P2_SIMPLE, image_size=(1242, 375))
    assert boxes2d.shape == (5, 4) and valid.shape == (5,) and valid.dtype == bool
    r = 700.0 / 9.0
    np.testing.assert_allclose(boxes2d[0], [600 - r, 180 - r, 600 + r, 180 + r], atol=1e-9)
    np.testing.assert_allclose(boxes2d[1], [0.0, 180 - r, 600 - 700 * 7 / 11, 180 + r], atol=1e-9)
    np.testing.assert_array_equal(boxes2d[2], [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(boxes2d[3], [600 - 700 / 1.5, 0.0, 600 + 700 / 1.5, 374.0], atol=1e-9)
    np.testing.assert_array_equal(boxes2d[4], [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(valid, [True, True, False, True, False])


def test_iou2d_known_values() -> None:
    a = np.array([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 0.0, 0.0]])
    b = np.array([[1.0, 0.0, 3.0, 2.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0], [0.5, 0.5, 1.5, 1.5]])
    iou = g.iou2d(a, b)
    assert iou.shape == (2, 4)
    np.testing.assert_allclose(iou, [[1 / 3, 1.0, 0.0, 0.25], [0.0, 0.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(g.iou2d(b, a), iou.T, atol=1e-12)
    with pytest.raises(ValueError):
        g.iou2d(np.zeros((2, 5)), b)


def test_geometry_imports_only_numpy() -> None:
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(g))
    modules = {
        alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names
    } | {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert modules <= {"__future__", "numpy", "math"}
