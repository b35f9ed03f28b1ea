"""A sequence without a label file (a drive of one's own): nothing is compared with GT anywhere. Boxes are coloured
by class and score, GT-dependent counts and ratios are None (null in JSON), the viewer offers no IoU comparison and
no jump to a miss or a false alarm, the report has no mAP table and says why, and `sct-core evaluate` names the
missing label files. The synthetic sequence with its label file removed stands in for such a drive (the real one,
raw_run, is in test_raw_run.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from sct_core import kitti
from sct_core.cli import run as core_run
from sct_viz.scene import FP_COLOUR, TP_COLOUR, TYPE_COLOURS, class_score_colours, frame_scene

from .conftest import SYNTH_SEQ
from .misuse import fails, snapshot


@pytest.fixture
def unlabelled(synth_root: Path, tmp_path: Path) -> tuple[Path, Path, kitti.Labels]:
    """A copy of the synthetic root without label_02/0010.txt, a predictions folder holding the GT boxes as
    results (scores 0.9 down to 0.3), and those labels."""
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    label_file = root / "training" / "label_02" / f"{SYNTH_SEQ}.txt"
    labels = kitti.read_labels(label_file)
    label_file.unlink()
    gt = labels.select(~labels.dontcare)
    pred = kitti.Labels.from_boxes_cam(
        gt.frame, gt.boxes_cam, list(gt.type), score=np.linspace(0.9, 0.3, len(gt)), track_id=None
    )
    (tmp_path / "preds").mkdir()
    kitti.write_labels(tmp_path / "preds" / f"{SYNTH_SEQ}.txt", pred)
    return root, tmp_path / "preds", pred


def test_class_score_colours_known_values() -> None:
    car = np.array(TYPE_COLOURS["Car"])
    c = class_score_colours(np.array(["Car", "Car", "Car", "Pedestrian"]), np.array([1.0, 0.0, np.nan, 0.5]))
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    np.testing.assert_array_equal(c[0], car)
    np.testing.assert_array_equal(c[1], np.round(car * 0.4))  # score 0: 40 % of the class colour
    np.testing.assert_array_equal(c[2], car)  # no score (GT-like rows): full
    np.testing.assert_array_equal(c[3], np.round(np.array(TYPE_COLOURS["Pedestrian"]) * 0.7))
    pale = class_score_colours(np.array(["Car"]), np.array([1.0]), pale=True)[0]
    np.testing.assert_array_equal(pale, np.round(0.5 * car + 127.5))


def test_a_frame_without_labels_has_no_match_and_no_gt_count(
    synth_root: Path, unlabelled: tuple[Path, Path, kitti.Labels]
) -> None:
    root, _, pred = unlabelled
    seq = kitti.KittiTracking(root).sequence(SYNTH_SEQ)
    fs = frame_scene(seq, 0, predictions=pred, score_min=0.0)
    rows = pred.at_frame(0)
    assert len(fs.pred) == len(rows) > 0 and len(fs.gt) == 0 and len(fs.missed) == 0
    np.testing.assert_array_equal(fs.pred.colours, class_score_colours(rows.type, rows.score))
    assert all("match" not in f and "iou_bev" not in f for f in fs.pred.fields)
    c = fs.counts
    assert c["labelled"] is False and c["pred"] == len(rows)
    assert all(c[k] is None for k in ("gt", "gt_evaluated", "pred_tp", "missed"))
    assert any("no labels" in n for n in fs.notes)
    # The same predictions on the labelled sequence are matched: TP green where they sit on the GT.
    labelled = frame_scene(kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ), 0, predictions=pred, score_min=0.0)
    assert labelled.counts["labelled"] is True and labelled.counts["pred_tp"] > 0
    assert {tuple(col) for col in labelled.pred.colours} <= {TP_COLOUR, FP_COLOUR}


def test_the_gt_panel_and_the_counts_without_labels() -> None:
    from sct_viz.app import ViewState, count_lines, no_labels_text

    text = no_labels_text(Path("R/training/label_02/0000.txt"))
    assert "no labels" in text and "no IoU comparison" in text and "label_02/0000.txt" in text
    unlabelled = {"points": 5, "labelled": False, "gt": None, "gt_evaluated": None, "pred": 4, "pred_tp": None}
    unlabelled |= {"missed": None, "pgt": 2, "pgt_tp": None, "sampled": 60, "positive": 2, "ignored": 0}
    lines = count_lines(unlabelled, 3, ViewState())
    assert "no labels" in lines[0] and "predictions 4" in lines[1] and "pseudo-GT 2;" in lines[2]
    assert not any(word in "\n".join(lines) for word in ("TP", "FP", "missed"))
    labelled = unlabelled | {"labelled": True, "gt": 3, "gt_evaluated": 2, "pred_tp": 1, "missed": 1, "pgt_tp": 2}
    assert "TP 1, FP 3, missed GT 1" in "\n".join(count_lines(labelled, 3, ViewState()))


def test_no_jump_to_a_miss_or_false_alarm_without_labels(unlabelled: tuple[Path, Path, kitti.Labels]) -> None:
    from sct_viz.app import Session

    seq = kitti.KittiTracking(unlabelled[0]).sequence(SYNTH_SEQ)
    session = Session.__new__(Session)  # the handler alone: no server
    session.app = SimpleNamespace(sources=SimpleNamespace(seq=seq, frames=[0, 1, 2, 3]), audit=None)
    session.state = SimpleNamespace(frame=0)
    session.status = SimpleNamespace(content="")
    session.request = lambda *a, **k: pytest.fail("a jump without labels moved the frame")  # type: ignore[method-assign]
    for what in ("miss", "false alarm"):
        session.jump(what)
        assert "no labels" in session.status.content and what in session.status.content


def test_the_viewer_mAP_table_says_there_are_no_labels(unlabelled: tuple[Path, Path, kitti.Labels]) -> None:
    from sct_viz.sources import Sources

    seq = kitti.KittiTracking(unlabelled[0]).sequence(SYNTH_SEQ)
    for predictions in (None, unlabelled[2]):  # predicted online (none loaded) or from a file: the same reason
        text = Sources.metrics_table(SimpleNamespace(seq=seq, predictions=predictions))  # type: ignore[arg-type]
        assert "no labels" in text and "label_02" in text


def test_report_totals_are_null_without_labels() -> None:
    from sct_viz.report import totals

    counts = [
        {"labelled": True, "gt": 3, "gt_evaluated": 2, "pred": 4, "pred_tp": 1, "missed": 1, "pgt": 2, "pgt_tp": 1},
        {"labelled": True, "gt": 1, "gt_evaluated": 1, "pred": 1, "pred_tp": 1, "missed": 0},
    ]
    t = totals([{"counts": c} for c in counts], labelled=True)
    assert t == {
        "gt": 4,
        "gt_evaluated": 3,
        "pred_tp": 2,
        "missed": 1,
        "pgt_tp": 1,
        "pred": 5,
        "pgt": 2,
        "precision": 0.4,
        "recall": round(2 / 3, 4),
        "pgt_precision": 0.5,
    }
    none = [{"counts": {k: (None if k not in ("pred", "pgt") else v) for k, v in c.items()}} for c in counts]
    t = totals(none, labelled=False)
    assert t["pred"] == 5 and t["pgt"] == 2
    assert all(t[k] is None for k in ("gt", "gt_evaluated", "pred_tp", "missed", "pgt_tp", "precision", "recall"))


def test_a_report_without_labels(unlabelled: tuple[Path, Path, kitti.Labels], tmp_path: Path) -> None:
    from .test_render import _report

    root, preds, _ = unlabelled
    out = tmp_path / "report"
    args = {"root": str(root), "seq": SYNTH_SEQ, "frames": [0, 2, 1], "out": str(out), "predictions": str(preds)}
    summary = _report(args, {"SCT_CACHE": str(tmp_path / "cache")})
    assert summary["labels"] is None and summary["metrics"] is None and not (out / "pr_curves.png").exists()
    for c in summary["counts"].values():
        assert c["pred"] > 0 and all(c[k] is None for k in ("gt", "gt_evaluated", "pred_tp", "missed"))
    assert summary["counts"]["0"]["pgt_tp"] is None
    assert summary["totals"]["precision"] is None and summary["totals"]["recall"] is None
    page = (out / "index.html").read_text()
    assert "no mAP table" in page and "label_02" in page and "TP" not in page and "class='metrics'" not in page
    # The pseudo-GT the report generated for frame 0 claims no precision either.
    q = json.loads((out / "pseudo_gt" / "summary.json").read_text())["quality"]
    assert q["precision"] is None and q["recall_moving"] is None and "no labels" in q["note"]


def test_evaluate_names_every_missing_label_file(
    unlabelled: tuple[Path, Path, kitti.Labels], capsys: pytest.CaptureFixture[str]
) -> None:
    root, preds, _ = unlabelled
    out = preds.parent / "metrics.json"
    before = snapshot(root)
    line = fails(
        core_run,
        "sct-core",
        ["evaluate", "--root", str(root), "--seqs", SYNTH_SEQ, "--predictions", str(preds), "--out", str(out)],
        capsys,
        f"label_02/{SYNTH_SEQ}.txt",
        "no labels",
    )
    assert str(root / "training" / "label_02" / f"{SYNTH_SEQ}.txt") in line
    assert not out.exists() and snapshot(root) == before
