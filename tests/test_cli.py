"""`sct-core` commands end to end on a synthetic root: output, resumability and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from sct_core.cli import run
from sct_core.data import cache_dir, resolve_root
from sct_core.outputs import atomic_write
from sct_core.synth import FORMAT_VERSION

from .conftest import SYNTH_FRAMES, SYNTH_SEQ


def test_info_json(synth_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["info", "--root", str(synth_root), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    s = report["sequences"][SYNTH_SEQ]
    assert s["frames"]["velodyne"] == SYNTH_FRAMES and s["frames"]["image_02"] == SYNTH_FRAMES
    assert s["label_counts"]["Car"] > 0 and report["root_origin"] == "--root"


def test_info_table_and_unknown_sequence(synth_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["info", "--root", str(synth_root)]) == 0
    out = capsys.readouterr().out
    assert f"{SYNTH_SEQ}: velodyne {SYNTH_FRAMES}" in out and "labels: Car" in out
    assert run(["info", "--root", str(synth_root), "--seq", "0004"]) == 2
    err = capsys.readouterr().err
    assert "0004" in err and f"available: {SYNTH_SEQ}" in err


def test_missing_root_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere"
    assert run(["info", "--root", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def test_prepare_is_resumable(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    assert run(["prepare", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--flow", "dis:ultrafast"]) == 0
    assert f"{SYNTH_FRAMES} now" in capsys.readouterr().out
    cache = cache_dir(synth_root) / "training" / SYNTH_SEQ
    assert len(list((cache / "depth").glob("*.png"))) == SYNTH_FRAMES
    assert len(list((cache / "flow-dis-ultrafast").glob("*.png"))) == SYNTH_FRAMES - 1
    assert len(list((cache / "tracks-dis-ultrafast-K3").glob("*.npz"))) == SYNTH_FRAMES - 3
    (cache / "depth" / "000002.png").unlink()  # as if interrupted
    assert run(["prepare", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--flow", "dis:ultrafast"]) == 0
    assert "1 now" in capsys.readouterr().out
    assert run(["prepare", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--flow", "dis:slow"]) == 2
    assert "dis:slow" in capsys.readouterr().err


def test_two_writers_of_one_cache_file_do_not_collide(tmp_path: Path) -> None:
    """Two training runs started together prepare the same cache: each write goes through its own temporary
    file, so neither renames the other's away, and a writer that fails leaves nothing behind."""
    target = tmp_path / "seq" / "meta.json"
    both_written = threading.Barrier(2, timeout=10)
    errors: list[BaseException] = []

    def write(text: str) -> None:
        def writer(tmp: Path) -> None:
            tmp.write_text(text)
            both_written.wait()  # both temporary files exist before either is renamed

        try:
            atomic_write(target, writer)
        except BaseException as e:  # noqa: BLE001 - reported by the assertion below
            errors.append(e)

    threads = [threading.Thread(target=write, args=(t,)) for t in ('{"a": 1}', '{"a": 2}')]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and json.loads(target.read_text()) in ({"a": 1}, {"a": 2})
    assert [f.name for f in target.parent.iterdir()] == ["meta.json"]

    def failing(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, failing)
    assert [f.name for f in target.parent.iterdir()] == ["meta.json"] and "half" not in target.read_text()


def test_synth_rejects_bad_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["synth", "--out", str(tmp_path), "--seqs", "0000", "--frames", "1"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert not (tmp_path / "training").exists()


def test_root_resolution_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCT_DATA", str(tmp_path / "data"))
    monkeypatch.delenv("SCT_KITTI_ROOT", raising=False)
    default = resolve_root(None)
    assert default.origin == "default" and default.path == tmp_path / "data" / f"kitti_synth_v{FORMAT_VERSION}"
    env_root = tmp_path / "kitti"
    (env_root / "training" / "velodyne").mkdir(parents=True)  # a tracking root, with no sequence yet
    monkeypatch.setenv("SCT_KITTI_ROOT", str(env_root))
    assert resolve_root(None).path == env_root and resolve_root(None).origin == "SCT_KITTI_ROOT"
    assert resolve_root(env_root).origin == "--root"
    # A folder of another layout is refused naming the setting that gave it (here: none of KITTI's).
    with pytest.raises(ValueError, match="^--root .* holds no KITTI data"):
        resolve_root(tmp_path)
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("SCT_KITTI_ROOT", str(tmp_path / "empty"))
    with pytest.raises(ValueError, match="^SCT_KITTI_ROOT .* is an empty folder"):
        resolve_root(None)


def test_help_for_every_command() -> None:
    for cmd in ("info", "synth", "prepare"):
        out = subprocess.run([sys.executable, "-m", "sct_core", cmd, "--help"], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert "--root" in out.stdout or "--out" in out.stdout


def test_core_does_not_import_the_viewer_stack() -> None:
    code = (
        "import sys, sct_core.cli, sct_core.synth.generate, sct_core.prepare, sct_core.bev;"
        "bad = [m for m in ('viser', 'open3d', 'trimesh', 'matplotlib', 'sct_viz') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_pseudo_gt_command_writes_results_traces_and_summary(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sct_core import kitti
    from sct_core.pseudo_gt import Trace

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "pgt"
    assert run(["pseudo-gt", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "pseudo-gt 0010 (sampled)" in text and "precision" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "sampled" and summary["model"] == "untrained"
    assert summary["n_frames"] == SYNTH_FRAMES - 3 and summary["seconds_per_frame"] > 0
    assert summary["n_positive"] + summary["n_negative"] == 60 * summary["n_frames"]
    assert set(summary["quality"]["precision"]) == {"Vehicle", "Pedestrian", "Cyclist", "all"}
    traces = [Trace.load(f) for f in sorted((out / "traces" / SYNTH_SEQ).glob("*.npz"))]
    ignored = sum(int(t.arrays["ignored"].sum()) for t in traces)
    assert all(not (t.arrays["ignored"] & t.arrays["positive"]).any() for t in traces)  # no U+ is ignored
    ig = summary["quality"]["ignored"]
    assert summary["n_ignored"] == ignored == ig["n_ignored"]
    n_neg = ig["n_negative_in_static_gt"] + ig["n_negative_outside_gt"]
    assert 0 < n_neg <= summary["n_negative"]
    if ignored:
        assert 0.0 <= ig["precision_static"] <= ig["precision"] <= 1.0
    trace = traces[0]
    assert trace.meta["frame"] == 0 and trace.arrays["pixel_index"].shape == (60,)
    assert trace.arrays["box_cam"].shape == (60, 3, 4, 7)
    labels = kitti.read_labels(out / f"{SYNTH_SEQ}.txt")
    assert len(labels) == summary["n_positive"]
    assert run(["pseudo-gt", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--out", str(out), "--frames", "5:9"]) == 2
    assert "--frames" in capsys.readouterr().err


def test_frame_ranges_open_and_closed() -> None:
    from sct_core.data import parse_frames

    assert parse_frames("5:", open_end=True) == (5, None, 1)
    assert parse_frames(":20", open_end=True) == (0, 20, 1)
    assert parse_frames("0:30:3") == (0, 30, 3)
    for bad, open_end in (("5:", False), ("4:2", True), ("x:3", True), ("1:2:0", False)):
        with pytest.raises(ValueError, match="--frames must be"):
            parse_frames(bad, open_end=open_end)


def test_a_ctrl_c_that_surfaces_as_a_system_error_is_an_interruption(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A Ctrl-C landing in Python code that C code called (os.fspath of a Path inside np.fromfile) reaches the
    command as a SystemError caused by the KeyboardInterrupt: pseudo-gt still stops with status 130 and its one-line
    account of the traces kept; any other SystemError is not taken for one."""
    import sct_core.pseudo_gt_job as job
    from sct_core.workers import is_interrupt

    def interrupted(*_args: object, **_kwargs: object) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<function PurePath.__str__> returned a result with an exception set") from exc

    monkeypatch.setattr(job, "_frame_trace", interrupted)
    out = tmp_path / "pgt"
    assert run(["pseudo-gt", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("sct-core: interrupted: traces of 0 of 1 frames kept in "), err
    assert "SystemError" not in err

    def broken(*_args: object, **_kwargs: object) -> None:
        raise SystemError("a bug, not a Ctrl-C")

    monkeypatch.setattr(job, "_frame_trace", broken)
    with pytest.raises(SystemError, match="a bug"):
        run(["pseudo-gt", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--out", str(tmp_path / "pgt2")])
    assert is_interrupt(KeyboardInterrupt()) and not is_interrupt(SystemError("x")) and not is_interrupt(ValueError())


_HELD_AFTER_A_FREED_TENSOR = """
import ctypes, sys
import torch
from sct_core.workers import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
class MallInfo2(ctypes.Structure):  # <malloc.h>, glibc 2.33 and later
    names = "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"
    _fields_ = [(name, ctypes.c_size_t) for name in names.split()]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
torch.empty(16 << 20).fill_(1.0)  # 64 MB, freed at once
print(kept, libc.mallinfo2().fordblks)  # the bytes malloc holds free for the next allocation
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc is Linux's")
def test_commands_keep_a_freed_tensor_s_memory_for_the_next_one() -> None:
    """Under the commands' allocator setting a freed 64 MB tensor's memory stays in malloc's free lists for the next
    tensor; by default glibc unmaps it (it was mapped on its own) and the next one faults its pages in afresh."""
    got = {}
    for mode in ("keep", "default"):
        out = subprocess.run(
            [sys.executable, "-c", _HELD_AFTER_A_FREED_TENSOR, mode], capture_output=True, text=True, check=True
        )
        kept, free_bytes = out.stdout.split()
        got[mode] = (kept == "True", int(free_bytes))
    assert got["keep"][0] and got["keep"][1] >= 64 << 20, got
    assert not got["default"][0] and got["default"][1] < 32 << 20, got
