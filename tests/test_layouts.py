"""KITTI layouts other than tracking given as --root (object benchmark, raw-data drives, ROOT/training, empty or
unrelated folders), and `sct-core import-raw`, which lays a raw-data drive out as a tracking sequence.

The raw-data drive is built in tmp_path from the real scans of ``kitti_samples/raw_run`` (links), the real
2011_09_26 calibration rewritten in the raw-data files' keys, and OxTS rows made from raw_run's poses file: laid out
again by import-raw, the poses must come back from the OxTS as they were.
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.cli import run as core_run
from sct_core.layouts import detect_layout, import_raw, read_raw_calib
from sct_viz.cli import run as viz_run

from .misuse import fails, snapshot

DRIVE = "2011_09_26_drive_0005_sync"


def _row(key: str, m: np.ndarray) -> str:
    return f"{key}: " + " ".join(f"{v:.9e}" for v in np.asarray(m).ravel())


def write_raw_calib(folder: Path, calib: kitti.Calib) -> None:
    """The three raw-data calibration files of ``calib``, in the keys and with the extra lines KITTI's have."""
    folder.mkdir(parents=True, exist_ok=True)
    cam = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for i in range(4):
        cam += [
            f"S_0{i}: 1.392000e+03 5.120000e+02",
            _row(f"R_0{i}", np.eye(3)),
            f"S_rect_0{i}: 1.242000e+03 3.750000e+02",
            _row(f"R_rect_0{i}", calib.R_rect[:3, :3]),
            _row(f"P_rect_0{i}", calib.P[f"P{i}"]),
        ]
    (folder / "calib_cam_to_cam.txt").write_text("\n".join(cam) + "\n")
    velo = [
        "calib_time: 15-Mar-2012 11:37:16",
        _row("R", calib.Tr_velo_cam[:3, :3]),
        _row("T", calib.Tr_velo_cam[:3, 3]),
    ]
    velo += ["delta_f: 0.000000e+00 0.000000e+00", "delta_c: 0.000000e+00 0.000000e+00"]
    (folder / "calib_velo_to_cam.txt").write_text("\n".join(velo) + "\n")
    imu = [
        "calib_time: 25-May-2012 16:47:16",
        _row("R", calib.Tr_imu_velo[:3, :3]),
        _row("T", calib.Tr_imu_velo[:3, 3]),
    ]
    (folder / "calib_imu_to_velo.txt").write_text("\n".join(imu) + "\n")


@pytest.fixture
def raw_date(kitti_samples: Path, tmp_path: Path) -> Path:
    """``tmp/raw/2011_09_26/{calib_*.txt, 2011_09_26_drive_0005_sync/}``: raw_run's 12 real frames in the raw-data
    layout (links to its scans and images), with OxTS rows that give its poses."""
    src = kitti.KittiTracking(kitti_samples / "raw_run").sequence("0000")
    date = tmp_path / "raw" / "2011_09_26"
    drive = date / DRIVE
    for sub in ("velodyne_points/data", "image_02/data", "oxts/data"):
        (drive / sub).mkdir(parents=True)
    for t in src.frames("velodyne"):
        os.symlink(src.velodyne_path(t), drive / "velodyne_points" / "data" / f"{t:010d}.bin")
        os.symlink(src.image_path(t), drive / "image_02" / "data" / f"{t:010d}.png")
    T_w_imu = src.T_w_cam @ src.calib.T_cam_imu
    for t, row in enumerate(kitti.poses_to_oxts(T_w_imu)):
        kitti.write_oxts(drive / "oxts" / "data" / f"{t:010d}.txt", row[None])
    write_raw_calib(date, src.calib)
    return date


# ------------------------------------------------------------------------------------------ detection
def test_each_layout_is_told_apart(kitti_samples: Path, raw_date: Path, tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    cases = {
        kitti_samples / "raw_run": "tracking",
        kitti_samples / "object": "object",
        kitti_samples / "object" / "training": "object",
        kitti_samples / "raw_run" / "training": "split",
        kitti_samples / "raw_run" / "training" / "velodyne": "modality",
        raw_date / DRIVE: "raw_drive",
        raw_date: "raw_drives",
        raw_date.parent: "raw_drives",  # a folder of date folders
        tmp_path / "empty": "empty",
        tmp_path / "other": "unknown",
    }
    for path, kind in cases.items():
        assert detect_layout(path).kind == kind, path
    assert detect_layout(raw_date).drives == (raw_date / DRIVE,)


@pytest.mark.parametrize(
    "where, named",
    [
        ("object", ["object-benchmark", "3 scans in training/velodyne/NNNNNN.bin", "ROOT/training/velodyne/SSSS/"]),
        ("split", ["training/ folder", "--root "]),
        ("empty", ["is an empty folder", "ROOT/training/velodyne/SSSS/NNNNNN.bin"]),
        ("unknown", ["holds no KITTI data", "notes.txt", "ROOT/training/velodyne/SSSS/NNNNNN.bin"]),
        ("drive", ["raw-data drive", "12 scans in velodyne_points/data/", "sct-core import-raw --drive"]),
    ],
)
def test_info_says_what_a_root_holds_and_what_it_expects(
    where: str,
    named: list[str],
    kitti_samples: Path,
    raw_date: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "unknown").mkdir()
    (tmp_path / "unknown" / "notes.txt").write_text("x")
    root = {
        "object": kitti_samples / "object",
        "split": kitti_samples / "raw_run" / "training",
        "empty": tmp_path / "empty",
        "unknown": tmp_path / "unknown",
        "drive": raw_date / DRIVE,
    }[where]
    line = fails(core_run, "sct-core", ["info", "--root", str(root)], capsys, f"--root {root}", *named)
    if where == "split":
        assert line.endswith(f"--root {kitti_samples / 'raw_run'}")


def test_the_environment_variable_is_named_too(kitti_samples: Path, monkeypatch, capsys) -> None:  # noqa: ANN001
    monkeypatch.setenv("SCT_KITTI_ROOT", str(kitti_samples / "object"))
    fails(core_run, "sct-core", ["info"], capsys, "SCT_KITTI_ROOT", "object-benchmark")


def test_every_command_given_an_object_folder_refuses_it(
    kitti_samples: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = str(kitti_samples / "object")
    (tmp_path / "preds").mkdir()
    (tmp_path / "preds" / "0000.txt").write_text("")
    before = snapshot(kitti_samples / "object")
    commands = [
        (core_run, "sct-core", ["prepare", "--root", root, "--seq", "0000"]),
        (core_run, "sct-core", ["pseudo-gt", "--root", root, "--seq", "0000", "--out", str(tmp_path / "pgt")]),
        (
            core_run,
            "sct-core",
            [
                "predict",
                "--root",
                root,
                "--seq",
                "0",
                "--checkpoint",
                "assets/sct_tiny.pt",
                "--out",
                str(tmp_path / "p"),
            ],
        ),
        (
            core_run,
            "sct-core",
            ["evaluate", "--root", root, "--seqs", "0000", "--predictions", str(tmp_path / "preds"), "--out", "m.json"],
        ),
        (core_run, "sct-core", ["train", "--root", root, "--preset", "tiny", "--out", str(tmp_path / "run")]),
        (viz_run, "sct-viz", ["serve", "--root", root, "--seq", "0000", "--port", "0"]),
        (viz_run, "sct-viz", ["render", "--root", root, "--seq", "0000", "--out", str(tmp_path / "report")]),
    ]
    for run, prog, argv in commands:
        fails(run, prog, argv, capsys, f"--root {root}", "object-benchmark")
    assert snapshot(kitti_samples / "object") == before
    assert not (tmp_path / "pgt").exists() and not (tmp_path / "p").exists() and not (tmp_path / "report").exists()


# ------------------------------------------------------------------------------------------ import-raw
def test_the_printed_import_command_lays_the_drive_out_with_its_poses(
    kitti_samples: Path,
    raw_date: Path,
    tmp_path: Path,
    monkeypatch,
    capsys,  # noqa: ANN001
) -> None:
    """The exact command `info` prints for a drive, run as printed, gives a tracking sequence whose scans are the
    drive's (links), whose calibration is the date's, and whose poses (from the OxTS) are raw_run's to 1 mm."""
    monkeypatch.chdir(tmp_path)
    drive = raw_date / DRIVE
    line = fails(core_run, "sct-core", ["info", "--root", str(drive)], capsys)
    command = line.split("`")[1]
    argv = shlex.split(command)
    assert argv[:2] == ["sct-core", "import-raw"]
    out = Path(argv[argv.index("--out") + 1])
    assert out.parent == tmp_path and f"--root {out}" in line
    assert core_run(argv[1:]) == 0
    printed = capsys.readouterr().out
    assert "as sequence 0000" in printed and "12 scans, 12 images, 12 OxTS rows" in printed

    assert core_run(["info", "--root", str(out)]) == 0
    src = kitti.KittiTracking(kitti_samples / "raw_run").sequence("0000")
    seq = kitti.KittiTracking(out).sequence("0000")
    assert seq.frames("velodyne") == list(range(12)) and seq.frames("image_02") == list(range(12))
    assert seq.velodyne_path(3).is_symlink() and seq.velodyne_path(3).read_bytes() == src.velodyne_path(3).read_bytes()
    np.testing.assert_allclose(seq.calib.T_cam_velo, src.calib.T_cam_velo, atol=1e-8)
    np.testing.assert_allclose(seq.calib.P2, src.calib.P2, atol=1e-6)
    assert seq.oxts_path.is_file() and not seq.poses_path.exists()
    # OxTS poses have frame 0's IMU as the world, the poses file frame 0's camera: compare the motion, camera of
    # frame t in the camera of frame 0, which is all any command uses (TrackingSequence.T_t_tk).
    moved, want = (np.linalg.inv(T[0]) @ T for T in (seq.T_w_cam, src.T_w_cam))
    np.testing.assert_allclose(moved[:, :3, 3], want[:, :3, 3], atol=1e-3)
    np.testing.assert_allclose(moved[:, :3, :3], want[:, :3, :3], atol=1e-6)
    assert 1.0 < moved[-1, 2, 3] < 2.0  # the ego car creeps about 1.5 m forward

    # Again into the same folder: its own output, replaced; the record lists the sequence once.
    assert core_run(argv[1:]) == 0
    assert sorted(p.name for p in (out / "training" / "velodyne" / "0000").iterdir())[-1] == "000011.bin"


def test_a_date_folder_becomes_one_sequence_per_drive(raw_date: Path, tmp_path: Path) -> None:
    second = raw_date / "2011_09_26_drive_0009_sync"
    (second / "velodyne_points" / "data").mkdir(parents=True)
    first = raw_date / DRIVE / "velodyne_points" / "data"
    for t in range(4):
        os.symlink(os.readlink(first / f"{t:010d}.bin"), second / "velodyne_points" / "data" / f"{t:010d}.bin")
    done = import_raw(raw_date, tmp_path / "out", seq="0003")
    assert [(d.drive.name, d.seq, d.scans, d.oxts) for d in done] == [
        (DRIVE, "0003", 12, 12),
        (second.name, "0004", 4, 0),
    ]
    assert "poses/0004.txt" in done[1].notes[0] and "no images" in done[1].notes[1]
    assert kitti.KittiTracking(tmp_path / "out").sequences() == ["0003", "0004"]


def test_raw_calibration_reads_as_the_tracking_one(kitti_samples: Path, raw_date: Path) -> None:
    src = kitti.read_calib(kitti_samples / "raw_run" / "training" / "calib" / "0000.txt")
    calib = read_raw_calib(raw_date)
    for name in ("R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        np.testing.assert_allclose(getattr(calib, name), getattr(src, name), atol=1e-8)


def test_import_raw_refusals_name_the_argument_and_keep_what_is_there(
    raw_date: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    drive = str(raw_date / DRIVE)
    theirs = tmp_path / "theirs"
    (theirs / "training" / "calib").mkdir(parents=True)
    (theirs / "training" / "calib" / "0000.txt").write_text("P0: 1\n")
    before = snapshot(theirs)
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", drive, "--out", str(theirs)],
        capsys,
        f"--out {theirs}",
        "not made by",
    )
    assert snapshot(theirs) == before
    # An import-raw folder whose sequence folder holds a file of someone else's: refused, the file kept.
    mine = tmp_path / "mine"
    import_raw(raw_date / DRIVE, mine)
    stranger = mine / "training" / "velodyne" / "0000" / "999999.bin"
    stranger.write_bytes(b"\0" * 16)
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", drive, "--out", str(mine)],
        capsys,
        "velodyne/0000",
        "not import-raw's links",
    )
    assert stranger.read_bytes() == b"\0" * 16 and (mine / "training" / "velodyne" / "0000" / "000000.bin").is_symlink()
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", str(tmp_path), "--out", str(tmp_path / "o")],
        capsys,
        "--drive",
        "no KITTI raw-data drive",
    )
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", drive, "--out", str(tmp_path / "o"), "--calib-dir", str(tmp_path)],
        capsys,
        "calib_cam_to_cam.txt",
        str(tmp_path),
    )
    (raw_date / "calib_velo_to_cam.txt").write_text("calib_time: 15-Mar-2012 11:37:16\nR: 1 0 0 0 1 0 0 0 1\n")
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", drive, "--out", str(tmp_path / "o")],
        capsys,
        "calib_velo_to_cam.txt",
        "T:",
    )
    fails(
        core_run,
        "sct-core",
        ["import-raw", "--drive", drive, "--out", str(raw_date / DRIVE / "x")],
        capsys,
        "--out",
        "data set",
    )
    assert not (tmp_path / "o").exists()
