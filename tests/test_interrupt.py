"""Ctrl-C in the long-running commands: exit status 130, one clear line on stderr and no traceback, the finished
work (epochs, frames, sequences) still whole, and running the command again continues from it.

Each command runs in its own process group and gets SIGINT on the whole group, as a terminal's Ctrl-C does, so
worker processes receive it too.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from sct_core.pseudo_gt import Trace
from sct_core.synth.generate import is_complete

from .conftest import SYNTH_FRAMES, SYNTH_SEQ
from .test_train_kill import (  # noqa: F401  (long_root: a fixture)
    LONG_FRAMES,
    assert_sources_unchanged,
    child_env,
    long_root,
    read_metrics,
    sources_stamp,
    train_cmd,
)


def start(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    with log.open("w") as err:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True)


def wait_for(pred: Callable[[], bool], proc: subprocess.Popen, log: Path, what: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            pytest.fail(f"ended (status {proc.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")
        time.sleep(0.02)


def live_members(pgid: int) -> list[int]:
    """Processes of a process group that are still running (zombies left to a non-reaping init do not count)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def ctrl_c(proc: subprocess.Popen, log: Path, prog: str, timeout: float = 60) -> tuple[str, str]:
    """SIGINT to the command's process group; returns (its message line, stdout) after checking exit status 130,
    no traceback, and that no process of the group (workers included) is left running."""
    os.killpg(proc.pid, signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"{prog} did not stop within {timeout} s of Ctrl-C:\n{log.read_text()[-3000:]}")
    err = log.read_text()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    deadline = time.monotonic() + 15
    while Path("/proc").is_dir() and live_members(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not live_members(proc.pid), "worker processes outlived the command"
    # The message is the last line (progress bars redraw with \r, so split on both).
    lines = [x.strip() for x in re.split(r"[\r\n]+", err) if x.strip()]
    assert lines and lines[-1].startswith(f"{prog}: interrupted"), err[-2000:]
    return lines[-1], out


def run_again(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    return res


# ------------------------------------------------------------------------------------------------------- train
def test_train_ctrl_c_keeps_the_last_epoch_and_resume_continues(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    env, run, log = child_env(tmp_path / "cache"), tmp_path / "run", tmp_path / "train.log"
    proc = start(train_cmd(synth_root, run, epochs=2), env, log)  # 1 step per epoch on the 4-frame sequence
    wait_for(
        lambda: (
            (run / "checkpoint.pt").is_file() and any(r["kind"] == "epoch" for r in read_metrics(run / "metrics.jsonl"))
        ),
        proc,
        log,
        "the first epoch's checkpoint",
    )
    msg, _ = ctrl_c(proc, log, "sct-core")
    assert "epoch 1/2" in log.read_text()  # the progress bar
    assert msg == (
        f"sct-core: interrupted: 1 of 2 epochs finished and kept in {run / 'checkpoint.pt'} (the epoch under way is "
        "dropped); run the same command again with --resume to continue"
    )
    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert state["epoch"] == 0 and state["step"] == 1
    assert torch.load(run / "model.pt", map_location="cpu", weights_only=True)["epoch"] == 0
    assert [p.name for p in run.iterdir() if p.name.endswith(".tmp")] == []

    res = run_again(train_cmd(synth_root, run, epochs=2, resume=True), env)
    assert "trained 2 epochs (2 steps)" in res.stdout
    rows = read_metrics(run / "metrics.jsonl")
    assert [(r["kind"], r["epoch"], r["step"]) for r in rows] == [("step", 0, 1), ("epoch", 0, 1)] + [
        ("step", 1, 2),
        ("epoch", 1, 2),
    ]
    assert torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)["epoch"] == 1


# ------------------------------------------------------------------------------------------------------- synth
def test_synth_ctrl_c_keeps_finished_frames_and_the_rerun_makes_the_same_files(
    synth_root: Path, tmp_path: Path
) -> None:
    code = sources_stamp()
    out, log = tmp_path / "synth", tmp_path / "synth.log"
    cmd = [sys.executable, "-m", "sct_core", "synth", "--out", str(out), "--seqs", SYNTH_SEQ]
    cmd += ["--frames", str(SYNTH_FRAMES), "--workers", "2"]
    records = out / "training" / "synth" / ".partial" / SYNTH_SEQ
    proc = start(cmd, dict(os.environ), log)
    wait_for(lambda: any(records.glob("[0-9]*.json")), proc, log, "the first finished frame")
    msg, _ = ctrl_c(proc, log, "sct-core")
    assert "synthesising KITTI sequences" in log.read_text()  # the progress bar
    m = re.fullmatch(
        rf"sct-core: interrupted: 0 of 1 sequence\(s\) finished in {re.escape(str(out))}, and (\d) of "
        rf"{SYNTH_FRAMES} frames of {SYNTH_SEQ} kept; run the same command again to continue",
        msg,
    )
    assert m, msg
    kept = int(m.group(1))
    # The frames in flight at Ctrl-C were finished by the workers; no new one was started.
    assert 1 <= kept < SYNTH_FRAMES and len(list(records.glob("[0-9]*.json"))) == kept
    assert not is_complete(out, SYNTH_SEQ)

    res = run_again(cmd, dict(os.environ))
    assert res.stdout.strip() == f"wrote 1 sequence(s) to {out}"
    assert is_complete(out, SYNTH_SEQ) and not records.exists()
    assert f"{kept}/{SYNTH_FRAMES}" in res.stderr  # the bar starts at the kept frames
    assert_sources_unchanged(code)
    # Byte for byte the files of an uninterrupted run with the same settings (the session's synth_root).
    for sub in ("velodyne", "image_02", "depth_02", "flow_02"):
        want = sorted(p.name for p in (synth_root / "training" / sub / SYNTH_SEQ).iterdir())
        assert sorted(p.name for p in (out / "training" / sub / SYNTH_SEQ).iterdir()) == want and want
        for name in want:
            a = (synth_root / "training" / sub / SYNTH_SEQ / name).read_bytes()
            assert (out / "training" / sub / SYNTH_SEQ / name).read_bytes() == a, f"{sub}/{name}"
    for sub in ("label_02", "calib", "oxts"):
        a = (synth_root / "training" / sub / f"{SYNTH_SEQ}.txt").read_text()
        assert (out / "training" / sub / f"{SYNTH_SEQ}.txt").read_text() == a, sub
    meta_a = json.loads((synth_root / "training" / "synth" / f"{SYNTH_SEQ}.json").read_text())
    meta_b = json.loads((out / "training" / "synth" / f"{SYNTH_SEQ}.json").read_text())
    for key in ("T_w_imu", "agents", "points_per_frame_mean", "n_frames"):
        assert meta_b[key] == meta_a[key], key


# --------------------------------------------------------------------------------------------------- pseudo-gt
def test_pseudo_gt_ctrl_c_keeps_traces_and_the_rerun_reuses_them(
    long_root: Path,  # noqa: F811
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    env = child_env(tmp_path / "cache")
    code = sources_stamp()

    def cmd(out: Path) -> list[str]:
        args = ["pseudo-gt", "--root", str(long_root), "--seq", SYNTH_SEQ, "--out", str(out)]
        return [sys.executable, "-m", "sct_core", *args]

    cut, whole = tmp_path / "cut", tmp_path / "whole"
    n = LONG_FRAMES - 3  # frames with K = 3 frames after them
    reference = subprocess.Popen(cmd(whole), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "pgt.log"
    proc = start(cmd(cut), env, log)
    traces = cut / "traces" / SYNTH_SEQ
    wait_for(lambda: any(traces.glob("[0-9]*.npz")), proc, log, "the first trace")
    msg, _ = ctrl_c(proc, log, "sct-core")
    assert f"pseudo-gt {SYNTH_SEQ}" in log.read_text()  # the progress bar
    m = re.fullmatch(
        rf"sct-core: interrupted: traces of (\d+) of {n} frames kept in {re.escape(str(traces))}; {SYNTH_SEQ}.txt and "
        r"summary.json are written at the end: run the same command again to continue from the kept traces",
        msg,
    )
    assert m, msg
    kept = sorted(traces.glob("[0-9]*.npz"))
    assert 1 <= int(m.group(1)) == len(kept) < n
    assert not (cut / "summary.json").exists()
    stamps = {}
    for p in kept:
        assert Trace.load(p).meta["frame"] == int(p.stem)  # whole, loadable files
        stamps[p.name] = p.stat().st_mtime_ns

    res = run_again(cmd(cut), env)
    assert f"pseudo-gt {SYNTH_SEQ} (sampled): {n} frames" in res.stdout
    assert {p.name: p.stat().st_mtime_ns for p in kept} == stamps  # reused, not recomputed
    out_ref, err_ref = reference.communicate(timeout=300)
    assert reference.returncode == 0, err_ref[-3000:]
    assert_sources_unchanged(code)
    # Resumed and uninterrupted runs agree: results file, counts, every trace array.
    assert (cut / f"{SYNTH_SEQ}.txt").read_text() == (whole / f"{SYNTH_SEQ}.txt").read_text()
    a = json.loads((whole / "summary.json").read_text())
    b = json.loads((cut / "summary.json").read_text())
    a.pop("seconds_per_frame"), b.pop("seconds_per_frame")
    assert a == b and a["n_frames"] == n and a["n_positive"] + a["n_negative"] == 60 * n
    for t in range(n):
        ta, tb = Trace.load(whole / "traces" / SYNTH_SEQ / f"{t:06d}.npz"), Trace.load(traces / f"{t:06d}.npz")
        assert ta.arrays.keys() == tb.arrays.keys()
        for k, v in ta.arrays.items():
            assert np.array_equal(v, tb.arrays[k], equal_nan=v.dtype.kind == "f"), (t, k)


# ----------------------------------------------------------------------------------------------------- render
def test_render_ctrl_c_keeps_finished_images_and_the_rerun_reuses_the_traces(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cv2

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    env, out, log = child_env(tmp_path / "cache"), tmp_path / "report", tmp_path / "render.log"
    viz = str(Path(sys.executable).with_name("sct-viz"))
    cmd = [viz, "render", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--out", str(out), "--frames", "0:3"]
    cmd += ["--width", "160", "--height", "120"]
    proc = start(cmd, env, log)
    first = out / "frames" / "000000_trace.png"  # the last view written of frame 0
    wait_for(first.is_file, proc, log, "the first rendered frame")
    msg, _ = ctrl_c(proc, log, "sct-viz")
    assert f"render {SYNTH_SEQ}" in log.read_text()  # the progress bar
    m = re.fullmatch(
        rf"sct-viz: interrupted: (\d) of 3 frames rendered into {re.escape(str(out / 'frames'))}; index.html and "
        r"summary.json are written at the end: run the same command again \(pseudo-GT traces made for the report "
        r"are reused\)",
        msg,
    )
    assert m and 1 <= int(m.group(1)) < 3, msg
    for view in ("3d", "bev", "camera", "trace"):  # frame 0 complete and readable
        img = cv2.imread(str(out / "frames" / f"000000_{view}.png"))
        assert img is not None and img.size > 0, view
    assert not (out / "index.html").exists()
    trace = out / "pseudo_gt" / "traces" / SYNTH_SEQ / "000000.npz"  # frames 1, 2 have no 3 frames after them
    stamp = trace.stat().st_mtime_ns

    res = run_again(cmd, env)
    assert "report of sequence 0010, 3 frame(s)" in res.stdout
    assert trace.stat().st_mtime_ns == stamp  # the trace was reused, not made again
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == [0, 1, 2] and len(summary["images"]) == 12
    assert (out / "index.html").is_file()


# ----------------------------------------------------------------------------------------------------- helpers
def test_sigint_deferred_raises_after_the_body_not_inside_it() -> None:
    from sct_core.workers import sigint_deferred

    done: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        with sigint_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler has run by now: without the deferral the interrupt would land here
            done.append("body")
    assert done == ["body"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    with sigint_deferred():  # no Ctrl-C: nothing raised
        done.append("again")
    assert done == ["body", "again"]


def test_write_png_replaces_whole_files_and_leaves_no_temporary(tmp_path: Path) -> None:
    import cv2

    from sct_viz.render import write_png

    path = tmp_path / "sub" / "a.png"
    for value in (10, 200):
        write_png(str(path), np.full((4, 6, 3), value, np.uint8))
        img = cv2.imread(str(path))
        assert img is not None and img.shape == (4, 6, 3) and (img == value).all()
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.png"]
    with pytest.raises(OSError, match="cannot encode .*b.png"):
        write_png(str(tmp_path / "b.png"), np.zeros((0, 0, 3), np.uint8))
    assert not (tmp_path / "b.png").exists()
