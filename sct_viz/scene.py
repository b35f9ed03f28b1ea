"""One scene description for both renderers: what a frame looks like, as plain arrays (no viser, no Open3D).

A :class:`FrameScene` holds, in the velo frame: coloured points; box layers (KITTI GT, predictions, pseudo-GT),
each box with its colour, text and fields; the sampled pixels of a pseudo-GT trace as markers; for one selected
pixel its cropped cylinders per anchor, tracked point sets Q(t~>k) and fitted box sequences, and for a held
(static) pixel the points of frame t its static box was fitted to; the BEV grid bounds; and the camera image with
every box projected. The viser app (:mod:`sct_viz.app`) and the headless Open3D renderer draw exactly this, so the
browser and a PNG report cannot disagree about where a box is or which colour it has.

Comparison with GT follows the evaluation protocol (:mod:`sct_core.evaluate`): greedy matching by score at an IoU
threshold (BEV or 2D) against the GT kept by the evaluation's region filter; matched boxes are true positives
(green), the others false positives (red), unmatched GT is missed (highlighted).

A sequence without a label file (a drive of one's own) has nothing to compare with: no box is a true or a false
positive and nothing is missed. Its boxes are coloured by class and score (:func:`class_score_colours`:
predictions in the class colour, brighter for a higher score; pseudo-GT in a paler one), and every GT-dependent
count is None, not 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sct_core import kitti
from sct_core.bev import BevConfig
from sct_core.evaluate import EvalConfig, filter_gt, match_greedy
from sct_core.geometry import (
    bev_iou_cam,
    box_corners_cam,
    box_corners_velo,
    boxes_cam_to_image,
    boxes_cam_to_velo,
    iou2d,
)
from sct_core.pseudo_gt import pgt_scores

#: Box colours per KITTI type (RGB, 0-255).
TYPE_COLOURS: dict[str, tuple[int, int, int]] = {
    "Car": (255, 140, 0),
    "Van": (255, 200, 0),
    "Truck": (200, 120, 40),
    "Tram": (200, 120, 40),
    "Pedestrian": (230, 40, 200),
    "Person_sitting": (230, 40, 200),
    "Cyclist": (40, 200, 255),
    "Misc": (160, 160, 160),
    "DontCare": (120, 120, 120),
}
TP_COLOUR = (40, 200, 60)
FP_COLOUR = (230, 30, 30)
FN_COLOUR = (255, 235, 0)
PGT_COLOUR = (0, 220, 220)
PRED_COLOUR = (80, 120, 255)
FLAG_COLOUR = (255, 0, 160)
# Violet: a hue neither the k ramp of the tracked sets (blue to red) nor the anchors' colours use.
STATIC_CROP_COLOUR = (170, 110, 255)
ANCHOR_COLOURS = [(230, 40, 200), (40, 200, 255), (255, 140, 0)]  # pedestrian, cyclist, vehicle
# The 12 edges of a box in the corner order of docs/conventions.md, plus a cross on the front face (heading).
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7], [0, 5], [1, 4]]
)
Layer = Literal["gt", "pred", "pgt"]


@dataclass
class Boxes:
    """N boxes to draw: ``corners`` (N, 8, 3) velo frame, ``colours`` (N, 3) uint8, a text and a field dict per box.

    ``ids`` are stable per frame ("gt:<row>", "pred:<row>", "pgt:<row>") so that clicks and audit actions name a
    box the same way in every client; ``boxes_cam`` (N, 7) keeps the KITTI boxes for projection and audit rows.
    """

    corners: np.ndarray
    colours: np.ndarray
    texts: list[str] = field(default_factory=list)
    ids: list[str] = field(default_factory=list)
    fields: list[dict] = field(default_factory=list)
    boxes_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))

    @staticmethod
    def empty() -> Boxes:
        return Boxes(np.zeros((0, 8, 3)), np.zeros((0, 3), np.uint8))

    def __len__(self) -> int:
        return int(self.corners.shape[0])

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """(N * 14, 2, 3) line segments and (N * 14, 2, 3) uint8 colours of every box edge."""
        seg = self.corners[:, BOX_EDGES]  # (N, 14, 2, 3)
        col = np.broadcast_to(self.colours[:, None, None, :], (*seg.shape[:3], 3))
        return seg.reshape(-1, 2, 3), col.reshape(-1, 2, 3).astype(np.uint8)


@dataclass
class Cylinder:
    """A vertical cylinder (a crop of equation 1) in the velo frame: axis through ``centre`` (3,), ``radius`` m,
    from ``z_min`` to ``z_max``; drawn translucent."""

    centre: np.ndarray
    radius: float
    z_min: float
    z_max: float
    colour: tuple[int, int, int]
    label: str = ""

    def rings(self, n: int = 32) -> np.ndarray:
        """(2 * n + 4, 2, 3) segments: the bottom and top circles and four vertical lines."""
        a = np.linspace(0, 2 * np.pi, n + 1)
        ring = np.stack([self.centre[0] + self.radius * np.cos(a), self.centre[1] + self.radius * np.sin(a)], axis=1)
        segs = []
        for z in (self.z_min, self.z_max):
            p = np.column_stack([ring, np.full(n + 1, z)])
            segs.append(np.stack([p[:-1], p[1:]], axis=1))
        for k in range(0, n, n // 4):
            segs.append(np.array([[[*ring[k], self.z_min], [*ring[k], self.z_max]]]))
        return np.concatenate(segs)


@dataclass
class PixelDetail:
    """Everything the trace holds about one sampled pixel, ready to draw (velo frame)."""

    row: int  # row of the pixel in the trace arrays
    pixel: tuple[int, int]  # (i, j) in the 152 x 152 output
    high: bool
    kappa_raw: float
    kappa_robust: float
    cylinders: list[Cylinder]
    tracked: list[list[np.ndarray]]  # [anchor][k] -> (M, 3) points Q^(t~>k) in velo
    boxes: list[Boxes]  # [anchor] -> the K+1 fitted boxes
    table: list[dict]  # per anchor: name, n_points, moving, inconsistency, kappa, chosen
    positive: bool
    chosen_anchor: int
    ignored: bool = False  # left out of the confidence loss (PseudoGTConfig.static.ignore)
    held: bool = False  # object-like, static and found: confidence target 1 (PseudoGTConfig.static.confident)
    short_face: bool = False  # held, and its crop showed one face no longer than the anchor's width
    # (n, 3) velo: frame t's points in the held pixel's final static crop, what its static box was fitted to
    # (PseudoGTConfig.static.box; kept when the box was skipped); empty when not held or in older traces.
    static_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def status(self) -> str:
        """``U+``, ``U-`` or ``U- ignored`` (object-like but not moving: its confidence is not supervised). A
        static object-like pixel the network found is ``U+ static`` (with a box from frame t) or ``U- held at 1``
        (confidence only; ``U- held at 1, one short face`` when its crop showed a face that may be a rear or a cut
        side: no box)."""
        if self.positive:
            return "U+ static" if self.held else "U+"
        if self.held:
            return "U- held at 1, one short face" if self.short_face else "U- held at 1"
        return "U- ignored" if self.ignored else "U-"


@dataclass
class FrameScene:
    """Everything drawn for one frame."""

    frame: int
    points_velo: np.ndarray  # (N, 3) float32
    point_colours: np.ndarray  # (N, 3) uint8
    gt: Boxes
    image: np.ndarray | None  # (H, W, 3) uint8 with every box layer projected, or None without images
    notes: list[str] = field(default_factory=list)
    pred: Boxes = field(default_factory=Boxes.empty)
    pgt: Boxes = field(default_factory=Boxes.empty)
    missed: Boxes = field(default_factory=Boxes.empty)  # GT boxes no prediction matched
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # sampled pixel centres
    marker_colours: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    marker_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # trace rows of the markers
    detail: PixelDetail | None = None
    grid: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))  # BEV volume outline segments
    counts: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------- colours
def height_colours(points_velo: np.ndarray, z_min: float = -2.5, z_max: float = 1.5) -> np.ndarray:
    """(N, 3) uint8 turbo-like colours by height z (velo frame): blue low, red high."""
    return _ramp(np.clip((points_velo[:, 2] - z_min) / (z_max - z_min), 0.0, 1.0))


def _ramp(t: np.ndarray) -> np.ndarray:
    r = np.clip(1.5 - np.abs(4.0 * t - 3.0), 0, 1)
    g = np.clip(1.5 - np.abs(4.0 * t - 2.0), 0, 1)
    b = np.clip(1.5 - np.abs(4.0 * t - 1.0), 0, 1)
    return (np.stack([r, g, b], axis=1) * 255).astype(np.uint8)


def intensity_colours(intensity: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 grey levels of LiDAR intensity in [0, 1] (gamma 0.5 so dark returns stay visible)."""
    v = (np.sqrt(np.clip(intensity, 0, 1)) * 235 + 20).astype(np.uint8)
    return np.stack([v, v, v], axis=1)


def class_score_colours(types: np.ndarray, scores: np.ndarray, pale: bool = False) -> np.ndarray:
    """(N, 3) uint8 box colours by class and score, for boxes with no GT to be compared with: the class colour of
    :data:`TYPE_COLOURS`, at 40 % brightness for score 0 up to full for score 1 (NaN: full); ``pale`` (pseudo-GT)
    mixes it half with white, so that the two layers stay apart where they overlap."""
    base = np.array([TYPE_COLOURS.get(str(t), (255, 255, 255)) for t in types], np.float64).reshape(-1, 3)
    s = np.clip(np.nan_to_num(np.asarray(scores, np.float64), nan=1.0), 0.0, 1.0)
    colours = base * (0.4 + 0.6 * s)[:, None]
    if pale:
        colours = 0.5 * colours + 0.5 * 255.0
    return np.round(colours).astype(np.uint8)


def k_colours(K: int) -> list[tuple[int, int, int]]:
    """One colour per tracked frame k = 0..K (dark to bright), for the tracked point sets."""
    return [tuple(int(c) for c in _ramp(np.array([0.15 + 0.8 * k / max(K, 1)]))[0]) for k in range(K + 1)]


# ------------------------------------------------------------------------------------------------------ boxes
def boxes_from_labels(
    labels: kitti.Labels,
    calib: kitti.Calib,
    layer: Layer,
    colours: np.ndarray | None = None,
    extra: list[dict] | None = None,
) -> Boxes:
    """Labels (3D boxes; DontCare rows are left out) as a drawable layer."""
    keep = ~labels.dontcare
    rows = np.nonzero(keep)[0]
    obj = labels.select(keep)
    if len(obj) == 0:
        return Boxes.empty()
    corners = box_corners_velo(boxes_cam_to_velo(obj.boxes_cam, calib.T_velo_cam))
    if colours is None:
        colours = np.array([TYPE_COLOURS.get(str(t), (255, 255, 255)) for t in obj.type], dtype=np.uint8)
    fields = []
    texts = []
    for k, r in enumerate(rows):
        f = {
            "layer": layer,
            "row": int(r),
            "type": str(obj.type[k]),
            "track_id": int(obj.track_id[k]),
            "dims_hwl": [round(float(v), 3) for v in obj.dims_hwl[k]],
            "location_cam": [round(float(v), 3) for v in obj.loc_cam[k]],
            "rotation_y": round(float(obj.rot_y[k]), 4),
        }
        if not np.isnan(obj.score[k]):
            f["score"] = round(float(obj.score[k]), 4)
        if extra is not None:
            f.update(extra[k])
        fields.append(f)
        texts.append(
            f"{obj.type[k]}"
            + (f" #{obj.track_id[k]}" if obj.track_id[k] >= 0 else "")
            + (f" {obj.score[k]:.2f}" if not np.isnan(obj.score[k]) else "")
        )
    return Boxes(corners, np.asarray(colours, np.uint8), texts, [f"{layer}:{r}" for r in rows], fields, obj.boxes_cam)


def gt_boxes(labels: kitti.Labels, calib: kitti.Calib) -> Boxes:
    """KITTI labels of one frame as velo-frame boxes coloured by class (DontCare regions have no 3D box)."""
    return boxes_from_labels(labels, calib, "gt")


def match_to_gt(
    boxes_cam: np.ndarray,
    scores: np.ndarray,
    gt: kitti.Labels,
    P2: np.ndarray,
    threshold: float,
    mode: Literal["bev", "2d"] = "bev",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy matching by score as the evaluation does. Returns (tp (N,) bool, iou of the match (N,),
    matched (M,) bool over ``gt`` rows)."""
    n, m = len(boxes_cam), len(gt)
    if n == 0 or m == 0:
        return np.zeros(n, bool), np.zeros(n), np.zeros(m, bool)
    if mode == "bev":
        iou = bev_iou_cam(boxes_cam, gt.boxes_cam)
    else:
        a, va = boxes_cam_to_image(boxes_cam, P2)
        b, vb = boxes_cam_to_image(gt.boxes_cam, P2)
        iou = iou2d(a, b) * va[:, None] * vb[None, :]
    tp, matched_gt = match_greedy(scores, iou, threshold)
    best = np.where(matched_gt >= 0, iou[np.arange(n), np.clip(matched_gt, 0, None)], iou.max(axis=1))
    matched = np.zeros(m, bool)
    matched[matched_gt[matched_gt >= 0]] = True
    return tp, best, matched


def _compare(
    labels: kitti.Labels,
    gt_eval: kitti.Labels | None,
    calib: kitti.Calib,
    layer: Layer,
    threshold: float,
    mode: Literal["bev", "2d"],
    score_min: float,
) -> tuple[Boxes, np.ndarray]:
    """The layer's boxes above ``score_min``, coloured as matched against ``gt_eval`` (TP green, FP red), and which
    GT rows were matched; with ``gt_eval`` None (no labels), coloured by class and score and nothing matched."""
    keep = ~labels.dontcare & (np.nan_to_num(labels.score, nan=1.0) >= score_min)
    lab = labels.select(keep)
    scores = np.nan_to_num(lab.score, nan=1.0)
    if gt_eval is None:
        colours = class_score_colours(lab.type, lab.score, pale=layer == "pgt")
        boxes = boxes_from_labels(lab, calib, layer, colours)
        boxes.ids = [f"{layer}:{int(r)}" for r in np.nonzero(keep)[0]]
        for f, r in zip(boxes.fields, np.nonzero(keep)[0], strict=True):
            f["row"] = int(r)
        return boxes, np.zeros(0, bool)
    tp, best, matched = match_to_gt(lab.boxes_cam, scores, gt_eval, calib.P2, threshold, mode)
    colours = np.array([TP_COLOUR if t else FP_COLOUR for t in tp], np.uint8).reshape(-1, 3)
    extra = [{"match": "TP" if t else "FP", f"iou_{mode}": round(float(b), 4)} for t, b in zip(tp, best, strict=True)]
    boxes = boxes_from_labels(lab, calib, layer, colours, extra)
    boxes.ids = [f"{layer}:{int(r)}" for r in np.nonzero(keep)[0]]
    for f, r in zip(boxes.fields, np.nonzero(keep)[0], strict=True):
        f["row"] = int(r)
    return boxes, matched


# ----------------------------------------------------------------------------------------------------- traces
def trace_markers(trace_arrays: dict, bev_centres: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sampled pixels as markers at their predicted centres (velo), coloured by robust confidence (0 blue -> 1
    red); high-set pixels are drawn brighter. Returns (positions (P, 3), colours (P, 3))."""
    pos = trace_arrays["centre_velo"].astype(np.float32)
    conf = np.clip(trace_arrays["kappa_robust"], 0, 1)
    col = _ramp(0.1 + 0.8 * conf)
    col[~trace_arrays["pixel_high"]] = (col[~trace_arrays["pixel_high"]] * 0.6).astype(np.uint8)
    return pos, col


def pixel_detail(trace_arrays: dict, row: int, T_velo_cam: np.ndarray, output_width: int = 152) -> PixelDetail:
    """The crops, tracked sets and fitted boxes of trace row ``row`` (one sampled pixel), and its static crop when
    it is held, in the velo frame (``T_velo_cam`` (4, 4) maps the trace's camera frame of t into it)."""
    a = trace_arrays
    anchors = a["anchors_cam"]
    names = [str(n) for n in a["anchor_names"]]
    A = anchors.shape[0]
    K1 = a["positions"].shape[0]
    centre_cam = a["centre_cam"][row]

    def to_velo(p: np.ndarray) -> np.ndarray:
        return p @ T_velo_cam[:3, :3].T + T_velo_cam[:3, 3]

    centre_velo = to_velo(centre_cam[None])[0]
    cylinders, tracked, boxes, table = [], [], [], []
    kcol = k_colours(K1 - 1)
    for an in range(A):
        ax, ay, az = (float(v) for v in anchors[an])
        r = float(np.hypot(ax, az) / 2)
        # Camera y is (almost exactly) -z in velo: the height band maps onto z around the centre.
        cylinders.append(
            Cylinder(
                centre_velo,
                r,
                float(centre_velo[2] - ay / 2),
                float(centre_velo[2] + ay / 2),
                ANCHOR_COLOURS[an % len(ANCHOR_COLOURS)],
                names[an],
            )
        )
        members = a["member_point"][a["member_set"] == row * A + an]
        tracked.append([to_velo(a["positions"][k, members]) for k in range(K1)])
        boxes_cam = a["box_cam"][row, an]  # (K+1, 7)
        corners = box_corners_velo(boxes_cam_to_velo(boxes_cam, T_velo_cam))
        boxes.append(
            Boxes(
                corners,
                np.array(kcol, np.uint8),
                [f"{names[an]} k={k}" for k in range(K1)],
                [f"fit:{row}:{an}:{k}" for k in range(K1)],
                [{} for _ in range(K1)],
                boxes_cam,
            )
        )
        table.append(
            {
                "anchor": names[an],
                "n_points": int(a["n_points"][row, an]),
                "moving": float(a["moving"][row, an]),
                "inconsistency": float(a["inconsistency"][row, an]),
                "kappa": float(a["kappa"][row, an]),
                "chosen": bool(a["chosen_anchor"][row] == an),
            }
        )
    static_points = np.zeros((0, 3))
    if all(k in a for k in ("frame_points", "static_member_row", "static_member_point")):  # older traces lack them
        static_points = to_velo(a["frame_points"][a["static_member_point"][a["static_member_row"] == row]])
    idx = int(a["pixel_index"][row])
    return PixelDetail(
        row=row,
        pixel=(idx // output_width, idx % output_width),
        high=bool(a["pixel_high"][row]),
        kappa_raw=float(a["kappa_raw"][row]),
        kappa_robust=float(a["kappa_robust"][row]),
        cylinders=cylinders,
        tracked=tracked,
        boxes=boxes,
        table=table,
        positive=bool(a["positive"][row]),
        chosen_anchor=int(a["chosen_anchor"][row]),
        ignored=bool(a["ignored"][row]) if "ignored" in a else False,
        held=bool(a["held"][row]) if "held" in a else False,
        short_face=bool(a["short_face"][row]) if "short_face" in a else False,
        static_points=static_points,
    )


def best_pixel(trace_arrays: dict) -> int:
    """Trace row of the sampled pixel with the highest kappa over its anchors (the report's close-up)."""
    k = np.where(np.isfinite(trace_arrays["kappa"]), trace_arrays["kappa"], -np.inf).max(axis=1)
    return int(np.argmax(k)) if k.size else 0


def pgt_labels(trace_arrays: dict, frame: int) -> kitti.Labels:
    """The trace's pseudo-GT boxes as labels (type = chosen anchor, score = its kappa, 0 for a static box)."""
    a = trace_arrays
    rows = a["pgt_pixel"]
    if len(rows) == 0:
        return kitti.Labels.empty()
    chosen = a["chosen_anchor"][rows]
    names = [str(a["anchor_names"][c]) for c in chosen]
    return kitti.Labels.from_boxes_cam(frame, a["pgt_boxes_cam"], names, score=pgt_scores(a))


# ------------------------------------------------------------------------------------------------------ image
def draw_2d_boxes(image: np.ndarray, labels: kitti.Labels) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 RGB with each label's 2D box outlined in its type colour."""
    import cv2

    out = image.copy()
    for box, t in zip(labels.bbox, labels.type, strict=True):
        if not np.all(np.isfinite(box)):
            continue
        l, top, r, b = (int(round(v)) for v in box)
        cv2.rectangle(out, (l, top), (r, b), TYPE_COLOURS.get(str(t), (255, 255, 255)), 2 if t != "DontCare" else 1)
    return out


def draw_projected(image: np.ndarray, boxes: Boxes, P2: np.ndarray, thickness: int = 2) -> np.ndarray:
    """Draw a layer's 3D boxes projected through P2 (edges whose both corners lie in front of the camera)."""
    import cv2

    if len(boxes) == 0:
        return image
    corners = box_corners_cam(boxes.boxes_cam)  # (N, 8, 3)
    uvw = corners @ P2[:, :3].T + P2[:, 3]
    front = uvw[..., 2] > 0.1
    uv = uvw[..., :2] / np.where(front, uvw[..., 2], 1.0)[..., None]
    for n in range(len(boxes)):
        colour = tuple(int(c) for c in boxes.colours[n])
        for i, j in BOX_EDGES[:12]:
            if front[n, i] and front[n, j]:
                p = tuple(int(round(v)) for v in uv[n, i])
                q = tuple(int(round(v)) for v in uv[n, j])
                cv2.line(image, p, q, colour, thickness, cv2.LINE_AA)
    return image


def bev_outline(z: float = -1.73, cfg: BevConfig | None = None) -> np.ndarray:
    """(4, 2, 3) segments of the BEV grid's footprint (the paper's: 2.5-40 m x +-18 m) at height ``z`` (velo
    frame)."""
    cfg = cfg if cfg is not None else BevConfig()
    (x0, x1), (y0, y1) = cfg.x_range_m, cfg.y_range_m
    c = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return np.stack([c, np.roll(c, -1, axis=0)], axis=1)


# ------------------------------------------------------------------------------------------------------ frame
def frame_scene(
    seq: kitti.TrackingSequence,
    frame: int,
    predictions: kitti.Labels | None = None,
    trace_arrays: dict | None = None,
    iou_threshold: float = 0.5,
    iou_mode: Literal["bev", "2d"] = "bev",
    score_min: float = 0.0,
    colour_by: Literal["height", "intensity", "tracked"] = "height",
    selected_row: int | None = None,
    bev_cfg: BevConfig | None = None,
) -> FrameScene:
    """Load one frame (only that frame) and describe it; missing modalities become notes, not errors.

    Args:
        seq: the sequence.
        frame: frame number.
        predictions: the sequence's predictions (all frames; this frame's rows are used), or None.
        trace_arrays: the frame's pseudo-GT trace (``Trace.arrays``), or None.
        iou_threshold, iou_mode: GT comparison of predictions and pseudo-GT.
        score_min: predictions below this score are hidden.
        colour_by: point colours by height, intensity, or tracked (candidate points of the trace highlighted).
        selected_row: trace row of the selected sampled pixel (its crops, tracks and fitted boxes are drawn).
        bev_cfg: the grid whose outline is drawn (the model's run's); default the paper's.
    """
    notes: list[str] = []
    scan = seq.velodyne(frame)
    pts = scan.points[:, :3].astype(np.float32)
    calib = seq.calib
    labelled = seq.has_labels
    if labelled:
        labels = seq.labels.at_frame(frame)
    else:
        labels = kitti.Labels.empty()
        notes.append(
            f"no labels: {seq.label_path} is missing, GT layer off; nothing to compare with, so no box is a true or "
            "false positive: boxes are coloured by class and score"
        )
    gt = gt_boxes(labels, calib)
    gt_eval = filter_gt(labels, EvalConfig()) if labelled else None
    if colour_by == "intensity":
        colours = intensity_colours(scan.points[:, 3])
    else:
        colours = height_colours(pts)
    if colour_by == "tracked" and trace_arrays is not None:
        colours = (colours * 0.35).astype(np.uint8)
        colours[trace_arrays["point_index"]] = (255, 255, 255)
    # GT-dependent counts are None without labels: 0 would claim that nothing was found or missed.
    counts: dict = {
        "points": int(len(pts)),
        "labelled": labelled,
        "gt": len(gt) if labelled else None,
        "gt_evaluated": len(gt_eval) if gt_eval is not None else None,
    }
    pred = Boxes.empty()
    missed_mask = np.zeros(len(gt_eval) if gt_eval is not None else 0, bool)
    if predictions is not None:
        pred, matched = _compare(
            predictions.at_frame(frame), gt_eval, calib, "pred", iou_threshold, iou_mode, score_min
        )
        missed_mask = ~matched
        counts.update(
            pred=len(pred),
            pred_tp=sum(f["match"] == "TP" for f in pred.fields) if labelled else None,
            missed=int(missed_mask.sum()) if labelled else None,
        )
    pgt = Boxes.empty()
    markers = np.zeros((0, 3), np.float32)
    marker_colours = np.zeros((0, 3), np.uint8)
    marker_rows = np.zeros(0, np.int64)
    detail = None
    if trace_arrays is not None:
        pgt, _ = _compare(pgt_labels(trace_arrays, frame), gt_eval, calib, "pgt", iou_threshold, iou_mode, -np.inf)
        counts.update(
            pgt=len(pgt),
            pgt_tp=sum(f["match"] == "TP" for f in pgt.fields) if labelled else None,
            sampled=int(len(trace_arrays["pixel_index"])),
            positive=int(trace_arrays["positive"].sum()),
            ignored=int(trace_arrays["ignored"].sum()) if "ignored" in trace_arrays else 0,
            held=int(trace_arrays["held"].sum()) if "held" in trace_arrays else 0,
        )
        markers, marker_colours = trace_markers(trace_arrays)
        marker_rows = np.arange(len(markers))
        if selected_row is not None and 0 <= selected_row < len(markers):
            detail = pixel_detail(trace_arrays, selected_row, calib.T_velo_cam)
    missed = Boxes.empty()
    if missed_mask.any():
        missed = boxes_from_labels(
            gt_eval.select(missed_mask),
            calib,
            "gt",
            np.tile(np.array(FN_COLOUR, np.uint8), (int(missed_mask.sum()), 1)),
        )
        missed.ids = [f"missed:{i}" for i in range(len(missed))]
    image = None
    if seq.image_path(frame).is_file():
        image = draw_2d_boxes(seq.image(frame), labels.select(labels.dontcare))
        draw_projected(image, gt, calib.P2)
        draw_projected(image, pgt, calib.P2, 1)
        draw_projected(image, pred, calib.P2)
        draw_projected(image, missed, calib.P2, 3)
    else:
        notes.append(f"no image: {seq.image_path(frame)} is missing, camera panel off")
    return FrameScene(
        frame=frame,
        points_velo=pts,
        point_colours=colours,
        gt=gt,
        image=image,
        notes=notes,
        pred=pred,
        pgt=pgt,
        missed=missed,
        markers=markers,
        marker_colours=marker_colours,
        marker_rows=marker_rows,
        detail=detail,
        grid=bev_outline(cfg=bev_cfg),
        counts=counts,
    )
