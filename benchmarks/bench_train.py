"""Training throughput: steps per second of ``train`` (forward, online pseudo-GT, loss, backward, Adam step) for
each preset on the embedded synthetic sequence 0010 (tracks prepared beforehand, as ``train`` does). A step's time
is its compute (``seconds`` in metrics.jsonl) and its wait for the batch (``data_seconds``: scans, BEV, tracks).

    .venv/bin/python benchmarks/bench_train.py [--steps 6] [--device cpu|cuda] [--presets tiny,kitti]
        [--pgt static.cluster_m=null --pgt complete.recentre=0]   (pseudo-GT settings for every preset, as
        `sct-core train --set pgt.KEY=VALUE` takes them)
        [--against OLD_CHECKOUT] [--rounds 2]

``--against`` runs this benchmark and the older checkout's own copy of it (a clone at another commit), turn
about, ``--rounds`` times each, and prints the ratio of their median seconds per step for each preset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from _common import emit, emit_machine

from sct_core.config import PRESETS
from sct_core.data import ensure_sequences, resolve_root
from sct_core.train import train


def _steps_seconds(checkout: Path, argv: list[str]) -> dict[str, float]:
    """Seconds per step of each preset, from ``checkout``'s own benchmarks/bench_train.py run with ``argv``."""
    script = checkout / "benchmarks" / "bench_train.py"
    out = subprocess.run([sys.executable, str(script), *argv], cwd=checkout, check=True, capture_output=True, text=True)
    recs = [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{"bench": "train"')]
    return {r["case"]: float(r["seconds_per_step"]) for r in recs}


def compare(old: Path, argv: list[str], rounds: int) -> None:
    """This checkout's benchmark against ``old``'s, turn about (the machine's load falls on both alike)."""
    here = Path(__file__).resolve().parents[1]
    got: dict[str, dict[str, list[float]]] = {"new": {}, "old": {}}
    for _ in range(rounds):
        for name, checkout in (("new", here), ("old", old)):
            for case, sec in _steps_seconds(checkout, argv).items():
                got[name].setdefault(case, []).append(sec)
    for case in got["new"]:
        new_s = sorted(got["new"][case])[len(got["new"][case]) // 2]
        old_s = sorted(got["old"][case])[len(got["old"][case]) // 2]
        emit(
            {
                "bench": "train_against",
                "case": case,
                "seconds_per_step": new_s,
                "against_seconds": old_s,
                "against": str(old),
                "ratio": round(old_s / new_s, 2),
            }
        )
        print(f"train {case}: {new_s:.3f} s a step here, {old_s:.3f} s in {old} ({old_s / new_s:.2f}x faster)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--presets", default="tiny,kitti")
    parser.add_argument("--batch", type=int, default=0, help="batch size (0: the preset's)")
    parser.add_argument(
        "--pgt",
        action="append",
        default=[],
        help="pseudo-GT setting KEY=VALUE, e.g. static.cluster_m=null (repeatable)",
    )
    parser.add_argument("--against", type=Path, default=None, help="an older checkout to compare with, turn about")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each checkout with --against")
    args = parser.parse_args()
    if args.against is not None:
        argv = ["--steps", str(args.steps), "--device", args.device, "--presets", args.presets]
        argv += ["--batch", str(args.batch), *(x for item in args.pgt for x in ("--pgt", item))]
        compare(args.against.resolve(), argv, args.rounds)
        return
    pgt = [f"pgt.{item}" for item in args.pgt]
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
        ).with_overrides(pgt)
        with tempfile.TemporaryDirectory() as tmp:
            if args.device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            train(root, Path(tmp) / "run", cfg, device=args.device, progress=False, max_steps=args.steps)
            rows = [json.loads(x) for x in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
        logged = [r for r in rows if r["kind"] == "step"][1:]  # the first step warms up
        median = lambda xs: sorted(xs)[len(xs) // 2] if xs else float("nan")  # noqa: E731
        compute = median([r["seconds"] for r in logged])
        loading = median([r["data_seconds"] for r in logged])
        sec = median([r["seconds"] + r["data_seconds"] for r in logged])
        rec = {
            "bench": "train",
            "case": name,
            "device": args.device,
            "batch": batch,
            "seconds_per_step": round(sec, 4),
            "compute_seconds": round(compute, 4),
            "loading_seconds": round(loading, 4),
            "steps_per_s": round(1 / sec, 3),
            "frames_per_s": round(batch / sec, 3),
            "pgt": pgt,
        }
        if args.device == "cuda":
            rec["max_memory_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
            rec["gpu"] = torch.cuda.get_device_name()
        emit(rec)
        summary.append(f"{name} {rec['steps_per_s']} steps/s (batch {batch})")
    print("train: " + ", ".join(summary) + f" on {args.device}")


if __name__ == "__main__":
    main()
