"""benchmarks/gpu_check.sh, the prepared GPU check of the paper's preset, runs every case on the CPU (tiny preset,
2 steps a case) and writes the figures and the table it promises: the suite cannot rot between GPU sessions."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import SYNTH_SEQ

REPO = Path(__file__).resolve().parents[1]


def _gpu_check_module():
    spec = importlib.util.spec_from_file_location("gpu_check", REPO / "benchmarks" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_step_frames_counts_the_short_last_batch_of_each_epoch() -> None:
    step_frames = _gpu_check_module().step_frames
    assert step_frames(10, 4, 5) == [4, 4, 2, 4, 4]
    assert step_frames(1, 4, 3) == [1, 1, 1]
    assert step_frames(8, 4, 2) == [4, 4]


@pytest.mark.slow
def test_gpu_check_runs_every_case_on_the_cpu(synth_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = {**os.environ, "PYTHON": sys.executable, "SCT_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    env.pop("OUT", None)
    cmd = ["bash", "benchmarks/gpu_check.sh", "--device", "cpu", "--steps", "2", "--out", str(out)]
    cmd += ["--data", str(synth_root), "--seqs", SYNTH_SEQ, "--case-budget", "120", "--total-budget", "280"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    log = (out / "gpu_check.log").read_text()[-3000:] if (out / "gpu_check.log").is_file() else ""
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}\n{log}"

    table = (out / "gpu_check.txt").read_text()
    assert proc.stdout.rstrip().endswith(table.rstrip())  # the table is printed last
    assert table.rstrip().splitlines()[-1].endswith("all passed")
    res = json.loads((out / "gpu_check.json").read_text())
    assert res["failed"] == [] and res["device"] == "cpu" and res["preset"] == "tiny"
    cases = res["cases"]
    for batch in (1, 2, 4):
        c = cases[f"train_b{batch}"]
        assert c["steps"] == 2 and c["steps_per_s"] > 0 and c["frames_per_s"] > 0
        assert all(math.isfinite(x) for x in c["losses"])
        parts = [c[k] for k in ("data_seconds", "forward_seconds", "pgt_seconds", "backward_seconds")]
        assert all(p is not None and p >= 0 for p in parts)
        for r in c["rows"]:  # the trainer's own split of each step lies inside the step
            assert 0 < r["forward_seconds"] + r["pgt_seconds"] + r["backward_seconds"] <= r["seconds"]
        assert f"train_b{batch}" in table
    cmp = cases["loss_compare"]
    assert cmp["amp_on"]["passed"] and cmp["amp_on"]["rel_diff"][0] <= cmp["amp_on"]["rtol_step1"]
    assert cmp["amp_on"]["losses"][0] == pytest.approx(cmp["cpu"][0], rel=1e-4)
    tr = cases["torchrun_resume"]
    assert tr["passed"] and tr["epochs"] == [0, 1, 2] and tr["killed_at_step"] >= 1
    assert cases["ddp"]["passed"] and cases["ddp"]["backend"] == "gloo"
    assert cases["pseudo_gt"]["frames"] >= 1 and cases["pseudo_gt"]["seconds_per_frame"] > 0  # frames with K after
    assert cases["predict"]["cli_ok"] and cases["predict"]["cli_frames"] == 2
    assert cases["predict"]["seconds_per_frame"] > 0
    assert res["projection"]["hours_one_card"] == pytest.approx(8 * res["projection"]["hours_eight_cards"])


def test_a_case_over_its_budget_is_stopped_with_what_it_started(tmp_path: Path) -> None:
    """One hung case costs its budget alone: it and the processes it started are killed, the case is marked."""
    module = _gpu_check_module()
    args = module.parse_args(["--device", "cpu", "--case-budget", "1", "--out", str(tmp_path)])
    check = module.Check(args, tmp_path, tmp_path)
    script = "import subprocess, sys, time; subprocess.Popen(['sleep', '60'], start_new_session=True); time.sleep(60)"
    assert check.run("hung", [sys.executable, "-c", script]) is None
    check.log.close()
    assert check.results["cases"]["hung"]["error"].startswith("timed out after 1 s")
    assert "FAILED: timed out" in (tmp_path / "gpu_check.log").read_text()
