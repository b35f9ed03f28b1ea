"""Training killed with SIGKILL mid-epoch and resumed computes exactly what an uninterrupted run computes, and no
kill, not even one inside a checkpoint write, leaves a half-written checkpoint behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sct_core.checkpoint import _atomic_save
from sct_core.synth.generate import SynthConfig, generate

from .conftest import SYNTH_SEQ

LONG_FRAMES = 15  # tiny preset (every 6th frame, a new sixth each epoch), K = 3: 12 usable frames, 2 of them in each
# epoch (0 and 6, then 1 and 7): 2 steps per epoch at batch size 1
# The only fields allowed to differ between two runs:
TIMING_KEYS = {"seconds", "data_seconds", "forward_seconds", "pgt_seconds", "backward_seconds"}


@pytest.fixture(scope="session")
def long_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Synthetic sequence 0010 with 6 frames, at a fixed place of the session's temp folder, so every test module
    asking for it shares one copy (generate() skips a complete sequence)."""
    root = tmp_path_factory.getbasetemp() / f"kitti_synth_{LONG_FRAMES}"
    generate(root, [SYNTH_SEQ], SynthConfig(seed=0, frames=LONG_FRAMES, workers=2), progress=False)
    return root


def train_cmd(root: Path, out: Path, epochs: int, resume: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "sct_core", "train", "--preset", "tiny", "--root", str(root), "--seqs", SYNTH_SEQ]
    cmd += ["--out", str(out), "--epochs", str(epochs), "--device", "cpu", "--batch-size", "1"]
    return cmd + (["--resume"] if resume else [])


def child_env(cache: Path) -> dict[str, str]:
    # One thread per process: the two runs share the 2 cores, and equal thread counts keep the float sums equal.
    return {**os.environ, "SCT_CACHE": str(cache), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def read_metrics(path: Path) -> list[dict]:
    """The complete lines of a metrics file that may be being written (a cut last line is skipped)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return rows


def wait_for(pred, proc: subprocess.Popen, timeout: float, what: str, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            pytest.fail(f"the run ended (status {proc.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")
        time.sleep(0.02)


def sources_stamp() -> dict[str, int]:
    """mtimes of the package sources: runs compared for equality must have run the same code."""
    pkg = Path(__file__).resolve().parents[1] / "sct_core"
    return {str(p.relative_to(pkg)): p.stat().st_mtime_ns for p in sorted(pkg.rglob("*.py"))}


def assert_sources_unchanged(before: dict[str, int]) -> None:
    changed = sorted(k for k, v in sources_stamp().items() if before.get(k) != v)
    if changed:
        pytest.fail(f"sct_core sources were edited while the compared runs ran ({', '.join(changed)}); run again")


def assert_same_run(got: list[dict], want: list[dict]) -> None:
    """Line by line equal, floats to rel 1e-6, timings aside."""
    assert [(r["kind"], r["epoch"], r["step"]) for r in got] == [(r["kind"], r["epoch"], r["step"]) for r in want]
    for g, w in zip(got, want, strict=True):
        assert set(g) == set(w)
        for key in set(w) - TIMING_KEYS:
            if isinstance(w[key], float):
                assert g[key] == pytest.approx(w[key], rel=1e-6, abs=1e-9), (w["kind"], w["step"], key)
            else:
                assert g[key] == w[key], (w["kind"], w["step"], key)


def test_sigkill_mid_epoch_then_resume_repeats_the_uninterrupted_run(
    long_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    code = sources_stamp()
    whole, split = tmp_path / "whole", tmp_path / "split"
    # Both runs at once (one core each), each with its own cache so that no two processes write one file.
    with (tmp_path / "whole.log").open("w") as log_a, (tmp_path / "split.log").open("w") as log_b:
        run_a = subprocess.Popen(
            train_cmd(long_root, whole, 2), env=child_env(tmp_path / "cache_a"), stdout=log_a, stderr=log_a
        )
        run_b = subprocess.Popen(
            train_cmd(long_root, split, 2), env=child_env(tmp_path / "cache_b"), stdout=log_b, stderr=log_b
        )
        try:
            # Epoch 0 finished (checkpoint written) and the first step of epoch 1 logged: we are inside epoch 1.
            wait_for(
                lambda: any(r["kind"] == "step" and r["epoch"] == 1 for r in read_metrics(split / "metrics.jsonl")),
                run_b,
                150,
                "a step of the second epoch",
                tmp_path / "split.log",
            )
            run_b.send_signal(signal.SIGKILL)
            assert run_b.wait(30) == -signal.SIGKILL
        finally:
            if run_b.poll() is None:
                run_b.kill()

        # What the killed run left: the checkpoint and model of epoch 0, whole and safely loadable; no temporary.
        state = torch.load(split / "checkpoint.pt", map_location="cpu", weights_only=True)
        assert state["epoch"] == 0 and state["step"] == 2  # the kill fell inside epoch 1, as intended
        assert torch.load(split / "model.pt", map_location="cpu", weights_only=True)["epoch"] == 0
        assert sorted(p.name for p in split.iterdir() if p.name.endswith(".tmp")) == []
        left = read_metrics(split / "metrics.jsonl")
        assert [r["epoch"] for r in left if r["kind"] == "epoch"] == [0]
        assert any(r["kind"] == "step" and r["epoch"] == 1 for r in left)  # lines of the epoch that never finished

        resumed = subprocess.run(
            train_cmd(long_root, split, 2, resume=True),
            env=child_env(tmp_path / "cache_b"),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert "trained 2 epochs (4 steps)" in resumed.stdout
        assert run_a.wait(300) == 0, (tmp_path / "whole.log").read_text()[-3000:]

    assert_sources_unchanged(code)
    want, got = read_metrics(whole / "metrics.jsonl"), read_metrics(split / "metrics.jsonl")
    # The uninterrupted run: 2 epochs of 2 steps, steps 1 and 2 logged in epoch 0 (first and every 5th), 3 in 1.
    assert [(r["kind"], r["epoch"], r["step"]) for r in want] == [
        ("step", 0, 1),
        ("epoch", 0, 2),
        ("step", 1, 3),
        ("epoch", 1, 4),
    ]
    epoch_loss = [r["loss"] for r in want if r["kind"] == "epoch"]
    assert all(v > 0 for v in epoch_loss) and epoch_loss[0] != epoch_loss[1]
    # The resumed run's file reads as one clean run (the killed epoch's partial lines are gone) with equal numbers.
    assert_same_run(got, want)
    assert [r["loss"] for r in got if r["kind"] == "epoch"] == pytest.approx(epoch_loss, rel=1e-6)
    a = torch.load(whole / "checkpoint.pt", map_location="cpu", weights_only=True)
    b = torch.load(split / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert a["epoch"] == b["epoch"] == 1 and a["step"] == b["step"] == 4
    assert a["model"].keys() == b["model"].keys()
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), rtol=1e-5, atol=1e-7), k
    assert torch.load(split / "model.pt", map_location="cpu", weights_only=True)["epoch"] == 1


SAVER = """
import sys, time
from pathlib import Path
import torch
import sct_core.checkpoint as train

target, slow_after = Path(sys.argv[1]), int(sys.argv[2])
real_save = torch.save

def half_then_hang(obj, f):
    # Write half of the real bytes into the temporary file, then stall: the parent kills us right here.
    import io
    buf = io.BytesIO()
    real_save(obj, buf)
    data = buf.getvalue()
    f.write(data[: len(data) // 2])
    f.flush()
    print("writing", flush=True)
    time.sleep(600)

i = 0
while True:
    i += 1
    if i > slow_after > 0:
        torch.save = half_then_hang
    train._atomic_save({"i": i, "w": torch.full((1_000_000,), float(i))}, target)
    print(i, flush=True)
"""


def _saver(tmp_path: Path, target: Path, slow_after: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", SAVER, str(target), str(slow_after)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )


def _read_until(proc: subprocess.Popen, want: str) -> list[str]:
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line.strip())
        if lines[-1] == want:
            return lines
    pytest.fail(f"saver ended early (status {proc.wait()}): {proc.stderr.read()[-2000:] if proc.stderr else ''}")


def test_sigkill_inside_a_checkpoint_write_keeps_the_previous_checkpoint(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint.pt"
    tmp = tmp_path / ".checkpoint.pt.tmp"
    # Killed while the 4th save is half-way through writing its bytes.
    proc = _saver(tmp_path, target, slow_after=3)
    try:
        assert _read_until(proc, "writing") == ["1", "2", "3", "writing"]
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    state = torch.load(target, map_location="cpu", weights_only=True)
    assert state["i"] == 3 and bool((state["w"] == 3.0).all())
    # The half-written bytes exist, but only under the temporary name nothing reads.
    assert tmp.is_file() and 0 < tmp.stat().st_size < target.stat().st_size
    with pytest.raises(RuntimeError, match="zip archive"):  # it really is a cut-off checkpoint
        torch.load(tmp, map_location="cpu", weights_only=True)
    # The next save simply overwrites the stale temporary.
    _atomic_save({"i": 4, "w": torch.zeros(2)}, target)
    assert torch.load(target, weights_only=True)["i"] == 4 and not tmp.exists()


def test_sigkill_during_back_to_back_saves_never_corrupts(tmp_path: Path) -> None:
    """No instrumentation: saves in a tight loop (nearly all the time inside a write), killed at two moments."""
    target = tmp_path / "checkpoint.pt"
    for delay in (0.0, 0.021):
        proc = _saver(tmp_path, target, slow_after=0)
        try:
            lines = _read_until(proc, "2")
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            assert proc.wait(30) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                proc.kill()
        state = torch.load(target, map_location="cpu", weights_only=True)
        assert state["i"] >= int(lines[-1]) and bool((state["w"] == float(state["i"])).all())


def test_ctrl_c_inside_a_checkpoint_write_removes_the_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "model.pt"
    _atomic_save({"i": 1}, target)

    def interrupted_save(obj: object, f) -> None:
        f.write(b"partial bytes")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted_save)
    with pytest.raises(KeyboardInterrupt):
        _atomic_save({"i": 2}, target)
    monkeypatch.undo()
    assert torch.load(target, weights_only=True) == {"i": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]
