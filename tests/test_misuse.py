"""Misuse of `sct-core`, as a careless user commits it: nothing lost, no wrong figure with exit 0, no traceback.

Each case asserts the exit status, the one line on stderr naming the culprit (the option, file or line), that no
traceback was printed, and, where files are involved, that every input is byte for byte what it was. Bad files of
the ordinary kinds (truncated scans, malformed lines) are tests/test_malformed.py's; the prepare cache and its
workers are tests/test_misuse_prepare.py's; the viewer, the report and the audit store tests/test_misuse_viz.py's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from sct_core import kitti
from sct_core.cli import run
from sct_core.model import ModelConfig, SCTNet
from sct_core.train import FrameDataset

from .conftest import SYNTH_FRAMES, SYNTH_SEQ
from .misuse import fails, snapshot

ASSET = Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt"


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], *named: str) -> str:
    """``sct-core argv`` refused: :func:`tests.misuse.fails`."""
    return fails(run, "sct-core", argv, capsys, *named)


@pytest.fixture
def root(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A copy of the synthetic root to damage, its caches in tmp_path."""
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    return Path(shutil.copytree(synth_root, tmp_path / "root", symlinks=True))


@pytest.fixture
def real_like(root: Path) -> Path:
    """The synthetic root made to look like a user's KITTI download: the generator's own records removed."""
    shutil.rmtree(root / "training" / "synth")
    return root


# ------------------------------------------------------------------------------------------------ data destroyed
def test_synth_never_writes_into_a_data_set_it_did_not_make(
    real_like: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(real_like)
    _fails(["synth", "--out", str(real_like), "--seqs", "0000", "--frames", "2"], capsys, "--out", str(real_like))
    _fails(["synth", "--out", str(real_like), "--seqs", SYNTH_SEQ, "--frames", "2", "--force"], capsys, "--out")
    assert snapshot(real_like) == before
    # Into the modality folder of a data set, neither.
    _fails(["synth", "--out", str(real_like / "training" / "velodyne"), "--frames", "2"], capsys, "velodyne")
    assert snapshot(real_like) == before


def test_synth_refuses_the_real_raw_run(
    kitti_samples: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    real = Path(shutil.copytree(kitti_samples / "raw_run", tmp_path / "raw_run"))
    before = snapshot(real)
    _fails(["synth", "--out", str(real), "--seqs", "0000", "--frames", "20"], capsys, str(real), "did not write")
    assert snapshot(real) == before and not (real / "training" / "oxts").exists()


def test_synth_writes_into_its_own_root_and_a_new_one(
    synth_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    own = Path(shutil.copytree(synth_root, tmp_path / "own"))
    assert run(["synth", "--out", str(own), "--seqs", SYNTH_SEQ, "--frames", str(SYNTH_FRAMES)]) == 0
    assert "already complete: 0010" in capsys.readouterr().out
    assert run(["synth", "--out", str(tmp_path / "new"), "--seqs", "0000", "--frames", "2", "--workers", "1"]) == 0
    assert len(kitti.KittiTracking(tmp_path / "new").sequence("0000").frames()) == 2


def test_predict_never_writes_into_the_labels(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    labels = root / "training" / "label_02"
    before = snapshot(root)
    argv = ["predict", "--checkpoint", str(ASSET), "--root", str(root), "--seq", SYNTH_SEQ, "--out", str(labels)]
    _fails(argv, capsys, "--out", "label_02")
    _fails([*argv, "--force"], capsys, "--out", "label_02")
    assert snapshot(root) == before


def test_predict_replaces_its_own_results_and_nothing_else(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pred"
    argv = ["predict", "--checkpoint", str(ASSET), "--root", str(root), "--seq", SYNTH_SEQ, "--out", str(out)]
    assert run(argv) == 0
    record = json.loads((out / "predict.json").read_text())["sequences"][SYNTH_SEQ]
    assert record["checkpoint_sha256"] == hashlib.sha256(ASSET.read_bytes()).hexdigest()
    assert record["decode"]["score_threshold"] == 0.1 and record["frames"] == SYNTH_FRAMES
    assert run(argv) == 0  # its own output: replaced
    capsys.readouterr()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / f"{SYNTH_SEQ}.txt").write_text("my notes\n")
    argv_foreign = [*argv[:-1], str(foreign)]
    _fails(argv_foreign, capsys, "--force", f"{SYNTH_SEQ}.txt")
    assert (foreign / f"{SYNTH_SEQ}.txt").read_text() == "my notes\n"
    assert run([*argv_foreign, "--force"]) == 0
    # The checkpoint is an input: never an output.
    _fails([*argv[:-1], str(ASSET)], capsys, "--out")


def _predictions(root: Path, out: Path) -> Path:
    """GT boxes as a results file with scores: a perfect prediction."""
    labels = kitti.read_labels(root / "training" / "label_02" / f"{SYNTH_SEQ}.txt")
    labels = labels.select(np.isin(labels.type, ("Car", "Van", "Truck", "Pedestrian", "Cyclist")))
    out.mkdir(parents=True, exist_ok=True)
    kitti.write_labels(out / f"{SYNTH_SEQ}.txt", dataclasses.replace(labels, score=np.ones(len(labels))))
    return out


def test_evaluate_never_writes_over_its_predictions_or_a_folder(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred = _predictions(root, tmp_path / "pred")
    before = snapshot(pred)
    base = ["evaluate", "--root", str(root), "--seqs", SYNTH_SEQ, "--predictions", str(pred)]
    _fails([*base, "--out", str(pred / f"{SYNTH_SEQ}.txt")], capsys, "--out", "--predictions")
    _fails([*base, "--out", str(pred / f"{SYNTH_SEQ}.txt"), "--force"], capsys, "--out")
    _fails([*base, "--out", str(tmp_path)], capsys, "--out", "is a folder")
    assert snapshot(pred) == before
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}\n')
    _fails([*base, "--out", str(notes)], capsys, "--force", str(notes))
    assert notes.read_text() == '{"mine": 1}\n'
    metrics = tmp_path / "metrics.json"
    assert run([*base, "--out", str(metrics)]) == 0
    assert run([*base, "--out", str(metrics)]) == 0  # its own: replaced
    assert run([*base, "--out", str(notes), "--force"]) == 0
    assert json.loads(notes.read_text())["tcr"]["bev"]["0.5"] > 0.5


# ------------------------------------------------------------------------------------------ wrong figures, exit 0
def test_evaluate_refuses_a_label_of_a_frame_without_a_scan(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred = _predictions(root, tmp_path / "pred")
    label = root / "training" / "label_02" / f"{SYNTH_SEQ}.txt"
    lines = label.read_text().splitlines()
    lines.append("500 " + " ".join(lines[0].split()[1:]))
    label.write_text("\n".join(lines) + "\n")
    argv = ["evaluate", "--root", str(root), "--seqs", SYNTH_SEQ, "--predictions", str(pred)]
    _fails([*argv, "--out", str(tmp_path / "m.json")], capsys, f"{label}:{len(lines)}:", "frame 500 has no scan")
    assert not (tmp_path / "m.json").exists()


def test_evaluate_refuses_images_of_two_sizes_naming_the_odd_one(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred = _predictions(root, tmp_path / "pred")
    odd = root / "training" / "image_02" / SYNTH_SEQ / "000000.png"  # frame 0 the odd one: it is named, not 1
    cv2.imwrite(str(odd), cv2.resize(cv2.imread(str(odd)), (621, 188)))
    argv = ["evaluate", "--root", str(root), "--seqs", SYNTH_SEQ, "--predictions", str(pred)]
    _fails([*argv, "--out", str(tmp_path / "m.json")], capsys, str(odd), "621 x 188", "1242 x 375")


def test_evaluate_counts_gt_rows_of_unknown_types(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred = _predictions(root, tmp_path / "pred")
    label = root / "training" / "label_02" / f"{SYNTH_SEQ}.txt"
    lines = label.read_text().splitlines()
    cars = [i for i, line in enumerate(lines) if line.split()[2] == "Car"]
    for i, new in zip(cars[:3], ("Spaceship", "car", "car"), strict=True):
        tokens = lines[i].split()
        lines[i] = " ".join([*tokens[:2], new, *tokens[3:]])
    label.write_text("\n".join(lines) + "\n")
    argv = ["evaluate", "--root", str(root), "--seqs", SYNTH_SEQ, "--predictions", str(pred)]
    assert run([*argv, "--out", str(tmp_path / "m.json")]) == 0
    out = capsys.readouterr().out
    assert "3 GT row(s) of types not evaluated, by type: Spaceship 1, car 2" in out
    assert json.loads((tmp_path / "m.json").read_text())["gt_unknown_types"] == {"Spaceship": 1, "car": 2}


def test_train_takes_zero_as_a_value_not_as_the_preset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    _fails(["train", "--preset", "tiny", "--out", str(out), "--epochs", "0"], capsys, "--epochs", "at least 1")
    _fails(["train", "--preset", "tiny", "--out", str(out), "--batch-size", "0"], capsys, "--batch-size")
    _fails(["train", "--preset", "tiny", "--out", str(out), "--workers", "-1"], capsys, "--workers")
    assert not out.exists()


def test_info_checks_what_it_lists(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    split = root / "training"
    calib = split / "calib" / f"{SYNTH_SEQ}.txt"
    calib.write_text(calib.read_text().replace("P2:", "P9:"))
    scan = split / "velodyne" / SYNTH_SEQ / "000002.bin"
    scan.write_bytes(scan.read_bytes()[:-3])
    status = run(["info", "--root", str(root)])
    captured = capsys.readouterr()
    assert status == 2 and "Traceback" not in captured.err
    assert f"problem: {calib}" in captured.out and f"problem: {scan}: size" in captured.out
    assert "2 problem(s) in sequence(s) 0010" in captured.err and len(captured.err.strip().splitlines()) == 1


def test_info_of_an_unknown_embedded_sequence_generates_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("SCT_DATA", str(tmp_path / "data"))
    monkeypatch.delenv("SCT_KITTI_ROOT", raising=False)
    _fails(["info", "--seq", "9999"], capsys, "9999", "0000-0011", "--root")
    assert not (tmp_path / "data").exists()
    _fails(["info", "--seq", "abc"], capsys, "--seq", "'abc'")


# ----------------------------------------------------------------------------------- tracebacks, poor messages
class _Foreign:
    """An object torch can only unpickle, never load as plain tensors."""


def _checkpoint(path: Path, state: dict) -> Path:
    torch.save(state, path)
    return path


def test_foreign_checkpoints_are_one_line_naming_the_file(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = torch.load(ASSET, map_location="cpu", weights_only=True)
    other = SCTNet(ModelConfig.kitti())  # our keys, another network
    cases = {
        "other_network.pt": {**good, "model": other.state_dict()},
        "unknown_key.pt": {**good, "model_config": {**good["model_config"], "n_layers": 7}},
        "wrong_shape.pt": {
            **good,
            "model": {k: (v[:1] if v.ndim else v) for k, v in good["model"].items()},
        },
        "not_a_dict.pt": {**good, "model_config": [1, 2]},
    }
    for name, state in cases.items():
        ckpt = _checkpoint(tmp_path / name, state)
        base = ["--checkpoint", str(ckpt), "--root", str(root), "--seq", SYNTH_SEQ]
        _fails(["predict", *base, "--out", str(tmp_path / "p")], capsys, str(ckpt))
        _fails(["pseudo-gt", *base, "--out", str(tmp_path / "g")], capsys, str(ckpt))
    # A file torch cannot load as plain tensors: the message never suggests an unsafe load.
    pickled = tmp_path / "pickled.pt"
    torch.save({"model": {}, "model_config": {}, "code": _Foreign()}, pickled)
    line = _fails(
        [
            "predict",
            "--checkpoint",
            str(pickled),
            "--root",
            str(root),
            "--seq",
            SYNTH_SEQ,
            "--out",
            str(tmp_path / "p"),
        ],
        capsys,
        str(pickled),
    )
    assert "weights_only" not in line and "allow_pickle" not in line


def test_outputs_of_the_wrong_kind_are_named(root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    file = tmp_path / "a_file"
    file.write_text("keep\n")
    _fails(["pseudo-gt", "--root", str(root), "--seq", SYNTH_SEQ, "--out", str(file)], capsys, "--out", "is a file")
    _fails(
        ["predict", "--checkpoint", str(ASSET), "--root", str(root), "--seq", SYNTH_SEQ, "--out", str(file)],
        capsys,
        "--out",
        "is a file",
    )
    assert file.read_text() == "keep\n"


def test_a_frame_without_a_scan_is_skipped_and_said_by_every_command(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """One rule: frames without a scan are skipped, counted and printed (pseudo-gt: frames without scans at
    t..t+K). Frame 1 of 6 is removed, so pseudo-gt (K = 3) can track frame 2 alone and predict skips frame 1."""
    from sct_core.synth.generate import SynthConfig, generate

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "six"
    generate(root, [SYNTH_SEQ], SynthConfig(seed=0, frames=6, workers=2), progress=False)
    (root / "training" / "velodyne" / SYNTH_SEQ / "000001.bin").unlink()
    base = ["--root", str(root), "--seq", SYNTH_SEQ]
    assert run(["pseudo-gt", *base, "--out", str(tmp_path / "pgt")]) == 0
    out = capsys.readouterr().out
    assert "skipped 2 frames (0, 1) without scans at t..t+3" in out
    summary = json.loads((tmp_path / "pgt" / "summary.json").read_text())
    assert summary["n_frames"] == 1 and summary["frames_skipped"] == [0, 1]
    assert run(["predict", "--checkpoint", str(ASSET), *base, "--out", str(tmp_path / "pred")]) == 0
    out = capsys.readouterr().out
    assert "in 5 frames; skipped 1 frame (1) without a scan" in out
    frames = set(kitti.read_labels(tmp_path / "pred" / f"{SYNTH_SEQ}.txt").frame.tolist())
    assert 1 not in frames
    from sct_core.config import ExperimentConfig

    dataset = FrameDataset(root, (SYNTH_SEQ,), ExperimentConfig.tiny())
    assert dataset.skipped == {SYNTH_SEQ: [0, 1]} and {t for _, t in dataset.items} <= {2}


def test_a_zero_pose_line_is_named(tmp_path: Path) -> None:
    poses = tmp_path / "poses.txt"
    eye = " ".join(f"{v:g}" for v in np.eye(4)[:3].ravel())
    poses.write_text(f"{eye}\n{' '.join(['0'] * 12)}\n")
    with pytest.raises(kitti.KittiFormatError, match=f"{poses}:2: the pose's 3x3 rotation block is not a rotation"):
        kitti.read_poses(poses)


def test_numbers_are_checked_where_they_are_parsed(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["predict", "--checkpoint", str(ASSET), "--root", str(root), "--seq", SYNTH_SEQ, "--out", str(tmp_path)]
    for option, value in (
        ("--score-threshold", "nan"),
        ("--score-threshold", "2"),
        ("--nms-iou", "5"),
        ("--vote-radius-m", "-1"),
        ("--refit-nms-iou", "-0.5"),
    ):
        _fails([*base, option, value], capsys, option, "must be in")
    assert not (tmp_path / "predict.json").exists()
    with pytest.raises(SystemExit) as exit_info:  # the parser's own error: it names the option and the choices
        run(["info", "--root", str(root), "--split", "../.."])
    assert exit_info.value.code == 2 and "--split" in capsys.readouterr().err
    _fails(["synth", "--out", str(tmp_path / "s"), "--workers", "-1"], capsys, "--workers")
