"""Pseudo-GT per frame, sampled (N = 60) and dense (every pixel x anchor), pipeline only (data loading excluded).

Uses the embedded synthetic sequence 0010 (generated on first use under $SCT_DATA) with exact flow, and the
untrained model's box image (centres on the pillar centres), as at the start of training.

    .venv/bin/python benchmarks/bench_pseudo_gt.py [--frames 5] [--threads N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import emit, emit_machine

from sct_core import kitti
from sct_core.bev import BevConfig, pillar_centres
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import pseudo_gt_frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    emit_machine()
    root = ensure_sequences(resolve_root(None), ["0010"]).path
    seq = kitti.KittiTracking(root).sequence("0010")
    prep = PreparedSequence(seq, cache_dir(root) / "training" / "0010", "synthetic")
    centres = torch.from_numpy(pillar_centres(BevConfig()).reshape(-1, 3).astype(np.float32))
    kappa = torch.full((centres.shape[0],), 0.01)
    T = torch.from_numpy(seq.calib.T_cam_velo).float()
    tracks = [prep.tracks(t, 3) for t in range(args.frames)]
    # Every candidate point of frame t (what the static extensions look at), read before the clock starts.
    frame_pts = [torch.from_numpy(prep.frame_points(t)[1]) for t in range(args.frames)]
    summary = {}
    for mode, dense in (("sampled", False), ("dense", True)):
        times, pairs = [], []
        for t, tr in enumerate(tracks):
            pos = torch.from_numpy(tr.positions)
            pts = frame_pts[t]
            pseudo_gt_frame(centres, kappa, pos, T, dense=dense, with_trace=False, points_t=pts)  # warm-up
            start = time.perf_counter()
            target, _ = pseudo_gt_frame(
                centres,
                kappa,
                pos,
                T,
                dense=dense,
                with_trace=False,
                generator=torch.Generator().manual_seed(t),
                points_t=pts,
            )
            times.append(time.perf_counter() - start)
            pairs.append(int(target.positive.numel()))
        rec = {
            "bench": "pseudo_gt",
            "case": mode,
            "frames": args.frames,
            "median_ms": round(1e3 * float(np.median(times)), 2),
            "p90_ms": round(1e3 * float(np.percentile(times, 90)), 2),
            "pixels": pairs[0],
            "points_tracked_median": int(np.median([tr.positions.shape[1] for tr in tracks])),
            "torch_threads": torch.get_num_threads(),
        }
        emit(rec)
        summary[mode] = rec["median_ms"]
    print(
        f"pseudo-gt per frame: sampled {summary['sampled']:.1f} ms (target 20), dense {summary['dense']:.0f} ms "
        f"(target 1000)"
    )


if __name__ == "__main__":
    main()
