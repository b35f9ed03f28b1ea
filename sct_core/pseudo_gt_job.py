"""``sct-core pseudo-gt``: pseudo-GT for a range of frames of one sequence, written as KITTI results files, traces
and a summary (paper: "Pseudo-Ground Truth Box Generation"; quality measured against KITTI GT when present).

Per frame: the model's dense box image B~ (a checkpoint, or an untrained model whose centres sit on the pillar
centres, as at the start of training), the cached point tracks, then :func:`sct_core.pseudo_gt.pseudo_gt_frame`.
Only that call is timed (``seconds_per_frame``); loading scans, tracks and running the network are not.

Outputs under ``--out``:

    SSSS.txt                    pseudo-GT boxes of U+ in label_02 results layout (type from the chosen anchor,
                                track id -1, score = kappa of the chosen anchor, 0 for a static box)
    traces/SSSS/NNNNNN.npz      the trace of every frame (sct_core.pseudo_gt module docstring)
    summary.json                mode, frames, seconds_per_frame, |U+|/|U-|/held, anchors chosen, the
                                pseudo-GT settings (config), and with GT:
                                precision of U+ boxes (BEV IoU >= 0.5 with a GT box) and recall of GT objects moving
                                faster than 0.5 m/s, per class and overall; the precision of the static boxes
                                alone (PseudoGTConfig.static.box) where there are any

Resumable: the draws of frame t are seeded by t (as in the viewer, :mod:`sct_viz.sources`), so a frame's trace
does not depend on the frames before it. A trace written atomically per frame is the finished work: a rerun with
the same settings (mode, K, config, flow, device, model and checkpoint file) reuses the traces it finds and
computes only the others; SSSS.txt and summary.json, written at the end, are made from all of them and equal
those of an uninterrupted run. On Ctrl-C :func:`run_pseudo_gt` raises KeyboardInterrupt with a one-line count of
the traces kept.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from sct_core import kitti
from sct_core.bev import BevConfig, encode_bev
from sct_core.evaluate import CLASS_GROUPS
from sct_core.geometry import bev_iou_cam, boxes_cam_to_image, boxes_cam_to_velo, points_in_boxes_velo
from sct_core.model import ModelConfig, SCTNet, decode
from sct_core.outputs import atomic_write, check_output, file_sha256
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import PseudoGTConfig, Trace, pgt_scores, pseudo_gt_frame
from sct_core.workers import INTERRUPTS, is_interrupt, sigint_deferred

if TYPE_CHECKING:
    from sct_core.config import ExperimentConfig

CLASS_OF_TYPE: dict[str, str] = {t: group for group, types in CLASS_GROUPS.items() for t in types}
"""The class (evaluate.CLASS_GROUPS) of each mobile label type."""
MOVING_MPS = 0.5


def load_model(checkpoint: Path | None, device: torch.device) -> tuple[SCTNet, str, ExperimentConfig]:
    """The model whose B~ drives sampling, what it is, and the settings of its run: a trained checkpoint with the
    settings it was trained with (:func:`sct_core.checkpoint.checkpoint_settings`: its BEV grid, its pseudo-GT), or an
    untrained tiny model (seeded) with the defaults."""
    from sct_core.checkpoint import checkpoint_settings
    from sct_core.checkpoint import load_model as load_checkpoint
    from sct_core.config import ExperimentConfig

    if checkpoint is None:
        torch.manual_seed(0)
        cfg = ModelConfig.tiny()
        return SCTNet(cfg).to(device).eval(), "untrained", ExperimentConfig(model=cfg)
    model, state = load_checkpoint(Path(checkpoint), device)
    return model, str(checkpoint), checkpoint_settings(state, str(checkpoint))


def gt_speeds(seq: kitti.TrackingSequence, labels: kitti.Labels) -> np.ndarray:
    """(N,) speed in m/s of each label's object at its frame, from its track's world positions (central
    differences where both neighbours exist); NaN for DontCare, single-frame tracks and rows of frames past the
    last pose (a label file longer than the sequence: those rows have no ego pose to place them in the world)."""
    T_w_cam = seq.T_w_cam
    posed = labels.frame < len(T_w_cam)
    frame = np.where(posed, labels.frame, 0)
    centre_cam = labels.loc_cam.copy()
    centre_cam[:, 1] -= labels.dims_hwl[:, 0] / 2
    world = np.einsum("nij,nj->ni", T_w_cam[frame][:, :3, :3], centre_cam) + T_w_cam[frame][:, :3, 3]
    speed = np.full(len(labels), np.nan)
    for tid in np.unique(labels.track_id[(labels.track_id >= 0) & posed]):
        rows = np.nonzero((labels.track_id == tid) & posed)[0]
        rows = rows[np.argsort(labels.frame[rows])]
        f, p = labels.frame[rows], world[rows]
        if len(rows) < 2:
            continue
        v = np.gradient(p, f, axis=0) / 0.1  # KITTI's 10 Hz
        speed[rows] = np.linalg.norm(v, axis=1)
    return speed


@dataclass(frozen=True)
class FrameGT:
    """The GT objects of one frame, DontCare rows left out, with each one's speed."""

    labels: kitti.Labels
    speed: np.ndarray  # (n,) m/s (gt_speeds); NaN where unknown

    @property
    def mobile(self) -> np.ndarray:
        """(n,) bool: of a mobile class (CLASS_OF_TYPE)."""
        return np.isin(self.labels.type, list(CLASS_OF_TYPE))

    @property
    def moving(self) -> np.ndarray:
        """(n,) bool: faster than MOVING_MPS; an unknown speed counts as static."""
        return np.nan_to_num(self.speed, nan=0.0) > MOVING_MPS

    def select(self, mask: np.ndarray) -> FrameGT:
        rows = np.nonzero(mask)[0]
        return FrameGT(self.labels.select(rows), self.speed[rows])


def gt_by_frame(seq: kitti.TrackingSequence, frames: Iterable[int]) -> dict[int, FrameGT]:
    """The GT of each of ``frames`` (:class:`FrameGT`), the speeds computed once for the whole sequence."""
    labels = seq.labels
    if labels is None:
        raise FileNotFoundError(f"{seq.label_path} not found: sequence {seq.name} has no GT to compare with")
    speeds = gt_speeds(seq, labels)
    out = {}
    for t in frames:
        rows = np.nonzero((labels.frame == t) & ~labels.dontcare)[0]
        out[t] = FrameGT(labels.select(rows), speeds[rows])
    return out


def _model_file(checkpoint: Path | None) -> str | None:
    """Size and mtime of the checkpoint: a trace made with an older file at the same path is not reused."""
    if checkpoint is None:
        return None
    st = Path(checkpoint).stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def _reusable_trace(path: Path, expect: dict) -> Trace | None:
    """The trace at ``path`` if an earlier run made it with the settings ``expect`` (and its timing), else None."""
    if not path.is_file():
        return None
    try:
        trace = Trace.load(path)
    except Exception:  # unreadable (e.g. written by something else): compute it again
        return None
    if "seconds" not in trace.meta or any(trace.meta.get(k) != v for k, v in expect.items()):
        return None
    return trace


def run_pseudo_gt(
    root: Path,
    seq_name: str,
    out: Path,
    cache: Path,
    frames: tuple[int, int] | None = None,
    checkpoint: Path | None = None,
    dense: bool = False,
    cfg: PseudoGTConfig | None = None,
    flow: str | None = None,
    device: str = "cpu",
    progress: bool = True,
    split: str = "training",
    overrides: Sequence[str] = (),
    force: bool = False,
) -> dict:
    """Run the pseudo-GT stage over frames [a, b) of a sequence and write its outputs (module docstring).

    ``out`` is checked before any work (:func:`sct_core.outputs.check_output`): never in a data set's modality
    folders, never over files of another origin unless ``force``. Frames in [a, b) without scans at t..t+K are
    skipped and listed in the summary's ``frames_skipped``.

    ``cfg`` None: the pseudo-GT settings the checkpoint was trained with (the paper's without one), with
    ``overrides`` (``pgt.FIELD=VALUE`` items, as ``sct-core train --set`` takes them) applied; the BEV grid is
    always the checkpoint's.
    """
    from tqdm import tqdm

    if overrides and cfg is not None:
        raise ValueError("run_pseudo_gt: give either cfg or overrides, not both")
    stray = [item for item in overrides if not item.startswith("pgt.")]
    if stray:
        raise ValueError(f"--set {' '.join(stray)}: the pseudo-GT takes pgt.* settings only")
    out = Path(out)
    check_output(
        out,
        "--out",
        kind="dir",
        writes=[f"{seq_name}.txt", "summary.json"],
        inputs={"--checkpoint": checkpoint, "--root": root},
        own=lambda _path: is_pseudo_gt_folder(out),
        force=force,
        command="sct-core pseudo-gt",
    )
    dev = torch.device(device)
    model, model_origin, run = load_model(checkpoint, dev)
    cfg = cfg or run.with_overrides(overrides).pgt
    seq = kitti.KittiTracking(root, split).sequence(seq_name)
    prepared = PreparedSequence(seq, cache, flow)
    last = seq.num_frames - cfg.K  # frames with K successors
    a, b = frames if frames is not None else (0, last)
    b = min(b, last)
    # The one rule of every command that tracks: a frame is used when it and its K successors have scans; the
    # others are skipped, counted in the summary and printed.
    usable = [t for t in seq.frames_with_successors(cfg.K) if a <= t < b]
    skipped = sorted(set(range(max(a, 0), b)) - set(usable))
    if a < 0 or not usable:
        raise ValueError(
            f"--frames {a}:{b} holds no frame with {cfg.K} frames after it in sequence {seq_name} "
            f"({seq.num_frames} frames" + (f", {len(skipped)} without the scans to track them)" if skipped else ")")
        )
    bev_cfg = run.bev
    calib = seq.calib
    T_cam_velo = torch.tensor(calib.T_cam_velo, dtype=torch.float32, device=dev)
    (out / "traces" / seq_name).mkdir(parents=True, exist_ok=True)
    rows: list[kitti.Labels] = []
    static_rows: list[kitti.Labels] = []  # the static boxes among rows (PseudoGTConfig.static.box)
    times: list[float] = []
    n_pos = n_neg = n_ign = n_held = 0
    negatives: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # frame -> U- centres (velo), ignored
    anchors_chosen = np.zeros(len(cfg.anchor_names), dtype=np.int64)
    settings = {
        "mode": "dense" if dense else "sampled",
        "K": cfg.K,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),  # as the trace stores it (lists, not tuples)
        "seq": seq_name,
        "model": model_origin,
        "model_file": _model_file(checkpoint),
        "flow": prepared.flow_spec,
        "device": dev.type,
    }
    trace_dir = out / "traces" / seq_name
    try:
        with tqdm(usable, desc=f"pseudo-gt {seq_name}", unit="frame", disable=not progress) as bar:
            for t in bar:
                trace_path = trace_dir / f"{t:06d}.npz"
                trace = _reusable_trace(trace_path, {**settings, "frame": t})
                fresh = trace is None
                if fresh:
                    trace = _frame_trace(
                        seq, prepared, model, t, cfg, dense, bev_cfg, T_cam_velo, dev, {**settings, "frame": t}
                    )
                # saved and counted together: the Ctrl-C message counts exactly the traces on disk
                with sigint_deferred():
                    if fresh:
                        trace.save(trace_path)
                    times.append(float(trace.meta["seconds"]))
                pos = trace.arrays["positive"]
                n_pos += int(pos.sum())
                n_neg += int((~pos).sum())
                held = trace.arrays.get("held", np.zeros_like(pos))
                n_held += int(held.sum())
                ignored = trace.arrays.get("ignored", np.zeros_like(pos))
                n_ign += int(ignored.sum())
                negatives[t] = (trace.arrays["centre_velo"][~pos], ignored[~pos])
                chosen = trace.arrays["chosen_anchor"][pos]
                anchors_chosen += np.bincount(chosen, minlength=len(cfg.anchor_names))
                boxes = trace.arrays["pgt_boxes_cam"]
                if len(boxes):
                    static = held[pos]
                    bbox, _ = boxes_cam_to_image(boxes, calib.P2)
                    rows.append(
                        kitti.Labels.from_boxes_cam(
                            t, boxes, [cfg.anchor_names[i] for i in chosen], score=pgt_scores(trace.arrays), bbox=bbox
                        )
                    )
                    if static.any():
                        static_rows.append(rows[-1].select(np.nonzero(static)[0]))
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        raise KeyboardInterrupt(
            f"interrupted: traces of {len(times)} of {len(usable)} frames kept in {trace_dir}; {seq_name}.txt and "
            "summary.json are written at the end: run the same command again to continue from the kept traces"
        ) from None
    labels = kitti.Labels.concat(rows) if rows else kitti.Labels.empty()
    atomic_write(out / f"{seq_name}.txt", lambda tmp: kitti.write_labels(tmp, labels))
    summary: dict = {
        "mode": "dense" if dense else "sampled",
        "seq": seq_name,
        "frames": [a, b],
        "n_frames": len(usable),
        "frames_skipped": skipped,
        "model": model_origin,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "checkpoint_sha256": None if checkpoint is None else file_sha256(checkpoint),
        "root": str(root),
        "split": split,
        "flow": prepared.flow_spec,
        "K": cfg.K,
        "device": str(dev),
        "seconds_per_frame": statistics.median(times),
        "n_positive": n_pos,
        "n_negative": n_neg,
        "n_ignored": n_ign,
        "n_held": n_held,
        "anchors_chosen": dict(zip(cfg.anchor_names, anchors_chosen.tolist(), strict=True)),
        "config": settings["config"],  # the pseudo-GT settings (the checkpoint's run's unless given)
    }
    if not seq.has_labels:
        # Nothing to compare with: null, not 0 (a precision of 0 would say every box is wrong).
        summary["quality"] = {
            "labels": None,
            "precision": None,
            "recall_moving": None,
            "note": f"no labels: {seq.label_path} is missing, so there is no precision or recall",
        }
    else:
        gt = gt_by_frame(seq, usable)
        summary["quality"] = pseudo_gt_quality(seq, labels, usable, gt=gt)
        summary["quality"]["ignored"] = ignore_quality(seq, negatives, gt=gt)
        if static_rows:
            static = pseudo_gt_quality(seq, kitti.Labels.concat(static_rows), usable, gt=gt)
            summary["quality"]["static_boxes"] = {"precision": static["precision"], "n": static["n_pseudo_gt"]}
    atomic_write(out / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    return summary


def is_pseudo_gt_folder(folder: Path) -> bool:
    """Whether ``folder`` holds the output of :func:`run_pseudo_gt` (its summary.json), which it may replace."""
    try:
        summary = json.loads((Path(folder) / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and {"mode", "seq", "n_positive", "config"} <= summary.keys()


def _frame_trace(
    seq: kitti.TrackingSequence,
    prepared: PreparedSequence,
    model: SCTNet,
    t: int,
    cfg: PseudoGTConfig,
    dense: bool,
    bev_cfg: BevConfig,
    T_cam_velo: torch.Tensor,
    dev: torch.device,
    meta: dict,
) -> Trace:
    """Pseudo-GT trace of frame t, its draws seeded by t; ``meta["seconds"]`` times pseudo_gt_frame alone."""
    points = seq.velodyne(t).points
    tracks, points_t = prepared.pseudo_gt_inputs(t, cfg.K, bev_cfg, points)
    with torch.no_grad():
        bev = torch.from_numpy(encode_bev(points, bev_cfg))[None].to(dev)
        decoded = decode(model(bev), model.cfg, bev_cfg)
    centres = decoded["centre_velo"][0].reshape(-1, 3)
    kappa = decoded["kappa"][0].reshape(-1)
    positions = torch.from_numpy(tracks.positions).to(dev)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    _, trace = pseudo_gt_frame(
        centres,
        kappa,
        positions,
        T_cam_velo,
        cfg,
        dense=dense,
        generator=torch.Generator().manual_seed(t),
        point_index=tracks.point_index,
        meta=meta,
        points_t=torch.from_numpy(points_t),
    )
    if dev.type == "cuda":
        torch.cuda.synchronize()
    assert trace is not None
    trace.meta["seconds"] = time.perf_counter() - start
    return trace


def ignore_quality(
    seq: kitti.TrackingSequence,
    negatives: dict[int, tuple[np.ndarray, np.ndarray]],
    gt: dict[int, FrameGT] | None = None,
) -> dict:
    """Where the U- pixels left out of the confidence loss (PseudoGTConfig.static.ignore) lie, against GT.

    Args:
        seq: a sequence with labels.
        negatives: frame -> ((n, 3) predicted centres of its U- pixels, velo frame; (n,) bool ignored).
        gt: :func:`gt_by_frame` of those frames, if already made.

    Returns:
        ``precision``: fraction of ignored pixels whose centre lies in a GT box (bird's eye view) of a mobile
        object, ``precision_static``: in one moving at most 0.5 m/s; ``recall_static``: fraction of the U- pixels
        in static GT boxes that are ignored; ``false_rate``: fraction of the U- pixels outside every GT box that
        are ignored; with the counts.
    """
    gt = gt if gt is not None else gt_by_frame(seq, negatives)
    T_velo_cam = seq.calib.T_velo_cam
    n_ign = in_gt = in_static = n_static = n_out = out_ign = 0
    for t, (centres, ignored) in negatives.items():
        g = gt[t].select(gt[t].mobile)
        static = ~g.moving
        if len(g.labels) and len(centres):
            boxes = boxes_cam_to_velo(g.labels.boxes_cam, T_velo_cam)
            boxes[:, 2], boxes[:, 5] = 0.0, np.inf  # bird's eye view: any height
            flat = np.concatenate([centres[:, :2], np.zeros((len(centres), 1))], axis=1)
            inside = points_in_boxes_velo(flat, boxes)  # (G, n)
        else:
            inside = np.zeros((len(g.labels), len(centres)), dtype=bool)
        any_gt, any_static = inside.any(axis=0), inside[static].any(axis=0)
        n_ign += int(ignored.sum())
        in_gt += int((ignored & any_gt).sum())
        in_static += int((ignored & any_static).sum())
        n_static += int(any_static.sum())
        n_out += int((~any_gt).sum())
        out_ign += int((ignored & ~any_gt).sum())
    ratio = lambda a, b: a / b if b else None  # noqa: E731
    return {
        "n_ignored": n_ign,
        "precision": ratio(in_gt, n_ign),
        "precision_static": ratio(in_static, n_ign),
        "recall_static": ratio(in_static, n_static),
        "false_rate": ratio(out_ign, n_out),
        "n_negative_in_static_gt": n_static,
        "n_negative_outside_gt": n_out,
    }


def pseudo_gt_quality(
    seq: kitti.TrackingSequence,
    pgt: kitti.Labels,
    frames: Sequence[int],
    iou_thr: float = 0.5,
    gt: dict[int, FrameGT] | None = None,
) -> dict:
    """Precision of pseudo-GT boxes (BEV IoU >= ``iou_thr`` with a GT box) and recall of GT objects moving faster
    than 0.5 m/s, overall and per class (Vehicle, Pedestrian, Cyclist); ``gt``: :func:`gt_by_frame` of ``frames``,
    if already made."""
    gt_frames = gt if gt is not None else gt_by_frame(seq, frames)
    classes = ("Vehicle", "Pedestrian", "Cyclist")
    tp = {c: 0 for c in (*classes, "all")}
    n_pgt = {c: 0 for c in (*classes, "all")}
    found = {c: 0 for c in (*classes, "all")}
    n_moving = {c: 0 for c in (*classes, "all")}
    for t in frames:
        g = gt_frames[t].select(gt_frames[t].mobile)
        gt, moving = g.labels, g.moving
        p = pgt.at_frame(t)
        iou = bev_iou_cam(p.boxes_cam, gt.boxes_cam) if len(p) and len(gt) else np.zeros((len(p), len(gt)))
        best_gt = iou.argmax(axis=1) if len(gt) else np.zeros(len(p), dtype=int)
        hit = iou.max(axis=1) >= iou_thr if len(gt) else np.zeros(len(p), bool)
        for i in range(len(p)):
            # A pseudo-GT box is credited to the class of the GT it overlaps most (its anchor name otherwise).
            cls = (
                CLASS_OF_TYPE.get(str(gt.type[best_gt[i]]), "Vehicle")
                if hit[i]
                else CLASS_OF_TYPE.get(str(p.type[i]), "Vehicle")
            )
            for c in (cls, "all"):
                n_pgt[c] += 1
                tp[c] += int(hit[i])
        covered = iou.max(axis=0) >= iou_thr if len(p) else np.zeros(len(gt), bool)
        for j in np.nonzero(moving)[0]:
            for c in (CLASS_OF_TYPE[str(gt.type[j])], "all"):
                n_moving[c] += 1
                found[c] += int(covered[j])
    return {
        "iou_threshold_bev": iou_thr,
        "moving_mps": MOVING_MPS,
        "precision": {c: (tp[c] / n_pgt[c] if n_pgt[c] else None) for c in tp},
        "n_pseudo_gt": n_pgt,
        "recall_moving": {c: (found[c] / n_moving[c] if n_moving[c] else None) for c in found},
        "n_moving_gt": n_moving,
    }
