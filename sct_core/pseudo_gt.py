"""Pseudo-ground truth for one frame, and the trace of how it was made (paper: "Sampling" and "Pseudo-Ground Truth
Box Generation").

``pseudo_gt_frame`` runs sampling -> cropping (one cylinder per anchor) -> boxes fitted to the tracked point sets
for k = 0..K -> moving / inconsistency / kappa -> anchor choice, all batched on the device of its inputs, and
returns the training targets (:class:`PseudoGT`) with a :class:`Trace` holding every intermediate the viewer shows.
The dense mode takes every pixel of the 152 x 152 output and every anchor.

Trace file (``.npz``, one per frame; P drawn pixels, A anchors, M candidate points, K+1 frames):

    pixel_index (P,) int64       flat index into the h x w output; pixel_high (P,) bool high-confidence set
    kappa_raw (P,), kappa_robust (P,)   predicted and 8-NN robust confidence
    centre_velo (P, 3), centre_cam (P, 3)   predicted box centres
    anchors_cam (A, 3), anchor_names (A,)   (a_x, a_y, a_z) camera axes
    point_index (M,) int64       scan row of each candidate point
    positions (K+1, M, 3) float32   tracked point positions Q^(t~>k), camera frame of t
    member_set (E,), member_point (E,) int32   cropped sets: set s * A + a holds positions[:, member_point]
    member_consistent (E,) bool  the member moved with its set (PseudoGTConfig.max_track_residual_m); boxes are
                                 fitted to these only
    box_centre (P, A, K+1, 3), box_dims (P, A, K+1, 3) (length, height, width), box_ry (P, A, K+1), n_points (P, A)
    moving (P, A), inconsistency (P, A), kappa (P, A) (-inf: not a candidate)
    chosen_anchor (P,) int64 (-1: U-; an oversized row keeps its anchor), positive (P,) bool (U+)
    ignored (P,) bool            pixels left out of the confidence loss (PseudoGTConfig.static_ignore, .oversize)
    oversized (P,) bool          of those, the sets that passed as U+ but no anchor holds (PseudoGTConfig.oversize)
    held (P,) bool               object-like static pixels with a confidence target of 1
                                 (PseudoGTConfig.static_confident); the positive ones have a box from frame t
                                 (PseudoGTConfig.static_box)
    short_face (P,) bool         held pixels whose crop showed one face no longer than the anchor's width: no box
                                 with PseudoGTConfig.static_short_face="skip", a box across it with "width"
    completed_by (P,) int64 anchor the pseudo-GT box was completed to (-1: none; PseudoGTConfig.amodal)
    pgt_pixel (U,) rows of P in U+, pgt_boxes_cam (U, 7) KITTI x,y,z,h,w,l,ry, pgt_boxes_velo (U, 7)
    frame_points (M', 3) float32 the points of frame t the object-like test and the static boxes saw, camera frame
                                 of t: ``points_t`` with PseudoGTConfig.static_points="all", else ``positions[0]``
    static_member_row (E',), static_member_point (E',) int32   the final crop of each held pixel's static box
                                 (:func:`static_boxes`): row of P, row of frame_points; empty when no pixel is
                                 held or PseudoGTConfig.static_box is off
    meta: JSON string (seq, frame, mode, K, config)

Older traces lack ``frame_points``, ``static_member_row`` and ``static_member_point`` (and some ``ignored``,
``oversized``, ``held``, ``short_face``): readers take those keys as optional.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from sct_core.boxfit import (
    AmodalBoxes,
    FittedBoxes,
    consistent_members,
    fit_amodal,
    fit_boxes,
    lshape_yaw,
    motion_yaw,
)
from sct_core.crop import Crops, crop_band_y, crop_cylinders, nearest_cluster, point_clusters
from sct_core.sampling import near_points, robust_confidence, sample_pixels
from sct_core.score import Scores, score_boxes

ANCHOR_NAMES = ("Pedestrian", "Cyclist", "Car")
SIGHT_DEG = 45.0
"""PseudoGTConfig.static_short_face="sight": a short face within this angle of the line of sight (BEV) is a side:
the turned short faces of docs/method.md (cause 2) lie within it, the others beyond it."""
#: The paper's anchors (a_x, a_y, a_z) in metres, rectified camera axes (width, height, length for ry = 0 is
#: rotated: a_z runs forward), in the order of ANCHOR_NAMES.
ANCHORS_CAM = ((0.45, 1.70, 0.27), (0.54, 1.90, 1.75), (1.88, 1.63, 4.58))


@dataclass(frozen=True)
class PseudoGTConfig:
    """The pseudo-GT stage; defaults are the paper's numbers (choices where it is silent: docs/method.md)."""

    tau: float = 0.08
    """Confidence threshold splitting B~ into the high and the low set."""
    n_samples: int = 60
    """N: pixels drawn per frame, N/2 from each set."""
    knn: int = 8
    """Neighbours averaged into the robust confidence."""
    anchors_cam: tuple[tuple[float, float, float], ...] = ANCHORS_CAM
    """Anchor sizes (a_x, a_y, a_z), camera axes."""
    anchor_names: tuple[str, ...] = ANCHOR_NAMES
    """KITTI type written for a pseudo-GT box of each anchor."""
    K: int = 3
    """Frames tracked forward (the paper's figure shows k = 0..3)."""
    lambda_moving: float = 0.4
    """lambda_1 of equation 5."""
    lambda_inconsistency: float = 0.15
    """lambda_2 of equation 5."""
    eta: float = 0.08
    """Anchors whose kappa is below this are discarded."""
    min_points: int = 5
    """Smallest cropped set that can become a pseudo-GT box."""
    max_track_residual_m: float | None = 1.0
    """Drop the points of a set whose displacement over the K frames is more than this from the set's mean
    (:func:`sct_core.boxfit.consistent_members`); None keeps every tracked point, as the paper."""
    yaw_pca: Literal["ground", "3d"] = "ground"
    """Principal axis in the ground plane (default) or in 3D."""
    box_centre: Literal["mean", "extent"] = "mean"
    """Box centre of the fits that are scored: mean of the points (the paper) or middle of the extents."""
    target_yaw: Literal["motion", "pca"] = "motion"
    """Yaw of the pseudo-GT box: the direction the set moved from frame t to t+K ("motion") or the principal
    axis of frame t ("pca", the paper's fit). docs/method.md: the principal axis of a car seen from behind runs
    along its width."""
    amodal: bool = True
    """Complete the pseudo-GT box to an anchor's size where a side was not seen (``amodal_anchor``), growing it away
    from the sensor (:func:`sct_core.boxfit.fit_amodal`); False: the extents of the visible points, as the paper."""
    amodal_margin: float = 1.25
    """How far (factor) the visible length and width may exceed an anchor's and still be completed by it."""
    amodal_min_seen: float = 0.6
    """A visible length or width under this fraction of the completing anchor's counts as unseen and is grown to
    the anchor's. 1 makes every box at least its anchor's size; with boxes completed to the chosen anchor it
    scored no better than 0.6 after 26 epochs (docs/method.md, "Where the detector falls short", runs H and I)."""
    amodal_occlusion: bool = False
    """Grow the unseen length of a moving set that comes towards the sensor half towards it where something nearer
    hides its near end, its front (every candidate point of frame t, or the tracked ones with
    ``static_points="tracked"``, as occluders; :func:`sct_core.boxfit.near_face_hidden`). An oncoming car behind
    another shows its cabin and not its bonnet; grown away from the sensor from the cabin, its box lies a metre past
    it. With run AM's model, on format 1's test split, it lifts the median BEV IoU of the oncoming moving vehicles'
    boxes from 0.46 to 0.57 and boxes 0.47 of the cut ones at IoU 0.5 instead of none; on the training split the
    Vehicle precision / recall of the moving is 0.71 / 0.54 instead of 0.69 / 0.55. Tested on every set, it also
    pulled cars driving away towards the sensor (recall 0.47). Trained with it, the tiny preset finds 0.75-0.79 of
    the moving test vehicles at BEV IoU 0.5 instead of 0.66 and fewer parked ones, and scores tcr BEV 0.32-0.33 at
    IoU 0.5 instead of 0.37-0.38 (docs/method.md, "Where the moving targets miss", run AQ). False (default): always
    away from the sensor."""
    amodal_anchor: Literal["smallest", "chosen"] = "chosen"
    """Anchor a box is completed to: the one whose crop became U+ (chosen), provided it holds the visible extents,
    or the smallest whose length and width hold them. A car whose crop holds a 1.5 m stretch of it fits the
    Cyclist anchor, and "smallest" made 0.09 of the car targets 1.75 m boxes; the network then predicted cars
    about 1 m short (docs/method.md, "Where the detector falls short", cause 1)."""
    anchor_hold: float | None = 0.9
    """The anchor of a pixel whose sets of several anchors pass the score: None, the largest, as the paper picks;
    a share, the smallest whose set holds at least that share of the largest one's points (score.score_boxes).
    A Car cylinder about a cyclist holds only the cyclist, so the paper's rule completes it to a 4.58 m car box:
    on crops centred on the moving GT objects (benchmarks/pseudo_gt_quality.py) no cyclist box reaches IoU 0.5,
    against 0.59 completed to the smallest anchor holding the set, which made car fragments Cyclist boxes
    (docs/method.md, cause 1), and 0.41 with 0.9. Trained with 0.9 (run AG, as every run since), the tiny
    preset scores tcr BEV 0.36 / 0.18 and 0.37 / 0.22 (seed 1) against 0.33 / 0.13 and 0.37 / 0.18 with None
    (run AF)."""
    oversize: Literal["keep", "ignore"] = "keep"
    """A U+ set that no anchor (amodal_anchor) holds: "keep" its measured box as the target; "ignore" it: not U+
    (no box target) and out of the confidence loss; the offset prior holds it as it holds every U- pixel. At 10 m
    the Car crop of a car also holds the side of the car in the next lane, and the two move alike over K frames.
    "ignore" raised the pseudo-GT precision but trained a weaker detector (docs/method.md, runs F and G; only with
    ``amodal``)."""
    recentre: int = 3
    """Times the pseudo-GT box of a U+ pixel is fitted again to a crop (its chosen anchor's) centred on the box
    fitted before (0: the box of the pixel's own crop). Only with ``target_yaw="motion"`` or ``amodal``."""
    static_ignore: bool = True
    """Leave out of the confidence loss the U- pixels whose crop at frame t holds something of an anchor's shape
    (:func:`object_like`): a parked car is not moving, so it is U-, yet it is the mobile object the detector must
    find; pushed to 0 it teaches the network to tell parked from moving cars by where they stand. False: every
    U- pixel's confidence is pulled to 0, as the paper."""
    ignore_parts: bool = False
    """With static_ignore, also leave out of the confidence loss the U- pixels whose context crop holds a part of
    something no larger than an anchor (the ``part`` of :func:`object_like`: ``min_points`` points, no side past the
    anchor's times ``amodal_margin``, but lower or shorter than static_min_height and static_min_side ask). A car parked
    behind another shows the scan its roof alone, and a car far away a few of its rows, so static_ignore trains them as
    negatives, and the network learns to miss every vehicle it sees in part. Such pixels get no box; they are held at a
    confidence of 1 only with hold_parts. Trained with it (runs BG, BG1, BG2), the tiny preset finds more of the parked
    test vehicles (0.61-0.64 at IoU 0.5 against 0.56-0.58) and scores as the default does (tcr BEV mAP 0.51 / 0.38 over
    three seeds): clutter of a car's size is no longer pulled down either (docs/method.md, "Which vehicles are
    missed")."""
    hold_parts: bool = False
    """With ignore_parts, hold the pixels it leaves out whose robust confidence is above static_confident at a
    confidence target of 1, as static_confident holds whole objects, with no box target: what the network
    already finds in part stays found. Trained with it (run BH) the false alarms doubled (tcr BEV 0.39 at IoU
    0.5)."""
    static_confident: float | None = 0.3
    """Of the object-like static U- pixels (static_ignore), those whose robust confidence is above this get a
    confidence target of 1 instead of being left out ("held"): what the network already finds and has an anchor's
    shape stays found. Left out, the parked cars were found early in training and lost late (docs/method.md, runs
    H and K). None: all are left out."""
    static_box: bool = True
    """Also give the held pixels (static_confident) a box target: fitted to frame t's points of the largest anchor's
    crop that looks like an object, at the edge direction of L-shape fitting (:func:`sct_core.boxfit.lshape_yaw`;
    the longer visible side is the length; one no longer than the anchor's width is left to static_short_face),
    completed to that anchor and re-cropped ``recentre`` times. They become U+ with that anchor. False:
    held pixels have a confidence target only, and a parked car's box is never supervised (docs/method.md, runs K
    and M)."""
    static_short_face: Literal["width", "skip", "sight"] = "skip"
    """A static box whose longer visible side is no longer than the anchor's width (times amodal_margin) shows one
    short face: a car's rear, or a side cut short by the crop or an occluder, which frame t alone cannot tell apart.
    "skip": give the pixel no box (it stays held, with a confidence target only); "width": take the face as the
    width (the rear); "sight": the length if the face runs within SIGHT_DEG of the line of sight (a side seen
    at a grazing angle shows only its near part), else the width (a face seen face-on shows all of itself). With
    run M's model on synthetic 0001/0004/0007, 0.40 of the 351 car boxes taken as widths were turned a quarter,
    against 0.02 of the other 763, and training with "skip" (run T) found more of the moving vehicles at IoU 0.5
    (0.52 against 0.31); on those crops the line of sight tells side from rear for about 0.96 of them
    (benchmarks/static_boxes.py; docs/method.md, cause 2)."""
    box_points: Literal["tracked", "all"] = "tracked"
    """Which points of frame t the target boxes are fitted to (the refit of the chosen sets, the static boxes and
    the object-like test): "tracked", the candidate points whose tracks survived (``positions[0]``), or "all",
    every candidate point of frame t in the crop (``points_t`` of :func:`pseudo_gt_frame`), as the paper's
    Q^(t) is every point of P^(t) in the cylinder. Tracks end at depth edges (track.track_points), and on the
    synthetic sequences only 0.11-0.57 of the points on oncoming vehicles and 0.27-0.76 of those on parked ones
    keep one (benchmarks/track_survival.py), so with "tracked" a box is fitted to a fragment (a roof without its
    front) and completed from the wrong end. The motion and consistency scores always use the tracked points.
    Trained with "all" (run AC), the tiny preset scores within a seed's spread of "tracked" in tcr BEV mAP, so
    "tracked" stays the default (docs/method.md, cause 4)."""
    static_points: Literal["tracked", "all"] = "all"
    """Which points of frame t the parts that look at frame t alone use, the object-like test and the static boxes:
    "tracked" (``positions[0]``) or "all" (``points_t``, every candidate point, tracked or not). A parked car keeps
    only 0.27-0.76 of its tracks (benchmarks/track_survival.py), and nothing of those two parts needs a track.
    box_points="all" implies "all" here. With cluster_m, the default since run AF (docs/method.md): the tiny preset
    scores tcr BEV 0.33 / 0.13 at IoU 0.5 / 0.7 (seed 1: 0.37 / 0.18) against 0.29 / 0.14 (0.28 / 0.11) with
    "tracked" and None (run P)."""
    cluster_m: float | None = 0.3
    """Voxel side (m) of the connected clusters of the points the object-like test and the static boxes use
    (crop.point_clusters). When set, each of their crops keeps only the cluster of its member nearest its centre
    (crop.nearest_cluster), so that a crop about a car parked in a row drops the cars before and behind it, and one
    about a car under a tree drops the crown. None keeps every point of the cylinder, as equation 1 does. On run P's
    pseudo-GT draws on synthetic 0001 and 0004 (every point of frame t), 0.3 m makes the object-like test pass 0.62
    of the U- draws on parked vehicles instead of 0.22, and 0.072 of those off every GT object instead of 0.057
    (docs/method.md, cause 2, and run AF). The refit of the moving sets keeps whole crops: clusters there cut
    moving cars."""

    static_min_side: float = 0.6
    """Smallest longer horizontal side, as a fraction of the anchor's width, of an object-like crop (a car seen
    from behind shows its width only; static_ignore)."""
    static_min_height: float = 0.5
    """Smallest visible height, as a fraction of the anchor's, of an object-like crop (static_ignore)."""
    low_draws: Literal["all", "near_points"] = "all"
    """Where the N/2 draws below tau come from: "all", every low-confidence pixel, as the paper; "near_points",
    the low-confidence pixels whose predicted centre has a tracked point of frame t within about the smallest
    anchor's crop radius (:func:`sct_core.sampling.near_points`, cells of that side), the others only where those
    run short. About 2 % of the output pixels hold a tracked point (synthetic 0001), so nearly every uniform draw
    crops empty ground or a crop around an object seen from metres away; pedestrians, whose crops are 0.26 m wide,
    were drawn near in 8 of 131 moving pedestrian- and cyclist-frames of 0000-0004 (docs/method.md)."""
    static_context_m: float = 0.5
    """The object-like test crops a wider cylinder than equation 1's: this much is added to both ends of each
    horizontal anchor side, so that a crop which cut a larger structure sees it go on (static_ignore)."""
    static_context_height: float = 2.0
    """... and a taller one: the anchor's height times this, so that a wall shows more height than any anchor."""

    def __post_init__(self) -> None:
        if not self.anchors_cam or any(len(a) != 3 or min(a) <= 0 for a in self.anchors_cam):
            raise ValueError(f"pgt.anchors_cam must be positive (a_x, a_y, a_z) triples, got {self.anchors_cam}")
        if len(self.anchor_names) != len(self.anchors_cam):
            raise ValueError(
                f"pgt.anchor_names {list(self.anchor_names)} must name each of the {len(self.anchors_cam)} "
                "pgt.anchors_cam"
            )
        if self.K < 1 or self.n_samples < 1:
            raise ValueError(f"pgt.K and pgt.n_samples must be at least 1, got {self.K} and {self.n_samples}")

    @property
    def needs_points_t(self) -> bool:
        """Whether :func:`pseudo_gt_frame` needs ``points_t``, every candidate point of frame t."""
        return self.box_points == "all" or self.static_points == "all"

    def anchors(self, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor(self.anchors_cam, dtype=torch.float32, device=device)


@dataclass
class PseudoGT:
    """Training targets at the P drawn pixels (velo frame, the model's output space).

    ``pixel_index`` (P,), ``positive`` (P,) U+, ``ignore`` (P,) pixels left out of the confidence loss (object-like
    static U-, U+ sets no anchor holds: PseudoGTConfig.static_ignore, .oversize); for
    U+ rows: ``centre_velo`` (P, 3), ``dims_lwh`` (P, 3), ``yaw_velo`` (P,) in [-pi/2, pi/2); ``kappa`` (P,)
    confidence target (1 for U+, 0 for U-); ``static`` (P,) the U+ pixels whose box comes from frame t alone
    (PseudoGTConfig.static_box).
    """

    pixel_index: torch.Tensor
    positive: torch.Tensor
    ignore: torch.Tensor
    centre_velo: torch.Tensor
    dims_lwh: torch.Tensor
    yaw_velo: torch.Tensor
    kappa: torch.Tensor
    kappa_robust_pred: torch.Tensor
    anchor: torch.Tensor
    static: torch.Tensor


@dataclass
class Trace:
    """Everything :func:`pseudo_gt_frame` computed for one frame (see the module docstring for the keys)."""

    arrays: dict[str, np.ndarray]
    meta: dict

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(self.meta)), **self.arrays)
        tmp.replace(path)

    @staticmethod
    def load(path: str | Path) -> Trace:
        """The trace saved at ``path``; ValueError naming it when it is not one (truncated, foreign, or holding
        pickled objects, which are never loaded: numpy's advice to allow them is not passed on)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != "meta"}
                meta = json.loads(str(z["meta"]))
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise ValueError(
                f"{path}: not a pseudo-GT trace ({exc.__class__.__name__}); traces are .npz files of plain arrays "
                "and a 'meta' entry, as sct-core pseudo-gt writes them"
            ) from None
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: not a pseudo-GT trace (its 'meta' entry is not a JSON object)")
        return Trace(arrays, meta)


def _transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return p @ T[:3, :3].T + T[:3, 3]


def boxes_fit_to_kitti(centre_cam: torch.Tensor, dims: torch.Tensor, ry: torch.Tensor) -> torch.Tensor:
    """Fitted boxes (centre (U, 3), dims (length, height, width) (U, 3), ry (U,)) -> (U, 7) KITTI boxes_cam
    ``x, y, z, h, w, l, ry`` with y at the bottom face (camera y points down)."""
    x, y, z = centre_cam.unbind(-1)
    length, height, width = dims.unbind(-1)
    return torch.stack([x, y + height / 2, z, height, width, length, ry], dim=-1)


def boxes_fit_to_velo(
    centre_cam: torch.Tensor, dims: torch.Tensor, ry: torch.Tensor, T_velo_cam: torch.Tensor
) -> torch.Tensor:
    """Fitted boxes -> (U, 7) ``boxes_velo`` x, y, z, l, w, h, yaw (geometric centre), yaw wrapped to
    [-pi/2, pi/2) since a fitted box has no front."""
    centre = _transform(T_velo_cam, centre_cam)
    heading_cam = torch.stack([torch.cos(ry), torch.zeros_like(ry), -torch.sin(ry)], dim=-1)
    heading = heading_cam @ T_velo_cam[:3, :3].T
    yaw = torch.atan2(heading[:, 1], heading[:, 0])
    yaw = torch.remainder(yaw + torch.pi / 2, torch.pi) - torch.pi / 2
    length, height, width = dims.unbind(-1)
    return torch.cat([centre, torch.stack([length, width, height, yaw], dim=-1)], dim=-1)


def anchors_lwh(anchors_cam: torch.Tensor) -> torch.Tensor:
    """(A, 3) anchors (a_x, a_y, a_z), camera axes -> (A, 3) (length, height, width), length the longer side."""
    return torch.stack([anchors_cam[:, [0, 2]].amax(1), anchors_cam[:, 1], anchors_cam[:, [0, 2]].amin(1)], dim=-1)


def context_anchors(anchors_cam: torch.Tensor, cfg: PseudoGTConfig) -> torch.Tensor:
    """(A, 3) crop sizes (camera axes) of the object-like test: each anchor widened by ``cfg.static_context_m``
    at both ends of its horizontal sides and its height scaled by ``cfg.static_context_height``."""
    ctx = anchors_cam.clone()
    ctx[:, [0, 2]] += 2.0 * cfg.static_context_m
    ctx[:, 1] *= cfg.static_context_height
    return ctx


def crop_frame(
    points: torch.Tensor, centres_cam: torch.Tensor, anchors: torch.Tensor, labels: torch.Tensor | None
) -> Crops:
    """Cylinders of equation 1 about ``centres_cam`` (S, 3) over frame t's ``points`` (M, 3) (camera frame of t),
    each cut down to the cluster of its member nearest its centre when ``labels`` (M,) (crop.point_clusters) is
    given (PseudoGTConfig.cluster_m)."""
    crops = crop_cylinders(points, centres_cam, anchors)
    return crops if labels is None else nearest_cluster(crops, points, centres_cam, labels)


def object_like(
    points: torch.Tensor,
    set_id: torch.Tensor,
    point: torch.Tensor,
    n_sets: int,
    lwh: torch.Tensor,
    cfg: PseudoGTConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which cropped sets look, at frame t alone, like an object of their anchor's size, and which like a part of
    one: (S,) bool each, from one fit.

    The sets are context crops (:func:`context_anchors`: wider and taller than the anchor). The box fitted to a
    set's points at frame t (principal axis in the ground plane) must hold at least ``cfg.min_points`` points;
    its longer and shorter horizontal sides and its height must be at most ``cfg.amodal_margin`` times the
    anchor's length, width and height; its longer side at least ``cfg.static_min_side`` times the anchor's width
    (a car seen from behind shows its width only) and its height at least ``cfg.static_min_height`` times the
    anchor's. A wall, a tree or a pole goes on past the context crop, taller or wider than the anchor, and is not
    object-like; nor is a handful of clutter points.

    Args:
        points: (M, 3) candidate points, camera frame of t.
        set_id, point: (E,) membership pairs of the context crops, sets s * A + a (anchor a of crop s), as
            :func:`crop_cylinders` gives.
        n_sets: S = P * A.
        lwh: (A, 3) anchors (length, height, width) (:func:`anchors_lwh`).
        cfg: the stage's settings.

    Returns:
        ``(whole, part)``: ``part`` leaves out the smallest side and height (PseudoGTConfig.ignore_parts); ``whole``
        is ``part`` with them.
    """
    A = lwh.shape[0]
    fit = fit_boxes(points[None], set_id, point, n_sets, points.new_zeros(n_sets, 3), cfg.yaw_pca, "extent")
    d = fit.dims[:, 0]  # (S, 3) length, height, width
    # Longer and shorter horizontal side: the principal axis is the one of most variance, not of most extent.
    dims = torch.stack([d[:, [0, 2]].amax(1), d[:, 1], d[:, [0, 2]].amin(1)], dim=-1)
    a = lwh.to(points.device, torch.float32).repeat(n_sets // A, 1)
    m = cfg.amodal_margin
    part = (fit.n_points >= cfg.min_points) & (dims <= a * m).all(dim=1)
    whole = part & (dims[:, 0] >= cfg.static_min_side * a[:, 2]) & (dims[:, 1] >= cfg.static_min_height * a[:, 1])
    return whole, part


def pgt_scores(arrays: dict) -> np.ndarray:
    """(U,) score of each pseudo-GT box of a trace's arrays (rows ``pgt_pixel``): the kappa of equation 5 of its
    chosen anchor, 0 for a static box (PseudoGTConfig.static_box), which passed no motion test."""
    rows = arrays["pgt_pixel"]
    kappa = arrays["kappa"][rows, arrays["chosen_anchor"][rows]]
    static = arrays["held"][rows] if "held" in arrays else np.zeros(len(rows), bool)
    return np.where(static, 0.0, kappa)


def static_boxes(
    points: torch.Tensor,
    centres_cam: torch.Tensor,
    anchor_row: torch.Tensor,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    labels: torch.Tensor | None = None,
) -> tuple[AmodalBoxes, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boxes of R static objects from frame t alone (PseudoGTConfig.static_box).

    Args:
        points: (M, 3) candidate points, camera frame of t.
        centres_cam: (R, 3) crop centres, same frame.
        anchor_row: (R,) anchor of each object (row of ``anchors``).
        anchors: (A, 3) anchors (a_x, a_y, a_z), camera axes.
        cfg: the stage's settings.
        labels: (M,) cluster of each point (PseudoGTConfig.cluster_m), or None: every point of each crop.

    Returns:
        (:class:`sct_core.boxfit.AmodalBoxes` of R rows, (R,) points in each final crop, (R,) bool: the longer
        visible side of the final crop is no longer than the anchor's width times amodal_margin, and was taken as
        the width (PseudoGTConfig.static_short_face), and the members of the final crops, the points each box
        was fitted to, as (E,) pairs: object (row 0..R-1) and point (row of ``points``)).
    """
    A = anchors.shape[0]
    lwh = anchors_lwh(anchors)[anchor_row]  # (R, 3)
    R = centres_cam.shape[0]
    centre = centres_cam
    box, n_pts = None, torch.zeros(R, dtype=torch.long, device=points.device)
    short = torch.zeros(R, dtype=torch.bool, device=points.device)
    sid = pid = torch.zeros(0, dtype=torch.long, device=points.device)
    for _ in range(1 + cfg.recentre):
        crops = crop_frame(points, centre, anchors, labels)
        own = (crops.set_id % A) == anchor_row[crops.set_id // A]
        sid, pid = crops.set_id[own] // A, crops.point[own]
        n_pts = torch.bincount(sid, minlength=R)
        phi = lshape_yaw(points, sid, pid, R)  # an edge direction, in [0, pi/2)
        seen = fit_amodal(points, sid, pid, R, phi, None).visible_dims
        # The longer visible side is the length, unless it is no longer than the anchor's width: a car seen from
        # behind shows its width only ("width"), or ("sight") unless it runs across the line of sight.
        first = seen[:, 0] >= seen[:, 2]  # the longer visible side runs along phi
        longer = torch.where(first, seen[:, 0], seen[:, 2])
        short = longer <= lwh[:, 2] * cfg.amodal_margin
        along = first != short
        if cfg.static_short_face == "sight":
            face = torch.where(first, phi, phi + torch.pi / 2)  # KITTI ry: direction (cos, -sin) in (x, z)
            sight = torch.nn.functional.normalize(centre[:, [0, 2]], dim=1)
            cos_to_sight = (torch.cos(face) * sight[:, 0] - torch.sin(face) * sight[:, 1]).abs()
            grazing = cos_to_sight >= math.cos(math.radians(SIGHT_DEG))
            along = torch.where(short, first == grazing, along)
        phi = torch.where(along, phi, phi + torch.pi / 2)
        phi = torch.where(phi > torch.pi / 2, phi - torch.pi, phi)
        box = fit_amodal(
            points,
            sid,
            pid,
            R,
            phi,
            lwh[:, None, :],
            fit_margin=cfg.amodal_margin,
            min_seen=cfg.amodal_min_seen,
            window_y=crop_band_y(centre, anchors[anchor_row, 1]),
        )
        centre = torch.where((n_pts >= cfg.min_points)[:, None], box.centre, centre)
    assert box is not None
    return box, n_pts, short, sid, pid


def pseudo_gt_frame(
    centres_velo: torch.Tensor,
    kappa: torch.Tensor,
    positions: torch.Tensor,
    T_cam_velo: torch.Tensor,
    cfg: PseudoGTConfig = PseudoGTConfig(),
    dense: bool = False,
    generator: torch.Generator | None = None,
    point_index: np.ndarray | None = None,
    meta: dict | None = None,
    with_trace: bool = True,
    points_t: torch.Tensor | None = None,
) -> tuple[PseudoGT, Trace | None]:
    """Pseudo-GT of one frame.

    Args:
        centres_velo: (h * w, 3) predicted box centres of B~ (velo frame), in the output's row-major order.
        kappa: (h * w,) predicted confidences (differentiable: the robust confidence keeps the graph).
        positions: (K+1, M, 3) tracked positions of the candidate points (valid tracks only), camera frame of t.
        T_cam_velo: (4, 4) velo -> rectified camera.
        cfg: the stage's settings.
        dense: every pixel and every anchor instead of N drawn pixels.
        generator: random generator for the draw.
        point_index: (M,) scan rows of the candidate points (stored in the trace).
        meta: extra fields for the trace (sequence, frame).
        with_trace: also return the trace.
        points_t: (M', 3) every candidate point of frame t (tracked or not), camera frame of t: what the target
            boxes are fitted to with ``cfg.box_points == "all"``, and the object-like test and the static boxes
            use with ``cfg.static_points == "all"`` (required then, ``cfg.needs_points_t``); ignored otherwise.
    """
    device = centres_velo.device
    for name in ("box_points", "static_points"):
        if getattr(cfg, name) not in ("tracked", "all"):
            raise ValueError(f"PseudoGTConfig.{name} must be 'tracked' or 'all', got {getattr(cfg, name)!r}")
    if cfg.cluster_m is not None and not cfg.cluster_m > 0:
        raise ValueError(f"PseudoGTConfig.cluster_m must be a positive voxel side (m) or None, got {cfg.cluster_m}")
    if cfg.needs_points_t and points_t is None:
        raise ValueError(
            f"PseudoGTConfig box_points={cfg.box_points!r}, static_points={cfg.static_points!r} needs points_t, "
            "every candidate point of frame t"
        )
    all_pts = None if points_t is None or not cfg.needs_points_t else points_t.to(device=device, dtype=torch.float32)
    frame_pts = all_pts if all_pts is not None and cfg.box_points == "all" else positions[0]
    static_pts = all_pts if all_pts is not None else positions[0]
    if positions.shape[0] != cfg.K + 1:
        raise ValueError(f"positions hold {positions.shape[0] - 1} tracked frames, the config says K = {cfg.K}")
    labels = point_clusters(static_pts, cfg.cluster_m) if cfg.cluster_m is not None else None
    T_cam_velo = T_cam_velo.to(device=device, dtype=torch.float32)
    T_velo_cam = torch.linalg.inv(T_cam_velo)
    if cfg.low_draws not in ("all", "near_points"):
        raise ValueError(f"PseudoGTConfig.low_draws must be 'all' or 'near_points', got {cfg.low_draws!r}")
    anchors = cfg.anchors(device)
    low_pool = None
    if cfg.low_draws == "near_points" and not dense:
        radius = float(torch.linalg.norm(anchors[:, [0, 2]], dim=1).min()) / 2  # crop_cylinders' radius
        low_pool = near_points(centres_velo.detach(), _transform(T_velo_cam, positions[0].float()), radius)
    sample = sample_pixels(kappa, kappa.numel() if dense else cfg.n_samples, cfg.tau, generator, low_pool)
    idx = sample.index
    robust = robust_confidence(kappa, centres_velo, idx, cfg.knn)
    centres_cam = _transform(T_cam_velo, centres_velo[idx].detach().float())
    A = anchors.shape[0]
    crops = crop_cylinders(positions[0], centres_cam, anchors)
    consistent = torch.ones_like(crops.set_id, dtype=torch.bool)
    if cfg.max_track_residual_m is not None:
        consistent = consistent_members(positions, crops.set_id, crops.point, crops.n_sets, cfg.max_track_residual_m)
    set_id, point = crops.set_id[consistent], crops.point[consistent]
    boxes: FittedBoxes = fit_boxes(
        positions,
        set_id,
        point,
        crops.n_sets,
        centres_cam.repeat_interleave(A, dim=0),
        cfg.yaw_pca,
        cfg.box_centre,
    )
    volume = anchors.prod(dim=1)
    scores: Scores = score_boxes(
        boxes, A, volume, cfg.lambda_moving, cfg.lambda_inconsistency, cfg.eta, cfg.min_points, cfg.anchor_hold
    )
    P = idx.numel()
    pos = scores.positive
    lwh = anchors_lwh(anchors)
    ignore = torch.zeros_like(pos)
    if cfg.static_ignore:
        # Frame t alone, every cropped point: a parked car's tracks are as noisy as the background's.
        ctx = crop_frame(static_pts, centres_cam, context_anchors(anchors, cfg), labels)
        like, part = object_like(static_pts, ctx.set_id, ctx.point, ctx.n_sets, lwh, cfg)
        ignore = ~pos & like.view(P, A).any(dim=1)
    held = torch.zeros_like(pos)
    held_parts = torch.zeros_like(pos)
    if cfg.static_ignore and cfg.static_confident is not None:
        held = ignore & (robust.detach() > cfg.static_confident)
        ignore = ignore & ~held
    if cfg.static_ignore and cfg.ignore_parts:
        parts = ~pos & ~held & ~ignore & part.view(P, A).any(dim=1)
        if cfg.hold_parts and cfg.static_confident is not None:
            # Held for their confidence alone: ``held`` (the static boxes) stays the whole objects.
            held_parts = parts & (robust.detach() > cfg.static_confident)
            parts = parts & ~held_parts
        ignore = ignore | parts
    chosen = scores.anchor.clamp(min=0)
    set_of = torch.arange(P, device=device) * A + chosen
    c0 = boxes.centre[set_of, 0]
    d0 = boxes.dims[set_of, 0]
    r0 = boxes.ry[set_of, 0]
    completed_by = torch.full((P,), -1, dtype=torch.long, device=device)
    oversized = torch.zeros_like(pos)
    if cfg.target_yaw == "motion" or cfg.amodal:
        # The scores above judge the sets as the paper fits them; the training target of a chosen set is fitted
        # again, at frame t only, with the yaw of its motion and completed to an anchor's size.
        phi = motion_yaw(boxes.centre[set_of, 0], boxes.centre[set_of, -1]) if cfg.target_yaw == "motion" else -r0
        occluders = oncoming = None
        if cfg.amodal_occlusion:
            # Sets coming towards the sensor (their range falls from t to t+K): the near end is their front.
            travel = (boxes.centre[set_of, -1] - boxes.centre[set_of, 0])[:, [0, 2]]
            oncoming = (travel * boxes.centre[set_of, 0][:, [0, 2]]).sum(dim=1) < 0
            occluders = static_pts
        if cfg.box_points == "all":
            at_t = crop_cylinders(frame_pts, centres_cam, anchors)
            keep = (at_t.set_id % A) == chosen[at_t.set_id // A]
            fit_set, fit_point = at_t.set_id[keep] // A, at_t.point[keep]
        else:
            keep = (set_id % A) == chosen[set_id // A]
            fit_set, fit_point = set_id[keep] // A, point[keep]
        by_size = torch.argsort(lwh.prod(dim=1))

        def completing(rows: torch.Tensor) -> torch.Tensor | None:
            # (A, 3) every anchor, smallest first, or (R, 1, 3) each row's chosen anchor.
            if not cfg.amodal:
                return None
            return lwh[by_size] if cfg.amodal_anchor == "smallest" else lwh[chosen[rows]][:, None, :]

        refit = fit_amodal(
            frame_pts,
            fit_set,
            fit_point,
            P,
            phi,
            completing(torch.arange(P, device=device)),
            fit_margin=cfg.amodal_margin,
            min_seen=cfg.amodal_min_seen,
            window_y=crop_band_y(centres_cam, anchors[chosen, 1]),
            occluders=occluders,
            may_hide=oncoming,
        )
        c0, d0, r0 = refit.centre.clone(), refit.dims.clone(), refit.ry.clone()
        comp = refit.completed_by.clone()
        u = torch.nonzero(pos, as_tuple=True)[0]
        for _ in range(cfg.recentre if u.numel() else 0):
            # Crop again around the box just fitted: a crop off the object's centre cuts it, and its box is a
            # part of the object (module docstring of boxfit.fit_amodal).
            again = crop_cylinders(positions[0], c0[u], anchors)
            own = (again.set_id % A) == chosen[u][again.set_id // A]
            sid, pid = again.set_id[own] // A, again.point[own]
            if cfg.max_track_residual_m is not None:
                ok = consistent_members(positions, sid, pid, u.numel(), cfg.max_track_residual_m)
                sid, pid = sid[ok], pid[ok]
            seq_boxes = fit_boxes(positions, sid, pid, u.numel(), c0[u], cfg.yaw_pca, cfg.box_centre)
            phi_u = (
                motion_yaw(seq_boxes.centre[:, 0], seq_boxes.centre[:, -1])
                if cfg.target_yaw == "motion"
                else -seq_boxes.ry[:, 0]
            )
            if cfg.box_points == "all":
                again_t = crop_cylinders(frame_pts, c0[u], anchors)
                own_t = (again_t.set_id % A) == chosen[u][again_t.set_id // A]
                sid, pid = again_t.set_id[own_t] // A, again_t.point[own_t]
            re = fit_amodal(
                frame_pts,
                sid,
                pid,
                u.numel(),
                phi_u,
                completing(u),
                fit_margin=cfg.amodal_margin,
                min_seen=cfg.amodal_min_seen,
                window_y=crop_band_y(c0[u], anchors[chosen[u], 1]),
                occluders=occluders,
                may_hide=None if oncoming is None else oncoming[u],
            )
            big = seq_boxes.n_points >= cfg.min_points  # a re-crop that lost the object keeps the first box
            c0[u[big]], d0[u[big]], r0[u[big]], comp[u[big]] = (
                re.centre[big],
                re.dims[big],
                re.ry[big],
                re.completed_by[big],
            )
        done = (comp >= 0) & pos
        completed_by = torch.where(done, by_size[comp.clamp(min=0)] if cfg.amodal_anchor == "smallest" else chosen, -1)
        if cfg.amodal and cfg.oversize == "ignore":
            oversized = pos & (comp < 0)
            pos = pos & ~oversized
            ignore = ignore | oversized
    anchor = scores.anchor.clone()
    static = torch.zeros_like(pos)
    short_face = torch.zeros_like(pos)
    # The final static crops (trace only): pixel rows and rows of static_pts.
    static_row = static_pid = torch.zeros(0, dtype=torch.long, device=device)
    if cfg.static_box and bool(held.any()):
        h = torch.nonzero(held, as_tuple=True)[0]
        vol = lwh.prod(dim=1)
        # The largest anchor the crop looks like, as the paper picks the largest of several surviving anchors.
        a_h = torch.argmax(torch.where(like.view(P, A)[h], vol, -1.0), dim=1)
        box, n_pts, short, static_sid, static_pid = static_boxes(static_pts, centres_cam[h], a_h, anchors, cfg, labels)
        static_row = h[static_sid]
        short_face[h] = short
        ok = (box.completed_by >= 0) & (n_pts >= cfg.min_points)
        if cfg.static_short_face == "skip":
            ok = ok & ~short
        hb = h[ok]
        c0, d0, r0 = c0.clone(), d0.clone(), r0.clone()
        c0[hb], d0[hb], r0[hb] = box.centre[ok], box.dims[ok], box.ry[ok]
        completed_by[hb] = a_h[ok]
        anchor[hb] = a_h[ok]
        pos = pos.clone()
        pos[hb] = True
        static[hb] = True
    velo = boxes_fit_to_velo(c0, d0, r0, T_velo_cam)
    result = PseudoGT(
        pixel_index=idx,
        positive=pos,
        ignore=ignore,
        centre_velo=velo[:, :3],
        dims_lwh=velo[:, 3:6],
        yaw_velo=velo[:, 6],
        kappa=(pos | held | held_parts).float(),
        kappa_robust_pred=robust,
        anchor=anchor,
        static=static,
    )
    if not with_trace:
        return result, None
    u = torch.nonzero(pos, as_tuple=True)[0]
    n = lambda t: t.detach().cpu().numpy()  # noqa: E731
    arrays = {
        "pixel_index": n(idx),
        "pixel_high": n(sample.high),
        "kappa_raw": n(kappa.detach()[idx]),
        "kappa_robust": n(robust),
        "centre_velo": n(centres_velo.detach()[idx]),
        "centre_cam": n(centres_cam),
        "anchors_cam": n(anchors),
        "anchor_names": np.array(cfg.anchor_names),
        "point_index": np.asarray(point_index if point_index is not None else np.arange(positions.shape[1])),
        "positions": n(positions).astype(np.float32),
        "member_set": n(crops.set_id).astype(np.int32),
        "member_point": n(crops.point).astype(np.int32),
        "member_consistent": n(consistent),
        "box_centre": n(boxes.centre).reshape(P, A, -1, 3),
        "box_dims": n(boxes.dims).reshape(P, A, -1, 3),
        "box_ry": n(boxes.ry).reshape(P, A, -1),
        "n_points": n(boxes.n_points).reshape(P, A),
        "moving": n(scores.moving),
        "inconsistency": n(scores.inconsistency),
        "kappa": n(scores.kappa),
        "chosen_anchor": n(anchor),
        "completed_by": n(completed_by),
        "positive": n(pos),
        "ignored": n(ignore),
        "oversized": n(oversized),
        "held": n(held | held_parts),
        "short_face": n(short_face),
        "pgt_pixel": n(u),
        "pgt_boxes_cam": n(boxes_fit_to_kitti(c0[u], d0[u], r0[u])),
        "pgt_boxes_velo": n(velo[u]),
        "frame_points": n(static_pts).astype(np.float32),
        "static_member_row": n(static_row).astype(np.int32),
        "static_member_point": n(static_pid).astype(np.int32),
    }
    info = {"mode": "dense" if dense else "sampled", "K": cfg.K, "config": dataclasses.asdict(cfg), **(meta or {})}
    return result, Trace(arrays, info)
