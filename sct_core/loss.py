"""The training loss (paper ``../shared/paper/sct_paper.tex``, "Loss Formulation").

For the sampled pixels ``U = U+ ∪ U-`` of a frame (section "Sampling"; ``U+``: those with a pseudo-ground-truth box)
the paper's loss is

    L = sum_{u in U+} [ BL1(c~_u, c_u) + BL1(d~_u, d_u) + BL1(r~_u, r_u) + ||kappa~_u - kappa_u|| ]
      + sum_{u in U-} ||kappa~_u - kappa_u||,

with ``BL1`` the balanced L1 loss of Libra R-CNN (Pang et al., CVPR 2019), summed over the components of a vector.

Inputs (:func:`sct_loss`), gathered at the ``P`` sampled pixels (of one frame or a batch) by :func:`gather_pixels`:

- ``pred``: ``centre`` (P, 3) velo-frame box centre (pillar centre + predicted offset), ``dims`` (P, 3) (l, w, h),
  ``yaw`` (P,) rad, ``kappa`` (P,) in [0, 1]; as decoded by ``sct_core.model.decode``.
- ``target``: the same keys; the pseudo-ground truth (velo frame). Box values of ``U-`` pixels are never read
  (they may be NaN); ``kappa`` is read for every pixel.
- ``positive``: (P,) bool, ``True`` for ``U+``.

Choices that the paper leaves open, and what this module does:

- **Normalisation.** The paper sums over pixels (``normalise="sum"``). The default ``"mean_per_pixel"`` divides
  every term by the number of sampled pixels ``P = |U+| + |U-|`` (1 when ``P = 0``), so the loss scale, and hence
  the learning rate, does not depend on ``N`` or the batch size. Per pixel, the terms keep the paper's relative
  weights.
- **Confidence term.** ``||.||_2`` of a scalar is read as the L2 (squared-error) loss ``(kappa~ - kappa)^2``, smooth
  at 0 (``kappa_loss="squared"``, default); ``kappa_loss="abs"`` gives the literal norm ``|kappa~ - kappa|``.
- **Yaw.** The pseudo-ground-truth yaw comes from PCA (``r = arctan(e_z / e_x)``), whose first eigenvector has no
  sign: the yaw is defined modulo pi, and already lives in (-pi/2, pi/2). A box is also unchanged by a half turn
  (it is symmetric under ``yaw -> yaw + pi``). So the yaw term is ``BL1`` of the difference wrapped to
  ``[-pi/2, pi/2)``: predictions 1.5 and -1.6 rad (about pi apart) are nearly the same box and cost little. The
  gradient is that of the plain difference (the wrap is piecewise a constant shift).

- **Offsets of U- pixels.** The paper supervises box values on U+ only, so nothing holds the centres of the other
  pixels, and the network's shared weights carry them wherever the U+ targets pull: on synthetic 0000-0009 the
  mean offset reached (3.4, 2.5, -3.4) m within one epoch, the crops (+-0.8 m about the predicted height for a car)
  then held no points, no pixel became U+ again and the confidence map collapsed. When ``pred`` has an ``offset``
  (P, 3) entry, ``offset_prior`` times the BL1 of the U- offsets towards 0 keeps every pixel without evidence
  centred on its own pillar (the paper's footnote on the offset asks exactly that of the start of training).

- **Confidence targets** (:func:`iou_kappa_target`, ``LossWeights.kappa_target``): the training loop replaces the
  pseudo-GT's target of 1 at U+ pixels by the BEV IoU of the predicted box with the pseudo-GT box, so that the
  confidence says how good the pixel's box is, not only that its crop caught an object.
- **Box targets on the footprint** (:func:`footprint_pixels`, :func:`footprint_box_loss`,
  ``LossWeights.footprint``): every output pixel inside a U+ pseudo-GT box's BEV footprint regresses that box too,
  each box weighing 1 over its pixels; the training loop adds the term, normalised like the others.

Everything is NaN-free for ``P = 0`` or no positives: empty sums are 0, still connected to ``pred`` so that
``.backward()`` works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from sct_core.geometry import bev_intersection_area_pairs

__all__ = [
    "BalancedL1Loss",
    "LossWeights",
    "SCTLoss",
    "balanced_l1_loss",
    "footprint_box_loss",
    "footprint_pixels",
    "gather_pixels",
    "iou_kappa_target",
    "sct_loss",
    "wrap_half_turn",
]

Reduction = Literal["none", "mean", "sum"]
Normalise = Literal["sum", "mean_per_pixel"]
KappaLoss = Literal["squared", "abs"]
KappaTarget = Literal["one", "iou"]


# ----------------------------------------------------------------------------------------------------------------
# Balanced L1


def _check_bl1_params(alpha: float, gamma: float, beta: float) -> None:
    if not (alpha > 0 and gamma > 0 and beta > 0):
        raise ValueError(f"balanced L1 needs alpha, gamma, beta > 0, got {alpha=}, {gamma=}, {beta=}")


def _balanced_l1_of_diff(diff: Tensor, alpha: float, gamma: float, beta: float) -> Tensor:
    """Element-wise balanced L1 of a difference ``x`` (see :func:`balanced_l1_loss`)."""
    x = diff.abs()
    b = math.exp(gamma / alpha) - 1.0
    inner = alpha / b * (b * x + 1.0) * torch.log1p(b * x / beta) - alpha * x
    outer = gamma * x + (gamma / b - alpha * beta)
    # Both branches are finite for every x >= 0, so torch.where's gradient has no NaN from the unused branch.
    # The inner branch is a difference of two nearly equal terms near 0; rounding can make it -1e-86 there.
    return torch.where(x < beta, inner, outer).clamp(min=0.0)


def _reduce(loss: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        # An empty mean is 0 (not NaN), still connected to the inputs.
        return loss.sum() / max(loss.numel(), 1)
    raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}")


def balanced_l1_loss(
    pred: Tensor,
    target: Tensor,
    alpha: float = 0.5,
    gamma: float = 1.5,
    beta: float = 1.0,
    reduction: Reduction = "none",
) -> Tensor:
    """Balanced L1 loss of Libra R-CNN (Pang et al. 2019), element-wise then reduced.

    With ``x = pred - target`` and ``b = exp(gamma / alpha) - 1`` (so that ``alpha * ln(b + 1) = gamma``)::

        L(x) = alpha / b * (b |x| + 1) * ln(b |x| / beta + 1) - alpha |x|     if |x| < beta
        L(x) = gamma |x| + gamma / b - alpha * beta                            otherwise

    exactly as mmdetection's ``balanced_l1_loss`` (which generalises the paper's ``beta = 1`` form with the
    ``/ beta`` inside the log). ``L(0) = 0``; ``L`` is continuous at ``|x| = beta`` for every ``beta`` (both
    branches give ``gamma beta + gamma / b - alpha beta``). For ``beta = 1`` (the default, the paper's form) the
    gradient is ``dL/d|x| = alpha ln(b |x| + 1)`` inside, reaching ``gamma`` at ``|x| = 1`` where it meets the
    outer slope, so ``L`` is C^1; for other ``beta`` mmdetection's form is continuous but its slope jumps at beta.

    Args:
        pred, target: tensors of the same shape.
        alpha: gradient-promotion factor of small errors (0.5).
        gamma: slope of the linear part, the upper bound of the gradient (1.5).
        beta: the switch point (1.0).
        reduction: ``"none"`` (element-wise, same shape), ``"mean"`` (0 for empty inputs) or ``"sum"``.

    Returns:
        The loss tensor (same shape for ``"none"``, else a scalar), in the promoted dtype of the inputs.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    _check_bl1_params(alpha, gamma, beta)
    return _reduce(_balanced_l1_of_diff(pred - target, alpha, gamma, beta), reduction)


class BalancedL1Loss(nn.Module):
    """Module form of :func:`balanced_l1_loss` (same arguments, fixed at construction)."""

    def __init__(self, alpha: float = 0.5, gamma: float = 1.5, beta: float = 1.0, reduction: Reduction = "mean"):
        super().__init__()
        _check_bl1_params(alpha, gamma, beta)
        _reduce(torch.zeros(0), reduction)  # validate early
        self.alpha, self.gamma, self.beta, self.reduction = alpha, gamma, beta, reduction

    def forward(self, pred: Tensor, target: Tensor) -> Tensor:
        return balanced_l1_loss(pred, target, self.alpha, self.gamma, self.beta, self.reduction)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, gamma={self.gamma}, beta={self.beta}, reduction={self.reduction!r}"


# ----------------------------------------------------------------------------------------------------------------
# The SCT loss


def wrap_half_turn(angle_rad: Tensor) -> Tensor:
    """``angle`` wrapped to ``[-pi/2, pi/2)`` (angles modulo pi); gradient 1 almost everywhere."""
    return angle_rad - math.pi * torch.floor((angle_rad + math.pi / 2) / math.pi)


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms of :func:`sct_loss` (all 1 in the paper)."""

    centre: float = 1.0
    """Weight of the BL1 on the box centre (3 values) over U+."""

    dims: float = 1.0
    """Weight of the BL1 on the box dimensions (l, w, h) over U+."""

    yaw: float = 1.0
    """Weight of the BL1 on the half-turn-wrapped yaw difference over U+."""

    kappa: float = 1.0
    """Weight of the confidence term, on U+ and U- alike."""

    static_box: float = 1.0
    """Weight of the three box terms at the U+ pixels whose box comes from frame t alone, and of those boxes'
    footprint terms (``box_weight`` of :func:`sct_loss` and :func:`footprint_box_loss`;
    :attr:`sct_core.pseudo_gt.PseudoGTConfig.static.box`); the moving ones keep weight 1. Not in the paper."""

    offset_prior: float = 0.02
    """Weight of the BL1 pulling the centre offsets of U- pixels to 0 (their own pillar), so pixels without a box
    stay put (module docstring); 0: off. Not in the paper."""

    footprint: float = 1.0
    """Weight of the box terms at every output pixel inside the BEV footprint of a U+ pixel's pseudo-GT box
    (:func:`footprint_box_loss`; a box's pixels share a weight of 1), so every pixel on an object learns its box,
    as CenterNet regresses. 0: the paper's loss, at the drawn pixels only."""

    kappa_target: KappaTarget = "iou"
    """Confidence target of a U+ pixel: ``"iou"``, the BEV IoU of its predicted box with its pseudo-GT box
    (:func:`iou_kappa_target`), so a box beside an object scores what it is worth, as IoU-aware detectors train;
    ``"one"``: 1, the paper."""


PRED_KEYS = {"centre": 3, "dims": 3, "yaw": 0, "kappa": 0}
"""Keys of the ``pred`` / ``target`` dicts of :func:`sct_loss` and their trailing size (0: a (P,) vector)."""


def _check_inputs(pred: dict[str, Tensor], target: dict[str, Tensor], positive: Tensor) -> int:
    if positive.ndim != 1 or positive.dtype != torch.bool:
        raise ValueError(f"positive must be a (P,) bool tensor, got {positive.dtype} {tuple(positive.shape)}")
    n = positive.shape[0]
    for name, d in (("pred", pred), ("target", target)):
        for key, size in PRED_KEYS.items():
            if key not in d:
                raise KeyError(f"{name} lacks {key!r} (needs {sorted(PRED_KEYS)})")
            want = (n, size) if size else (n,)
            if tuple(d[key].shape) != want:
                raise ValueError(f"{name}[{key!r}] must have shape {want}, got {tuple(d[key].shape)}")
    return n


def sct_loss(
    pred: dict[str, Tensor],
    target: dict[str, Tensor],
    positive: Tensor,
    weights: LossWeights | None = None,
    normalise: Normalise = "mean_per_pixel",
    *,
    ignore: Tensor | None = None,
    box_weight: Tensor | None = None,
    kappa_loss: KappaLoss = "squared",
    alpha: float = 0.5,
    gamma: float = 1.5,
    beta: float = 1.0,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's loss over the sampled pixels of one frame or a batch (module docstring).

    Args:
        pred: ``centre`` (P, 3), ``dims`` (P, 3), ``yaw`` (P,), ``kappa`` (P,): predictions at the sampled pixels
            (:func:`gather_pixels`).
        target: the same keys: pseudo-ground truth. Only ``kappa`` is read for ``U-`` pixels.
        positive: (P,) bool, ``U+`` membership.
        weights: term weights (default all 1).
        normalise: ``"sum"`` (the paper) or ``"mean_per_pixel"`` (every term divided by ``max(P, 1)``).
        ignore: (P,) bool, ``U-`` pixels whose confidence is not supervised
            (:attr:`sct_core.pseudo_gt.PseudoGTConfig.static.ignore`); ignored where ``positive``. None: none.
        box_weight: (P,) float, a factor on each U+ pixel's box terms (read where ``positive``; for instance
            :attr:`LossWeights.static_box` at static boxes). None: 1 everywhere.
        kappa_loss: ``"squared"`` ``(kappa~ - kappa)^2`` (default) or ``"abs"`` ``|kappa~ - kappa|``.
        alpha, gamma, beta: the balanced L1's parameters.

    Returns:
        ``(total, parts)``: ``total`` a scalar, ``sum_k weight_k * parts[k]`` over the loss terms; ``parts``:
        ``centre``, ``dims``, ``yaw`` (BL1 sums over U+, components summed), ``kappa_pos`` (confidence term over
        U+), ``kappa_neg`` (over U-), ``offset_prior`` (BL1 of the U- offsets, 0 without ``pred['offset']``),
        each unweighted and normalised like ``total``; ``n_pos``, ``n_neg``, ``n_ignored`` (int64 counts; ``n_neg``
        includes the ignored pixels). Loss parts are float32 or the inputs' dtype if wider.
    """
    weights = weights if weights is not None else LossWeights()
    if normalise not in ("sum", "mean_per_pixel"):
        raise ValueError(f"normalise must be 'sum' or 'mean_per_pixel', got {normalise!r}")
    if kappa_loss not in ("squared", "abs"):
        raise ValueError(f"kappa_loss must be 'squared' or 'abs', got {kappa_loss!r}")
    _check_bl1_params(alpha, gamma, beta)
    n = _check_inputs(pred, target, positive)
    positive = positive.to(pred["kappa"].device)
    negative = ~positive
    if ignore is not None:
        if tuple(ignore.shape) != (n,):
            raise ValueError(f"ignore must have shape ({n},), got {tuple(ignore.shape)}")
        ignore = ignore.to(positive.device, torch.bool) & negative
    else:
        ignore = torch.zeros_like(negative)
    dtype = torch.promote_types(pred["kappa"].dtype, torch.float32)
    if box_weight is not None:
        if tuple(box_weight.shape) != (n,):
            raise ValueError(f"box_weight must have shape ({n},), got {tuple(box_weight.shape)}")
        w_pos = box_weight.to(positive.device, dtype)[positive]
    else:
        w_pos = None

    def bl1_sum(diff: Tensor) -> Tensor:
        return _balanced_l1_of_diff(diff.to(dtype), alpha, gamma, beta).sum()

    def box_sum(diff: Tensor) -> Tensor:  # (U,) or (U, 3) differences at U+ -> weighted sum
        if w_pos is None:
            return bl1_sum(diff)
        per = _balanced_l1_of_diff(diff.to(dtype), alpha, gamma, beta)
        return ((per.sum(-1) if per.ndim == 2 else per) * w_pos).sum()

    # Boolean indexing (not multiplying by the mask): U- targets may be NaN and must not reach the graph.
    centre = box_sum(pred["centre"][positive] - target["centre"][positive])
    dims = box_sum(pred["dims"][positive] - target["dims"][positive])
    yaw = box_sum(wrap_half_turn(pred["yaw"][positive] - target["yaw"][positive]))
    dk = (pred["kappa"] - target["kappa"]).to(dtype)  # (P,)
    dk = dk.square() if kappa_loss == "squared" else dk.abs()
    kappa_pos, kappa_neg = dk[positive].sum(), dk[negative & ~ignore].sum()
    offset_prior = bl1_sum(pred["offset"][negative]) if "offset" in pred else dk.sum() * 0.0

    scale = 1.0 / max(n, 1) if normalise == "mean_per_pixel" else 1.0
    parts = {
        "centre": centre * scale,
        "dims": dims * scale,
        "yaw": yaw * scale,
        "kappa_pos": kappa_pos * scale,
        "kappa_neg": kappa_neg * scale,
        "offset_prior": offset_prior * scale,
    }
    total = (
        weights.centre * parts["centre"]
        + weights.dims * parts["dims"]
        + weights.yaw * parts["yaw"]
        + weights.kappa * (parts["kappa_pos"] + parts["kappa_neg"])
        + weights.offset_prior * parts["offset_prior"]
    )
    n_pos = positive.sum()
    parts["n_pos"] = n_pos
    parts["n_neg"] = n - n_pos
    parts["n_ignored"] = ignore.sum()
    return total, parts


class SCTLoss(nn.Module):
    """Module form of :func:`sct_loss` (weights, normalisation and BL1 parameters fixed at construction)."""

    def __init__(
        self,
        weights: LossWeights | None = None,
        normalise: Normalise = "mean_per_pixel",
        kappa_loss: KappaLoss = "squared",
        alpha: float = 0.5,
        gamma: float = 1.5,
        beta: float = 1.0,
    ) -> None:
        super().__init__()
        if normalise not in ("sum", "mean_per_pixel"):
            raise ValueError(f"normalise must be 'sum' or 'mean_per_pixel', got {normalise!r}")
        if kappa_loss not in ("squared", "abs"):
            raise ValueError(f"kappa_loss must be 'squared' or 'abs', got {kappa_loss!r}")
        _check_bl1_params(alpha, gamma, beta)
        self.weights = weights if weights is not None else LossWeights()
        self.normalise, self.kappa_loss = normalise, kappa_loss
        self.alpha, self.gamma, self.beta = alpha, gamma, beta

    def forward(
        self, pred: dict[str, Tensor], target: dict[str, Tensor], positive: Tensor, ignore: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        return sct_loss(
            pred,
            target,
            positive,
            self.weights,
            self.normalise,
            ignore=ignore,
            kappa_loss=self.kappa_loss,
            alpha=self.alpha,
            gamma=self.gamma,
            beta=self.beta,
        )


# ----------------------------------------------------------------------------------------------------------------
# Picking predictions at the sampled pixels


def footprint_pixels(boxes_velo: Tensor, pillars_velo: Tensor) -> tuple[Tensor, Tensor]:
    """Output pixels inside each box's BEV footprint (LossWeights.footprint).

    Args:
        boxes_velo: (U, 7) boxes ``x, y, z, l, w, h, yaw`` (velo frame).
        pillars_velo: (h, w, 3) pillar centres of the output grid (velo frame, :func:`sct_core.model.decode`'s).

    Returns:
        ``(box, pixel)``: (E,) int64 pairs, box index and row-major pixel index, sorted by box.
    """
    xy = pillars_velo.reshape(-1, 3)[:, :2].to(boxes_velo.device, torch.float32)  # (hw, 2)
    b = boxes_velo.detach().to(torch.float32)
    d = xy[None, :, :] - b[:, None, :2]  # (U, hw, 2)
    c, s = torch.cos(b[:, 6])[:, None], torch.sin(b[:, 6])[:, None]
    along, across = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    inside = (along.abs() <= b[:, 3:4] / 2) & (across.abs() <= b[:, 4:5] / 2)
    box, pixel = torch.nonzero(inside, as_tuple=True)
    return box, pixel


def footprint_box_loss(
    pred: dict[str, Tensor],
    target: dict[str, Tensor],
    box: Tensor,
    box_weight: Tensor | None = None,
    alpha: float = 0.5,
    gamma: float = 1.5,
    beta: float = 1.0,
) -> Tensor:
    """Sum of the three box BL1s over footprint pairs (LossWeights.footprint), each box's pairs weighted 1 / its
    pair count (a box weighs 1 however large), times the box's ``box_weight``.

    Args:
        pred: ``centre`` (E, 3), ``dims`` (E, 3), ``yaw`` (E,) at the pairs' pixels (:func:`gather_pixels`).
        target: the same keys, each pair's box (velo frame).
        box: (E,) the pairs' box index (:func:`footprint_pixels`).
        box_weight: (U,) a factor per box (as :func:`sct_loss`'s, e.g. LossWeights.static_box), or None: 1.
    """
    if box.numel() == 0:
        return pred["centre"].sum() * 0.0
    _check_bl1_params(alpha, gamma, beta)
    w = 1.0 / torch.bincount(box).to(pred["centre"].dtype)[box]  # (E,)
    if box_weight is not None:
        w = w * box_weight.to(w)[box]

    def bl1(diff: Tensor) -> Tensor:
        per = _balanced_l1_of_diff(diff.float(), alpha, gamma, beta)
        return per.sum(-1) if per.ndim == 2 else per

    per_pair = (
        bl1(pred["centre"] - target["centre"])
        + bl1(pred["dims"] - target["dims"])
        + bl1(wrap_half_turn(pred["yaw"] - target["yaw"]))
    )
    return (per_pair * w).sum()


def iou_kappa_target(pred: dict[str, Tensor], target: dict[str, Tensor], positive: Tensor) -> Tensor:
    """(P,) confidence targets of :attr:`LossWeights.kappa_target` ``"iou"``: at U+ pixels the BEV IoU (velo x-y
    plane, rotated) of the predicted box (``pred`` ``centre``, ``dims`` (l, w, h), ``yaw``) with the pseudo-GT box
    (``target``, same keys, velo frame), elsewhere ``target["kappa"]``. No gradient flows through the IoU."""
    kappa = target["kappa"].detach().clone()
    rows = torch.nonzero(positive.to(kappa.device), as_tuple=True)[0]
    if rows.numel() == 0:
        return kappa

    def rects(d: dict[str, Tensor]) -> np.ndarray:  # (U, 5) x, y, l, w, yaw
        c, dims, yaw = (d[k].detach()[rows].double().cpu() for k in ("centre", "dims", "yaw"))
        return torch.cat([c[:, :2], dims[:, :2].clamp(min=0), yaw[:, None]], dim=1).numpy()

    ra, rb = rects(pred), rects(target)
    inter = bev_intersection_area_pairs(ra, rb)
    union = ra[:, 2] * ra[:, 3] + rb[:, 2] * rb[:, 3] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    kappa[rows] = torch.from_numpy(iou).to(kappa)
    return kappa


def gather_pixels(
    out: Tensor, decoded: dict[str, Tensor], batch_idx: Tensor, rows: Tensor, cols: Tensor
) -> dict[str, Tensor]:
    """Predictions at the sampled output pixels, in the form :func:`sct_loss` consumes.

    It lives here, beside the loss, because it defines the loss's input (the model only produces images, and the
    sampler only chooses pixels).

    Args:
        out: (B, 8, h, w) raw output of ``sct_core.model.SCTNet``.
        decoded: ``sct_core.model.decode(out, ...)``: ``centre_velo`` (B, h, w, 3), ``dims_lwh`` (B, h, w, 3),
            ``yaw`` (B, h, w), ``kappa`` (B, h, w).
        batch_idx, rows, cols: (P,) integer indices of the sampled pixels (frame in the batch, output row, column).

    Returns:
        ``centre`` (P, 3), ``dims`` (P, 3), ``yaw`` (P,), ``kappa`` (P,) (float32, from ``decoded``) and ``raw``
        (P, 8) (the raw channels, e.g. for a logit-space confidence loss), ``offset`` (P, 3) when ``decoded``
        has one; all differentiable w.r.t. ``out``.
    """
    if out.ndim != 4:
        raise ValueError(f"out must be (B, C, h, w), got {tuple(out.shape)}")
    if not (batch_idx.shape == rows.shape == cols.shape and batch_idx.ndim == 1):
        raise ValueError(
            f"batch_idx, rows, cols must be (P,) alike, got {tuple(batch_idx.shape)}, {tuple(rows.shape)}, "
            f"{tuple(cols.shape)}"
        )
    for name, idx in (("batch_idx", batch_idx), ("rows", rows), ("cols", cols)):
        if idx.dtype.is_floating_point or idx.dtype == torch.bool:
            raise ValueError(f"{name} must be an integer tensor, got {idx.dtype}")
    b, r, c = (t.to(device=out.device, dtype=torch.long) for t in (batch_idx, rows, cols))
    picked = {
        "centre": decoded["centre_velo"][b, r, c],  # (P, 3)
        "dims": decoded["dims_lwh"][b, r, c],  # (P, 3)
        "yaw": decoded["yaw"][b, r, c],  # (P,)
        "kappa": decoded["kappa"][b, r, c],  # (P,)
        "raw": out.permute(0, 2, 3, 1)[b, r, c],  # (P, 8)
    }
    if "offset" in decoded:
        picked["offset"] = decoded["offset"][b, r, c]  # (P, 3)
    return picked
