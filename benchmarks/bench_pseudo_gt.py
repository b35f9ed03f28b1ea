"""Pseudo-GT per frame, sampled (N = 60) and dense (every pixel x anchor), pipeline only (data loading excluded).

Uses the embedded synthetic sequence 0010 (generated on first use under $SCT_DATA) with exact flow, and the
untrained model's box image (centres on the pillar centres), as at the start of training.

    .venv/bin/python benchmarks/bench_pseudo_gt.py [--frames 5] [--threads N] [--against OLD_CHECKOUT]

``--against`` also times ``sct-core pseudo-gt`` itself (its ``summary.json`` ``seconds_per_frame``, the figure the
targets are stated in) on frames 0..``--cli-frames`` of 0010, sampled and dense, with this checkout and with an
older one (a clone at another commit) run by the same interpreter, turn about, and prints the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import REPO, emit, emit_machine

from sct_core import kitti
from sct_core.bev import BevConfig, pillar_centres
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import pseudo_gt_frame


def cli_seconds_per_frame(checkout: Path, dense: bool, frames: int, out: Path) -> float:
    """``seconds_per_frame`` of ``sct-core pseudo-gt --seq 0010 --frames 0:FRAMES`` run from ``checkout``'s code."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    argv = [sys.executable, "-m", "sct_core", "pseudo-gt", "--seq", "0010", "--frames", f"0:{frames}", "--out"]
    # cwd too: ``python -m`` puts the working folder first on the path, before PYTHONPATH
    subprocess.run(
        [*argv, str(out), *(["--dense"] if dense else [])], env=env, cwd=checkout, check=True, capture_output=True
    )
    return float(json.loads((out / "summary.json").read_text())["seconds_per_frame"])


def compare(old: Path, frames: int, rounds: int = 2) -> None:
    """This checkout against ``old``, turn about (the machine's load falls on both alike); medians and ratio."""
    here = REPO
    for mode, dense in (("sampled", False), ("dense", True)):
        got: dict[str, list[float]] = {"new": [], "old": []}
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(rounds + 1):  # round 0 warms each checkout's cache of tracks
                for name, checkout in (("new", here), ("old", old)):
                    sec = cli_seconds_per_frame(checkout, dense, frames, Path(tmp) / f"{name}-{r}")
                    if r:
                        got[name].append(sec)
        new_ms, old_ms = 1e3 * float(np.median(got["new"])), 1e3 * float(np.median(got["old"]))
        emit(
            {
                "bench": "pseudo_gt_cli",
                "case": mode,
                "frames": frames,
                "median_ms": round(new_ms, 2),
                "against_ms": round(old_ms, 2),
                "against": str(old),
                "ratio": round(old_ms / new_ms, 2),
            }
        )
        print(
            f"sct-core pseudo-gt {mode}: {new_ms:.1f} ms a frame here, {old_ms:.1f} ms in {old} "
            f"({old_ms / new_ms:.2f}x faster)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--against", type=Path, default=None, help="an older checkout to time sct-core pseudo-gt against"
    )
    parser.add_argument("--cli-frames", type=int, default=10, help="frames of 0010 for the --against comparison")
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
    if args.against is not None:
        compare(args.against.resolve(), args.cli_frames)


if __name__ == "__main__":
    main()
