"""The anchors' one table and its two views (sct_core.anchors)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from sct_core.anchors import ANCHOR_NAMES, ANCHORS_CAM, cam_from_model_lwh, fit_lhw, model_lwh, names_for
from sct_core.config import ExperimentConfig
from sct_core.model import ModelConfig
from sct_core.pseudo_gt import PseudoGTConfig


def test_the_paper_table_and_its_views() -> None:
    assert ANCHOR_NAMES == ("Pedestrian", "Cyclist", "Car")
    assert ANCHORS_CAM[2] == (1.88, 1.63, 4.58)  # the paper's a_v = (a_x, a_y, a_z)
    # The model's velo (l, w, h) = (a_z, a_x, a_y): a car of yaw 0 is 4.58 m long, 1.88 wide, 1.63 high.
    assert model_lwh(ANCHORS_CAM)[2] == (4.58, 1.88, 1.63)
    assert cam_from_model_lwh(model_lwh(ANCHORS_CAM)) == ANCHORS_CAM
    # The box fit's (length, height, width): the length is the longer horizontal side, also for the pedestrian,
    # whose a_x (0.45) exceeds its a_z (0.27).
    torch.testing.assert_close(
        fit_lhw(torch.tensor(ANCHORS_CAM)),
        torch.tensor([[0.45, 1.70, 0.27], [1.75, 1.90, 0.54], [4.58, 1.63, 1.88]]),
    )
    assert names_for(3) == ANCHOR_NAMES and names_for(2) == ("Anchor0", "Anchor1")


def test_every_config_reads_the_one_table() -> None:
    assert PseudoGTConfig().anchors_cam == ANCHORS_CAM and PseudoGTConfig().anchor_names == ANCHOR_NAMES
    assert ModelConfig().anchor_dims_lwh == model_lwh(ANCHORS_CAM)
    ExperimentConfig()  # the two sections agree by default
    other = ((0.66, 1.76, 0.84), *ANCHORS_CAM[1:])
    with pytest.raises(
        ValueError, match=r"must be the same anchors.*set model\.anchor_dims_lwh=\[\[0\.84,0\.66,1\.76\]"
    ):
        ExperimentConfig(pgt=PseudoGTConfig(anchors_cam=other))
    ExperimentConfig(
        pgt=PseudoGTConfig(anchors_cam=other),
        model=dataclasses.replace(ModelConfig(), anchor_dims_lwh=model_lwh(other)),
    )
