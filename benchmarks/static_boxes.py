"""How good the static box targets are (``PseudoGTConfig.static_box``; docs/method.md, "Where the detector falls
short", cause 2).

Reads the traces of ``sct-core pseudo-gt --checkpoint MODEL --out DIR`` runs (one folder per run, sequences with
GT) and, for every U+ box that comes from frame t alone (a held static pixel), finds the GT box it overlaps most
in BEV. Prints one JSON object:

- ``n_held``, ``n_boxed``: held pixels, and those of them with a static box (a crop showing one short face gets
  none);
- ``iou_median``, ``iou_at_least_0.5``, ``overlaps_gt``: BEV IoU with that GT box;
- ``turned``: the share of the boxes that overlap a GT box whose yaw is off by more than 1.2 rad (a quarter turn:
  length and width swapped), and ``turned_by_class`` per GT class.

Each box is recomputed with :func:`sct_core.pseudo_gt.static_boxes` from the trace's frame-t points
(``frame_points``) and crop centres, the same call the pseudo-GT stage makes, and checked against the stored one.

    .venv/bin/sct-core pseudo-gt --seq 0001 --checkpoint assets/sct_tiny.pt --out pg/0001
    .venv/bin/python benchmarks/static_boxes.py pg/0001 [pg/0004 ...] [--root DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sct_core import kitti  # noqa: E402
from sct_core.boxfit import fit_to_boxes_cam  # noqa: E402
from sct_core.config import ExperimentConfig  # noqa: E402
from sct_core.crop import point_clusters  # noqa: E402
from sct_core.data import resolve_root  # noqa: E402
from sct_core.geometry import bev_iou_cam  # noqa: E402
from sct_core.pseudo_gt import PseudoGTConfig, Trace, static_boxes  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE, gt_by_frame  # noqa: E402

TURNED_RAD = 1.2


def _config(trace: Trace) -> PseudoGTConfig:
    """The stage's settings as the trace stores them (flat or by step, as ExperimentConfig reads a stored config)."""
    return ExperimentConfig.from_json({"pgt": trace.meta["config"]}, source="trace meta").pgt


def frame_rows(trace: Trace, gt: kitti.Labels) -> list[dict]:
    """One record per static box of one frame's trace: BEV IoU and yaw error against its best GT box, and the GT
    box's class group. ValueError when a box recomputed from the trace's arrays differs from the stored one."""
    a = trace.arrays
    if "held" not in a or "frame_points" not in a or not len(a["pgt_pixel"]):
        return []
    rows = a["pgt_pixel"]
    boxed = a["held"][rows]
    if not boxed.any():
        return []
    cfg = _config(trace)
    r = rows[boxed]
    points = torch.from_numpy(a["frame_points"]).float()
    box, _, _, _, _ = static_boxes(
        points,
        torch.from_numpy(a["centre_cam"][r]).float(),
        torch.from_numpy(a["chosen_anchor"][r]).long(),
        torch.from_numpy(a["anchors_cam"]).float(),
        cfg,
        point_clusters(points, cfg.static.cluster_m) if cfg.static.cluster_m is not None else None,
    )
    stored = a["pgt_boxes_cam"][boxed]
    if not np.allclose(fit_to_boxes_cam(box.centre, box.dims, box.ry).numpy(), stored, atol=1e-3):
        raise ValueError(f"frame {trace.meta.get('frame')}: the static boxes recomputed differ from the trace's")
    out = []
    iou = bev_iou_cam(stored, gt.boxes_cam) if len(gt) else np.zeros((len(stored), 0))
    for i in range(len(stored)):
        j = int(iou[i].argmax()) if iou.shape[1] else -1
        best = float(iou[i, j]) if j >= 0 else 0.0
        dyaw = float(abs((stored[i, 6] - gt.boxes_cam[j, 6] + np.pi / 2) % np.pi - np.pi / 2)) if j >= 0 else np.nan
        cls = CLASS_OF_TYPE.get(str(gt.type[j]), "other") if j >= 0 and best > 0 else "none"
        out.append({"iou": best, "dyaw": dyaw, "cls": cls})
    return out


def summarise(recs: list[dict], n_held: int) -> dict:
    iou = np.array([r["iou"] for r in recs])
    dyaw = np.array([r["dyaw"] for r in recs])
    over = iou > 0
    turned = over & (dyaw > TURNED_RAD)
    share = lambda m, of: round(float(m[of].mean()), 3) if of.any() else None  # noqa: E731
    every = np.ones(len(recs), dtype=bool)
    cls = np.array([r["cls"] for r in recs])
    return {
        "n_held": n_held,
        "n_boxed": len(recs),
        "overlaps_gt": share(over, every),
        "iou_median": round(float(np.median(iou)), 3) if len(iou) else None,
        "iou_at_least_0.5": share(iou >= 0.5, every),
        "turned": share(turned, over),
        "turned_by_class": {c: share(turned, over & (cls == c)) for c in sorted(set(cls[over]))},
        "n_by_class": {c: int((cls == c).sum()) for c in sorted(set(cls))},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="output folders of sct-core pseudo-gt (with traces/SEQ/)")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    args = ap.parse_args()
    root = resolve_root(args.root).path
    ds = kitti.KittiTracking(root, "training")
    recs: list[dict] = []
    n_held = 0
    for run in args.runs:
        seq_dirs = sorted(p for p in (run / "traces").glob("*") if p.is_dir())
        if not seq_dirs:
            raise SystemExit(f"{run}: no traces/SEQ/ folder (the output of sct-core pseudo-gt --out {run})")
        for sd in seq_dirs:
            seq = ds.sequence(sd.name)
            traces = [Trace.load(p) for p in sorted(sd.glob("[0-9]*.npz"))]
            gts = gt_by_frame(seq, [int(t.meta["frame"]) for t in traces])
            for tr in traces:
                n_held += int(tr.arrays["held"].sum()) if "held" in tr.arrays else 0
                recs += frame_rows(tr, gts[int(tr.meta["frame"])].labels)
    print(json.dumps({"runs": [str(r) for r in args.runs], **summarise(recs, n_held)}))


if __name__ == "__main__":
    main()
