"""Scoring box sequences and choosing the anchor (paper: "Box Fitting and Selection", equations 3-5).

    moving        = sum_k ||c^(k) - c^(k-1)||_2                      (distance travelled over the K+1 frames)
    inconsistency = sum_k ||d^(k) - d^(0)||_2                        (change of shape from the first box)
    kappa         = lambda_1 * moving - lambda_2 * inconsistency,    lambda_1 = 0.4, lambda_2 = 0.15

Anchors with kappa < eta = 0.08 are discarded; a pixel with at least one surviving anchor joins U+ with the
survivor of largest anchor volume, the others join U-. Sets with fewer than ``min_points`` points are not
candidates (a one-point "box" has no shape to be consistent about; docs/method.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sct_core.boxfit import FittedBoxes


@dataclass(frozen=True)
class Scores:
    """Per pixel and anchor (S, A): ``moving``, ``inconsistency``, ``kappa`` (-inf where not a candidate),
    ``candidate`` bool; per pixel (S,): ``anchor`` chosen (-1: none) and ``positive`` (U+)."""

    moving: torch.Tensor
    inconsistency: torch.Tensor
    kappa: torch.Tensor
    candidate: torch.Tensor
    anchor: torch.Tensor
    positive: torch.Tensor


def score_boxes(
    boxes: FittedBoxes,
    n_anchors: int,
    anchor_volume: torch.Tensor,
    lambda_moving: float = 0.4,
    lambda_inconsistency: float = 0.15,
    eta: float = 0.08,
    min_points: int = 5,
    hold_share: float | None = None,
) -> Scores:
    """Equations 3-5 and the anchor choice, for S pixels x A anchors (set index ``s * A + a``).

    Args:
        boxes: fitted boxes of the S * A sets over K+1 frames.
        n_anchors: A.
        anchor_volume: (A,) a_x * a_y * a_z of each anchor (the tie-break among survivors).
        lambda_moving, lambda_inconsistency, eta: the paper's weights and threshold.
        min_points: smallest set that can be a candidate.
        hold_share: None picks the largest survivor, as the paper does; a share picks the smallest survivor whose
            set holds at least that share of the largest survivor's points (a cyclist's Cyclist crop holds all of
            it, a car fragment's does not hold the car).
    """
    c = boxes.centre.view(-1, n_anchors, *boxes.centre.shape[1:])  # (S, A, K+1, 3)
    d = boxes.dims.view(-1, n_anchors, *boxes.dims.shape[1:])
    moving = torch.linalg.norm(c[:, :, 1:] - c[:, :, :-1], dim=-1).sum(dim=-1)
    inconsistency = torch.linalg.norm(d[:, :, 1:] - d[:, :, :1], dim=-1).sum(dim=-1)
    candidate = boxes.n_points.view(-1, n_anchors) >= min_points
    kappa = lambda_moving * moving - lambda_inconsistency * inconsistency
    kappa = torch.where(candidate, kappa, torch.full_like(kappa, -torch.inf))
    survive = kappa >= eta
    vol = anchor_volume.to(kappa.device, kappa.dtype)
    ranked = torch.where(survive, vol[None, :].expand_as(kappa), torch.full_like(kappa, -1.0))
    best = torch.argmax(ranked, dim=1)
    positive = survive.any(dim=1)
    if hold_share is not None:
        n = boxes.n_points.view(-1, n_anchors).to(kappa.dtype)
        holds = survive & (n >= hold_share * n.gather(1, best[:, None]))
        best = torch.argmin(torch.where(holds, vol[None, :].expand_as(kappa), torch.full_like(kappa, torch.inf)), dim=1)
    anchor = torch.where(positive, best, torch.full_like(best, -1))
    return Scores(
        moving=moving, inconsistency=inconsistency, kappa=kappa, candidate=candidate, anchor=anchor, positive=positive
    )
