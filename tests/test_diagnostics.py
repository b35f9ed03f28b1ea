"""benchmarks/detector_diagnostics.py against predictions whose answer is known: the GT boxes themselves."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.pseudo_gt_job import gt_by_frame

from .conftest import SYNTH_SEQ

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "detector_diagnostics.py"


def _diagnostics():
    spec = importlib.util.spec_from_file_location("detector_diagnostics", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_perfect_moving_predictions_score_the_moving_ceiling(synth_root: Path, tmp_path: Path) -> None:
    """The moving GT objects' own boxes as predictions: every moving vehicle is found at every IoU, no parked one
    is, and the mAP against all GT equals the ``moving`` ceiling."""
    seq = kitti.KittiTracking(synth_root, "training").sequence(SYNTH_SEQ)
    frames = gt_by_frame(seq, range(seq.num_frames))
    rows = [g.select(g.mobile & g.moving).labels for g in frames.values()]
    moving = kitti.Labels.concat(rows)
    if not len(moving):
        pytest.skip("the short synthetic sequence has no moving object")
    preds = tmp_path / "preds"
    preds.mkdir()
    kitti.write_labels(preds / f"{SYNTH_SEQ}.txt", dataclasses.replace(moving, score=np.ones(len(moving))))
    out = _diagnostics().diagnose(synth_root, [SYNTH_SEQ], preds)
    assert out["found_moving_at"]["0.7"] == 1.0 and out["found_static_at"]["0.1"] == 0.0
    # Exact boxes score the same at every IoU; a moving pedestrian beside a static one (BEV IoU >= 0.1) has its
    # prediction left out of moving_only with the static one's, so that is not quite 1 here.
    assert len(set(out["moving_only"].values())) == 1 and out["moving_only"]["0.7"] >= 0.9
    assert out["all"]["0.5"] == out["ceiling"]["moving"] < 1.0
    # Perfect boxes of more of the GT never score less: the vehicles are a subset of all but the pedestrians.
    assert 0.0 < out["ceiling"]["vehicles"] <= out["ceiling"]["no_pedestrians"] < 1.0
