"""Benchmark of sct_core.evaluate (target: the two test sequences well under a second on the 2-core CPU).

Cases:

- ``real_samples_evaluate_sequences``: ``evaluate_sequences`` on the real KITTI samples (sequences 0000-0009,
  3842 evaluated frames, PointRCNN detections in AB3DMOT format), file parsing included;
- ``synthetic_evaluate_frames``: the metrics alone on frames shaped like the two test sequences 0010 + 0011
  (294 + 373 = 667 frames, 20 GT and 60 predictions per frame: noisy copies of the GT, duplicates and
  false positives);
- ``synthetic_evaluate_sequences``: the same frames written as label_02 / calib / results files and read back;
- ``alt_per_frame_public_api``: the alternative that was considered, one ``bev_iou_cam`` / ``iou2d`` matrix per
  frame and ``match_greedy`` per frame and threshold (the numbers are checked to agree).

    .venv/bin/python benchmarks/bench_evaluate.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from _common import KITTI_SAMPLES, emit, emit_machine, kitti_calib, timeit

from sct_core import geometry
from sct_core.evaluate import (
    EvalConfig,
    average_precision,
    evaluate_frames,
    evaluate_sequences,
    filter_gt,
    filter_predictions,
    match_greedy,
)
from sct_core.kitti import Calib, Labels, write_calib, write_labels

SEQ_FRAMES = {"0010": 294, "0011": 373}
N_GT, N_PRED = 20, 60


def synthetic_frames(P2: np.ndarray, seed: int = 0) -> tuple[dict, dict]:
    """{(seq, frame): Labels} GT and predictions, 20 GT / 60 predictions per frame, boxes around the region."""
    rng = np.random.default_rng(seed)
    types = np.array(["Car"] * 6 + ["Van", "Truck", "Pedestrian", "Cyclist"])
    gt, pred = {}, {}
    for seq, n_frames in SEQ_FRAMES.items():
        for f in range(n_frames):
            g = np.c_[
                rng.uniform(-18, 18, N_GT),
                rng.uniform(1.4, 2.0, N_GT),
                rng.uniform(3, 40, N_GT),
                rng.uniform(1.4, 2.0, N_GT),
                rng.uniform(0.6, 2.0, N_GT),
                rng.uniform(0.8, 5.0, N_GT),
                rng.uniform(-np.pi, np.pi, N_GT),
            ]
            copies = g[rng.integers(0, N_GT, 24)] + rng.normal(0, [0.3, 0.05, 0.4, 0.1, 0.1, 0.3, 0.1], (24, 7))
            fps = np.c_[
                rng.uniform(-20, 20, N_PRED - 24),
                np.full(N_PRED - 24, 1.7),
                rng.uniform(2, 45, N_PRED - 24),
                np.full(N_PRED - 24, 1.5),
                rng.uniform(0.6, 2.0, N_PRED - 24),
                rng.uniform(0.8, 5.0, N_PRED - 24),
                rng.uniform(-np.pi, np.pi, N_PRED - 24),
            ]
            gt[seq, f] = Labels.from_boxes_cam(f, g, types[rng.integers(0, len(types), N_GT)])
            pred[seq, f] = Labels.from_boxes_cam(f, np.r_[copies, fps], "Car", score=rng.random(N_PRED))
    return gt, pred


def per_frame_public_api(gt: dict, pred: dict, P2: np.ndarray, cfg: EvalConfig) -> dict[str, float]:
    """tcr BEV / 2D AP at each threshold, frame by frame with the public N x M API (the alternative)."""
    aps = {(k, t): [] for k in ("bev", "2d") for t in cfg.thresholds}
    for key in gt:
        g, p = filter_gt(gt[key], cfg), filter_predictions(pred[key], P2, cfg)
        ious = {
            "bev": geometry.bev_iou_cam(p.boxes_cam, g.boxes_cam),
            "2d": geometry.iou2d(
                geometry.boxes_cam_to_image(p.boxes_cam, P2)[0], geometry.boxes_cam_to_image(g.boxes_cam, P2)[0]
            ),
        }
        for k, iou in ious.items():
            for t in cfg.thresholds:
                tp = match_greedy(p.score, iou, t)[0] if len(g) else np.zeros(len(p), bool)
                aps[k, t].append(average_precision(p.score, tp, len(g)))
    return {f"{k}@{t:g}": float(np.mean(v)) for (k, t), v in aps.items()}


def write_dataset(root: Path, gt: dict, pred: dict, P2: np.ndarray) -> None:
    Tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]])
    calib = Calib(P={f"P{i}": P2 for i in range(4)}, R_rect=np.eye(3), Tr_velo_cam=Tr)
    for seq, n_frames in SEQ_FRAMES.items():
        # One extra frame: frames 0..N-2 are evaluated, so N = n_frames + 1 keeps all of them.
        last = Labels.from_boxes_cam(n_frames, np.array([[0, 1.6, 10, 1.5, 1.6, 4, 0]]), "Car")
        write_labels(
            root / f"training/label_02/{seq}.txt", Labels.concat([gt[seq, f] for f in range(n_frames)] + [last])
        )
        write_calib(root / f"training/calib/{seq}.txt", calib)
        write_labels(root / f"pred/{seq}.txt", Labels.concat([pred[seq, f] for f in range(n_frames)]))


def main() -> None:
    emit_machine()
    cfg = EvalConfig()
    results: dict[str, dict] = {}

    real = KITTI_SAMPLES / "predictions/pointrcnn_ab3dmot_csv"
    if real.is_dir():
        seqs = [f"{i:04d}" for i in range(10)]
        metrics = evaluate_sequences(KITTI_SAMPLES / "tracking", seqs, real, "ab3dmot", cfg)
        base = {"bench": "evaluate", "n_frames": metrics["n_frames"], "n_gt": metrics["n_gt"]["total"]}
        base["n_predictions"] = metrics["n_predictions"]
        results["real"] = timeit(lambda: evaluate_sequences(KITTI_SAMPLES / "tracking", seqs, real, "ab3dmot"), 5, 1)
        emit({**base, "case": "real_samples_evaluate_sequences", **results["real"]})

    P2, _, source = kitti_calib()
    gt, pred = synthetic_frames(P2)
    P2_by_seq = dict.fromkeys(SEQ_FRAMES, P2)
    metrics = evaluate_frames(gt, pred, P2_by_seq, cfg)
    base = {"bench": "evaluate", "n_frames": metrics["n_frames"], "n_gt": metrics["n_gt"]["total"]}
    base |= {"n_predictions": metrics["n_predictions"], "calib": source}
    results["synthetic"] = timeit(lambda: evaluate_frames(gt, pred, P2_by_seq, cfg), 10, 2)
    emit({**base, "case": "synthetic_evaluate_frames", **results["synthetic"]})

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_dataset(root, gt, pred, P2)
        from_files = evaluate_sequences(root, list(SEQ_FRAMES), root / "pred", "kitti", cfg)
        assert from_files["n_frames"] == metrics["n_frames"]
        results["files"] = timeit(lambda: evaluate_sequences(root, list(SEQ_FRAMES), root / "pred"), 3, 1)
        emit({**base, "case": "synthetic_evaluate_sequences", **results["files"]})

    results["alt"] = timeit(lambda: per_frame_public_api(gt, pred, P2, cfg), 2, 0)
    emit({**base, "case": "alt_per_frame_public_api", **results["alt"]})
    alt = per_frame_public_api(gt, pred, P2, cfg)
    diff = max(abs(alt[f"{k}@{t:g}"] - metrics["tcr"][k][f"{t:g}"]) for k in ("bev", "2d") for t in cfg.thresholds)
    emit({**base, "case": "alt_per_frame_public_api_max_abs_diff", "value": diff})
    assert diff < 1e-9, diff

    s = {k: v["median_ms"] / 1e3 for k, v in results.items()}
    real_txt = f"real samples 0000-0009 (3842 frames, files included) {s['real']:.3f} s; " if "real" in s else ""
    print(
        f"evaluate (median): {real_txt}synthetic 0010+0011-shaped (667 frames x {N_GT} GT x {N_PRED} predictions): "
        f"metrics {s['synthetic']:.3f} s, with label/results files {s['files']:.3f} s; per-frame public-API "
        f"alternative {s['alt']:.3f} s (same tcr APs, max diff {diff:.1e}); target well under 1 s "
        f"{'met' if s['synthetic'] < 0.5 else 'MISSED'}"
    )


if __name__ == "__main__":
    main()
