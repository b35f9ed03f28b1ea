"""Misuse of `sct-viz`, as a careless user commits it: nothing lost, no wrong report with exit 0, no traceback.

Each refusal asserts exit status 2, one line on stderr naming the culprit (the option or the file), no traceback,
and that every input is byte for byte what it was. The audit store's own refusals of foreign or corrupt files are
tests/test_audit.py's; binding and hostile browsers tests/test_security.py's.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import pytest

from sct_viz.audit import AuditStore, is_export
from sct_viz.cli import run

from .conftest import SYNTH_SEQ
from .misuse import fails, snapshot
from .net import free_port

REPO = Path(__file__).resolve().parents[1]
CLI = "import sys; from sct_viz.cli import run; sys.exit(run(sys.argv[1:]))"  # sct-viz in a fresh interpreter


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], *named: str) -> str:
    """``sct-viz argv`` refused: :func:`tests.misuse.fails`."""
    return fails(run, "sct-viz", argv, capsys, *named)


def _nothing_listens(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


@pytest.fixture(autouse=True)
def _own_folders(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The prepared-data cache and the default audit database in tmp_path, never the user's."""
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("SCT_DATA", str(tmp_path / "data"))


@pytest.fixture
def no_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """`serve` past its checks would serve forever: its App fails the test instead (run() lets it through)."""
    import sct_viz.app

    def refuse(*_a: object, **_kw: object) -> None:
        raise AssertionError("sct-viz serve got past its checks and started a server")

    monkeypatch.setattr(sct_viz.app, "App", refuse)


@pytest.fixture
def root(synth_root: Path, tmp_path: Path) -> Path:
    """A copy of the synthetic root to damage."""
    return Path(shutil.copytree(synth_root, tmp_path / "root", symlinks=True))


@contextmanager
def _read_only(folder: Path) -> Iterator[None]:
    """``folder`` (and the files in it) read-only, for real. Root writes a 0444 file and creates files in a 0555
    folder, so there permission bits prove nothing: as root the folder becomes a read-only bind mount (EROFS
    stops root too); as another user the bits do."""
    files = [p for p in folder.iterdir() if p.is_file()]
    if os.geteuid() != 0:
        for p in files:
            p.chmod(0o444)
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)
            for p in files:
                p.chmod(0o644)
        return
    mounted = False
    try:
        subprocess.run(["mount", "--bind", str(folder), str(folder)], check=True, capture_output=True)
        mounted = True
        subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        if mounted:
            subprocess.run(["umount", str(folder)], check=False)
        pytest.skip(f"root without the privilege to mount a read-only folder ({exc}): no file is read-only to root")
    try:
        yield
    finally:
        # A file the process still holds open (an SQLite handle not yet collected) makes the mount busy: collect,
        # then detach it lazily if it is still busy, so that no mount outlives the test.
        gc.collect()
        if subprocess.run(["umount", str(folder)], check=False, capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(folder)], check=True, capture_output=True)


# --------------------------------------------------------------------------------------------- audit database
def test_serve_refuses_an_audit_database_it_cannot_write(
    synth_root: Path, tmp_path: Path, no_server: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """A read-only database, a read-only folder where the database would be created, and a folder path through a
    regular file: each is refused at start, naming --audit-db and the file, before a server listens, and nothing
    is written or created."""
    folder = tmp_path / "ro"
    folder.mkdir()
    db = folder / "audit.db"
    AuditStore(db).close()
    port = free_port()
    base = ["serve", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--port", str(port)]
    before = snapshot(folder)
    with _read_only(folder):
        _fails([*base, "--audit-db", str(db)], capsys, "--audit-db", str(db), "read-only")
        _fails([*base, "--audit-db", str(folder / "new.db")], capsys, "--audit-db", str(folder / "new.db"))
    assert snapshot(folder) == before and sorted(os.listdir(folder)) == ["audit.db"]
    assert _nothing_listens(port)
    blocker = tmp_path / "a_file"
    blocker.write_text("keep\n")
    _fails([*base, "--audit-db", str(blocker / "audit.db")], capsys, "--audit-db", "cannot create its folder")
    assert blocker.read_text() == "keep\n"


class _Handle:
    """A viser GUI handle: it holds what the session sets (value, options, visible, content)."""

    def __init__(self, *args: object, **kw: object) -> None:
        self.content = args[0] if args else ""
        self.value = kw.get("initial_value", args[1] if len(args) > 1 else None)
        choices = kw.get("options", args[1] if len(args) > 1 else ())
        self.options = list(choices) if isinstance(choices, list | tuple) else []
        self.visible = kw.get("visible", True)
        self.min, self.max = kw.get("min", 0), kw.get("max", 1)

    def __enter__(self) -> _Handle:
        return self

    def __exit__(self, *_exc: object) -> None:
        pass

    def on_update(self, _cb: object) -> None:
        pass

    def on_click(self, _cb: object) -> None:
        pass

    def remove(self) -> None:
        self.visible = False


class _Gui:
    def __getattr__(self, _name: str) -> object:  # add_markdown, add_button, add_folder, ...
        return _Handle


class _Tab:
    """A browser tab as the session sees it: its GUI and scene, its notifications; no websocket."""

    client_id = 7

    def __init__(self) -> None:
        self.gui = _Gui()
        self.scene = SimpleNamespace(on_click=lambda: lambda _cb: None)
        self.notifications: list[_Handle] = []

    def add_notification(self, title: str, body: str, **_kw: object) -> _Handle:
        self.notifications.append(_Handle(f"{title}: {body}"))
        return self.notifications[-1]


def test_a_failed_audit_write_stays_pending_until_retry_saves_it(synth_root: Path, tmp_path: Path) -> None:
    """Another process holds the database's write lock (as root or not, SQLite waits, then gives up): the click on
    an audit button says "not saved" in the tab, keeps the action pending and shows Retry; once the lock is free,
    Retry (``save_pending``) writes it with the time of the click."""
    from sct_core import kitti
    from sct_viz.app import App, Session

    db = tmp_path / "audit.db"
    app = App(kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ), port=free_port(), audit_db=db)
    holder = sqlite3.connect(db, isolation_level=None)
    try:
        assert app.audit is not None
        # The store waits 10 s for another process's lock, as it should; the test does not need to wait as long.
        app.audit._conn.execute("PRAGMA busy_timeout = 200")  # type: ignore[union-attr]
        session = Session(app, _Tab())
        assert session.retry.visible is False
        holder.execute("BEGIN IMMEDIATE")  # another process's write transaction
        session.select_box("gt:0")
        session.audit("flag_wrong_box")
        text = session.audit_md.content
        assert "**not saved:**" in text and "another process holds its write lock" in text and str(db) in text
        assert [p.args["action"] for p in session.pending] == ["flag_wrong_box"] and session.retry.visible
        assert "Audit action not saved" in session.client.notifications[-1].content  # type: ignore[attr-defined]
        assert holder.execute("SELECT COUNT(*) FROM actions").fetchone() == (0,)
        clicked_at = session.pending[0].args["time_s"]
        session.save_pending()  # still locked: still pending, nothing lost
        assert len(session.pending) == 1 and session.retry.visible
        holder.execute("ROLLBACK")
        session.save_pending()  # the Retry button's handler
        assert session.pending == [] and not session.retry.visible and "saved #1" in session.audit_md.content
        rows = app.audit.actions()
        assert [(r["box"], r["action"], r["client"]) for r in rows] == [("gt:0", "flag_wrong_box", "tab-7")]
        assert rows[0]["time"] == clicked_at
    finally:
        holder.close()
        app.stop()


# ------------------------------------------------------------------------------------------------------ inputs
@pytest.mark.parametrize("command", ["serve", "render"])
def test_missing_or_empty_input_folders_are_named(
    command: str,
    root: Path,
    tmp_path: Path,
    no_server: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--predictions and --traces that hold nothing of the sequence are refused naming the option: shown anyway,
    the model's boxes or computed traces would pass for the ones asked for."""
    out = tmp_path / "report"
    base = [command, "--seq", SYNTH_SEQ, "--root", str(root)]
    base += ["--out", str(out)] if command == "render" else ["--audit-db", str(tmp_path / "a.db")]
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "0011.txt").write_text("")  # another sequence's results
    before = snapshot(root)
    for option in ("--predictions", "--traces"):
        _fails([*base, option, "/no/such/dir"], capsys, option, "/no/such/dir", "no such folder")
        _fails([*base, option, str(empty)], capsys, option, str(empty), SYNTH_SEQ)
    assert snapshot(root) == before and not out.exists()
    assert os.listdir(empty) == ["0011.txt"]


@pytest.mark.parametrize("command", ["serve", "render"])
@pytest.mark.parametrize("seq", ["99999", "abc"])
def test_seq_is_checked_first(
    command: str, seq: str, synth_root: Path, tmp_path: Path, no_server: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """A sequence that is no number 0000-9999 is named with --seq, before anything is generated or written."""
    argv = [command, "--seq", seq, "--root", str(synth_root)]
    if command == "render":
        argv += ["--out", str(tmp_path / "report")]
    _fails(argv, capsys, "--seq", repr(seq))
    assert not (tmp_path / "report").exists() and not (tmp_path / "data").exists()


# --------------------------------------------------------------------------------------------------- host, port
def test_serve_checks_port_and_host_before_loading_anything(
    synth_root: Path, tmp_path: Path, no_server: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """Ports outside 0..65535 name --port; a host that does not resolve names --host and does not blame the port.
    Nothing is created: not even the audit database."""
    db = tmp_path / "a.db"
    base = ["serve", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--audit-db", str(db)]
    for port in ("70000", "-1"):
        _fails([*base, "--port", port], capsys, "--port", "0..65535", port)
    line = _fails([*base, "--host", "not.a.host.invalid"], capsys, "--host not.a.host.invalid", "cannot be resolved")
    assert "pick another --port" not in line
    assert not db.exists()


def test_ipv6_loopback_is_accepted() -> None:
    """``--host ::1`` binds (where the machine has an IPv6 loopback) and counts as private to this machine."""
    from sct_viz.app import check_port, is_loopback

    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError as exc:
        pytest.skip(f"this machine has no IPv6 loopback ({exc})")
    check_port("::1", 0)
    assert is_loopback("::1") and is_loopback("127.0.0.1")


def test_a_non_loopback_host_is_warned_about(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """0.0.0.0 (and ::) open the app and its audit actions to the network: serve says so in one warning line, then
    serves (here a stand-in App that returns at once)."""
    import sct_viz.app
    import sct_viz.sources

    assert not sct_viz.app.is_loopback("0.0.0.0") and not sct_viz.app.is_loopback("::")

    class Served:
        def __init__(self, _seq: object, host: str, port: int, **_kw: object) -> None:
            self.url = f"http://{host}:{port}"

        def run(self) -> None:
            pass

        def stop(self) -> None:
            pass

    monkeypatch.setattr(sct_viz.app, "App", Served)
    monkeypatch.setattr(sct_viz.sources, "Sources", lambda *_a, **_kw: None)
    argv = ["serve", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--audit-db", str(tmp_path / "a.db")]
    capsys.readouterr()
    assert run([*argv, "--host", "0.0.0.0", "--port", "8123"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("sct-viz: warning: --host 0.0.0.0 is not a loopback address"), err
    assert "port 8123" in err[0] and "no login" in err[0]
    assert run(argv) == 0 and "warning" not in capsys.readouterr().err  # the default, 127.0.0.1: no warning


# ------------------------------------------------------------------------------------------------------ render
def test_render_checks_the_view_size_before_any_work(
    synth_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A view size the CPU renderer cannot allocate (it aborts the process) is refused naming the option, before
    the out folder is created."""
    out = tmp_path / "report"
    base = ["render", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--out", str(out)]
    _fails([*base, "--width", "100000"], capsys, "--width", "100000", "16..4096")
    _fails([*base, "--height", "0"], capsys, "--height", "16..4096")
    assert not out.exists()


def test_render_never_writes_into_a_file_or_the_labels(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--out an existing file, or the data set's label folder, is refused (--force or not), nothing changed."""
    file = tmp_path / "notes.txt"
    file.write_text("keep\n")
    base = ["render", "--seq", SYNTH_SEQ, "--root", str(root), "--frames", "0:1"]
    _fails([*base, "--out", str(file)], capsys, "--out", str(file), "is a file")
    assert file.read_text() == "keep\n"
    labels = root / "training" / "label_02"
    before = snapshot(root)
    _fails([*base, "--out", str(labels)], capsys, "--out", "label_02", "data set")
    _fails([*base, "--out", str(labels), "--force"], capsys, "--out", "label_02")
    assert snapshot(root) == before


def test_render_asks_for_force_over_foreign_files_and_lists_skipped_frames(
    root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A folder holding someone's index.html is refused (naming the file and --force), nothing changed; with
    --force the report is written over it, the user's other files stay, and the requested frame without a scan
    is listed in summary.json and on stdout. The frame before the gap cannot be tracked K frames on: it gets a
    note, not a failed report. Rendered in a subprocess (STYLE.md: Open3D may abort the process)."""
    (root / "training" / "velodyne" / SYNTH_SEQ / "000001.bin").unlink()
    out = tmp_path / "mine"
    out.mkdir()
    (out / "index.html").write_text("<p>my page</p>\n")
    (out / "todo.txt").write_text("mine\n")
    argv = ["render", "--seq", SYNTH_SEQ, "--root", str(root), "--out", str(out), "--frames", "0:2"]
    argv += ["--width", "64", "--height", "64"]
    mine, inputs = snapshot(out), snapshot(root)
    _fails(argv, capsys, "--out", str(out / "index.html"), "--force")
    assert snapshot(out) == mine
    proc = subprocess.run(
        [sys.executable, "-c", CLI, *argv, "--force"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=str(REPO),
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "skipped 1 requested frame without a scan: 1" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == [0] and summary["frames_skipped"] == [1]
    assert "no pseudo-GT for frame(s) 0: a scan of the 3 frames after them is missing" in summary["notes"]["report"]
    assert "my page" not in (out / "index.html").read_text() and (out / "todo.txt").read_text() == "mine\n"
    assert snapshot(root) == inputs


# ------------------------------------------------------------------------------------------------ audit export
def test_audit_export_replaces_only_its_own_exports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--out the database (or its -wal) is refused, --force or not; a foreign file needs --force; an earlier export
    is replaced without it."""
    db = tmp_path / "audit.db"
    with AuditStore(db) as store:
        store.record(SYNTH_SEQ, 0, "gt:1", "flag_wrong_box", client="alice")
    base = ["audit", "export", "--db", str(db)]
    before = db.read_bytes()
    for target in (db, Path(f"{db}-wal")):
        _fails([*base, "--out", str(target)], capsys, "--out", str(target), "reads")
        _fails([*base, "--out", str(target), "--force"], capsys, "--out", str(target))
    assert db.read_bytes() == before and not Path(f"{db}-wal").exists()
    foreign = tmp_path / "notes.jsonl"
    foreign.write_text('{"my": "notes"}\n')
    _fails([*base, "--out", str(foreign)], capsys, "--out", str(foreign), "--force")
    assert foreign.read_text() == '{"my": "notes"}\n'
    export = tmp_path / "export.jsonl"
    assert run([*base, "--out", str(export)]) == 0
    with AuditStore(db) as store:
        store.record(SYNTH_SEQ, 1, "frame", "note", note="second")
    assert run([*base, "--out", str(export)]) == 0  # its own earlier export: replaced
    assert [json.loads(line)["frame"] for line in export.read_text().splitlines()] == [0, 1] and is_export(export)
    assert run([*base, "--out", str(foreign), "--force", "--format", "csv"]) == 0
    assert foreign.read_text().startswith("id,seq,frame,box,action") and is_export(foreign)
