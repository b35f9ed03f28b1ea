"""benchmarks/detector_diagnostics.py against predictions whose answer is known: the GT boxes themselves."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from sct_core import kitti
from sct_core.bev import BevConfig, pillar_centres
from sct_core.evaluate import in_region
from sct_core.geometry import boxes_cam_to_velo, points_in_boxes_velo, se3_inverse
from sct_core.model import ModelConfig
from sct_core.pseudo_gt_job import gt_by_frame

from .conftest import SYNTH_SEQ

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _bench(name: str):
    """The script ``benchmarks/NAME.py`` as a module (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_perfect_moving_predictions_score_the_moving_ceiling(synth_root: Path, tmp_path: Path) -> None:
    """The boxes of the moving GT objects in the evaluation region as predictions: every moving vehicle is found at
    every IoU, no parked one is, and the mAP against all GT equals the ``moving`` ceiling."""
    seq = kitti.KittiTracking(synth_root, "training").sequence(SYNTH_SEQ)
    frames = gt_by_frame(seq, range(seq.num_frames))
    rows = [g.select(g.mobile & g.moving & in_region(g.labels)).labels for g in frames.values()]
    moving = kitti.Labels.concat(rows)
    if not len(moving):
        pytest.skip("the short synthetic sequence has no moving object")
    preds = tmp_path / "preds"
    preds.mkdir()
    kitti.write_labels(preds / f"{SYNTH_SEQ}.txt", dataclasses.replace(moving, score=np.ones(len(moving))))
    out = _bench("detector_diagnostics").diagnose(synth_root, [SYNTH_SEQ], preds)
    assert out["found_moving_at"]["0.7"] == 1.0 and out["found_static_at"]["0.1"] == 0.0
    # The breakdowns split the same vehicles: every moving one found in each bin that holds any, no parked one.
    for by in ("vehicles_by_range", "vehicles_by_occlusion", "vehicles_by_points"):
        bins = out[by]
        assert sum(b["n"] for b in bins["moving"].values()) <= out["n_moving"]["Vehicle"]
        assert {b["found"] for b in bins["moving"].values() if b["n"]} == {1.0}
        assert {b["found"] for b in bins["static"].values() if b["n"]} <= {0.0}
        assert all(b["found"] is None for b in bins["moving"].values() if not b["n"])
    for by in ("vehicles_by_range", "vehicles_by_points"):  # every vehicle falls in one of these bins
        assert sum(b["n"] for b in out[by]["moving"].values()) == out["n_moving"]["Vehicle"] > 0
    # Exact boxes score the same at every IoU; a moving pedestrian beside a static one (BEV IoU >= 0.1) has its
    # prediction left out of moving_only with the static one's, so that can be a little below 1. (A box of a moving
    # object beyond the region would be a false alarm by the protocol: here a car past 34 m, left out above.)
    assert len(set(out["moving_only"].values())) == 1 and out["moving_only"]["0.7"] >= 0.9
    assert out["all"]["0.5"] == out["ceiling"]["moving"] < 1.0
    # Perfect boxes of more of the GT never score less: the vehicles are a subset of all but the pedestrians.
    assert 0.0 < out["ceiling"]["vehicles"] <= out["ceiling"]["no_pedestrians"] < 1.0


def test_points_in_gt_counts_the_vehicle_and_not_the_road_under_it() -> None:
    """detector_diagnostics.points_in_gt: a car 15 m ahead (cam frame, bottom at y = 1.7): a point on its side and
    one on its roof count, one on the road under it (within the clearance), one beside it and one above it do not.
    The points are given in a velo frame turned and moved from the cam's, so the box is taken through T_cam_velo."""
    diag = _bench("detector_diagnostics")
    car = np.array([[2.0, 1.7, 15.0, 1.5, 1.8, 4.2, -np.pi / 2]])  # heading +z: 4.2 m along z, 1.8 m along x
    pts_cam = np.array(
        [
            [2.85, 1.0, 16.0],  # on its side
            [2.0, 0.25, 14.0],  # on its roof (top at y = 0.2)
            [2.0, 1.65, 15.0],  # road, 5 cm above the bottom face
            [3.1, 1.0, 15.0],  # beside it
            [2.0, 0.1, 15.0],  # above it
        ]
    )
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # velo (x fwd, z up) to cam
    T[:3, 3] = [0.1, -0.2, 0.3]
    pts_velo = (pts_cam - T[:3, 3]) @ T[:3, :3]  # the inverse transform, row vectors
    assert diag.points_in_gt(pts_velo, car, T).tolist() == [2]
    assert diag.points_in_gt(pts_velo[:1], car, T).tolist() == [1]
    assert diag.points_in_gt(pts_velo[2:], car, T).tolist() == [0]


def test_static_boxes_benchmark_scores_known_boxes() -> None:
    """benchmarks/static_boxes.py on a frame whose answer is known: of two held static cars, the one showing a
    4.2 m side is boxed from frame t (the other shows one short face: no box). Against its own box as GT: IoU 1,
    not turned; against that box turned a quarter: turned. A stored box the settings do not give is refused."""
    from sct_core.pseudo_gt import PseudoGTConfig, StaticConfig, pseudo_gt_frame

    from .scenes import rear_and_side_scene

    bench = _bench("static_boxes")
    K, positions, T_cam_velo, centres_velo = rear_and_side_scene()
    cfg = PseudoGTConfig(K=K, static=StaticConfig(confident=0.3, box=True))
    _, trace = pseudo_gt_frame(
        centres_velo,
        torch.full((2,), 0.6),
        positions,
        T_cam_velo,
        cfg,
        dense=True,
        meta={"frame": 0},
        points_t=positions[0],
    )
    boxes = trace.arrays["pgt_boxes_cam"].copy()
    assert len(boxes) == 1
    recs = bench.frame_rows(trace, kitti.Labels.from_boxes_cam(0, boxes, ["Car"]))
    assert len(recs) == 1 and recs[0]["iou"] == pytest.approx(1.0, abs=1e-4) and recs[0]["dyaw"] < 1e-4
    assert recs[0]["cls"] == "Vehicle"
    turned = boxes.copy()
    turned[0, 6] += np.pi / 2
    recs = bench.frame_rows(trace, kitti.Labels.from_boxes_cam(0, turned, ["Car"]))
    assert 0.0 < recs[0]["iou"] < 0.5 and recs[0]["dyaw"] == pytest.approx(np.pi / 2, abs=1e-4)
    out = bench.summarise(recs, n_held=2)
    assert out["n_held"] == 2 and out["n_boxed"] == 1 and out["turned"] == 1.0
    trace.arrays["pgt_boxes_cam"][0, 0] += 0.5
    with pytest.raises(ValueError, match="recomputed differ"):
        bench.frame_rows(trace, kitti.Labels.from_boxes_cam(0, boxes, ["Car"]))


class _FieldOf(torch.nn.Module):
    """A stand-in network whose output is a fixed raw image (the box field under test), whatever the scan."""

    def __init__(self, raw: torch.Tensor) -> None:
        super().__init__()
        self.cfg = ModelConfig.tiny()
        self.raw = raw

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.raw


def test_box_field_reach_is_one_for_the_exact_field_and_zero_for_pillars(synth_root: Path) -> None:
    """benchmarks/box_field.py on frame 0 with two known fields: every footprint pixel predicting its vehicle's GT
    box exactly (IoU 1, reach 1), and every pixel predicting a box at its own pillar (reach 0)."""
    bf = _bench("box_field")
    seq = kitti.KittiTracking(synth_root, "training").sequence(SYNTH_SEQ)
    bev_cfg = BevConfig()
    cfg = ModelConfig.tiny()
    lab = seq.labels
    sel = np.nonzero((lab.frame == 0) & np.isin(lab.type, ["Car", "Van"]))[0]
    if not len(sel):
        pytest.skip("frame 0 of the short synthetic sequence has no vehicle")
    gt = boxes_cam_to_velo(lab.select(sel).boxes_cam, se3_inverse(seq.calib.T_cam_velo))
    pillars = pillar_centres(bev_cfg).reshape(-1, 3).astype(np.float64)
    h, w = bev_cfg.output_size
    raw = np.zeros((h * w, 8))
    ref = np.asarray(cfg.reference_dims_lwh)
    for g in gt:
        flat = pillars.copy()
        flat[:, 2] = g[2]
        k = points_in_boxes_velo(flat, g[None])[0]
        raw[k, 0:3] = cfg.max_offset_m * np.arctanh((g[:3] - pillars[k]) / cfg.max_offset_m)
        raw[k, 3:6] = np.log(g[3:6] / ref)
        raw[k, 6] = g[6]
    exact = torch.tensor(raw.T.reshape(1, 8, h, w), dtype=torch.float32)
    rows = bf.field_rows(_FieldOf(exact), bev_cfg, seq, every=10**6, max_range_m=1e3)
    assert len(rows) > 0
    np.testing.assert_allclose(rows[:, 0], 1.0, atol=1e-3)  # IoU
    np.testing.assert_allclose(rows[:, 2], 1.0, atol=1e-3)  # reach
    at_pillars = exact.clone()
    at_pillars[:, 0:3] = 0.0
    rows0 = bf.field_rows(_FieldOf(at_pillars), bev_cfg, seq, every=10**6, max_range_m=1e3)
    assert len(rows0) == len(rows)
    np.testing.assert_allclose(rows0[:, 2], 0.0, atol=1e-6)
    assert np.median(rows0[rows0[:, 1] > 1.0, 0]) < 0.9  # off-centre boxes overlap their vehicle less
    summary = bf.summarise(rows)
    n = sum(b["n"] for part in ("moving", "parked") for b in summary[part]["by_distance_m"].values())
    assert n == sum(rows[:, 1] < bf.BINS_M[-1]) and summary["moving"]["n"] + summary["parked"]["n"] == len(rows)


def test_box_errors_signs_a_box_pushed_past_the_object_as_away_from_the_sensor() -> None:
    """benchmarks/box_errors.py: a car 20 m ahead heading away (its rear to the sensor) and one heading towards it,
    each predicted 0.5 m farther along its length, 0.2 m farther across and 0.3 m longer: both read along +0.5,
    across +0.2, d_length +0.3, whichever end they show; the cosine with the line of sight tells the ends apart."""
    errors = _bench("box_errors").signed_errors
    for ry, sign in ((-np.pi / 2, 1.0), (np.pi / 2, -1.0)):  # ry -pi/2: heading +z (away); +pi/2: towards
        gt = kitti.Labels.from_boxes_cam(0, np.array([[2.0, 1.7, 20.0, 1.5, 1.8, 4.2, ry]]), "Car")
        heading = np.array([np.cos(ry), -np.sin(ry)])  # in the cam x-z plane
        side = np.array([np.sin(ry), np.cos(ry)])
        # "Away" along the length is +z for both; across, away from the sensor is +x (the car sits at x = 2).
        shift = 0.5 * heading * sign + 0.2 * side * np.sign(side[0])
        box = gt.boxes_cam.copy()
        box[0, [0, 2]] += shift
        box[0, 5] += 0.3
        pred = kitti.Labels.from_boxes_cam(0, box, "Car", score=1.0)
        along, across, d_length, d_width, cos_sight = errors(gt, 0, pred, 0)
        assert along == pytest.approx(0.5) and across == pytest.approx(0.2)
        assert d_length == pytest.approx(0.3) and d_width == pytest.approx(0.0)
        assert np.sign(cos_sight) == sign


def test_box_errors_near_miss_names_the_part_of_the_box_that_keeps_it_below_half() -> None:
    """benchmarks/box_errors.py near_miss: a box 2 m off along a car's length reaches IoU 0.5 only with the GT's
    centre; one turned a quarter, only with the GT's yaw; a 2 m long one, only with the GT's extents."""
    near_miss = _bench("box_errors").near_miss
    gt = np.array([2.0, 1.7, 20.0, 1.5, 1.8, 4.2, -np.pi / 2])  # heading +z
    shifted, turned, short = gt.copy(), gt.copy(), gt.copy()
    shifted[2] += 2.0
    turned[6] += np.pi / 2
    short[5] = 1.6
    for box, fixes in ((shifted, [True, False, False]), (turned, [False, True, False]), (short, [False, False, True])):
        *ious, dist = near_miss(gt, box)
        assert [iou >= 0.5 for iou in ious] == fixes
        assert dist == pytest.approx(np.hypot(*(box[[0, 2]] - gt[[0, 2]])))


def test_track_survival_counts_the_points_inside_each_vehicle_and_those_tracked(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """benchmarks/track_survival.py: in_box keeps the points inside a rotated GT box (not those beside it or on
    the road under it); over the short synthetic sequence every group's tracked points are some of its points."""
    from sct_core.data import cache_dir
    from sct_core.prepare import PreparedSequence

    bench = _bench("track_survival")
    car = kitti.Labels.from_boxes_cam(0, np.array([[2.0, 1.7, 15.0, 1.5, 1.8, 4.2, -np.pi / 2]]), "Car")
    pts = np.array([[2.0, 1.0, 16.9], [2.0, 1.0, 17.3], [2.8, 0.5, 15.0], [3.1, 0.5, 15.0], [2.0, 1.65, 15.0]])
    assert bench.in_box(pts, car, 0).tolist() == [True, False, True, False, False]
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    seq = kitti.KittiTracking(synth_root, "training").sequence(SYNTH_SEQ)
    out = bench.survival(PreparedSequence(seq, cache_dir(synth_root) / "training" / SYNTH_SEQ, None), every=1)
    assert set(out) == set(bench.GROUPS)
    counted = [g for g in out.values() if g["points"]]
    assert counted and all(
        0 <= g["tracked"] <= g["points"] and g["share"] == round(g["tracked"] / g["points"], 3) for g in counted
    )
