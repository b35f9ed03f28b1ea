"""What one training frame costs to load (``FrameDataset[i]``: scan, BEV, tracks, every candidate point of frame
t) with the point tracks computed on the fly, as before ``prepare`` cached them, and read from the cache, on the
embedded synthetic sequence 0010 (tiny preset's settings), in a cache folder of its own.

    .venv/bin/python benchmarks/bench_frame_inputs.py [--frames 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile

from _common import emit, emit_machine, timeit

from sct_core import kitti
from sct_core.config import ExperimentConfig
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.prepare import prepare_sequence
from sct_core.train import FrameDataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10, help="frames timed (each case)")
    args = parser.parse_args()
    if args.frames < 1:
        parser.error(f"--frames must be at least 1, got {args.frames}")
    emit_machine()
    root = ensure_sequences(resolve_root(None), ["0010"]).path
    cfg = dataclasses.replace(ExperimentConfig.tiny(), seqs=("0010",))
    seq = kitti.KittiTracking(root).sequence("0010")
    summary = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SCT_CACHE"] = tmp  # a cold cache of its own: depth and flow, then the tracks
        cache = cache_dir(root) / "training" / "0010"
        for case, K in (("tracks computed", None), ("tracks cached", cfg.pgt.K)):
            prepare_sequence(seq, cache, cfg.flow, progress=False, K=K)
            ds = FrameDataset(root, cfg.seqs, cfg)
            n = min(args.frames, len(ds))
            counter = iter(range(10**9))
            stats = timeit(lambda ds=ds, n=n, c=counter: ds[next(c) % n], repeat=n, warmup=1)
            emit({"bench": "frame_inputs", "case": case, **stats})
            summary.append(f"{case} {stats['median_ms']:.0f} ms")
    print("training frame load: " + ", ".join(summary))


if __name__ == "__main__":
    main()
