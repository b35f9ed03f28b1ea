"""Tests of sct_core.depth: projection into D, nearest-valid-pixel look-up, back-projection, depth PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core.depth import (
    DEPTH_PNG_MAX_M,
    DepthLookup,
    backproject_pixels,
    project_points_cam,
    read_depth_png,
    sparse_depth,
    write_depth_png,
)
from sct_core.kitti import read_calib

KITTI_OBJECT = Path(__file__).resolve().parents[2] / "shared/data/kitti_samples/object/training"

# KITTI-like calibration: P2 of object frame 000000 (note its non-zero fourth column), and a velo -> cam
# rotation that maps velo x (forward) to cam z, velo y (left) to cam -x, velo z (up) to cam -y, plus an offset.
P2 = np.array(
    [
        [707.0493, 0.0, 604.0814, 45.75831],
        [0.0, 707.0493, 180.5066, -0.3454157],
        [0.0, 0.0, 1.0, 0.004981016],
    ]
)
T_CAM_VELO = np.array(
    [
        [0.0, -1.0, 0.0, 0.02],
        [0.0, 0.0, -1.0, -0.06],
        [1.0, 0.0, 0.0, -0.27],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
W, H = 1242, 375


def _velo_from_cam(points_cam: np.ndarray) -> np.ndarray:
    hom = np.column_stack([points_cam, np.ones(len(points_cam))]) @ np.linalg.inv(T_CAM_VELO).T
    return hom[:, :3]


# --------------------------------------------------------------------------------------------- projection


def test_hand_placed_point_projects_to_the_expected_pixel_and_depth():
    velo = np.array([[10.0, 1.0, 0.5]])
    cam = np.array([-1.0 + 0.02, -0.5 - 0.06, 10.0 - 0.27])  # by hand from T_CAM_VELO
    d = cam[2] + 0.004981016
    u = (707.0493 * cam[0] + 604.0814 * cam[2] + 45.75831) / d
    v = (707.0493 * cam[1] + 180.5066 * cam[2] - 0.3454157) / d
    depth = sparse_depth(velo, T_CAM_VELO, P2)
    assert depth.shape == (375, 1242) and depth.dtype == np.float32
    rows, cols = np.nonzero(depth)
    assert (rows.tolist(), cols.tolist()) == ([round(v)], [round(u)])
    assert depth[round(v), round(u)] == pytest.approx(d, abs=1e-5)
    uv, dd = project_points_cam(cam[None], P2)
    np.testing.assert_allclose(uv[0], [u, v])
    np.testing.assert_allclose(dd, [d])


def test_two_points_on_one_pixel_keep_the_nearer():
    uv = np.array([[600.2, 200.3], [600.2, 200.3], [600.4, 199.6]])
    d = np.array([20.0, 10.0, 35.0])
    velo = _velo_from_cam(backproject_pixels(uv, d, P2))
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        depth = sparse_depth(velo[order], T_CAM_VELO, P2)
        assert depth[200, 600] == pytest.approx(10.0, abs=1e-5)
        assert np.count_nonzero(depth) == 1


def test_points_behind_the_camera_or_outside_the_image_are_dropped():
    uv = np.array([[100.0, 100.0], [-0.6, 10.0], [W - 0.5, 10.0], [10.0, H - 0.4], [-0.49, 10.0], [W - 0.51, 10.0]])
    d = np.array([0.05, 5.0, 5.0, 5.0, 5.0, 5.0])
    velo = _velo_from_cam(backproject_pixels(uv, d, P2))
    behind = _velo_from_cam(np.array([[0.0, 0.0, -5.0]]))
    depth = sparse_depth(np.concatenate([velo, behind, [[np.nan, 0, 0]]]), T_CAM_VELO, P2)
    # kept: u = -0.49 rounds to column 0, u = W - 0.51 to column W - 1
    rows, cols = np.nonzero(depth)
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(10, 0), (10, W - 1)]
    assert sparse_depth(np.zeros((0, 3)), T_CAM_VELO, P2).shape == (H, W)


def test_image_size_is_width_height():
    velo = _velo_from_cam(backproject_pixels(np.array([[1230.0, 372.0]]), np.array([8.0]), P2))
    assert sparse_depth(velo, T_CAM_VELO, P2, image_size=(1224, 370)).shape == (370, 1224)
    assert not sparse_depth(velo, T_CAM_VELO, P2, image_size=(1224, 370)).any()
    assert sparse_depth(velo, T_CAM_VELO, P2)[372, 1230] == pytest.approx(8.0, abs=1e-5)


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="points_velo"):
        sparse_depth(np.zeros((4, 2)), T_CAM_VELO, P2)
    with pytest.raises(ValueError, match="T_cam_velo"):
        sparse_depth(np.zeros((4, 3)), np.eye(3), P2)
    with pytest.raises(ValueError, match="P2"):
        sparse_depth(np.zeros((4, 3)), T_CAM_VELO, P2[:, :3])


# ------------------------------------------------------------------------------------------ back-projection


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_backproject_inverts_projection(seed):
    rng = np.random.default_rng(seed)
    cam = np.column_stack([rng.uniform(-30, 30, 100), rng.uniform(-3, 3, 100), rng.uniform(0.5, 80, 100)])
    uv, d = project_points_cam(cam, P2)
    np.testing.assert_allclose(backproject_pixels(uv, d, P2), cam, atol=1e-9, rtol=0)
    # and the other way round
    uv2, d2 = project_points_cam(backproject_pixels(uv, d, P2), P2)
    np.testing.assert_allclose(uv2, uv, atol=1e-7)
    np.testing.assert_allclose(d2, d, atol=1e-9)


def test_depth_pixels_backproject_near_their_points():
    rng = np.random.default_rng(5)
    uv = np.column_stack([rng.uniform(0, W - 1, 300), rng.uniform(0, H - 1, 300)])
    cam = backproject_pixels(uv, rng.uniform(2, 60, 300), P2)
    depth = sparse_depth(_velo_from_cam(cam), T_CAM_VELO, P2)
    rows, cols = np.nonzero(depth)
    back = backproject_pixels(np.column_stack([cols, rows]), depth[rows, cols], P2)
    # each back-projected pixel centre is within half a pixel (at its depth) of some original point
    dist = np.linalg.norm(back[:, None, :] - cam[None, :, :], axis=2).min(axis=1)
    assert np.all(dist <= depth[rows, cols] * 0.71 / 707.0 + 1e-6)


# ---------------------------------------------------------------------------------------------- look-up


def test_lookup_finds_the_nearest_valid_pixel_with_exact_distances():
    depth = np.zeros((50, 80), np.float32)
    depth[10, 20] = 5.0
    depth[40, 70] = 7.0
    lut = DepthLookup.build(depth)
    assert lut.nearest_rows.dtype == np.int16 and lut.nearest_cols.dtype == np.int16
    assert lut.shape == (50, 80)
    queries = np.array([[25.0, 12.0], [65.0, 45.0], [20.0, 10.0], [-10.0, 10.0], [20.4, 9.6], [79.0, 49.0]])
    uv, d, dist = lut.lookup(queries)
    np.testing.assert_array_equal(uv, [[20, 10], [70, 40], [20, 10], [20, 10], [20, 10], [70, 40]])
    np.testing.assert_array_equal(d, [5.0, 7.0, 5.0, 5.0, 5.0, 7.0])
    np.testing.assert_allclose(dist, [np.hypot(5, 2), np.hypot(5, 5), 0.0, 30.0, np.hypot(0.4, 0.4), np.hypot(9, 9)])
    assert uv.dtype == np.int64 and d.dtype == np.float32 and dist.dtype == np.float32


def test_lookup_agrees_with_brute_force():
    rng = np.random.default_rng(2)
    depth = np.zeros((60, 90), np.float32)
    depth.flat[rng.choice(depth.size, 40, replace=False)] = rng.uniform(1, 50, 40)
    lut = DepthLookup.build(depth)
    queries = np.column_stack([rng.uniform(-0.5, 89.49, 500), rng.uniform(-0.5, 59.49, 500)])
    uv, d, dist = lut.lookup(queries)
    vr, vc = np.nonzero(depth)
    pixel = np.floor(queries + 0.5)
    brute = np.hypot(pixel[:, None, 0] - vc[None], pixel[:, None, 1] - vr[None]).min(axis=1)
    np.testing.assert_allclose(np.hypot(pixel[:, 0] - uv[:, 0], pixel[:, 1] - uv[:, 1]), brute, atol=1e-9)
    np.testing.assert_array_equal(d, depth[uv[:, 1], uv[:, 0]])
    assert np.all(d > 0)
    np.testing.assert_allclose(dist, np.hypot(queries[:, 0] - uv[:, 0], queries[:, 1] - uv[:, 1]), rtol=1e-6)


def test_lookup_without_any_valid_depth_and_bad_queries():
    lut = DepthLookup.build(np.zeros((10, 20), np.float32))
    assert not lut.has_valid
    uv, d, dist = lut.lookup(np.array([[3.0, 4.0], [100.0, -5.0]]))
    np.testing.assert_array_equal(uv, -1)
    np.testing.assert_array_equal(d, 0.0)
    assert np.all(np.isinf(dist))
    depth = np.zeros((10, 20), np.float32)
    depth[5, 5] = 3.0
    depth[0, 0] = np.nan  # non-finite and negative depths count as invalid
    depth[9, 19] = -1.0
    uv, d, dist = DepthLookup.build(depth).lookup(np.array([[np.nan, 1.0], [0.0, 0.0], [19.0, 9.0]]))
    np.testing.assert_array_equal(uv, [[-1, -1], [5, 5], [5, 5]])
    np.testing.assert_array_equal(d, [0.0, 3.0, 3.0])
    assert np.isinf(dist[0])
    assert DepthLookup.build(depth).lookup(np.zeros((0, 2)))[0].shape == (0, 2)
    with pytest.raises(ValueError):
        DepthLookup.build(depth).lookup(np.zeros(3))
    with pytest.raises(ValueError):
        DepthLookup.build(np.zeros(5))


# ---------------------------------------------------------------------------------------- real KITTI data


def test_real_kitti_depth_images_are_kitti_like():
    frames = [f"00000{k}" for k in range(3)]
    needed = [KITTI_OBJECT / sub / f"{f}.{ext}" for f in frames for sub, ext in [("velodyne", "bin"), ("calib", "txt")]]
    if not all(p.is_file() for p in needed):
        pytest.skip(f"real KITTI object samples not found under {KITTI_OBJECT} (shared data absent)")
    for frame in frames:
        points = np.fromfile(KITTI_OBJECT / "velodyne" / f"{frame}.bin", np.float32).reshape(-1, 4)
        calib = read_calib(KITTI_OBJECT / "calib" / f"{frame}.txt")
        p2, t_cam_velo = calib.P2, calib.T_cam_velo
        image = cv2.imread(str(KITTI_OBJECT / "image_2" / f"{frame}.png"))
        h, w = image.shape[:2] if image is not None else (375, 1242)  # frame 0 is 1224 x 370
        depth = sparse_depth(points, t_cam_velo, p2, image_size=(w, h))
        valid = depth > 0
        # measured: 4.5 %, 4.0 %, 4.3 % of the image; 6.5-7 % of the lower half, 1-2 % of the upper half
        assert 0.03 < valid.mean() < 0.08
        assert 0.05 < valid[h // 2 :].mean() < 0.10
        assert valid[h // 2 :].mean() > 2 * valid[: h // 2].mean()
        assert depth[valid].min() > 1.0 and depth[valid].max() <= 80.0
        # the nearest return per pixel, as a plain np.minimum.at reference computes it
        hom = np.column_stack([points[:, :3].astype(np.float64), np.ones(len(points))]) @ (p2 @ t_cam_velo).T
        d = hom[:, 2]
        front = d > 0.1
        u, v, d = hom[front, 0] / d[front], hom[front, 1] / d[front], d[front]
        cols, rows = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
        inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        reference = np.full(h * w, np.inf)
        np.minimum.at(reference, rows[inside] * w + cols[inside], d[inside])
        reference[np.isinf(reference)] = 0
        np.testing.assert_allclose(depth, reference.reshape(h, w), atol=1e-5, rtol=0)
        lut = DepthLookup.build(depth)
        _, d, dist = lut.lookup(np.array([[w / 2, h - 1.0], [w / 2, 0.0]]))
        assert np.all(d > 0) and dist[0] < 10  # the road in front is densely sampled


# ------------------------------------------------------------------------------------------------ PNG I/O


def test_depth_png_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 255.0, (37, 53)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.7] = 0.0
    path = tmp_path / "sub" / "000000.png"
    write_depth_png(path, depth)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (37, 53)
    np.testing.assert_array_equal(raw, np.rint(depth * 256).astype(np.uint16))
    back = read_depth_png(path, expected_shape=(37, 53))
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back == 0, depth == 0)
    assert np.abs(back - depth).max() <= 1 / 512 + 1e-6


def test_depth_png_limits(tmp_path):
    depth = np.array([[300.0, DEPTH_PNG_MAX_M, 255.0, -1.0, np.nan, np.inf, 1e-3, 0.5]])
    write_depth_png(tmp_path / "d.png", depth)
    back = read_depth_png(tmp_path / "d.png")
    np.testing.assert_allclose(back, [[0.0, 65535 / 256, 255.0, 0.0, 0.0, 0.0, 0.0, 0.5]])


def test_depth_png_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.png"
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_depth_png(missing)
    eight_bit = tmp_path / "eight.png"
    cv2.imwrite(str(eight_bit), np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="eight.png.*16-bit"):
        read_depth_png(eight_bit)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), np.zeros((4, 5, 3), np.uint16))
    with pytest.raises(ValueError, match="colour.png"):
        read_depth_png(colour)
    good = tmp_path / "good.png"
    write_depth_png(good, np.ones((4, 5)))
    with pytest.raises(ValueError, match=r"good.png.*\(375, 1242\)"):
        read_depth_png(good, expected_shape=(375, 1242))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="junk.png"):
        read_depth_png(junk)


def test_lookup_near_depth_picks_the_surface_at_the_expected_depth_beside_a_depth_edge() -> None:
    """A query 1 px from a near surface (2 m) and 3 px from a far one (20 m): lookup takes the near pixel;
    lookup_near_depth with the point's previous depth (19.5 m) takes the far one, and falls back to the nearest
    pixel when nothing lies within the radius."""
    depth = np.zeros((20, 20), np.float32)
    depth[10, 11] = 2.0  # the edge of a nearer object
    depth[10, 7] = 20.0  # the tracked surface
    lut = DepthLookup.build(depth)
    q = np.array([[10.0, 10.0]])  # (u, v)
    uv, d, dist = lut.lookup(q)
    assert uv.tolist() == [[11, 10]] and d.tolist() == [2.0]
    uv, d, dist = lut.lookup_near_depth(q, np.array([19.5]), radius_px=4.0)
    assert uv.tolist() == [[7, 10]] and d.tolist() == [20.0] and dist.tolist() == [3.0]
    uv, d, dist = lut.lookup_near_depth(q, np.array([19.5]), radius_px=2.0)  # the far pixel is out of reach
    assert uv.tolist() == [[11, 10]] and d.tolist() == [2.0]
    far = lut.lookup_near_depth(np.array([[0.0, 0.0]]), np.array([19.5]), radius_px=2.0)
    assert far[0].tolist() == [[7, 10]] and far[2][0] > 2.0  # nothing within 2 px: lookup's answer and distance
    with pytest.raises(ValueError, match="expected"):
        lut.lookup_near_depth(q, np.array([1.0, 2.0]))
