"""Which KITTI layout a folder holds, and a raw-data drive laid out as a tracking sequence (``sct-core import-raw``).

Every command reads the KITTI *tracking* layout (paper, section IV "Experiments": KITTI tracking sequences)::

    ROOT/training/velodyne/SSSS/NNNNNN.bin   ROOT/training/image_02/SSSS/NNNNNN.png
    ROOT/training/calib/SSSS.txt             ROOT/training/oxts/SSSS.txt (or poses/SSSS.txt)

People also have, and pass as ``--root``:

- the KITTI **object benchmark** ``ROOT/training/{velodyne,image_2,calib,label_2}/NNNNNN.*``: single frames with
  no frame after them, which the method cannot track (it needs K consecutive scans);
- KITTI **raw-data drives** ``DATE/DATE_drive_NNNN_sync/{velodyne_points,image_02,oxts}/data/NNNNNNNNNN.*`` with
  the date's calibration beside them (``DATE/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt``): consecutive scans
  in another layout. :func:`import_raw` lays a drive out as a tracking sequence with symbolic links (nothing is
  copied) and the drive's OxTS rows as ``oxts/SSSS.txt``, the tracking benchmark's own pose source, from which
  :attr:`sct_core.kitti.TrackingSequence.T_w_cam` makes the poses as the devkit does;
- a folder one level too deep (``ROOT/training`` or ``ROOT/training/velodyne``), an empty folder, or an unrelated one.

:func:`detect_layout` tells them apart by looking at a few folder entries (no file is read), and
:func:`check_tracking_root` turns anything but a tracking root into one line naming what was found and what is
expected (:class:`LayoutError`, exit status 2 in the commands).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from sct_core import kitti

LayoutKind = Literal["tracking", "object", "raw_drive", "raw_drives", "split", "modality", "empty", "unknown"]

SPLITS = ("training", "testing")
TRACKING_FOLDERS = ("velodyne", "image_02", "label_02", "calib", "oxts", "poses")
RAW_DRIVE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_\d{4}_(sync|extract)$")
RAW_CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
IMPORT_RECORD = "import_raw.json"
EXPECTED = (
    "expected a KITTI tracking root: ROOT/training/velodyne/SSSS/NNNNNN.bin with image_02/SSSS/, calib/SSSS.txt and "
    "oxts/SSSS.txt or poses/SSSS.txt beside it"
)


class LayoutError(ValueError):
    """A folder given as a KITTI tracking root holds another layout (or none); the message is one line."""


@dataclass(frozen=True)
class Layout:
    """What :func:`detect_layout` found at ``path``.

    ``kind``: ``tracking`` (usable as it is), ``object`` (object benchmark), ``raw_drive`` (one raw-data drive
    folder), ``raw_drives`` (a folder holding drive folders, e.g. a date folder), ``split`` (``ROOT/training`` given
    for ``ROOT``), ``modality`` (``ROOT/training/velodyne`` given), ``empty``, ``unknown``. ``found``: what was seen,
    in words, for the message; ``drives``: the raw drive folders, sorted; ``root``: for ``split`` and ``modality``,
    the tracking root meant.
    """

    kind: LayoutKind
    path: Path
    found: str
    drives: tuple[Path, ...] = ()
    root: Path | None = None


def _visible(folder: Path) -> list[os.DirEntry]:
    """The entries of ``folder`` whose names do not start with a dot (``.DS_Store``, ``.cache`` ...), sorted."""
    try:
        with os.scandir(folder) as it:
            return sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
    except OSError:
        return []


def _count(folder: Path, suffix: str) -> int:
    """Files directly in ``folder`` ending in ``suffix``."""
    try:
        with os.scandir(folder) as it:
            return sum(1 for e in it if e.name.endswith(suffix) and e.is_file())
    except OSError:
        return 0


def _is_object_split(split: Path) -> bool:
    """Object-benchmark split: ``image_2/`` or ``label_2/``, or scans directly in ``velodyne/`` (tracking keeps
    them in ``velodyne/SSSS/``)."""
    return (split / "image_2").is_dir() or (split / "label_2").is_dir() or _count(split / "velodyne", ".bin") > 0


def _is_tracking_split(split: Path) -> bool:
    return not _is_object_split(split) and any((split / sub).is_dir() for sub in TRACKING_FOLDERS)


def is_raw_drive(folder: Path) -> bool:
    """Whether ``folder`` is a KITTI raw-data drive (it holds ``velodyne_points/data/``)."""
    return (Path(folder) / "velodyne_points" / "data").is_dir()


def find_drives(folder: Path) -> list[Path]:
    """The raw-data drive folders in ``folder`` or one level below it (a date folder, or a folder of date
    folders), sorted by name; ``folder`` itself when it is one."""
    folder = Path(folder)
    if is_raw_drive(folder):
        return [folder]
    drives = []
    for e in _visible(folder):
        if e.is_dir():
            sub = Path(e.path)
            if is_raw_drive(sub):
                drives.append(sub)
            elif not RAW_DRIVE_RE.match(e.name):  # a date folder: look one level down, no deeper
                drives += [Path(d.path) for d in _visible(sub) if d.is_dir() and is_raw_drive(Path(d.path))]
    return sorted(drives, key=lambda p: p.name)


def detect_layout(path: str | Path) -> Layout:
    """What ``path`` holds (:class:`Layout`), from folder entries alone; ``path`` must be a folder."""
    path = Path(path)
    splits = [path / s for s in SPLITS if (path / s).is_dir()]
    for split in splits:
        if _is_object_split(split):
            n = _count(split / "velodyne", ".bin")
            return Layout("object", path, f"{n} scans in {split.name}/velodyne/NNNNNN.bin, label_2/, image_2/")
    if any(_is_tracking_split(s) for s in splits):
        return Layout("tracking", path, "a KITTI tracking root")
    if path.name in SPLITS:
        if _is_object_split(path):
            n = _count(path / "velodyne", ".bin")
            return Layout("object", path, f"{n} scans in velodyne/NNNNNN.bin, label_2/, image_2/")
        if _is_tracking_split(path):
            return Layout("split", path, f"the {path.name}/ folder of a KITTI tracking root", root=path.parent)
    if path.name in TRACKING_FOLDERS and _is_tracking_split(path.parent):
        return Layout(
            "modality",
            path,
            f"the {path.parent.name}/{path.name}/ folder of a KITTI tracking root",
            root=path.parents[1],
        )
    if is_raw_drive(path):
        n = _count(path / "velodyne_points" / "data", ".bin")
        return Layout("raw_drive", path, f"a KITTI raw-data drive, {n} scans in velodyne_points/data/", (path,))
    if drives := find_drives(path):
        names = ", ".join(d.name for d in drives[:3]) + (" ..." if len(drives) > 3 else "")
        return Layout("raw_drives", path, f"{len(drives)} KITTI raw-data drive(s): {names}", tuple(drives))
    entries = _visible(path)
    if not entries and all(not _visible(s) for s in splits):
        return Layout("empty", path, "an empty folder" if not splits else f"only an empty {splits[0].name}/")
    shown = ", ".join(e.name + ("/" if e.is_dir() else "") for e in entries[:5]) + (" ..." if len(entries) > 5 else "")
    return Layout("unknown", path, f"no KITTI data it knows (found: {shown})")


def suggested_out(layout: Layout) -> Path:
    """Where the printed ``import-raw`` command lays a drive (or a folder of drives) out: a new folder in the
    working directory, named after it (never inside the download: no command writes into a data set)."""
    stem = layout.path.resolve().name
    stem = stem[: -len("_sync")] if stem.endswith("_sync") else stem
    return Path.cwd() / f"kitti_tracking_{stem or 'drive'}"


def import_command(layout: Layout) -> str:
    """The exact ``sct-core import-raw`` command that lays out the drive(s) of ``layout``."""
    return (
        f"sct-core import-raw --drive {shlex.quote(str(layout.path))} --out {shlex.quote(str(suggested_out(layout)))}"
    )


def layout_message(layout: Layout, option: str = "--root") -> str:
    """One line for a ``layout`` that is not a tracking root: what ``option`` names, what was found in it, and what
    is expected or the command that makes it so."""
    where = f"{option} {layout.path}"
    if layout.kind == "object":
        return (
            f"{where} is a KITTI object-benchmark folder ({layout.found}): its frames are single scans with no frame "
            "after them, and sct tracks points over consecutive frames; "
            + EXPECTED
            + " (a KITTI tracking download, or a raw-data drive laid out by `sct-core import-raw`)"
        )
    if layout.kind in ("raw_drive", "raw_drives"):
        out = shlex.quote(str(suggested_out(layout)))
        what = (
            "it as a tracking sequence" if layout.kind == "raw_drive" else "them as tracking sequences 0000, 0001, ..."
        )
        return (
            f"{where} holds {layout.found}; sct reads the KITTI tracking layout: lay {what} out with "
            f"`{import_command(layout)}`, then pass --root {out}"
        )
    if layout.kind in ("split", "modality"):
        return f"{where} is {layout.found}: pass the root that holds training/, --root {layout.root}"
    if layout.kind == "empty":
        return f"{where} is {layout.found}: " + EXPECTED + " (or a raw-data drive, for `sct-core import-raw`)"
    return f"{where} holds {layout.found}: " + EXPECTED + " (or a raw-data drive, for `sct-core import-raw`)"


def check_tracking_root(path: str | Path, option: str = "--root") -> None:
    """LayoutError (one line, :func:`layout_message`) unless the folder ``path`` is a KITTI tracking root."""
    layout = detect_layout(path)
    if layout.kind != "tracking":
        raise LayoutError(layout_message(layout, option))


# ------------------------------------------------------------------------------------------ raw-data drives
def _raw_calib_values(path: Path) -> dict[str, np.ndarray]:
    """``key: v1 v2 ...`` lines of a raw-data calibration file; keys whose values are not numbers (calib_time) are
    left out."""
    values: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(path.read_text(errors="replace").splitlines(), 1):
        key, sep, rest = raw.partition(":")
        if not sep:
            if raw.strip():
                raise kitti.KittiFormatError(f"{path}:{lineno}: expected 'key: values', got {raw.strip()[:60]!r}")
            continue
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # calib_time: 09-Jan-2012 13:57:47
    return values


def _need(values: dict[str, np.ndarray], path: Path, key: str, count: int) -> np.ndarray:
    if key not in values:
        raise kitti.KittiFormatError(f"{path}: missing key {key}: (a KITTI raw-data calibration file has it)")
    v = values[key]
    if v.size != count:
        raise kitti.KittiFormatError(f"{path}: {key} has {v.size} values, expected {count}")
    if not np.all(np.isfinite(v)):
        raise kitti.KittiFormatError(f"{path}: {key} has a non-finite value")
    return v


def _rigid(values: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """(3, 4) [R | T] of a raw-data ``calib_velo_to_cam.txt`` / ``calib_imu_to_velo.txt`` (keys R: and T:)."""
    R = _need(values, path, "R", 9).reshape(3, 3)
    T = _need(values, path, "T", 3).reshape(3, 1)
    return np.hstack([R, T])


def find_raw_calib(drive: Path, calib_dir: Path | None = None) -> Path:
    """The folder holding the three raw-data calibration files of ``drive``: ``calib_dir`` when given, else the
    drive folder or its date folder (where KITTI's calibration archive puts them). FileNotFoundError naming the
    files and the folders looked in."""
    places = [Path(calib_dir)] if calib_dir is not None else [Path(drive), Path(drive).parent]
    for place in places:
        if all((place / f).is_file() for f in RAW_CALIB_FILES):
            return place
    looked = " or ".join(str(p) for p in places)
    missing = [f for f in RAW_CALIB_FILES if not (places[0] / f).is_file()]
    hint = "" if calib_dir is not None else "; pass --calib-dir (KITTI's DATE_calib.zip holds them)"
    raise FileNotFoundError(f"raw-data calibration {', '.join(missing)} not found in {looked}{hint}")


def read_raw_calib(folder: Path) -> kitti.Calib:
    """The tracking-style :class:`~sct_core.kitti.Calib` of a raw-data date: P0..P3 = P_rect_00..03 and
    R_rect = R_rect_00 from ``calib_cam_to_cam.txt``, Tr_velo_cam = [R | T] of ``calib_velo_to_cam.txt``,
    Tr_imu_velo = [R | T] of ``calib_imu_to_velo.txt`` (the devkit's meaning of each: tracking calib files are
    these rows under other names)."""
    folder = Path(folder)
    cam_path, velo_path, imu_path = (folder / f for f in RAW_CALIB_FILES)
    cam = _raw_calib_values(cam_path)
    P = {f"P{i}": _need(cam, cam_path, f"P_rect_0{i}", 12).reshape(3, 4) for i in range(4)}
    R_rect = _need(cam, cam_path, "R_rect_00", 9).reshape(3, 3)
    Tr_velo_cam = _rigid(_raw_calib_values(velo_path), velo_path)
    Tr_imu_velo = _rigid(_raw_calib_values(imu_path), imu_path)
    for name, m, path in (
        ("R_rect_00", R_rect, cam_path),
        ("R of velo_to_cam", Tr_velo_cam[:, :3], velo_path),
        ("R of imu_to_velo", Tr_imu_velo[:, :3], imu_path),
    ):
        if np.linalg.matrix_rank(m) < 3:
            raise kitti.KittiFormatError(f"{path}: {name} is singular (its 3x3 part cannot be inverted)")
    return kitti.Calib(P=P, R_rect=R_rect, Tr_velo_cam=Tr_velo_cam, Tr_imu_velo=Tr_imu_velo, source=cam_path)


def _raw_frames(folder: Path, suffix: str) -> dict[int, Path]:
    """Frame number -> file of a raw-data ``data/`` folder (10-digit names ``0000000000.bin``)."""
    out = {}
    for e in _visible(folder):
        stem, dot, ext = e.name.partition(".")
        if dot and "." + ext == suffix and stem.isdigit() and len(stem) == 10:
            out[int(stem)] = Path(e.path)
    return dict(sorted(out.items()))


def is_import_folder(folder: Path) -> bool:
    """Whether ``folder`` was made by :func:`import_raw` (its :data:`IMPORT_RECORD`)."""
    try:
        record = json.loads((Path(folder) / IMPORT_RECORD).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and record.get("command") == "sct-core import-raw"


@dataclass(frozen=True)
class ImportedDrive:
    """One drive laid out by :func:`import_raw`: its sequence name, the frames of each modality and notes."""

    drive: Path
    seq: str
    scans: int
    images: int
    oxts: int
    notes: tuple[str, ...] = ()


def import_raw(
    drive: str | Path, out: str | Path, seq: str = "0000", calib_dir: str | Path | None = None
) -> list[ImportedDrive]:
    """Lay KITTI raw-data drive(s) out as tracking sequences under ``out`` (symbolic links, nothing copied).

    ``drive`` is a drive folder (``DATE_drive_NNNN_sync``), or a folder holding drives (a date folder), which are
    laid out in name order as sequences ``seq``, ``seq + 1``, ... Per sequence SSSS:

    - ``out/training/velodyne/SSSS/NNNNNN.bin`` and ``image_02/SSSS/NNNNNN.png``: links to the drive's files
      (frame NNNNNN is raw frame NNNNNNNNNN);
    - ``out/training/calib/SSSS.txt``: the date's calibration in tracking keys (:func:`read_raw_calib`);
    - ``out/training/oxts/SSSS.txt``: the drive's OxTS rows in frame order, when every scan has one (the poses
      then come from them as for KITTI tracking); without, a note says to add ``poses/SSSS.txt``.

    ``out`` must be a new (or empty) folder or one this function made (:data:`IMPORT_RECORD`): it never writes
    into a data set of other origin. A sequence already imported there is replaced (it is this command's output).
    Everything is checked before anything is written.

    Raises:
        LayoutError: ``drive`` holds no raw-data drive, or ``out`` is not a folder import-raw may write.
        FileNotFoundError: the calibration files are missing.
        KittiFormatError: a calibration or OxTS file cannot be read (named with its line).
    """
    from sct_core.outputs import atomic_write, data_set_folder, write_json_atomic

    drive, out = Path(drive).expanduser(), Path(out).expanduser()
    if not drive.is_dir():
        raise FileNotFoundError(f"--drive {drive}: no such folder")
    drives = find_drives(drive)
    if not drives:
        layout = detect_layout(drive)
        raise LayoutError(
            f"--drive {drive} holds no KITTI raw-data drive (found {layout.found}): expected a folder "
            "DATE_drive_NNNN_sync holding velodyne_points/data/NNNNNNNNNN.bin, or a folder of such drives"
        )
    first = int(kitti.seq_name(seq, "--seq"))
    if first + len(drives) - 1 > 9999:
        raise ValueError(f"--seq {seq}: {len(drives)} drives would need sequence numbers past 9999")
    # --out: a new folder, an empty one, or one import-raw made; never inside a data set or a drive.
    if out.exists() and not out.is_dir():
        raise LayoutError(f"--out {out} is a file; give a new folder to lay the tracking sequences out in")
    if (folder := data_set_folder(out)) is not None or any(
        d.resolve() in (out.resolve(), *out.resolve().parents) for d in drives
    ):
        raise LayoutError(f"--out {out} lies in a data set ({folder or drive}); give a new folder outside it")
    if out.is_dir() and _visible(out) and not is_import_folder(out):
        raise LayoutError(
            f"--out {out} exists and was not made by sct-core import-raw; give a new folder (it never writes into a "
            "data set of other origin)"
        )
    plans = []
    for i, d in enumerate(drives):
        name = f"{first + i:04d}"
        scans = _raw_frames(d / "velodyne_points" / "data", ".bin")
        if not scans:
            raise LayoutError(f"--drive {d}: no scans in {d / 'velodyne_points' / 'data'} (NNNNNNNNNN.bin)")
        if max(scans) > 999_999:
            raise LayoutError(f"--drive {d}: frame {max(scans)} does not fit the tracking layout's 6-digit names")
        for sub in ("velodyne", "image_02"):  # an earlier import's sequence holds links alone: replaced freely
            if (folder := out / "training" / sub / name).is_dir() and any(not p.is_symlink() for p in folder.iterdir()):
                raise LayoutError(
                    f"--out {out}: {folder} holds files that are not import-raw's links; pass another --seq"
                )
        calib = read_raw_calib(find_raw_calib(d, Path(calib_dir) if calib_dir is not None else None))
        images = _raw_frames(d / "image_02" / "data", ".png")
        oxts_files = _raw_frames(d / "oxts" / "data", ".txt")
        notes: list[str] = []
        oxts_rows = None
        n = max(scans) + 1
        if oxts_files and all(t in oxts_files for t in range(n)):
            # One row per frame, read (and checked: 30 values, a latitude) as the tracking loader reads oxts files.
            oxts_rows = np.concatenate([kitti.read_oxts(oxts_files[t]) for t in range(n)])
            if len(oxts_rows) != n:
                raise kitti.KittiFormatError(
                    f"--drive {d}: {len(oxts_rows)} OxTS rows in oxts/data/ for {n} frames; each file holds one row"
                )
        else:
            lacking = [t for t in range(n) if t not in oxts_files]
            notes.append(
                f"no OxTS for {len(lacking)} of {n} frames in {d / 'oxts' / 'data'}: add "
                f"{out / 'training' / 'poses' / f'{name}.txt'} (one 3x4 camera-to-world pose per line, camera of "
                "frame 0 as the world) before `sct-core prepare`"
            )
        if not images:
            notes.append(f"no images in {d / 'image_02' / 'data'}: tracking needs image_02 (optic flow)")
        plans.append((d, name, scans, images, calib, oxts_rows, notes))

    record_path = out / IMPORT_RECORD
    record = json.loads(record_path.read_text()) if is_import_folder(out) else {"command": "sct-core import-raw"}
    sequences = record.setdefault("sequences", {})
    done = []
    split = out / "training"
    for d, name, scans, images, calib, oxts_rows, notes in plans:
        # The record first: a rerun after Ctrl-C may replace what this run left half-made.
        sequences[name] = {"drive": str(d.resolve()), "started": time.time(), "complete": False}
        write_json_atomic(record_path, record)
        for sub, files in (("velodyne", scans), ("image_02", images)):
            folder = split / sub / name
            folder.mkdir(parents=True, exist_ok=True)
            for old in folder.iterdir():  # an earlier import of this sequence: links only (checked above)
                old.unlink()
            for t, src in files.items():
                os.symlink(src.resolve(), folder / f"{t:06d}{src.suffix}")
        atomic_write(split / "calib" / f"{name}.txt", lambda tmp, c=calib: kitti.write_calib(tmp, c))
        oxts_path = split / "oxts" / f"{name}.txt"
        if oxts_rows is not None:
            atomic_write(oxts_path, lambda tmp, r=oxts_rows: kitti.write_oxts(tmp, r))
        elif oxts_path.is_file():
            oxts_path.unlink()  # an earlier import's OxTS of another drive would give this one wrong poses
        sequences[name].update(
            complete=True, scans=len(scans), images=len(images), oxts=0 if oxts_rows is None else len(oxts_rows)
        )
        write_json_atomic(record_path, record)
        done.append(ImportedDrive(d, name, len(scans), len(images), sequences[name]["oxts"], tuple(notes)))
    return done
