"""How good the static box targets are (``PseudoGTConfig.static_box``; docs/method.md, "Where the detector falls
short", cause 2).

Reads the traces of ``sct-core pseudo-gt --checkpoint MODEL --out DIR`` runs (one folder per run, sequences with
GT) and, for every U+ box that comes from frame t alone (a held static pixel), finds the GT box it overlaps most
in BEV. Prints one JSON object:

- ``n_held``, ``n_boxed``: held pixels, and those of them with a static box;
- ``iou_median``, ``iou_at_least_0.5``, ``overlaps_gt``: BEV IoU with that GT box;
- ``turned``: the share of the boxes that overlap a GT box whose yaw is off by more than 1.2 rad (a quarter turn:
  length and width swapped), and ``turned_by_class`` per GT class;
- ``short_face``: the boxes whose crop showed one face no longer than the anchor's width times amodal_margin,
  which frame t alone cannot tell from a side cut short (``PseudoGTConfig.static_short_face``): their share, and
  ``turned`` / ``iou_at_least_0.5`` for them and for the rest, and ``by_length_to_sight``: their number and
  ``turned`` share by the angle between the box's length and the line of sight (BEV, below or above 45 degrees).
  With ``static_short_face="width"`` a short face along the line of sight gives a box whose length runs across
  it; whether those are the turned ones is what ``"sight"`` relies on.

The short-face flag is recomputed with :func:`sct_core.pseudo_gt.static_boxes` from the trace's frame-t points and
crop centres, the same call the pseudo-GT stage makes, and the recomputed boxes are checked against the stored
ones. A run made with ``static_short_face="skip"`` has no short-face boxes.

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
from sct_core.crop import point_clusters  # noqa: E402
from sct_core.data import cache_dir, resolve_root  # noqa: E402
from sct_core.geometry import bev_iou_cam  # noqa: E402
from sct_core.prepare import PreparedSequence  # noqa: E402
from sct_core.pseudo_gt import PseudoGTConfig, Trace, boxes_fit_to_kitti, static_boxes  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE, gt_by_frame  # noqa: E402

TURNED_RAD = 1.2


def _config(trace: Trace) -> PseudoGTConfig:
    """The stage's settings as the trace stores them (lists back to tuples)."""
    stored = trace.meta["config"]
    fields = PseudoGTConfig.__dataclass_fields__
    kw = {
        k: tuple(map(tuple, v)) if k == "anchors_cam" else tuple(v) if isinstance(v, list) else v
        for k, v in stored.items()
        if k in fields
    }
    return PseudoGTConfig(**kw)


def frame_rows(trace: Trace, gt: kitti.Labels, points_t: np.ndarray | None = None) -> list[dict]:
    """One record per static box of one frame's trace: IoU and yaw error against its best GT box, short face.
    ``points_t``: (M', 3) every candidate point of the frame (camera frame), which a trace made with
    ``static_points="all"`` (or ``box_points="all"``) boxed its static objects from and does not store."""
    a = trace.arrays
    if "held" not in a or not len(a["pgt_pixel"]):
        return []
    rows = a["pgt_pixel"]
    boxed = a["held"][rows]
    if not boxed.any():
        return []
    cfg = _config(trace)
    r = rows[boxed]
    if cfg.needs_points_t and points_t is None:
        raise ValueError(f"frame {trace.meta.get('frame')}: the trace's static boxes need every point of the frame")
    points = torch.from_numpy(points_t if points_t is not None and cfg.needs_points_t else a["positions"][0]).float()
    box, _, short, _, _ = static_boxes(
        points,
        torch.from_numpy(a["centre_cam"][r]).float(),
        torch.from_numpy(a["chosen_anchor"][r]).long(),
        torch.from_numpy(a["anchors_cam"]).float(),
        cfg,
        point_clusters(points, cfg.cluster_m) if cfg.cluster_m is not None else None,
    )
    stored = a["pgt_boxes_cam"][boxed]
    again = boxes_fit_to_kitti(box.centre, box.dims, box.ry).numpy()
    if not np.allclose(again, stored, atol=1e-3) or (
        "short_face" in a and not np.array_equal(a["short_face"][r], short.numpy())
    ):
        raise ValueError(f"frame {trace.meta.get('frame')}: the static boxes recomputed differ from the trace's")
    out = []
    iou = bev_iou_cam(stored, gt.boxes_cam) if len(gt) else np.zeros((len(stored), 0))
    for i in range(len(stored)):
        j = int(iou[i].argmax()) if iou.shape[1] else -1
        best = float(iou[i, j]) if j >= 0 else 0.0
        dyaw = float(abs((stored[i, 6] - gt.boxes_cam[j, 6] + np.pi / 2) % np.pi - np.pi / 2)) if j >= 0 else np.nan
        cls = CLASS_OF_TYPE.get(str(gt.type[j]), "other") if j >= 0 and best > 0 else "none"
        # KITTI ry: the length runs along (cos ry, -sin ry) in (x, z)
        c = stored[i, [0, 2]] / max(float(np.hypot(*stored[i, [0, 2]])), 1e-6)
        cos_sight = abs(np.cos(stored[i, 6]) * c[0] - np.sin(stored[i, 6]) * c[1])
        deg = float(np.degrees(np.arccos(min(1.0, cos_sight))))
        out.append({"iou": best, "dyaw": dyaw, "short": bool(short[i]), "cls": cls, "length_to_sight_deg": deg})
    return out


def summarise(recs: list[dict], n_held: int) -> dict:
    iou = np.array([r["iou"] for r in recs])
    dyaw = np.array([r["dyaw"] for r in recs])
    short = np.array([r["short"] for r in recs], dtype=bool)
    sight = np.array([r["length_to_sight_deg"] for r in recs], dtype=float)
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
        "short_face": {
            "share": share(short, every),
            "turned": share(turned, over & short),
            "turned_rest": share(turned, over & ~short),
            "iou_at_least_0.5": share(iou >= 0.5, short),
            "iou_at_least_0.5_rest": share(iou >= 0.5, ~short),
            "by_length_to_sight": {
                name: {"n": int((short & m).sum()), "turned": share(turned, over & short & m)}
                for name, m in (("under_45", sight < 45.0), ("45_or_more", sight >= 45.0))
            },
        },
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
            prepared = PreparedSequence(seq, cache_dir(root) / "training" / sd.name, None)
            for tr in traces:
                n_held += int(tr.arrays["held"].sum()) if "held" in tr.arrays else 0
                t = int(tr.meta["frame"])
                cfg = _config(tr)
                points_t = prepared.pseudo_gt_inputs(t, cfg.K, cfg.needs_points_t)[1]  # as pseudo-gt passed them
                recs += frame_rows(tr, gts[t].labels, points_t)
    print(json.dumps({"runs": [str(r) for r in args.runs], **summarise(recs, n_held)}))


if __name__ == "__main__":
    main()
