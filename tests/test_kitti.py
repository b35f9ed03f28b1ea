"""Tests of sct_core.kitti: real KITTI sample files, round trips, the OxTS pose chain, bad input, datasets."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core import kitti
from sct_core.kitti import (
    Calib,
    KittiFormatError,
    KittiObject,
    KittiTracking,
    Labels,
    UnknownSequenceError,
)

TRACKING = "tracking/training"


def _rot_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), written out independently of the module."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _toy_calib() -> Calib:
    """A KITTI-like calibration: P2 of sequence 0000, axis swap velo -> cam with small offsets."""
    P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
    Tr = np.array([[0.0, -1, 0, -0.004], [0, 0, -1, -0.076], [1, 0, 0, -0.27]])
    Tr_imu = np.eye(4)
    Tr_imu[:3, 3] = [-0.81, 0.32, -0.80]
    return Calib(P={f"P{i}": P2 for i in range(4)}, R_rect=np.eye(3), Tr_velo_cam=Tr, Tr_imu_velo=Tr_imu)


def _labels(n: int = 5, with_score: bool = False, seed: int = 0) -> Labels:
    rng = np.random.default_rng(seed)
    low, high = [-20, 1, 5, 1.4, 1.5, 3, -np.pi], [20, 2, 60, 2, 2, 5, np.pi]  # x y z h w l ry
    boxes = rng.uniform(low, high, (n, 7))
    bbox = np.sort(rng.uniform(0, 1242, (n, 4)), axis=1).round(2)
    return Labels.from_boxes_cam(
        frame=np.arange(n) // 2,
        boxes_cam=boxes.round(6),
        type=np.array(["Car", "Pedestrian", "Cyclist", "Van", "DontCare"])[np.arange(n) % 5],
        score=rng.uniform(-2, 10, n).round(6) if with_score else None,
        track_id=np.arange(n),
        bbox=bbox,
        truncated=0,
        occluded=np.arange(n) % 4,
    )


def _assert_labels_equal(a: Labels, b: Labels, atol: float = 1e-6) -> None:
    assert len(a) == len(b)
    for name in ("frame", "track_id", "type", "occluded"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("truncated", "alpha", "bbox", "dims_hwl", "loc_cam", "rot_y", "score"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)


# ---------------------------------------------------------------------------------------- real KITTI files


def test_calib_both_key_spellings_identical(kitti_samples: Path) -> None:
    a = kitti.read_calib(kitti_samples / TRACKING / "calib/0000.txt")
    b = kitti.read_calib(kitti_samples / TRACKING / "calib_original_key_style/0000.txt")
    for name in ("P0", "P1", "P2", "P3"):
        np.testing.assert_array_equal(a.P[name], b.P[name])
    for name in ("R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.P2[0, 0] == 721.5377 and a.P2[0, 3] == 44.85728 and a.P2[2, 3] == 2.745884e-03
    np.testing.assert_array_equal(a.K, a.P2[:, :3])
    assert a.R_rect[0, 1] == 9.837760e-03 and a.R_rect[3, 3] == 1.0 and a.R_rect[:3, 3].tolist() == [0, 0, 0]
    assert a.Tr_velo_cam[2, 3] == -2.717806e-01 and a.Tr_imu_velo[0, 3] == -8.086759e-01


def test_calib_T_cam_velo_known_point(kitti_samples: Path) -> None:
    calib = kitti.read_calib(kitti_samples / TRACKING / "calib/0000.txt")
    # By hand: Tr_velo_cam @ (10, 0, 0, 1) = 10 * first column + translation = (0.071267684, 0.07170872,
    # 9.7268404); R_rect times that gives the rectified point.
    expected = np.array([-4.490799598244e-04, 2.938528278296e-02, 9.727321089214e00])
    np.testing.assert_allclose(calib.velo_to_cam(np.array([[10.0, 0.0, 0.0]]))[0], expected, atol=1e-12)
    np.testing.assert_allclose(calib.cam_to_velo(expected[None])[0], [10, 0, 0], atol=1e-9)
    np.testing.assert_allclose(calib.T_velo_cam @ calib.T_cam_velo, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(calib.T_cam_imu, calib.T_cam_velo @ calib.Tr_imu_velo)


def test_object_calib_and_project_backproject(kitti_samples: Path) -> None:
    calib = kitti.read_calib(kitti_samples / "object/training/calib/000000.txt")
    assert calib.P2[0, 0] == 7.070493e02 and calib.P2[1, 3] == -3.454157e-01
    points_cam = np.array([[1.0, 1.5, 10.0], [-5.0, 0.5, 30.0], [0.0, 0.0, 0.5], [2.0, 1.0, -4.0]])
    uv, depth = calib.project(points_cam)
    np.testing.assert_allclose(depth, points_cam[:, 2] + calib.P2[2, 3])
    # The first point by hand: u = (fx x + cx z + p4x) / d.
    assert uv[0, 0] == pytest.approx((707.0493 * 1 + 604.0814 * 10 + 45.75831) / (10 + 4.981016e-03))
    assert np.isnan(uv[3]).all()
    np.testing.assert_allclose(calib.backproject(uv[:3], depth[:3]), points_cam[:3], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-5, 5), st.floats(0.5, 80)), min_size=1, max_size=20))
def test_project_backproject_inverse(points: list[tuple[float, float, float]]) -> None:
    calib = _toy_calib()
    points_cam = np.array(points)
    uv, depth = calib.project(points_cam)
    np.testing.assert_allclose(calib.backproject(uv, depth), points_cam, atol=1e-8)


def test_label_02_real(kitti_samples: Path) -> None:
    labels = kitti.read_labels(kitti_samples / TRACKING / "label_02/0000.txt")
    assert len(labels) == 1089 and not labels.has_score
    counts = dict(zip(*np.unique(labels.type, return_counts=True), strict=True))
    assert counts == {"Car": 243, "Cyclist": 154, "DontCare": 378, "Pedestrian": 22, "Van": 292}
    assert labels.dontcare.sum() == 378
    assert np.all(labels.track_id[labels.dontcare] == -1)
    first_van = labels.select(2)
    assert first_van.type[0] == "Van" and first_van.track_id[0] == 0
    expected = [-4.552284, 1.858523, 13.410495, 2, 1.823255, 4.433886, -2.115488]
    np.testing.assert_allclose(first_van.boxes_cam[0], expected)
    np.testing.assert_allclose(first_van.bbox[0], [296.744956, 161.752147, 455.226042, 292.372804])
    assert len(labels.at_frame(0)) == 5 and labels.frame.max() == 153
    assert np.isnan(labels.score).all()


def test_object_scans_real(kitti_samples: Path) -> None:
    dataset = KittiObject(kitti_samples / "object")
    assert dataset.frames() == [0, 1, 2]
    for i in dataset.frames():
        scan = dataset.velodyne(i)
        assert scan.points.dtype == np.float32 and scan.points.shape[1] == 4
        assert 100_000 <= len(scan) <= 130_000 and scan.n_dropped == 0
        x, z = scan.points[:, 0], scan.points[:, 2]
        assert 60 < x.max() < 90 and x.min() < -30  # a full 360-degree sweep
        assert np.mean((z > -3) & (z < 3)) > 0.99
        assert 0 <= scan.points[:, 3].min() and scan.points[:, 3].max() <= 1
    image = dataset.image(0)
    bgr = cv2.imread(str(kitti_samples / "object/training/image_2/000000.png"))
    assert image.dtype == np.uint8 and image.shape == bgr.shape and image.shape[1] > 1200  # 1224 x 370 here
    np.testing.assert_array_equal(image[..., 0], bgr[..., 2])  # RGB order


def test_object_labels_real(kitti_samples: Path) -> None:
    labels = KittiObject(kitti_samples / "object").labels(1)
    assert len(labels) == 7 and labels.type[0] == "Truck" and np.all(labels.frame == 1)
    assert np.all(labels.track_id == -1) and not labels.has_score
    np.testing.assert_allclose(labels.boxes_cam[0], [0.47, 1.49, 69.44, 2.85, 2.63, 12.34, -1.56])
    single = kitti.read_object_labels(kitti_samples / "object/training/label_2/000000.txt")
    assert single.type.tolist() == ["Pedestrian"] and single.truncated[0] == 0 and single.occluded[0] == 0
    assert single.alpha[0] == pytest.approx(-0.20)


def test_ab3dmot_real(kitti_samples: Path) -> None:
    root = kitti_samples / "predictions/pointrcnn_ab3dmot_csv"
    cars = kitti.read_ab3dmot(root / "Car/0000.txt")
    assert len(cars) == 1054 and set(cars.type) == {"Car"} and cars.has_score
    assert (cars.score < 0).sum() == 165  # raw PointRCNN scores are kept, negatives included
    np.testing.assert_allclose(cars.boxes_cam[0], [-4.5720, 1.8435, 13.5308, 1.9605, 1.8137, 4.7549, -2.1125])
    np.testing.assert_allclose(cars.bbox[0], [298.3125, 165.1800, 458.2292, 293.4391])
    assert cars.score[0] == pytest.approx(8.2981) and cars.alpha[0] == pytest.approx(-1.7867)
    merged = kitti.read_ab3dmot_dir(root, 0)
    assert len(merged) == 1054 + 525 + 259
    assert set(merged.type) == {"Car", "Pedestrian", "Cyclist"}
    assert np.all(np.diff(merged.frame) >= 0)


# ---------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("with_score", [False, True])
def test_labels_round_trip(tmp_path: Path, with_score: bool) -> None:
    labels = _labels(n=12, with_score=with_score)
    path = tmp_path / "label_02/0003.txt"
    kitti.write_labels(path, labels)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == (18 if with_score else 17)
    back = kitti.read_labels(path)
    _assert_labels_equal(back, labels)
    assert back.has_score == with_score
    # KITTI's alpha: ry - arctan2(x, z).
    alpha = labels.rot_y - np.arctan2(labels.loc_cam[:, 0], labels.loc_cam[:, 2])
    np.testing.assert_allclose(np.cos(labels.alpha), np.cos(alpha))
    np.testing.assert_allclose(np.sin(labels.alpha), np.sin(alpha))
    assert np.all((labels.alpha >= -np.pi) & (labels.alpha < np.pi))


def test_labels_mixed_columns_and_helpers(tmp_path: Path) -> None:
    path = tmp_path / "mixed.txt"
    path.write_text(
        "0 1 Car 0 0 0.1 1 2 3 4 1.5 1.6 4.0 1 2 10 0.2\n\n"
        "1 2 Pedestrian 0 1 0.1 1 2 3 4 1.7 0.6 0.8 -1 2 8 0.3 -0.75\n"
    )
    labels = kitti.read_labels(path)
    assert len(labels) == 2 and labels.has_score
    assert np.isnan(labels.score[0]) and labels.score[1] == -0.75
    both = Labels.concat([labels, Labels.empty(), labels.at_frame(1)])
    assert len(both) == 3 and both.type.tolist() == ["Car", "Pedestrian", "Pedestrian"]
    assert len(Labels.concat([])) == 0 and Labels.empty().boxes_cam.shape == (0, 7)
    assert both.select(both.frame == 1).track_id.tolist() == [2, 2]
    obj = tmp_path / "label_2/000007.txt"
    kitti.write_object_labels(obj, labels)
    assert len(obj.read_text().splitlines()[0].split()) == 16
    relabelled = dataclasses.replace(labels, frame=np.full(2, 7), track_id=np.full(2, -1))
    _assert_labels_equal(kitti.read_object_labels(obj, frame=7), relabelled)


@pytest.mark.parametrize("style", ["tracking", "object"])
def test_calib_round_trip(tmp_path: Path, style: str, kitti_samples: Path) -> None:
    calib = kitti.read_calib(kitti_samples / TRACKING / "calib/0003.txt")
    path = tmp_path / f"{style}.txt"
    kitti.write_calib(path, calib, style=style)
    text = path.read_text()
    assert ("R0_rect:" in text) == (style == "object") and ("Tr_velo_cam " in text) == (style == "tracking")
    back = kitti.read_calib(path)
    for name in ("P0", "P1", "P2", "P3"):
        np.testing.assert_array_equal(back.P[name], calib.P[name])
    for name in ("R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calib, name))


@pytest.mark.parametrize("style", ["tracking", "object"])
def test_calib_round_trip_arbitrary_values(tmp_path: Path, style: str) -> None:
    rng = np.random.default_rng(3)
    calib = Calib(
        P={f"P{i}": rng.normal(size=(3, 4)) * 100 for i in range(4)},
        R_rect=rng.normal(size=(3, 3)),
        Tr_velo_cam=rng.normal(size=(3, 4)),
        Tr_imu_velo=rng.normal(size=(3, 4)),
    )
    kitti.write_calib(tmp_path / "c.txt", calib, style=style)
    back = kitti.read_calib(tmp_path / "c.txt")
    assert back.source == tmp_path / "c.txt"
    np.testing.assert_allclose(back.P2, calib.P2, rtol=1e-12)
    np.testing.assert_allclose(back.T_cam_imu, calib.T_cam_imu, rtol=1e-11)


def test_velodyne_round_trip(tmp_path: Path) -> None:
    points = np.random.default_rng(1).normal(size=(1000, 4)).astype(np.float32)
    path = tmp_path / "velodyne/0000/000000.bin"
    kitti.write_velodyne(path, points)
    assert path.stat().st_size == 16_000
    scan = kitti.read_velodyne(path)
    np.testing.assert_array_equal(scan.points, points)
    assert scan.n_dropped == 0 and scan.path == path and scan.points_velo.shape == (1000, 3)


def test_poses_round_trip(tmp_path: Path) -> None:
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3] = _rot_zyx(0.01, -0.02, 0.5)
    T[1:, :3, 3] = [[1.0, 2.0, 3.0], [-4.0, 0.5, 12.25]]
    kitti.write_poses(tmp_path / "poses/0000.txt", T)
    lines = (tmp_path / "poses/0000.txt").read_text().splitlines()
    assert len(lines) == 3 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(kitti.read_poses(tmp_path / "poses/0000.txt"), T, atol=1e-12)
    np.testing.assert_allclose(kitti.relative_pose(T, 1, 1), np.linalg.inv(T[1]) @ T[2])
    with pytest.raises(IndexError):
        kitti.relative_pose(T, 2, 1)


# ---------------------------------------------------------------------------------------- OxTS


def _drive(n: int = 100, dt: float = 0.1) -> np.ndarray:
    """T_w_imu (n, 4, 4) of a drive: accelerate, turn left and right, climb and descend, stop, go on."""
    t = np.arange(n) * dt
    speed = np.interp(np.arange(n), [0, 15, 40, 45, 60, 70, 99], [0, 12, 12, 0, 0, 9, 9])  # stop in 45..60
    yaw = np.cumsum(0.3 * np.sin(t / 1.5) * dt)
    yaw -= yaw[0]
    pitch = 0.06 * np.sin(t / 2.0)  # slopes of up to 6 %
    roll = 0.02 * np.sin(t / 1.3)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _rot_zyx(roll[i], pitch[i], yaw[i])
        if i:
            T[i, :3, 3] = T[i - 1, :3, 3] + T[i - 1, :3, :3] @ [speed[i - 1] * dt, 0, 0]
    return T


def _rotation_error_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    R = np.swapaxes(A[:, :3, :3], 1, 2) @ B[:, :3, :3]
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def test_oxts_round_trip_through_file(tmp_path: Path) -> None:
    T = _drive()
    assert np.ptp(T[:, 2, 3]) > 1.0 and np.ptp(np.arctan2(T[:, 1, 0], T[:, 0, 0])) > 0.5  # slopes and turns
    oxts = kitti.poses_to_oxts(T)
    assert oxts.shape == (100, 30)
    np.testing.assert_allclose(kitti.oxts_to_poses(oxts), T, atol=1e-7)  # in memory: 1e-7 m / rad
    kitti.write_oxts(tmp_path / "oxts/0000.txt", oxts)
    back = kitti.oxts_to_poses(kitti.read_oxts(tmp_path / "oxts/0000.txt"))
    assert np.abs(back[:, :3, 3] - T[:, :3, 3]).max() < 0.01
    assert _rotation_error_deg(back, T).max() < 0.01
    assert np.abs(back[:, :3, 3] - T[:, :3, 3]).max() < 1e-6  # in fact far better than 1 cm


def test_oxts_columns_sensible() -> None:
    oxts = kitti.poses_to_oxts(_drive(), lat0_deg=48.5, lon0_deg=9.0, alt0_m=300.0, yaw0_rad=1.0)
    assert oxts[0, 0] == pytest.approx(48.5, abs=1e-12) and oxts[0, 1] == pytest.approx(9.0, abs=1e-12)
    assert oxts[0, 2] == pytest.approx(300.0) and oxts[0, 5] == pytest.approx(1.0)
    col = {name: oxts[:, i] for i, name in enumerate(kitti.OXTS_COLUMNS)}
    assert np.all(np.abs(col["vf"][48:58]) < 1e-9)  # standing still
    # Central differences at frame t average the headings of t-1 and t: a small sideways part while turning.
    assert col["vf"][30] == pytest.approx(12.0, rel=0.01) and abs(col["vl"][30]) < 0.2
    assert col["vf"][94] == pytest.approx(9.0, rel=0.01) and abs(col["vl"][94]) < 0.02  # yaw rate ~ 0 here
    assert np.hypot(col["vn"], col["ve"])[30] == pytest.approx(12.0 * math.cos(0.06 * math.sin(1.5)), rel=0.02)
    assert col["az"][50] == pytest.approx(9.80665 * math.cos(0.06 * math.sin(2.5)), rel=1e-3)
    # Angular rates over [t, t+1]: the drive's yaw step from frame 50 to 51 is 0.3 sin(5.1 / 1.5) dt.
    assert col["wz"][50] == pytest.approx(0.3 * math.sin(5.1 / 1.5), rel=0.01)
    assert col["wu"][50] == pytest.approx(0.3 * math.sin(5.1 / 1.5), rel=0.01)
    np.testing.assert_array_equal(oxts[:, 23:], np.tile([0.1, 0.05, 4, 10, 4, 4, 4], (100, 1)))
    np.testing.assert_allclose(kitti.oxts_to_poses(oxts), _drive(), atol=1e-7)  # the heading yaw0 cancels


def test_mercator_by_hand() -> None:
    oxts = np.zeros((3, 30))
    oxts[:, 0] = [49.0, 49.0, 49.001]
    oxts[:, 1] = [8.4, 8.401, 8.4]
    oxts[:, 2] = [110.0, 110.0, 112.5]
    oxts[1, 5] = math.pi / 2  # heading north
    T = kitti.oxts_to_poses(oxts)
    s, er = math.cos(math.radians(49.0)), 6378137.0
    east = s * 0.001 * math.pi * er / 180  # 73.032 m
    north = s * er * (math.log(math.tan(math.radians(90 + 49.001) / 2)) - math.log(math.tan(math.radians(139) / 2)))
    assert east == pytest.approx(73.03216, abs=1e-4) and north == pytest.approx(111.3206, abs=1e-3)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], [east, 0, 0], atol=1e-6)
    np.testing.assert_allclose(T[2, :3, 3], [0, north, 2.5], atol=1e-6)
    np.testing.assert_allclose(T[1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # imu x now points north (+y)


def test_imu_to_camera_poses() -> None:
    calib = _toy_calib()
    T_w_imu = _drive(10)
    T_w_cam = kitti.imu_to_camera_poses(T_w_imu, calib)
    np.testing.assert_allclose(T_w_cam[3] @ calib.T_cam_imu, T_w_imu[3], atol=1e-12)
    # A point fixed in the world seen from camera t and t+k: T_t_tk maps the second view into the first.
    p_w = np.array([5.0, 2.0, 0.3, 1.0])
    p_t, p_tk = np.linalg.inv(T_w_cam[2]) @ p_w, np.linalg.inv(T_w_cam[6]) @ p_w
    np.testing.assert_allclose(kitti.relative_pose(T_w_cam, 2, 4) @ p_tk, p_t, atol=1e-9)


# ---------------------------------------------------------------------------------------- bad input


def test_velodyne_bad_size(tmp_path: Path) -> None:
    path = tmp_path / "000017.bin"
    path.write_bytes(b"\0" * 17)
    with pytest.raises(KittiFormatError, match=r"000017\.bin.*17 bytes"):
        kitti.read_velodyne(path)
    with pytest.raises(FileNotFoundError, match="nothere.bin"):
        kitti.read_velodyne(tmp_path / "nothere.bin")


def test_velodyne_nan_rows_dropped(tmp_path: Path) -> None:
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    points[[2, 7], [1, 3]] = [np.nan, np.inf]
    kitti.write_velodyne(tmp_path / "a.bin", points)
    scan = kitti.read_velodyne(tmp_path / "a.bin")
    assert scan.n_dropped == 2 and len(scan) == 8
    np.testing.assert_array_equal(scan.points, np.delete(points, [2, 7], axis=0))


def _calib_lines(tmp_path: Path) -> list[str]:
    """A tracking-style calib file's lines: P0..P3, R_rect, Tr_velo_cam, Tr_imu_velo."""
    kitti.write_calib(tmp_path / "good.txt", _toy_calib())
    return (tmp_path / "good.txt").read_text().splitlines()


def test_calib_missing_key(tmp_path: Path) -> None:
    path = tmp_path / "no_tr.txt"
    path.write_text("\n".join(line for line in _calib_lines(tmp_path) if not line.startswith("Tr_velo")))
    with pytest.raises(KittiFormatError, match=r"no_tr\.txt.*Tr_velo_cam"):
        kitti.read_calib(path)
    no_imu = tmp_path / "no_imu.txt"
    no_imu.write_text("\n".join(line for line in _calib_lines(tmp_path) if not line.startswith("Tr_imu")))
    with pytest.raises(KittiFormatError, match=r"no_imu\.txt.*Tr_imu_velo"):
        kitti.read_calib(no_imu)
    np.testing.assert_array_equal(kitti.read_calib(no_imu, require_imu=False).Tr_imu_velo, np.eye(4))


def test_calib_bad_values(tmp_path: Path) -> None:
    lines = _calib_lines(tmp_path)
    bad = tmp_path / "bad.txt"
    key, first, *rest = lines[4].split()
    assert key == "R_rect"
    bad.write_text("\n".join([*lines[:4], " ".join([key, first, "abc", *rest[1:]]), *lines[5:]]))
    with pytest.raises(KittiFormatError, match=r"bad\.txt:5: .*'abc'"):
        kitti.read_calib(bad)
    short = tmp_path / "short.txt"
    short.write_text("\n".join([*lines[:2], lines[2].rsplit(" ", 1)[0], *lines[3:]]))
    with pytest.raises(KittiFormatError, match=r"short\.txt:3: P2 has 11 values, expected 12"):
        kitti.read_calib(short)


def test_labels_bad_lines(tmp_path: Path) -> None:
    good = "0 1 Car 0 0 0.1 1 2 3 4 1.5 1.6 4.0 1 2 10 0.2"
    path = tmp_path / "ten.txt"
    path.write_text(good + "\n0 1 Car 0 0 0.1 1 2 3 4\n")
    with pytest.raises(KittiFormatError, match=r"ten\.txt:2: .*got 10.*'0 1 Car 0 0 0.1 1 2 3 4'"):
        kitti.read_labels(path)
    path = tmp_path / "word.txt"
    path.write_text(good + "\n\n" + good.replace("1.6", "wide") + "\n")
    with pytest.raises(KittiFormatError, match=r"word\.txt:3: non-numeric value 'wide'"):
        kitti.read_labels(path)
    path = tmp_path / "frame.txt"
    path.write_text(good.replace("0 1 Car", "x 1 Car", 1))
    with pytest.raises(KittiFormatError, match=r"frame\.txt:1:"):
        kitti.read_labels(path)
    path = tmp_path / "ab.txt"
    path.write_text("0,2,1,2,3,4,0.5,1,2,3,4,5,6,7\n")
    with pytest.raises(KittiFormatError, match=r"ab\.txt:1: expected 15 values, got 14"):
        kitti.read_ab3dmot(path)


def test_oxts_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "oxts.txt"
    kitti.write_oxts(path, kitti.poses_to_oxts(_drive(3)))
    lines = path.read_text().splitlines()
    lines[1] = lines[1].rsplit(" ", 1)[0]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(KittiFormatError, match=r"oxts\.txt:2: expected 30 OxTS values, got 29"):
        kitti.read_oxts(path)


# ---------------------------------------------------------------------------------------- datasets


def _make_tracking(root: Path, calib: Calib) -> Path:
    """Sequence 0002 with 4 velodyne frames, images for 0, 1, 3 (2 missing), calib, labels, poses."""
    split = root / "training"
    for t in range(4):
        kitti.write_velodyne(split / f"velodyne/0002/{t:06d}.bin", np.full((t + 1, 4), t, dtype=np.float32))
    (split / "image_02/0002").mkdir(parents=True)
    for t in (0, 1, 3):
        image = np.zeros((375, 1242, 3), np.uint8)
        image[..., 0] = 10 * t  # blue in OpenCV's BGR
        cv2.imwrite(str(split / f"image_02/0002/{t:06d}.png"), image)
    kitti.write_calib(split / "calib/0002.txt", calib)
    kitti.write_labels(split / "label_02/0002.txt", _labels(n=6))
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, 2, 3] = np.arange(4) * 1.5  # driving forward along cam z
    kitti.write_poses(split / "poses/0002.txt", T)
    return split


def test_tracking_sequence(tmp_path: Path) -> None:
    calib = _toy_calib()
    split = _make_tracking(tmp_path, calib)
    dataset = KittiTracking(tmp_path)
    assert dataset.split_dir == split and dataset.sequences() == ["0002"]
    seq = dataset.sequence(2)
    assert seq.name == "0002" and dataset.sequence("0002").name == "0002"
    assert seq.frames("velodyne") == [0, 1, 2, 3] and seq.frames("image_02") == [0, 1, 3]
    assert seq.num_frames == 4
    assert seq.missing_frames() == {"velodyne": [], "image_02": [2]}
    scan = seq.velodyne(3)
    assert len(scan) == 4 and np.all(scan.points == 3)
    image = seq.image(3)
    assert image.shape == (375, 1242, 3) and image[0, 0].tolist() == [0, 0, 30]  # RGB
    with pytest.raises(FileNotFoundError, match=r"image_02/0002/000002\.png"):
        seq.image(2)
    np.testing.assert_allclose(seq.calib.T_cam_velo, calib.T_cam_velo)
    assert seq.has_labels and seq.labels is not None and len(seq.labels) == 6
    assert seq.T_w_imu is None
    np.testing.assert_allclose(seq.T_t_tk(1, 2)[:3, 3], [0, 0, 3.0])
    summary = kitti.info(tmp_path)
    entry = json.loads(json.dumps(summary))["sequences"]["0002"]
    assert entry["frames"] == {"velodyne": 4, "image_02": 3, "label_frames": 3, "oxts": 0, "poses": 4}
    assert entry["missing_frames"]["image_02"] == [2] and entry["num_frames"] == 4
    assert entry["label_counts"] == {"Car": 2, "Cyclist": 1, "DontCare": 1, "Pedestrian": 1, "Van": 1}
    assert entry["num_tracks"] == 6
    assert kitti.info(tmp_path, seq="0002")["sequences"].keys() == {"0002"}


def test_tracking_sequence_from_oxts(tmp_path: Path) -> None:
    calib = _toy_calib()
    split = _make_tracking(tmp_path, calib)
    (split / "poses/0002.txt").unlink()
    seq = KittiTracking(tmp_path).sequence(2)
    with pytest.raises(FileNotFoundError, match=r"oxts/0002\.txt.*poses/0002\.txt"):
        _ = seq.T_w_cam
    T_w_imu = _drive(4)
    kitti.write_oxts(split / "oxts/0002.txt", kitti.poses_to_oxts(T_w_imu))
    seq = KittiTracking(tmp_path).sequence(2)
    np.testing.assert_allclose(seq.T_w_imu, T_w_imu, atol=1e-6)
    np.testing.assert_allclose(seq.T_w_cam, kitti.imu_to_camera_poses(seq.T_w_imu, calib))
    assert kitti.info(tmp_path)["sequences"]["0002"]["frames"]["oxts"] == 4


def test_unknown_sequence_and_missing_split(tmp_path: Path) -> None:
    _make_tracking(tmp_path, _toy_calib())
    with pytest.raises(UnknownSequenceError, match=r"'0007'.*available: 0002") as info:
        KittiTracking(tmp_path).sequence(7)
    assert isinstance(info.value, KeyError)
    with pytest.raises(FileNotFoundError, match="testing"):
        KittiTracking(tmp_path, split="testing")


def test_kitti_imports_no_other_stage() -> None:
    code = "import sys, sct_core.kitti; print(sorted(m for m in sys.modules if m.startswith('sct_core')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['sct_core', 'sct_core.kitti']"
