"""The viewer under a short load: two headless Chromium clients step frames and write audit actions for about 10 s;
every action must be a row of the audit database and nothing may error (server log, thread, traceback on stderr,
browser console or page). The driver is benchmarks/bench_viewer_load.py, which also times the frame switch under
load; timings are never asserted here."""

from __future__ import annotations

import importlib.util
import json
import logging
import sys
from pathlib import Path
from types import ModuleType

import pytest

from sct_core import kitti
from sct_viz.browser import CHROMIUM

from .conftest import SYNTH_SEQ

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_viewer_load.py"

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Chromium is not installed (scripts/setup.sh)")


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    pytest.importorskip("playwright.async_api")
    spec = importlib.util.spec_from_file_location("bench_viewer_load", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_the_error_capture_is_not_blind(bench: ModuleType) -> None:
    # The load test's "no errors" means something only if the capture sees the ways the server reports them.
    with bench.capture_errors() as errors:
        logging.getLogger("sct_viz.app").error("update of tab 0 failed")
        print("Task failed with exception:\nTraceback (most recent call last):\n  ...", file=sys.stderr)
    assert any("update of tab 0 failed" in e for e in errors)
    assert sum(e.startswith("stderr:") for e in errors) >= 2
    with bench.capture_errors() as quiet:
        logging.getLogger("sct_viz.app").info("a frame was drawn")
    assert quiet == []


@pytest.mark.slow
def test_two_clients_for_ten_seconds_lose_nothing(
    bench: ModuleType, synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    # At least one step and one action per client, however slow the machine: the test is of the audit path.
    summary = bench.run_load(seq, tmp_path / "audit.db", clients=2, seconds=10.0, seed=1, actions=(1, 2), at_least=1)
    print(json.dumps(summary))  # shown with -s or on failure: the numbers of this run
    assert not any(summary["n_errors"].values()), summary["errors"]
    assert summary["steps"] > 0 and summary["actions_issued"] > 0, summary
    assert summary["rows_found"] == summary["rows_matched"] == summary["actions_issued"], summary
    assert summary["ok"]
