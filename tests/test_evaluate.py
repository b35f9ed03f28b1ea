"""Tests of sct_core.evaluate: hand-built frames of known AP, reference cross-checks, real KITTI files, bad input."""

from __future__ import annotations

import ast
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core import evaluate, geometry
from sct_core.evaluate import (
    THRESHOLDS,
    EvalConfig,
    average_precision,
    evaluate_frames,
    evaluate_sequences,
    filter_gt,
    filter_predictions,
    load_predictions,
    markdown_table,
    match_greedy,
    run_evaluate,
)
from sct_core.kitti import Calib, KittiFormatError, Labels, write_calib, write_labels, write_object_labels

# P2 of KITTI tracking sequence 0000.
P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
KEYS = [f"{t:g}" for t in THRESHOLDS]
SEQ = "0000"


def box(x: float = 0.0, z: float = 15.0, l: float = 4.0, w: float = 1.6, h: float = 1.5, ry: float = 0.0, y=1.6):
    """One boxes_cam row x, y (bottom), z, h, w, l, ry."""
    return [x, y, z, h, w, l, ry]


def table(boxes: list, types: str | list[str] = "Car", scores: list[float] | None = None, frame: int = 0) -> Labels:
    if not boxes:
        return Labels.empty()
    return Labels.from_boxes_cam(frame, np.array(boxes, float).reshape(-1, 7), types, score=scores)


def run(gt_frames: list[Labels], pred_frames: list[Labels], cfg: EvalConfig | None = None) -> dict:
    """evaluate_frames over frames 0..len-1 of one sequence."""
    cfg = cfg or EvalConfig()
    gt = {(SEQ, i): g for i, g in enumerate(gt_frames)}
    pred = {(SEQ, i): p for i, p in enumerate(pred_frames)}
    return evaluate_frames(gt, pred, {SEQ: P2}, cfg)


def all_equal(metrics: dict, protocol: str, kind: str, value: float) -> bool:
    return all(metrics[protocol][kind][k] == value for k in KEYS)


# ---------------------------------------------------------------------------------------- known AP


def test_one_perfect_box_scores_one_everywhere() -> None:
    m = run([table([box()])], [table([box()], scores=[0.8])])
    for protocol in ("tcr", "pooled"):
        for kind in ("bev", "2d"):
            assert all_equal(m, protocol, kind, 1.0), (protocol, kind, m[protocol][kind])
    assert m["per_class_bev"]["Vehicle"] == dict.fromkeys(KEYS, 1.0)
    assert m["per_class_2d"]["Vehicle"] == dict.fromkeys(KEYS, 1.0)
    assert m["per_class_bev"]["Pedestrian"] == dict.fromkeys(KEYS)  # no GT: None, not NaN
    assert m["n_frames"] == 1 and m["n_predictions"] == 1
    assert m["n_gt"] == {"total": 1, "Vehicle": 1, "Pedestrian": 0, "Cyclist": 0}
    json.dumps(m, allow_nan=False)


def test_duplicate_with_lower_score_keeps_ap_one() -> None:
    # TP at rank 1 (precision 1, recall 1), then the duplicate as FP at recall 1: the envelope keeps 1.0.
    assert average_precision(np.array([0.9, 0.5]), np.array([True, False]), 1) == 1.0
    m = run([table([box()])], [table([box(), box()], scores=[0.9, 0.5])])
    for protocol in ("tcr", "pooled"):
        for kind in ("bev", "2d"):
            assert all_equal(m, protocol, kind, 1.0)


def test_false_positive_ranked_first_halves_ap() -> None:
    # FP at rank 1, TP at rank 2: recall 1 reached at precision 1/2.
    assert average_precision(np.array([0.9, 0.5]), np.array([False, True]), 1) == 0.5
    fp = box(x=-8.0, z=25.0)
    m = run([table([box()])], [table([fp, box()], scores=[0.9, 0.5])])
    for protocol in ("tcr", "pooled"):
        for kind in ("bev", "2d"):
            assert all_equal(m, protocol, kind, 0.5)


def test_one_of_two_found_gives_half() -> None:
    m = run([table([box(x=-5.0), box(x=5.0, z=20.0)])], [table([box(x=-5.0)], scores=[1.0])])
    for protocol in ("tcr", "pooled"):
        for kind in ("bev", "2d"):
            assert all_equal(m, protocol, kind, 0.5)


def test_frame_without_gt_scores_zero_in_tcr_and_adds_fps_to_pooled() -> None:
    a_gt, a_pred = table([box()]), table([box()], scores=[0.9])
    b_pred_low = table([box(x=-6.0, z=20.0)], scores=[0.5])
    m = run([a_gt, Labels.empty()], [a_pred, b_pred_low])
    assert all_equal(m, "tcr", "bev", 0.5) and all_equal(m, "tcr", "2d", 0.5)  # (1 + 0) / 2
    assert all_equal(m, "pooled", "bev", 1.0)  # the FP comes after full recall
    assert m["n_frames_without_gt"] == 1 and m["n_predictions"] == 2
    b_pred_high = table([box(x=-6.0, z=20.0)], scores=[0.95])
    m = run([a_gt, Labels.empty()], [a_pred, b_pred_high])
    assert all_equal(m, "pooled", "bev", 0.5) and all_equal(m, "tcr", "bev", 0.5)
    # Neither GT nor predictions: still a frame, still 0 in tcr.
    m = run([a_gt, Labels.empty()], [a_pred, Labels.empty()])
    assert all_equal(m, "tcr", "bev", 0.5) and all_equal(m, "pooled", "bev", 1.0)


def test_frame_with_gt_but_no_predictions_scores_zero() -> None:
    m = run([table([box()]), table([box(x=3.0, z=12.0)])], [table([box()], scores=[0.9]), Labels.empty()])
    assert all_equal(m, "tcr", "bev", 0.5) and all_equal(m, "tcr", "2d", 0.5)
    assert all_equal(m, "pooled", "bev", 0.5)  # recall stops at 1/2
    assert m["n_frames_without_predictions"] == 1
    # A frame missing from pred_by_frame is a frame without predictions.
    gt = {(SEQ, 0): table([box()]), (SEQ, 1): table([box(x=3.0, z=12.0)])}
    m2 = evaluate_frames(gt, {(SEQ, 0): table([box()], scores=[0.9])}, {SEQ: P2})
    assert m2["tcr"] == m["tcr"] and m2["pooled"] == m["pooled"]


@pytest.mark.parametrize("ry", [0.0, 0.7, -2.5])
def test_bev_iou_one_third_is_tp_at_0_3_and_fp_at_0_4(ry: float) -> None:
    # A 2 m long box moved 1 m along its length: overlap 1 x w over a union of 3 x w.
    gt = box(l=2.0, w=1.6, ry=ry)
    pred = box(x=np.cos(ry), z=15.0 - np.sin(ry), l=2.0, w=1.6, ry=ry)
    assert geometry.bev_iou_cam(np.array([pred]), np.array([gt]))[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    m = run([table([gt])], [table([pred], scores=[0.7])])
    expected = {k: (1.0 if float(k) <= 0.3 else 0.0) for k in KEYS}
    assert m["tcr"]["bev"] == expected and m["pooled"]["bev"] == expected
    assert m["per_class_bev"]["Vehicle"] == expected


def test_gt_filter_region_and_types() -> None:
    boxes = [
        box(z=15.0),  # kept
        box(z=40.0),  # too far
        box(z=34.0),  # on the far edge: kept (inclusive)
        box(x=-16.0, z=20.0),  # on the left edge: kept
        box(x=17.0, z=20.0),  # outside
        box(y=4.6, h=1.2),  # centre y = 4.0: kept
        box(y=4.8, h=1.2),  # centre y = 4.2: outside
        box(y=0.5, h=1.2),  # centre y = -0.1: outside (above the camera region)
        box(z=10.0),  # DontCare
        box(z=12.0),  # Misc
        box(z=14.0),  # Tram: kept
    ]
    types = ["Car"] * 8 + ["DontCare", "Misc", "Tram"]
    kept = filter_gt(table(boxes, types))
    np.testing.assert_array_equal(kept.loc_cam[:, 2], [15.0, 34.0, 20.0, 15.0, 14.0])
    m = run([table(boxes, types)], [table([box(z=15.0)], scores=[1.0])])
    assert m["n_gt"]["total"] == 5 and m["n_gt"]["Vehicle"] == 5
    assert all_equal(m, "pooled", "bev", 0.2)


def test_prediction_filter_drops_boxes_behind_or_outside_the_image() -> None:
    preds = table(
        [box(), box(z=-5.0), box(x=30.0, z=10.0), box(y=-30.0, z=10.0), box(l=0.0)],
        scores=[0.5, 0.9, 0.9, 0.9, 0.9],
    )
    kept = filter_predictions(preds, P2)
    assert len(kept) == 1 and kept.loc_cam[0, 2] == 15.0
    m = run([table([box()])], [preds])
    assert m["n_predictions"] == 1
    assert all_equal(m, "pooled", "bev", 1.0)  # the dropped high-score boxes are not FPs
    # A smaller image moves the image border: the same centre is now outside.
    assert len(filter_predictions(preds, P2, image_size=(600, 375))) == 0


def test_pred_region_drops_boxes_the_region_cannot_score() -> None:
    # A car 38 m ahead is in the image but beyond the region (Z <= 34 m): a false alarm by TCR's rule.
    far = box(z=38.0)
    assert len(filter_predictions(table([far], scores=[0.9]), P2)) == 1
    assert len(filter_predictions(table([far], scores=[0.9]), P2, EvalConfig(pred_region=True))) == 0
    gt, preds = [table([box()])], [table([far, box()], scores=[0.9, 0.5])]
    assert all_equal(run(gt, preds), "tcr", "bev", 0.5)
    m = run(gt, preds, EvalConfig(pred_region=True))
    assert all_equal(m, "tcr", "bev", 1.0) and m["n_predictions"] == 1 and m["settings"]["pred_region"] is True


def test_per_class_accuracy_known_values() -> None:
    ped_l = 0.8
    gt = table(
        [box(), box(x=-6.0, z=20.0), box(x=4.0, z=10.0, l=ped_l, w=0.6, h=1.7), box(x=-3.0, z=28.0, l=1.8, w=0.6)],
        ["Car", "Van", "Pedestrian", "Cyclist"],
    )
    preds = table(
        [box(), box(x=4.0 + ped_l / 2, z=10.0, l=ped_l, w=0.6, h=1.7), box(x=9.0, z=30.0)],  # car, ped at 1/3, FP
        scores=[0.9, 0.8, 0.7],
    )
    m = run([gt], [preds])
    assert m["per_class_bev"]["Vehicle"] == dict.fromkeys(KEYS, 0.5)  # the Car, not the Van
    assert m["per_class_bev"]["Pedestrian"] == {k: (1.0 if float(k) <= 0.3 else 0.0) for k in KEYS}
    assert m["per_class_bev"]["Cyclist"] == dict.fromkeys(KEYS, 0.0)
    assert m["n_gt"] == {"total": 4, "Vehicle": 2, "Pedestrian": 1, "Cyclist": 1}


def test_per_class_uses_each_predictions_highest_iou_gt_only() -> None:
    # The prediction equals GT 0 and overlaps GT 1 (a cyclist) by IoU 0.5 / 3.5 = 1/7 > 0.1, yet GT 1 is not
    # "found": the prediction's highest-IoU GT is GT 0.
    gt = table([box(l=2.0), box(x=1.5, l=2.0)], ["Car", "Cyclist"])
    m = run([gt], [table([box(l=2.0)], scores=[1.0])])
    assert geometry.bev_iou_cam(np.array([box(l=2.0)]), np.array([box(x=1.5, l=2.0)]))[0, 0] == pytest.approx(1 / 7)
    assert m["per_class_bev"]["Vehicle"] == dict.fromkeys(KEYS, 1.0)
    assert m["per_class_bev"]["Cyclist"] == dict.fromkeys(KEYS, 0.0)


def test_2d_uses_projected_corners_for_gt_not_the_label_bbox() -> None:
    gt = table([box()])
    gt = dataclasses.replace(gt, bbox=np.array([[0.0, 0.0, 10.0, 10.0]]))  # a wrong label bbox
    m = run([gt], [table([box()], scores=[1.0])])
    assert all_equal(m, "tcr", "2d", 1.0)


# ---------------------------------------------------------------------------------------- references


def naive_greedy(scores: np.ndarray, iou: np.ndarray, threshold: float) -> np.ndarray:
    """TCR's compute_matches written as a plain loop (stable score order, lowest GT index on IoU ties)."""
    matched = np.full(len(scores), -1)
    taken: set[int] = set()
    for i in sorted(range(len(scores)), key=lambda k: -scores[k]):
        options = [(iou[i, j], -j) for j in range(iou.shape[1]) if j not in taken]
        if options:
            value, neg_j = max(options)
            if value >= threshold - 1e-9:
                matched[i] = -neg_j
                taken.add(-neg_j)
    return matched


def naive_ap(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """VOC all-point AP with the padded-recall formulation of TCR's compute_ap."""
    if n_gt == 0 or len(scores) == 0:
        return 0.0
    order = sorted(range(len(scores)), key=lambda k: -scores[k])
    hits = np.array([tp[k] for k in order], float)
    precision = np.concatenate([[0], np.cumsum(hits) / np.arange(1, len(hits) + 1), [0]])
    recall = np.concatenate([[0], np.cumsum(hits) / n_gt, [1]])
    for i in range(len(precision) - 2, -1, -1):
        precision[i] = max(precision[i], precision[i + 1])
    idx = np.flatnonzero(recall[:-1] != recall[1:]) + 1
    return float(np.sum((recall[idx] - recall[idx - 1]) * precision[idx]))


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(0, 8),
    m=st.integers(0, 6),
    seed=st.integers(0, 10_000),
    threshold=st.sampled_from([0.1, 0.3, 0.5, 0.7]),
)
def test_match_greedy_equals_sequential_reference(n: int, m: int, seed: int, threshold: float) -> None:
    rng = np.random.default_rng(seed)
    iou = np.round(rng.random((n, m)) * (rng.random((n, m)) < 0.6), 1)  # rounding makes ties
    scores = np.round(rng.random(n), 1)
    tp, matched = match_greedy(scores, iou, threshold)
    np.testing.assert_array_equal(matched, naive_greedy(scores, iou, threshold))
    np.testing.assert_array_equal(tp, matched >= 0)
    assert len(set(matched[matched >= 0])) == int(tp.sum())  # one GT per prediction at most


@settings(max_examples=200, deadline=None)
@given(n=st.integers(0, 30), seed=st.integers(0, 10_000), extra_gt=st.integers(0, 5))
def test_average_precision_equals_voc_reference(n: int, seed: int, extra_gt: int) -> None:
    rng = np.random.default_rng(seed)
    scores, tp = np.round(rng.normal(size=n), 1), rng.random(n) < 0.5
    n_gt = int(tp.sum()) + extra_gt
    assert average_precision(scores, tp, n_gt) == pytest.approx(naive_ap(scores, tp, n_gt), abs=1e-12)


def test_average_precision_rejects_more_tps_than_gt() -> None:
    with pytest.raises(ValueError, match="n_gt"):
        average_precision(np.array([1.0, 0.5]), np.array([True, True]), 1)


def random_frames(seed: int, n_frames: int = 12) -> tuple[dict, dict]:
    """Frames of noisy copies of GT boxes (some duplicated, some missing) plus random false positives."""
    rng = np.random.default_rng(seed)
    types = np.array(["Car", "Van", "Pedestrian", "Cyclist", "Truck", "DontCare"])
    gt, pred = {}, {}
    for f in range(n_frames):
        n = int(rng.integers(0, 8))
        g = np.c_[
            rng.uniform(-18, 18, n),
            rng.uniform(1.0, 2.5, n),
            rng.uniform(1, 38, n),
            rng.uniform(1.4, 3.0, n),
            rng.uniform(0.5, 2.5, n),
            rng.uniform(0.5, 6.0, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
        copies = g[rng.random(n) < 0.8]
        copies = np.r_[copies, copies[rng.random(len(copies)) < 0.3]]  # duplicates
        copies = copies + rng.normal(0, [0.4, 0.1, 0.4, 0.1, 0.1, 0.3, 0.2], copies.shape)
        k = int(rng.integers(0, 6))
        fps = np.c_[
            rng.uniform(-20, 20, k),
            np.full(k, 1.6),
            rng.uniform(-3, 50, k),
            np.full(k, 1.5),
            rng.uniform(0.5, 2.0, k),
            rng.uniform(0.5, 5.0, k),
            rng.uniform(-np.pi, np.pi, k),
        ]
        p = np.r_[copies, fps]
        gt[(SEQ, f)] = Labels.from_boxes_cam(f, g, types[rng.integers(0, len(types), n)])
        pred[(SEQ, f)] = Labels.from_boxes_cam(f, p, "Car", score=np.round(rng.random(len(p)), 2))
    return gt, pred


def reference_metrics(gt: dict, pred: dict, cfg: EvalConfig) -> dict:
    """The protocol frame by frame with the public geometry API, the naive greedy and the VOC reference."""
    tcr = {(k, t): [] for k in ("bev", "2d") for t in cfg.thresholds}
    pooled = {(k, t): ([], []) for k in ("bev", "2d") for t in cfg.thresholds}
    found = {k: [] for k in ("bev", "2d")}
    types = []
    n_gt_total = 0
    for key in gt:
        g = filter_gt(gt[key], cfg)
        p = filter_predictions(pred[key], P2, cfg)
        types += list(g.type)
        n_gt_total += len(g)
        ious = {
            "bev": geometry.bev_iou_cam(p.boxes_cam, g.boxes_cam),
            "2d": geometry.iou2d(
                geometry.boxes_cam_to_image(p.boxes_cam, P2)[0], geometry.boxes_cam_to_image(g.boxes_cam, P2)[0]
            ),
        }
        for k, iou in ious.items():
            best = np.zeros(len(g))
            if len(g):
                for i in range(len(p)):
                    j = int(np.argmax(iou[i]))
                    best[j] = max(best[j], iou[i, j])
            found[k] += list(best)
            for t in cfg.thresholds:
                tp = naive_greedy(p.score, iou, t) >= 0 if len(g) else np.zeros(len(p), bool)
                tcr[k, t].append(naive_ap(p.score, tp, len(g)))
                pooled[k, t][0].extend(p.score)
                pooled[k, t][1].extend(tp)
    out = {"tcr": {}, "pooled": {}, "per_class_bev": {}, "per_class_2d": {}}
    for k in ("bev", "2d"):
        out["tcr"][k] = {f"{t:g}": float(np.mean(tcr[k, t])) for t in cfg.thresholds}
        out["pooled"][k] = {
            f"{t:g}": naive_ap(np.array(pooled[k, t][0]), np.array(pooled[k, t][1]), n_gt_total) for t in cfg.thresholds
        }
        for name, members in evaluate.CLASS_GROUPS.items():
            mask = np.isin(types, members)
            values = np.array(found[k])[mask]
            out[f"per_class_{k}"][name] = {
                f"{t:g}": (float(np.mean(values >= t - 1e-9)) if mask.any() else None) for t in cfg.thresholds
            }
    return out


def assert_metrics_close(a: dict, b: dict) -> None:
    for section in ("tcr", "pooled"):
        for k in ("bev", "2d"):
            for t, value in b[section][k].items():
                assert a[section][k][t] == pytest.approx(value, abs=1e-12), (section, k, t)
    for section in ("per_class_bev", "per_class_2d"):
        assert a[section] == b[section], section


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_evaluate_frames_equals_frame_by_frame_reference(seed: int) -> None:
    gt, pred = random_frames(seed)
    cfg = EvalConfig()
    assert_metrics_close(evaluate_frames(gt, pred, {SEQ: P2}, cfg), reference_metrics(gt, pred, cfg))


def test_chunked_path_agrees(monkeypatch: pytest.MonkeyPatch) -> None:
    gt, pred = random_frames(5, n_frames=20)
    cfg = EvalConfig(thresholds=(0.15, 0.25, 0.5))
    whole = evaluate_frames(gt, pred, {SEQ: P2}, cfg)
    monkeypatch.setattr(evaluate, "_CHUNK_ENTRIES", 40)  # a few frames per chunk
    chunked = evaluate_frames(gt, pred, {SEQ: P2}, cfg)
    assert_metrics_close(chunked, whole)
    assert_metrics_close(whole, reference_metrics(gt, pred, cfg))


def test_bev_iou_pairs_equal_geometry() -> None:
    rng = np.random.default_rng(3)
    a = np.c_[rng.uniform(-3, 3, (200, 2)), rng.uniform(0.3, 5, (200, 2)), rng.uniform(-np.pi, np.pi, 200)]
    b = np.c_[rng.uniform(-3, 3, (200, 2)), rng.uniform(0.3, 5, (200, 2)), rng.uniform(-np.pi, np.pi, 200)]
    expected = np.diag(geometry.bev_iou(a, b))
    np.testing.assert_allclose(geometry.bev_iou_pairs(a, b), expected, atol=1e-12)


def test_each_sequence_uses_its_own_p2() -> None:
    P2_other = P2.copy()
    P2_other[0, 3] += 1000.0 * 15.0  # moves a centre at 15 m depth 1000 px right: out of the image
    gt = {("0000", 0): table([box()]), ("0001", 0): table([box()])}
    pred = {("0000", 0): table([box()], scores=[1.0]), ("0001", 0): table([box()], scores=[1.0])}
    m = evaluate_frames(gt, pred, {"0000": P2, "0001": P2_other})
    assert m["n_frames"] == 2 and m["n_predictions"] == 1  # sequence 0001's prediction projects outside
    assert all_equal(m, "tcr", "bev", 0.5) and all_equal(m, "pooled", "bev", 0.5)
    with pytest.raises(KeyError, match="0001"):
        evaluate_frames(gt, pred, {"0000": P2})


# ---------------------------------------------------------------------------------------- real KITTI files

REAL_SEQS = [f"{i:04d}" for i in range(10)]
KITTI_SAMPLES = Path(__file__).resolve().parents[1].parent / "shared/data/kitti_samples"


@pytest.fixture(scope="module")
def real_metrics() -> tuple[dict, dict]:
    if not (KITTI_SAMPLES / "predictions/pointrcnn_ab3dmot_csv").is_dir():
        pytest.skip(f"real KITTI samples with PointRCNN detections not found under {KITTI_SAMPLES}")
    args = (KITTI_SAMPLES / "tracking", REAL_SEQS, KITTI_SAMPLES / "predictions/pointrcnn_ab3dmot_csv", "ab3dmot")
    return evaluate_sequences(*args), evaluate_sequences(*args)


def test_real_pointrcnn_detections_are_plausible(real_metrics: tuple[dict, dict]) -> None:
    m, again = real_metrics
    assert m == again  # deterministic
    # Measured (PointRCNN via AB3DMOT, sequences 0000-0009, frames 0..N-2): pooled BEV 0.809 .. 0.772,
    # 2D 0.821 .. 0.796; tcr BEV 0.586 .. 0.549 (a third of the frames have no GT in the region and score 0).
    assert 0.7 < m["pooled"]["bev"]["0.5"] < 0.9 and 0.7 < m["pooled"]["2d"]["0.5"] < 0.9
    assert 0.45 < m["tcr"]["bev"]["0.5"] < 0.7 and 0.45 < m["tcr"]["2d"]["0.5"] < 0.7
    assert m["pooled"]["bev"]["0.7"] > 0.65  # a supervised detector keeps its AP at high IoU
    for protocol in ("tcr", "pooled"):
        for kind in ("bev", "2d"):
            values = [m[protocol][kind][k] for k in KEYS]
            assert all(a >= b for a, b in zip(values, values[1:], strict=False)), (protocol, kind, values)
    # Frames without GT score 0 in tcr, so tcr cannot exceed the share of frames with GT.
    assert m["tcr"]["bev"]["0.1"] <= 1 - m["n_frames_without_gt"] / m["n_frames"] + 1e-12
    assert 0.8 < m["per_class_bev"]["Vehicle"]["0.5"] < 0.97
    assert 0.5 < m["per_class_bev"]["Pedestrian"]["0.5"] < 0.9 and 0.7 < m["per_class_bev"]["Cyclist"]["0.5"] < 1
    assert m["n_frames"] == sum(m["settings"]["sequences"][s]["n_frames"] - 1 for s in REAL_SEQS) == 3842
    assert m["n_gt"]["total"] == 9043 and m["n_predictions"] == 31557
    curve = m["pr_curves"]["pooled"]["bev"]["0.5"]
    assert 2 <= len(curve["precision"]) == len(curve["recall"]) <= 200
    assert curve["recall"] == sorted(curve["recall"])
    json.dumps(m, allow_nan=False)


def test_real_partial_image_folder_does_not_shorten_a_sequence(real_metrics: tuple[dict, dict]) -> None:
    # Sequence 0001 has 3 images (frames 10, 15, 20) but labels up to frame 446.
    assert real_metrics[0]["settings"]["sequences"]["0001"]["n_frames"] == 447


# ---------------------------------------------------------------------------------------- files


def _calib() -> Calib:
    Tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]])
    return Calib(P={f"P{i}": P2 for i in range(4)}, R_rect=np.eye(3), Tr_velo_cam=Tr)


@pytest.fixture
def tiny_root(tmp_path: Path) -> tuple[Path, Labels, Labels]:
    """root/training/{label_02,calib}/0000.txt with 5 frames (0..3 evaluated); predictions built to match."""
    gt = Labels.concat([table([box(), box(x=5.0, z=20.0)], frame=f) for f in range(5)])
    gt = dataclasses.replace(gt, track_id=np.arange(len(gt)) % 2)
    # Frames 0-1: both boxes found; frames 2-3: only the first; frame 4 (never evaluated): a FP.
    preds = Labels.concat(
        [table([box(), box(x=5.0, z=20.0)], scores=[0.9, 0.8], frame=f) for f in range(2)]
        + [table([box()], scores=[0.7], frame=f) for f in (2, 3)]
        + [table([box(x=-9.0, z=30.0)], scores=[0.99], frame=4)]
    )
    write_labels(tmp_path / "kitti/training/label_02/0000.txt", gt)
    write_calib(tmp_path / "kitti/training/calib/0000.txt", _calib())
    write_labels(tmp_path / "pred_results/0000.txt", preds)
    for f in range(5):
        write_object_labels(tmp_path / f"pred_frames/0000/{f:06d}.txt", preds.at_frame(f))
    rows = []
    for i in range(len(preds)):
        x, y, z = preds.loc_cam[i]
        h, w, l = preds.dims_hwl[i]
        rows.append(f"{preds.frame[i]},2,0,0,10,10,{preds.score[i]},{h},{w},{l},{x},{y},{z},{preds.rot_y[i]},0\n")
    (tmp_path / "pred_ab3dmot/Car").mkdir(parents=True)
    (tmp_path / "pred_ab3dmot/Car/0000.txt").write_text("".join(rows))
    return tmp_path, gt, preds


def test_evaluate_sequences_reads_all_prediction_layouts(tiny_root: tuple[Path, Labels, Labels]) -> None:
    root, _, _ = tiny_root
    results = [
        evaluate_sequences(root / "kitti", ["0"], root / "pred_results", "kitti"),
        evaluate_sequences(root / "kitti", [0], root / "pred_frames", "kitti"),
        evaluate_sequences(root / "kitti", ["0000"], root / "pred_ab3dmot", "ab3dmot"),
    ]
    for m in results:
        assert m["n_frames"] == 4 and m["n_gt"]["total"] == 8 and m["n_predictions"] == 6
        assert m["tcr"]["bev"]["0.5"] == pytest.approx((1 + 1 + 0.5 + 0.5) / 4)
        assert m["pooled"]["bev"]["0.5"] == pytest.approx(6 / 8)  # 6 TPs ranked before any FP
        assert m["settings"]["sequences"]["0000"]["n_frames_source"].startswith("label_02")
    assert results[0]["tcr"] == results[1]["tcr"] == results[2]["tcr"]
    # A given frame count wins: 3 frames -> frames 0, 1 only.
    m = evaluate_sequences(root / "kitti", ["0000"], root / "pred_results", n_frames={"0000": 3})
    assert m["n_frames"] == 2 and m["tcr"]["bev"]["0.5"] == 1.0


def test_run_evaluate_writes_metrics_json_atomically(tiny_root: tuple[Path, Labels, Labels]) -> None:
    root, _, _ = tiny_root
    out = root / "out/metrics.json"
    m = run_evaluate(root / "kitti", "0000", root / "pred_results", "kitti", "pooled", out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(m))
    assert sorted(p.name for p in out.parent.iterdir()) == ["metrics.json"]  # no temporary file left
    assert m["settings"]["protocol"] == "pooled" and m["settings"]["format"] == "kitti"
    for key in ("tcr", "pooled", "per_class_bev", "per_class_2d", "n_frames", "n_gt", "n_predictions", "pr_curves"):
        assert key in m
    table_md = markdown_table(m, "pooled")
    lines = table_md.splitlines()
    assert lines[0].startswith("| Eval. | Protocol | 0.1 |") and lines[0].endswith("0.7 |")
    assert lines[2].startswith("| BEV | pooled |") and lines[4].startswith("| BEV | tcr |")
    assert "| Vehicle | BEV |" in table_md and "| Pedestrian | 2D | n/a |" in table_md
    assert markdown_table(m).splitlines()[2].startswith("| BEV | tcr | 0.750 |")
    with pytest.raises(ValueError, match="protocol"):
        run_evaluate(root / "kitti", "0000", root / "pred_results", "kitti", "voc", out)


def test_image_size_from_png_header(tiny_root: tuple[Path, Labels, Labels]) -> None:
    root, _, _ = tiny_root
    import cv2

    (root / "kitti/training/image_02/0000").mkdir(parents=True)
    cv2.imwrite(str(root / "kitti/training/image_02/0000/000000.png"), np.zeros((200, 640, 3), np.uint8))
    m = evaluate_sequences(root / "kitti", ["0000"], root / "pred_results")
    assert m["settings"]["sequences"]["0000"]["image_size"] == [640, 200]
    assert m["settings"]["sequences"]["0000"]["n_frames"] == 5  # one image never shortens the labels' count


# ---------------------------------------------------------------------------------------- bad input


def test_missing_predictions_are_named(tmp_path: Path, tiny_root: tuple[Path, Labels, Labels]) -> None:
    root, _, _ = tiny_root
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_predictions(tmp_path / "nowhere", "0000")
    with pytest.raises(FileNotFoundError, match=r"0007\.txt"):
        load_predictions(root / "pred_results", "0007")
    with pytest.raises(FileNotFoundError, match="0007"):
        load_predictions(root / "pred_ab3dmot", "0007", "ab3dmot")
    with pytest.raises(FileNotFoundError, match="label_02"):
        evaluate_sequences(root / "kitti", ["0003"], root / "pred_results")
    with pytest.raises(ValueError, match="format"):
        load_predictions(root / "pred_results", "0000", "csv")  # type: ignore[arg-type]


def test_malformed_prediction_lines_name_file_and_line(tmp_path: Path, tiny_root: tuple[Path, Labels, Labels]) -> None:
    root, _, _ = tiny_root
    lines = (root / "pred_results/0000.txt").read_text().splitlines()
    tokens = lines[1].split()
    tokens[10] = "abc"  # the height
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "0000.txt").write_text(lines[0] + "\n" + " ".join(tokens) + "\n")
    with pytest.raises(KittiFormatError, match=r"0000\.txt:2"):
        load_predictions(bad, "0000")
    (bad / "0000.txt").write_text(" ".join(lines[0].split()[:17]) + "\n")  # no score column
    with pytest.raises(ValueError, match="score"):
        load_predictions(bad, "0000")
    (bad / "Car").mkdir()
    (bad / "Car/0001.txt").write_text("0,2,1,2,3,4,0.5,1.5,1.6,4.0,0.0,1.6,15.0,0.0,0.0\n1,2,1,2,3\n")
    with pytest.raises(KittiFormatError, match=r"0001\.txt:2"):
        load_predictions(bad, "0001", "ab3dmot")


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="thresholds"):
        EvalConfig(thresholds=(0.0, 0.5))
    with pytest.raises(ValueError, match="z_range_m"):
        EvalConfig(z_range_m=(34.0, 2.0))
    with pytest.raises(ValueError, match="threshold"):
        match_greedy(np.ones(1), np.ones((1, 1)), 0.0)


def test_module_imports_no_viewer_or_plotting_library() -> None:
    tree = ast.parse(Path(evaluate.__file__).read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert names <= {"numpy", "sct_core"} | set(sys.stdlib_module_names), names
