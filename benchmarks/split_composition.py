"""What a split's ground truth lets the tcr protocol score: class mix and the mAP of perfect partial detectors.

From label_02 and calib files alone (no scans), for the GT in the TCR region (``sct_core.evaluate.EvalConfig``):

- ``share``: the fraction of GT objects per class (Vehicle, Pedestrian, Cyclist);
- ``frames_with``: the fraction of frames holding at least one object of each class;
- ``frames_without_gt``: frames with no GT in the region (the tcr protocol scores such a frame 0, as TCR's code
  does, so they cap every detector);
- ``ceiling``: tcr BEV mAP at IoU 0.5 of a perfect detector of every vehicle, of everything but the pedestrians,
  and of everything in the region (its GT boxes as predictions, score 1);
- ``ceiling_seen``: the same detectors finding those objects wherever the image sees them: the protocol keeps a
  prediction whose centre is in the image, so a correct box beyond the region (past 34 m, or more than 16 m to a
  side) counts as a false alarm, as it does for any detector whose grid reaches farther (the paper's, to 40 m).

The embedded data set and real KITTI label files compare directly:

    .venv/bin/python benchmarks/split_composition.py --seqs 0010,0011                       # the embedded data
    .venv/bin/python benchmarks/split_composition.py --labels K/label_02 --calib K/calib --seqs 0000-0009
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
from sct_core.evaluate import EvalConfig, evaluate_frames, filter_gt  # noqa: E402
from sct_core.kitti import seq_names  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE  # noqa: E402

CLASSES = ("Vehicle", "Pedestrian", "Cyclist")
SUBSETS = {
    "vehicles": ("Vehicle",),
    "no_pedestrians": ("Vehicle", "Cyclist"),
    "all": CLASSES,
}


def composition(labels_dir: Path, calib_dir: Path, seqs: list[str], cfg: EvalConfig | None = None) -> dict:
    """The split's class mix and ceilings (module docstring); every frame up to a sequence's last labelled one."""
    cfg = cfg if cfg is not None else EvalConfig()
    gt: dict[tuple[str, int], kitti.Labels] = {}
    oracle: dict[str, dict[tuple[str, int], kitti.Labels]] = {f"{n}{w}": {} for n in SUBSETS for w in ("", "_seen")}
    P2 = {}
    counts = dict.fromkeys(CLASSES, 0)
    frames_with = dict.fromkeys(CLASSES, 0)
    empty = 0
    for s in seqs:
        labels = kitti.read_labels(labels_dir / f"{s}.txt")
        P2[s] = kitti.read_calib(calib_dir / f"{s}.txt", require_imu=False).P2
        for t in range(int(labels.frame.max()) + 1 if len(labels) else 0):
            frame = labels.at_frame(t)
            gt[(s, t)] = frame
            kept = filter_gt(frame, cfg)
            region = [CLASS_OF_TYPE.get(str(x), "") for x in kept.type]
            empty += not region
            for c in CLASSES:
                counts[c] += region.count(c)
                frames_with[c] += c in region
            for where, rows in (("", kept), ("_seen", frame)):
                cls = np.array([CLASS_OF_TYPE.get(str(x), "") for x in rows.type])
                for name, keep in SUBSETS.items():
                    sub = rows.select(np.nonzero(np.isin(cls, keep))[0])
                    oracle[f"{name}{where}"][(s, t)] = dataclasses.replace(sub, score=np.ones(len(sub)))
    n = max(sum(counts.values()), 1)
    return {
        "seqs": seqs,
        "n_frames": len(gt),
        "n_gt": sum(counts.values()),
        "share": {c: round(v / n, 3) for c, v in counts.items()},
        "frames_with": {c: round(v / max(len(gt), 1), 3) for c, v in frames_with.items()},
        "frames_without_gt": empty,
        **{
            f"ceiling{where}": {
                name: round(evaluate_frames(gt, oracle[f"{name}{where}"], P2, cfg)["tcr"]["bev"]["0.5"], 3)
                for name in SUBSETS
            }
            for where in ("", "_seen")
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seqs", default="0010,0011", help="sequences: 0010,0011 or 0000-0009 (default: 0010,0011)")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    ap.add_argument("--labels", type=Path, default=None, help="label_02 folder (default: ROOT/training/label_02)")
    ap.add_argument("--calib", type=Path, default=None, help="calib folder (default: ROOT/training/calib)")
    args = ap.parse_args()
    if args.labels is None or args.calib is None:
        training = resolve_root(args.root).path / "training"
        args.labels = args.labels or training / "label_02"
        args.calib = args.calib or training / "calib"
    print(json.dumps(composition(args.labels, args.calib, seq_names(args.seqs))))


if __name__ == "__main__":
    main()
