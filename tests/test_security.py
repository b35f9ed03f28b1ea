"""Security properties of the viewer and the checkpoint loader: the server binds 127.0.0.1 unless --host says
otherwise; nothing a browser sends becomes a file path, an SQL string or code; checkpoints load with
``weights_only=True``, so a pickle that would run code is refused.

The browser side is played by a raw websocket client speaking viser's protocol: it sends what a hostile page could
(any string as a dropdown's or text field's value, clicks on hidden buttons, out-of-range numbers), which the real
viser client never would.
"""

from __future__ import annotations

import ast
import inspect
import ipaddress
import math
import os
import sqlite3
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from sct_core import kitti
from sct_viz.audit import AuditStore

from .conftest import SYNTH_SEQ
from .net import free_port, wait_for

REPO = Path(__file__).resolve().parents[1]
INJECTION = "x'); DROP TABLE actions; --"


def _listening_addresses(port: int) -> set[str]:
    """Addresses with a TCP socket listening on ``port``, read from the kernel's table (Linux /proc/net)."""
    out: set[str] = set()
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            addr_hex, port_hex = fields[1].split(":")
            if fields[3] != "0A" or int(port_hex, 16) != port:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(addr_hex)  # 32-bit words in host (little-endian) order
            if v6:
                out.add(str(ipaddress.IPv6Address(b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4)))))
            else:
                out.add(str(ipaddress.IPv4Address(raw[::-1])))
    return out


# --------------------------------------------------------------------------------------------------- binding
def test_default_host_is_loopback_in_the_app_and_the_cli() -> None:
    from sct_viz import cli
    from sct_viz.app import App

    assert inspect.signature(App.__init__).parameters["host"].default == "127.0.0.1"
    assert inspect.signature(cli.serve).parameters["host"].default == "127.0.0.1"


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the kernel's socket table (Linux)")
@pytest.mark.parametrize("host", [None, "127.0.0.2"])
def test_the_bound_socket_is_the_host_asked_for(
    host: str | None, synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sct_viz.app import App, PortInUseError

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    port = free_port()
    try:
        app = App(seq, port=port) if host is None else App(seq, host=host, port=port)
    except PortInUseError:
        pytest.skip(f"{host} is not a local address here")
    try:
        assert _listening_addresses(port) == {host or "127.0.0.1"}
        assert app.url == f"http://{host or '127.0.0.1'}:{port}"
    finally:
        app.stop()


def test_the_static_file_server_serves_only_its_folder(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import http.client

    from sct_viz.app import App

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    app = App(kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ), port=free_port())
    try:
        port = app.server.get_port()

        def get(path: str) -> tuple[int, bytes]:
            con = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
            try:
                con.request("GET", path)  # sent as written: http.client does not normalise the path
                r = con.getresponse()
                return r.status, r.read()
            finally:
                con.close()

        assert get("/")[0] == 200
        for path in (
            "/../../../../../../etc/passwd",
            "/%2e%2e/%2e%2e/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
            "/..%2f..%2f..%2f..%2f..%2f..%2fetc%2fpasswd",
            "/assets/..\\..\\..\\..\\..\\etc\\passwd",
            f"/{'/'.join(['..'] * 8)}{REPO / 'pyproject.toml'}",
        ):
            status, body = get(path)
            assert status == 404 and b"root:" not in body and b"[project]" not in body, path
    finally:
        app.stop()


def test_the_cli_passes_host_through(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sct_viz.app
    import sct_viz.sources
    from sct_viz.cli import run

    seen: list[str] = []

    class FakeApp:  # records the address instead of serving
        def __init__(self, seq: object, host: str, port: int, **_kw: object) -> None:
            seen.append(host)
            self.url = f"http://{host}:{port}"

        def run(self) -> None:
            pass

        def stop(self) -> None:
            pass

    monkeypatch.setattr(sct_viz.app, "App", FakeApp)
    monkeypatch.setattr(sct_viz.sources, "Sources", lambda *a, **k: None)
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    base = ["serve", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--audit-db", str(tmp_path / "a.db")]
    assert run(base) == 0
    assert run([*base, "--host", "0.0.0.0"]) == 0
    assert seen == ["127.0.0.1", "0.0.0.0"]


# ------------------------------------------------------------------------------------------------------- SQL
def test_sql_in_a_note_is_stored_verbatim_and_the_table_survives(tmp_path: Path) -> None:
    db = tmp_path / "audit.db"
    with AuditStore(db) as store:
        store.record(SYNTH_SEQ, 0, "gt:0", "note", note=INJECTION, client=INJECTION)
        store.record(SYNTH_SEQ, 0, "frame", "note", note="'; DELETE FROM meta; SELECT '")
        # Filters are bound parameters too: a quote in them matches nothing instead of widening the query.
        assert store.actions(seq=f"{SYNTH_SEQ}' OR '1'='1") == []
        for bad in ({"seq": "0010; DROP TABLE actions"}, {"box": "gt:0' --"}, {"action": "note'); --"}):
            kw = {"seq": SYNTH_SEQ, "frame": 0, "box": "gt:0", "action": "note", **bad}
            with pytest.raises(ValueError):
                store.record(**kw)  # type: ignore[arg-type]
        rows = store.actions()
    assert [r["note"] for r in rows] == [INJECTION, "'; DELETE FROM meta; SELECT '"]
    assert rows[0]["client"] == INJECTION
    con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert {"actions", "meta"} <= tables
        assert dict(con.execute("SELECT key, value FROM meta"))["app"] == "sct-audit"
    finally:
        con.close()


class _ConstantSql:
    """Decides whether an expression in a module can only evaluate to SQL text written in that module: string
    literals joined with ``+``, conditional expressions and ``"sep".join(list)`` over lists of literals, and names
    bound (in the function, the module, a ``for`` over ``CONSTANT.split(...)`` or, for a parameter, at every call
    site) to such expressions. f-strings with values, ``%`` and ``.format`` are never constant."""

    def __init__(self, tree: ast.Module) -> None:
        self.tree = tree
        self.parent: dict[ast.AST, ast.AST] = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                self.parent[child] = node

    def function_of(self, node: ast.AST) -> ast.FunctionDef | None:
        while node in self.parent:
            node = self.parent[node]
            if isinstance(node, ast.FunctionDef):
                return node
        return None

    def check(self, node: ast.expr, scope: ast.FunctionDef | None, depth: int = 0) -> bool:
        if depth > 20:
            return False
        if isinstance(node, ast.Constant):
            return isinstance(node.value, str)
        if isinstance(node, ast.BinOp):
            return isinstance(node.op, ast.Add) and all(
                self.check(side, scope, depth + 1) for side in (node.left, node.right)
            )
        if isinstance(node, ast.IfExp):
            return self.check(node.body, scope, depth + 1) and self.check(node.orelse, scope, depth + 1)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "join":
            return (
                self.check(node.func.value, scope, depth + 1)
                and len(node.args) == 1
                and isinstance(node.args[0], ast.Name)
                and self.list_of_constants(node.args[0].id, scope, depth + 1)
            )
        if isinstance(node, ast.Name):
            return self.name(node.id, scope, depth + 1)
        return False  # f-strings, %, .format, calls, attributes, subscripts

    def bindings(self, name: str, scope: ast.AST) -> Iterator[object]:
        """What ``name`` is bound to anywhere in ``scope``: an expression, an AugAssign node, or ("for", iterable)."""
        for node in ast.walk(scope):
            if isinstance(node, ast.Assign | ast.AnnAssign | ast.AugAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    if isinstance(target, ast.Name) and target.id == name:
                        yield node if isinstance(node, ast.AugAssign) else node.value
                    elif isinstance(target, ast.Tuple) and isinstance(node.value, ast.Tuple | ast.List):
                        for t, v in zip(target.elts, node.value.elts, strict=False):
                            if isinstance(t, ast.Name) and t.id == name:
                                yield v
            elif isinstance(node, ast.For) and isinstance(node.target, ast.Name) and node.target.id == name:
                yield "for", node.iter

    def name(self, name: str, scope: ast.FunctionDef | None, depth: int) -> bool:
        if scope is not None and name in [a.arg for a in scope.args.args]:
            calls = [
                n
                for n in ast.walk(self.tree)
                if isinstance(n, ast.Call) and getattr(n.func, "attr", getattr(n.func, "id", None)) == scope.name
            ]
            index = [a.arg for a in scope.args.args].index(name) - (1 if scope.args.args[0].arg == "self" else 0)
            return bool(calls) and all(
                len(c.args) > index and self.check(c.args[index], self.function_of(c), depth) for c in calls
            )
        found = list(self.bindings(name, scope)) if scope is not None else []
        if not found:  # a module-level name: its top-level assignments
            top = ast.Module(body=[n for n in self.tree.body if isinstance(n, ast.Assign | ast.AnnAssign)])
            found = list(self.bindings(name, top))
        if not found:
            return False
        for value in found:
            if isinstance(value, tuple):  # for name in <iter>: only CONSTANT.split(<literal>)
                it = value[1]
                ok = (
                    isinstance(it, ast.Call)
                    and isinstance(it.func, ast.Attribute)
                    and it.func.attr == "split"
                    and self.check(it.func.value, scope, depth)
                )
            elif isinstance(value, ast.AugAssign):
                ok = isinstance(value.op, ast.Add) and self.check(value.value, scope, depth)
            else:
                ok = isinstance(value, ast.expr) and self.check(value, scope, depth)
            if not ok:
                return False
        return True

    def list_of_constants(self, name: str, scope: ast.FunctionDef | None, depth: int) -> bool:
        if scope is None:
            return False
        for value in self.bindings(name, scope):
            if not (isinstance(value, ast.List) and all(self.check(e, scope, depth) for e in value.elts)):
                return False
        for node in ast.walk(scope):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id == name
                and node.func.attr in ("append", "extend", "insert")
            ):
                if node.func.attr != "append" or not self.check(node.args[0], scope, depth):
                    return False
        return True


def _sql_calls(path: Path) -> list[tuple[int, bool]]:
    """(line, constant?) of each ``execute`` / ``executemany`` / ``executescript`` call's SQL argument."""
    tree = ast.parse(path.read_text(), str(path))
    checker = _ConstantSql(tree)
    out = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr in ("execute", "executemany", "executescript")
        ):
            out.append((node.lineno, bool(node.args) and checker.check(node.args[0], checker.function_of(node))))
    return out


def test_every_sql_statement_of_the_audit_store_is_constant_text() -> None:
    calls = _sql_calls(REPO / "sct_viz" / "audit.py")
    assert len(calls) >= 10, "the check found too few execute() calls: it no longer sees them"
    assert [line for line, ok in calls if not ok] == [], "SQL built from values: bind them with ? instead"


def test_the_sql_check_catches_built_sql(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(
        "def f(conn, seq, note):\n"
        "    conn.execute(f\"SELECT * FROM actions WHERE seq = '{seq}'\")\n"
        "    conn.execute(\"SELECT * FROM actions WHERE note = '%s'\" % note)\n"
        '    conn.execute("SELECT * FROM actions WHERE seq = \'" + seq + "\'")\n'
        '    conn.execute("SELECT {}".format(seq))\n'
        "    sql = 'SELECT ' + note\n"
        "    conn.execute(sql)\n"
        "    conn.execute('SELECT * FROM actions WHERE seq = ?', (seq,))\n"
    )
    assert [ok for _, ok in _sql_calls(bad)] == [False, False, False, False, False, True]


# ------------------------------------------------------------------------------------- what a browser sends
def _calls_in(path: Path) -> Iterator[tuple[str, ast.Call]]:
    """Each call of a module with its callee's name: ``f`` or ``obj.f`` (``?`` for anything more complex)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name):
                yield f.id, node
            elif isinstance(f, ast.Attribute):
                yield f"{getattr(f.value, 'id', '?')}.{f.attr}", node


@pytest.mark.parametrize("module", ["app.py", "sources.py", "audit.py", "scene.py"])
def test_the_server_side_of_the_viewer_runs_no_code_from_data(module: str) -> None:
    path = REPO / "sct_viz" / module
    tree = ast.parse(path.read_text(), str(path))
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not imported & {"pickle", "marshal", "shelve", "dill", "subprocess"}
    names = {name for name, _ in _calls_in(path)}
    assert not names & {"eval", "exec", "compile", "__import__", "os.system", "os.popen", "pickle.load", "pickle.loads"}


def _loads(root: Path) -> Iterator[tuple[Path, ast.Call, str]]:
    for path in sorted(root.rglob("*.py")):
        for name, call in _calls_in(path):
            if name.endswith(("torch.load", "np.load", "numpy.load")):
                yield path, call, name


def test_every_checkpoint_and_array_load_refuses_pickles() -> None:
    found = 0
    for package in ("sct_core", "sct_viz"):
        for path, call, name in _loads(REPO / package):
            kw = {k.arg: k.value for k in call.keywords}
            where = f"{path.relative_to(REPO)}:{call.lineno}"
            if name == "torch.load":
                found += 1
                assert isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True, where
            else:  # numpy refuses pickles unless allow_pickle=True is passed
                assert not (isinstance(kw.get("allow_pickle"), ast.Constant) and kw["allow_pickle"].value), where
    assert found >= 1


class _RunsShell:
    """An object whose unpickling runs a shell command (what a hostile checkpoint file holds)."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple:
        return (os.system, (self.command,))


def test_a_pickle_that_runs_code_is_refused_by_load_model(tmp_path: Path) -> None:
    from sct_core.checkpoint import load_model
    from sct_core.model import ModelConfig

    marker = tmp_path / "MARKER"
    evil = tmp_path / "evil.pt"
    torch.save({"model": _RunsShell(f"touch {marker}"), "model_config": vars(ModelConfig.tiny())}, evil)
    with pytest.raises(ValueError, match="not a loadable sct checkpoint") as info:
        load_model(evil)
    # It says why, and never suggests the unsafe load that would run the file's code.
    assert "never code" in str(info.value) and "weights_only" not in str(info.value)
    assert not marker.exists()


def test_the_viewer_refuses_a_hostile_checkpoint(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sct_viz.cli import run

    marker = tmp_path / "MARKER"
    evil = tmp_path / "evil.pt"
    torch.save({"model": _RunsShell(f"touch {marker}"), "model_config": {}}, evil)
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    args = ["serve", "--seq", SYNTH_SEQ, "--root", str(synth_root), "--checkpoint", str(evil)]
    assert run([*args, "--port", str(free_port()), "--audit-db", str(tmp_path / "a.db")]) == 2
    assert not marker.exists()


# ------------------------------------------------------------------- a hostile client against the running app
class _SqlSpy:
    """Stands in for the audit store's connection and keeps the SQL text of every statement (parameters apart)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self._conn = conn
        self.sql: list[str] = []

    def execute(self, sql: str, params: tuple = ()) -> sqlite3.Cursor:
        self.sql.append(sql)
        return self._conn.execute(sql, params)

    def __enter__(self) -> sqlite3.Connection:
        return self._conn.__enter__()

    def __exit__(self, *exc: object) -> object:
        return self._conn.__exit__(*exc)  # type: ignore[arg-type]

    def __getattr__(self, name: str) -> object:
        return getattr(self._conn, name)


_WATCHED = ("open", "exec", "compile", "import", "os.", "shutil.", "subprocess.", "pickle.", "glob.", "sqlite3.")
_seen_by_hook: list[tuple[str, str]] = []
_hook_marker: list[str] = []


def _audit_hook(event: str, args: tuple) -> None:
    # Installed once for the process (audit hooks cannot be removed): active only while a marker is set.
    if _hook_marker and event.startswith(_WATCHED):
        text = repr(args)
        if _hook_marker[0] in text:
            _seen_by_hook.append((event, text[:300]))


@pytest.fixture
def watch_paths_and_code() -> Iterator[str]:
    """A marker string; every file path opened, command run, code compiled or module imported while the test
    runs whose arguments contain it is listed in ``_seen_by_hook``."""
    if not getattr(sys, "_sct_security_hook", False):
        sys.addaudithook(_audit_hook)
        sys._sct_security_hook = True  # type: ignore[attr-defined]
    marker = f"sctevil{uuid.uuid4().hex[:12]}"
    _seen_by_hook.clear()
    _hook_marker[:] = [marker]
    yield marker
    _hook_marker.clear()


def test_the_watch_sees_a_path_and_code(watch_paths_and_code: str, tmp_path: Path) -> None:
    # The hostile-client test below means something only if the hook sees these.
    with pytest.raises(FileNotFoundError):
        open(tmp_path / watch_paths_and_code / "x")  # noqa: SIM115
    compile(f"'{watch_paths_and_code}'", "<test>", "eval")
    assert [event for event, _ in _seen_by_hook] == ["open", "compile"]
    _seen_by_hook.clear()


class _RawClient:
    """A websocket client speaking viser's protocol with none of its browser client's restraint."""

    def __init__(self, url: str) -> None:
        import msgspec
        import viser
        from websockets.sync.client import connect

        self._encode = msgspec.msgpack.encode
        self.ws = connect(
            url.replace("http://", "ws://"),
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
        )
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # viser counts a client as connected (and the app builds its session) at its first camera message.
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [0.0, 0.0, 0.0],
            "fov": 1.0,
            "near": 0.01,
            "far": 1000.0,
            "image_height": 480,
            "image_width": 640,
            "look_at": [0.0, 0.0, 1.0],
            "up_direction": [0.0, 0.0, 1.0],
        }
        self.ws.send(self._encode(camera))

    def _drain(self) -> None:  # the server's scene and GUI messages are read and dropped
        try:
            while True:
                self.ws.recv()
        except Exception:
            pass

    def send(self, uuid_: str, value: object) -> None:
        self.ws.send(self._encode({"type": "GuiUpdateMessage", "uuid": uuid_, "updates": {"value": value}}))

    def close(self) -> None:
        self.ws.close()


def _settle(session: object, seconds: float = 0.6) -> None:
    """Let the callbacks of what was sent run (viser's thread pool) and the update loop draw the result."""
    time.sleep(seconds)
    wait_for(lambda: not session.state.dirty)  # type: ignore[attr-defined]
    time.sleep(0.2)


def test_a_hostile_client_reaches_no_path_sql_or_code(
    synth_root: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capfd: pytest.CaptureFixture[str],
    watch_paths_and_code: str,
) -> None:
    pytest.importorskip("websockets.sync.client")
    from sct_viz.app import App

    marker = watch_paths_and_code
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    db = tmp_path / "audit.db"
    app = App(seq, port=free_port(), audit_db=db)
    spy = _SqlSpy(app.audit._conn)  # type: ignore[union-attr]
    app.audit._conn = spy  # type: ignore[union-attr,assignment]
    stop = threading.Event()
    thread = threading.Thread(target=app.run, args=(stop,), daemon=True)
    thread.start()
    client = _RawClient(app.url)
    try:
        wait_for(lambda: len(app.sessions) == 1)
        session = next(iter(app.sessions.values()))
        wait_for(lambda: session.shown is not None and len(session.shown.gt) > 0, timeout=60)
        handles = session.client.gui._gui_input_handle_from_uuid  # type: ignore[attr-defined]
        assert len(handles) > 20, "viser's handle registry moved: this test no longer reaches the GUI inputs"
        evil = (
            f"../../../../../tmp/{marker}'); DROP TABLE actions; -- "
            f"{{__import__('os').system('touch {marker}')}} %s {{0}} #1 κ 0.5 {marker}"
        )
        # 1. Every string-valued input (text field, dropdowns, button groups) gets the hostile string.
        strings = [u for u, h in handles.items() if isinstance(h._impl.value, str)]
        assert session.note._impl.uuid in strings and session.box_dd._impl.uuid in strings
        for u in strings:
            client.send(u, evil)
        # ... numbers out of every slider's range, and NaN.
        for u, h in handles.items():
            if type(h._impl.value) in (int, float) and hasattr(h, "min"):
                for v in (10**9, -(10**9)) if type(h._impl.value) is int else (math.nan, math.inf, -1e300):
                    client.send(u, v)
        _settle(session)
        assert session.state.selected_box is None and session.state.selected_row is None
        assert session.state.colour_by == "height" and session.state.iou_mode == "bev"
        assert all(math.isfinite(v) for v in (session.state.fps, session.state.score_min, session.state.iou_threshold))
        # 2. A real box, the hostile note, Save note; then every button, hidden ones included.
        option = next(o for o in session.box_dd.options if o.startswith("gt:"))
        client.send(session.box_dd._impl.uuid, option)
        wait_for(lambda: session.state.selected_box == option.split(" ")[0])
        client.send(session.note._impl.uuid, evil)
        _settle(session)
        save = next(u for u, h in handles.items() if h._impl.is_button and h.label == "Save note")
        client.send(save, True)
        wait_for(lambda: len(app.audit.actions()) == 1)  # type: ignore[union-attr]
        for u, h in handles.items():
            if h._impl.is_button and h.label != "Undo my last action":
                client.send(u, True)
        _settle(session, 1.5)
        # 3. The app still works: a real frame step is drawn.
        target = next(f for f in (1, 2) if f not in (session.state.frame, session.slider.value))
        client.send(session.slider._impl.uuid, target)
        wait_for(lambda: session.shown is not None and session.shown.frame == target)
        rows = app.audit.actions(include_undone=True)  # type: ignore[union-attr]
    finally:
        client.close()
        stop.set()
        thread.join(timeout=10)
        app.stop()
    assert _seen_by_hook == [], "a browser-sent string reached a file path, a command or code"
    assert [s for s in spy.sql if marker in s] == [], "a browser-sent string became SQL text"
    notes = [r for r in rows if r["action"] == "note"]
    assert notes and all(r["note"] == evil for r in notes)  # bound as a parameter: stored verbatim
    assert not (tmp_path / marker).exists() and not Path("/tmp", marker).exists()
    with AuditStore(db, read_only=True) as store:
        assert len(store.actions(include_undone=True)) == len(rows)
    err = capfd.readouterr().err
    assert "Traceback" not in err, err[-3000:]
