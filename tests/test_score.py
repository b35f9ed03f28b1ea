"""sct_core.score: the scores of equations 3-5 and the anchor choice, for sets whose motion is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sct_core.boxfit import fit_boxes
from sct_core.score import score_boxes

from .scenes import ANCHORS, box_surface_points


def test_scores_of_a_moving_rigid_set_and_a_static_one() -> None:
    rng = np.random.default_rng(3)
    car = box_surface_points(np.array([0.0, 1.0, 10.0]), np.array([4.2, 1.5, 1.8]), 0.0, 500, rng)
    wall = box_surface_points(np.array([6.0, 0.0, 10.0]), np.array([0.2, 3.0, 4.0]), 0.0, 500, rng)
    K = 3
    frames = [np.concatenate([car + [0.0, 0.0, 1.0 * k], wall]) for k in range(K + 1)]
    pos = torch.tensor(np.stack(frames), dtype=torch.float32)
    # pixel 0 x 3 anchors holds the car, pixel 1 x 3 anchors the wall (sets s * 3 + a)
    set_id = torch.cat([torch.full((500,), a) for a in range(3)] + [torch.full((500,), 3 + a) for a in range(3)])
    point = torch.cat([torch.arange(500)] * 3 + [torch.arange(500, 1000)] * 3)
    boxes = fit_boxes(pos, set_id, point, 6, torch.zeros(6, 3))
    sc = score_boxes(boxes, 3, ANCHORS.prod(dim=1))
    assert sc.moving[0].tolist() == pytest.approx([3.0] * 3, abs=1e-4)
    assert sc.inconsistency[0].tolist() == pytest.approx([0.0] * 3, abs=1e-4)
    assert sc.kappa[0].tolist() == pytest.approx([1.2] * 3, abs=1e-4)
    assert sc.positive.tolist() == [True, False] and sc.anchor.tolist() == [2, -1]  # the largest anchor wins
    assert sc.moving[1].abs().max() < 1e-4


def test_too_small_sets_are_not_candidates() -> None:
    pos = torch.tensor([[[0.0, 0.0, 10.0]], [[0.0, 0.0, 11.0]], [[0.0, 0.0, 12.0]], [[0.0, 0.0, 13.0]]])
    boxes = fit_boxes(pos, torch.tensor([0]), torch.tensor([0]), 1, torch.zeros(1, 3))
    sc = score_boxes(boxes, 1, torch.tensor([1.0]), min_points=5)
    assert not sc.positive[0] and sc.kappa[0, 0] == -torch.inf
    assert score_boxes(boxes, 1, torch.tensor([1.0]), min_points=1).positive[0]
