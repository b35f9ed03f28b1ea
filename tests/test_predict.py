"""Inference decoding (peaks, rotated NMS, anchor types) and the predict -> evaluate commands end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sct_core.bev import BevConfig
from sct_core.model import CHANNELS, ModelConfig
from sct_core.predict import DecodeConfig, anchor_types, decode_boxes, nms_bev

from .conftest import SYNTH_SEQ


def test_nms_keeps_the_best_of_overlapping_boxes() -> None:
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0.0], [0.2, 0, 0, 4, 2, 1.5, 0.05], [10, 0, 0, 4, 2, 1.5, 0.0]])
    keep = nms_bev(boxes, np.array([0.5, 0.9, 0.3]), 0.25)
    assert keep.tolist() == [1, 2]
    assert nms_bev(boxes[:0], np.zeros(0), 0.25).size == 0


def test_decode_picks_confidence_peaks() -> None:
    cfg = ModelConfig.tiny()
    raw = torch.zeros(1, 8, 152, 152)
    raw[0, CHANNELS["kappa"]] = -6.0  # sigmoid ~ 0.0025 everywhere
    raw[0, CHANNELS["kappa"], 40, 70] = 3.0
    raw[0, CHANNELS["kappa"], 41, 70] = 2.0  # a neighbour, not a peak
    raw[0, CHANNELS["kappa"], 100, 20] = 1.0
    plain = DecodeConfig(score_threshold=0.5, vote_radius_m=0.0, support=False)  # the peaks' own confidences
    boxes, scores = decode_boxes(raw, cfg, BevConfig(), plain)
    assert len(boxes) == 2 and scores[0] == pytest.approx(1 / (1 + np.exp(-3.0)), rel=1e-5)
    assert scores[1] == pytest.approx(1 / (1 + np.exp(-1.0)), rel=1e-5)
    bev = BevConfig()
    # The untrained offset is 0: the box sits on the pillar centre of its pixel.
    dx = (bev.x_range_m[1] - bev.x_range_m[0]) / bev.size[0] * 4
    x40, x41 = bev.x_range_m[1] - (40 + 0.5) * dx, bev.x_range_m[1] - (41 + 0.5) * dx
    assert boxes[0, 0] == pytest.approx(x40, abs=1e-4)
    # With box voting the neighbour (above the threshold, one pillar away) pulls the first box by its weight.
    voted, _ = decode_boxes(raw, cfg, BevConfig(), dataclasses.replace(plain, vote_radius_m=1.0))
    k3, k2 = 1 / (1 + np.exp(-3.0)), 1 / (1 + np.exp(-2.0))
    assert voted[0, 0] == pytest.approx((k3 * x40 + k2 * x41) / (k3 + k2), abs=1e-4)
    np.testing.assert_allclose(voted[1], boxes[1], atol=1e-5)  # no other pixel near the second peak


def test_anchor_types_by_nearest_size() -> None:
    dims = np.array([[4.3, 1.8, 1.5], [0.5, 0.5, 1.7], [1.8, 0.6, 1.8]])
    assert anchor_types(dims, ModelConfig.tiny()) == ["Car", "Pedestrian", "Cyclist"]


def test_predict_then_evaluate(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sct_core.checkpoint import save_model
    from sct_core.cli import run
    from sct_core.model import SCTNet

    torch.manual_seed(0)
    model = SCTNet(ModelConfig.tiny())
    with torch.no_grad():  # a confident untrained model, so that boxes come out
        model.heads["kappa"].out.bias.fill_(2.0)
    ckpt = tmp_path / "model.pt"
    save_model(ckpt, model, model.cfg)
    out = tmp_path / "pred"
    assert (
        run(
            [
                "predict",
                "--checkpoint",
                str(ckpt),
                "--root",
                str(synth_root),
                "--seq",
                SYNTH_SEQ,
                "--out",
                str(out),
                "--score-threshold",
                "0.0",
            ]
        )
        == 0
    )
    text = (out / f"{SYNTH_SEQ}.txt").read_text().splitlines()
    assert text and all(len(line.split()) == 18 and line.split()[1] == "-1" for line in text)
    # --no-flip and --turns-deg reach the decoding: each changes the boxes; a turn out of range names the setting.
    argv = ["predict", "--checkpoint", str(ckpt), "--root", str(synth_root), "--seq", SYNTH_SEQ]
    argv += ["--score-threshold", "0.0", "--out"]
    files = {}
    for name, extra in (("one", ["--no-flip"]), ("turned", ["--turns-deg", "5", "-5"])):
        assert run([*argv, str(tmp_path / name), *extra]) == 0
        files[name] = (tmp_path / name / f"{SYNTH_SEQ}.txt").read_text().splitlines()
    assert len({tuple(text), tuple(files["one"]), tuple(files["turned"])}) == 3
    assert run([*argv, str(tmp_path / "bad"), "--turns-deg", "90"]) == 2
    assert "--turns-deg): each turn must be non-zero" in capsys.readouterr().err
    metrics = tmp_path / "m.json"
    assert (
        run(
            [
                "evaluate",
                "--root",
                str(synth_root),
                "--seqs",
                SYNTH_SEQ,
                "--predictions",
                str(out),
                "--out",
                str(metrics),
            ]
        )
        == 0
    )
    m = json.loads(metrics.read_text())
    assert set(m["tcr"]["bev"]) == {f"{t / 10:g}" for t in range(1, 8)} and m["n_frames"] == 3
    assert "| BEV | tcr |" in capsys.readouterr().out
    assert (
        run(
            [
                "predict",
                "--checkpoint",
                str(tmp_path / "none.pt"),
                "--root",
                str(synth_root),
                "--seq",
                SYNTH_SEQ,
                "--out",
                str(out),
            ]
        )
        == 2
    )


def test_box_voting_averages_the_voters_of_each_box() -> None:
    from sct_core.predict import vote_boxes

    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.1], [20.0, 5.0, -1.0, 0.8, 0.6, 1.7, 3.0]])
    voters = np.array(
        [
            [10.4, 0.2, -1.0, 4.4, 1.8, 1.5, 0.3],  # near box 0
            [9.8, -0.2, -1.0, 4.0, 2.0, 1.5, 0.1 - np.pi],  # near box 0, the same axis a half turn round
            [20.2, 5.0, -1.0, 1.0, 0.6, 1.7, 3.0],  # near box 1
            [15.0, 2.0, -1.0, 9.0, 9.0, 9.0, 0.0],  # near neither
        ]
    )
    weights = np.array([1.0, 3.0, 1.0, 5.0])
    out = vote_boxes(boxes, voters, weights, 1.0)
    np.testing.assert_allclose(out[0, :6], (1 * voters[0, :6] + 3 * voters[1, :6]) / 4)
    # Doubled-angle mean of 0.3 and 0.1 (weights 1, 3), in the half turn of the original yaw 0.1.
    expected = np.arctan2(np.sin(0.6) + 3 * np.sin(0.2), np.cos(0.6) + 3 * np.cos(0.2)) / 2
    assert out[0, 6] == pytest.approx(expected)
    np.testing.assert_allclose(out[1], voters[2])
    np.testing.assert_allclose(vote_boxes(boxes, voters[3:], weights[3:], 1.0), boxes)  # no voter near: unchanged


def test_box_support_counts_the_confidence_that_agrees_with_each_box_per_footprint_pixel() -> None:
    from sct_core.predict import box_support

    boxes = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0], [20.0, 5.0, -1.0, 0.5, 0.5, 1.7, 0.0]])
    voters = np.array(
        [[10.5, 0.5, 0, 0, 0, 0, 0]] * 40 + [[12.0, 0.0, 0, 0, 0, 0, 0]] * 7 + [[20.0, 5.0, 0, 0, 0, 0, 0]]
    )
    weights = np.full(len(voters), 0.5)
    # Footprints of 4 x 2 m and 0.5 x 0.5 m in 0.25 m^2 pixels: 32 and 1 (the floor).
    got = box_support(boxes, voters, weights, 1.0, 0.25)
    np.testing.assert_allclose(got, [40 * 0.5 / 32, 0.5])
    np.testing.assert_allclose(box_support(boxes, voters[:0], weights[:0], 1.0, 0.25), [0.0, 0.0])


def test_support_ranks_the_box_many_pixels_predict_over_a_lone_peak() -> None:
    """Two equal peaks: one in a 9 x 9 patch of confident pixels (their boxes agree: the offsets are 0 and the
    pixels lie within the vote radius), one alone. With support the lone one scores lower, and its score is the
    confidence times s / (1 + s)."""
    cfg = ModelConfig.tiny()
    raw = torch.zeros(1, 8, 152, 152)
    raw[0, CHANNELS["kappa"]] = -6.0
    r, c = torch.meshgrid(torch.arange(36, 45), torch.arange(66, 75), indexing="ij")
    raw[0, CHANNELS["kappa"], r, c] = 3.0 - 0.2 * ((r - 40).abs() + (c - 70).abs()).float()  # one peak, (40, 70)
    raw[0, CHANNELS["kappa"], 100, 20] = 3.0  # alone
    plain, s_plain = decode_boxes(
        raw, cfg, BevConfig(), DecodeConfig(score_threshold=0.5, vote_radius_m=0.0, support=False)
    )
    assert len(plain) == 2 and s_plain[0] == pytest.approx(s_plain[1])
    # Support is the default, and counts its own 1 m whether the boxes are voted or not.
    assert DecodeConfig().support
    _, s_unvoted = decode_boxes(raw, cfg, BevConfig(), DecodeConfig(score_threshold=0.5, vote_radius_m=0.0))
    boxes, scores = decode_boxes(
        raw, cfg, BevConfig(), DecodeConfig(score_threshold=0.5, vote_radius_m=1.0, support=True)
    )
    bev = BevConfig()
    px = bev.pixel_size_x_m * 4
    assert len(boxes) == 2 and scores[0] > scores[1]
    assert boxes[0, 0] == pytest.approx(bev.x_range_m[1] - 40.5 * px, abs=0.05)
    k = 1 / (1 + np.exp(-3.0))
    s_lone = k / max(boxes[1, 3] * boxes[1, 4] / (bev.pixel_size_x_m * bev.pixel_size_y_m * 16), 1.0)
    assert scores[1] == pytest.approx(k * s_lone / (1 + s_lone), rel=1e-5)
    np.testing.assert_allclose(s_unvoted, scores, rtol=1e-5)
    with pytest.raises(ValueError, match="support_radius_m"):
        DecodeConfig(support_radius_m=0.0)


# ----------------------------------------------------------------------------------------------------- refine
T_CAM_VELO = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""velo x forward, y left, z up -> camera x right, y down, z forward (KITTI's axes, no offset)."""


def _faces_seen(centre_cam: np.ndarray, length: float, width: float, height: float, faces: str) -> np.ndarray:
    """Points (camera frame) on the faces of a box whose length runs along camera z, ahead of the sensor: "s" the
    side facing the sensor, "r" the rear (the near end); a grid of about 0.1 m, the way a scan samples a car."""
    near_x = centre_cam[0] - np.sign(centre_cam[0]) * width / 2
    z0 = centre_cam[2] - length / 2
    ys = np.linspace(centre_cam[1] - height / 2, centre_cam[1] + height / 2, 16)
    xs = np.linspace(centre_cam[0] - width / 2, centre_cam[0] + width / 2, 19)
    pts = []
    if "s" in faces:
        pts += [(near_x, y, z) for z in np.linspace(z0, z0 + length, 43) for y in ys]
    if "r" in faces:
        pts += [(x, y, z0) for x in xs for y in ys]
    return np.array(pts)


def test_refine_fits_a_parked_car_that_the_network_placed_beside_it() -> None:
    """A car (4.2 x 1.8 x 1.5 m, its length along velo x) shows the sensor its side and rear. The network's box is
    0.6 m short of it along its length, 0.3 m to the road side, too narrow and turned 6 degrees; the refitted box
    is the car's, to a few centimetres. A box with no points about it stays as it was."""
    from sct_core.geometry import bev_iou_velo
    from sct_core.predict import refine_boxes

    car_cam = np.array([-3.5, 0.9, 15.0])  # velo (15, 3.5, -0.9): on the sensor's left
    pts = _faces_seen(car_cam, 4.2, 1.8, 1.5, "sr")
    gt = np.array([[15.0, 3.5, -0.9, 4.2, 1.8, 1.5, 0.0]])
    net = np.array([[14.4, 3.2, -0.9, 4.0, 1.5, 1.5, 0.1], [30.0, -5.0, -0.9, 4.5, 1.9, 1.6, 0.0]])
    assert bev_iou_velo(net[:1], gt)[0, 0] < 0.6
    boxes, refined = refine_boxes(net, pts, T_CAM_VELO)
    assert refined.tolist() == [True, False]
    assert bev_iou_velo(boxes[:1], gt)[0, 0] > 0.95
    np.testing.assert_allclose(boxes[0, :2], gt[0, :2], atol=0.05)
    np.testing.assert_allclose(boxes[1], net[1])
    # A fit the network's box barely overlaps is taken for another object: with min_iou above the overlap the box
    # stays the network's.
    overlap = bev_iou_velo(net[:1], boxes[:1])[0, 0]
    kept, refined = refine_boxes(net, pts, T_CAM_VELO, min_iou=overlap + 0.01)
    assert refined.tolist() == [False, False] and np.array_equal(kept, net)


def test_boxes_refitted_onto_one_car_are_kept_once() -> None:
    """Two peaks on one car whose network boxes overlap too little for the decode's NMS (BEV IoU 0.23) are both
    refitted to the car; the NMS after the refit keeps the higher-scored one. A box on a second car alongside,
    0.7 m from the first, stays."""
    from sct_core.geometry import bev_iou_velo
    from sct_core.predict import boxes_on_the_scan

    pts = np.vstack(
        [
            _faces_seen(np.array([-3.5, 0.9, 15.0]), 4.2, 1.8, 1.5, "sr"),  # velo (15, 3.5): the car
            _faces_seen(np.array([-1.0, 0.9, 15.0]), 4.2, 1.8, 1.5, "sr"),  # velo (15, 1): parked beside it
        ]
    )
    net = np.array(
        [
            [14.4, 3.2, -0.9, 4.0, 1.5, 1.5, 0.1],
            [16.5, 3.6, -0.9, 4.0, 1.5, 1.5, 0.0],
            [15.2, 1.1, -0.9, 4.0, 1.6, 1.5, 0.0],
        ]
    )
    scores = np.array([0.9, 0.6, 0.5])
    assert bev_iou_velo(net[:1], net[1:2])[0, 0] < DecodeConfig().nms_iou
    gt = np.array([[15.0, 3.5, -0.9, 4.2, 1.8, 1.5, 0.0], [15.0, 1.0, -0.9, 4.2, 1.8, 1.5, 0.0]])
    every, every_scores = boxes_on_the_scan(net, scores, pts, T_CAM_VELO, DecodeConfig(refit_nms_iou=1.0))
    assert every_scores.tolist() == scores.tolist()
    assert (bev_iou_velo(every, gt).max(axis=1) > 0.9).all()  # all three refitted, two of them onto one car
    boxes, kept = boxes_on_the_scan(net, scores, pts, T_CAM_VELO, DecodeConfig())
    assert kept.tolist() == [0.9, 0.5]
    np.testing.assert_allclose(boxes, every[[0, 2]])
    with pytest.raises(ValueError, match="refit_nms_iou"):
        DecodeConfig(refit_nms_iou=-0.1)


def test_refine_keeps_the_network_box_of_a_car_that_shows_one_short_face() -> None:
    """The rear alone (1.8 m) could be a car's rear or a side cut short: the fit cannot tell its length from it,
    so the network's box stays; the same car with its side in view is refitted."""
    from sct_core.predict import refine_boxes

    net = np.array([[14.4, 3.2, -0.9, 4.0, 1.5, 1.5, 0.1]])
    rear = _faces_seen(np.array([-3.5, 0.9, 15.0]), 4.2, 1.8, 1.5, "r")
    boxes, refined = refine_boxes(net, rear, T_CAM_VELO)
    assert refined.tolist() == [False] and np.array_equal(boxes, net)
    _, refined = refine_boxes(net, _faces_seen(np.array([-3.5, 0.9, 15.0]), 4.2, 1.8, 1.5, "sr"), T_CAM_VELO)
    assert refined.tolist() == [True]
    assert refine_boxes(net[:0], rear, T_CAM_VELO)[0].shape == (0, 7)


def test_long_boxes_take_a_truck_whole_and_leave_a_car_as_it_is() -> None:
    """A 10 m truck (2.5 m wide) showing its side and rear, boxed by the network as two cars along it, and a car
    parked 1 m ahead of it: the truck's first box becomes the truck and its second is dropped; the car, whose
    points all lie in its box, keeps its box. A limit below the truck's length, or a wall longer than any vehicle,
    leaves every box as it was."""
    from sct_core.geometry import bev_iou_velo
    from sct_core.predict import extend_boxes

    truck_cam = np.array([-4.0, 0.2, 18.0])  # velo (18, 4, -0.2), its length along velo x
    car_cam = np.array([-4.0, 0.9, 26.1])  # 1 m past the truck's front (23 m)
    pts = np.vstack([_faces_seen(truck_cam, 10.0, 2.5, 3.2, "sr"), _faces_seen(car_cam, 4.2, 1.8, 1.5, "s")])
    truck = np.array([[18.0, 4.0, -0.2, 10.0, 2.5, 3.2, 0.0]])
    net = np.array(
        [
            [15.3, 3.5, -0.9, 4.6, 1.9, 1.6, 0.0],  # the truck's rear half
            [26.1, 3.8, -0.9, 4.2, 1.8, 1.5, 0.0],  # the car
            [20.3, 3.5, -0.9, 4.6, 1.9, 1.6, 0.0],  # the truck's front half
        ]
    )
    assert bev_iou_velo(net[[0, 2]], truck).max() < 0.4
    boxes, extended, keep = extend_boxes(net, pts, T_CAM_VELO, (13.0, 3.2))
    assert extended.tolist() == [True, False, False] and keep.tolist() == [True, True, False]
    assert bev_iou_velo(boxes[:1], truck)[0, 0] > 0.9
    np.testing.assert_allclose(boxes[1], net[1])
    for limit in ((8.0, 3.2), (13.0, 2.0)):
        boxes, extended, keep = extend_boxes(net, pts, T_CAM_VELO, limit)
        assert not extended.any() and keep.all() and np.array_equal(boxes, net)
    wall = _faces_seen(np.array([-4.0, 0.2, 18.0]), 20.0, 0.2, 3.0, "s")
    boxes, extended, keep = extend_boxes(net[:1], wall, T_CAM_VELO, (13.0, 3.2))
    assert not extended.any() and np.array_equal(boxes, net[:1])
    assert extend_boxes(net[:0], pts, T_CAM_VELO, (13.0, 3.2))[0].shape == (0, 7)
    with pytest.raises(ValueError, match="long_lw_m"):
        DecodeConfig(long_lw_m=(13.0, 0.0))


def test_predict_cli_passes_no_long_boxes(tmp_path: Path, synth_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--no-long-boxes`` reaches DecodeConfig (the untrained model of test_predict_then_evaluate boxes no
    cluster longer than an anchor, so the files alone cannot show it)."""
    import sct_core.predict
    from sct_core.cli import run

    seen: list[DecodeConfig] = []

    def capture(checkpoint, root, seq, out, cfg, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(cfg)
        return Path(out) / f"{seq}.txt"

    monkeypatch.setattr(sct_core.predict, "run_predict", capture)
    argv = ["predict", "--checkpoint", str(tmp_path / "m.pt"), "--root", str(synth_root), "--seq", SYNTH_SEQ]
    assert run([*argv, "--out", str(tmp_path)]) == 0
    assert run([*argv, "--out", str(tmp_path), "--no-long-boxes"]) == 0
    assert [c.long_boxes for c in seen] == [True, False]


def test_refine_needs_the_scan_and_checks_its_gate() -> None:
    from sct_core import kitti
    from sct_core.predict import labels_from_output

    cfg = ModelConfig.tiny()
    raw = torch.zeros(1, 8, 152, 152)
    raw[0, CHANNELS["kappa"]] = -6.0
    raw[0, CHANNELS["kappa"], 40, 70] = 3.0
    P = np.hstack([np.eye(3), np.zeros((3, 1))])
    calib = kitti.Calib(P={f"P{i}": P for i in range(4)}, R_rect=np.eye(4), Tr_velo_cam=T_CAM_VELO)
    with pytest.raises(ValueError, match="points_cam"):
        labels_from_output(raw, cfg, calib, 0, BevConfig(), DecodeConfig(score_threshold=0.5))
    plain = labels_from_output(raw, cfg, calib, 0, BevConfig(), DecodeConfig(score_threshold=0.5, refine=False))
    assert len(plain) == 1
    with pytest.raises(ValueError, match="refine_iou"):
        DecodeConfig(refine_iou=1.5)


def test_mean_of_looks_averages_each_channel_as_it_is_read() -> None:
    from sct_core.model import mean_of_looks

    a = torch.zeros(1, 8, 2, 3)
    b = torch.zeros(1, 8, 2, 3)
    a[0, CHANNELS["offset"]], b[0, CHANNELS["offset"]] = 0.2, -0.6
    a[0, CHANNELS["dims"]], b[0, CHANNELS["dims"]] = np.log(4.0), np.log(1.0)
    a[0, CHANNELS["kappa"]], b[0, CHANNELS["kappa"]] = 4.0, -4.0
    a[0, CHANNELS["yaw"]] = torch.tensor([[0.1, 0.1, 3.0], [7.0, -1.5, 0.0]])
    b[0, CHANNELS["yaw"]] = torch.tensor([[0.3, 0.1 + np.pi, -3.0], [7.2 - 2 * np.pi, 1.5, 0.0]])
    both = torch.ones(2, 2, 3)
    m = mean_of_looks(torch.cat([a, b]), both)
    assert m.shape == (1, 8, 2, 3)
    assert torch.allclose(m[0, CHANNELS["offset"]], torch.tensor(-0.2))
    assert torch.allclose(m[0, CHANNELS["dims"]].exp(), torch.tensor(2.0))  # the geometric mean of 4 and 1
    assert torch.allclose(torch.sigmoid(m[0, CHANNELS["kappa"]]), torch.tensor(0.5), atol=1e-6)
    # The yaw as an axis, on the branch of a's own: a box turned by pi is the same box, and 3.0 and -3.0 are
    # 0.28 rad apart across pi, not 6 rad; +-1.5 are 0.14 rad apart across +-pi/2 (the mean is 1.5 + 0.07 - pi
    # or, on a's branch, -1.5 - 0.07).
    want = torch.tensor([[0.2, 0.1, 3.0 + (2 * np.pi - 6.0) / 2], [7.1, -1.5 - (np.pi - 3.0) / 2, 0.0]])
    assert torch.allclose(m[0, CHANNELS["yaw"].start], want, atol=1e-5)
    assert torch.allclose(mean_of_looks(torch.cat([a, a]), both), a, atol=1e-5)
    # A look weighted 0 at a pixel is left out there.
    only_a = both.clone()
    only_a[1, 0, 0] = 0.0
    m = mean_of_looks(torch.cat([a, b]), only_a)
    assert torch.allclose(m[0, :, 0, 0], a[0, :, 0, 0], atol=1e-5)
    assert torch.allclose(m[0, CHANNELS["offset"], 1, 1], torch.tensor(-0.2))


def test_unturn_raw_reads_a_turned_scene_back_in_the_scan_frame() -> None:
    """A box image of one car at P (yaw 0.3) as the network would give it for the scan turned by 10 degrees (the
    car at R P, yaw 0.3 + 10 deg, every pixel near it pointing there) reads back as the car at P, yaw 0.3."""
    from sct_core.bev import pillar_centres
    from sct_core.model import boxes_velo_from, decode, unturn_raw

    cfg, bev_cfg = ModelConfig.tiny(), BevConfig()
    th = np.radians(10.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    car = np.array([20.0, 4.0])
    centres = pillar_centres(bev_cfg)[..., :2]  # (h, w, 2) velo
    delta = rot @ car - centres  # each pixel of the turned image points to the turned car
    m = cfg.max_offset_m
    raw = torch.zeros(1, 8, *bev_cfg.output_size)
    near = np.linalg.norm(delta, axis=-1) < 2.5
    raw[0, 0:2] = torch.from_numpy(m * np.arctanh(np.clip(delta / m, -0.999, 0.999))).permute(2, 0, 1)
    raw[0, CHANNELS["yaw"]] = 0.3 + th
    back, valid = unturn_raw(raw, 10.0, cfg, bev_cfg)
    boxes = boxes_velo_from(decode(back, cfg, bev_cfg))[0].numpy()  # (h, w, 7)
    # The pixels about P in the scan's frame (those whose turned centre is near the turned car).
    about = np.linalg.norm(centres - car, axis=-1) < 2.0
    assert about.sum() > 20 and valid.numpy()[about].all() and near.any()
    np.testing.assert_allclose(boxes[about][:, :2], np.broadcast_to(car, (about.sum(), 2)), atol=0.05)
    np.testing.assert_allclose(boxes[about][:, 6], 0.3, atol=1e-5)
    # Far ahead at the grid's sides the turned centres leave the grid: those pixels hold nothing.
    assert not valid.numpy().all() and valid.numpy().mean() > 0.8


def test_the_looks_decode_their_mean_and_the_flip_mirrors_exactly(synth_root: Path) -> None:
    """``network_output`` with the flip is the mean of the outputs for the image and for its mirror, whether it runs
    both or is handed the first; the boxes the shipped model gives a mirrored scan are the mirrored boxes of the
    scan (one pass alone would not mirror exactly: the network is not). The turned looks keep every confident box
    where the flip alone puts it."""
    from sct_core import kitti
    from sct_core.bev import encode_bev
    from sct_core.checkpoint import load_model
    from sct_core.model import decode, mean_of_looks, mirror_y_raw, unturn_raw
    from sct_core.predict import network_output

    net, _ = load_model(Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt")
    bev_cfg = BevConfig()
    scan = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ).velodyne(0).points
    mirrored_scan = scan * np.array([1.0, -1.0, 1.0, 1.0], np.float32)
    bev = torch.from_numpy(encode_bev(scan, bev_cfg))[None]
    flip, single = DecodeConfig(), DecodeConfig(flip=False)
    with torch.no_grad():
        one, mirror = net(bev), net(bev.flip(-1))
        out = network_output(net, scan, bev_cfg, flip)
        handed = network_output(net, scan, bev_cfg, flip, bev=bev, raw=one)
        of_mirror = network_output(net, mirrored_scan, bev_cfg, flip)
        assert torch.equal(network_output(net, scan, bev_cfg, single), one)
        turned = network_output(net, scan, bev_cfg, dataclasses.replace(flip, turns_deg=(5.0, -5.0)))
    assert torch.allclose(out, mean_of_looks(torch.cat([one, mirror_y_raw(mirror)]), torch.ones(2, 152, 152)))
    assert torch.allclose(handed, out, atol=1e-5)
    assert not torch.allclose(out, one, atol=1e-3)  # the mirror is a second look, not the same one
    cfg = DecodeConfig(score_threshold=0.05, refine=False)

    def mirror_gap(raw: torch.Tensor, raw_of_mirror: torch.Tensor, c: DecodeConfig) -> float:
        """Largest difference between the boxes decoded for the mirrored scan and the scan's boxes mirrored."""
        boxes, scores = decode_boxes(raw, net.cfg, bev_cfg, c)
        boxes_m, scores_m = decode_boxes(raw_of_mirror, net.cfg, bev_cfg, c)
        assert len(boxes) > 5
        if len(boxes_m) != len(boxes):
            return np.inf
        expect = boxes.copy()
        expect[:, 1] *= -1.0
        expect[:, 6] *= -1.0
        # Boxes of (nearly) equal score may come in either order: pair each with the mirrored box nearest it.
        pair = np.linalg.norm(expect[:, None, :2] - boxes_m[None, :, :2], axis=-1).argmin(axis=1)
        if sorted(pair.tolist()) != list(range(len(boxes))):
            return np.inf
        diff = boxes_m[pair] - expect
        diff[:, 6] = np.remainder(diff[:, 6] + np.pi / 2, np.pi) - np.pi / 2  # an axis: the same box turned by pi
        return max(float(np.abs(diff).max()), float(np.abs(scores_m[pair] - scores).max()))

    for c in (dataclasses.replace(cfg, support=False, vote_radius_m=0.0), cfg):
        assert mirror_gap(out, of_mirror, c) < 1e-3
    assert mirror_gap(one, mirror, cfg) > 1e-2
    # Turned by 5 degrees, a car 20 m away moves 1.7 m. The shipped model, shown the turned scan, predicts the same
    # centres once its output is read back, where both looks are confident (a turn read back the wrong way would
    # not); and the mean of the looks is what the turned looks decode to.
    c, s = np.cos(np.radians(5.0)), np.sin(np.radians(5.0))
    turned_scan = scan.copy()
    turned_scan[:, 0], turned_scan[:, 1] = c * scan[:, 0] - s * scan[:, 1], s * scan[:, 0] + c * scan[:, 1]
    with torch.no_grad():
        of_turned = net(torch.from_numpy(encode_bev(turned_scan, bev_cfg))[None])
    gaps = {}
    for deg in (5.0, -5.0):
        back, valid = unturn_raw(of_turned, deg, net.cfg, bev_cfg)
        a, b = decode(one, net.cfg, bev_cfg), decode(back, net.cfg, bev_cfg)
        sure = (a["kappa"][0] > 0.5) & (b["kappa"][0] > 0.5) & valid
        gaps[deg] = float((a["centre_velo"][0][sure] - b["centre_velo"][0][sure])[:, :2].norm(dim=-1).median())
        if deg > 0:
            assert sure.sum() > 30
    assert gaps[5.0] < 0.5 < 1.5 < gaps[-5.0], gaps  # on 0010 frame 0: 0.33 m against 2.34 m
    assert not torch.allclose(turned, out, atol=1e-3)


def test_the_looks_check_their_settings() -> None:
    from sct_core.model import SCTNet
    from sct_core.predict import network_output

    net = SCTNet(ModelConfig.tiny()).eval()
    lopsided = BevConfig(y_range_m=(-20.0, 16.0))
    scan = np.random.default_rng(0).uniform([0, -15, -2, 0], [40, 15, 1, 1], (2000, 4)).astype(np.float32)
    with pytest.raises(ValueError, match=r"symmetric in y.*-20.0, 16.0.*--no-flip"):
        network_output(net, scan, lopsided, DecodeConfig())
    with torch.no_grad():
        assert network_output(net, scan, lopsided, DecodeConfig(flip=False)).shape == (1, 8, 152, 152)
    for bad in (0.0, 50.0, float("nan")):
        with pytest.raises(ValueError, match="turns_deg"):
            DecodeConfig(turns_deg=(5.0, bad))


def test_the_viewer_shows_the_boxes_sct_core_predict_writes(synth_root: Path, tmp_path: Path) -> None:
    """The viewer runs a checkpoint on each frame it shows (no predictions folder): its boxes are those of
    ``sct-core predict`` with the default decoding (the test-time flip, support, refit), to the file's rounding."""
    from sct_core import kitti
    from sct_core.data import cache_dir
    from sct_core.predict import run_predict
    from sct_core.prepare import PreparedSequence
    from sct_viz.sources import Sources

    asset = Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt"
    written = kitti.read_labels(run_predict(asset, synth_root, SYNTH_SEQ, tmp_path, progress=False))
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    src = Sources(seq, PreparedSequence(seq, cache_dir(synth_root) / "training" / SYNTH_SEQ), checkpoint=asset)
    assert src.predict_online
    for t in seq.frames("velodyne")[:2]:
        shown, want = src.frame_predictions(t), written.at_frame(t)
        assert shown is not None and len(shown) == len(want) > 0
        np.testing.assert_allclose(shown.boxes_cam, want.boxes_cam, atol=2e-6)
        np.testing.assert_allclose(shown.score, want.score, atol=2e-6)


def test_predict_has_one_option_per_decode_setting_with_its_help(capsys: pytest.CaptureFixture[str]) -> None:
    """`sct-core predict`'s decoding options are DecodeConfig's fields, named as the fields are, each with the
    field's docstring as its help (test_predict_cli_passes_no_long_boxes: what they set reaches run_predict)."""
    import dataclasses

    from sct_core.cli import run

    with pytest.raises(SystemExit):
        run(["predict", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(DecodeConfig):
        option = "--" + f.name.replace("_", "-")
        assert option in text, option
    assert "Smallest confidence kept, in [0, 1]." in text and "--vote-radius " not in text
