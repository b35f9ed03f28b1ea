"""Misuse of `sct-core prepare` and its cache: stale tracks, flow of the wrong size, damaged files, killed runs.

The tracks are keyed by the flow they came from (two folders named ``raft`` never share them), flow that does not
fit the images is refused before anything is written, a cache file cut short or damaged inside is recomputed
(never an error, never a wrong value), worker processes die with a parent killed outright, and the options are
checked before any work. The misuse of the other commands is tests/test_misuse.py's.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.cli import run
from sct_core.data import cache_dir
from sct_core.depth import read_depth_png
from sct_core.flow import flow_folder_stamp, read_flow_png, write_flow_png
from sct_core.prepare import PreparedSequence, prepare_sequence
from sct_core.track import Tracks
from sct_core.workers import die_with_parent

from .conftest import SYNTH_FRAMES, SYNTH_SEQ
from .misuse import fails

K = 3  # prepare's default (the pseudo-GT's K): with SYNTH_FRAMES = 4 frames, frame 0 alone has tracks


@pytest.fixture
def cache(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The synthetic sequence's prepared-data folder, under tmp_path (SCT_CACHE); nothing there yet."""
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    return cache_dir(synth_root) / "training" / SYNTH_SEQ


def _prepare(root: Path, capsys: pytest.CaptureFixture[str], *options: str) -> dict:
    """``sct-core prepare`` of the synthetic sequence: exit 0, no error line; returns its meta.json."""
    capsys.readouterr()
    assert run(["prepare", "--root", str(root), "--seq", SYNTH_SEQ, *options]) == 0, capsys.readouterr().err
    return json.loads((cache_dir(root) / "training" / SYNTH_SEQ / "meta.json").read_text())


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], *named: str) -> str:
    """``sct-core argv`` refused: :func:`tests.misuse.fails`."""
    return fails(run, "sct-core", argv, capsys, *named)


def _flow_folder(folder: Path, flows: list[np.ndarray]) -> Path:
    """``folder/NNNNNN.png``: one KITTI flow PNG of each (H, W, 2) flow, valid everywhere."""
    for t, flow in enumerate(flows):
        write_flow_png(folder / f"{t:06d}.png", flow)
    return folder


def _sequence(root: Path) -> kitti.TrackingSequence:
    return kitti.KittiTracking(root).sequence(SYNTH_SEQ)


# ----------------------------------------------------------------------------------------- tracks of which flow
def test_tracks_are_keyed_by_the_flow_folder_not_its_name(
    synth_root: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two folders named ``raft`` with different flow get tracks of their own (another key, other positions);
    a second run of the first computes nothing, and a rewritten file of it makes its tracks anew."""
    exact = synth_root / "training" / "flow_02" / SYNTH_SEQ
    true_flows = [read_flow_png(exact / f"{t:06d}.png")[0] for t in range(SYNTH_FRAMES - 1)]
    a = _flow_folder(tmp_path / "A" / "raft", [np.zeros_like(f) for f in true_flows])
    b = _flow_folder(tmp_path / "B" / "raft", true_flows)
    meta_a = _prepare(synth_root, capsys, "--flow", str(a))
    assert meta_a["tracks_now"] == 1 and meta_a["flow_key"].startswith("raft-")
    meta_b = _prepare(synth_root, capsys, "--flow", str(b))
    assert meta_b["tracks_now"] == 1 and meta_b["flow_key"].startswith("raft-")
    assert meta_b["flow_key"] != meta_a["flow_key"]
    tracks_a = Tracks.load(str(cache / f"tracks-{meta_a['flow_key']}-K{K}" / "000000.npz"))
    tracks_b = Tracks.load(str(cache / f"tracks-{meta_b['flow_key']}-K{K}" / "000000.npz"))
    assert tracks_a.positions.shape != tracks_b.positions.shape or not np.allclose(
        tracks_a.positions, tracks_b.positions
    )
    again = _prepare(synth_root, capsys, "--flow", str(a))
    assert again["tracks_now"] == 0 and again["tracks_before"] == 1 and again["flow_key"] == meta_a["flow_key"]
    # The same flow written again (a new modification time): new tracks, under a new key.
    first = a / "000000.png"
    write_flow_png(first, np.zeros_like(true_flows[0]))
    st = first.stat()
    os.utime(first, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    rewritten = _prepare(synth_root, capsys, "--flow", str(a))
    assert rewritten["tracks_now"] == 1 and rewritten["flow_key"] not in (meta_a["flow_key"], meta_b["flow_key"])


def test_flow_of_another_size_is_refused_before_anything_is_written(
    synth_root: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Flow computed on 1240 x 370 crops of the 1242 x 375 images: exit 2 naming the first flow file and both
    sizes; the cache holds nothing (no depth, no tracks)."""
    raft = _flow_folder(tmp_path / "raft", [np.zeros((370, 1240, 2), np.float32)] * (SYNTH_FRAMES - 1))
    argv = ["prepare", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--flow", str(raft)]
    _fails(argv, capsys, str(raft / "000000.png"), "1240 x 370", "1242 x 375")
    assert not cache.exists() or not any(cache.rglob("*"))


# ------------------------------------------------------------------------------------------ damaged cache files
def _flip_byte(path: Path, offset: int) -> None:
    """Invert one byte of ``path`` in place (damage that leaves its length, head and tail as they were)."""
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def _npz_member_data(path: Path, name: str) -> tuple[int, int]:
    """(offset, size) of the stored bytes of member ``name`` of an uncompressed ``.npz``."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(name)
    with path.open("rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)  # the local file header; its name and extra field follow
    name_len, extra_len = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


def _same_tracks(a: Tracks, b: Tracks) -> bool:
    return np.array_equal(a.point_index, b.point_index) and np.array_equal(a.positions, b.positions)


def test_prepare_recomputes_cache_files_cut_short(
    synth_root: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A tracks file, a depth PNG, a flow PNG and poses.npy cut to half their length: the next prepare exits 0,
    counts the 4 files in ``cache_files_repaired`` and leaves each whole, holding what it held before."""
    _prepare(synth_root, capsys, "--flow", "dis:ultrafast")
    files = {
        "tracks": cache / f"tracks-dis-ultrafast-K{K}" / "000000.npz",
        "depth": cache / "depth" / "000001.png",
        "flow": cache / "flow-dis-ultrafast" / "000001.png",
        "poses": cache / "poses.npy",
    }
    original = {key: shutil.copy(path, tmp_path / f"original-{key}{path.suffix}") for key, path in files.items()}
    for path in files.values():
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    meta = _prepare(synth_root, capsys, "--flow", "dis:ultrafast")
    assert meta["cache_files_repaired"] == 4 and meta["prepared_now"] == 1 and meta["tracks_now"] == 1
    assert "recomputed 4 damaged cache file(s)" in capsys.readouterr().out
    assert _same_tracks(Tracks.load(str(files["tracks"])), Tracks.load(str(original["tracks"])))
    assert np.array_equal(read_depth_png(files["depth"]), read_depth_png(original["depth"]))
    for got, want in zip(read_flow_png(files["flow"]), read_flow_png(original["flow"]), strict=True):
        assert np.array_equal(got, want)
    assert np.array_equal(np.load(files["poses"]), np.load(original["poses"]))
    assert _prepare(synth_root, capsys, "--flow", "dis:ultrafast")["cache_files_repaired"] == 0


def test_readers_recompute_and_rewrite_files_damaged_inside(
    synth_root: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One byte inverted inside a depth PNG, a flow PNG and a tracks member (the cheap check passes, decoding
    fails) and poses.npy cut short: each reader returns the values of the whole file (the depth and flow it
    recomputes within their PNGs' steps) and writes the file anew."""
    _prepare(synth_root, capsys, "--flow", "dis:ultrafast")
    prepared = PreparedSequence(_sequence(synth_root), cache, "dis:ultrafast")
    depth_file, flow_file, tracks_file = prepared.depth_path(1), prepared.flow_path(1), prepared.tracks_path(0, K)
    assert flow_file is not None
    depth_before, (flow_before, valid_before) = read_depth_png(depth_file), read_flow_png(flow_file)
    tracks_before, poses_before = Tracks.load(str(tracks_file)), np.load(cache / "poses.npy")
    for png in (depth_file, flow_file):
        _flip_byte(png, png.stat().st_size // 2)
    start, size = _npz_member_data(tracks_file, "positions.npy")
    _flip_byte(tracks_file, start + size - 4)  # the last float of the positions: past the .npy header
    (cache / "poses.npy").write_bytes((cache / "poses.npy").read_bytes()[:100])
    assert all(prepared.is_cached(path) for path in (depth_file, flow_file, tracks_file))
    for read_png, png in ((read_depth_png, depth_file), (read_flow_png, flow_file)):
        with pytest.raises(ValueError, match="not a readable image"):  # libpng: a chunk's CRC fails
            read_png(png)
    with pytest.raises(ValueError, match="CRC"):
        Tracks.load(str(tracks_file))

    depth = prepared.depth(1)  # exact depth; its PNG holds it to 1/512 m
    assert np.abs(depth - depth_before).max() <= 1 / 512 + 1e-6
    assert np.array_equal(read_depth_png(depth_file), depth_before)
    flow, valid = prepared.flow(1)  # DIS's float flow; its PNG holds it to 1/128 px
    assert np.array_equal(valid, valid_before) and np.abs(flow - flow_before).max() <= 1 / 128 + 1e-6
    assert np.array_equal(read_flow_png(flow_file)[0], flow_before)
    assert _same_tracks(prepared.tracks(0, K), tracks_before)  # from the depth and flow files, rewritten whole
    assert _same_tracks(Tracks.load(str(tracks_file)), tracks_before)
    assert np.array_equal(prepared.T_w_cam, poses_before)
    assert np.array_equal(np.load(cache / "poses.npy"), poses_before)


def test_tracks_load_of_a_file_cut_short_names_it(tmp_path: Path) -> None:
    """A truncated tracks file: ValueError naming the file (not zipfile's BadZipFile), and the cheap check fails."""
    path = tmp_path / "000000.npz"
    Tracks(np.arange(5), np.zeros((K + 1, 5, 3), np.float32), np.ones(5, bool)).save(str(path))
    assert Tracks.file_is_whole(str(path)) and Tracks.load(str(path)).K == K
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(ValueError, match="not a readable tracks file") as info:
        Tracks.load(str(path))
    assert str(path) in str(info.value) and not Tracks.file_is_whole(str(path))


# --------------------------------------------------------------------------------------- workers die with it
def _children_of() -> dict[int, list[int]]:
    """Parent pid -> pids of its children, from /proc/<pid>/stat."""
    tree: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()  # after "pid (comm)": state, ppid, ...
        except OSError:
            continue  # ended meanwhile
        tree.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    return tree


def _descendants(pid: int) -> set[int]:
    tree, found, todo = _children_of(), set(), [pid]
    while todo:
        for child in tree.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _running(pid: int) -> bool:
    """Whether ``pid`` is a process that has not exited (a zombie waiting to be reaped has)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def _long_root(synth_root: Path, root: Path, frames: int) -> Path:
    """A user root of ``frames`` frames: the synthetic scans and images linked in turn, their OxTS rows repeated."""
    split = root / "training"
    for sub, ext in (("velodyne", "bin"), ("image_02", "png")):
        (split / sub / SYNTH_SEQ).mkdir(parents=True)
        for t in range(frames):
            source = synth_root / "training" / sub / SYNTH_SEQ / f"{t % SYNTH_FRAMES:06d}.{ext}"
            (split / sub / SYNTH_SEQ / f"{t:06d}.{ext}").symlink_to(source)
    for sub in ("calib", "oxts"):
        (split / sub).mkdir()
    shutil.copy(synth_root / "training" / "calib" / f"{SYNTH_SEQ}.txt", split / "calib")
    rows = (synth_root / "training" / "oxts" / f"{SYNTH_SEQ}.txt").read_text().splitlines()
    (split / "oxts" / f"{SYNTH_SEQ}.txt").write_text("\n".join(rows[t % len(rows)] for t in range(frames)) + "\n")
    return root


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's; a no-op elsewhere")
def test_workers_die_when_prepare_is_killed(synth_root: Path, tmp_path: Path) -> None:
    """``kill -9`` of ``prepare --workers 2``: its worker processes are gone within 10 s, none left holding memory
    and cores (they would wait on their call queue for ever)."""
    root = _long_root(synth_root, tmp_path / "kitti", frames=40)
    script = Path(sys.executable).with_name("sct-core")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "sct_core"]
    command += ["prepare", "--root", str(root), "--seq", SYNTH_SEQ, "--workers", "2", "--flow", "dis:medium"]
    env = {**os.environ, "SCT_CACHE": str(tmp_path / "cache")}
    log = tmp_path / "stderr.txt"
    workers: set[int] = set()
    with log.open("w") as err:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=err, env=env)
    try:
        deadline = time.monotonic() + 60
        while len(workers) < 2:
            assert proc.poll() is None, f"prepare ended before its workers were seen: {log.read_text()}"
            assert time.monotonic() < deadline, "no worker processes within 60 s"
            time.sleep(0.02)
            workers = _descendants(proc.pid)
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while any(_running(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _running(pid)], "workers outlived the killed prepare"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in workers:  # the test's own leftovers, if it failed
            if _running(pid):
                os.kill(pid, signal.SIGKILL)


def _pdeathsig() -> int:
    """This process's parent-death signal (prctl PR_GET_PDEATHSIG), 0 for none."""
    sig = ctypes.c_int(0)
    ctypes.CDLL(None, use_errno=True).prctl(2, ctypes.byref(sig), 0, 0, 0)
    return sig.value


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's; a no-op elsewhere")
def test_die_with_parent_arms_worker_processes_only() -> None:
    """In a pool worker's initializer ``die_with_parent`` asks for SIGKILL when the parent dies; in a process that
    is no multiprocessing child (this one) it changes nothing."""
    before = _pdeathsig()
    die_with_parent()
    assert _pdeathsig() == before
    with ProcessPoolExecutor(1, initializer=die_with_parent) as pool:
        assert pool.submit(_pdeathsig).result(timeout=60) == signal.SIGKILL
    with ProcessPoolExecutor(1) as pool:  # without it: none (the kernel clears it at fork)
        assert pool.submit(_pdeathsig).result(timeout=60) == 0


# -------------------------------------------------------------------------------------------------- options
def test_prepare_options_are_checked_before_anything_is_written(
    synth_root: Path, cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--workers below 1, --K below 1 or not less than the sequence's frames: exit 2 naming the option (and the
    frame count); the library refuses the same numbers; no cache folder is made."""
    base = ["prepare", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--flow", "dis:ultrafast"]
    _fails([*base, "--workers", "0"], capsys, "--workers", "got 0")
    _fails([*base, "--workers", "-1"], capsys, "--workers", "got -1")
    _fails([*base, "--K", "0"], capsys, "--K", "got 0")
    _fails([*base, "--K", "1000"], capsys, "--K", f"{SYNTH_FRAMES} frames", "got 1000")
    with pytest.raises(ValueError, match="--workers"):
        prepare_sequence(_sequence(synth_root), cache, "dis:ultrafast", workers=0, progress=False)
    with pytest.raises(ValueError, match="--K"):
        prepare_sequence(_sequence(synth_root), cache, "dis:ultrafast", progress=False, K=0)
    assert not (tmp_path / "cache").exists()


# ---------------------------------------------------------------------------------------------------- stamp
def test_flow_folder_stamp_follows_the_files_and_the_path(tmp_path: Path) -> None:
    """The stamp changes with a flow file added, touched or of another size, not with other files; two folders
    of identical files (times included) at different paths differ."""
    flow = np.zeros((8, 10, 2), np.float32)
    a = _flow_folder(tmp_path / "A" / "raft", [flow, flow])
    stamp = flow_folder_stamp(a)
    assert len(stamp) == 10 and flow_folder_stamp(a) == stamp
    (a / "notes.txt").write_text("computed with RAFT-sintel\n")
    assert flow_folder_stamp(a) == stamp
    b = Path(shutil.copytree(a, tmp_path / "B" / "raft"))  # copy2: same names, sizes and times
    assert flow_folder_stamp(b) != stamp
    first = a / "000000.png"
    st = first.stat()
    os.utime(first, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # touched: same bytes, later time
    touched = flow_folder_stamp(a)
    assert touched != stamp
    other = np.random.default_rng(0).normal(size=flow.shape).astype(np.float32)
    write_flow_png(first, other)  # rewritten with other flow, at the touched time: the size tells
    os.utime(first, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert first.stat().st_size != st.st_size and flow_folder_stamp(a) not in (stamp, touched)
    rewritten = flow_folder_stamp(a)
    write_flow_png(a / "000002.png", flow)
    assert flow_folder_stamp(a) not in (stamp, touched, rewritten)


def test_tracks_are_the_same_whether_depth_and_flow_were_cached_or_not(synth_root: Path, tmp_path: Path) -> None:
    """The cache stores depth in 1/256 m and flow in 1/64 px steps; values computed for a frame not cached yet are
    given in the same steps, so the tracks of a frame do not depend on whether prepare ran before."""
    seq = _sequence(synth_root)
    fresh = PreparedSequence(seq, tmp_path / "fresh", "dis:ultrafast")
    before = fresh.compute_tracks(0, 3)
    assert not (tmp_path / "fresh").exists()  # nothing was cached by computing
    prepare_sequence(seq, tmp_path / "cached", "dis:ultrafast", progress=False, K=None)
    cached = PreparedSequence(seq, tmp_path / "cached", "dis:ultrafast")
    assert cached.depth_path(1).is_file() and cached.flow_path(1).is_file()
    np.testing.assert_array_equal(fresh.depth(1), cached.depth(1))
    np.testing.assert_array_equal(fresh.flow(1)[0], cached.flow(1)[0])
    after = cached.compute_tracks(0, 3)
    np.testing.assert_array_equal(before.point_index, after.point_index)
    np.testing.assert_array_equal(before.positions, after.positions)
    np.testing.assert_array_equal(before.valid, after.valid)
