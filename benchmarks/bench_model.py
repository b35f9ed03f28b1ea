"""Benchmark of sct_core.model.SCTNet at the paper's grid (608 x 608 -> 152 x 152): forward and forward+backward.

For each preset (tiny, kitti) and batch size (1, 4): inference forward (eval mode, ``torch.inference_mode``) and a
training step's forward + backward (train mode, a scalar loss on the decoded output, gradients zeroed by setting
them to None); times per call and per frame, and the parameter counts. On CUDA the model runs under
``torch.autocast`` (bf16 by default, ``--amp fp16`` or ``--amp none``) and each call ends with
``torch.cuda.synchronize()`` so that the wall clock covers the kernels.

    .venv/bin/python benchmarks/bench_model.py                 # CPU
    .venv/bin/python benchmarks/bench_model.py --device cuda   # GPU, bf16 autocast
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable

import torch
from _common import emit, emit_machine, timeit

from sct_core.model import ModelConfig, SCTNet, decode

PRESETS = {"tiny": ModelConfig.tiny, "kitti": ModelConfig.kitti}


def _timed(fn: Callable[[], object], device: torch.device) -> Callable[[], object]:
    if device.type != "cuda":
        return fn

    def run() -> object:
        result = fn()
        torch.cuda.synchronize(device)
        return result

    return run


def make_cases(
    model: SCTNet,
    cfg: ModelConfig,
    bev: torch.Tensor,
    autocast: Callable[[], contextlib.AbstractContextManager],
) -> list[tuple[str, Callable[[], object], bool]]:
    """``(case, fn, train_mode)``: inference forward, and a training step's forward + backward."""

    def forward() -> object:
        with torch.inference_mode(), autocast():
            return model(bev)

    def forward_backward() -> object:
        model.zero_grad(set_to_none=True)
        with autocast():
            out = model(bev)
            dec = decode(out, cfg)
            loss = dec["offset"].square().mean() + dec["kappa"].mean() + dec["yaw"].square().mean()
        loss.backward()
        return loss

    return [("forward", forward, False), ("forward_backward", forward_backward, True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--amp", default="bf16", choices=["bf16", "fp16", "none"], help="autocast dtype on CUDA")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 4])
    parser.add_argument("--repeat-tiny", type=int, default=5, help="timed calls per tiny case (median)")
    parser.add_argument("--repeat-kitti", type=int, default=3, help="timed calls per kitti case (median)")
    parser.add_argument("--kitti-max-batch", type=int, default=None, help="skip larger kitti batches (CPU: 1)")
    parser.add_argument("--warmup", type=int, default=1)
    args = parser.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda requested but CUDA is not available")
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16, "none": None}[args.amp]
    use_amp = device.type == "cuda" and amp_dtype is not None
    kitti_max_batch = args.kitti_max_batch
    if kitti_max_batch is None:
        kitti_max_batch = 1 if device.type == "cpu" else max(args.batches)

    info = emit_machine()
    if device.type == "cuda":
        emit({"gpu": torch.cuda.get_device_name(device), "amp": args.amp})
    torch.backends.cudnn.benchmark = True

    def autocast() -> contextlib.AbstractContextManager:
        return torch.autocast("cuda", dtype=amp_dtype) if use_amp else contextlib.nullcontext()

    summary = []
    for preset in args.presets:
        cfg = PRESETS[preset]()
        torch.manual_seed(0)
        model = SCTNet(cfg).to(device)
        n_params = model.num_parameters()
        emit({"bench": "model", "preset": preset, "case": "num_parameters", "value": n_params})
        repeat = args.repeat_tiny if preset == "tiny" else args.repeat_kitti
        for batch in args.batches:
            if preset == "kitti" and batch > kitti_max_batch:
                emit({"bench": "model", "preset": preset, "batch": batch, "case": "skipped", "why": "slow on CPU"})
                continue
            cases = make_cases(model, cfg, torch.rand(batch, 3, 608, 608, device=device), autocast)
            for case, fn, train in cases:
                model.train(train)
                stats = timeit(_timed(fn, device), repeat, warmup=args.warmup)
                per_frame = round(stats["median_ms"] / batch, 3)
                emit(
                    {
                        "bench": "model",
                        "preset": preset,
                        "device": str(device),
                        "amp": args.amp if use_amp else "none",
                        "batch": batch,
                        "input": [batch, 3, 608, 608],
                        "case": case,
                        **stats,
                        "per_frame_ms": per_frame,
                    }
                )
                summary.append(f"{preset} b{batch} {case} {per_frame:.1f} ms/frame")
        summary.append(f"{preset} {n_params / 1e6:.2f} M params")
    where = f"{device}" + (f" ({args.amp} autocast)" if use_amp else "")
    print(f"SCTNet on {where}, {info.get('torch_threads')} torch threads: " + "; ".join(summary))


if __name__ == "__main__":
    main()
