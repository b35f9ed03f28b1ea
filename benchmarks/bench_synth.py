"""Synthetic KITTI generation: frames per second (one and all workers) and disk use per frame by modality.

.venv/bin/python benchmarks/bench_synth.py [--frames 6]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import emit, emit_machine

from sct_core.synth.generate import SynthConfig, generate


def _mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=6)
    args = parser.parse_args()
    info = emit_machine()
    summary = {}
    for workers in (1, int(info["cores_usable"])):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            start = time.perf_counter()
            generate(root, ["0010"], SynthConfig(frames=args.frames, workers=workers), progress=False)
            seconds = time.perf_counter() - start
            rec = {
                "bench": "synth",
                "case": f"workers={workers}",
                "frames": args.frames,
                "frames_per_s": round(args.frames / seconds, 3),
            }
            split = root / "training"
            for modality in ("velodyne", "image_02", "flow_02", "depth_02"):
                rec[f"mb_per_frame_{modality}"] = round(_mb(split / modality) / args.frames, 3)
            rec["mb_per_frame_total"] = round(_mb(split) / args.frames, 3)
            emit(rec)
            summary[workers] = rec
    one, many = summary[1], summary[max(summary)]
    print(
        f"synth: {one['frames_per_s']:.2f} frames/s on 1 worker, {many['frames_per_s']:.2f} on {max(summary)}; "
        f"{one['mb_per_frame_total']:.2f} MB/frame"
    )


if __name__ == "__main__":
    main()
