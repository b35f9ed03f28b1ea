"""The size anchors of the paper (Overview footnote), defined once, and their two views.

The paper gives each anchor as a = (a_x, a_y, a_z) on rectified camera axes (x right, y down, z forward), metres:

    Pedestrian  (0.45, 1.70, 0.27)
    Cyclist     (0.54, 1.90, 1.75)
    Car         (1.88, 1.63, 4.58)

:data:`ANCHORS_CAM` holds them in that order and on those axes; every other form is computed from it:

- :func:`model_lwh`: the network's view, velo ``(l, w, h)`` = ``(a_z, a_x, a_y)``, the box of yaw 0 seen from the
  camera (length forward, width across, height up), the order of the velo box layout of :mod:`sct_core.geometry`.
  ``ModelConfig.anchor_dims_lwh`` stores it; its per-axis geometric mean is the reference size of the box head.
- :func:`fit_lhw`: the box fit's view, ``(length, height, width)`` with the length the longer horizontal side,
  the dims order of :mod:`sct_core.boxfit` (the paper's d_x, d_y, d_z about the principal axis), by which a fitted
  box is compared with and completed to its anchor.

The crop of equation 1 uses a's height and horizontal diagonal only, so it does not depend on which horizontal side
is called the length. ``PseudoGTConfig.anchors_cam`` and ``ModelConfig.anchor_dims_lwh`` carry the anchors in a
run's config (a model file must load without the pseudo-GT's settings); ``ExperimentConfig`` checks that they are
one set (:func:`model_lwh` of the one is the other).
"""

from __future__ import annotations

import torch

ANCHOR_NAMES: tuple[str, ...] = ("Pedestrian", "Cyclist", "Car")
"""KITTI type of each anchor, in the order of :data:`ANCHORS_CAM`."""

ANCHORS_CAM: tuple[tuple[float, float, float], ...] = ((0.45, 1.70, 0.27), (0.54, 1.90, 1.75), (1.88, 1.63, 4.58))
"""The paper's anchors (a_x, a_y, a_z) in metres, rectified camera axes."""

Triples = tuple[tuple[float, float, float], ...]


def model_lwh(anchors_cam: Triples) -> Triples:
    """Camera-axes anchors (A x (a_x, a_y, a_z)) -> the model's velo (l, w, h) = (a_z, a_x, a_y)."""
    return tuple((float(a_z), float(a_x), float(a_y)) for a_x, a_y, a_z in anchors_cam)


def cam_from_model_lwh(anchors_lwh: Triples) -> Triples:
    """The model's velo (l, w, h) anchors -> camera axes (a_x, a_y, a_z) = (w, h, l): the inverse of
    :func:`model_lwh`."""
    return tuple((float(w), float(h), float(l)) for l, w, h in anchors_lwh)


def fit_lhw(anchors_cam: torch.Tensor) -> torch.Tensor:
    """(A, 3) anchors (a_x, a_y, a_z), camera axes -> (A, 3) (length, height, width) of :mod:`sct_core.boxfit`,
    the length the longer horizontal side."""
    horizontal = anchors_cam[:, [0, 2]]
    return torch.stack([horizontal.amax(1), anchors_cam[:, 1], horizontal.amin(1)], dim=-1)


def names_for(n_anchors: int) -> tuple[str, ...]:
    """The KITTI types of ``n_anchors`` anchors: the paper's names for its three, else ``Anchor0``, ``Anchor1`` ..."""
    return ANCHOR_NAMES if n_anchors == len(ANCHOR_NAMES) else tuple(f"Anchor{i}" for i in range(n_anchors))
