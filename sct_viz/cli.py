"""``sct-viz``: the debugging and annotation-audit tool."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro

from sct_core import kitti
from sct_core.data import cache_dir, data_dir, ensure_sequences, resolve_root
from sct_core.workers import INTERRUPTS, interrupt_message, is_interrupt, keep_freed_memory
from sct_viz import DEFAULT_CHECKPOINT
from sct_viz.audit import ExportFormat

RootArg = Annotated[
    Path | None,
    tyro.conf.arg(
        help="KITTI tracking root; default: $SCT_KITTI_ROOT, else the embedded synthetic data set "
        "(generated on first use)."
    ),
]


def serve(
    seq: str,
    root: RootArg = None,
    checkpoint: Path | None = None,
    predictions: Path | None = None,
    traces: Path | None = None,
    audit_db: Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    split: str = "training",
) -> None:
    """Open the browser app on one sequence: frames, LiDAR, GT, predictions, pseudo-GT traces, audit.

    Args:
        seq: sequence to show, e.g. 0010.
        root: KITTI tracking root.
        checkpoint: trained model for predictions and the box image B~ (default: the checkpoint shipped in assets/
            when there is one, else an untrained model, whose pseudo-GT is that of the start of training).
        predictions: folder of SSSS.txt KITTI results files to show instead of running the model; it must hold
            SSSS.txt of the sequence (else an error: the model's boxes are never shown in their place).
        traces: folder of SSSS/NNNNNN.npz pseudo-GT traces (from sct-core pseudo-gt); it must hold SSSS/ of the
            sequence; default: computed per frame.
        audit_db: SQLite audit database (created if absent); default: audit.db in the sct data folder. It must be
            writable (a read-only file or folder is refused at start-up); an action whose write fails later stays
            pending in its tab, which says so, until Retry saving writes it.
        host: address to bind (IPv4 or IPv6, e.g. ::1); 127.0.0.1 keeps the app private to this machine. Any
            other than a loopback address (0.0.0.0, ::, a LAN address) opens the app and its audit actions to the
            network, with no login: a warning says so.
        port: port to listen on, 0..65535 (0: any free port; the printed URL names it).
        split: training or testing.
    """
    from sct_core.prepare import PreparedSequence
    from sct_viz.app import App, check_port_number, is_loopback
    from sct_viz.audit import AuditStore, AuditStoreError
    from sct_viz.sources import Sources, predictions_file, traces_folder

    name = kitti.seq_name(seq, "--seq")
    # Every slip of the command line is told before the data set is generated or the model loads.
    check_port_number(port)
    if not is_loopback(host):  # also resolves the host: an unknown name is an error naming --host
        print(
            f"sct-viz: warning: --host {host} is not a loopback address: the app and its audit actions are open to "
            f"anyone who can reach this machine on port {port}, with no login",
            file=sys.stderr,
            flush=True,
        )
    if predictions is not None:
        predictions_file(predictions, name)
    if traces is not None:
        traces_folder(traces, name)
    audit_db = audit_db or data_dir() / "audit.db"
    try:
        AuditStore(audit_db).close()  # refuses a database it cannot write (it creates a missing one)
    except AuditStoreError as exc:
        raise AuditStoreError(f"--audit-db {exc}") from None
    data_root = ensure_sequences(resolve_root(root), [name])
    sequence = kitti.KittiTracking(data_root.path, split).sequence(name)
    if checkpoint is None and DEFAULT_CHECKPOINT.is_file():
        checkpoint = DEFAULT_CHECKPOINT
    prepared = PreparedSequence(sequence, cache_dir(data_root.path) / split / name)
    sources = Sources(sequence, prepared, predictions, checkpoint, traces)
    app = App(sequence, host=host, port=port, sources=sources, audit_db=audit_db)
    print(f"sct-viz: sequence {name} of {data_root.path} at {app.url}  (Ctrl-C to stop)", flush=True)
    try:
        app.run()
    finally:
        app.stop()


def audit_export(
    db: Path, out: Path, format: ExportFormat = "jsonl", include_undone: bool = False, force: bool = False
) -> None:
    """Export an audit database to JSON lines or CSV (written atomically).

    Args:
        db: the audit database to read; it must exist (it is opened read-only, never created).
        out: the file to write; its folder is created when missing. An existing file is replaced only when it is an
            earlier export (JSON lines or CSV of this command), or with --force; never the database itself, its
            -wal / -shm files, or a file in a data set's folders.
        format: jsonl (one JSON object per action) or csv (one row per action, box fields as JSON text).
        include_undone: also export actions that were undone (their undone column is 1).
        force: replace an existing --out that is not an export.
    """
    from sct_core.outputs import check_output
    from sct_viz.audit import export_command, is_export

    sidecars = [Path(db), *(Path(f"{db}-{s}") for s in ("wal", "shm", "journal"))]
    check_output(
        out, "--out", kind="file", inputs={"--db": sidecars}, own=is_export, force=force, command="sct-viz audit export"
    )
    export_command(db, out, format, include_undone)


def audit(db: Path) -> None:
    """Audit databases: `sct-viz audit summary --db F` and `sct-viz audit export --db F --out OUT --format jsonl|csv`.

    Args:
        db: the audit database.
    """
    from sct_viz.audit import summary_command

    summary_command(db)


def _commands() -> tuple[dict, dict]:
    from sct_viz.audit import summary_command
    from sct_viz.report import render

    return {"serve": serve, "render": render, "audit": audit}, {"export": audit_export, "summary": summary_command}


def run(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status."""
    from sct_viz.app import PortInUseError
    from sct_viz.audit import AuditStoreError

    args = list(sys.argv[1:] if argv is None else argv)
    commands, audit_commands = _commands()
    try:
        if args[:1] == ["audit"] and args[1:2] and args[1] in audit_commands:
            tyro.extras.subcommand_cli_from_dict(
                audit_commands,
                prog="sct-viz audit",
                args=args[1:],
                description="Export or summarise an audit database.",
            )
        else:
            tyro.extras.subcommand_cli_from_dict(
                commands, prog="sct-viz", args=args, description="Debugging and annotation-audit tool for SCT."
            )
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        # render re-raises Ctrl-C with a one-line account of what was kept; serve just stops.
        print(f"sct-viz: {interrupt_message(exc) or 'stopped'}", file=sys.stderr, flush=True)
        return 130
    except (
        kitti.KittiFormatError,
        kitti.UnknownSequenceError,
        FileNotFoundError,
        ValueError,
        PortInUseError,
        AuditStoreError,
    ) as exc:
        print(f"sct-viz: error: {exc}", file=sys.stderr)
        return 2
    return 0


def entrypoint() -> None:
    keep_freed_memory()  # the process is this command's alone: freed tensors stay for reuse
    sys.exit(run())
