"""Pseudo-ground truth for one frame, and the trace of how it was made (paper: "Sampling" and "Pseudo-Ground Truth
Box Generation").

:func:`pseudo_gt_frame` runs the paper's steps, then the extensions beyond it, each a function of its own, all
batched on the device of its inputs:

1. :func:`sample_step`: N drawn pixels (every pixel of the 152 x 152 output in the dense mode) and their robust
   confidence;
2. :func:`crop_and_track_step`: one cylinder per anchor about each predicted centre (equation 1), the members
   that moved with their set, and a box fitted to them for k = 0..K;
3. :func:`score_step`: moving, inconsistency and kappa (equations 3-5), U+ / U- and the chosen anchor;
4. :func:`static_pixels_step` (extension): object-like static U- pixels left out of the confidence loss, or held
   at 1 when the network finds them;
5. :func:`refit_step` (extension): each U+ target refitted at frame t with the yaw of its motion, completed to its
   anchor and re-cropped about its box;
6. :func:`static_targets_step` (extension): the held pixels boxed from frame t alone.

It returns the training targets (:class:`PseudoGT`) and a :class:`Trace` holding every intermediate the viewer
shows.

Trace file (``.npz``, one per frame; P drawn pixels, A anchors, M candidate points, K+1 frames):

    pixel_index (P,) int64       flat index into the h x w output; pixel_high (P,) bool high-confidence set
    kappa_raw (P,), kappa_robust (P,)   predicted and 8-NN robust confidence
    centre_velo (P, 3), centre_cam (P, 3)   predicted box centres
    anchors_cam (A, 3), anchor_names (A,)   (a_x, a_y, a_z) camera axes
    point_index (M,) int64       scan row of each candidate point
    positions (K+1, M, 3) float32   tracked point positions Q^(t~>k), camera frame of t
    member_set (E,), member_point (E,) int32   cropped sets: set s * A + a holds positions[:, member_point]
    member_consistent (E,) bool  the member moved with its set (PseudoGTConfig.fit.max_track_residual_m); boxes are
                                 fitted to these only
    box_cam (P, A, K+1, 7)       the box fitted to each set in each frame, ``boxes_cam`` (x, y, z, h, w, l, ry)
    n_points (P, A)              the set's consistent members
    moving (P, A), inconsistency (P, A), kappa (P, A) (-inf: not a candidate)
    chosen_anchor (P,) int64 (-1: U-), positive (P,) bool (U+)
    ignored (P,) bool            pixels left out of the confidence loss (PseudoGTConfig.static.ignore)
    held (P,) bool               object-like static pixels with a confidence target of 1
                                 (PseudoGTConfig.static.confident); the positive ones have a box from frame t
                                 (PseudoGTConfig.static.box)
    short_face (P,) bool         held pixels whose crop showed one face no longer than the anchor's width: no box
    completed_by (P,) int64 anchor the pseudo-GT box was completed to (-1: none; PseudoGTConfig.refit.amodal)
    pgt_pixel (U,) rows of P in U+, pgt_boxes_cam (U, 7) KITTI x,y,z,h,w,l,ry, pgt_boxes_velo (U, 7)
    frame_points (M', 3) float32 every candidate point of frame t (``points_t``), camera frame of t: what the
                                 object-like test and the static boxes saw
    static_member_row (E',), static_member_point (E',) int32   the final crop of each held pixel's static box
                                 (:func:`static_boxes`): row of P, row of frame_points; empty when no pixel is
                                 held or PseudoGTConfig.static.box is off
    meta: JSON string (seq, frame, mode, K, config)

Older traces lack ``frame_points``, ``static_member_row`` and ``static_member_point`` (and some ``ignored``,
``held``, ``short_face``): readers take those keys as optional. Older ones still hold the fitted boxes as
``box_centre``, ``box_dims`` (length, height, width) and ``box_ry``: :meth:`Trace.load` turns them into ``box_cam``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from sct_core.anchors import ANCHOR_NAMES, ANCHORS_CAM, fit_lhw
from sct_core.boxfit import (
    AmodalBoxes,
    FittedBoxes,
    consistent_members,
    fit_amodal,
    fit_boxes,
    fit_to_boxes_cam,
    fit_to_boxes_velo,
    lshape_yaw,
    motion_yaw,
    set_means,
)
from sct_core.crop import Crops, PointGrid, crop_band_y, crop_cylinders, nearest_cluster, point_clusters
from sct_core.outputs import atomic_write
from sct_core.sampling import robust_confidence, sample_pixels
from sct_core.score import Scores, score_boxes
from sct_core.segments import segment_bounds

#: Settings removed from PseudoGTConfig, with the one value each now always has (docs/experiments.md says why). A
#: stored config (a checkpoint's) may still name them with that value; any other value is an error
#: (:meth:`sct_core.config.ExperimentConfig.from_json`).
REMOVED_SETTINGS: dict[str, object] = {
    "amodal_occlusion": False,
    "amodal_anchor": "chosen",
    "oversize": "keep",
    "ignore_parts": False,
    "hold_parts": False,
    "static_short_face": "skip",
    "box_points": "tracked",
    "static_points": "all",
    "low_draws": "all",
}


MOVED_SETTINGS: dict[str, tuple[str, str]] = {
    "tau": ("sample", "tau"),
    "n_samples": ("sample", "n_samples"),
    "knn": ("sample", "knn"),
    "box_centre": ("fit", "box_centre"),
    "yaw_pca": ("fit", "yaw_pca"),
    "max_track_residual_m": ("fit", "max_track_residual_m"),
    "lambda_moving": ("score", "lambda_moving"),
    "lambda_inconsistency": ("score", "lambda_inconsistency"),
    "eta": ("score", "eta"),
    "anchor_hold": ("score", "anchor_hold"),
    "amodal_margin": ("complete", "margin"),
    "amodal_min_seen": ("complete", "min_seen"),
    "recentre": ("complete", "recentre"),
    "target_yaw": ("refit", "target_yaw"),
    "amodal": ("refit", "amodal"),
    "static_ignore": ("static", "ignore"),
    "static_confident": ("static", "confident"),
    "static_box": ("static", "box"),
    "cluster_m": ("static", "cluster_m"),
    "static_min_side": ("static", "min_side"),
    "static_min_height": ("static", "min_height"),
    "static_context_m": ("static", "context_m"),
    "static_context_height": ("static", "context_height"),
}
"""Settings that a flat PseudoGTConfig held at its top level and that now sit in a step's section: flat name ->
(section, name). A stored config (a checkpoint's, a trace's) in the flat form is read through it
(:func:`nested_settings`)."""


def nested_settings(d: dict) -> dict:
    """A stored pseudo-GT config (JSON form) with every flat setting of :data:`MOVED_SETTINGS` moved into its
    section; a config already nested passes unchanged. ValueError when one setting is given both ways."""
    out = {k: v for k, v in d.items() if k not in MOVED_SETTINGS}
    for flat, (section, name) in MOVED_SETTINGS.items():
        if flat not in d:
            continue
        part = dict(out.get(section) or {})
        if name in part:
            raise ValueError(f"pgt.{flat} and pgt.{section}.{name} are one setting, given twice")
        part[name] = d[flat]
        out[section] = part
    return out


@dataclass(frozen=True)
class SampleConfig:
    """Step 1, sampling (the paper's "Sampling")."""

    tau: float = 0.08
    """Confidence threshold splitting B~ into the high and the low set."""
    n_samples: int = 60
    """N: pixels drawn per frame, N/2 from each set."""
    knn: int = 8
    """Neighbours averaged into the robust confidence."""

    def __post_init__(self) -> None:
        if self.n_samples < 1 or self.knn < 1:
            raise ValueError(f"pgt.sample.n_samples and pgt.sample.knn must be at least 1, got {self}")


@dataclass(frozen=True)
class FitConfig:
    """Step 2, the box fitted to each cropped set in each tracked frame (the paper's "Box Fitting")."""

    box_centre: Literal["mean", "extent"] = "mean"
    """Centre of the scored boxes: mean of the points (the paper) or middle of the extents."""
    yaw_pca: Literal["ground", "3d"] = "ground"
    """Extension: principal axis in the ground plane, so a pedestrian gets its footprint's yaw; "3d": the paper's
    text."""
    max_track_residual_m: float | None = 1.0
    """Extension: drop the points of a set whose displacement over the K frames is this far from the set's mean; a
    track that slid onto the background stretches the boxes (:func:`sct_core.boxfit.consistent_members`). None:
    the paper."""

    def __post_init__(self) -> None:
        if self.max_track_residual_m is not None and not self.max_track_residual_m > 0:
            raise ValueError(f"pgt.fit.max_track_residual_m must be positive (m) or None, got {self}")


@dataclass(frozen=True)
class ScoreConfig:
    """Step 3, scoring and selection (equations 3-5)."""

    lambda_moving: float = 0.4
    """lambda_1 of equation 5."""
    lambda_inconsistency: float = 0.15
    """lambda_2 of equation 5."""
    eta: float = 0.08
    """Anchors whose kappa is below this are discarded."""
    anchor_hold: float | None = 0.9
    """Extension: of a pixel's passing anchors, the smallest whose set holds this share of the largest one's points
    (a Car cylinder about a cyclist holds only the cyclist; :func:`sct_core.score.score_boxes`). None: the largest,
    the paper."""


@dataclass(frozen=True)
class CompletionConfig:
    """Extension, shared by the target refit and the static targets: a box completed to its anchor's size where a
    side was not seen (:func:`sct_core.boxfit.fit_amodal`), re-cropped about itself."""

    margin: float = 1.25
    """How far (factor) visible extents may exceed an anchor's and still be completed by it (or, for the
    object-like test, still look like it)."""
    min_seen: float = 0.6
    """A visible length or width under this share of the anchor's counts as unseen and is grown to the anchor's."""
    recentre: int = 3
    """Times a box is fitted again to a crop centred on the box before: a crop off the object's centre cuts it. 0:
    the box of the pixel's own crop."""

    def __post_init__(self) -> None:
        if self.recentre < 0 or not self.margin > 0 or not 0 <= self.min_seen <= 1:
            raise ValueError(f"pgt.complete needs recentre >= 0, margin > 0 and min_seen in [0, 1], got {self}")


@dataclass(frozen=True)
class RefitConfig:
    """Extension, target refit (:func:`refit_step`): the box target of a U+ pixel fitted again at frame t."""

    target_yaw: Literal["motion", "pca"] = "motion"
    """Yaw of a U+ target: the direction the set moved over the K frames; a car's rear gives a principal axis along
    its width. "pca": the paper's fit."""
    amodal: bool = True
    """Complete a U+ target to its chosen anchor's size where a side was not seen, growing it away from the sensor
    (:class:`CompletionConfig`). False: the extents of the visible points, the paper."""


@dataclass(frozen=True)
class StaticConfig:
    """Extension, static pixels and static targets (:func:`static_pixels_step`, :func:`static_targets_step`): a
    parked car does not move, yet it is what the detector must find."""

    ignore: bool = True
    """Leave out of the confidence loss the U- pixels whose crop at frame t looks like an object (:func:`object_like`).
    False: every U- is pulled to 0, the paper."""
    confident: float | None = 0.3
    """Of those object-like U- pixels, hold the ones with a robust confidence above this at a target of 1: what the
    network already finds stays found. None: all are left out."""
    box: bool = True
    """Give the held pixels a box target from frame t alone (:func:`static_boxes`), so parked cars' boxes are
    supervised too; a crop showing one short face gets none (a rear and a cut side look alike)."""
    cluster_m: float | None = 0.3
    """Voxel side (m) of the point clusters that the object-like test and the static boxes cut their crops to, so a
    car parked in a row drops its neighbours (:func:`sct_core.crop.nearest_cluster`). None: whole cylinders."""
    min_side: float = 0.6
    """Smallest longer horizontal side of an object-like crop, as a share of the anchor's width."""
    min_height: float = 0.5
    """Smallest visible height of an object-like crop, as a share of the anchor's."""
    context_m: float = 0.5
    """The object-like test's crop is this much wider at both ends of each side, so a larger structure is seen to
    go on."""
    context_height: float = 2.0
    """... and this many times taller, so a wall shows more height than any anchor."""

    def __post_init__(self) -> None:
        if self.cluster_m is not None and not self.cluster_m > 0:
            raise ValueError(f"pgt.static.cluster_m must be a positive voxel side (m) or None, got {self.cluster_m}")


@dataclass(frozen=True)
class PseudoGTConfig:
    """The pseudo-GT stage: the settings every step shares, then one section per step in the paper's order
    (sample, fit, score), then the extensions beyond the paper (complete, refit, static; docs/method.md), each of
    which can be switched back to the paper's behaviour."""

    anchors_cam: tuple[tuple[float, float, float], ...] = ANCHORS_CAM
    """Anchor sizes (a_x, a_y, a_z), camera axes (:mod:`sct_core.anchors`)."""
    anchor_names: tuple[str, ...] = ANCHOR_NAMES
    """KITTI type written for a pseudo-GT box of each anchor."""
    K: int = 3
    """Frames tracked forward (the paper's figure shows k = 0..3)."""
    min_points: int = 5
    """Smallest cropped set that can become a pseudo-GT box."""
    sample: SampleConfig = field(default_factory=SampleConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    complete: CompletionConfig = field(default_factory=CompletionConfig)
    refit: RefitConfig = field(default_factory=RefitConfig)
    static: StaticConfig = field(default_factory=StaticConfig)

    def __post_init__(self) -> None:
        if not self.anchors_cam or any(len(a) != 3 or min(a) <= 0 for a in self.anchors_cam):
            raise ValueError(f"pgt.anchors_cam must be positive (a_x, a_y, a_z) triples, got {self.anchors_cam}")
        if len(self.anchor_names) != len(self.anchors_cam):
            raise ValueError(
                f"pgt.anchor_names {list(self.anchor_names)} must name each of the {len(self.anchors_cam)} "
                "pgt.anchors_cam"
            )
        if self.K < 1 or self.min_points < 1:
            raise ValueError(f"pgt.K and pgt.min_points must be at least 1, got {self.K} and {self.min_points}")

    def anchors(self, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.tensor(self.anchors_cam, dtype=torch.float32, device=device)


@dataclass
class PseudoGT:
    """Training targets at the P drawn pixels (velo frame, the model's output space).

    ``pixel_index`` (P,), ``positive`` (P,) U+, ``ignore`` (P,) pixels left out of the confidence loss (object-like
    static U-: PseudoGTConfig.static.ignore); for
    U+ rows: ``centre_velo`` (P, 3), ``dims_lwh`` (P, 3), ``yaw_velo`` (P,) in [-pi/2, pi/2); ``kappa`` (P,)
    confidence target (1 for U+, 0 for U-); ``static`` (P,) the U+ pixels whose box comes from frame t alone
    (PseudoGTConfig.static.box).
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
        atomic_write(path, lambda tmp: np.savez_compressed(tmp, meta=np.array(json.dumps(self.meta)), **self.arrays))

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
        parts = ("box_centre", "box_dims", "box_ry")
        if "box_cam" not in arrays and all(k in arrays for k in parts):  # older traces: the fit's own form
            c, d, ry = (torch.from_numpy(arrays.pop(k)) for k in parts)
            arrays["box_cam"] = fit_to_boxes_cam(c, d, ry).numpy()
        return Trace(arrays, meta)


def _transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return p @ T[:3, :3].T + T[:3, 3]


def context_anchors(anchors_cam: torch.Tensor, cfg: PseudoGTConfig) -> torch.Tensor:
    """(A, 3) crop sizes (camera axes) of the object-like test: each anchor widened by ``cfg.static.context_m``
    at both ends of its horizontal sides and its height scaled by ``cfg.static.context_height``."""
    ctx = anchors_cam.clone()
    ctx[:, [0, 2]] += 2.0 * cfg.static.context_m
    ctx[:, 1] *= cfg.static.context_height
    return ctx


def crop_frame(
    points: torch.Tensor,
    centres_cam: torch.Tensor,
    anchors: torch.Tensor,
    labels: torch.Tensor | None,
    grid: PointGrid | None = None,
) -> Crops:
    """Cylinders of equation 1 about ``centres_cam`` (S, 3) over frame t's ``points`` (M, 3) (camera frame of t),
    each cut down to the cluster of its member nearest its centre when ``labels`` (M,) (crop.point_clusters) is
    given (PseudoGTConfig.static.cluster_m). A set's members come in the grid's order, not sorted by point: the
    object-like test thresholds one fit of each set, which that order changes by rounding alone, and the sort of
    the dense mode's millions of context pairs is a tenth of its time."""
    crops = crop_cylinders(points, centres_cam, anchors, grid=grid, by_point=False)
    return crops if labels is None else nearest_cluster(crops, points, centres_cam, labels)


def object_like(
    points: torch.Tensor,
    set_id: torch.Tensor,
    point: torch.Tensor,
    n_sets: int,
    lwh: torch.Tensor,
    cfg: PseudoGTConfig,
) -> torch.Tensor:
    """(S,) bool: which cropped sets look, at frame t alone, like an object of their anchor's size (one fit).

    The sets are context crops (:func:`context_anchors`: wider and taller than the anchor). The box fitted to a
    set's points at frame t (principal axis in the ground plane) must hold at least ``cfg.min_points`` points;
    its longer and shorter horizontal sides and its height must be at most ``cfg.complete.margin`` times the
    anchor's length, width and height; its longer side at least ``cfg.static.min_side`` times the anchor's width
    (a car seen from behind shows its width only) and its height at least ``cfg.static.min_height`` times the
    anchor's. A wall, a tree or a pole goes on past the context crop, taller or wider than the anchor, and is not
    object-like; nor is a handful of clutter points.

    Args:
        points: (M, 3) candidate points, camera frame of t.
        set_id, point: (E,) membership pairs of the context crops, sets s * A + a (anchor a of crop s), as
            :func:`crop_cylinders` gives.
        n_sets: S = P * A.
        lwh: (A, 3) anchors (length, height, width) (:func:`sct_core.anchors.fit_lhw`).
        cfg: the stage's settings.
    """
    A = lwh.shape[0]
    a = lwh.to(points.device, torch.float32).repeat(n_sets // A, 1)  # (S, 3)
    # A box's height is its points' extent in camera y at any yaw, so the sets with too few points, or too short or
    # too tall for their anchor, fail before the fit, which then takes the others alone: a dense frame's context
    # crops lose a third of their pairs (a sampled frame's few thousand pairs are fitted whole, faster than
    # sorted out). The test's margin (a millimetre) covers the rounding of an extent taken about the mean, as the
    # fit takes it; the fit then decides.
    rows = torch.arange(n_sets, device=points.device)  # the sets fitted
    sid, pid = set_id, point
    if point.numel() >= _EARLY_TEST_FROM:
        lengths = torch.bincount(set_id, minlength=n_sets)
        y_lo, y_hi = segment_bounds(points[:, 1].index_select(0, point)[:, None], lengths)
        height = (y_hi - y_lo)[:, 0]
        maybe = (lengths >= cfg.min_points) & (height <= a[:, 1] * cfg.complete.margin + _HEIGHT_SLACK_M)
        maybe &= height >= cfg.static.min_height * a[:, 1] - _HEIGHT_SLACK_M
        rows = torch.nonzero(maybe, as_tuple=True)[0]
        pairs = torch.nonzero(maybe.index_select(0, set_id), as_tuple=True)[0]
        renumber = torch.cumsum(maybe, 0) - 1  # a fitted set's row among the R
        sid, pid = renumber.index_select(0, set_id.index_select(0, pairs)), point.index_select(0, pairs)
    fit = fit_boxes(points[None], sid, pid, rows.numel(), points.new_zeros(rows.numel(), 3), cfg.fit.yaw_pca, "extent")
    d = fit.dims[:, 0]  # (R, 3) length, height, width
    # Longer and shorter horizontal side: the principal axis is the one of most variance, not of most extent.
    dims = torch.stack([d[:, [0, 2]].amax(1), d[:, 1], d[:, [0, 2]].amin(1)], dim=-1)
    a = a.index_select(0, rows)
    like = (fit.n_points >= cfg.min_points) & (dims <= a * cfg.complete.margin).all(dim=1)
    like &= (dims[:, 0] >= cfg.static.min_side * a[:, 2]) & (dims[:, 1] >= cfg.static.min_height * a[:, 1])
    return torch.zeros(n_sets, dtype=torch.bool, device=points.device).index_put_((rows,), like)


_EARLY_TEST_FROM = 1 << 17
"""Pairs from which :func:`object_like` rejects sets before its fit (below, the whole fit is faster)."""

_HEIGHT_SLACK_M = 1e-3
"""How far past its bounds :func:`object_like`'s early height test lets a set through to the fit (metres)."""


def pgt_scores(arrays: dict) -> np.ndarray:
    """(U,) score of each pseudo-GT box of a trace's arrays (rows ``pgt_pixel``): the kappa of equation 5 of its
    chosen anchor, 0 for a static box (PseudoGTConfig.static.box), which passed no motion test."""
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
    grid: PointGrid | None = None,
) -> tuple[AmodalBoxes, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boxes of R static objects from frame t alone (PseudoGTConfig.static.box): L-shape yaw, the longer visible
    side as the length, completed to the anchor and re-cropped ``cfg.complete.recentre`` times.

    Args:
        points: (M, 3) candidate points, camera frame of t.
        centres_cam: (R, 3) crop centres, same frame.
        anchor_row: (R,) anchor of each object (row of ``anchors``).
        anchors: (A, 3) anchors (a_x, a_y, a_z), camera axes.
        cfg: the stage's settings.
        labels: (M,) cluster of each point (PseudoGTConfig.static.cluster_m), or None: every point of each crop.
        grid: :class:`sct_core.crop.PointGrid` of ``points``, or None (built per crop).

    Returns:
        (:class:`sct_core.boxfit.AmodalBoxes` of R rows, (R,) points in each final crop, (R,) bool: the longer
        visible side of the final crop is no longer than the anchor's width times ``cfg.complete.margin`` (one
        short face, taken as the width), and the members of the final crops, the points each box was fitted to, as
        (E,) pairs: object (row 0..R-1) and point (row of ``points``)).
    """
    lwh_all = fit_lhw(anchors)
    R, device = centres_cam.shape[0], points.device

    def crop(centre: torch.Tensor, rows_anchor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sid, pid = crop_chosen(points, centre, rows_anchor, anchors, grid)
        if labels is not None:
            own = nearest_cluster(Crops(sid, pid, centre.shape[0]), points, centre, labels)
            sid, pid = own.set_id, own.point
        return sid, pid

    # Per row: the centre its last crop was made about, and what that crop gave. A box is a function of its crop's
    # centre and anchor alone, so each pass crops only the rows whose centre moved in the pass before, once per
    # distinct centre and anchor (held pixels on one parked car converge to one box).
    crop_centre = centres_cam.clone()
    centre = centres_cam.clone()
    n_pts = torch.zeros(R, dtype=torch.long, device=device)
    short = torch.zeros(R, dtype=torch.bool, device=device)
    out = {k: torch.zeros(R, 3, device=device) for k in ("centre", "dims", "visible_dims")}
    out["ry"] = torch.zeros(R, device=device)
    out["completed_by"] = torch.full((R,), -1, dtype=torch.long, device=device)
    rows = torch.arange(R, device=device)
    for _ in range(1 + cfg.complete.recentre):
        if rows.numel() == 0:
            break
        u, inverse = _distinct_rows(centre, anchor_row, rows)
        a_u, c_u = anchor_row[u], centre[u]
        lwh = lwh_all[a_u]  # (U, 3)
        U = u.numel()
        sid, pid = crop(c_u, a_u)
        n_u = torch.bincount(sid, minlength=U)
        phi = lshape_yaw(points, sid, pid, U)  # an edge direction, in [0, pi/2)
        seen = fit_amodal(points, sid, pid, U, phi, None).visible_dims
        # The longer visible side is the length, unless it is no longer than the anchor's width: then the crop shows
        # one short face, taken as the width here and flagged ``short`` (the caller gives such a pixel no box).
        first = seen[:, 0] >= seen[:, 2]  # the longer visible side runs along phi
        longer = torch.where(first, seen[:, 0], seen[:, 2])
        short_u = longer <= lwh[:, 2] * cfg.complete.margin
        along = first != short_u
        phi = torch.where(along, phi, phi + torch.pi / 2)
        phi = torch.where(phi > torch.pi / 2, phi - torch.pi, phi)
        box = fit_amodal(
            points,
            sid,
            pid,
            U,
            phi,
            lwh[:, None, :],
            fit_margin=cfg.complete.margin,
            min_seen=cfg.complete.min_seen,
            window_y=crop_band_y(c_u, anchors[a_u, 1]),
        )
        crop_centre[rows] = c_u[inverse]
        n_pts[rows], short[rows] = n_u[inverse], short_u[inverse]
        for k in out:
            out[k][rows] = getattr(box, k)[inverse]
        moved_to = torch.where((n_u >= cfg.min_points)[:, None], box.centre, c_u)[inverse]
        moved = (moved_to != centre[rows]).any(dim=1)
        centre[rows] = moved_to
        rows = rows[moved]
    # The members of each row's last crop (the points its box was fitted to), cropped again once per distinct crop.
    u, inverse = _distinct_rows(crop_centre, anchor_row, torch.arange(R, device=device))
    sid, pid = crop(crop_centre[u], anchor_row[u])
    sid, pid = _expand_members(sid, pid, inverse)
    return AmodalBoxes(**out), n_pts, short, sid, pid


def _distinct_rows(centre: torch.Tensor, anchor: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The distinct (centre, anchor) pairs among ``rows`` (R,) of ``centre`` (N, 3) and ``anchor`` (N,): (U,) the
    first row of each, and (R,) which of them each of ``rows`` is."""
    key = torch.cat([centre[rows], anchor[rows, None].to(centre.dtype)], dim=1)
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1 if rows.numel() else 0,), rows.numel(), device=rows.device)
    first = first.scatter_reduce(0, inverse, torch.arange(rows.numel(), device=rows.device), reduce="amin")
    return rows[first], inverse


def _expand_members(sid: torch.Tensor, pid: torch.Tensor, inverse: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Membership pairs (E,) of U crops, sorted by crop, as pairs of R rows each holding crop ``inverse`` (R,) of
    them: (E',) row and point, sorted by row then point."""
    lengths = torch.bincount(sid, minlength=int(inverse.max()) + 1 if inverse.numel() else 0)
    row_len = lengths[inverse]
    total = int(row_len.sum())
    row = torch.repeat_interleave(torch.arange(inverse.numel(), device=sid.device), row_len, output_size=total)
    shift = (torch.cumsum(lengths, 0) - lengths)[inverse] - (torch.cumsum(row_len, 0) - row_len)
    return row, pid[torch.arange(total, device=sid.device) + torch.repeat_interleave(shift, row_len, output_size=total)]


@dataclass(frozen=True)
class _Draw:
    """Step 1, sampling: the P drawn pixels, their robust confidence and predicted centres (camera frame of t)."""

    index: torch.Tensor  # (P,) flat pixel index
    high: torch.Tensor  # (P,) bool, drawn from the high-confidence set
    robust: torch.Tensor  # (P,) robust confidence (keeps kappa's graph)
    centres_cam: torch.Tensor  # (P, 3)


@dataclass(frozen=True)
class _Tracked:
    """Step 2, crop and track: the cylinders of equation 1 at frame t, their members that moved with their set,
    and the boxes fitted to the tracked members for k = 0..K."""

    crops: Crops  # every member, sets s * A + a
    consistent: torch.Tensor  # (E,) bool, per member of ``crops``
    set_id: torch.Tensor  # the consistent members' sets and points
    point: torch.Tensor
    boxes: FittedBoxes  # (P * A) sets over K+1 frames


@dataclass
class _Targets:
    """The per-pixel outcome the steps after scoring refine: U+ / left out / held, and the box target."""

    positive: torch.Tensor  # (P,) bool U+
    ignore: torch.Tensor  # (P,) bool left out of the confidence loss
    held: torch.Tensor  # (P,) bool confidence target 1 without motion (static.confident)
    anchor: torch.Tensor  # (P,) chosen anchor (-1: U-)
    centre: torch.Tensor  # (P, 3) box target, camera frame of t
    dims: torch.Tensor  # (P, 3) length, height, width
    ry: torch.Tensor  # (P,)
    completed_by: torch.Tensor  # (P,) anchor the box was completed to (-1: none)
    static: torch.Tensor  # (P,) bool, box from frame t alone
    short_face: torch.Tensor  # (P,) bool, held crop with one short face (no box)
    static_row: torch.Tensor  # (E',) pixel row of each final static crop member
    static_point: torch.Tensor  # (E',) its row of the frame points

    @staticmethod
    def of(
        scores: Scores,
        ignore: torch.Tensor,
        held: torch.Tensor,
        centre: torch.Tensor,
        dims: torch.Tensor,
        ry: torch.Tensor,
        completed_by: torch.Tensor,
    ) -> _Targets:
        """The targets after scoring, the static pixels and the refit, before the static targets (copies: the
        static targets step updates them in place)."""
        empty = torch.zeros(0, dtype=torch.long, device=centre.device)
        return _Targets(
            positive=scores.positive.clone(),
            ignore=ignore,
            held=held,
            anchor=scores.anchor.clone(),
            centre=centre.clone(),
            dims=dims.clone(),
            ry=ry.clone(),
            completed_by=completed_by,
            static=torch.zeros_like(scores.positive),
            short_face=torch.zeros_like(scores.positive),
            static_row=empty,
            static_point=empty.clone(),
        )


def sample_step(
    centres_velo: torch.Tensor,
    kappa: torch.Tensor,
    T_cam_velo: torch.Tensor,
    cfg: PseudoGTConfig,
    dense: bool,
    generator: torch.Generator | None,
) -> _Draw:
    """Sampling (paper: "Sampling"): N/2 pixels above and below tau (every pixel when ``dense``), and the
    robust confidence of each, the mean of its ``cfg.sample.knn`` nearest predicted centres."""
    sample = sample_pixels(kappa, kappa.numel() if dense else cfg.sample.n_samples, cfg.sample.tau, generator)
    idx = sample.index
    robust = robust_confidence(kappa, centres_velo, idx, cfg.sample.knn)
    centres_cam = _transform(T_cam_velo, centres_velo[idx].detach().float())
    return _Draw(idx, sample.high, robust, centres_cam)


def crop_and_track_step(
    positions: torch.Tensor,
    centres_cam: torch.Tensor,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    grid: PointGrid | None = None,
) -> _Tracked:
    """Cropping and tracking (equation 1 and "Box Fitting"): one cylinder per anchor about each centre over the
    tracked points of frame t, the members whose track moved with the set (``cfg.fit.max_track_residual_m``), and a
    box fitted to them in each of the K+1 frames."""
    crops = crop_cylinders(positions[0], centres_cam, anchors, grid=grid)
    consistent = torch.ones_like(crops.set_id, dtype=torch.bool)
    if cfg.fit.max_track_residual_m is not None:
        consistent = consistent_members(
            positions, crops.set_id, crops.point, crops.n_sets, cfg.fit.max_track_residual_m
        )
    set_id, point = crops.set_id[consistent], crops.point[consistent]
    A = anchors.shape[0]
    boxes = fit_boxes(
        positions,
        set_id,
        point,
        crops.n_sets,
        centres_cam.repeat_interleave(A, dim=0),
        cfg.fit.yaw_pca,
        cfg.fit.box_centre,
    )
    return _Tracked(crops, consistent, set_id, point, boxes)


def score_step(tracked: _Tracked, anchors: torch.Tensor, cfg: PseudoGTConfig) -> Scores:
    """Scoring and selection (equations 3-5): moving, inconsistency and kappa per anchor, U+ / U- and the chosen
    anchor."""
    return score_boxes(
        tracked.boxes,
        anchors.shape[0],
        anchors.prod(dim=1),
        cfg.score.lambda_moving,
        cfg.score.lambda_inconsistency,
        cfg.score.eta,
        cfg.min_points,
        cfg.score.anchor_hold,
    )


def static_pixels_step(
    frame_points: torch.Tensor,
    labels: torch.Tensor | None,
    draw: _Draw,
    positive: torch.Tensor,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    grid: PointGrid | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Extension, static pixels (``cfg.static.ignore``, ``cfg.static.confident``): the U- pixels whose context crop
    of frame t looks like an object are left out of the confidence loss, or held at 1 when the network already
    finds them. Returns ``(ignore, held, like)``, (P,), (P,) and (P, A) bool."""
    P, A = positive.shape[0], anchors.shape[0]
    none = torch.zeros_like(positive)
    if not cfg.static.ignore:
        return none, none, torch.zeros(P, A, dtype=torch.bool, device=positive.device)
    # Frame t alone, every cropped point: a parked car's tracks are as noisy as the background's. Only U- pixels can
    # be left out or held, so only theirs are cropped (each crop is its own: the others' do not change it).
    neg = torch.nonzero(~positive, as_tuple=True)[0]
    ctx = crop_frame(frame_points, draw.centres_cam[neg], context_anchors(anchors, cfg), labels, grid)
    like = torch.zeros(P, A, dtype=torch.bool, device=positive.device)
    like[neg] = object_like(frame_points, ctx.set_id, ctx.point, ctx.n_sets, fit_lhw(anchors), cfg).view(-1, A)
    ignore = ~positive & like.any(dim=1)
    held = none
    if cfg.static.confident is not None:
        held = ignore & (draw.robust.detach() > cfg.static.confident)
        ignore = ignore & ~held
    return ignore, held, like


def crop_chosen(
    points: torch.Tensor,
    centres_cam: torch.Tensor,
    anchor_row: torch.Tensor,
    anchors: torch.Tensor,
    grid: PointGrid | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cylinder of each centre's own anchor alone (equation 1): (E,) pairs (row of ``centres_cam`` (R, 3), row of
    ``points`` (M, 3)), sorted by row then point, as the crop of every anchor restricted to ``anchor_row`` (R,) gives
    them; one crop whose candidates are each centre's own anchor's alone."""
    crops = crop_cylinders(points, centres_cam, anchors, grid=grid, anchor_of=anchor_row)
    return crops.set_id // anchors.shape[0], crops.point


def refit_step(
    positions: torch.Tensor,
    draw: _Draw,
    tracked: _Tracked,
    scores: Scores,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    grid: PointGrid | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Extension, target refit (``cfg.refit``, ``cfg.complete``): the scores judge the sets as the paper fits them;
    the box target of a chosen set is fitted again at frame t with the yaw of its motion, completed to its anchor's
    size, and re-cropped about the box ``cfg.complete.recentre`` times.

    Returns:
        ``(centre, dims, ry, completed_by)`` of every pixel (P rows; the U+ rows are the targets); without either
        extension the chosen anchor's box of frame t as fitted, and no completion.
    """
    P, A = draw.index.numel(), anchors.shape[0]
    device = positions.device
    boxes, pos = tracked.boxes, scores.positive
    chosen = scores.anchor.clamp(min=0)
    set_of = torch.arange(P, device=device) * A + chosen
    completed_by = torch.full((P,), -1, dtype=torch.long, device=device)
    if not (cfg.refit.target_yaw == "motion" or cfg.refit.amodal):
        return boxes.centre[set_of, 0], boxes.dims[set_of, 0], boxes.ry[set_of, 0], completed_by
    lwh = fit_lhw(anchors)
    frame_pts = positions[0]

    def yaw(fitted: FittedBoxes, rows: torch.Tensor) -> torch.Tensor:
        return (
            motion_yaw(fitted.centre[rows, 0], fitted.centre[rows, -1])
            if cfg.refit.target_yaw == "motion"
            else -fitted.ry[rows, 0]
        )

    def completing(rows: torch.Tensor) -> torch.Tensor | None:  # (R, 1, 3): each row's chosen anchor
        return lwh[chosen[rows]][:, None, :] if cfg.refit.amodal else None

    keep = (tracked.set_id % A) == chosen.index_select(0, tracked.set_id // A)
    refit = fit_amodal(
        frame_pts,
        tracked.set_id[keep] // A,
        tracked.point[keep],
        P,
        yaw(boxes, set_of),
        completing(torch.arange(P, device=device)),
        fit_margin=cfg.complete.margin,
        min_seen=cfg.complete.min_seen,
        window_y=crop_band_y(draw.centres_cam, anchors[chosen, 1]),
    )
    c0, d0, r0 = refit.centre.clone(), refit.dims.clone(), refit.ry.clone()
    comp = refit.completed_by.clone()
    # The motion yaw needs each set's mean at frames t and t+K only; other settings need the whole fit.
    means_only = cfg.refit.target_yaw == "motion" and cfg.fit.box_centre == "mean"
    # Each pass re-crops about the box just fitted: a crop off the object's centre cuts it, and its box is a part of
    # the object (module docstring of boxfit.fit_amodal). A box is a function of its crop's centre and anchor alone,
    # so a row whose centre did not move in a pass has reached its box, and rows sharing a centre and an anchor
    # (pixels on one object converge to one box) share one crop: each pass crops the moved, distinct rows only.
    rows = torch.nonzero(pos, as_tuple=True)[0]
    for _ in range(cfg.complete.recentre):
        if rows.numel() == 0:
            break
        u, inverse = _distinct_rows(c0, chosen, rows)
        sid, pid = crop_chosen(frame_pts, c0[u], chosen[u], anchors, grid)
        if cfg.fit.max_track_residual_m is not None:
            ok = consistent_members(positions, sid, pid, u.numel(), cfg.fit.max_track_residual_m)
            sid, pid = sid[ok], pid[ok]
        if means_only:
            ends, n_points = set_means(positions, sid, pid, u.numel(), [0, cfg.K])
            phi_u = motion_yaw(ends[:, 0], ends[:, 1])
        else:
            seq_boxes = fit_boxes(positions, sid, pid, u.numel(), c0[u], cfg.fit.yaw_pca, cfg.fit.box_centre)
            phi_u, n_points = yaw(seq_boxes, torch.arange(u.numel(), device=device)), seq_boxes.n_points
        re = fit_amodal(
            frame_pts,
            sid,
            pid,
            u.numel(),
            phi_u,
            completing(u),
            fit_margin=cfg.complete.margin,
            min_seen=cfg.complete.min_seen,
            window_y=crop_band_y(c0[u], anchors[chosen[u], 1]),
        )
        big = (n_points >= cfg.min_points)[inverse]  # a re-crop that lost the object keeps the box before
        moved = big & (re.centre[inverse] != c0[rows]).any(dim=1)
        done = rows[big]
        c0[done], d0[done], r0[done], comp[done] = (
            re.centre[inverse[big]],
            re.dims[inverse[big]],
            re.ry[inverse[big]],
            re.completed_by[inverse[big]],
        )
        rows = rows[moved]
    completed_by = torch.where((comp >= 0) & pos, chosen, -1)
    return c0, d0, r0, completed_by


def static_targets_step(
    frame_points: torch.Tensor,
    labels: torch.Tensor | None,
    draw: _Draw,
    targets: _Targets,
    like: torch.Tensor,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    grid: PointGrid | None = None,
) -> None:
    """Extension, static targets (``cfg.static.box``): each held pixel gets the box of frame t's points of the
    largest anchor its crop looks like (:func:`static_boxes`) and becomes U+ with that anchor; a crop showing one
    short face gets no box (it stays held). Updates ``targets`` in place."""
    held = targets.held
    if not (cfg.static.box and bool(held.any())):
        return
    h = torch.nonzero(held, as_tuple=True)[0]
    vol = fit_lhw(anchors).prod(dim=1)
    # The largest anchor the crop looks like, as the paper picks the largest of several surviving anchors.
    a_h = torch.argmax(torch.where(like[h], vol, -1.0), dim=1)
    box, n_pts, short, sid, pid = static_boxes(frame_points, draw.centres_cam[h], a_h, anchors, cfg, labels, grid)
    targets.static_row, targets.static_point = h[sid], pid
    targets.short_face[h] = short
    ok = (box.completed_by >= 0) & (n_pts >= cfg.min_points) & ~short
    hb = h[ok]
    targets.centre[hb], targets.dims[hb], targets.ry[hb] = box.centre[ok], box.dims[ok], box.ry[ok]
    targets.completed_by[hb] = a_h[ok]
    targets.anchor[hb] = a_h[ok]
    targets.positive[hb] = True
    targets.static[hb] = True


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
    *,
    points_t: torch.Tensor,
) -> tuple[PseudoGT, Trace | None]:
    """Pseudo-GT of one frame: the paper's steps (sample; crop and track; score and choose), then the extensions
    (static pixels; target refit; static targets), then the trace.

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
        points_t: (M', 3) every candidate point of frame t (tracked or not), camera frame of t: what the static
            extensions look at (nothing of them needs a track, and a parked car keeps few).
    """
    device = centres_velo.device
    if positions.shape[0] != cfg.K + 1:
        raise ValueError(f"positions hold {positions.shape[0] - 1} tracked frames, the config says K = {cfg.K}")
    frame_points = points_t.to(device=device, dtype=torch.float32)
    T_cam_velo = T_cam_velo.to(device=device, dtype=torch.float32)
    T_velo_cam = torch.linalg.inv(T_cam_velo)
    anchors = cfg.anchors(device)

    # The draw keeps kappa's graph (the robust confidence is what the loss compares); every step after it makes
    # targets, without autograd's bookkeeping (a tenth of a sampled frame's time).
    draw = sample_step(centres_velo, kappa, T_cam_velo, cfg, dense, generator)
    with torch.inference_mode():
        labels = point_clusters(frame_points, cfg.static.cluster_m) if cfg.static.cluster_m is not None else None
        # One grid per point set, searched by all of its crops (the frame's, the re-crops, the static ones): building
        # it is most of a small crop's cost, and over all the points it serves the dense mode's crops as fast as
        # one built over each crop's height band.
        tracked_grid = PointGrid.build(positions[0]) if positions.shape[1] else None
        frame_grid = PointGrid.build(frame_points) if frame_points.shape[0] else None
        tracked = crop_and_track_step(positions, draw.centres_cam, anchors, cfg, tracked_grid)
        scores = score_step(tracked, anchors, cfg)
        ignore, held, like = static_pixels_step(frame_points, labels, draw, scores.positive, anchors, cfg, frame_grid)
        centre, dims, ry, completed_by = refit_step(positions, draw, tracked, scores, anchors, cfg, tracked_grid)
        targets = _Targets.of(scores, ignore, held, centre, dims, ry, completed_by)
        static_targets_step(frame_points, labels, draw, targets, like, anchors, cfg, frame_grid)
        pos = targets.positive
        velo = fit_to_boxes_velo(targets.centre, targets.dims, targets.ry, T_velo_cam)
    # Normal tensors again (clones): the loss saves its targets for the backward, which inference tensors refuse.
    result = PseudoGT(
        pixel_index=draw.index,
        positive=pos.clone(),
        ignore=targets.ignore.clone(),
        centre_velo=velo[:, :3].clone(),
        dims_lwh=velo[:, 3:6].clone(),
        yaw_velo=velo[:, 6].clone(),
        kappa=(pos | held).float(),
        kappa_robust_pred=draw.robust,
        anchor=targets.anchor.clone(),
        static=targets.static.clone(),
    )
    if not with_trace:
        return result, None
    return result, _trace(
        draw,
        tracked,
        scores,
        targets,
        velo,
        kappa,
        centres_velo,
        positions,
        frame_points,
        anchors,
        cfg,
        dense,
        point_index,
        meta,
    )


def _trace(
    draw: _Draw,
    tracked: _Tracked,
    scores: Scores,
    targets: _Targets,
    velo: torch.Tensor,
    kappa: torch.Tensor,
    centres_velo: torch.Tensor,
    positions: torch.Tensor,
    frame_points: torch.Tensor,
    anchors: torch.Tensor,
    cfg: PseudoGTConfig,
    dense: bool,
    point_index: np.ndarray | None,
    meta: dict | None,
) -> Trace:
    """The trace of one frame (module docstring)."""
    P, A = draw.index.numel(), anchors.shape[0]
    boxes, pos = tracked.boxes, targets.positive
    u = torch.nonzero(pos, as_tuple=True)[0]
    n = lambda t: t.detach().cpu().numpy()  # noqa: E731
    arrays = {
        "pixel_index": n(draw.index),
        "pixel_high": n(draw.high),
        "kappa_raw": n(kappa.detach()[draw.index]),
        "kappa_robust": n(draw.robust),
        "centre_velo": n(centres_velo.detach()[draw.index]),
        "centre_cam": n(draw.centres_cam),
        "anchors_cam": n(anchors),
        "anchor_names": np.array(cfg.anchor_names),
        "point_index": np.asarray(point_index if point_index is not None else np.arange(positions.shape[1])),
        "positions": n(positions).astype(np.float32),
        "member_set": n(tracked.crops.set_id).astype(np.int32),
        "member_point": n(tracked.crops.point).astype(np.int32),
        "member_consistent": n(tracked.consistent),
        "box_cam": n(fit_to_boxes_cam(boxes.centre, boxes.dims, boxes.ry)).reshape(P, A, -1, 7),
        "n_points": n(boxes.n_points).reshape(P, A),
        "moving": n(scores.moving),
        "inconsistency": n(scores.inconsistency),
        "kappa": n(scores.kappa),
        "chosen_anchor": n(targets.anchor),
        "completed_by": n(targets.completed_by),
        "positive": n(pos),
        "ignored": n(targets.ignore),
        "held": n(targets.held),
        "short_face": n(targets.short_face),
        "pgt_pixel": n(u),
        "pgt_boxes_cam": n(fit_to_boxes_cam(targets.centre[u], targets.dims[u], targets.ry[u])),
        "pgt_boxes_velo": n(velo[u]),
        "frame_points": n(frame_points).astype(np.float32),
        "static_member_row": n(targets.static_row).astype(np.int32),
        "static_member_point": n(targets.static_point).astype(np.int32),
    }
    info = {"mode": "dense" if dense else "sampled", "K": cfg.K, "config": dataclasses.asdict(cfg), **(meta or {})}
    return Trace(arrays, info)
