"""The example apps run (they are documentation, so they must not rot)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2

from .conftest import SYNTH_SEQ

APPS = Path(__file__).resolve().parents[1] / "apps"


def test_inspect_frame_app_writes_its_figure(synth_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    res = subprocess.run(
        [
            sys.executable,
            str(APPS / "01_inspect_frame.py"),
            "--seq",
            SYNTH_SEQ,
            "--frame",
            "1",
            "--root",
            str(synth_root),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "DIS vs exact: median EPE" in res.stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800


def test_every_app_has_help() -> None:
    for app in sorted(APPS.glob("[0-9][0-9]_*.py")):
        res = subprocess.run([sys.executable, str(app), "--help"], capture_output=True, text=True, timeout=60)
        assert res.returncode == 0 and "--seq" in res.stdout, (app, res.stderr)


def test_pseudo_gt_audit_app_writes_traces(synth_root: Path, tmp_path: Path) -> None:
    import os

    out = tmp_path / "pgt"
    res = subprocess.run(
        [
            sys.executable,
            str(APPS / "03_pseudo_gt_audit.py"),
            "--seq",
            SYNTH_SEQ,
            "--frames",
            "0:1",
            "--root",
            str(synth_root),
            "--out",
            str(out),
            "--no-serve",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "SCT_CACHE": str(tmp_path / "cache")},
    )
    assert res.returncode == 0, res.stderr
    assert (out / "traces" / SYNTH_SEQ / "000000.npz").is_file() and "pseudo-GT of 1 frames" in res.stdout
