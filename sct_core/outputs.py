"""Where a command may write, and how: the rules that keep a user's data safe from a slip of ``--out``.

Every command that writes checks its output before it reads or computes anything (:func:`check_output`):

1. **Never into a data set.** Nothing is written inside a KITTI folder's modality folders (``velodyne``,
   ``image_02``, ``label_02``, ``calib``, ``oxts``, ``poses``, the object benchmark's ``label_2`` ..., a raw drive's
   ``velodyne_points``): a results file written into ``label_02`` would replace the labels.
2. **Never over its own inputs.** An output path that is one of the files or folders the command reads (the
   predictions ``evaluate`` scores, the checkpoint ``predict`` loads) is refused.
3. **Never over another program's file** without ``--force``. A command replaces its own earlier output (a
   record beside it says so: ``predict.json``, ``summary.json``, a metrics file's keys), and nothing else.

A refusal is an :class:`OutputError` (a ValueError: the command line prints it on one line, exit status 2) naming
the option and the path, raised before anything is written.

Writes go through :func:`atomic_write`: a temporary file beside the target, then a rename, so a reader (or a
killed run) never sees a half-written file and an earlier file stays whole until the new one is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

__all__ = [
    "MODALITY_FOLDERS",
    "OutputError",
    "atomic_write",
    "file_sha256",
    "write_json_atomic",
    "data_set_folder",
    "check_output",
]

MODALITY_FOLDERS: frozenset[str] = frozenset(
    {
        # KITTI tracking (and what the synthetic generator adds beside it)
        "velodyne",
        "image_00",
        "image_01",
        "image_02",
        "image_03",
        "label_02",
        "calib",
        "oxts",
        "poses",
        "flow_02",
        "depth_02",
        # KITTI object benchmark
        "image_2",
        "image_3",
        "label_2",
        "planes",
        # KITTI raw drives
        "velodyne_points",
    }
)
"""Folder names that hold a data set's own files; no command writes inside one of them."""

_SPLITS = ("training", "testing")


class OutputError(ValueError):
    """An output path a command refuses to write; the message names the option and the path."""


def atomic_write(path: str | Path, writer: Callable[[Path], None], *, single_writer: bool = False) -> Path:
    """``writer(tmp)`` then rename ``tmp`` over ``path`` (its folder is created); returns ``path``. The one way
    every command writes a file.

    A reader never sees a half-written file (the rename is atomic, and the data is fsynced before it), and a write
    that fails (or Ctrl-C) leaves the earlier file whole and no temporary file behind; only a process killed
    outright (SIGKILL, power) can leave its temporary, which nothing reads. The temporary name is the process's own
    (pid and a random token) and keeps the suffix, since some writers pick the format by it (``.png``, ``.npz``), so
    two processes writing the same file never rename each other's away. ``single_writer``: only one process ever
    writes ``path`` (a training run's checkpoint, held by that run), so the temporary is ``.NAME.tmp``, always the
    same, and a killed save's leftover (as large as a checkpoint) is overwritten by the next save instead of
    piling up.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if single_writer:
        tmp = path.with_name(f".{path.name}.tmp")
    else:
        tmp = path.with_name(f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        writer(tmp)
        # The data reaches the disk before the rename does: a power cut cannot leave a renamed empty file.
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file, hex (read in 1 MiB pieces): what a record names an input by (a checkpoint)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def write_json_atomic(path: str | Path, data: Mapping | list) -> Path:
    """``data`` as indented JSON (strict: no NaN) at ``path``, atomically."""

    def write(tmp: Path) -> None:
        with tmp.open("w") as fh:
            json.dump(data, fh, indent=1, allow_nan=False)
            fh.write("\n")

    return atomic_write(path, write)


def _is_data_set_split(folder: Path) -> bool:
    """Whether ``folder`` is a data set's split (or raw drive) folder: named training / testing, or holding at
    least two modality folders (a raw drive: ``image_02``, ``oxts``, ``velodyne_points``)."""
    if folder.name in _SPLITS:
        return True
    try:
        return sum((folder / name).is_dir() for name in MODALITY_FOLDERS) >= 2
    except OSError:
        return False


def data_set_folder(path: str | Path) -> Path | None:
    """The modality folder of a data set that holds ``path`` (or is it), else None.

    A folder counts when it bears a modality name (:data:`MODALITY_FOLDERS`) and sits in a split folder
    (``training``, ``testing``) or beside another modality folder; a folder of one's own that happens to be
    called ``calib`` does not.
    """
    p = Path(path).expanduser().absolute()
    for folder in (p, *p.parents):
        if folder.name in MODALITY_FOLDERS and _is_data_set_split(folder.parent):
            return folder
    return None


def _same(a: Path, b: Path) -> bool:
    try:
        return a.expanduser().resolve() == b.expanduser().resolve()
    except OSError:
        return False


def check_output(
    out: str | Path,
    option: str,
    *,
    kind: str,
    writes: Iterable[str | Path] = (),
    inputs: Mapping[str, str | Path | Iterable[str | Path] | None] | None = None,
    own: Callable[[Path], bool] | None = None,
    force: bool = False,
    command: str = "this command",
) -> Path:
    """Refuse an output a command must not write (module docstring), before anything is written; returns ``out``.

    Args:
        out: the output path given on the command line.
        option: its option, for the message (``--out``).
        kind: ``"file"`` (``out`` is the file written) or ``"dir"`` (a folder the command writes into).
        writes: for a folder, the files the command will write in it (relative to ``out``; checked for rule 3).
            For a file, ``out`` itself.
        inputs: what the command reads, by option name (``{"--predictions": P}``): a path or several, files or
            folders; ``out`` (and, for a folder, each file it writes) must be none of them and, for an input
            folder, not that folder itself.
        own: whether an existing file is this command's own earlier output (then it is replaced freely);
            None: no existing file is.
        force: replace existing files that are not the command's own.
        command: the command's name, for the message.

    Raises:
        OutputError: ``out`` is a folder where a file is written or the reverse, lies in a data set's modality
            folder, is an input, or would replace a file that is not the command's own output without ``force``.
    """
    if kind not in ("file", "dir"):
        raise ValueError(f"kind must be 'file' or 'dir', got {kind!r}")
    out = Path(out).expanduser()
    if kind == "file" and out.is_dir():
        raise OutputError(f"{option} {out} is a folder; give the path of the file to write")
    if kind == "dir" and out.exists() and not out.is_dir():
        raise OutputError(f"{option} {out} is a file; give a folder to write into")
    if (folder := data_set_folder(out)) is not None:
        raise OutputError(
            f"{option} {out} lies in the data set folder {folder}; {command} never writes into a data set's "
            "modality folders (velodyne, image_02, label_02, calib, oxts, poses, ...): write outside them"
        )
    targets = [out] if kind == "file" else [out / w for w in writes]
    for name, value in (inputs or {}).items():
        if value is None:
            continue
        paths = [Path(value)] if isinstance(value, str | Path) else [Path(v) for v in value]
        for p in paths:
            if _same(out, p) or any(_same(t, p) for t in targets):
                raise OutputError(
                    f"{option} {out} is what {command} reads ({name} {p}); write its output somewhere else"
                )
    if not force:
        for target in targets:
            if target.is_file() and not (own is not None and own(target)):
                raise OutputError(
                    f"{option}: {target} exists and is not an output of {command}; pass --force to replace it, "
                    "or write somewhere else"
                )
    return out
