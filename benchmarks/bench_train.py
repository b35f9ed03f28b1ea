"""Training throughput: steps per second of ``train`` (forward, online pseudo-GT, loss, backward, Adam step) for
each preset on the embedded synthetic sequence 0010 (tracks prepared beforehand, as ``train`` does).

    .venv/bin/python benchmarks/bench_train.py [--steps 6] [--device cpu|cuda] [--presets tiny,kitti]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import torch
from _common import emit, emit_machine

from sct_core.data import ensure_sequences, resolve_root
from sct_core.train import PRESETS, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", default="tiny,kitti")
    parser.add_argument("--batch", type=int, default=0, help="batch size (0: the preset's)")
    args = parser.parse_args()
    emit_machine()
    root = ensure_sequences(resolve_root(None), ["0010"]).path
    summary = []
    for name in args.presets.split(","):
        cfg = PRESETS[name]()
        batch = args.batch or cfg.train.batch_size
        cfg = dataclasses.replace(
            cfg,
            seqs=("0010",),
            train=dataclasses.replace(cfg.train, epochs=1, batch_size=batch, frame_stride=1, log_every=1),
        )
        with tempfile.TemporaryDirectory() as tmp:
            if args.device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            train(root, Path(tmp) / "run", cfg, device=args.device, progress=False, max_steps=args.steps)
            rows = [json.loads(x) for x in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
        steps = [r["seconds"] for r in rows if r["kind"] == "step"][1:]  # the first step warms up
        sec = sorted(steps)[len(steps) // 2] if steps else float("nan")
        rec = {
            "bench": "train",
            "case": name,
            "device": args.device,
            "batch": batch,
            "seconds_per_step": round(sec, 4),
            "steps_per_s": round(1 / sec, 3),
            "frames_per_s": round(batch / sec, 3),
        }
        if args.device == "cuda":
            rec["max_memory_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
            rec["gpu"] = torch.cuda.get_device_name()
        emit(rec)
        summary.append(f"{name} {rec['steps_per_s']} steps/s (batch {batch})")
    print("train: " + ", ".join(summary) + f" on {args.device}")


if __name__ == "__main__":
    main()
