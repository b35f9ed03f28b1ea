"""Where a detector's predictions fall against moving and parked GT objects (docs/method.md, "Where the detector
falls short").

For predictions written by ``sct-core predict`` on sequences with GT, prints one JSON line per sequence set:

- ``found_moving`` / ``found_static``, per class: the share of GT objects in the TCR region, moving faster than
  0.5 m/s or not, that some prediction overlaps at BEV IoU >= 0.5 (any score); ``found_*_at`` the same for
  Vehicle at IoU 0.1 / 0.3 / 0.5 / 0.7 (is an object missed, or found with a poor box?);
- ``moving_only``: the tcr BEV mAP against the moving GT objects alone, with the predictions that overlap a static
  GT object (BEV IoU >= 0.1) left out: how well the detector does on what its pseudo-GT can teach it;
- ``vehicles_by_range`` / ``vehicles_by_occlusion``: for the Vehicle GT in the region, moving and parked, the
  share found at BEV IoU >= 0.5 and the count (``n``) per bin of distance from the camera (``RANGE_BINS_M``,
  metres in the x-z plane), per KITTI occlusion level (0 fully visible, 1 partly, 2 largely occluded) and per bin
  of the scan points inside the GT box (``POINT_BINS``, the road under it left out): which vehicles the detector
  misses, and whether the scan shows enough of them to box;
- ``all``: the tcr BEV mAP against every GT object, as ``sct-core evaluate`` gives it;
- ``ceiling``: the same mAP of a perfect detector of a subset of the GT objects in the evaluation region (their
  own boxes as predictions, score 1): ``moving`` every moving object, ``vehicles`` every vehicle,
  ``no_pedestrians`` every object but the pedestrians. What a detector that only ever finds that subset, and boxes
  nothing outside the region, can score at most (``benchmarks/split_composition.py`` also gives it for boxes
  found wherever the image sees them, which the protocol counts as false alarms outside the region).

    .venv/bin/python benchmarks/detector_diagnostics.py --predictions preds --seqs 0010,0011 [--root DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sct_core import kitti  # noqa: E402
from sct_core.data import resolve_root  # noqa: E402
from sct_core.evaluate import EvalConfig, evaluate_frames, filter_gt, in_region, load_predictions  # noqa: E402
from sct_core.geometry import bev_iou_cam, boxes_cam_to_velo, points_in_boxes_velo, se3_inverse  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE, gt_by_frame  # noqa: E402

CLASSES = ("Vehicle", "Pedestrian", "Cyclist")
RANGE_BINS_M = (0.0, 10.0, 20.0, 30.0, np.inf)
"""Edges of the distance bins of ``vehicles_by_range`` (the region reaches about 34 m)."""
OCCLUSION_LEVELS = (0, 1, 2)
POINT_BINS = (0.0, 10.0, 30.0, 100.0, np.inf)
"""Edges of the bins of ``vehicles_by_points``: scan points inside a vehicle's GT box."""
GROUND_CLEARANCE_M = 0.1
"""Points this close above a GT box's bottom face are the road under the vehicle, not the vehicle."""


def points_in_gt(points_velo: np.ndarray, boxes_cam: np.ndarray, T_cam_velo: np.ndarray) -> np.ndarray:
    """How many scan points each GT box holds, the road under it left out.

    Args:
        points_velo: (P, >=3) scan points in the velo frame.
        boxes_cam: (N, 7) label_02 boxes (cam frame: bottom centre x y z, h w l, ry).
        T_cam_velo: (4, 4) velo to cam.

    Returns:
        (N,) int, the points inside each box above its lowest ``GROUND_CLEARANCE_M``.
    """
    boxes_velo = boxes_cam_to_velo(boxes_cam, se3_inverse(T_cam_velo))
    boxes_velo[:, 2] += 0.5 * GROUND_CLEARANCE_M  # the box's bottom face raised, its top kept
    boxes_velo[:, 5] = np.maximum(boxes_velo[:, 5] - GROUND_CLEARANCE_M, 0.0)
    return points_in_boxes_velo(points_velo, boxes_velo).sum(axis=1)


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:.0f}+" if np.isinf(hi) else f"{lo:.0f}-{hi:.0f}"


def _share(found: int, n: int) -> float | None:
    return round(found / n, 3) if n else None


def _shares(counts: dict) -> dict:
    """``{mode: {bin: [found, n]}}`` as ``{mode: {bin: {"found": share or None, "n": n}}}``."""
    return {mode: {k: {"found": _share(f, n), "n": n} for k, (f, n) in bins.items()} for mode, bins in counts.items()}


def diagnose(root: Path, seqs: list[str], pred_dir: Path, cfg: EvalConfig | None = None) -> dict:
    """The diagnostics of the module docstring for ``seqs`` of ``root``'s training split."""
    cfg = cfg if cfg is not None else EvalConfig()
    ds = kitti.KittiTracking(root, "training")
    found = {m: {c: [0, 0] for c in CLASSES} for m in ("moving", "static")}  # [found, total]
    levels = (0.1, 0.3, 0.5, 0.7)
    vehicle_at = {m: np.zeros(len(levels), dtype=np.int64) for m in ("moving", "static")}
    range_names = [_bin_name(lo, hi) for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:], strict=True)]
    by_range = {m: {k: [0, 0] for k in range_names} for m in ("moving", "static")}  # [found, total]
    by_occlusion = {m: {str(k): [0, 0] for k in OCCLUSION_LEVELS} for m in ("moving", "static")}
    point_names = [_bin_name(lo, hi) for lo, hi in zip(POINT_BINS[:-1], POINT_BINS[1:], strict=True)]
    by_points = {m: {k: [0, 0] for k in point_names} for m in ("moving", "static")}  # [found, total]
    gt_all_frames: dict = {}
    gt_moving_frames: dict = {}
    pred_all: dict = {}
    pred_moving: dict = {}
    oracle: dict = {"moving": {}, "vehicles": {}, "no_pedestrians": {}}
    P2s: dict = {}
    for name in seqs:
        seq = ds.sequence(name)
        P2s[name] = seq.calib.P2
        frames_gt = gt_by_frame(seq, range(seq.num_frames - 1))
        preds = load_predictions(pred_dir, name)
        for t, g in frames_gt.items():
            gt, moving, mobile = g.labels, g.moving, g.mobile
            p = preds.at_frame(t)
            gt_all_frames[(name, t)] = gt
            gt_moving_frames[(name, t)] = gt.select(np.nonzero(moving | ~mobile)[0])
            cls = np.array([CLASS_OF_TYPE.get(str(x), "") for x in gt.type])
            region = in_region(gt, cfg)
            for what, keep in (
                ("moving", mobile & moving),
                ("vehicles", cls == "Vehicle"),
                ("no_pedestrians", mobile & (cls != "Pedestrian")),
            ):
                sub = gt.select(np.nonzero(keep & region)[0])
                oracle[what][(name, t)] = dataclasses.replace(sub, score=np.ones(len(sub)))
            pred_all[(name, t)] = p
            static = gt.select(np.nonzero(mobile & ~moving)[0])
            if len(p) and len(static):
                near_static = bev_iou_cam(p.boxes_cam, static.boxes_cam).max(axis=1) >= 0.1
                pred_moving[(name, t)] = p.select(np.nonzero(~near_static)[0])
            else:
                pred_moving[(name, t)] = p
            region = filter_gt(gt, cfg)
            keep = np.isin(region.type, list(CLASS_OF_TYPE))
            region = region.select(np.nonzero(keep)[0])
            if not len(region):
                continue
            iou = bev_iou_cam(region.boxes_cam, p.boxes_cam) if len(p) else np.zeros((len(region), 0))
            best = iou.max(axis=1) if len(p) else np.zeros(len(region))
            hit = best >= 0.5
            # The region filter keeps a subset of the rows: whether each moves is found by its track.
            is_moving = {int(tid): bool(m) for tid, m in zip(gt.track_id, moving, strict=True)}
            dist = np.hypot(region.loc_cam[:, 0], region.loc_cam[:, 2])
            range_bin = np.digitize(dist, RANGE_BINS_M[1:-1])
            n_points = points_in_gt(seq.velodyne(t).points, region.boxes_cam, seq.calib.T_cam_velo)
            points_bin = np.digitize(n_points, POINT_BINS[1:-1])
            for j in range(len(region)):
                mode = "moving" if is_moving.get(int(region.track_id[j]), False) else "static"
                c = CLASS_OF_TYPE[str(region.type[j])]
                found[mode][c][0] += int(hit[j])
                found[mode][c][1] += 1
                if c == "Vehicle":
                    vehicle_at[mode] += best[j] >= np.array(levels)
                    for cell in (
                        by_range[mode][range_names[range_bin[j]]],
                        by_occlusion[mode].get(str(region.occluded[j])),
                        by_points[mode][point_names[points_bin[j]]],
                    ):
                        if cell is not None:  # occlusion 3 (unknown) and -1 are left out of the breakdown
                            cell[0] += int(hit[j])
                            cell[1] += 1
    all_m = evaluate_frames(gt_all_frames, pred_all, P2s, cfg)
    mov_m = evaluate_frames(gt_moving_frames, pred_moving, P2s, cfg)
    return {
        "seqs": seqs,
        "predictions": str(pred_dir),
        "found_moving": {c: _share(*found["moving"][c]) for c in CLASSES},
        "found_static": {c: _share(*found["static"][c]) for c in CLASSES},
        "found_moving_at": {
            str(t): _share(n, found["moving"]["Vehicle"][1]) for t, n in zip(levels, vehicle_at["moving"], strict=True)
        },
        "found_static_at": {
            str(t): _share(n, found["static"]["Vehicle"][1]) for t, n in zip(levels, vehicle_at["static"], strict=True)
        },
        "n_moving": {c: found["moving"][c][1] for c in CLASSES},
        "n_static": {c: found["static"][c][1] for c in CLASSES},
        "vehicles_by_range": _shares(by_range),
        "vehicles_by_occlusion": _shares(by_occlusion),
        "vehicles_by_points": _shares(by_points),
        "all": {k: round(v, 3) for k, v in all_m["tcr"]["bev"].items()},
        "moving_only": {k: round(v, 3) for k, v in mov_m["tcr"]["bev"].items()},
        "ceiling": {
            what: round(evaluate_frames(gt_all_frames, preds, P2s, cfg)["tcr"]["bev"]["0.5"], 3)
            for what, preds in oracle.items()
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", type=Path, required=True, help="folder of SSSS.txt KITTI results files")
    ap.add_argument("--seqs", default="0010,0011", help="comma-separated sequences (default: 0010,0011)")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    args = ap.parse_args()
    root = resolve_root(args.root).path
    print(json.dumps(diagnose(root, [s.strip() for s in args.seqs.split(",")], args.predictions)))


if __name__ == "__main__":
    main()
