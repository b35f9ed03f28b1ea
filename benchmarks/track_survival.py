"""Which points on GT vehicles keep their tracks (docs/method.md, cause 4).

For every ``--every``-th frame of each sequence, the candidate points of frame t (track.candidate_points) inside a
GT vehicle's box, and the share of them whose K-frame track survives (track.track_points: a track ends when it
leaves the image, finds no depth within 4 px, or jumps more than 3 m in a step, as at a depth edge). Grouped into
parked vehicles and moving ones that head away from the sensor (``moving_rear``) or towards it
(``moving_front``). Uses the prepared caches (``sct-core prepare``). Prints one JSON line per sequence.

    .venv/bin/python benchmarks/track_survival.py [--seqs 0000-0011] [--every 3] [--root DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sct_core import kitti  # noqa: E402
from sct_core.data import cache_dir, ensure_sequences, resolve_root  # noqa: E402
from sct_core.kitti import seq_names  # noqa: E402
from sct_core.prepare import PreparedSequence  # noqa: E402
from sct_core.pseudo_gt_job import CLASS_OF_TYPE, gt_by_frame  # noqa: E402

GROUPS = ("moving_rear", "moving_front", "parked")


def in_box(points_cam: np.ndarray, labels: kitti.Labels, j: int) -> np.ndarray:
    """(M,) bool: points (cam frame) inside GT box ``j`` (bottom-face centre, KITTI ry), 0.1 m above its bottom."""
    c, ry = labels.loc_cam[j], labels.rot_y[j]
    h, w, length = labels.dims_hwl[j]
    heading, side = np.array([np.cos(ry), -np.sin(ry)]), np.array([np.sin(ry), np.cos(ry)])
    d = points_cam[:, [0, 2]] - c[[0, 2]]
    y = points_cam[:, 1]  # cam y points down: the box spans [c_y - h, c_y]
    return (np.abs(d @ heading) <= length / 2) & (np.abs(d @ side) <= w / 2) & (y < c[1] - 0.1) & (y > c[1] - h)


def survival(
    prepared: PreparedSequence, K: int = 3, every: int = 3, min_points: int = 5, match: str | None = None
) -> dict:
    """Per group: tracked points, candidate points, and their ratio, over the frames of one sequence. ``match``:
    None, the prepared tracks; "image" or "depth", tracks computed now with that depth match
    (track.track_points)."""
    seq = prepared.seq
    last = seq.num_frames - K
    frames = gt_by_frame(seq, range(0, last, every))
    acc = {g: [0, 0] for g in GROUPS}
    for t, g in frames.items():
        labels = g.labels
        idx, cam = prepared.frame_points(t)
        if match is None:
            tracked = np.isin(idx, prepared.tracks(t, K).point_index)
        else:
            tracks = prepared.compute_tracks(t, K, match=match)
            tracked = np.isin(idx, tracks.point_index[tracks.valid])
        for j in range(len(labels)):
            if CLASS_OF_TYPE.get(str(labels.type[j])) != "Vehicle":
                continue
            m = in_box(cam, labels, j)
            if m.sum() < min_points:
                continue
            c = labels.loc_cam[j, [0, 2]]
            ry = labels.rot_y[j]
            heads_away = np.array([np.cos(ry), -np.sin(ry)]) @ (c / max(float(np.linalg.norm(c)), 1e-6)) > 0
            group = "parked" if not g.moving[j] else ("moving_rear" if heads_away else "moving_front")
            acc[group][0] += int(tracked[m].sum())
            acc[group][1] += int(m.sum())
    return {g: {"tracked": a, "points": b, "share": round(a / b, 3) if b else None} for g, (a, b) in acc.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seqs", default="0000-0011", help="sequences, e.g. 0000-0009 or 0010,0011 (default 0000-0011)")
    ap.add_argument("--every", type=int, default=3, help="every n-th frame (default 3)")
    ap.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    ap.add_argument(
        "--match", choices=("image", "depth"), default=None, help="compute the tracks with this depth match"
    )
    a = ap.parse_args()
    if a.every < 1:
        ap.error(f"--every must be at least 1, got {a.every}")
    seqs = list(seq_names(a.seqs))
    root = ensure_sequences(resolve_root(a.root), seqs).path
    ds = kitti.KittiTracking(root, "training")
    for s in seqs:
        prepared = PreparedSequence(ds.sequence(s), cache_dir(root) / "training" / s, None)
        print(json.dumps({"seq": s, "match": a.match, **survival(prepared, every=a.every, match=a.match)}), flush=True)


if __name__ == "__main__":
    main()
