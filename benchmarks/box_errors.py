"""Signed box errors of predictions (or pseudo-GT boxes) against GT vehicles, by motion and by the end they show the
sensor (docs/method.md, "Where the detector falls short", cause 4).

For KITTI results files (``sct-core predict`` or ``sct-core pseudo-gt`` output) on sequences with GT, each box with
a score of at least ``--min-score`` is matched to the GT vehicle in the TCR region it overlaps most (BEV IoU of 0.1
or more; ``--per gt`` instead takes, for each GT vehicle, the box that overlaps it most). Per group, the median
BEV IoU and the median signed errors in the GT box's own frame (cam x-z plane):

- ``along``: the centre's error along the GT heading, positive away from the sensor (a box pushed past the object);
- ``across``: the same across the heading, positive away from the sensor;
- ``d_length`` / ``d_width``: predicted minus GT extent.

Groups: ``moving`` / ``parked`` (GT faster than 0.5 m/s or not), each split into ``rear_seen`` (the vehicle heads
away from the sensor) and ``front_seen`` (it heads towards it). Per group, ``near_misses``: of the matches at BEV
IoU 0.1-0.5, the share that would reach 0.5 with the GT's centre, with its yaw, or with its extents put in the box
in place of its own (which part of the box keeps them below 0.5), and their median centre error. Prints one JSON
object.

    .venv/bin/python benchmarks/box_errors.py --predictions preds [--seqs 0010,0011] [--min-score 0.3]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sct_core import kitti  # noqa: E402
from sct_core.data import resolve_root  # noqa: E402
from sct_core.evaluate import EvalConfig, filter_gt, load_predictions  # noqa: E402
from sct_core.geometry import bev_iou_cam  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE, gt_by_frame  # noqa: E402

COLUMNS = ("iou", "along", "across", "d_length", "d_width", "heading_to_sight")


def signed_errors(gt: kitti.Labels, j: int, pred: kitti.Labels, k: int) -> list[float]:
    """Errors of box ``k`` of ``pred`` against GT row ``j`` (both cam frame), in the GT box's frame: along, across
    (positive away from the sensor), d_length, d_width, and the cosine of the GT heading with the line of sight
    (positive: it heads away, its rear faces the sensor)."""
    c = gt.loc_cam[j, [0, 2]]
    ry = gt.rot_y[j]
    heading = np.array([np.cos(ry), -np.sin(ry)])  # KITTI ry: the object's x axis in the cam x-z plane
    side = np.array([np.sin(ry), np.cos(ry)])
    sight = c / max(float(np.linalg.norm(c)), 1e-6)
    d = pred.loc_cam[k, [0, 2]] - c
    away_along = np.sign(heading @ sight) or 1.0
    away_across = np.sign(side @ sight) or 1.0
    return [
        float(d @ heading * away_along),
        float(d @ side * away_across),
        float(pred.dims_hwl[k, 2] - gt.dims_hwl[j, 2]),
        float(pred.dims_hwl[k, 1] - gt.dims_hwl[j, 1]),
        float(heading @ sight),
    ]


def box_errors(
    root: Path, seqs: list[str], pred_dir: Path, min_score: float = 0.3, per: str = "box", cfg: EvalConfig | None = None
) -> dict:
    """The groups of the module docstring for ``seqs`` of ``root``'s training split."""
    if per not in ("box", "gt"):
        raise ValueError(f"--per must be 'box' or 'gt', got {per!r}")
    cfg = cfg if cfg is not None else EvalConfig()
    ds = kitti.KittiTracking(root, "training")
    rows: dict[str, list[list[float]]] = {"moving": [], "parked": []}
    misses: dict[str, list[list[float]]] = {"moving": [], "parked": []}
    for name in seqs:
        seq = ds.sequence(name)
        preds = load_predictions(pred_dir, name)
        for t, g in gt_by_frame(seq, range(seq.num_frames - 1)).items():
            p = preds.at_frame(t)
            p = p.select(np.nonzero(p.score >= min_score)[0])
            moving = {int(tid): bool(m) for tid, m in zip(g.labels.track_id, g.moving, strict=True)}
            region = filter_gt(g.labels, cfg)
            region = region.select(np.nonzero([CLASS_OF_TYPE.get(str(x)) == "Vehicle" for x in region.type])[0])
            if not len(region) or not len(p):
                continue
            iou = bev_iou_cam(region.boxes_cam, p.boxes_cam)  # (G, P)
            if per == "gt":
                pairs = [(j, int(iou[j].argmax())) for j in range(len(region))]
            else:
                pairs = [(int(iou[:, k].argmax()), k) for k in range(len(p))]
            for j, k in pairs:
                if iou[j, k] < 0.1:
                    continue
                group = "moving" if moving.get(int(region.track_id[j]), False) else "parked"
                rows[group].append([float(iou[j, k]), *signed_errors(region, j, p, k)])
                if iou[j, k] < 0.5:
                    misses[group].append(near_miss(region.boxes_cam[j], p.boxes_cam[k]))

    def summary(v: np.ndarray) -> dict:
        if not len(v):
            return {"n": 0}
        med = np.median(v, axis=0)
        return {"n": len(v), **{c: round(float(m), 2) for c, m in zip(COLUMNS[:-1], med, strict=False)}}

    out: dict = {"seqs": seqs, "predictions": str(pred_dir), "min_score": min_score, "per": per}
    for group, r in rows.items():
        v = np.asarray(r, dtype=np.float64).reshape(-1, len(COLUMNS))
        out[group] = {
            "all": summary(v),
            "rear_seen": summary(v[v[:, -1] > 0]),
            "front_seen": summary(v[v[:, -1] <= 0]),
        }
        m = np.asarray(misses[group], dtype=np.float64).reshape(-1, 4)
        out[group]["near_misses"] = (
            {"n": len(m)}
            if not len(m)
            else {
                "n": len(m),
                **{
                    f"reach_0.5_with_gt_{part}": round(float((m[:, i] >= 0.5).mean()), 2)
                    for i, part in enumerate(PARTS)
                },
                "centre_error_m": round(float(np.median(m[:, 3])), 2),
            }
        )
    return out


PARTS = ("centre", "yaw", "extents")
BOX_FIELDS = {"centre": [0, 1, 2], "yaw": [6], "extents": [3, 4, 5]}  # of a boxes_cam row x, y, z, h, w, l, ry


def near_miss(gt_box: np.ndarray, box: np.ndarray) -> list[float]:
    """BEV IoU with the GT box (cam frame, (7,) boxes_cam rows) of ``box`` with the GT's centre, yaw or extents
    put in place of its own (PARTS), and the BEV distance of the two centres."""
    out = []
    for part in PARTS:
        mended = box.astype(np.float64).copy()
        mended[BOX_FIELDS[part]] = gt_box[BOX_FIELDS[part]]
        out.append(float(bev_iou_cam(gt_box[None].astype(np.float64), mended[None])[0, 0]))
    return [*out, float(np.hypot(*(box[[0, 2]] - gt_box[[0, 2]])))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", type=Path, required=True, help="folder of SSSS.txt KITTI results files")
    ap.add_argument("--seqs", default="0010,0011", help="comma-separated sequences (default: 0010,0011)")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    ap.add_argument("--min-score", type=float, default=0.3, help="boxes scored below this are left out (0.3)")
    ap.add_argument("--per", choices=("box", "gt"), default="box", help="match each box (box) or each GT (gt)")
    a = ap.parse_args()
    root = resolve_root(a.root).path
    seqs = [s.strip() for s in a.seqs.split(",") if s.strip()]
    print(json.dumps(box_errors(root, seqs, a.predictions, a.min_score, a.per)))


if __name__ == "__main__":
    main()
