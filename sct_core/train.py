"""Self-supervised training (paper: "Loss Formulation" and "Experiments": sequences 0000-0009, Adam 1e-3, cosine
annealing, 300 epochs).

Every step: the current model predicts the dense box image B~ for a batch of BEV images; pseudo-GT is generated
online from it (:func:`sct_core.pseudo_gt.pseudo_gt_frame`: sampling, crops, cached point tracks, box fitting,
scoring); the loss compares the predictions at the drawn pixels with their pseudo-GT (:func:`sct_core.loss.sct_loss`).

Run folder ``RUN/``:

    config.json        the resolved experiment config
    metrics.jsonl      one JSON line per logged step and per epoch (loss terms, |U+|, |U-|, anchors, lr, timing)
    curves.png         loss and |U+| curves, redrawn after every epoch
    checkpoint.pt      the latest epoch: model, optimiser, scheduler, epoch, step, RNG states, configs; written to a
                       temporary file and renamed, so a killed run never leaves half a checkpoint
    model.pt           the model alone (weights and its config), for ``predict`` and the viewer

``--resume`` restarts from ``checkpoint.pt`` exactly: the data order of an epoch and the draws of every step are
seeded by (seed, epoch, step), so a resumed run repeats the interrupted epoch with the same numbers an
uninterrupted one computes. Under ``torchrun`` the same command trains data-parallel (DistributedDataParallel),
rank 0 writing the run folder.

Interruptions. A run killed at any instant (Ctrl-C, SIGKILL, a lost machine) keeps its last finished epoch:

- checkpoint.pt and model.pt are only ever replaced by a rename (``_atomic_save``); Ctrl-C is held back while an
  epoch's metrics line, checkpoint.pt and model.pt are written, so it never lands between them;
- ``--resume`` first cuts metrics.jsonl back to the epochs of the checkpoint (a killed run may have logged steps
  of the epoch it did not finish, or a half line), and rewrites model.pt if a kill left it an epoch behind; the
  file then reads as one uninterrupted run, line for line (timings aside);
- a new run (no checkpoint.pt yet) starts metrics.jsonl afresh, dropping what a first epoch killed early logged;
- on Ctrl-C :func:`train` raises KeyboardInterrupt with a one-line message (what was kept; ``--resume``
  continues) that ``sct-core`` prints before exiting with status 130.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader, Dataset

from sct_core import kitti
from sct_core.bev import encode_bev
from sct_core.checkpoint import (
    _atomic_save,
    _read_checkpoint,
    save_model,
)
from sct_core.config import ExperimentConfig, TrainConfig
from sct_core.data import cache_dir
from sct_core.loss import (
    footprint_box_loss,
    footprint_pixels,
    gather_pixels,
    iou_kappa_target,
    sct_loss,
)
from sct_core.model import ModelConfig, SCTNet, decode
from sct_core.outputs import atomic_write
from sct_core.prepare import PreparedSequence, prepare_sequence
from sct_core.pseudo_gt import PseudoGT, pseudo_gt_frame
from sct_core.workers import sigint_deferred


def epoch_frames(n_usable: dict[str, int], stride: int, rotate: bool, epoch: int) -> list[tuple[str, int]]:
    """The (seq, t) training frames of one epoch.

    Args:
        n_usable: sequence -> number of frames usable (with K frames after them); the picks are indices 0 .. n - 1
            into them (the frames themselves where none is missing).
        stride: ``train.frame_stride``.
        rotate: ``train.stride_rotate``: epoch e takes t = e mod stride, e mod stride + stride, ... (floor(n /
            stride) frames of each sequence, the same number in every epoch; a sequence shorter than the stride
            gives one frame, t = (e mod stride) mod n); else t = 0, stride, 2 stride, ...
        epoch: the epoch (0-based).
    """
    if rotate:
        off = epoch % stride
        return [(s, (off + k * stride) % n) for s, n in n_usable.items() if n > 0 for k in range(max(1, n // stride))]
    return [(s, t) for s, n in n_usable.items() for t in range(0, n, stride)]


class FrameDataset(Dataset):
    """(seq, t) training frames with K frames after them: BEV image, cached tracks, calibration."""

    def __init__(self, root: Path, seqs: tuple[str, ...], cfg: ExperimentConfig, split: str = "training") -> None:
        self.root = Path(root)
        self.cfg = cfg
        self.prepared: dict[str, PreparedSequence] = {}
        self._usable: dict[str, list[int]] = {}
        """Sequence -> its frames whose scans t..t+K all exist (the others are skipped, as every command does)."""
        self.items: list[tuple[str, int]] = []
        """(seq, t) of the epoch under way, set with :attr:`epoch`."""
        self.skipped: dict[str, list[int]] = {}
        """Sequence -> its frames left out for a missing scan at t..t+K (only sequences with such frames)."""
        ds = kitti.KittiTracking(self.root, split)
        for s in seqs:
            seq = ds.sequence(s)
            self.prepared[s] = PreparedSequence(seq, cache_dir(self.root) / split / s, cfg.flow)
            self._usable[s] = seq.frames_with_successors(cfg.pgt.K)
            gaps = sorted(set(range(seq.num_frames - cfg.pgt.K)) - set(self._usable[s]))
            if gaps:
                self.skipped[s] = gaps
        self.epoch = 0
        if not self.items:
            raise ValueError(f"no training frames with {cfg.pgt.K} frames after them in sequences {list(seqs)}")

    @property
    def epoch(self) -> int:
        """The epoch under way (set by the training loop): the draws of ``train.drop_points`` depend on it, and
        with ``train.stride_rotate`` the frames too."""
        return self._epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self._epoch = value
        counts = {s: len(frames) for s, frames in self._usable.items()}
        picks = epoch_frames(counts, self.cfg.train.frame_stride, self.cfg.train.stride_rotate, value)
        self.items = [(s, self._usable[s][i]) for s, i in picks]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        s, t = self.items[i]
        p = self.prepared[s]
        points = p.seq.velodyne(t).points
        tracks, points_t = p.pseudo_gt_inputs(t, self.cfg.pgt.K, self.cfg.bev, points)
        seen = points
        T_cam_velo = p.seq.calib.T_cam_velo
        if self.cfg.train.drop_points > 0:
            rng = np.random.default_rng((self.cfg.train.seed, self.epoch, i))
            seen = points[rng.random(len(points)) >= self.cfg.train.drop_points]
        item = {
            "bev": torch.from_numpy(encode_bev(seen, self.cfg.bev)),
            "positions": torch.from_numpy(tracks.positions),
            "T_cam_velo": torch.from_numpy(T_cam_velo).float(),
            "seq": s,
            "frame": t,
            "points_t": torch.from_numpy(points_t),
        }
        return item


def collate(items: list[dict]) -> dict:
    return {
        "bev": torch.stack([it["bev"] for it in items]),
        "positions": [it["positions"] for it in items],
        "T_cam_velo": [it["T_cam_velo"] for it in items],
        "seq": [it["seq"] for it in items],
        "frame": [it["frame"] for it in items],
        "points_t": [it["points_t"] for it in items],
    }


# ------------------------------------------------------------------------------------------------------- steps
def _read(target: PseudoGT, footprint: tuple[torch.Tensor, ...] | None) -> list[torch.Tensor]:
    """The flat pixel indices at which the loss reads a frame's raw output: its drawn pixels, its footprints'."""
    return [target.pixel_index] if footprint is None else [target.pixel_index, footprint[3]]


def training_loss(
    model: torch.nn.Module,
    batch: dict,
    cfg: ExperimentConfig,
    generator: torch.Generator,
    device: torch.device,
    model_cfg: ModelConfig,
) -> tuple[torch.Tensor, dict]:
    """One batch: forward, online pseudo-GT per frame, loss. Returns (loss, statistics)."""
    bev = batch["bev"].to(device, non_blocking=True)
    use_amp = cfg.train.amp and device.type == "cuda"
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda _dev: None  # CUDA runs ahead of the host
    net = model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model
    # The loss reads the raw output at a few per cent of the pixels; for SCTNet the backward of the layers after
    # the FPN's top-down sum runs at those pixels alone (:meth:`SCTNet.raw_at`) instead of over the whole image:
    # see the end of this function.
    sparse = isinstance(net, SCTNet) and torch.is_grad_enabled()
    t_forward = time.perf_counter()
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        if sparse:
            # (B, 8, 152, 152) without gradient, its sizes and yaws left to complete_at; (B, F, 152, 152) twice
            raw, top_down, p2 = model(bev, features=True)
            raw.requires_grad_(True)
        else:
            raw = model(bev)  # (B, 8, 152, 152)
    sync(device)
    forward_seconds, pgt_seconds = time.perf_counter() - t_forward, 0.0
    decoded = decode(raw.float(), model_cfg, cfg.bev)
    B = raw.shape[0]
    w = raw.shape[-1]
    # The pseudo-GT of each frame, and the pixels the loss reads there (drawn; the footprints of U+ boxes).
    frames: list[tuple[PseudoGT, tuple[torch.Tensor, ...] | None]] = []  # (u, boxes, box, pixel) of the footprints
    for b in range(B):
        t_pgt = time.perf_counter()
        target, _ = pseudo_gt_frame(
            decoded["centre_velo"][b].reshape(-1, 3).detach(),
            decoded["kappa"][b].reshape(-1),
            batch["positions"][b].to(device),
            batch["T_cam_velo"][b].to(device),
            cfg.pgt,
            generator=generator,
            with_trace=False,
            points_t=batch["points_t"][b].to(device),
        )
        sync(device)
        pgt_seconds += time.perf_counter() - t_pgt
        fp = None
        if cfg.loss.footprint > 0 and bool(target.positive.any()):
            u = torch.nonzero(target.positive, as_tuple=True)[0]
            boxes = torch.cat([target.centre_velo[u], target.dims_lwh[u], target.yaw_velo[u, None]], dim=1)
            fp = (u, boxes, *footprint_pixels(boxes, decoded["centre_velo"][b] - decoded["offset"][b]))
        frames.append((target, fp))
    read, read_decoded = raw, decoded
    if sparse:
        # The sizes and yaws at the pixels read, in a copy: the robust confidences keep ``raw``'s graph.
        reads = [(b, pixels) for b, (t, fp) in enumerate(frames) for pixels in _read(t, fp)]
        b_read = torch.cat([torch.full_like(pixels, b) for b, pixels in reads])
        i_read = torch.cat([pixels for _, pixels in reads])
        read = raw.detach().clone()
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
            net.complete_at(read, p2, b_read, i_read // w, i_read % w)
        read.requires_grad_(True)
        read_decoded = decode(read.float(), model_cfg, cfg.bev)
    preds, targets, positives, ignores, statics = [], [], [], [], []
    footprint = raw.new_zeros(())
    n_pos = n_neg = 0
    anchors = torch.zeros(len(cfg.pgt.anchor_names), dtype=torch.long)
    for b, (target, fp) in enumerate(frames):
        idx = target.pixel_index
        pred = gather_pixels(read.float(), read_decoded, torch.full_like(idx, b), idx // w, idx % w)
        pred["kappa"] = target.kappa_robust_pred  # the 8-NN robust confidence is what the loss sees
        preds.append(pred)
        targets.append(
            {"centre": target.centre_velo, "dims": target.dims_lwh, "yaw": target.yaw_velo, "kappa": target.kappa}
        )
        positives.append(target.positive)
        if fp is not None:
            u, boxes, box, pix = fp
            at = gather_pixels(read.float(), read_decoded, torch.full_like(pix, b), pix // w, pix % w)
            fp_target = {"centre": boxes[box, :3], "dims": boxes[box, 3:6], "yaw": boxes[box, 6]}
            weight = None if cfg.loss.static_box == 1.0 else torch.where(target.static[u], cfg.loss.static_box, 1.0)
            footprint = footprint + footprint_box_loss(at, fp_target, box, weight)
        ignores.append(target.ignore)
        statics.append(target.static)
        n_pos += int(target.positive.sum())
        n_neg += int((~target.positive).sum())
        chosen = target.anchor[target.positive]
        anchors += torch.bincount(chosen.cpu(), minlength=len(cfg.pgt.anchor_names))
    cat = lambda key, parts: torch.cat([p[key] for p in parts])  # noqa: E731
    pred = {k: cat(k, preds) for k in ("centre", "dims", "yaw", "kappa", "offset")}
    tgt = {k: cat(k, targets) for k in ("centre", "dims", "yaw", "kappa")}
    if cfg.loss.kappa_target == "iou":
        tgt["kappa"] = iou_kappa_target(pred, tgt, torch.cat(positives))
    elif cfg.loss.kappa_target != "one":
        raise ValueError(f"loss.kappa_target must be 'one' or 'iou', got {cfg.loss.kappa_target!r}")
    static = torch.cat(statics)
    box_weight = None if cfg.loss.static_box == 1.0 else torch.where(static, cfg.loss.static_box, 1.0)
    total, parts = sct_loss(pred, tgt, torch.cat(positives), cfg.loss, ignore=torch.cat(ignores), box_weight=box_weight)
    if cfg.loss.footprint > 0:
        parts["footprint"] = footprint / max(pred["kappa"].numel(), 1)  # normalised as sct_loss's terms
        total = total + cfg.loss.footprint * parts["footprint"]
    if sparse:
        # d total / d raw is zero but at the pixels the loss reads (drawn, footprint, 8-NN of the confidence):
        # the smoothing conv and the decoder recomputed there with gradient, weighted by it, give every parameter
        # the dense backward's gradient (up to float rounding). The value returned stays ``total``'s.
        # The two gradients share no element, so their sum is exact: the confidences reach ``raw`` through the
        # robust confidence alone, the centres, sizes and yaws gathered at the pixels read reach ``read``.
        grads = torch.autograd.grad(total, [raw, read], allow_unused=True)
        grad_raw = sum(g for g in grads if g is not None)  # (B, 8, h, w)
        b, r, c = torch.nonzero((grad_raw != 0).any(dim=1), as_tuple=True)
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
            at = net.raw_at(top_down, b, r, c)  # (P, 8)
        surrogate = (at.float() * grad_raw.permute(0, 2, 3, 1)[b, r, c].float()).sum()
        total = total.detach() + (surrogate - surrogate.detach())
    stats = {k: float(v.detach()) for k, v in parts.items()}
    stats.update(
        loss=float(total.detach()),
        n_pos=n_pos,
        n_neg=n_neg,
        anchors=dict(zip(cfg.pgt.anchor_names, anchors.tolist(), strict=True)),
        forward_seconds=forward_seconds,
        pgt_seconds=pgt_seconds,
    )
    return total, stats


# -------------------------------------------------------------------------------------------------- run state
def _rng_state() -> dict:
    """Global torch RNG states (every draw of a step uses its own seeded generator; these cover the rest)."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _metrics_upto(path: Path, last_epoch: int) -> None:
    """Keep only the metrics lines of epochs ``<= last_epoch`` (atomically), for ``--resume``.

    A killed run may have logged steps (or, killed between the two writes, the summary) of the epoch after its
    last checkpoint, and SIGKILL may cut a line in half; the resumed run repeats that epoch, so without this the
    file would hold two versions of it. After it, metrics.jsonl reads as one uninterrupted run.
    """
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # the half-written last line of a killed run
            continue
        if int(rec.get("epoch", -1)) <= last_epoch:
            keep.append(line)
    atomic_write(path, lambda tmp: tmp.write_text("".join(f"{line}\n" for line in keep)), single_writer=True)


def plot_curves(metrics_path: Path, out: Path) -> None:
    """Draw loss and |U+| per logged step into a PNG (OpenCV: sct_core stays free of plotting libraries)."""
    import cv2

    steps, loss, npos = [], [], []
    for line in metrics_path.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("kind") == "step":
            steps.append(rec["step"])
            loss.append(rec["loss"])
            npos.append(rec["n_pos"])
    if len(steps) < 2:
        return
    W, H, pad = 900, 360, 50
    img = np.full((H * 2, W, 3), 255, np.uint8)
    for row, (name, ys, colour) in enumerate((("loss", loss, (200, 60, 30)), ("|U+| per step", npos, (30, 120, 200)))):
        y0 = row * H
        ys_a = np.asarray(ys, float)
        lo, hi = float(np.min(ys_a)), float(np.max(ys_a))
        hi = hi if hi > lo else lo + 1.0
        xs = pad + (np.asarray(steps, float) - steps[0]) / max(steps[-1] - steps[0], 1) * (W - 2 * pad)
        yy = y0 + H - pad - (ys_a - lo) / (hi - lo) * (H - 2 * pad)
        cv2.rectangle(img, (pad, y0 + pad), (W - pad, y0 + H - pad), (180, 180, 180), 1)
        cv2.polylines(img, [np.stack([xs, yy], 1).astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(
            img,
            f"{name}: {ys_a[-1]:.4g} (min {lo:.4g}, max {hi:.4g})",
            (pad, y0 + pad - 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (20, 20, 20),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img,
            f"step {steps[0]}..{steps[-1]}",
            (W - pad - 200, y0 + H - pad + 25),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (90, 90, 90),
            1,
            cv2.LINE_AA,
        )

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"{out}: OpenCV could not write the curves image")

    atomic_write(out, write)


# --------------------------------------------------------------------------------------------------------- run
def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(
    root: Path,
    out: Path,
    cfg: ExperimentConfig,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    max_steps: int | None = None,
) -> dict:
    """Train (or resume) a run in ``out``; returns the last epoch's summary. ``max_steps`` stops early (tests).

    Ctrl-C stops at once and keeps the last finished epoch (checkpoint.pt, model.pt, its metrics lines); the
    KeyboardInterrupt raised then carries a one-line message saying what was kept and that ``--resume`` continues.
    """
    rank, world, local_rank = _dist_info()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    # With its index: torch.cuda.set_device refuses a bare "cuda" (a single-GPU run failed there at once).
    dev = torch.device("cuda", local_rank) if device == "cuda" else torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1:
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    metrics = out / "metrics.jsonl"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if not resume and ckpt_path.exists():
            raise FileExistsError(f"{out} already holds a run (checkpoint.pt); pass --resume or another --out")
        if resume and not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        for s in cfg.seqs:  # tracks once, before the first step, so no step ever recomputes them
            seq = kitti.KittiTracking(root).sequence(s)
            prepare_sequence(seq, cache_dir(root) / "training" / s, cfg.flow, progress=progress, K=cfg.pgt.K)
    if world > 1:
        torch.distributed.barrier()

    state = None
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = _read_checkpoint(ckpt_path)
        check_resume_settings(cfg, state, ckpt_path)

    torch.manual_seed(cfg.train.seed)
    model = SCTNet(cfg.model).to(dev)
    # foreach: one kernel per operation over all tensors (the same numbers as the per-tensor loop, bit for bit).
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, foreach=True)
    dataset = FrameDataset(root, cfg.seqs, cfg)
    if rank == 0:
        for s, gaps in dataset.skipped.items():
            shown = ", ".join(map(str, gaps[:10])) + (" ..." if len(gaps) > 10 else "")
            print(f"sequence {s}: skipped {len(gaps)} frame(s) without scans at t..t+{cfg.pgt.K} ({shown})")
    steps_per_epoch = math.ceil(len(dataset) / (cfg.train.batch_size * world))
    total_steps = steps_per_epoch * cfg.train.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )
    # The mean is of the underlying module, never of a DDP wrapper: every rank holds the same weights after a
    # step, so each keeps the same mean and rank 0 writes it.
    swa = AveragedModel(model, use_buffers=True) if cfg.train.swa > 0 else None
    swa_first = swa_first_epoch(cfg.train)
    start_epoch, step = 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        if swa is not None:
            if "swa" not in state:
                raise ValueError(f"--resume: {ckpt_path} holds no weight average (train.swa) to continue")
            swa.load_state_dict(state["swa"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, step = int(state["epoch"]) + 1, int(state["step"])
        _set_rng_state(state["rng"])
    if rank == 0:
        if resume:
            _metrics_upto(metrics, start_epoch - 1)  # drop what the killed run logged after its checkpoint
            _repair_model_file(out / "model.pt", _exported(model, swa), cfg, start_epoch - 1)
        else:
            # No checkpoint: whatever a killed first epoch logged belongs to no finished epoch.
            metrics.unlink(missing_ok=True)
        (out / "config.json").write_text(
            json.dumps({**cfg.to_json(), "root": str(root), "device": str(dev), "world_size": world}, indent=2)
        )
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    summary: dict = {}
    last_done = start_epoch - 1  # the last epoch whose checkpoint is on disk
    epoch = start_epoch
    try:
        for epoch in range(start_epoch, cfg.train.epochs):
            summary = _train_epoch(
                net,
                model,
                optimiser,
                scheduler,
                dataset,
                cfg,
                epoch,
                step,
                dev,
                rank,
                world,
                metrics,
                progress,
                max_steps,
            )
            step = summary["step"]
            if swa is not None and epoch >= swa_first:
                swa.update_parameters(model)
            if rank == 0:
                with sigint_deferred():
                    with metrics.open("a") as f:
                        f.write(json.dumps(summary) + "\n")
                    _atomic_save(
                        {
                            "model": model.state_dict(),
                            "optimiser": optimiser.state_dict(),
                            "scheduler": scheduler.state_dict(),
                            "epoch": epoch,
                            "step": step,
                            "rng": _rng_state(),
                            "model_config": dataclasses.asdict(cfg.model),
                            "experiment": cfg.to_json(),
                            **({"swa": swa.state_dict()} if swa is not None else {}),
                        },
                        ckpt_path,
                    )
                    save_model(
                        out / "model.pt",
                        _exported(model, swa),
                        cfg.model,
                        {"epoch": epoch, "experiment": cfg.to_json()},
                    )
                    last_done = epoch
                    plot_curves(metrics, out / "curves.png")
            if max_steps is not None and step >= max_steps:
                break
    except KeyboardInterrupt:
        if world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        if last_done < 0:
            msg = (
                f"interrupted in the first epoch (of {cfg.train.epochs}): no epoch had finished, so there is nothing "
                "to resume; run the same command again to start over"
            )
        else:
            msg = (
                f"interrupted: {last_done + 1} of {cfg.train.epochs} epochs finished and kept in {ckpt_path} (the "
                "epoch under way is dropped); run the same command again with --resume to continue"
            )
        raise KeyboardInterrupt(msg) from None
    if world > 1:
        torch.distributed.destroy_process_group()
    return summary


def swa_first_epoch(train_cfg: TrainConfig) -> int:
    """The first epoch (0-based) whose end-of-epoch weights ``train.swa`` averages: the last
    ``round(epochs * swa)`` epochs, at least the last one; ``epochs`` (none) when it is off."""
    if train_cfg.swa <= 0:
        return train_cfg.epochs
    return train_cfg.epochs - max(1, round(train_cfg.epochs * train_cfg.swa))


def _exported(model: torch.nn.Module, swa: AveragedModel | None) -> torch.nn.Module:
    """The network model.pt holds: the weight mean once ``train.swa`` has averaged an epoch, else the trained
    weights."""
    return model if swa is None or int(swa.n_averaged) == 0 else swa.module


def _train_epoch(
    net: torch.nn.Module,
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    dataset: FrameDataset,
    cfg: ExperimentConfig,
    epoch: int,
    step: int,
    dev: torch.device,
    rank: int,
    world: int,
    metrics: Path,
    progress: bool,
    max_steps: int | None,
) -> dict:
    """One epoch from global step ``step``; logs step lines (rank 0) and returns the epoch summary."""
    from tqdm import tqdm

    dataset.epoch = epoch
    order = torch.Generator().manual_seed(cfg.train.seed * 1000003 + epoch)
    perm = torch.randperm(len(dataset), generator=order).tolist()
    # Every rank takes the same number of frames (wrapping around, as DistributedSampler does): DDP needs all
    # ranks to run the same number of steps.
    perm += perm[: (-len(perm)) % world]
    perm = perm[rank::world]
    loader = DataLoader(
        torch.utils.data.Subset(dataset, perm),
        batch_size=cfg.train.batch_size,
        shuffle=False,
        num_workers=cfg.train.num_workers,
        collate_fn=collate,
    )
    net.train()
    epoch_loss, epoch_pos, n_batches, t_epoch = 0.0, 0, 0, time.perf_counter()
    # A context manager, so that on Ctrl-C the bar is closed (its line ended) before the message is printed.
    with tqdm(
        loader, desc=f"epoch {epoch + 1}/{cfg.train.epochs}", unit="step", disable=not progress or rank != 0
    ) as bar:
        t_ready = time.perf_counter()  # when the step before ended: the wait for the next batch is loading
        for batch in bar:
            t0 = time.perf_counter()
            gen = torch.Generator(device="cpu").manual_seed(cfg.train.seed * 7919 + step * 31 + rank)
            loss, stats = training_loss(net, batch, cfg, gen, dev, cfg.model)
            t_backward = time.perf_counter()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            optimiser.step()
            scheduler.step()
            step += 1
            n_batches += 1
            epoch_loss += stats["loss"]
            epoch_pos += stats["n_pos"]
            bar.set_postfix(
                loss=f"{stats['loss']:.4f}",
                Upos=stats["n_pos"],
                Uneg=stats["n_neg"],
                anchors="/".join(str(v) for v in stats["anchors"].values()),
            )
            if rank == 0 and (step % cfg.train.log_every == 0 or n_batches == 1):
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)  # a logged step's time holds its queued backward and update
                t_end = time.perf_counter()
                rec = {
                    "kind": "step",
                    "epoch": epoch,
                    "step": step,
                    "lr": scheduler.get_last_lr()[0],
                    "seconds": t_end - t0,
                    "data_seconds": t0 - t_ready,
                    "backward_seconds": t_end - t_backward,
                    **stats,
                }
                with metrics.open("a") as f:
                    f.write(json.dumps(rec) + "\n")
            if max_steps is not None and step >= max_steps:
                break
            t_ready = time.perf_counter()
    return {
        "kind": "epoch",
        "epoch": epoch,
        "step": step,
        "loss": epoch_loss / max(n_batches, 1),
        "n_pos_per_frame": epoch_pos / max(n_batches * cfg.train.batch_size, 1),
        "seconds": time.perf_counter() - t_epoch,
        "lr": scheduler.get_last_lr()[0],
    }


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a training run (its config.json is an experiment config), whose files
    :func:`train` may write again (a run killed before its first checkpoint is started afresh)."""
    try:
        config = json.loads((Path(folder) / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and {f.name for f in dataclasses.fields(ExperimentConfig)} <= config.keys()


RESUME_FREE_SETTINGS = frozenset({"train.num_workers"})
"""Settings a resumed run may change: they do not change a single number it computes."""


def check_resume_settings(cfg: ExperimentConfig, state: dict, path: Path) -> None:
    """Raise ValueError naming every setting in which ``cfg`` differs from the run in checkpoint ``path``
    (its ``experiment`` entry), bar :data:`RESUME_FREE_SETTINGS`: a resumed run repeats the run it continues."""
    if "experiment" not in state:
        return
    saved = ExperimentConfig.from_json(state["experiment"], source=str(path))
    diffs = [d for d in saved.differences(cfg) if d.split(":")[0] not in RESUME_FREE_SETTINGS]
    if diffs:
        raise ValueError(
            f"--resume: {path} was trained with other settings (the run's vs this command's): {'; '.join(diffs)}. "
            "Resume with the run's settings (`sct-core train --out RUN --resume` alone takes them from the run), or "
            "start a new run in another --out"
        )


def _repair_model_file(path: Path, model: torch.nn.Module, cfg: ExperimentConfig, epoch: int) -> None:
    """Rewrite model.pt from the checkpoint when a kill fell between writing the two (model.pt one epoch older)."""
    try:
        have = torch.load(path, map_location="cpu", weights_only=True).get("epoch")
    except Exception:  # missing or unreadable: rewrite
        have = None
    if have != epoch:
        save_model(path, model, cfg.model, {"epoch": epoch, "experiment": cfg.to_json()})
