"""The paper's preset on a GPU, measured in one go (issue 31); run through ``benchmarks/gpu_check.sh``.

On a small synthetic set (generated here, or ``--data`` brought), each case in its own process with its own time
limit:

1. training, the preset (kitti: ResNet-18 + FPN, batch 4, bf16 autocast, online pseudo-GT every step) for
   ``--steps`` steps: steps and frames per second, peak GPU memory, GPU utilisation sampled every 50 ms, and each
   step split as the trainer's own metrics.jsonl rows time it (data wait, network forward, online pseudo-GT,
   backward with the update, the rest);
2. the same at twice and four times the batch (as many frames, so fewer steps);
3. ``torchrun --standalone --nproc_per_node 1 -m sct_core train`` for 3 epochs of 2 steps, killed (SIGKILL) in
   the second epoch and continued with ``--resume``; beside it a DistributedDataParallel smoke (NCCL on CUDA,
   gloo on the CPU) of the trainer's loss, since with one process the trainer itself takes its single-process
   path and never initialises a process group;
4. ``sct-core pseudo-gt --dense`` (sampled on the CPU) and ``sct-core predict`` on a few frames, with their seconds
   a frame;
5. the losses of the first steps on ``--device`` (bf16 autocast off, and on as in case 1) beside a CPU run of the
   same steps: step 1 sees the same weights, batch and draws, so its loss must agree within :data:`LOSS_RTOL`;
   later steps are shown (a pseudo-GT box is a discrete choice, so they may part).

Writes ``gpu_check.json`` (every figure, every step row), ``gpu_check.txt`` (the table) and ``gpu_check.log``
(each case's output) into ``--out``; prints the table last. Exit status 1 when a case failed or a check did not
pass.

    python benchmarks/gpu_check.py --device cuda|cpu [--steps N] [--out DIR] [--data ROOT --seqs 0000,0001]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a plain script, without installing the package
    sys.path.insert(0, str(REPO))

LOSS_RTOL = {"cpu": 1e-4, "fp32": 2e-2, "bf16": 5e-2}
"""Relative tolerance of step 1's loss against the CPU run's: another CPU run (the same kernels); CUDA without
autocast (cuDNN convolutions in TF32, PyTorch's default, round to about 1e-3); CUDA with bf16 autocast (8 bits of
mantissa in the network)."""

FULL_EPOCHS = 300
FULL_SEQS = tuple(f"{i:04d}" for i in range(10))


# ------------------------------------------------------------------------------------------------ child cases
def _experiment(spec: dict):
    """The preset's config with the case's batch, sequences and a step row for every step."""
    from sct_core.config import PRESETS

    cfg = PRESETS[spec["preset"]]()
    t = dataclasses.replace(
        cfg.train,
        epochs=spec["epochs"],
        batch_size=spec["batch"],
        frame_stride=1,
        stride_rotate=False,
        log_every=1,
        amp=spec.get("amp", cfg.train.amp),
    )
    return dataclasses.replace(cfg, seqs=tuple(spec["seqs"]), train=t)


class _GpuSampler:
    """GPU utilisation (%) every 50 ms in a thread (NVML through torch; nothing where it is missing)."""

    def __init__(self, device: str) -> None:
        self.samples: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True) if device == "cuda" else None

    def _run(self) -> None:
        import torch

        while not self._stop.wait(0.05):
            try:
                self.samples.append(int(torch.cuda.utilization()))
            except Exception:  # no NVML here: the figure is left out
                return

    def __enter__(self) -> _GpuSampler:
        if self._thread is not None:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1)


def child_train(spec: dict) -> dict:
    """Train ``spec["steps"]`` steps with :func:`sct_core.train.train` (what ``sct-core train`` runs)."""
    import torch

    from sct_core.train import train

    cfg = _experiment(spec)
    dev = spec["device"]
    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    with _GpuSampler(dev) as gpu:
        train(Path(spec["root"]), Path(spec["run"]), cfg, device=dev, progress=False, max_steps=spec["steps"])
    wall = time.perf_counter() - t0
    rows = [json.loads(x) for x in (Path(spec["run"]) / "metrics.jsonl").read_text().splitlines()]
    out = {"wall_seconds": wall, "rows": [r for r in rows if r["kind"] == "step"], "amp": cfg.train.amp}
    if dev == "cuda":
        out["max_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30
        out["gpu"] = torch.cuda.get_device_name()
        out["gpu_util_mean"] = statistics.fmean(gpu.samples) if gpu.samples else None
    return out


def child_ddp(spec: dict) -> dict:
    """Under torchrun: the trainer's loss and update through DistributedDataParallel for 2 steps (NCCL on CUDA)."""
    import torch
    import torch.distributed as dist

    from sct_core.model import SCTNet
    from sct_core.train import FrameDataset, collate, training_loss

    local = int(os.environ["LOCAL_RANK"])
    dev = torch.device(f"cuda:{local}" if spec["device"] == "cuda" else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    dist.init_process_group(backend)
    cfg = _experiment(spec)
    torch.manual_seed(cfg.train.seed)
    model = SCTNet(cfg.model).to(dev)
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    data = FrameDataset(Path(spec["root"]), cfg.seqs, cfg)
    losses = []
    for step in range(2):
        batch = collate([data[(step * cfg.train.batch_size + k) % len(data)] for k in range(cfg.train.batch_size)])
        gen = torch.Generator().manual_seed(step)
        loss, _ = training_loss(net, batch, cfg, gen, dev, cfg.model)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        mean = loss.detach().clone()
        dist.all_reduce(mean)
        losses.append(float(mean) / dist.get_world_size())
    grads_finite = all(bool(torch.isfinite(p.grad).all()) for p in model.parameters() if p.grad is not None)
    dist.destroy_process_group()
    return {"backend": backend, "world": int(os.environ["WORLD_SIZE"]), "losses": losses, "grads_finite": grads_finite}


def child_predict(spec: dict) -> dict:
    """Seconds a frame of :func:`sct_core.predict.predict_frame` (what ``sct-core predict`` runs per frame)."""
    import torch

    from sct_core import kitti
    from sct_core.checkpoint import checkpoint_settings, load_model
    from sct_core.decoding import DecodeConfig
    from sct_core.predict import predict_frame

    dev = torch.device(spec["device"])
    model, state = load_model(Path(spec["checkpoint"]), dev)
    run = checkpoint_settings(state, spec["checkpoint"])
    seq = kitti.KittiTracking(Path(spec["root"])).sequence(spec["seq"])
    times, boxes = [], 0
    for t in seq.frames("velodyne")[: spec["frames"]]:
        points = seq.velodyne(t).points
        start = time.perf_counter()
        rows = predict_frame(model, points, seq.calib, t, run.bev, DecodeConfig(), dev, seq.image_size, run.pgt)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
        boxes += len(rows)
    return {"seconds": times, "boxes": boxes}


CHILDREN = {"train": child_train, "ddp": child_ddp, "predict": child_predict}


# --------------------------------------------------------------------------------------------- orchestration
class Check:
    def __init__(self, args: argparse.Namespace, work: Path, out: Path) -> None:
        self.args = args
        self.work = work
        self.out = out
        self.log = (out / "gpu_check.log").open("w")
        self.deadline = time.monotonic() + args.total_budget
        self.results: dict = {"device": args.device, "preset": args.preset, "steps": args.steps, "cases": {}}
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        self.env.setdefault("SCT_CACHE", str(work / "cache"))
        self.env["PYTHONUNBUFFERED"] = "1"

    def _limit(self) -> float:
        return max(1.0, min(self.args.case_budget, self.deadline - time.monotonic()))

    def run(self, name: str, cmd: list[str], **kw) -> subprocess.Popen | None:
        """Run one command, its output into the log; None (and the case marked failed) on error or timeout."""
        if time.monotonic() > self.deadline - 5:
            self.fail(name, "skipped: the total time budget is spent")
            return None
        self.log.write(f"\n===== {name}: {' '.join(cmd)}\n")
        self.log.flush()
        t0 = time.perf_counter()
        limit = self._limit()
        proc = subprocess.Popen(cmd, env=self.env, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, **kw)
        try:
            proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            _kill_tree(proc)  # torchrun's workers too, which would hold the GPU
            self.fail(name, f"timed out after {limit:.0f} s")
            return None
        self.log.write(f"===== {name}: exit {proc.returncode} in {time.perf_counter() - t0:.1f} s\n")
        self.log.flush()
        if proc.returncode != 0:
            self.fail(name, f"exit status {proc.returncode} (gpu_check.log)")
            return None
        return proc

    def child(self, name: str, kind: str, spec: dict, launcher: list[str] | None = None) -> dict | None:
        spec_path = self.work / f"{name}.spec.json"
        result_path = self.work / f"{name}.result.json"
        spec_path.write_text(json.dumps({**spec, "result": str(result_path)}))
        cmd = [*(launcher or [sys.executable]), str(Path(__file__).resolve()), "--child", kind, str(spec_path)]
        if self.run(name, cmd) is None or not result_path.is_file():
            if name not in self.results["cases"]:
                self.fail(name, "no result written")
            return None
        return json.loads(result_path.read_text())

    def fail(self, name: str, why: str) -> None:
        self.results["cases"].setdefault(name, {})["error"] = why
        self.log.write(f"===== {name}: FAILED: {why}\n")
        self.log.flush()

    def sct(self, name: str, *argv: str) -> subprocess.Popen | None:
        return self.run(name, [sys.executable, "-m", "sct_core", *argv])

    def torchrun(self, *argv: str) -> list[str]:
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", *argv]


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def step_frames(n_usable: int, batch: int, steps: int) -> list[int]:
    """Frames of each step: every epoch holds ``n_usable`` frames in batches of ``batch``, the last one short."""
    epoch = [batch] * (n_usable // batch) + ([n_usable % batch] if n_usable % batch else [])
    return (epoch * (steps // len(epoch) + 1))[:steps]


def train_figures(res: dict, batch: int, n_usable: int) -> dict:
    """Throughput and the step split, from the step rows after the first (cuDNN's tuning and the first
    allocations fall in step 1)."""
    rows = res["rows"][1:] or res["rows"]
    frames = step_frames(n_usable, batch, len(res["rows"]))[-len(rows) :]
    step_s = [r["seconds"] + r["data_seconds"] for r in rows]
    split = {}
    for key in ("data_seconds", "forward_seconds", "pgt_seconds", "backward_seconds"):
        split[key] = _median([r[key] for r in rows if key in r])
    split["other_seconds"] = _median(
        [
            r["seconds"] - r.get("forward_seconds", 0) - r.get("pgt_seconds", 0) - r.get("backward_seconds", 0)
            for r in rows
        ]
    )
    total = sum(step_s)
    fig = {
        "batch": batch,
        "steps": len(res["rows"]),
        "steps_timed": len(rows),
        "seconds_per_step": _median(step_s),
        "steps_per_s": len(rows) / total if total > 0 else None,
        "frames_per_s": sum(frames) / total if total > 0 else None,
        **split,
        "wall_seconds": res["wall_seconds"],
        "amp": res["amp"],
        "losses": [r["loss"] for r in res["rows"]],
        "rows": res["rows"],
    }
    for key in ("max_memory_gib", "gpu", "gpu_util_mean"):
        if key in res:
            fig[key] = res[key]
    return fig


def _logged_rows(metrics: Path) -> dict | None:
    """The step rows a train case logged before it stopped, as :func:`child_train` returns them; None if none."""
    rows = []
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # the line it was writing
                pass
    rows = [r for r in rows if r.get("kind") == "step"]
    return {"rows": rows, "wall_seconds": None, "amp": None} if rows else None


def make_data(check: Check, args: argparse.Namespace) -> tuple[Path, list[str]] | None:
    """The data set: ``--data`` as it is, else ``--synth-seqs`` of ``--frames`` frames generated into the work dir;
    then every sequence's tracks cached (the trainer would do it before its first step, untimed, anyway)."""
    from sct_core import kitti
    from sct_core.kitti import seq_names

    if args.data is not None:
        root = Path(args.data).resolve()
        seqs = seq_names(args.seqs) if args.seqs else kitti.KittiTracking(root).sequences()
    else:
        root = check.work / "data"
        seqs = seq_names(args.synth_seqs)
        t0 = time.perf_counter()
        synth = ["synth", "--out", str(root), "--seqs", ",".join(seqs), "--frames", str(args.frames), "--workers", "0"]
        if check.sct("synth", *synth) is None:
            return None
        check.results["synth_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    workers = str(max(1, min(len(os.sched_getaffinity(0)), 16)))
    for s in seqs:
        if check.sct(f"prepare_{s}", "prepare", "--seq", s, "--root", str(root), "--workers", workers) is None:
            return None
    check.results["prepare_seconds"] = time.perf_counter() - t0
    return root, seqs


def usable_frames(root: Path, seqs: list[str], K: int) -> int:
    from sct_core import kitti

    ds = kitti.KittiTracking(root)
    return sum(len(ds.sequence(s).frames_with_successors(K)) for s in seqs)


def view_root(root: Path, seq: str, frames: int, dest: Path) -> Path:
    """A KITTI root showing sequence ``seq`` with the scans of its first ``frames`` frames only (links), so that
    ``sct-core predict``, which predicts a whole sequence, predicts a few frames (the others: no scan, skipped)."""
    src = root / "training"
    for entry in src.iterdir():
        if entry.name != "velodyne":
            (dest / "training").mkdir(parents=True, exist_ok=True)
            (dest / "training" / entry.name).symlink_to(entry.resolve())
    scans = sorted((src / "velodyne" / seq).glob("*.bin"))[:frames]
    (dest / "training" / "velodyne" / seq).mkdir(parents=True)
    for scan in scans:
        (dest / "training" / "velodyne" / seq / scan.name).symlink_to(scan.resolve())
    return dest


def main_check(args: argparse.Namespace) -> int:
    from sct_core.config import PRESETS
    from sct_core.synth.generate import KITTI_TRACKING_FRAMES

    out = Path(args.out or os.environ.get("OUT") or tempfile.mkdtemp(prefix="gpu_check_out_")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="gpu_check_work_"))
    check = Check(args, work, out)
    t_start = time.perf_counter()
    try:
        _run_cases(check, args, PRESETS, KITTI_TRACKING_FRAMES)
    finally:
        check.results["total_seconds"] = time.perf_counter() - t_start
        failed = sorted(k for k, v in check.results["cases"].items() if "error" in v)
        check.results["failed"] = failed
        (out / "gpu_check.json").write_text(json.dumps(check.results, indent=1))
        table = render_table(check.results)
        (out / "gpu_check.txt").write_text(table + "\n")
        check.log.close()
        if not args.keep_work:
            shutil.rmtree(work, ignore_errors=True)
        print(f"figures: {out / 'gpu_check.json'}, log: {out / 'gpu_check.log'}")
        print(table)
    return 1 if failed else 0


def _run_cases(check: Check, args: argparse.Namespace, presets: dict, kitti_frames: dict) -> None:
    import torch

    res = check.results
    res["torch"] = torch.__version__
    res["python"] = sys.version.split()[0]
    res["cpus"] = len(os.sched_getaffinity(0))
    if args.device == "cuda":
        if not torch.cuda.is_available():
            check.fail("cuda", "torch sees no CUDA device")
            return
        res["gpu"] = torch.cuda.get_device_name()
    data = make_data(check, args)
    if data is None:
        return
    root, seqs = data
    cfg0 = presets[args.preset]()
    K = cfg0.pgt.K
    base_batch = args.batch or cfg0.train.batch_size
    n_usable = usable_frames(root, seqs, K)
    res["data"] = {"root": str(root), "seqs": seqs, "usable_frames": n_usable}
    common = {"preset": args.preset, "root": str(root), "seqs": seqs}

    # 1, 2: training throughput at the preset's batch and at 2x and 4x (as many frames, so fewer steps)
    ckpt = None
    epochs_1 = math.ceil(args.steps * base_batch / n_usable) + 1
    for mult in (1, 2, 4):
        batch = base_batch * mult
        steps = args.steps if mult == 1 else max(2, round(args.steps / mult))
        epochs = math.ceil(steps * batch / n_usable) + 1
        name = f"train_b{batch}"
        spec = {**common, "device": args.device, "batch": batch, "steps": steps, "epochs": epochs}
        got = check.child(name, "train", {**spec, "run": str(check.work / name)})
        if got is None:  # timed out or failed: the figures of the steps it logged, beside its error
            got = _logged_rows(check.work / name / "metrics.jsonl")
            if got is not None:
                res["cases"][name].update(train_figures(got, batch, n_usable))
        else:
            res["cases"][name] = train_figures(got, batch, n_usable)
            if mult == 1:
                ckpt = check.work / name / "model.pt"

    # 5: the first steps' losses beside a CPU run (bf16 on is case 1 itself)
    n_cmp = min(args.compare_steps, args.steps)
    # The same epochs as case 1: the cosine schedule, and so every step's learning rate, is the same.
    cmp_spec = {**common, "batch": base_batch, "steps": n_cmp, "epochs": epochs_1}
    ref = check.child("loss_cpu", "train", {**cmp_spec, "device": "cpu", "run": str(check.work / "loss_cpu")})
    off = None
    if args.device != "cpu":  # on the CPU autocast is off anyway: that run would be loss_cpu again
        off_spec = {**cmp_spec, "device": args.device, "amp": False, "run": str(check.work / "loss_off")}
        off = check.child("loss_amp_off", "train", off_spec)
    on = res["cases"].get(f"train_b{base_batch}")
    if ref is not None:
        ref_losses = [r["loss"] for r in ref["rows"]]
        cmp: dict = {"cpu": ref_losses, "steps": n_cmp}
        runs = {"amp_on": on and on["losses"][:n_cmp]}
        if args.device != "cpu":
            runs["amp_off"] = off and [r["loss"] for r in off["rows"]]
        for key, losses in runs.items():
            if not losses:
                continue
            kind = "cpu" if args.device == "cpu" else ("bf16" if key == "amp_on" and cfg0.train.amp else "fp32")
            rel = [abs(a - b) / max(abs(b), 1e-12) for a, b in zip(losses, ref_losses, strict=False)]
            cmp[key] = {"losses": losses, "rel_diff": rel, "rtol_step1": LOSS_RTOL[kind], "tolerance_of": kind}
            cmp[key]["passed"] = bool(rel) and all(map(math.isfinite, losses)) and rel[0] <= LOSS_RTOL[kind]
        res["cases"]["loss_compare"] = cmp
        if not all(k in cmp and cmp[k]["passed"] for k in runs):
            check.fail("loss_compare", "step 1's loss differs from the CPU run's beyond the tolerance, or a run failed")

    # 3: torchrun, killed in epoch 2 of 3, then --resume; and the DDP smoke
    seq = seqs[0]
    n_seq = usable_frames(root, [seq], K)
    stride = max(1, n_seq // (2 * base_batch))
    run_dir = check.work / "torchrun"
    train_argv = ["-m", "sct_core", "train", "--preset", args.preset, "--root", str(root), "--seqs", seq]
    train_argv += ["--out", str(run_dir), "--epochs", "3", "--device", args.device, "--batch-size", str(base_batch)]
    train_argv += ["--set", f"train.frame_stride={stride}", "train.log_every=1"]
    res["cases"]["torchrun_resume"] = resumed = {"seq": seq, "frame_stride": stride}
    killed = torchrun_killed(check, check.torchrun(*train_argv), run_dir / "metrics.jsonl")
    if killed is not None:
        resumed["killed_at_step"] = killed
        back = ["-m", "sct_core", "train", "--out", str(run_dir), "--root", str(root), "--device", args.device]
        if check.run("torchrun_resume", check.torchrun(*back, "--resume")) is not None:
            rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
            epochs = [r["epoch"] for r in rows if r["kind"] == "epoch"]
            steps = [r["step"] for r in rows if r["kind"] == "step"]
            resumed.update(epochs=epochs, steps=steps, losses=[r["loss"] for r in rows if r["kind"] == "step"])
            resumed["passed"] = epochs == [0, 1, 2] and steps == list(range(1, len(steps) + 1))
            if not resumed["passed"]:
                check.fail("torchrun_resume", f"metrics after --resume: epochs {epochs}, steps {steps}")
    ddp = check.child(
        "ddp",
        "ddp",
        {**common, "seqs": [seq], "device": args.device, "batch": base_batch, "epochs": 1},
        launcher=check.torchrun(),
    )
    if ddp is not None:
        ddp["passed"] = ddp["grads_finite"] and all(map(math.isfinite, ddp["losses"]))
        res["cases"]["ddp"] = ddp
        if not ddp["passed"]:
            check.fail("ddp", "a loss or a gradient is not finite")

    # 4: pseudo-gt (--dense on CUDA) and predict on a few frames, the tensors on --device
    if ckpt is None or not ckpt.is_file():
        check.fail("pseudo_gt", "no model.pt (train case failed)")
        return
    pg = check.work / "pseudo_gt"
    pg_argv = ["pseudo-gt", "--seq", seq, "--root", str(root), "--out", str(pg), "--frames", f"0:{args.frames_infer}"]
    pg_argv += ["--checkpoint", str(ckpt), "--device", args.device] + (["--dense"] if args.dense else [])
    if check.sct("pseudo_gt", *pg_argv):
        summary = json.loads((pg / "summary.json").read_text())
        res["cases"]["pseudo_gt"] = {
            "mode": summary["mode"],
            "frames": summary["n_frames"],
            "seconds_per_frame": summary["seconds_per_frame"],
            "n_positive": summary["n_positive"],
        }
    view = view_root(root, seq, args.frames_infer, check.work / "view")
    pred = check.work / "predict"
    cli = check.sct(
        "predict_cli",
        "predict",
        "--checkpoint",
        str(ckpt),
        "--seq",
        seq,
        "--root",
        str(view),
        "--out",
        str(pred),
        "--device",
        args.device,
    )
    timed = check.child(
        "predict",
        "predict",
        {"device": args.device, "checkpoint": str(ckpt), "root": str(root), "seq": seq, "frames": args.frames_infer},
    )
    if timed is not None:
        secs = timed["seconds"][1:] or timed["seconds"]
        res["cases"]["predict"] = {
            "frames": len(timed["seconds"]),
            "seconds_per_frame": _median(secs),
            "boxes": timed["boxes"],
            "cli_ok": cli is not None,
        }
        if cli is not None:
            record = json.loads((pred / "predict.json").read_text())["sequences"][seq]
            res["cases"]["predict"].update(cli_frames=record["frames"], cli_boxes=record["boxes"])

    # the paper's schedule, projected from case 1
    first = res["cases"].get(f"train_b{base_batch}")
    if first and first.get("frames_per_s"):
        frames = sum(kitti_frames[s] - K for s in FULL_SEQS)
        hours = FULL_EPOCHS * frames / first["frames_per_s"] / 3600
        res["projection"] = {
            "epochs": FULL_EPOCHS,
            "frames_per_epoch": frames,
            "hours_one_card": hours,
            "hours_eight_cards": hours / 8,
            "assumes": "case 1's frames per second, each card batch 4, linear scaling to 8 cards (not measured)",
        }


def _tree(pid: int) -> list[int]:
    """``pid`` and every process below it (torchrun starts its workers in sessions of their own, so a process
    group alone misses them); read from /proc."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(parents.get(p, []))
    return out


def _kill_tree(proc: subprocess.Popen) -> None:
    for p in _tree(proc.pid):
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()


def torchrun_killed(check: Check, cmd: list[str], metrics: Path) -> int | None:
    """Start ``cmd``, SIGKILL it and every process it started once a step of the second epoch is logged (the first
    epoch's checkpoint is then on disk); the step it was killed after, or None (case failed)."""
    name = "torchrun_train"
    check.log.write(f"\n===== {name}: {' '.join(cmd)}\n")
    check.log.flush()
    proc = subprocess.Popen(
        cmd, env=check.env, cwd=REPO, stdout=check.log, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.monotonic() + check._limit()
    try:
        while time.monotonic() < deadline:
            rows = []
            if metrics.is_file():
                for line in metrics.read_text().splitlines():
                    try:
                        rows.append(json.loads(line))
                    except json.JSONDecodeError:
                        pass
            second = [r for r in rows if r.get("kind") == "step" and r.get("epoch") == 1]
            if second:
                _kill_tree(proc)
                check.log.write(f"===== {name}: killed after step {second[-1]['step']}\n")
                return int(second[-1]["step"])
            if proc.poll() is not None:
                check.fail(name, f"ended (status {proc.returncode}) before its second epoch")
                return None
            time.sleep(0.02)
        check.fail(name, "timed out before its second epoch")
        return None
    finally:
        if proc.poll() is None:
            _kill_tree(proc)


# ------------------------------------------------------------------------------------------------------ table
def _f(v: object, fmt: str = ".3g", scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, fmt) if isinstance(v, float | int) else str(v)


def render_table(res: dict) -> str:
    cases = res["cases"]
    where = res.get("gpu") or f"cpu ({res.get('cpus', '?')} cores)"
    lines = [f"gpu_check on {res['device']}: {where}; preset {res['preset']}; torch {res.get('torch', '?')}"]
    lines.append(
        f"{'case':<14}{'steps':>6}{'steps/s':>9}{'frames/s':>10}{'peak GiB':>9}{'GPU %':>7}"
        f"{'data':>7}{'fwd':>7}{'pgt':>7}{'bwd':>7}{'other':>7}   (ms a step, median)"
    )
    for name, c in cases.items():
        if not name.startswith("train_b") or "steps" not in c:
            continue
        lines.append(
            f"{name:<14}{c['steps']:>6}{_f(c['steps_per_s']):>9}{_f(c['frames_per_s']):>10}"
            f"{_f(c.get('max_memory_gib'), '.2f'):>9}{_f(c.get('gpu_util_mean'), '.0f'):>7}"
            + "".join(
                f"{_f(c[k], '.0f', 1e3):>7}"
                for k in ("data_seconds", "forward_seconds", "pgt_seconds", "backward_seconds", "other_seconds")
            )
        )
    if "loss_compare" in cases and "cpu" in cases["loss_compare"]:
        c = cases["loss_compare"]
        lines.append(f"losses, first {c['steps']} steps, CPU: " + ", ".join(f"{x:.5g}" for x in c["cpu"]))
        for key in ("amp_off", "amp_on"):
            if key in c:
                d = c[key]
                lines.append(
                    f"  {res['device']} {key.replace('_', ' ')}: "
                    + ", ".join(f"{x:.5g}" for x in d["losses"])
                    + f"; step 1 rel diff {d['rel_diff'][0]:.1e} <= {d['rtol_step1']:.0e} ({d['tolerance_of']}): "
                    + ("pass" if d["passed"] else "FAIL")
                )
    tr = cases.get("torchrun_resume", {})
    if "passed" in tr:
        lines.append(
            f"torchrun 1 process, killed after step {tr['killed_at_step']}, --resume: epochs {tr['epochs']}, "
            f"{len(tr['steps'])} steps: " + ("pass" if tr["passed"] else "FAIL")
        )
    if "passed" in cases.get("ddp", {}):
        d = cases["ddp"]
        lines.append(
            f"DDP smoke ({d['backend']}, world {d['world']}): losses "
            + ", ".join(f"{x:.5g}" for x in d["losses"])
            + ": "
            + ("pass" if d["passed"] else "FAIL")
        )
    if "seconds_per_frame" in cases.get("pseudo_gt", {}):
        c = cases["pseudo_gt"]
        lines.append(f"pseudo-gt ({c['mode']}): {_f(c['seconds_per_frame'], '.3f')} s a frame ({c['frames']} frames)")
    if "predict" in cases and "seconds_per_frame" in cases["predict"]:
        c = cases["predict"]
        lines.append(
            f"predict: {_f(c['seconds_per_frame'], '.3f')} s a frame ({c['frames']} frames, {c['boxes']} boxes; "
            f"CLI {'ok' if c['cli_ok'] else 'FAILED'})"
        )
    if "projection" in res:
        p = res["projection"]
        lines.append(
            f"projected {p['epochs']} epochs of 0000-0009 ({p['frames_per_epoch']} frames each): "
            f"{p['hours_one_card']:.1f} h on one card, {p['hours_eight_cards']:.1f} h on eight (linear, assumed)"
        )
    for name, c in cases.items():
        if "error" in c:
            lines.append(f"FAILED {name}: {c['error']}")
    lines.append(
        f"total {_f(res.get('total_seconds'), '.0f')} s; "
        + ("all passed" if not res.get("failed") else f"{len(res['failed'])} failed: {', '.join(res['failed'])}")
    )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    p.add_argument("--steps", type=int, default=None, help="steps of case 1 (default: 60 on cuda, 2 on cpu)")
    p.add_argument("--preset", default=None, help="default: kitti on cuda, tiny on cpu (kitti takes 9 s a step there)")
    p.add_argument("--out", default=None, help="figures folder (default: $OUT, else a new temp folder)")
    p.add_argument("--data", default=None, help="a KITTI tracking root to use instead of generating one")
    p.add_argument("--seqs", default=None, help="with --data: its sequences to use (default: all)")
    p.add_argument("--synth-seqs", default=None, help="sequences to generate (default: 0000-0003 cuda, 0000 cpu)")
    p.add_argument("--frames", type=int, default=None, help="frames per generated sequence (35 cuda, 5 cpu)")
    p.add_argument("--frames-infer", type=int, default=None, help="frames of pseudo-gt and predict (6 cuda, 2 cpu)")
    p.add_argument(
        "--batch",
        type=int,
        default=None,
        help="batch of case 1, 2x and 4x in case 2 (default: the preset's on cuda, 1 on cpu)",
    )
    p.add_argument(
        "--dense",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="pseudo-gt --dense (default: on cuda; on cpu a dense frame takes 20 s, so sampled)",
    )
    p.add_argument("--compare-steps", type=int, default=3, help="steps whose losses are compared with the CPU's")
    p.add_argument("--case-budget", type=float, default=150.0, help="seconds any one case may take")
    p.add_argument("--total-budget", type=float, default=540.0, help="seconds for everything")
    p.add_argument("--keep-work", action="store_true", help="keep the work folder (runs, data)")
    args = p.parse_args(argv)
    cuda = args.device == "cuda"
    args.steps = args.steps or (60 if cuda else 2)
    args.preset = args.preset or ("kitti" if cuda else "tiny")
    args.synth_seqs = args.synth_seqs or ("0000-0003" if cuda else "0000")
    args.frames = args.frames or (35 if cuda else 5)
    args.batch = args.batch or (None if cuda else 1)
    args.dense = cuda if args.dense is None else args.dense
    args.frames_infer = args.frames_infer or (6 if cuda else 2)
    return args


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        spec = json.loads(Path(sys.argv[3]).read_text())
        result = CHILDREN[sys.argv[2]](spec)
        if int(os.environ.get("RANK", 0)) == 0:
            Path(spec["result"]).write_text(json.dumps(result))
        return 0
    return main_check(parse_args())


if __name__ == "__main__":
    sys.exit(main())
