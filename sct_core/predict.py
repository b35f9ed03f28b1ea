"""Inference: boxes from one BEV image (paper: "Overview": at test time only the BEV image is needed).

The dense box image B~ is decoded CenterNet-style: confidence peaks (3 x 3 local maxima above a score threshold,
at most ``max_boxes``), their boxes, then rotated non-maximum suppression in BEV (many pixels of one object predict
nearly the same box). Each kept box is then replaced by the confidence-weighted mean of the boxes that pixels above
the threshold predict within ``vote_radius_m`` of its centre (box voting): every pixel on an object regresses the
same box, and their mean is steadier than the one box at the peak. With ``refine`` (the default) each box is then
fitted again to the scan points about it, the way the static pseudo-GT boxes are fitted to frame t
(:func:`refine_boxes`), and a refitted box that overlaps a better one is dropped (``refit_nms_iou``). With
``flip`` (the default) the output decoded is the mean of the network's outputs for the BEV image and for its
mirror in y, and with ``turns_deg`` for the scan turned about the sensor too (:func:`network_output`). Each box
gets the KITTI type of the nearest anchor size. ``run_predict`` writes a sequence's predictions as one KITTI
results file (label_02 layout plus score), the input of ``sct-core evaluate``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from sct_core import kitti
from sct_core.anchors import fit_lhw
from sct_core.bev import BevConfig, encode_bev
from sct_core.boxfit import fit_amodal, fit_to_boxes_velo, lshape_yaw
from sct_core.crop import point_clusters
from sct_core.decoding import DecodeConfig
from sct_core.geometry import (
    bev_intersection_area,
    bev_iou_pairs,
    bev_iou_velo,
    boxes_cam_to_image,
    boxes_velo_to_bev,
    boxes_velo_to_cam,
    points_in_boxes_velo,
    rot_z,
    transform_points,
)
from sct_core.model import ModelConfig, boxes_velo_from, decode, mean_of_looks, mirror_y_raw, unturn_raw
from sct_core.outputs import atomic_write, check_output, file_sha256, write_json_atomic
from sct_core.pseudo_gt import PseudoGTConfig, static_boxes
from sct_core.track import candidate_points
from sct_core.workers import INTERRUPTS, is_interrupt

ANCHOR_TYPES = ("Pedestrian", "Cyclist", "Car")


def network_output(
    model: torch.nn.Module,
    points_velo: np.ndarray,
    bev_cfg: BevConfig,
    cfg: DecodeConfig,
    bev: torch.Tensor | None = None,
    raw: torch.Tensor | None = None,
) -> torch.Tensor:
    """The (1, 8, h, w) raw output :func:`decode_boxes` reads for one scan (N, >= 3 velo points) on grid
    ``bev_cfg``: the network's output for its BEV image, or with :attr:`DecodeConfig.flip` and
    :attr:`DecodeConfig.turns_deg` the mean of every look (:func:`sct_core.model.mean_of_looks`), all images in one
    batch. ``bev`` (1, C, H, W) and ``raw``: the scan's own image and output where they are at hand (the viewer keeps
    them), so that only the other looks are run."""
    device = next(model.parameters()).device
    if bev is None:
        bev = torch.from_numpy(encode_bev(points_velo, bev_cfg))[None].to(device)
    if not cfg.flip and not cfg.turns_deg:
        return model(bev) if raw is None else raw
    lo, hi = bev_cfg.y_range_m
    if cfg.flip and lo != -hi:
        raise ValueError(
            f"the test-time flip needs a grid symmetric in y, this model's is bev.y_range_m={list(bev_cfg.y_range_m)}"
            " (predict with --no-flip)"
        )
    images = [bev]  # the scan's own image, then one per turn
    for deg in cfg.turns_deg:
        turned = np.array(points_velo, np.float32, copy=True)
        turned[:, :2] = points_velo[:, :2] @ rot_z(math.radians(deg))[:2, :2].T.astype(np.float32)
        images.append(torch.from_numpy(encode_bev(turned, bev_cfg))[None].to(device))
    batch: list[torch.Tensor] = []
    kinds: list[tuple[int, bool]] = []  # (image, mirrored) of each batch entry
    for i, image in enumerate(images):
        if i > 0 or raw is None:
            batch.append(image)
            kinds.append((i, False))
        if cfg.flip:
            batch.append(image.flip(-1))
            kinds.append((i, True))
    everywhere = torch.ones(bev_cfg.output_size, dtype=torch.bool, device=device)
    looks, weights = ([raw], [everywhere]) if raw is not None else ([], [])
    for (i, mirrored), out in zip(kinds, model(torch.cat(batch)).split(1), strict=True):
        out = mirror_y_raw(out) if mirrored else out
        valid = everywhere
        if i > 0:
            out, valid = unturn_raw(out, cfg.turns_deg[i - 1], model.cfg, bev_cfg)
        looks.append(out)
        weights.append(valid)
    return mean_of_looks(torch.cat(looks), torch.stack(weights))


def nms_bev(boxes_velo: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy rotated NMS in the velo x-y plane: indices kept, by descending score."""
    order = np.argsort(-scores, kind="stable")
    if order.size == 0:
        return order
    iou = bev_iou_velo(boxes_velo[order], boxes_velo[order])
    keep = np.ones(order.size, dtype=bool)
    for i in range(order.size):
        if keep[i]:
            keep[i + 1 :] &= iou[i, i + 1 :] <= iou_threshold
    return order[keep]


def decode_boxes(
    raw: torch.Tensor, model_cfg: ModelConfig, bev_cfg: BevConfig, cfg: DecodeConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of one frame's network output.

    Args:
        raw: (1, 8, h, w) network output.

    Returns:
        boxes_velo (N, 7) ``x, y, z, l, w, h, yaw`` and scores (N,), highest score first.
    """
    decoded = decode(raw.float(), model_cfg, bev_cfg)
    kappa = decoded["kappa"][0]  # (h, w)
    peak = torch.nn.functional.max_pool2d(kappa[None, None], 3, stride=1, padding=1)[0, 0] == kappa
    cand = torch.nonzero(peak & (kappa >= cfg.score_threshold), as_tuple=False)
    scores = kappa[cand[:, 0], cand[:, 1]]
    top = torch.argsort(scores, descending=True)[: cfg.max_boxes]
    cand, scores = cand[top], scores[top]
    all_boxes = boxes_velo_from(decoded)[0]  # (h, w, 7)
    boxes = all_boxes[cand[:, 0], cand[:, 1]]  # (N, 7)
    b, s = boxes.detach().cpu().numpy().astype(np.float64), scores.detach().cpu().numpy().astype(np.float64)
    confident = kappa >= cfg.score_threshold
    voters = all_boxes[confident].detach().cpu().numpy().astype(np.float64)  # (V, 7)
    weights = kappa[confident].detach().cpu().numpy().astype(np.float64)
    if cfg.support and len(b):
        pixel_area = bev_cfg.pixel_size_x_m * bev_cfg.pixel_size_y_m * bev_cfg.stride**2  # one output pixel
        support = box_support(b, voters, weights, cfg.support_radius_m, pixel_area)
        s = s * support / (1.0 + support)
    keep = nms_bev(b, s, cfg.nms_iou)
    b, s = b[keep], s[keep]
    if cfg.vote_radius_m > 0 and len(b):
        b = vote_boxes(b, voters, weights, cfg.vote_radius_m)
    return b, s


def box_support(
    boxes_velo: np.ndarray, voters: np.ndarray, weights: np.ndarray, radius_m: float, pixel_area_m2: float
) -> np.ndarray:
    """(N,) support of each box (N, 7) (velo): the sum of ``weights`` (V,) of the ``voters`` (V, 7) whose centre
    lies within ``radius_m`` of the box's in BEV, over the box's footprint in output pixels (l * w /
    ``pixel_area_m2``, at least 1) (DecodeConfig.support). A voter may support several boxes."""
    if len(voters) == 0:
        return np.zeros(len(boxes_velo))
    # A KD-tree of the voters: thousands of confident pixels against 100 peaks, a dense (N, V) matrix cost 20 ms.
    near = cKDTree(voters[:, :2]).query_ball_point(boxes_velo[:, :2], radius_m)
    mass = np.array([weights[i].sum() for i in near], dtype=np.float64).reshape(len(boxes_velo))
    footprint = np.maximum(boxes_velo[:, 3] * boxes_velo[:, 4] / pixel_area_m2, 1.0)
    return mass / footprint


def vote_boxes(boxes_velo: np.ndarray, voters: np.ndarray, weights: np.ndarray, radius_m: float) -> np.ndarray:
    """Each box (N, 7) replaced by the ``weights``-weighted mean of the ``voters`` (V, 7) whose centre lies within
    ``radius_m`` of its own in BEV; a voter goes to its nearest box only. Yaw is averaged as a doubled angle
    (a box is the same under a half turn) and kept in the convention of the box it replaces."""
    if len(voters) == 0:
        return boxes_velo
    d = np.linalg.norm(voters[:, None, :2] - boxes_velo[None, :, :2], axis=2)  # (V, N)
    nearest = d.argmin(axis=1)
    near = d[np.arange(len(voters)), nearest] <= radius_m
    out = boxes_velo.copy()
    for k in range(len(boxes_velo)):
        sel = near & (nearest == k)
        if not sel.any():
            continue
        w = weights[sel] / weights[sel].sum()
        out[k, :6] = w @ voters[sel, :6]
        mean2 = np.arctan2(w @ np.sin(2 * voters[sel, 6]), w @ np.cos(2 * voters[sel, 6])) / 2
        # Of the two headings of the averaged axis, keep the one nearer the original box's.
        turn = np.round((boxes_velo[k, 6] - mean2) / np.pi) * np.pi
        out[k, 6] = mean2 + turn
    return out


def refine_boxes(
    boxes_velo: np.ndarray,
    points_cam: np.ndarray,
    T_cam_velo: np.ndarray,
    min_iou: float = 0.1,
    pgt: PseudoGTConfig | None = None,
    labels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes refitted to the scan, as :func:`sct_core.pseudo_gt.static_boxes` fits a static object of frame t.

    Each box is cropped by the cylinder of the anchor nearest its size about its centre (cut to the nearest
    cluster of points, re-centred ``pgt.complete.recentre`` times), its yaw taken from the crop's edges, and completed
    to that anchor. A crop that shows one face no longer than the anchor's width (a car's rear, or a side cut short)
    is kept as the network predicted it, as are crops with fewer than ``pgt.min_points`` points and fits whose BEV
    IoU with the network's box is below ``min_iou``. The network regresses a box from one pillar's view of the
    scene; the fit sees every point of the object, which places a car's faces to a few centimetres.

    Args:
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw``, velo frame.
        points_cam: (M, 3) candidate points of the scan (:func:`sct_core.track.candidate_points`: ground left out),
            rectified camera frame.
        T_cam_velo: (4, 4) velo -> rectified camera.
        min_iou: smallest BEV IoU of a refitted box with the network's.
        pgt: the fit's settings (anchors, static.cluster_m, complete.recentre and margin, min_points); default
            ``PseudoGTConfig()``.
        labels: (M,) cluster of each point (:func:`sct_core.crop.point_clusters` with ``pgt.static.cluster_m``) where
            the caller has them; computed here otherwise.

    Returns:
        boxes_velo (N, 7), refitted where ``refined`` (N,) bool.
    """
    pgt = pgt if pgt is not None else PseudoGTConfig()
    boxes = np.asarray(boxes_velo, dtype=np.float64).reshape(-1, 7)
    refined = np.zeros(len(boxes), dtype=bool)
    if len(boxes) == 0 or len(points_cam) == 0:
        return boxes.copy(), refined
    anchors = pgt.anchors()
    lwh = fit_lhw(anchors)[:, [0, 2, 1]].double().numpy()  # (A, 3) as velo (l, w, h)
    row = np.argmin(np.linalg.norm(boxes[:, None, 3:6] - lwh[None], axis=2), axis=1)
    T = torch.as_tensor(T_cam_velo, dtype=torch.float32)
    pts = torch.as_tensor(points_cam, dtype=torch.float32)
    centres = torch.from_numpy(boxes[:, :3]).float() @ T[:3, :3].T + T[:3, 3]
    if pgt.static.cluster_m is None:
        clusters = None
    elif labels is not None:
        clusters = torch.as_tensor(labels, dtype=torch.long)
    else:
        clusters = point_clusters(pts, pgt.static.cluster_m)
    box, n_pts, short, _, _ = static_boxes(pts, centres, torch.from_numpy(row), anchors, pgt, clusters)
    fit = fit_to_boxes_velo(box.centre, box.dims, box.ry, torch.linalg.inv(T)).double().numpy()
    ok = ((box.completed_by >= 0) & (n_pts >= pgt.min_points) & ~short).numpy()
    iou = bev_iou_pairs(boxes_velo_to_bev(boxes), boxes_velo_to_bev(fit))
    refined = ok & (iou >= min_iou)
    out = boxes.copy()
    out[refined] = fit[refined]
    return out, refined


def extend_boxes(
    boxes_velo: np.ndarray,
    points_cam: np.ndarray,
    T_cam_velo: np.ndarray,
    max_lw_m: tuple[float, float],
    pgt: PseudoGTConfig | None = None,
    labels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes of objects longer than every anchor: a box whose cluster of points runs on past it is refitted to
    the whole cluster, if that is longer than the largest anchor (times ``pgt.complete.margin``) and no longer or
    wider than ``max_lw_m``; the boxes that lie mostly inside such a box are dropped.

    The cylinder of the largest anchor (the paper's car) holds 5 m of a 10 m truck or a bus, which the network
    then boxes as a car at one end, or as two. The connected cluster (:func:`sct_core.crop.point_clusters`,
    ``pgt.static.cluster_m``) is the whole vehicle: the ground is not among the candidate points, and 0.6 m of empty
    space separates two objects.

    Args:
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw``, velo frame, highest score first.
        points_cam: (M, 3) candidate points of the scan (ground left out), rectified camera frame.
        T_cam_velo: (4, 4) velo -> rectified camera.
        max_lw_m: (length, width) in metres that a refitted box may not exceed.
        pgt: the settings of the fit (anchors, static.cluster_m, complete.margin and min_seen, min_points).
        labels: (M,) cluster of each point (as :func:`refine_boxes`), or None: computed here.

    Returns:
        boxes_velo (N, 7) with the extended boxes replaced, ``extended`` (N,) bool and ``keep`` (N,) bool: False
        for a box with at least half its footprint inside an extended box of a higher score.
    """
    pgt = pgt if pgt is not None else PseudoGTConfig()
    boxes = np.asarray(boxes_velo, dtype=np.float64).reshape(-1, 7).copy()
    n = len(boxes)
    extended, keep = np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
    if n == 0 or len(points_cam) < pgt.min_points or pgt.static.cluster_m is None:
        return boxes, extended, keep
    T_velo_cam = np.linalg.inv(np.asarray(T_cam_velo, dtype=np.float64))
    pts = np.asarray(points_cam, dtype=np.float64)
    if labels is None:
        labels = point_clusters(torch.as_tensor(pts, dtype=torch.float32), pgt.static.cluster_m).numpy()
    labels = np.asarray(labels, dtype=np.int64)
    inside = points_in_boxes_velo(transform_points(T_velo_cam, pts), boxes)  # (N, M)
    total = np.bincount(labels)
    # Each cluster's axis-aligned extent in the camera x-z plane: one that cannot fit in max_lw_m is no vehicle
    # (a facade, a hedge), and fitting it would cost the most.
    lo = np.full((total.size, 2), np.inf)
    hi = np.full((total.size, 2), -np.inf)
    np.minimum.at(lo, labels, pts[:, [0, 2]])
    np.maximum.at(hi, labels, pts[:, [0, 2]])
    too_large = np.linalg.norm(hi - lo, axis=1) > math.hypot(*max_lw_m)
    own = np.full(n, -1)
    for i in np.flatnonzero(inside.sum(axis=1) >= pgt.min_points):
        lab, count = np.unique(labels[inside[i]], return_counts=True)
        k = int(np.argmax(count))
        # The cluster runs on past the box: a quarter of it or more lies outside.
        if not too_large[lab[k]] and total[lab[k]] - count[k] >= max(pgt.min_points, 0.25 * total[lab[k]]):
            own[i] = lab[k]
    rows = np.flatnonzero(own >= 0)
    if rows.size == 0:
        return boxes, extended, keep
    # Each cluster is fitted once, however many boxes lie on it.
    clusters, of_row = np.unique(own[rows], return_inverse=True)
    members = [np.flatnonzero(labels == c) for c in clusters]
    C = clusters.size
    sid = torch.from_numpy(np.repeat(np.arange(C), [len(m) for m in members]))
    pid = torch.from_numpy(np.concatenate(members))
    tp = torch.from_numpy(pts).float()
    phi = lshape_yaw(tp, sid, pid, C)
    seen = fit_amodal(tp, sid, pid, C, phi, None).visible_dims
    first = seen[:, 0] >= seen[:, 2]  # the longer side runs along phi
    phi = torch.where(first, phi, phi + torch.pi / 2)
    length = torch.maximum(seen[:, 0], seen[:, 2])
    width = torch.minimum(seen[:, 0], seen[:, 2])
    a = fit_lhw(pgt.anchors())[-1]  # the largest anchor: (length, height, width)
    ok = (length > a[0] * pgt.complete.margin) & (length <= max_lw_m[0]) & (width <= max_lw_m[1])
    want = torch.stack([length, a[1].expand_as(length), torch.maximum(width, a[2])], dim=-1)
    box = fit_amodal(tp, sid, pid, C, phi, want[:, None, :] * 1.001, min_seen=pgt.complete.min_seen)
    fit = fit_to_boxes_velo(box.centre, box.dims, box.ry, torch.from_numpy(T_velo_cam).float()).double()
    fit, ok = fit.numpy()[of_row], ok.numpy()[of_row]  # (len(rows), ...) per box
    # The box it replaces must lie on the refitted one (its centre inside it), or the cluster is another's.
    ok &= points_in_boxes_velo(boxes[rows, :3], fit).diagonal()
    boxes[rows[ok]] = fit[ok]
    extended[rows[ok]] = True
    rects = boxes_velo_to_bev(boxes)
    area = rects[:, 2] * rects[:, 3]
    for i in np.flatnonzero(extended):
        if not keep[i]:
            continue
        later = np.arange(i + 1, n)
        later = later[keep[later]]
        if later.size:
            cover = bev_intersection_area(rects[later], rects[i : i + 1])[:, 0] / np.maximum(area[later], 1e-9)
            keep[later[cover >= 0.5]] = False
    return boxes, extended & keep, keep


def anchor_types(dims_lwh: np.ndarray, model_cfg: ModelConfig) -> list[str]:
    """KITTI type of the anchor nearest to each box size (N, 3) (Euclidean distance of (l, w, h))."""
    anchors = np.asarray(model_cfg.anchor_dims_lwh, dtype=np.float64)
    if len(dims_lwh) == 0:
        return []
    nearest = np.argmin(np.linalg.norm(dims_lwh[:, None, :] - anchors[None], axis=2), axis=1)
    return [ANCHOR_TYPES[i] if i < len(ANCHOR_TYPES) else f"Anchor{i}" for i in nearest]


def boxes_on_the_scan(
    boxes_velo: np.ndarray,
    scores: np.ndarray,
    points_cam: np.ndarray,
    T_cam_velo: np.ndarray,
    cfg: DecodeConfig,
    pgt: PseudoGTConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The decoded boxes placed on the scan (``DecodeConfig.refine``): refitted (:func:`refine_boxes`), extended
    to long vehicles with ``cfg.long_boxes`` (:func:`extend_boxes`), then the boxes that overlap a higher-scored one
    above ``cfg.refit_nms_iou`` dropped.

    Args:
        boxes_velo: (N, 7) ``x, y, z, l, w, h, yaw``, velo frame, highest score first (:func:`decode_boxes`).
        scores: (N,) their scores.
        points_cam: (M, 3) candidate points of the scan (ground left out), rectified camera frame.
        T_cam_velo: (4, 4) velo -> rectified camera.
        cfg: the decode settings.
        pgt: the fit's settings; default ``PseudoGTConfig()``.

    Returns:
        boxes_velo (K, 7) and scores (K,), K <= N, highest score first.
    """
    pgt = pgt if pgt is not None else PseudoGTConfig()
    labels = None
    if pgt.static.cluster_m is not None:  # computed once for the refit and the extension, as the refit computed them
        labels = point_clusters(torch.as_tensor(points_cam, dtype=torch.float32), pgt.static.cluster_m).numpy()
    boxes_velo, _ = refine_boxes(boxes_velo, points_cam, T_cam_velo, cfg.refine_iou, pgt, labels)
    if cfg.long_boxes:
        boxes_velo, _, keep = extend_boxes(boxes_velo, points_cam, T_cam_velo, cfg.long_lw_m, pgt, labels)
        boxes_velo, scores = boxes_velo[keep], scores[keep]
    if cfg.refit_nms_iou < 1.0 and len(boxes_velo):
        # nms_bev's order is by descending score, which the boxes already have: the rows keep their order.
        keep = nms_bev(boxes_velo, scores, cfg.refit_nms_iou)
        boxes_velo, scores = boxes_velo[keep], scores[keep]
    return boxes_velo, scores


def labels_from_output(
    raw: torch.Tensor,
    model_cfg: ModelConfig,
    calib: kitti.Calib,
    frame: int,
    bev_cfg: BevConfig,
    cfg: DecodeConfig,
    points_cam: np.ndarray | None = None,
    pgt: PseudoGTConfig | None = None,
) -> kitti.Labels:
    """KITTI result rows (track id -1, score last) of one frame's network output (1, 8, h, w).

    ``points_cam``: (M, 3) the scan's candidate points, rectified camera frame (:func:`sct_core.track
    .candidate_points`), which ``cfg.refine`` fits the boxes to; required then. ``pgt``: the settings (anchors)
    of that fit, the model's training run's (:func:`sct_core.checkpoint.checkpoint_settings`); default the paper's.
    """
    boxes_velo, scores = decode_boxes(raw, model_cfg, bev_cfg, cfg)
    if len(boxes_velo) == 0:
        return kitti.Labels.empty()
    if cfg.refine:
        if points_cam is None:
            raise ValueError("DecodeConfig.refine fits the boxes to the scan: pass its candidate points (points_cam)")
        boxes_velo, scores = boxes_on_the_scan(boxes_velo, scores, points_cam, calib.T_cam_velo, cfg, pgt)
    boxes_cam = boxes_velo_to_cam(boxes_velo, calib.T_cam_velo)
    bbox, _ = boxes_cam_to_image(boxes_cam, calib.P2)
    return kitti.Labels.from_boxes_cam(
        frame, boxes_cam, anchor_types(boxes_velo[:, 3:6], model_cfg), score=scores, bbox=bbox
    )


def predict_frame(
    model: torch.nn.Module,
    points_velo: np.ndarray,
    calib: kitti.Calib,
    frame: int,
    bev_cfg: BevConfig,
    cfg: DecodeConfig,
    device: torch.device,
    image_size: tuple[int, int] = kitti.IMAGE_SIZE,
    pgt: PseudoGTConfig | None = None,
) -> kitti.Labels:
    """KITTI result rows of one scan (N, >= 3 velo points; track id -1, score last). ``image_size`` (W, H) bounds
    the candidate points that ``cfg.refine`` fits the boxes to, with the settings ``pgt`` (see
    :func:`labels_from_output`). ``bev_cfg`` must be the grid the model was trained on."""
    with torch.no_grad():
        bev = torch.from_numpy(encode_bev(points_velo, bev_cfg))[None].to(device)
        raw = network_output(model, points_velo, bev_cfg, cfg, bev=bev)
    points_cam = None
    if cfg.refine:
        points_cam = candidate_points(points_velo, calib.T_cam_velo, calib.P2, image_size, bev_cfg)[1]
    return labels_from_output(raw, model.cfg, calib, frame, bev_cfg, cfg, points_cam, pgt)


def run_predict(
    checkpoint: Path,
    root: Path,
    seq_name: str,
    out: Path,
    cfg: DecodeConfig | None = None,
    device: str = "cpu",
    split: str = "training",
    progress: bool = True,
    force: bool = False,
) -> Path:
    """Predict every frame with a scan of a sequence; writes ``out/SSSS.txt`` and its record in
    ``out/predict.json``, and returns the path of SSSS.txt.

    ``out`` is checked before any work (:func:`sct_core.outputs.check_output`): never a data set's modality folder
    (a results file in label_02 would replace the labels), never over a file that is not an earlier prediction
    (one ``predict.json`` lists) unless ``force``. The sequence is the unit of work: SSSS.txt is written whole
    (temporary file, rename) after the last frame, so an existing file is never left half-rewritten. The BEV grid
    and the refit's settings are those the checkpoint was trained with
    (:func:`sct_core.checkpoint.checkpoint_settings`). Ctrl-C raises KeyboardInterrupt with a one-line message saying
    nothing of this sequence was written.

    The record (:func:`prediction_record`): the checkpoint's path and sha256, every decode setting, the data and
    the frames predicted and skipped (frames without a scan).
    """
    from tqdm import tqdm

    from sct_core.checkpoint import checkpoint_settings, load_model

    out = Path(out)
    check_output(
        out,
        "--out",
        kind="dir",
        writes=[f"{seq_name}.txt", PREDICT_RECORD],
        inputs={"--checkpoint": checkpoint, "--root": root},
        own=lambda path: _is_own_prediction(out, path),
        force=force,
        command="sct-core predict",
    )
    cfg = cfg or DecodeConfig()
    dev = torch.device(device)
    model, state = load_model(checkpoint, dev)
    run = checkpoint_settings(state, str(checkpoint))
    seq = kitti.KittiTracking(root, split).sequence(seq_name)
    bev_cfg = run.bev
    path = out / f"{seq_name}.txt"
    frames = seq.frames("velodyne")
    if not frames:
        raise FileNotFoundError(f"sequence {seq_name} has no velodyne scans under {seq.split_dir / 'velodyne'}")
    image_size = seq.image_size
    rows: list[kitti.Labels] = []
    try:
        with tqdm(frames, desc=f"predict {seq_name}", unit="frame", disable=not progress) as bar:
            for t in bar:
                points = seq.velodyne(t).points
                rows.append(predict_frame(model, points, seq.calib, t, bev_cfg, cfg, dev, image_size, run.pgt))
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        before = "the earlier one is unchanged" if path.is_file() else "nothing was written"
        raise KeyboardInterrupt(
            f"interrupted after {len(rows)} of {len(frames)} frames of {seq_name}: {path} is written only once the "
            f"sequence is done ({before}); run the same command again"
        ) from None
    labels = kitti.Labels.concat([r for r in rows if len(r)]) if any(len(r) for r in rows) else kitti.Labels.empty()
    record = {
        "file": path.name,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_sha256(checkpoint),
        "root": str(root),
        "split": split,
        "device": dev.type,
        "frames": len(frames),
        "frames_without_scan": sorted(set(range(seq.num_frames)) - set(frames)),
        "boxes": len(labels),
        "decode": json.loads(json.dumps(dataclasses.asdict(cfg))),
    }
    atomic_write(path, lambda tmp: kitti.write_labels(tmp, labels))
    records = read_prediction_records(out) or {}
    write_json_atomic(out / PREDICT_RECORD, {"sequences": {**records, seq_name: record}})
    return path


PREDICT_RECORD = "predict.json"
"""The record ``run_predict`` keeps beside its results: per sequence, what made the file (:func:`run_predict`)."""


def read_prediction_records(folder: Path) -> dict[str, dict] | None:
    """Sequence -> record of the results files ``run_predict`` wrote in ``folder``; None where ``folder`` holds
    no such record (or a ``predict.json`` of another kind)."""
    try:
        data = json.loads((Path(folder) / PREDICT_RECORD).read_text())
    except (OSError, ValueError):
        return None
    seqs = data.get("sequences") if isinstance(data, dict) else None
    return {k: v for k, v in seqs.items() if isinstance(v, dict)} if isinstance(seqs, dict) else None


def _is_own_prediction(folder: Path, path: Path) -> bool:
    """A file in ``folder`` that ``run_predict`` wrote: its record, or a results file the record lists."""
    records = read_prediction_records(folder)
    if records is None:
        return False
    return path.name == PREDICT_RECORD or path.stem in records
