"""sct_viz.audit: round trips, undo per client, exports parsed back, durability under SIGKILL, threads, refusing
foreign or corrupt files without touching them, bad input, and unicode notes (hypothesis)."""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_viz.audit import (
    ACTIONS,
    EXPORT_COLUMNS,
    MAX_NOTE_CHARS,
    AuditStore,
    AuditStoreError,
    export_command,
    summary_command,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def store(tmp_path: Path) -> AuditStore:
    s = AuditStore(tmp_path / "audit.db")
    yield s
    s.close()


def _fill(store: AuditStore) -> list[int]:
    """A small session: two clients, two sequences, three frames."""
    return [
        store.record("0010", 3, "gt:2", "flag_wrong_box", note="too long", client="alice", box_fields={"type": "Car"}),
        store.record("0010", 3, "gt:2", "flag_wrong_class", client="alice"),
        store.record("0010", 3, "pgt:0", "accept_pgt", client="bob", box_fields={"score": 0.75, "box_cam": [1, 2]}),
        store.record("0010", 4, "pred:1", "mark_missing_gt", client="bob"),
        store.record("0011", 0, "frame", "note", note="sensor glitch", client="alice"),
    ]


def _snapshot(path: Path) -> tuple[bytes, list[str]]:
    return path.read_bytes(), sorted(os.listdir(path.parent))


# --------------------------------------------------------------------------------------------------- round trips


def test_record_actions_flags_round_trip(store: AuditStore) -> None:
    ids = _fill(store)
    assert ids == sorted(ids) and len(set(ids)) == 5
    rows = store.actions()
    assert [r["id"] for r in rows] == ids
    first = rows[0]
    assert (first["seq"], first["frame"], first["box"], first["action"]) == ("0010", 3, "gt:2", "flag_wrong_box")
    assert first["note"] == "too long" and first["client"] == "alice" and first["undone"] is False
    assert first["box_fields"] == {"type": "Car"} and rows[1]["box_fields"] is None
    assert isinstance(first["time"], float) and first["time"] <= rows[-1]["time"]
    assert [r["id"] for r in store.actions(seq="0010", frame=3)] == ids[:3]
    assert [r["id"] for r in store.actions(seq="0011")] == ids[4:]
    assert store.flags_for("0010", 3) == {"gt:2": ["flag_wrong_box", "flag_wrong_class"], "pgt:0": ["accept_pgt"]}
    assert store.flags_for("0010", 4) == {"pred:1": ["mark_missing_gt"]}
    assert store.flags_for("0010", 99) == {}


def test_reopen_keeps_actions_and_marks_the_file(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "er" / "audit.db"  # missing parents are created
    with AuditStore(path) as s:
        ids = _fill(s)
    with AuditStore(path) as s:
        assert [r["id"] for r in s.actions()] == ids
    conn = sqlite3.connect(path)
    assert dict(conn.execute("SELECT key, value FROM meta")) == {"app": "sct-audit", "schema_version": "1"}
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()


def test_undo_last_only_touches_that_clients_last_action(store: AuditStore) -> None:
    ids = _fill(store)
    undone = store.undo_last("alice")
    assert undone is not None and undone["id"] == ids[4] and undone["undone"] is True
    assert undone["note"] == "sensor glitch"
    live = [r["id"] for r in store.actions()]
    assert live == ids[:4]  # bob's later-recorded actions are untouched
    assert store.undo_last("alice")["id"] == ids[1]  # the next undo takes alice's previous action
    assert store.flags_for("0010", 3) == {"gt:2": ["flag_wrong_box"], "pgt:0": ["accept_pgt"]}
    all_rows = store.actions(include_undone=True)
    assert [r["id"] for r in all_rows if r["undone"]] == [ids[1], ids[4]]
    assert store.undo_last("nobody") is None
    assert store.undo_last("bob")["id"] == ids[3]
    assert [r["id"] for r in store.actions()] == [ids[0], ids[2]]


def test_summary_counts(store: AuditStore) -> None:
    _fill(store)
    store.undo_last("bob")  # the mark_missing_gt on frame 4
    s = store.summary()
    assert s["actions"] == 4 and s["undone"] == 1
    assert s["per_action"] == {
        "flag_wrong_box": 1,
        "flag_wrong_class": 1,
        "flag_should_be_dontcare": 0,
        "mark_missing_gt": 0,
        "accept_pgt": 1,
        "reject_pgt": 0,
        "note": 1,
    }
    assert list(s["per_action"]) == list(ACTIONS)
    assert s["per_seq"] == {"0010": 3, "0011": 1}
    assert s["per_client"] == {"alice": 3, "bob": 1}
    assert s["frames_touched"] == 2  # (0010, 3) and (0011, 0); frame 4's only action was undone
    assert s["first_time"] <= s["last_time"]


# --------------------------------------------------------------------------------------------------- exports


def test_export_jsonl_parses_back(store: AuditStore, tmp_path: Path) -> None:
    ids = _fill(store)
    store.undo_last("bob")
    out = tmp_path / "exports" / "audit.jsonl"
    assert store.export(out, "jsonl") == 4
    lines = out.read_text(encoding="utf-8").splitlines()
    records = [json.loads(line) for line in lines]
    assert records == store.actions()
    assert [r["id"] for r in records] == [ids[0], ids[1], ids[2], ids[4]]
    assert records[2]["box_fields"] == {"score": 0.75, "box_cam": [1, 2]}
    assert store.export(out, "jsonl", include_undone=True) == 5  # replaces the file
    assert [json.loads(x)["undone"] for x in out.read_text().splitlines()] == [False, False, False, True, False]
    assert [p.name for p in out.parent.iterdir()] == ["audit.jsonl"]  # no temporary file left behind


def test_export_csv_parses_back(store: AuditStore, tmp_path: Path) -> None:
    _fill(store)
    store.record("0010", 5, "gt:0", "note", note='comma, "quote"\nnew line', client="carol")
    out = tmp_path / "audit.csv"
    assert store.export(out, "csv") == 6
    with out.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == EXPORT_COLUMNS
        rows = list(reader)
    expected = store.actions()
    assert len(rows) == len(expected)
    for got, want in zip(rows, expected, strict=True):
        assert int(got["id"]) == want["id"] and got["seq"] == want["seq"] and int(got["frame"]) == want["frame"]
        assert (got["box"], got["action"], got["note"], got["client"]) == (
            want["box"],
            want["action"],
            want["note"],
            want["client"],
        )
        assert float(got["time"]) == want["time"] and got["undone"] == "0"
        assert (json.loads(got["box_json"]) if got["box_json"] else None) == want["box_fields"]
    assert rows[-1]["note"] == 'comma, "quote"\nnew line'


def test_export_refuses_bad_format_and_the_database_itself(store: AuditStore, tmp_path: Path) -> None:
    _fill(store)
    with pytest.raises(ValueError, match="jsonl' or 'csv"):
        store.export(tmp_path / "x.xml", "xml")  # type: ignore[arg-type]
    before = store.path.read_bytes()
    with pytest.raises(AuditStoreError, match="audit database itself"):
        store.export(store.path, "jsonl")
    assert store.path.read_bytes() == before
    with pytest.raises(ValueError, match="is a directory"):
        store.export(tmp_path, "csv")


def test_export_and_summary_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "audit.db"
    with AuditStore(db) as s:
        _fill(s)
    out = tmp_path / "out.csv"
    export_command(db, out, format="csv")
    assert "wrote 5 actions" in capsys.readouterr().out
    with out.open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 5
    summary_command(db)
    text = capsys.readouterr().out
    assert "5 actions on 3 frames (0 undone)" in text and "alice 3, bob 2" in text and "0010 4, 0011 1" in text
    summary_command(db, json_out=True)
    s = json.loads(capsys.readouterr().out)
    assert s["actions"] == 5 and s["per_client"] == {"alice": 3, "bob": 2}


def test_commands_never_create_a_database(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "audit.db"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        export_command(missing, tmp_path / "out.jsonl")
    with pytest.raises(FileNotFoundError, match=str(missing)):
        summary_command(missing)
    assert not missing.parent.exists() and not (tmp_path / "out.jsonl").exists()


def test_read_only_store_refuses_writes_and_reads_a_live_wal(tmp_path: Path) -> None:
    db = tmp_path / "audit.db"
    with AuditStore(db) as writer:
        ids = _fill(writer)
        with AuditStore(db, read_only=True) as reader:  # while the writer holds the WAL
            assert [r["id"] for r in reader.actions()] == ids
            with pytest.raises(AuditStoreError, match="read-only"):
                reader.record("0010", 0, "gt:0", "note")
            with pytest.raises(AuditStoreError, match="read-only"):
                reader.undo_last("alice")
    assert sorted(os.listdir(tmp_path)) == ["audit.db"]  # the writer checkpointed and removed its WAL
    with AuditStore(db, read_only=True) as reader:
        assert reader.summary()["actions"] == 5
    assert sorted(os.listdir(tmp_path)) == ["audit.db"]  # reading created no -wal / -shm files


def test_closed_store_raises(tmp_path: Path) -> None:
    s = AuditStore(tmp_path / "audit.db")
    s.close()
    s.close()  # idempotent
    with pytest.raises(AuditStoreError, match="closed"):
        s.actions()


# --------------------------------------------------------------------------------------------------- durability


def test_sigkill_mid_session_loses_no_committed_action(tmp_path: Path) -> None:
    db = tmp_path / "audit.db"
    code = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        from pathlib import Path
        from sct_viz.audit import AuditStore

        store = AuditStore(Path({str(db)!r}))
        for i in range(1_000_000):
            row_id = store.record("0010", i % 50, f"gt:{{i % 7}}", "flag_wrong_box", note=f"n{{i}}", client="k")
            print(row_id, flush=True)  # only after record() returned, i.e. after COMMIT
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    printed: list[int] = []
    try:
        while len(printed) < 20:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"writer exited early: {proc.wait(timeout=10)} {proc.stderr.read()}")
            printed.append(int(line))
    finally:
        proc.kill()
    rest, _ = proc.communicate(timeout=30)
    printed += [int(x) for x in rest.split()]
    assert proc.returncode == -signal.SIGKILL  # killed mid-loop, not finished
    assert len(printed) >= 20
    with AuditStore(db) as s:
        stored = {r["id"] for r in s.actions()}
    assert set(printed) <= stored
    assert len(stored) - len(printed) <= 1  # at most the commit that was in flight when the kill landed
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()


def test_threads_record_concurrently(store: AuditStore) -> None:
    n_threads, n_each = 8, 50
    barrier = threading.Barrier(n_threads)
    got: dict[int, list[int]] = {}
    errors: list[BaseException] = []

    def work(t: int) -> None:
        try:
            barrier.wait()
            got[t] = [store.record("0010", i, f"gt:{t}", "flag_wrong_box", client=f"c{t}") for i in range(n_each)]
        except BaseException as exc:  # surfaced below; a thread's exception would otherwise be lost
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not errors
    all_ids = [i for ids in got.values() for i in ids]
    assert len(all_ids) == n_threads * n_each and len(set(all_ids)) == len(all_ids)
    rows = store.actions()
    assert sorted(all_ids) == [r["id"] for r in rows]
    for t, ids in got.items():
        assert ids == sorted(ids)
        assert [r["frame"] for r in rows if r["client"] == f"c{t}"] == list(range(n_each))
    assert store.summary()["per_client"] == {f"c{t}": n_each for t in range(n_threads)}


# --------------------------------------------------------------------------------------------------- foreign files


def _foreign_sqlite(path: Path) -> None:
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE foo (x INTEGER)")
    conn.execute("INSERT INTO foo VALUES (42)")
    conn.commit()
    conn.close()


def _random_bytes(path: Path) -> None:
    path.write_bytes(random.Random(0).randbytes(8192))


def _truncated_store(path: Path) -> None:
    with AuditStore(path) as s:
        for i in range(300):
            s.record("0010", i, "gt:0", "note", note="x" * 200)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbled_store(path: Path) -> None:
    with AuditStore(path) as s:
        for i in range(300):
            s.record("0010", i, "gt:0", "note", note="x" * 200)
    data = bytearray(path.read_bytes())
    data[4096 : 4096 * 3] = random.Random(1).randbytes(4096 * 2)  # pages 2-3 overwritten, the header kept
    path.write_bytes(bytes(data))


def _other_app_meta(path: Path) -> None:
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE meta (key TEXT, value TEXT)")
    conn.execute("INSERT INTO meta VALUES ('app', 'someone-else')")
    conn.commit()
    conn.close()


@pytest.mark.parametrize(
    ("make", "why"),
    [
        (_foreign_sqlite, "not an sct audit database.*tables: foo"),
        (_random_bytes, "not SQLite"),
        (_truncated_store, "corrupt"),
        (_garbled_store, "corrupt"),
        (_other_app_meta, "another application"),
    ],
    ids=["foreign-sqlite", "random-bytes", "truncated", "garbled", "other-app-meta"],
)
def test_foreign_or_corrupt_file_is_refused_and_untouched(tmp_path: Path, make, why: str) -> None:
    path = tmp_path / "audit.db"
    make(path)
    before = _snapshot(path)
    for read_only in (False, True):
        with pytest.raises(AuditStoreError, match=why) as info:
            AuditStore(path, read_only=read_only)
        assert str(path) in str(info.value)
        assert _snapshot(path) == before  # same bytes, and no -wal / -shm / journal created beside it
    with pytest.raises(AuditStoreError, match=str(path)):
        export_command(path, tmp_path / "out.jsonl")
    assert _snapshot(path) == before and not (tmp_path / "out.jsonl").exists()


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "audit.db"
    AuditStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    before = path.read_bytes()
    with pytest.raises(AuditStoreError, match="schema_version 2"):
        AuditStore(path)
    assert path.read_bytes() == before


def test_directory_path_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(AuditStoreError, match=f"{tmp_path}: is a directory"):
        AuditStore(tmp_path)
    empty = tmp_path / "empty.db"
    empty.touch()
    with pytest.raises(AuditStoreError, match="empty file"):
        AuditStore(empty, read_only=True)
    assert empty.read_bytes() == b""
    with AuditStore(empty) as s:  # a zero-byte file holds nothing to lose: it becomes a new store
        assert s.record("0010", 0, "frame", "note") == 1


# --------------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"action": "delete_box"}, "unknown audit action 'delete_box'"),
        ({"action": "undo"}, "unknown audit action 'undo'"),
        ({"box": "gt:-1"}, "box id must look like"),
        ({"box": "gt:1; DROP TABLE actions"}, "box id must look like"),
        ({"box": "gt:1\n"}, "box id must look like"),
        ({"box": "car:1"}, "box id must look like"),
        ({"frame": -1}, "frame must be an integer >= 0, got -1"),
        ({"frame": 1.5}, "frame must be an integer >= 0"),
        ({"frame": True}, "frame must be an integer >= 0"),
        ({"seq": "10"}, "seq must be a 4-digit"),
        ({"seq": 10}, "seq must be a 4-digit"),
        ({"seq": "00١٠"}, "seq must be a 4-digit"),  # Arabic-Indic digits are not a KITTI sequence
        ({"note": "x" * (MAX_NOTE_CHARS + 1)}, "note is 2001 characters"),
        ({"action": "accept_pgt", "box": "gt:0"}, "applies to pgt boxes"),
        ({"action": "mark_missing_gt", "box": "gt:0"}, "applies to pred or pgt boxes"),
        ({"action": "flag_wrong_box", "box": "frame"}, "applies to gt or missed boxes"),
        ({"box_fields": {"x": object()}}, "box_fields cannot be stored as JSON"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(store: AuditStore, kwargs: dict, message: str) -> None:
    args = {"seq": "0010", "frame": 0, "box": "gt:0", "action": "flag_wrong_box"} | kwargs
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        store.record(**args)
    assert store.actions(include_undone=True) == []  # nothing written


def test_sql_injection_text_is_stored_verbatim(store: AuditStore) -> None:
    evil = "x'); DROP TABLE actions; --"
    row_id = store.record("0010", 0, "gt:0", "note", note=evil, client=evil)
    assert store.actions(seq="0010'; --") == []  # filters are bound, not formatted
    rows = store.actions()
    assert [(r["id"], r["note"], r["client"]) for r in rows] == [(row_id, evil, evil)]
    assert store.undo_last(evil)["id"] == row_id
    assert store.record("0010", 1, "gt:0", "note") == row_id + 1  # the table survived


def test_note_at_the_limit_and_frame_box_ids(store: AuditStore) -> None:
    store.record("0000", 0, "frame:0", "note", note="y" * MAX_NOTE_CHARS)
    store.record("0000", 0, "missed:3", "flag_should_be_dontcare")
    store.record("0000", 0, "pgt:7", "reject_pgt")
    assert store.flags_for("0000", 0) == {
        "frame:0": ["note"],
        "missed:3": ["flag_should_be_dontcare"],
        "pgt:7": ["reject_pgt"],
    }


# --------------------------------------------------------------------------------------------------- property


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory: pytest.TempPathFactory) -> AuditStore:
    s = AuditStore(tmp_path_factory.mktemp("audit_prop") / "audit.db")
    yield s
    s.close()


@settings(max_examples=150, deadline=None)
@given(note=st.text(max_size=MAX_NOTE_CHARS), client=st.text(max_size=50))
def test_unicode_notes_round_trip_exactly(shared_store: AuditStore, note: str, client: str) -> None:
    row_id = shared_store.record("0010", 7, "frame", "note", note=note, client=client, box_fields={note: [note]})
    row = next(r for r in shared_store.actions(seq="0010", frame=7) if r["id"] == row_id)
    assert row["note"] == note and row["client"] == client and row["box_fields"] == {note: [note]}


# --------------------------------------------------------------------------------------------------- packaging


def test_audit_imports_only_the_standard_library() -> None:
    """The audit store needs nothing beyond the standard library: besides it, only sct_core.outputs (its atomic
    write), which itself imports the standard library alone."""
    import ast

    import sct_core.outputs
    import sct_viz.audit

    def imported(module: object) -> set[str]:
        tree = ast.parse(Path(module.__file__).read_text())  # type: ignore[attr-defined]
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        return names | {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}

    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    assert {m.split(".")[0] for m in imported(sct_viz.audit) - {"sct_core.outputs"}} <= stdlib
    assert {m.split(".")[0] for m in imported(sct_core.outputs)} <= stdlib


def test_commands_parse_under_tyro(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The CLI registers these functions as ``sct-viz audit export|summary``; their signatures must parse."""
    import tyro

    db = tmp_path / "audit.db"
    with AuditStore(db) as s:
        _fill(s)
    commands = {"export": export_command, "summary": summary_command}
    out = tmp_path / "a.csv"
    tyro.extras.subcommand_cli_from_dict(
        commands, args=["export", "--db", str(db), "--out", str(out), "--format", "csv"]
    )
    assert out.read_text().startswith(",".join(EXPORT_COLUMNS)) and "wrote 5 actions" in capsys.readouterr().out
    tyro.extras.subcommand_cli_from_dict(commands, args=["summary", "--db", str(db), "--json-out"])
    assert json.loads(capsys.readouterr().out)["actions"] == 5
