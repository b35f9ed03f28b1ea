"""The annotation-audit store: what a person auditing KITTI GT and pseudo-GT decided, one SQLite row per action.

The viser app (:mod:`sct_viz.app`) records a row each time an auditor acts on a box of a
:class:`sct_viz.scene.FrameScene`; boxes are named by the scene's stable per-frame ids ("gt:<row>", "pred:<row>",
"pgt:<row>", "missed:<row>") or "frame" / "frame:<n>" for the frame as a whole. Nothing here imports the app, viser
or numpy: the store is plain stdlib so the CLI and tests can use it without a server.

Schema (``schema_version`` 1)::

    actions(id INTEGER PRIMARY KEY, seq TEXT, frame INTEGER, box TEXT, action TEXT, note TEXT, time REAL,
            client TEXT, undone INTEGER DEFAULT 0, box_json TEXT)
    meta(key TEXT PRIMARY KEY, value TEXT)      -- app = 'sct-audit', schema_version = 1

``time`` is seconds since the epoch (``time.time()``); ``box_json`` is an optional JSON object of the box's fields
(type, score, box_cam, ...) copied at the time of the action, so an export is readable without the data set.
Undo is not a row: :meth:`AuditStore.undo_last` sets ``undone = 1`` on the client's latest live action, so the
trail of what was done and taken back survives.

Durability: the database is in WAL mode with ``synchronous = FULL`` and every action is its own transaction. In WAL
mode ``NORMAL`` already survives a killed process (a commit is in the OS page cache once ``COMMIT`` returns), but it
does not fsync the WAL at each commit, so a power cut or kernel crash can lose the last actions; ``FULL`` fsyncs at
every commit, and at the rate a person clicks the cost (one fsync per action) is invisible. So an action whose
:meth:`AuditStore.record` has returned is never lost.

Writability: a store opened for writing proves it can write before it is handed out, by a write transaction that
is rolled back (not by permission bits, which say nothing for root or a read-only mount): a read-only file, a
folder where SQLite cannot create the ``-wal`` / ``-shm`` files beside it, or a full disk is refused at once with
:class:`AuditStoreError` naming the file and why. A write that fails later (the disk fills, the file system turns
read-only, another process holds the write lock past the timeout) raises :class:`AuditWriteError`: nothing of that
action was written, and the same call can be made again (the app keeps the action pending and retries it).

Safety of other files: a path that holds anything but an sct audit database (random bytes, another application's
SQLite database, a truncated or corrupt one) is inspected read-only and refused with :class:`AuditStoreError`; the
store never writes to it. A missing or zero-byte file is a new store.
"""

from __future__ import annotations

import csv
import json
import math
import operator
import os
import re
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

from sct_core.outputs import atomic_write

APP = "sct-audit"
SCHEMA_VERSION = 1
SQLITE_MAGIC = b"SQLite format 3\x00"
MAX_NOTE_CHARS = 2000
MAX_CLIENT_CHARS = 200

#: The action vocabulary, each with the box kinds (the part of a box id before ":") it may name.
ACTION_BOXES: dict[str, tuple[str, ...]] = {
    "flag_wrong_box": ("gt", "missed"),  # a GT box whose geometry is wrong
    "flag_wrong_class": ("gt", "missed"),  # a GT box with the wrong type
    "flag_should_be_dontcare": ("gt", "missed"),  # a GT box that should be a DontCare region
    "mark_missing_gt": ("pred", "pgt"),  # a detection or pseudo-GT box that KITTI has no GT for
    "accept_pgt": ("pgt",),
    "reject_pgt": ("pgt",),
    "note": ("gt", "pred", "pgt", "missed", "frame"),  # free text on a box or the frame
}
ACTIONS: tuple[str, ...] = tuple(ACTION_BOXES)
ExportFormat = Literal["jsonl", "csv"]
#: Columns of a CSV export (and keys of a JSONL record, where ``box_json`` is ``box_fields``, decoded).
EXPORT_COLUMNS = ("id", "seq", "frame", "box", "action", "note", "time", "client", "undone", "box_json")

_SEQ_RE = re.compile(r"[0-9]{4}")
_BOX_RE = re.compile(r"(gt|pred|pgt|missed|frame):[0-9]+|frame")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS actions (
    id INTEGER PRIMARY KEY,
    seq TEXT NOT NULL,
    frame INTEGER NOT NULL,
    box TEXT NOT NULL,
    action TEXT NOT NULL,
    note TEXT NOT NULL DEFAULT '',
    time REAL NOT NULL,
    client TEXT NOT NULL DEFAULT '',
    undone INTEGER NOT NULL DEFAULT 0,
    box_json TEXT
);
CREATE INDEX IF NOT EXISTS actions_by_frame ON actions (seq, frame);
CREATE INDEX IF NOT EXISTS actions_by_client ON actions (client, undone, id);
"""


class AuditStoreError(ValueError):
    """The file is not a usable sct audit database (foreign, corrupt, a directory, closed, read-only)."""


class AuditWriteError(AuditStoreError):
    """A write of an action (or an undo) failed in SQLite; nothing of it was written and it can be retried."""


def _write_problem(path: Path, exc: sqlite3.Error) -> str:
    """Why SQLite could not write ``path``, in words, for a one-line message."""
    code = getattr(exc, "sqlite_errorname", "") or ""
    folder = path.parent
    if path.exists() and not os.access(path, os.W_OK):
        why = "the file is read-only"
    elif not os.access(folder, os.W_OK):
        why = f"its folder {folder} is read-only (SQLite writes {path.name}-wal and {path.name}-shm beside it)"
    elif code.startswith("SQLITE_READONLY"):
        why = "the file (or the file system) is read-only"
    elif code.startswith("SQLITE_CANTOPEN"):
        why = f"SQLite cannot open it for writing or create {path.name}-wal / {path.name}-shm in {folder}"
    elif code == "SQLITE_FULL":
        why = "the disk is full"
    elif code in ("SQLITE_BUSY", "SQLITE_LOCKED"):
        why = "another process holds its write lock"
    elif code.startswith("SQLITE_IOERR"):
        why = "a disk I/O error"
    elif code == "SQLITE_NOTADB":
        why = "it is not an SQLite database"
    else:
        why = "SQLite refused the write"
    return f"{path}: cannot write the audit database: {why} ({exc})"


# --------------------------------------------------------------------------------------------------- validation


def _validate(seq: Any, frame: Any, box: Any, action: Any, note: Any, client: Any) -> int:
    """Check one action's fields; returns the frame as a plain int. Raises ValueError naming the bad field."""
    if not isinstance(seq, str) or not _SEQ_RE.fullmatch(seq):
        raise ValueError(f"seq must be a 4-digit sequence name such as '0010', got {seq!r}")
    try:
        if isinstance(frame, bool):
            raise TypeError
        frame_i = operator.index(frame)  # accepts numpy integers, refuses floats and strings
    except TypeError:
        raise ValueError(f"frame must be an integer >= 0, got {frame!r}") from None
    if frame_i < 0:
        raise ValueError(f"frame must be an integer >= 0, got {frame_i}")
    if action not in ACTION_BOXES:
        raise ValueError(f"unknown audit action {action!r}; expected one of: {', '.join(ACTIONS)}")
    if not isinstance(box, str) or not _BOX_RE.fullmatch(box):
        raise ValueError(
            f"box id must look like 'gt:3', 'pred:0', 'pgt:12', 'missed:1', 'frame:0' or 'frame', got {box!r}"
        )
    kind = box.split(":", 1)[0]
    if kind not in ACTION_BOXES[action]:
        raise ValueError(
            f"action {action!r} applies to {' or '.join(ACTION_BOXES[action])} boxes, not {box!r} (a {kind} box)"
        )
    if not isinstance(note, str):
        raise ValueError(f"note must be a string, got {type(note).__name__}")
    if len(note) > MAX_NOTE_CHARS:
        raise ValueError(f"note is {len(note)} characters; at most {MAX_NOTE_CHARS} are kept")
    if not isinstance(client, str) or len(client) > MAX_CLIENT_CHARS:
        raise ValueError(f"client must be a string of at most {MAX_CLIENT_CHARS} characters, got {client!r:.80}")
    return int(frame_i)


def _json_default(obj: Any) -> Any:
    # Box fields come from numpy arrays in the scene; .tolist() turns numpy scalars and arrays into builtins
    # without this module importing numpy.
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _box_json(box_fields: dict | None) -> str | None:
    if box_fields is None:
        return None
    if not isinstance(box_fields, dict):
        raise ValueError(f"box_fields must be a dict or None, got {type(box_fields).__name__}")
    try:
        return json.dumps(box_fields, default=_json_default, ensure_ascii=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"box_fields cannot be stored as JSON: {exc}") from None


def _row_dict(row: sqlite3.Row) -> dict:
    """An ``actions`` row as a dict; ``undone`` as bool, ``box_json`` decoded into ``box_fields``."""
    d = {k: row[k] for k in EXPORT_COLUMNS if k != "box_json"}
    d["undone"] = bool(d["undone"])
    d["box_fields"] = None if row["box_json"] is None else json.loads(row["box_json"])
    return d


# --------------------------------------------------------------------------------------------------- opening


def _read_only_uri(path: Path) -> str:
    """An SQLite URI that opens ``path`` for reading without creating anything beside it.

    ``mode=ro`` alone is enough for a rollback-journal database, but for one in WAL mode (header bytes 18-19 = 2)
    with no ``-wal`` file it would create ``-wal`` and ``-shm`` files and leave them behind. Such a database is
    complete in its main file, so it is opened ``immutable=1`` (no locking, no sidecar files). When a ``-wal`` file
    exists a writer is live (or crashed): plain ``mode=ro`` reads the WAL too.
    """
    uri = f"{path.resolve().as_uri()}?mode=ro"
    try:
        with path.open("rb") as f:
            header = f.read(20)
    except OSError:
        return uri
    wal_mode = len(header) == 20 and header[18] == 2
    if wal_mode and not Path(f"{path}-wal").exists():
        uri += "&immutable=1"
    return uri


def _inspect_existing(path: Path) -> None:
    """Raise AuditStoreError unless ``path`` (an existing, non-empty file) is an sct audit database.

    Reads the header with plain file I/O, then opens SQLite read-only (:func:`_read_only_uri`): nothing here can
    write to the file, roll back a journal into it or create files beside it, so a foreign file is left as it was.
    """
    try:
        with path.open("rb") as f:
            header = f.read(len(SQLITE_MAGIC))
    except OSError as exc:
        raise AuditStoreError(f"{path}: cannot read the audit database: {exc.strerror or exc}") from None
    if header != SQLITE_MAGIC:
        raise AuditStoreError(
            f"{path}: not an sct audit database (not SQLite: the file does not start with 'SQLite format 3'); "
            "refusing to touch it, choose another --db path"
        )
    try:
        conn = sqlite3.connect(_read_only_uri(path), uri=True, timeout=10)
    except sqlite3.Error as exc:
        raise AuditStoreError(f"{path}: cannot open the SQLite database read-only: {exc}") from None
    try:
        tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        if "meta" not in tables:
            raise AuditStoreError(
                f"{path}: an SQLite database but not an sct audit database (no meta table marking app = '{APP}'; "
                f"tables: {', '.join(tables) or 'none'}); refusing to touch it"
            )
        meta = dict(conn.execute("SELECT key, value FROM meta"))
        if meta.get("app") != APP:
            raise AuditStoreError(
                f"{path}: an SQLite database of another application (meta app = {meta.get('app')!r}, "
                f"expected {APP!r}); refusing to touch it"
            )
        try:
            version = int(meta.get("schema_version", ""))
        except ValueError:
            raise AuditStoreError(
                f"{path}: sct audit database with an unreadable schema_version {meta.get('schema_version')!r}"
            ) from None
        if version != SCHEMA_VERSION:
            raise AuditStoreError(
                f"{path}: sct audit database of schema_version {version}; this sct_viz reads version {SCHEMA_VERSION}"
            )
        if "actions" not in tables:
            raise AuditStoreError(f"{path}: sct audit database without its actions table (damaged)")
        # The meta read touches one page; quick_check reads them all, so damage in the actions table is found now
        # rather than half-way through an audit session. Audit databases are small: this takes milliseconds.
        check = [r[0] for r in conn.execute("PRAGMA quick_check")]
        if check != ["ok"]:
            raise AuditStoreError(f"{path}: corrupt sct audit database: {'; '.join(check[:3])}")
    except sqlite3.DatabaseError as exc:
        # "file is not a database", "database disk image is malformed", a hot journal read-only mode cannot replay
        raise AuditStoreError(f"{path}: corrupt or unreadable SQLite database ({exc}); refusing to touch it") from None
    finally:
        conn.close()


class AuditStore:
    """One audit database file, shared by every browser client (thread) of a server.

    A single connection is opened with ``check_same_thread=False`` and every use of it is serialised by an
    internal lock; each action is one ``BEGIN IMMEDIATE`` ... ``COMMIT`` transaction, so separate processes on the
    same file are also safe (they wait up to 10 s for the write lock).

    Args:
        path: the database file; created (with its parent folders) when missing.
        read_only: open an existing database for reading only (exports, summaries); never creates a file, and
            never leaves -wal / -shm files beside one that no writer has open.
    """

    def __init__(self, path: Path, read_only: bool = False) -> None:
        self.path = Path(path)
        self.read_only = read_only
        self._lock = threading.Lock()
        if self.path.is_dir():
            raise AuditStoreError(f"{self.path}: is a directory; the audit database must be a file path")
        exists = self.path.exists()
        if read_only and not exists:
            raise FileNotFoundError(f"audit database {self.path} does not exist")
        if exists and self.path.stat().st_size > 0:
            _inspect_existing(self.path)
            fresh = False
        elif read_only:
            raise AuditStoreError(f"{self.path}: empty file, not an sct audit database")
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise AuditStoreError(f"{self.path}: cannot create its folder: {exc}") from None
            fresh = True
        try:
            self._conn: sqlite3.Connection | None = self._connect(fresh)
        except sqlite3.Error as exc:
            if read_only:
                raise AuditStoreError(f"{self.path}: cannot open the audit database: {exc}") from None
            raise AuditStoreError(_write_problem(self.path, exc)) from None

    def _connect(self, fresh: bool) -> sqlite3.Connection:
        if self.read_only:
            conn = sqlite3.connect(_read_only_uri(self.path), uri=True, timeout=10, check_same_thread=False)
            conn.execute("PRAGMA query_only = ON")
        else:
            # isolation_level=None: no implicit transactions; _transaction() issues BEGIN IMMEDIATE itself so a
            # read-then-write (undo) holds the write lock from its first statement.
            conn = sqlite3.connect(self.path, timeout=10, isolation_level=None, check_same_thread=False)
            if fresh:
                # The schema and its marker in one transaction, before switching to WAL: a crash here leaves either
                # an empty file (a new store next time) or a complete one, never an unmarked SQLite file.
                with conn:
                    conn.execute("BEGIN IMMEDIATE")
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('app', ?)", (APP,))
                    conn.execute(
                        "INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                    )
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                conn.close()
                raise AuditStoreError(f"{self.path}: the file system does not support WAL mode (got {mode!r})")
            conn.execute("PRAGMA synchronous = FULL")  # fsync the WAL at each commit; see the module docstring
            try:
                self._probe_write(conn)
            except sqlite3.Error:
                conn.close()
                raise
        conn.row_factory = sqlite3.Row
        return conn

    @staticmethod
    def _probe_write(conn: sqlite3.Connection) -> None:
        """Raise sqlite3.Error unless ``conn`` can write: an update that changes nothing, rolled back.

        ``BEGIN IMMEDIATE`` alone succeeds on a read-only file (SQLite checks only when a page is written), and
        ``os.access`` is always true for root, so only a real write tells; the rollback leaves the file as it was.
        """
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute("UPDATE meta SET value = value WHERE key = 'app'")
        finally:
            conn.execute("ROLLBACK")

    # ----------------------------------------------------------------------------------------------- plumbing

    def _require(self, write: bool = False) -> sqlite3.Connection:
        if self._conn is None:
            raise AuditStoreError(f"{self.path}: the audit store is closed")
        if write and self.read_only:
            raise AuditStoreError(f"{self.path}: opened read-only; cannot record or undo")
        return self._conn

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction under the lock: committed on exit, rolled back on an exception.

        An SQLite failure (read-only, disk full, lock timeout, at any statement or the commit) is raised as
        :class:`AuditWriteError` after the rollback, so the caller knows nothing was written and may retry.
        """
        with self._lock:
            conn = self._require(write=True)
            try:
                with conn:  # commit() / rollback() of the BEGIN below
                    conn.execute("BEGIN IMMEDIATE")
                    yield conn
            except sqlite3.Error as exc:
                if conn.in_transaction:  # a failed COMMIT can leave the transaction open, holding the write lock
                    try:
                        conn.execute("ROLLBACK")
                    except sqlite3.Error:
                        pass
                raise AuditWriteError(_write_problem(self.path, exc)) from None

    def __enter__(self) -> AuditStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection (idempotent); later calls raise AuditStoreError."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    # ----------------------------------------------------------------------------------------------- writing

    def record(
        self,
        seq: str,
        frame: int,
        box: str,
        action: str,
        note: str = "",
        client: str = "",
        box_fields: dict | None = None,
        time_s: float | None = None,
    ) -> int:
        """Record one action in its own committed transaction and return its id.

        Args:
            seq: 4-digit sequence name, e.g. "0010".
            frame: frame index >= 0.
            box: box id of the scene ("gt:3", "pred:0", "pgt:12", "missed:1") or "frame" / "frame:<n>".
            action: one of :data:`ACTIONS`; it must suit the box kind (:data:`ACTION_BOXES`).
            note: free text, at most 2000 characters, stored verbatim.
            client: who acted (a browser client id), the unit of :meth:`undo_last`.
            box_fields: the box's fields to keep with the action (JSON-serialisable; numpy values are converted).
            time_s: when the action was taken, seconds since the epoch; default now. An action retried after a
                failed write keeps the time it was taken.

        Raises:
            ValueError: a field is invalid (the message names it); nothing is written.
            AuditWriteError: SQLite could not write (the message says why); nothing is written, retry later.
        """
        frame_i = _validate(seq, frame, box, action, note, client)
        box_json = _box_json(box_fields)
        if time_s is None:
            time_s = time.time()
        elif isinstance(time_s, bool) or not isinstance(time_s, int | float) or not math.isfinite(time_s):
            raise ValueError(f"time_s must be a finite number of seconds since the epoch, got {time_s!r}")
        with self._transaction() as conn:
            cur = conn.execute(
                "INSERT INTO actions (seq, frame, box, action, note, time, client, box_json) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (seq, frame_i, box, action, note, float(time_s), client, box_json),
            )
            row_id = cur.lastrowid
        assert row_id is not None
        return int(row_id)

    def undo_last(self, client: str) -> dict | None:
        """Mark ``client``'s latest live action undone (one transaction) and return it; None when it has none.

        Raises AuditWriteError when SQLite could not write (nothing is changed; retry later).
        """
        with self._transaction() as conn:
            row = conn.execute(
                "SELECT * FROM actions WHERE client = ? AND undone = 0 ORDER BY id DESC LIMIT 1", (client,)
            ).fetchone()
            if row is None:
                return None
            conn.execute("UPDATE actions SET undone = 1 WHERE id = ?", (row["id"],))
        undone = _row_dict(row)
        undone["undone"] = True
        return undone

    # ----------------------------------------------------------------------------------------------- reading

    def _select(self, sql: str, params: tuple = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._require().execute(sql, params).fetchall()

    def actions(self, seq: str | None = None, frame: int | None = None, include_undone: bool = False) -> list[dict]:
        """Actions in id (= time) order, optionally of one sequence and/or frame, undone ones only if asked.

        Each is a dict with keys id, seq, frame, box, action, note, time, client, undone (bool) and box_fields
        (dict or None).
        """
        where, params = [], []
        if seq is not None:
            where.append("seq = ?")
            params.append(seq)
        if frame is not None:
            where.append("frame = ?")
            params.append(int(frame))
        if not include_undone:
            where.append("undone = 0")
        sql = "SELECT * FROM actions" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        return [_row_dict(r) for r in self._select(sql, tuple(params))]

    def flags_for(self, seq: str, frame: int) -> dict[str, list[str]]:
        """Live actions on one frame grouped by box id, in the order they were taken (to redraw flags on reload)."""
        flags: dict[str, list[str]] = {}
        for r in self._select(
            "SELECT box, action FROM actions WHERE seq = ? AND frame = ? AND undone = 0 ORDER BY id", (seq, int(frame))
        ):
            flags.setdefault(r["box"], []).append(r["action"])
        return flags

    def summary(self) -> dict:
        """Counts of live actions: total, per action (every action of the vocabulary), per sequence, per client,
        distinct (seq, frame) pairs touched, plus the number undone and the time span."""
        rows = self._select("SELECT seq, frame, action, client, time, undone FROM actions")
        live = [r for r in rows if not r["undone"]]
        per_action = dict.fromkeys(ACTIONS, 0)
        per_seq: dict[str, int] = {}
        per_client: dict[str, int] = {}
        for r in live:
            per_action[r["action"]] = per_action.get(r["action"], 0) + 1
            per_seq[r["seq"]] = per_seq.get(r["seq"], 0) + 1
            per_client[r["client"]] = per_client.get(r["client"], 0) + 1
        times = [r["time"] for r in live]
        return {
            "db": str(self.path),
            "actions": len(live),
            "undone": len(rows) - len(live),
            "per_action": per_action,
            "per_seq": dict(sorted(per_seq.items())),
            "per_client": dict(sorted(per_client.items())),
            "frames_touched": len({(r["seq"], r["frame"]) for r in live}),
            "first_time": min(times) if times else None,
            "last_time": max(times) if times else None,
        }

    def export(self, out: Path, fmt: ExportFormat = "jsonl", include_undone: bool = False) -> int:
        """Write the actions to ``out`` atomically (a temporary file in the same folder, fsynced, then renamed) and
        return how many were written.

        ``jsonl``: one JSON object per line, keys as :meth:`actions` (``box_fields`` nested). ``csv``: a header row of
        :data:`EXPORT_COLUMNS`, ``undone`` as 0/1 and ``box_json`` as JSON text (empty when absent).
        """
        if fmt not in ("jsonl", "csv"):
            raise ValueError(f"export format must be 'jsonl' or 'csv', got {fmt!r}")
        out = Path(out)
        if out.is_dir():
            raise ValueError(f"export target {out} is a directory; give a file path")
        if out.exists() and out.resolve() == self.path.resolve():
            raise AuditStoreError(f"refusing to export over the audit database itself ({out})")
        rows = self.actions(include_undone=include_undone)  # one SELECT: a consistent snapshot

        def write(tmp: Path) -> None:
            with tmp.open("w", encoding="utf-8", newline="") as f:
                if fmt == "jsonl":
                    for r in rows:
                        f.write(json.dumps(r, ensure_ascii=False) + "\n")
                else:
                    writer = csv.writer(f)
                    writer.writerow(EXPORT_COLUMNS)
                    for r in rows:
                        box_json = "" if r["box_fields"] is None else json.dumps(r["box_fields"], ensure_ascii=False)
                        writer.writerow([*(r[k] for k in EXPORT_COLUMNS[:8]), int(r["undone"]), box_json])

        atomic_write(out, write)
        return len(rows)


# --------------------------------------------------------------------------------------------------- commands

#: Keys of one JSONL export record (:meth:`AuditStore.actions`).
_JSONL_KEYS = frozenset(EXPORT_COLUMNS[:-1]) | {"box_fields"}


def is_export(path: Path) -> bool:
    """Whether ``path`` is an earlier output of :meth:`AuditStore.export` (either format), which an export may
    replace: an empty file (an export of no action), or one whose first line is the CSV header
    (:data:`EXPORT_COLUMNS`) or a JSON object with exactly an exported action's keys. Anything else (unreadable,
    binary, another program's file) is not. Only the first line is read, so a large foreign file costs nothing."""
    try:
        with Path(path).open("rb") as f:
            first = f.readline(1 << 20)
    except OSError:
        return False
    if not first:
        return True
    try:
        line = first.decode("utf-8").rstrip("\r\n")
        if line == ",".join(EXPORT_COLUMNS):
            return True
        record = json.loads(line)
    except ValueError:  # UnicodeDecodeError and json.JSONDecodeError are ValueErrors
        return False
    return isinstance(record, dict) and set(record) == _JSONL_KEYS


def export_command(db: Path, out: Path, format: ExportFormat = "jsonl", include_undone: bool = False) -> None:
    """Export an audit database to JSON lines or CSV (written atomically).

    ``sct-viz audit export`` first refuses an ``out`` that is the database (or its -wal / -shm files), lies in a data
    set, or is an existing file that is not an export (:func:`is_export`) unless ``--force``
    (:func:`sct_viz.cli.audit_export`); this function replaces any file but the database itself.

    Args:
        db: the audit database to read; it must exist (it is opened read-only, never created).
        out: the file to write; its folder is created when missing, an existing file is replaced.
        format: jsonl (one JSON object per action) or csv (one row per action, box fields as JSON text).
        include_undone: also export actions that were undone (their undone column is 1).
    """
    with AuditStore(db, read_only=True) as store:
        n = store.export(out, format, include_undone=include_undone)
    print(f"sct-viz audit: wrote {n} actions from {db} to {out} ({format})")


def summary_command(db: Path, json_out: bool = False) -> None:
    """Print what an audit database holds: actions per type, sequence and client, frames touched.

    Args:
        db: the audit database to read; it must exist (it is opened read-only, never created).
        json_out: print the summary as one JSON object instead of text.
    """
    with AuditStore(db, read_only=True) as store:
        s = store.summary()
    if json_out:
        print(json.dumps(s, indent=2, ensure_ascii=False))
        return

    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k or '(anonymous)'} {v}" for k, v in d.items() if v) or "none"

    span = ""
    if s["first_time"] is not None:
        fmt = "%Y-%m-%d %H:%M"
        span = f", {time.strftime(fmt, time.localtime(s['first_time']))} to "
        span += time.strftime(fmt, time.localtime(s["last_time"]))
    print(f"{s['db']}: {s['actions']} actions on {s['frames_touched']} frames ({s['undone']} undone){span}")
    print(f"  by action:   {counts(s['per_action'])}")
    print(f"  by sequence: {counts(s['per_seq'])}")
    print(f"  by client:   {counts(s['per_client'])}")
