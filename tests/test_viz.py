"""sct_viz: the scene description (known geometry) and the viser app in-process."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.geometry import box_corners_velo, boxes_cam_to_velo
from sct_core.synth.generate import kitti_calib
from sct_viz.scene import BOX_EDGES, TYPE_COLOURS, PixelDetail, frame_scene, gt_boxes, height_colours

from .conftest import SYNTH_SEQ


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_gt_box_edges_are_where_the_label_says() -> None:
    calib = kitti_calib()
    labels = kitti.Labels.from_boxes_cam(0, np.array([[1.0, 1.6, 12.0, 1.5, 1.7, 4.2, 0.3]]), ["Car"])
    boxes = gt_boxes(labels, calib)
    expected = box_corners_velo(boxes_cam_to_velo(labels.boxes_cam, calib.T_velo_cam))
    np.testing.assert_allclose(boxes.corners, expected)
    seg, col = boxes.segments()
    assert seg.shape == (len(BOX_EDGES), 2, 3)
    np.testing.assert_allclose(seg[0], expected[0, [0, 1]])  # first edge: front-left to front-right, bottom
    assert tuple(col[0, 0]) == TYPE_COLOURS["Car"]
    # 12 m ahead of the camera is about 12.3 m ahead of the LiDAR; the calibration tilts heights by ~0.6 deg.
    centre = expected[0].mean(axis=0)
    assert centre[0] == pytest.approx(12.0 + 0.27, abs=0.1) and centre[2] == pytest.approx(-0.08 - 1.6 + 0.75, abs=0.2)


def test_dontcare_has_no_3d_box() -> None:
    labels = kitti.Labels.from_boxes_cam(0, np.zeros((1, 7)) + [0, 0, 10, 1, 1, 1, 0], ["DontCare"])
    assert len(gt_boxes(labels, kitti_calib()).corners) == 0


def test_height_colours_run_blue_to_red() -> None:
    c = height_colours(np.array([[0, 0, -2.5], [0, 0, 1.5]], np.float32))
    assert c[0, 2] > c[0, 0] and c[1, 0] > c[1, 2]


def test_frame_scene_of_a_synthetic_frame(synth_root: Path) -> None:
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    fs = frame_scene(seq, 1)
    assert len(fs.points_velo) == len(seq.velodyne(1).points)
    assert len(fs.gt.corners) == int(np.sum(~seq.labels.at_frame(1).dontcare))
    assert fs.image is not None and fs.image.shape == (375, 1242, 3) and not fs.notes


def test_app_refuses_a_taken_port(synth_root: Path) -> None:
    from sct_viz.app import App, PortInUseError

    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    port = _free_port()
    app = App(seq, port=port)
    try:
        assert app.url == f"http://127.0.0.1:{port}" and app.sessions == {}
        with pytest.raises(PortInUseError, match=str(port)):
            App(seq, port=port)
    finally:
        app.stop()


def test_serve_unknown_sequence_lists_available(synth_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sct_viz.cli import run

    assert run(["serve", "--root", str(synth_root), "--seq", "0003", "--port", str(_free_port())]) == 2
    assert f"available: {SYNTH_SEQ}" in capsys.readouterr().err


def test_pixel_status_names_why_a_pixel_is_left_out() -> None:
    def status(positive: bool, ignored: bool, held: bool = False, short: bool = False) -> str:
        d = PixelDetail(0, (0, 0), True, 0.5, 0.5, [], [], [], [], positive, 2, ignored, held, short)
        return d.status

    assert status(True, False) == "U+"
    assert status(False, False) == "U-"
    assert status(False, True) == "U- ignored"
    assert status(False, False, held=True) == "U- held at 1"
    assert status(False, False, held=True, short=True) == "U- held at 1, one short face"
    assert status(True, False, held=True) == "U+ static"


def test_tp_fp_fn_sets_of_a_hand_built_frame() -> None:
    from sct_viz.scene import match_to_gt

    calib = kitti_calib()
    gt = kitti.Labels.from_boxes_cam(
        0, np.array([[0.0, 1.6, 10.0, 1.5, 1.7, 4.2, 0.0], [5.0, 1.6, 20.0, 1.5, 1.7, 4.2, 0.0]]), ["Car", "Car"]
    )
    pred_boxes = np.array(
        [
            [0.0, 1.6, 10.0, 1.5, 1.7, 4.2, 0.0],  # on GT 0: TP
            [0.1, 1.6, 10.1, 1.5, 1.7, 4.2, 0.0],  # a duplicate of GT 0 with a lower score: FP
            [-6.0, 1.6, 15.0, 1.5, 1.7, 4.2, 0.0],  # nothing there: FP
        ]
    )
    tp, iou, matched = match_to_gt(pred_boxes, np.array([0.9, 0.5, 0.8]), gt, calib.P2, 0.5, "bev")
    assert tp.tolist() == [True, False, False]
    assert matched.tolist() == [True, False]  # GT 1 is missed
    assert iou[0] == pytest.approx(1.0) and 0.5 < iou[1] < 1.0 and iou[2] == 0.0


def test_missing_labels_turn_the_gt_layer_off_with_a_note(synth_root: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (root / "training" / "label_02" / f"{SYNTH_SEQ}.txt").unlink()
    seq = kitti.KittiTracking(root).sequence(SYNTH_SEQ)
    fs = frame_scene(seq, 0)
    assert len(fs.gt) == 0 and any("no labels" in n and "label_02" in n for n in fs.notes)
    assert fs.image is not None and len(fs.points_velo) > 0


def _held_car_trace() -> tuple[dict, kitti.Calib]:
    """Trace arrays of a frame whose row 1 is the middle car of a parked row, held and boxed from every point of
    frame t (row 0 crops nothing), made with the synthetic data's calibration; and that calibration."""
    import torch

    from sct_core.pseudo_gt import PseudoGTConfig, pseudo_gt_frame

    from .scenes import parked_row_scene

    calib = kitti_calib()
    pts, _, _ = parked_row_scene(np.random.default_rng(9))  # camera frame
    K = 3
    middle = pts[1500:3000]
    positions = torch.tensor(np.stack([middle[np.abs(middle[:, 2] - 15.0) < 0.75]] * (K + 1)), dtype=torch.float32)
    centres_cam = np.array([[10.0, 0.8, 30.0], [-4.0, 0.8, 15.0]])
    centres_velo = centres_cam @ calib.T_velo_cam[:3, :3].T + calib.T_velo_cam[:3, 3]
    _, trace = pseudo_gt_frame(
        torch.tensor(centres_velo, dtype=torch.float32),
        torch.tensor([0.6, 0.6]),
        positions,
        torch.tensor(calib.T_cam_velo, dtype=torch.float32),
        PseudoGTConfig(K=K),
        dense=True,
        points_t=torch.tensor(pts, dtype=torch.float32),
    )
    assert trace is not None and trace.arrays["held"].tolist() == [False, True]
    return trace.arrays, calib


def test_pixel_detail_of_a_held_pixel_holds_its_static_crop_in_the_velo_frame() -> None:
    """The static crop of the held car is its frame-t points, in velo: about 15.3 m ahead and 4 m to the left of
    the LiDAR (camera x = -4 m, z = 15 m); the pixel beside it, not held, has none."""
    from sct_viz.scene import pixel_detail

    a, calib = _held_car_trace()
    d = pixel_detail(a, 1, calib.T_velo_cam)
    assert d.held and d.status == "U+ static" and d.static_points.shape == (1500, 3)
    cam = a["frame_points"][a["static_member_point"]]
    np.testing.assert_allclose(d.static_points, cam @ calib.T_velo_cam[:3, :3].T + calib.T_velo_cam[:3, 3], atol=1e-5)
    centre = d.static_points.mean(axis=0)
    assert centre[0] == pytest.approx(15.3, abs=0.2) and centre[1] == pytest.approx(4.0, abs=0.2)
    assert centre[2] == pytest.approx(-0.8 - 0.08, abs=0.3)  # 0.8 m below the camera (y down), which is 8 cm low
    assert pixel_detail(a, 0, calib.T_velo_cam).static_points.shape == (0, 3)


def test_pixel_detail_of_a_trace_without_the_static_crop_keys() -> None:
    """Traces written before frame_points and static_member_* still give a detail, with no static crop."""
    from sct_viz.scene import pixel_detail

    a, calib = _held_car_trace()
    older = {k: v for k, v in a.items() if k not in ("frame_points", "static_member_row", "static_member_point")}
    d = pixel_detail(older, 1, calib.T_velo_cam)
    assert d.held and d.static_points.shape == (0, 3)
    assert [len(s[0]) for s in d.tracked] == [len(s[0]) for s in pixel_detail(a, 1, calib.T_velo_cam).tracked]


class _Handle:
    def remove(self) -> None:
        pass


class _RecordingScene:
    """The part of viser's scene API the detail drawing calls, recording each point cloud by name."""

    def __init__(self) -> None:
        self.clouds: dict[str, tuple[np.ndarray, object]] = {}

    def add_point_cloud(self, name: str, points: np.ndarray, colors: object, **_kw: object) -> _Handle:
        self.clouds[name] = (np.asarray(points), colors)
        return _Handle()

    def add_line_segments(self, *_a: object, **_kw: object) -> _Handle:
        return _Handle()


def test_the_app_draws_a_held_pixels_static_crop_whatever_anchors_are_shown() -> None:
    """Session._detail draws the static crop as its own violet point cloud, with every anchor toggled off too, and
    names it in the pixel's text; a pixel without one draws none."""
    from types import SimpleNamespace

    from sct_viz.app import Session, ViewState
    from sct_viz.scene import STATIC_CROP_COLOUR, pixel_detail

    a, calib = _held_car_trace()
    session = Session.__new__(Session)  # the drawing alone: no server, no GUI
    session.client = SimpleNamespace(scene=_RecordingScene())
    session.pixel_md = SimpleNamespace(content="")
    for row, anchors in ((1, [True, True, True]), (1, [False, False, False]), (0, [True, True, True])):
        session.client.scene = _RecordingScene()
        d = pixel_detail(a, row, calib.T_velo_cam)
        session._detail(SimpleNamespace(detail=d), ViewState(anchors=anchors))  # type: ignore[arg-type]
        clouds = session.client.scene.clouds
        if row == 0:
            assert "/detail/static_crop" not in clouds and "static crop" not in session.pixel_md.content
            continue
        points, colour = clouds["/detail/static_crop"]
        np.testing.assert_allclose(points, d.static_points, atol=1e-5)
        assert (
            tuple(colour) == STATIC_CROP_COLOUR and "static crop (violet): the 1500 points" in session.pixel_md.content
        )
        assert any(k.startswith("/detail/q") for k in clouds) == anchors[2]
