"""Object discovery evaluation: class-agnostic mAP (BEV and 2D) and per-class accuracy on KITTI tracking.

Paper (``../shared/paper/sct_paper.tex``), section "Experiments": subsection "Object Discovery" (Table I,
``tab:obj_discovery``: mAP at IoU 0.1, 0.2, ..., 0.7, "BEV" comparing 3D boxes with the KITTI ground truth and
"2D" comparing the axis-aligned image boxes of the 8 projected box vertices) and the per-class accuracies that
follow it (Table II, ``tab:class_acc``: each predicted box is associated with the ground-truth box of greatest
IoU). Test sequences 0010 and 0011 of the tracking benchmark.

The protocol is the one of TCR (``aharley/track_check_repeat``, ``tcr_kitti_eval.py`` and ``utils/eval.py``),
whose numbers the paper's tables quote:

- frames ``0 .. N-2`` of each sequence (TCR scores frame pairs ``(t, t+1)``, so the last frame never counts);
- ground truth: label_02 boxes of the :data:`GT_TYPES` whose 3D centre (cam frame, ``y - h/2``) lies in the
  region of :class:`EvalConfig` (``-16 <= X <= 16``, ``0 <= Y <= 4``, ``2 <= Z <= 34`` m); DontCare and Misc
  are ignored;
- predictions: kept when the 3D centre has ``Z > 0`` and projects (P2) inside the image,
  ``-0.5 < u < W - 0.5`` and ``-0.5 < v < H - 0.5`` (pixel centres at integers, docs/conventions.md);
- BEV IoU of rotated rectangles in the cam x-z plane; 2D IoU of the clipped image boxes of the 8 projected
  corners, for ground truth and predictions alike (``geometry.boxes_cam_to_image``), never the label's bbox;
- class-agnostic greedy matching: predictions in descending score take the unmatched ground truth of highest
  IoU if it reaches the threshold; AP with all-point interpolation (monotone precision envelope);
- ``tcr``: one AP per frame, averaged over frames, a frame without ground truth or without predictions
  scoring 0; ``pooled``: one VOC-style AP over the detections of all frames. Both are always computed.

Inputs are :class:`sct_core.kitti.Labels` (``boxes_cam`` layout, cam frame) and P2 (3, 4) per sequence; the
output is one JSON-able metrics dict (:func:`evaluate_frames`). Only :func:`load_predictions`,
:func:`evaluate_sequences` and :func:`run_evaluate` do I/O (label_02, calib and predictions, the scans' file
names for the frame count and the image_02 PNG headers for the image size; never a scan's or image's content).

Speed: frames are batched into padded (frames, predictions, GT) arrays (chunks of frames of similar size).
An upper bound from axis-aligned boxes discards pairs whose BEV IoU cannot reach the lowest threshold (their
IoU is left at 0: nothing uses IoUs below it); the rest go through geometry's exact rotated-rectangle
intersection in one batched call. The greedy matching steps through score ranks, each step vectorised over all
frames and thresholds. Two test sequences' worth of frames (667 x 20 GT x 60 predictions) take ~0.35 s on
the 2-core CPU (``benchmarks/bench_evaluate.py``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from sct_core import geometry
from sct_core.kitti import (
    KittiFormatError,
    Labels,
    TrackingSequence,
    read_ab3dmot_dir,
    read_calib,
    read_labels,
    read_object_labels,
    seq_name,
)
from sct_core.outputs import check_output, write_json_atomic

__all__ = [
    "THRESHOLDS",
    "GT_TYPES",
    "CLASS_GROUPS",
    "EvalConfig",
    "average_precision",
    "match_greedy",
    "filter_gt",
    "in_region",
    "filter_predictions",
    "evaluate_frames",
    "load_predictions",
    "evaluate_sequences",
    "markdown_table",
    "run_evaluate",
]

THRESHOLDS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
"""IoU thresholds of the paper's Tables I and II."""

GT_TYPES: tuple[str, ...] = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Person", "Cyclist", "Tram")
"""Ground-truth types that count (mobile objects). ``Person`` is the KITTI tracking spelling of the object
benchmark's ``Person_sitting``; DontCare and Misc are ignored."""

CLASS_GROUPS: dict[str, tuple[str, ...]] = {
    "Vehicle": ("Car", "Van", "Truck", "Tram"),
    "Pedestrian": ("Pedestrian", "Person_sitting", "Person"),
    "Cyclist": ("Cyclist",),
}
"""The classes of the paper's Table II and the label types each one gathers."""

IGNORED_TYPES: tuple[str, ...] = ("DontCare", "Misc")
"""Label types KITTI defines that the evaluation ignores on purpose. Any other type outside :data:`GT_TYPES` (a
misspelling such as ``car``) is counted and reported (``gt_unknown_types``), never dropped without a word."""

Protocol = Literal["tcr", "pooled"]
PredictionFormat = Literal["kitti", "ab3dmot"]
FrameKey = tuple[str, int]

# A pair counts at threshold t when IoU >= t - _IOU_EPS, so that hand-built boxes whose IoU is t on paper are
# not lost to rounding (TCR compares exactly; a real IoU within 1e-9 of a threshold is vanishingly rare).
_IOU_EPS = 1e-9
# Entries of one padded (frames, predictions, GT) array per chunk of frames (8 MB as float64; the matching holds
# one such array per threshold).
_CHUNK_ENTRIES = 1 << 20


@dataclass(frozen=True)
class EvalConfig:
    """Settings of the object discovery evaluation (defaults: the TCR protocol the paper reports)."""

    thresholds: tuple[float, ...] = THRESHOLDS
    """IoU thresholds, each in (0, 1]; metrics are keyed by ``f"{t:g}"`` ("0.1", ...)."""
    x_range_m: tuple[float, float] = (-16.0, 16.0)
    """Ground-truth region: cam X (right) of the 3D box centre, inclusive bounds in metres."""
    y_range_m: tuple[float, float] = (0.0, 4.0)
    """Ground-truth region: cam Y (down) of the 3D box centre (label y - h/2), inclusive bounds in metres."""
    z_range_m: tuple[float, float] = (2.0, 34.0)
    """Ground-truth region: cam Z (forward) of the 3D box centre, inclusive bounds in metres."""
    image_size: tuple[int, int] = (1242, 375)
    """(width, height) of image_02 in pixels, used when a sequence's image size is not known."""
    gt_types: tuple[str, ...] = GT_TYPES
    """Label types kept as ground truth; every other type (DontCare, Misc) is ignored."""
    min_size_m: float = 0.01
    """Predictions whose BEV length or width is not above this are dropped (TCR drops degenerate boxes)."""
    pr_points: int = 200
    """Most points kept per precision-recall curve in the metrics (evenly subsampled, last point kept)."""
    pred_region: bool = False
    """Also drop the predictions whose 3D centre lies outside the ground-truth region. TCR's code keeps every
    prediction whose centre is in the image ("since we only have annotations within the frustum"); its own
    detector never boxes anything outside the region, the paper's grid (to 40 m, +-18 m) does, and a correct box
    there counts as a false alarm unless this is on. Off by default: the figures stay those of TCR's code."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "thresholds", tuple(float(t) for t in self.thresholds))
        if not self.thresholds or not all(0.0 < t <= 1.0 for t in self.thresholds):
            raise ValueError(f"thresholds must be a non-empty sequence of values in (0, 1], got {self.thresholds}")
        for name in ("x_range_m", "y_range_m", "z_range_m"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"{name} must be (low, high) with low <= high, got {(lo, hi)}")
        w, h = self.image_size
        if not (w > 0 and h > 0):
            raise ValueError(f"image_size must be positive (width, height), got {self.image_size}")
        if self.pr_points < 2:
            raise ValueError(f"pr_points must be at least 2, got {self.pr_points}")
        object.__setattr__(self, "gt_types", tuple(self.gt_types))


def _key(t: float) -> str:
    return f"{t:g}"


# ----------------------------------------------------------------------------------------------------
# AP and matching
# ----------------------------------------------------------------------------------------------------


def _ap_sorted(tp: np.ndarray, n_pred: np.ndarray, n_gt: np.ndarray) -> np.ndarray:
    """All-point interpolated AP of rows of TP flags already in descending score order.

    tp: (F, N) bool, the first ``n_pred[f]`` entries of row f valid (the rest False); n_pred, n_gt: (F,).
    Returns (F,) AP = sum over TPs of the precision envelope at that rank / n_gt; 0 where n_gt == 0.
    """
    F, N = tp.shape
    ranks = np.arange(1, N + 1)
    precision = np.cumsum(tp, axis=1) / ranks
    precision[ranks[None, :] > n_pred[:, None]] = 0.0
    envelope = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]  # max precision at any later rank
    total = np.where(tp, envelope, 0.0).sum(axis=1)
    return np.divide(total, n_gt, out=np.zeros(F), where=n_gt > 0)


def average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """All-point interpolated average precision (VOC 2010+, the TCR evaluation's ``compute_ap``).

    Detections are ranked by descending score (ties keep their order); recall grows by ``1 / n_gt`` at each
    TP, where the precision is taken from the monotone envelope (the highest precision at any lower rank).

    Args:
        scores: (N,) detection scores.
        tp: (N,) bool, whether each detection is a true positive.
        n_gt: number of ground-truth boxes (at least the number of TPs).

    Returns:
        AP in [0, 1]; 0.0 when ``n_gt == 0`` or there are no detections.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    tp = np.asarray(tp, dtype=bool).reshape(-1)
    if scores.shape != tp.shape:
        raise ValueError(f"scores and tp must have the same length, got {scores.shape} and {tp.shape}")
    if n_gt < 0 or tp.sum() > n_gt:
        raise ValueError(f"n_gt must be >= the number of true positives ({int(tp.sum())}), got {n_gt}")
    if n_gt == 0 or tp.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    return float(_ap_sorted(tp[order][None], np.array([tp.size]), np.array([n_gt]))[0])


def _greedy_padded(iou: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Greedy matching of every frame of a padded batch at once, at several thresholds.

    Args:
        iou: (F, N, M) IoU, predictions of each frame in descending score order; padding (and pairs never to
            match) hold 0.
        thresholds: (T,) IoUs a match must reach (each > 0).

    Returns:
        (T, F, N) int64 index of the matched GT, -1 for none.

    The sequential greedy itself, one score rank at a time, each step vectorised over all frames and
    thresholds: N steps on (T * F, M) arrays instead of T x F x N steps in Python.
    """
    F, N, M = iou.shape
    thr = np.asarray(thresholds, dtype=np.float64)[:, None, None] - _IOU_EPS  # (T, 1, 1)
    matched = np.full((len(thr), F, N), -1, dtype=np.int64)
    taken = np.zeros((len(thr), F, M), dtype=bool)
    t_idx, f_idx = np.indices((len(thr), F))
    for n in range(N):
        row = iou[None, :, n, :]  # (1, F, M)
        row = np.where((row >= thr) & ~taken, row, -1.0)  # (T, F, M) candidates still free
        best = row.argmax(axis=2)  # (T, F) ties: the lowest GT index
        ok = np.take_along_axis(row, best[..., None], axis=2)[..., 0] >= 0
        matched[ok, n] = best[ok]
        taken[t_idx[ok], f_idx[ok], best[ok]] = True
    return matched


def match_greedy(scores: np.ndarray, iou: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Class-agnostic greedy matching (TCR's ``compute_matches``).

    Predictions in descending score (ties keep their order) each take the not yet matched GT of highest IoU
    (ties: the lowest GT index) if that IoU reaches the threshold (within 1e-9).

    Args:
        scores: (N,) prediction scores.
        iou: (N, M) IoU of every prediction with every GT box.
        threshold: IoU threshold, > 0.

    Returns:
        tp: (N,) bool, in the input order.
        matched_gt: (N,) int64 index of the matched GT, -1 if none.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    iou = np.asarray(iou, dtype=np.float64)
    if iou.ndim != 2 or iou.shape[0] != scores.size:
        raise ValueError(f"iou must be (N, M) with N = len(scores) = {scores.size}, got {iou.shape}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    order = np.argsort(-scores, kind="stable")
    order = order[(iou[order] >= threshold - _IOU_EPS).any(axis=1)]  # the others never match
    matched = np.full(scores.size, -1, dtype=np.int64)
    if order.size:
        matched[order] = _greedy_padded(iou[order][None], [threshold])[0, 0]
    return matched >= 0, matched


# ----------------------------------------------------------------------------------------------------
# Filters
# ----------------------------------------------------------------------------------------------------


def _centres_cam(labels: Labels) -> np.ndarray:
    """(N, 3) geometric box centres in the cam frame (the label's bottom centre lifted by h/2)."""
    return labels.loc_cam - np.c_[np.zeros(len(labels)), 0.5 * labels.dims_hwl[:, 0], np.zeros(len(labels))]


def in_region(labels: Labels, cfg: EvalConfig = EvalConfig()) -> np.ndarray:
    """(N,) bool: the 3D box centre (cam frame) lies inside the ground-truth region of ``cfg`` (inclusive)."""
    c = _centres_cam(labels)
    keep = np.ones(len(labels), dtype=bool)
    for axis, (lo, hi) in enumerate((cfg.x_range_m, cfg.y_range_m, cfg.z_range_m)):
        keep &= (c[:, axis] >= lo) & (c[:, axis] <= hi)
    return keep


def _gt_mask(labels: Labels, cfg: EvalConfig) -> np.ndarray:
    return np.isin(labels.type, cfg.gt_types) & np.isfinite(labels.boxes_cam).all(axis=1) & in_region(labels, cfg)


def _pred_mask(labels: Labels, P2: np.ndarray, image_size: tuple[int, int], cfg: EvalConfig) -> np.ndarray:
    boxes = labels.boxes_cam
    keep = np.isfinite(boxes).all(axis=1) & np.isfinite(labels.score) & (labels.type != "DontCare")
    keep &= (labels.dims_hwl[:, 1] > cfg.min_size_m) & (labels.dims_hwl[:, 2] > cfg.min_size_m)
    c = _centres_cam(labels)
    P2 = np.asarray(P2, dtype=np.float64).reshape(3, 4)
    hom = c @ P2[:, :3].T + P2[:, 3]  # (N, 3) [u d, v d, d]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = hom[:, 0] / hom[:, 2], hom[:, 1] / hom[:, 2]
    w, h = image_size
    keep &= (c[:, 2] > 0) & (hom[:, 2] > 0) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    if cfg.pred_region:
        keep &= in_region(labels, cfg)
    return keep


def filter_gt(labels: Labels, cfg: EvalConfig = EvalConfig()) -> Labels:
    """The ground truth that counts: types in ``cfg.gt_types`` with the 3D centre inside the region.

    Args:
        labels: label_02 rows (any frames), boxes in the cam frame.
        cfg: region bounds (inclusive) and types.

    Returns:
        The kept rows, in their order.
    """
    return labels.select(_gt_mask(labels, cfg))


def filter_predictions(
    labels: Labels, P2: np.ndarray, cfg: EvalConfig = EvalConfig(), image_size: tuple[int, int] | None = None
) -> Labels:
    """The predictions that count: finite box and score, BEV size above ``cfg.min_size_m``, not DontCare, and
    a 3D centre with ``Z > 0`` that projects inside the image (``-0.5 < u < W - 0.5``, ``-0.5 < v < H - 0.5``);
    with ``cfg.pred_region``, a centre inside the ground-truth region too.

    Args:
        labels: predicted boxes (cam frame) with scores.
        P2: (3, 4) projection of rectified cam points into image_02.
        cfg: thresholds and the default image size.
        image_size: (width, height); default ``cfg.image_size``.

    Returns:
        The kept rows, in their order.
    """
    return labels.select(_pred_mask(labels, P2, image_size or cfg.image_size, cfg))


# ----------------------------------------------------------------------------------------------------
# IoU of padded frame batches
# ----------------------------------------------------------------------------------------------------


def _aabb(rects: np.ndarray) -> np.ndarray:
    """(..., 5) rectangles -> (..., 4) axis-aligned bounds (x0, y0, x1, y1)."""
    c, s = np.abs(np.cos(rects[..., 4])), np.abs(np.sin(rects[..., 4]))
    hx = 0.5 * (c * rects[..., 2] + s * rects[..., 3])
    hy = 0.5 * (s * rects[..., 2] + c * rects[..., 3])
    return np.stack([rects[..., 0] - hx, rects[..., 1] - hy, rects[..., 0] + hx, rects[..., 1] + hy], axis=-1)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F, N, 4) x (F, M, 4) axis-aligned boxes -> (F, N, M) intersection areas."""
    iw = np.minimum(a[:, :, None, 2], b[:, None, :, 2]) - np.maximum(a[:, :, None, 0], b[:, None, :, 0])
    ih = np.minimum(a[:, :, None, 3], b[:, None, :, 3]) - np.maximum(a[:, :, None, 1], b[:, None, :, 1])
    return np.clip(iw, 0.0, None) * np.clip(ih, 0.0, None)


def _iou_bev_padded(rp: np.ndarray, rg: np.ndarray, vp: np.ndarray, vg: np.ndarray, t_min: float) -> np.ndarray:
    """(F, N, 5) x (F, M, 5) cam x-z rectangles with validity (F, N), (F, M) -> (F, N, M) BEV IoU.

    Pairs whose IoU cannot reach ``t_min`` (bound: intersection <= that of the axis-aligned boxes and <= the
    smaller area) are left at 0 without the exact computation.
    """
    area_p, area_g = rp[..., 2] * rp[..., 3], rg[..., 2] * rg[..., 3]
    bound = np.minimum(_overlap(_aabb(rp), _aabb(rg)), np.minimum(area_p[:, :, None], area_g[:, None, :]))
    union = area_p[:, :, None] + area_g[:, None, :] - bound
    cand = vp[:, :, None] & vg[:, None, :] & (bound > 0) & (bound >= (t_min - 2 * _IOU_EPS) * union)
    f, i, j = np.nonzero(cand)
    iou = np.zeros(cand.shape)
    # One call for the candidate pairs of many frames: a per-frame N x M call costs ~1 ms of fixed overhead each.
    iou[f, i, j] = geometry.bev_iou_pairs(rp[f, i], rg[f, j])
    return iou


def _iou_2d_padded(bp: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """(F, N, 4) x (F, M, 4) image boxes (zeros where invalid) -> (F, N, M) IoU, as ``geometry.iou2d``."""
    inter = _overlap(bp, bg)
    area_p = np.clip(bp[..., 2] - bp[..., 0], 0, None) * np.clip(bp[..., 3] - bp[..., 1], 0, None)
    area_g = np.clip(bg[..., 2] - bg[..., 0], 0, None) * np.clip(bg[..., 3] - bg[..., 1], 0, None)
    union = area_p[:, :, None] + area_g[:, None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _pad(values: np.ndarray, frame: np.ndarray, slot: np.ndarray, n_frames: int, width: int) -> np.ndarray:
    """Scatter per-row values (K, ...) into a zero (n_frames, width, ...) array at (frame, slot)."""
    out = np.zeros((n_frames, width, *values.shape[1:]), dtype=values.dtype)
    out[frame, slot] = values
    return out


def _chunks(n_pred: np.ndarray, n_gt: np.ndarray) -> Iterable[tuple[int, int]]:
    """Consecutive frame ranges [start, stop) whose padded (frames, N, M) array stays under _CHUNK_ENTRIES."""
    start, max_n, max_m = 0, 1, 1
    for f in range(len(n_pred)):
        n, m = max(max_n, int(n_pred[f])), max(max_m, int(n_gt[f]))
        if f > start and (f + 1 - start) * n * m > _CHUNK_ENTRIES:
            yield start, f
            start, n, m = f, max(1, int(n_pred[f])), max(1, int(n_gt[f]))
        max_n, max_m = n, m
    if len(n_pred):
        yield start, len(n_pred)


# ----------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------


def _subsample(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))


def _evaluate(
    gt: Labels,
    gt_frame: np.ndarray,
    pred: Labels,
    pred_frame: np.ndarray,
    frame_seq: np.ndarray,
    P2s: Sequence[np.ndarray],
    image_sizes: Sequence[tuple[int, int]],
    cfg: EvalConfig,
) -> dict:
    """The metrics of F frames from filtered, flat tables.

    gt (G rows) / pred (P rows) with frame indices gt_frame (G,) / pred_frame (P,) in [0, F); frame_seq (F,)
    indexes P2s (each (3, 4)) and image_sizes.
    """
    F = len(frame_seq)
    thresholds = cfg.thresholds
    t_min = min(thresholds)

    # Frames are processed in order of size (predictions, then GT), so that the padded arrays of a chunk waste
    # little; nothing computed depends on that order (pooled ties are broken in the original frame order).
    perm = np.lexsort((np.bincount(gt_frame, minlength=F), np.bincount(pred_frame, minlength=F)))
    position = np.empty(F, dtype=np.int64)
    position[perm] = np.arange(F)
    gt_frame, pred_frame, frame_seq = position[gt_frame], position[pred_frame], frame_seq[perm]

    # Predictions by frame, descending score within each frame (stable); GT by frame.
    p_order = np.lexsort((-pred.score, pred_frame))
    pred, pred_frame = pred.select(p_order), pred_frame[p_order]
    g_order = np.argsort(gt_frame, kind="stable")
    gt, gt_frame = gt.select(g_order), gt_frame[g_order]
    n_pred = np.bincount(pred_frame, minlength=F)
    n_gt = np.bincount(gt_frame, minlength=F)
    p_slot = np.arange(len(pred)) - np.repeat(np.cumsum(n_pred) - n_pred, n_pred)
    g_slot = np.arange(len(gt)) - np.repeat(np.cumsum(n_gt) - n_gt, n_gt)

    # Per-row geometry: BEV rectangles and clipped image boxes (projected with each row's sequence P2).
    boxes = {"pred": pred.boxes_cam, "gt": gt.boxes_cam}
    rects = {k: geometry.boxes_cam_to_bev(b) for k, b in boxes.items()}
    img = {k: np.zeros((len(b), 4)) for k, b in boxes.items()}
    for s in np.unique(frame_seq):
        for k, frames in (("pred", pred_frame), ("gt", gt_frame)):
            rows = np.flatnonzero(frame_seq[frames] == s)
            if rows.size:
                img[k][rows] = geometry.boxes_cam_to_image(boxes[k][rows], P2s[s], image_sizes[s])[0]

    metrics = ("bev", "2d")
    tp = {(m, t): np.zeros(len(pred), dtype=bool) for m in metrics for t in thresholds}  # per sorted pred row
    ap_frame = {(m, t): np.zeros(F) for m in metrics for t in thresholds}
    found = {m: np.zeros(len(gt)) for m in metrics}  # best IoU of a prediction whose best GT it is
    p_start, g_start = np.cumsum(n_pred) - n_pred, np.cumsum(n_gt) - n_gt

    for a, b in _chunks(n_pred, n_gt):
        N, M = max(1, int(n_pred[a:b].max())), max(1, int(n_gt[a:b].max()))
        pr = slice(p_start[a], p_start[a] + n_pred[a:b].sum())
        gr = slice(g_start[a], g_start[a] + n_gt[a:b].sum())
        pf, ps, gf, gs = pred_frame[pr] - a, p_slot[pr], gt_frame[gr] - a, g_slot[gr]
        vp = _pad(np.ones(len(ps), bool), pf, ps, b - a, N)
        vg = _pad(np.ones(len(gs), bool), gf, gs, b - a, M)
        ious = {
            "bev": _iou_bev_padded(
                _pad(rects["pred"][pr], pf, ps, b - a, N), _pad(rects["gt"][gr], gf, gs, b - a, M), vp, vg, t_min
            ),
            "2d": _iou_2d_padded(_pad(img["pred"][pr], pf, ps, b - a, N), _pad(img["gt"][gr], gf, gs, b - a, M)),
        }
        for m, iou in ious.items():
            iou *= vp[:, :, None] & vg[:, None, :]
            # Per-class accuracy: each prediction's highest-IoU GT (ties: lowest index) and that IoU.
            best = iou.argmax(axis=2)[pf, ps]
            best_iou = iou.max(axis=2)[pf, ps]
            flat = np.zeros((b - a) * M)
            np.maximum.at(flat, pf * M + best, best_iou)
            found[m][gr] = flat.reshape(b - a, M)[gf, gs]
            # Matching: only predictions reaching the lowest threshold with some GT can ever match.
            rows_any = (iou >= t_min - _IOU_EPS).any(axis=2)  # (Fc, N)
            cf, cn = np.nonzero(rows_any)
            Nc = max(1, int(rows_any.sum(axis=1).max()))
            cpos = np.cumsum(rows_any, axis=1)[cf, cn] - 1
            compact = np.zeros((b - a, Nc, M))
            compact[cf, cpos] = iou[cf, cn]
            matches = _greedy_padded(compact, thresholds)  # (T, Fc, Nc)
            for i, t in enumerate(thresholds):
                hit = np.zeros((b - a, N), dtype=bool)
                hit[cf, cn] = matches[i, cf, cpos] >= 0
                tp[m, t][pr] = hit[pf, ps]
                ap_frame[m, t][a:b] = _ap_sorted(hit, n_pred[a:b], n_gt[a:b])

    # Pooled: every frame's detections ranked together (score ties: original frame order, then rank).
    pooled_order = np.lexsort((p_slot, perm[pred_frame], -pred.score))
    n_total = len(gt)
    out: dict = {"tcr": {}, "pooled": {}, "pr_curves": {"pooled": {}}}
    for m in metrics:
        out["tcr"][m], out["pooled"][m], out["pr_curves"]["pooled"][m] = {}, {}, {}
        for t in thresholds:
            hits = tp[m, t][pooled_order]
            out["tcr"][m][_key(t)] = float(ap_frame[m, t].mean()) if F else 0.0
            ap = _ap_sorted(hits[None], np.array([hits.size]), np.array([n_total]))[0] if hits.size else 0.0
            out["pooled"][m][_key(t)] = float(ap)
            cum = np.cumsum(hits)
            keep = _subsample(hits.size, cfg.pr_points)
            out["pr_curves"]["pooled"][m][_key(t)] = {
                "precision": np.round(cum[keep] / (keep + 1), 5).tolist(),
                "recall": np.round(cum[keep] / max(n_total, 1), 5).tolist(),
            }

    groups = {name: np.isin(gt.type, types) for name, types in CLASS_GROUPS.items()}
    for m in metrics:
        out[f"per_class_{m}"] = {
            name: {
                _key(t): (float(np.mean(found[m][mask] >= t - _IOU_EPS)) if mask.any() else None) for t in thresholds
            }
            for name, mask in groups.items()
        }
    out["n_frames"] = F
    out["n_gt"] = {"total": n_total, **{name: int(mask.sum()) for name, mask in groups.items()}}
    out["n_predictions"] = len(pred)
    out["n_frames_without_gt"] = int(np.sum(n_gt == 0))
    out["n_frames_without_predictions"] = int(np.sum(n_pred == 0))
    out["settings"] = _settings(cfg)
    order = ["tcr", "pooled", "per_class_bev", "per_class_2d", "n_frames", "n_gt", "n_predictions"]
    return {k: out[k] for k in order} | {k: v for k, v in out.items() if k not in order}


def _settings(cfg: EvalConfig) -> dict:
    return {
        **asdict(cfg),
        "class_groups": {k: list(v) for k, v in CLASS_GROUPS.items()},
        "frames": "0..N-2 of each sequence",
        "gt_filter": "types in gt_types, 3D centre (cam, y - h/2) inside the x/y/z ranges (inclusive)",
        "prediction_filter": "3D centre with Z > 0 projecting (P2) to -0.5 < u < W-0.5, -0.5 < v < H-0.5",
        "iou_2d": "clipped image boxes of the 8 projected corners, for GT and predictions alike",
        "matching": "class-agnostic greedy by descending score; best unmatched GT if IoU >= threshold",
        "ap": "all-point interpolation (monotone precision envelope)",
        "tcr": "AP per frame averaged over frames; a frame without GT or predictions scores 0",
        "pooled": "one AP over all frames' detections ranked by score",
        "per_class": "GT found when a prediction whose highest-IoU GT it is reaches the threshold",
    }


def _flatten(by_frame: Mapping[FrameKey, Labels], index: Mapping[FrameKey, int]) -> tuple[Labels, np.ndarray]:
    keys = [k for k in by_frame if k in index]
    parts = [by_frame[k] for k in keys]
    frame = np.repeat(np.array([index[k] for k in keys], dtype=np.int64), [len(p) for p in parts])
    return Labels.concat(parts), frame


def evaluate_frames(
    gt_by_frame: Mapping[FrameKey, Labels],
    pred_by_frame: Mapping[FrameKey, Labels],
    P2_by_seq: Mapping[str, np.ndarray],
    cfg: EvalConfig = EvalConfig(),
    image_size_by_seq: Mapping[str, tuple[int, int]] | None = None,
) -> dict:
    """Object discovery metrics of a set of frames (pure: no I/O).

    Args:
        gt_by_frame: ``{(seq, frame): Labels}``, the label_02 rows of each evaluated frame (an empty Labels for
            a frame without objects). Its keys are the evaluated frames. Filtered here with :func:`filter_gt`.
        pred_by_frame: ``{(seq, frame): Labels}`` with scores, cam-frame boxes; frames missing here have no
            predictions, keys not in ``gt_by_frame`` are ignored. Filtered with :func:`filter_predictions`.
        P2_by_seq: ``{seq: (3, 4) P2}`` of every sequence in the keys.
        cfg: thresholds, region, default image size.
        image_size_by_seq: ``{seq: (width, height)}`` where known; others use ``cfg.image_size``.

    Returns:
        ``{"tcr": {"bev": {"0.1": ap, ...}, "2d": {...}}, "pooled": {...}, "per_class_bev": {"Vehicle":
        {"0.1": acc, ...}, "Pedestrian": ..., "Cyclist": ...}, "per_class_2d": {...}, "n_frames",
        "n_gt": {"total", "Vehicle", ...}, "n_predictions", "pr_curves": {"pooled": {"bev": {"0.1":
        {"precision": [...], "recall": [...]}, ...}, "2d": ...}}, "n_frames_without_gt",
        "n_frames_without_predictions", "settings"}``, JSON-able. A class without GT has accuracy None.
    """
    keys = list(gt_by_frame)
    seqs = sorted({s for s, _ in keys})
    missing = [s for s in seqs if s not in P2_by_seq]
    if missing:
        raise KeyError(f"P2_by_seq has no P2 for sequence(s) {missing}")
    seq_index = {s: i for i, s in enumerate(seqs)}
    sizes = [tuple((image_size_by_seq or {}).get(s, cfg.image_size)) for s in seqs]
    P2s = [np.asarray(P2_by_seq[s], dtype=np.float64).reshape(3, 4) for s in seqs]
    index = {k: i for i, k in enumerate(keys)}
    frame_seq = np.array([seq_index[s] for s, _ in keys], dtype=np.int64)
    gt, gt_frame = _flatten(gt_by_frame, index)
    pred, pred_frame = _flatten(pred_by_frame, index)
    return _evaluate_flat(gt, gt_frame, pred, pred_frame, frame_seq, P2s, sizes, cfg)


def _evaluate_flat(
    gt: Labels,
    gt_frame: np.ndarray,
    pred: Labels,
    pred_frame: np.ndarray,
    frame_seq: np.ndarray,
    P2s: Sequence[np.ndarray],
    sizes: Sequence[tuple[int, int]],
    cfg: EvalConfig,
) -> dict:
    """Filter flat tables (rows with frame indices in [0, F)) and evaluate them."""
    keep_g = _gt_mask(gt, cfg)
    keep_p = np.zeros(len(pred), dtype=bool)
    for i in np.unique(frame_seq):
        rows = np.flatnonzero(frame_seq[pred_frame] == i)
        keep_p[rows] = _pred_mask(pred.select(rows), P2s[i], sizes[i], cfg)
    return _evaluate(
        gt.select(keep_g), gt_frame[keep_g], pred.select(keep_p), pred_frame[keep_p], frame_seq, P2s, sizes, cfg
    )


# ----------------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------------


def load_predictions(pred_dir: str | Path, seq: str | int, fmt: PredictionFormat = "kitti") -> Labels:
    """Read the predictions of one sequence (cam-frame boxes with scores).

    Formats:
        ``kitti``: ``pred_dir/SSSS.txt``, a results file in label_02 layout with the score last (18 columns),
        or else ``pred_dir/SSSS/NNNNNN.txt``, one object-benchmark file per frame (16 columns, score last).
        ``ab3dmot``: ``pred_dir/<Class>/SSSS.txt`` comma-separated AB3DMOT detections
        (:func:`sct_core.kitti.read_ab3dmot_dir`).

    Raises:
        FileNotFoundError naming the missing folder or file; KittiFormatError (``file:line``) for a bad line;
        ValueError for rows without a score.
    """
    pred_dir, name = Path(pred_dir), seq_name(seq)
    if not pred_dir.is_dir():
        raise FileNotFoundError(f"prediction folder not found: {pred_dir}")
    if fmt == "ab3dmot":
        return read_ab3dmot_dir(pred_dir, name)
    if fmt != "kitti":
        raise ValueError(f"prediction format must be 'kitti' or 'ab3dmot', got {fmt!r}")
    results, per_frame = pred_dir / f"{name}.txt", pred_dir / name
    if results.is_file():
        labels, source = read_labels(results), results
    elif per_frame.is_dir():
        files = sorted(p for p in per_frame.glob("*.txt") if p.stem.isdigit())
        labels = Labels.concat([read_object_labels(p, frame=int(p.stem)) for p in files])
        source = per_frame
    else:
        raise FileNotFoundError(
            f"predictions of sequence {name} not found: neither {results} nor {per_frame}/NNNNNN.txt exists"
        )
    if np.isnan(labels.score).any():
        row = int(np.flatnonzero(np.isnan(labels.score))[0])
        raise ValueError(
            f"{source}: prediction rows need a score (last column; 18 columns in results files), "
            f"row {row + 1} (frame {int(labels.frame[row])}) has none"
        )
    return labels


def evaluate_sequences(
    root: str | Path,
    seqs: Sequence[str | int],
    pred_dir: str | Path,
    fmt: PredictionFormat = "kitti",
    cfg: EvalConfig = EvalConfig(),
    split: str = "training",
    n_frames: Mapping[str, int] | None = None,
) -> dict:
    """Evaluate predictions on KITTI tracking sequences; reads only label_02/SSSS.txt, calib/SSSS.txt and
    the predictions.

    The frame count N of a sequence is ``n_frames[seq]`` if given, else the highest velodyne frame + 1 where the
    sequence has scans, else the label file's highest frame + 1; frames 0..N-2 are evaluated. A label row of a
    frame past the sequence's scans is a KittiFormatError naming its line: such a row would add hundreds of empty
    frames to the average without a word.
    The image size is the sequence's own, from the headers of all its image_02 PNGs (they must agree:
    :attr:`sct_core.kitti.TrackingSequence.image_size`), else ``cfg.image_size``.

    Returns:
        The :func:`evaluate_frames` metrics, with ``settings`` extended by root, split, format, predictions and
        per sequence ``{"n_frames", "n_frames_source", "image_size"}``, and ``gt_unknown_types``: the label
        rows of types neither evaluated nor ignored on purpose (:data:`IGNORED_TYPES`), per type.
    """
    split_dir = Path(root) / split
    names = [seq_name(s) for s in seqs]
    if not names:
        raise ValueError("no sequences to evaluate")
    # Every missing label file named at once: an unlabelled sequence (a drive of one's own) has nothing to compare
    # with, and finding that out one sequence per run would be slow.
    unlabelled = [
        split_dir / "label_02" / f"{n}.txt" for n in names if not (split_dir / "label_02" / f"{n}.txt").is_file()
    ]
    if unlabelled:
        which = ", ".join(p.stem for p in unlabelled)
        raise FileNotFoundError(
            f"no labels to evaluate against for sequence(s) {which}: missing {', '.join(map(str, unlabelled))}; "
            "evaluation needs KITTI label_02 files (an unlabelled sequence can be looked at with sct-viz serve or "
            "render, which show its boxes without a GT comparison)"
        )
    gt_parts, pred_parts, gt_frames, pred_frames, frame_seq = [], [], [], [], []
    P2s: list[np.ndarray] = []
    sizes: list[tuple[int, int]] = []
    per_seq: dict[str, dict] = {}
    unknown: dict[str, int] = {}
    for i, name in enumerate(names):
        label_path = split_dir / "label_02" / f"{name}.txt"
        labels = read_labels(label_path)
        P2s.append(read_calib(split_dir / "calib" / f"{name}.txt", require_imu=False).P2)
        n_labels = int(labels.frame.max()) + 1 if len(labels) else 0
        sequence = TrackingSequence(split_dir, name)
        scans = sequence.frames("velodyne")
        n_files = scans[-1] + 1 if scans else 0  # a sequence's frames are its scans' (images may be a sample)
        if n_frames is not None and name in n_frames:
            count, source = int(n_frames[name]), "given"
        elif n_files:
            count, source = n_files, "velodyne files (highest frame + 1)"
            if n_labels > n_files:
                _label_past_scans(label_path, labels, n_files)
        else:
            count, source = n_labels, "label_02 (highest frame + 1)"
        for t in labels.type[~np.isin(labels.type, cfg.gt_types + IGNORED_TYPES)]:
            unknown[str(t)] = unknown.get(str(t), 0) + 1
        sizes.append(sequence.image_size if sequence.frames("image_02") else tuple(cfg.image_size))
        n_eval, offset = max(count - 1, 0), len(frame_seq)
        for table, parts, frames in (
            (labels, gt_parts, gt_frames),
            (load_predictions(pred_dir, name, fmt), pred_parts, pred_frames),
        ):
            rows = table.select((table.frame >= 0) & (table.frame < n_eval))
            parts.append(rows)
            frames.append(rows.frame + offset)
        frame_seq.extend([i] * n_eval)
        per_seq[name] = {"n_frames": count, "n_frames_source": source, "image_size": list(sizes[-1])}
    metrics = _evaluate_flat(
        Labels.concat(gt_parts),
        np.concatenate(gt_frames),
        Labels.concat(pred_parts),
        np.concatenate(pred_frames),
        np.array(frame_seq, dtype=np.int64),
        P2s,
        sizes,
        cfg,
    )
    metrics["settings"] |= {
        "root": str(root),
        "split": split,
        "predictions": str(pred_dir),
        "format": fmt,
        "sequences": per_seq,
    }
    metrics["gt_unknown_types"] = dict(sorted(unknown.items()))
    return metrics


def _label_past_scans(path: Path, labels: Labels, n_files: int) -> None:
    """Raise KittiFormatError naming the first line of ``path`` whose frame has no scan (frame >= ``n_files``)."""
    bad = int(labels.frame[np.flatnonzero(labels.frame >= n_files)[0]])
    lineno = next(
        (i for i, raw in enumerate(path.read_bytes().splitlines(), 1) if raw.split()[:1] == [str(bad).encode()]),
        0,
    )
    raise KittiFormatError(
        f"{path}:{lineno}: frame {bad} has no scan (the sequence's scans are frames 0..{n_files - 1}); a label of a "
        "frame outside the sequence would be evaluated as a frame without predictions"
    )


# ----------------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------------


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def markdown_table(metrics: Mapping, protocol: Protocol = "tcr") -> str:
    """The metrics as markdown: mAP rows (BEV, 2D) per protocol, ``protocol`` first, columns the thresholds;
    then the per-class accuracies (Table II layout) and the counts."""
    if protocol not in ("tcr", "pooled"):
        raise ValueError(f"protocol must be 'tcr' or 'pooled', got {protocol!r}")
    keys = list(metrics["tcr"]["bev"])
    head = "| " + " | ".join(keys) + " |"
    rule = "|---" * (len(keys) + 2) + "|"
    lines = ["| Eval. | Protocol " + head, rule]
    for p in (protocol, "pooled" if protocol == "tcr" else "tcr"):
        for m, label in (("bev", "BEV"), ("2d", "2D")):
            lines.append(f"| {label} | {p} | " + " | ".join(_fmt(metrics[p][m][k]) for k in keys) + " |")
    lines += ["", "| Class | Eval. " + head + " GT |", rule + "---|"]
    for name in metrics["per_class_bev"]:
        for m, label in (("2d", "2D"), ("bev", "BEV")):
            row = metrics[f"per_class_{m}"][name]
            lines.append(
                f"| {name} | {label} | " + " | ".join(_fmt(row[k]) for k in keys) + f" | {metrics['n_gt'][name]} |"
            )
    n_gt = metrics["n_gt"]
    lines += [
        "",
        f"frames {metrics['n_frames']} (without GT {metrics.get('n_frames_without_gt', 'n/a')}, without "
        f"predictions {metrics.get('n_frames_without_predictions', 'n/a')}); GT {n_gt['total']}; "
        f"predictions {metrics['n_predictions']}; mAP@IoU, class-agnostic; tcr: AP per frame averaged over "
        "frames, pooled: one AP over all detections",
    ]
    return "\n".join(lines) + "\n"


def run_evaluate(
    root: str | Path,
    seqs: str | Sequence[str | int],
    predictions: str | Path,
    fmt: PredictionFormat = "kitti",
    protocol: Protocol = "tcr",
    out: str | Path = "metrics.json",
    cfg: EvalConfig = EvalConfig(),
    split: str = "training",
    force: bool = False,
) -> dict:
    """``sct-core evaluate``: evaluate, write ``out`` (metrics JSON) atomically, return the metrics.

    ``out`` is checked first (:func:`sct_core.outputs.check_output`): never a folder, a prediction or label file
    read here, or an existing file that is not a metrics file unless ``force``.

    Args:
        root: KITTI tracking root (holds ``split/label_02`` and ``split/calib``).
        seqs: sequence names or a comma-separated string ("0010,0011").
        predictions: prediction folder (see :func:`load_predictions`).
        fmt: "kitti" or "ab3dmot".
        protocol: which protocol the printed table shows first (both are computed); stored in settings.
        out: metrics JSON path; written to a temporary file beside it, then renamed.
        cfg: evaluation settings.
        split: "training" (the only split with labels).
        force: replace an existing ``out`` that is not a metrics file.

    Returns:
        The metrics dict; print ``markdown_table(metrics, protocol)`` for the table.
    """
    if protocol not in ("tcr", "pooled"):
        raise ValueError(f"protocol must be 'tcr' or 'pooled', got {protocol!r}")
    names = [seq_name(s) for s in (seqs.split(",") if isinstance(seqs, str) else seqs) if str(s).strip()]
    split_dir = Path(root) / split
    pred_files = [Path(predictions) / f"{n}.txt" for n in names] + [Path(predictions) / n for n in names]
    check_output(
        out,
        "--out",
        kind="file",
        inputs={
            "--predictions": [Path(predictions), *pred_files],
            "label_02": [split_dir / "label_02" / f"{n}.txt" for n in names],
            "calib": [split_dir / "calib" / f"{n}.txt" for n in names],
        },
        own=is_metrics_file,
        force=force,
        command="sct-core evaluate",
    )
    metrics = evaluate_sequences(root, names, predictions, fmt, cfg, split)
    metrics["settings"]["protocol"] = protocol
    write_json_atomic(out, metrics)
    return metrics


def is_metrics_file(path: Path) -> bool:
    """Whether ``path`` is a metrics file :func:`run_evaluate` wrote (its top-level keys), so it may be replaced."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and {"tcr", "pooled", "settings"} <= data.keys()
