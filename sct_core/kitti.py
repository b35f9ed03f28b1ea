"""KITTI file I/O: velodyne scans, images, calibration, OxTS, poses, labels and third-party detections.

Paper (../shared/paper/sct_paper.tex): section "Overview" and its footnotes, which name the inputs read
here (LiDAR point clouds P^(t); the fixed LiDAR-to-camera transform S_L^C and the camera intrinsics; 6DoF
poses T_t^w from camera space at frame t to world, "computed from the OxTS GPS/IMU data"), and section
"Experiments" (the KITTI tracking benchmark, training sequences 0000-0009, test sequences 0010-0011).

Everything is pure I/O; frames and layouts are those of docs/conventions.md:

- ``velodyne/SSSS/NNNNNN.bin`` -> :class:`Scan`, ``points`` (N, 4) float32 x, y, z, intensity (velo frame).
- ``calib/SSSS.txt`` (tracking or object key spelling) -> :class:`Calib`: P0..P3, R_rect, Tr_velo_cam,
  Tr_imu_velo, the velo <-> cam transforms, P2 projection and its exact inverse.
- ``oxts/SSSS.txt`` (T, 30) <-> ``T_w_imu`` (T, 4, 4) exactly as the KITTI devkit (and back, for the
  synthetic generator); ``poses/SSSS.txt`` (T lines of 12) <-> ``T_w_cam`` (T, 4, 4);
  ``T_w_cam = T_w_imu @ inv(T_cam_imu)``.
- ``label_02/SSSS.txt`` (17 columns, results: 18), object-benchmark ``label_2`` (15/16) and AB3DMOT CSV
  detections -> :class:`Labels`, one columnar table whose boxes are in the ``boxes_cam`` layout.
- :class:`KittiTracking` / :class:`TrackingSequence` / :class:`KittiObject`: lazy, frame-at-a-time access to a
  dataset folder; :func:`info` summarises one (``sct-core info``).

Bad files raise :class:`KittiFormatError` naming the file (``path:line`` for a line) and what is wrong;
absent files raise FileNotFoundError naming the path. Text files must be UTF-8 (KITTI's are ASCII); blank lines
are skipped everywhere. The one documented skip: velodyne rows holding a NaN or infinite value are dropped and
counted in :attr:`Scan.n_dropped`. Only the standard library, numpy and OpenCV (images) are used.
"""

from __future__ import annotations

import errno
import functools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

import cv2
import numpy as np


class KittiFormatError(ValueError):
    """A KITTI file that does not parse; the message names the file (``path:line`` for a line)."""


class UnknownSequenceError(KeyError):
    """A sequence that is not in the dataset; the message lists the available ones."""

    def __str__(self) -> str:
        # KeyError's own __str__ shows repr(message), quotes and escapes included.
        return str(self.args[0]) if self.args else ""


def _not_found(what: str, path: Path) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, f"{what} not found", str(path))


def _lines(path: Path, what: str) -> list[tuple[int, str]]:
    """The non-blank lines of a text file as (1-based line number, stripped text).

    Lines end at LF, CRLF or CR only (as an editor counts them, not str.splitlines' form feeds etc.); a line that
    is not UTF-8 (a binary or garbled file) is a KittiFormatError naming the line, not a bare UnicodeDecodeError.
    """
    if not path.is_file():
        raise _not_found(what, path)
    out = []
    for i, raw in enumerate(path.read_bytes().splitlines(), 1):
        try:
            # A byte-order mark (some Windows editors write one) would otherwise glue itself to the first key.
            text = raw.decode("utf-8-sig" if i == 1 else "utf-8")
        except UnicodeDecodeError as exc:
            raise KittiFormatError(
                f"{path}:{i}: not a text line ({what}): byte {raw[exc.start]:#04x} at column {exc.start + 1} "
                "is not UTF-8"
            ) from None
        if s := text.strip():
            out.append((i, s))
    return out


def _floats(
    tokens: Sequence[str], path: Path, lineno: int, line: str, what: str = "", finite: bool = False
) -> list[float]:
    """float() of each token; ``what`` (e.g. "for key P2") is put in messages; ``finite`` rejects nan / inf."""
    where = f" {what}" if what else ""
    out = []
    for tok in tokens:
        try:
            # float() also takes "1_000" and non-ASCII digits ("\u0661"); no KITTI writer prints those, so such a
            # token is garbage that happens to parse, not a number.
            if not tok.isascii() or "_" in tok:
                raise ValueError(tok)
            value = float(tok)
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: non-numeric value {tok!r}{where} in line {line!r}") from None
        if finite and not np.isfinite(value):
            raise KittiFormatError(f"{path}:{lineno}: non-finite value {tok!r}{where} in line {line!r}")
        out.append(value)
    return out


# Integer columns are parsed through float (some writers print "3.0"); beyond 2**53 a float64 is no longer exact
# and beyond 2**63 numpy's int64 overflows, so larger values are a broken file, not a frame number.
_MAX_INT = 2**53


def _int(tok: str, path: Path, lineno: int, line: str, column: str = "", minimum: int | None = None) -> int:
    where = f" (column {column})" if column else ""
    value = _floats([tok], path, lineno, line, where.strip())[0]
    # Some writers print integer columns as "3.0"; anything non-integral (nan and inf included) is a broken file.
    if not float(value).is_integer() or abs(value) > _MAX_INT:
        raise KittiFormatError(f"{path}:{lineno}: expected an integer{where}, got {tok!r} in line {line!r}")
    if minimum is not None and value < minimum:
        raise KittiFormatError(
            f"{path}:{lineno}: {column or 'value'} must be >= {minimum}, got {tok!r} in line {line!r}"
        )
    return int(value)


def _mkparent(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# -------------------- velodyne


@dataclass(frozen=True, eq=False)
class Scan:
    """One LiDAR sweep as stored in a KITTI ``.bin`` file."""

    points: np.ndarray  # (N, 4) float32: x, y, z in metres (velo frame), intensity (reflectance, 0..1).
    n_dropped: int = 0  # Rows removed because one of their values was NaN or infinite.
    path: Path | None = None  # The file the scan was read from, if any.

    def __len__(self) -> int:
        return len(self.points)

    @property
    def points_velo(self) -> np.ndarray:
        """(N, 3) float32 x, y, z (velo frame)."""
        return self.points[:, :3]


def read_velodyne(path: str | Path) -> Scan:
    """Read a ``.bin`` scan (little-endian float32, 4 values per point).

    Rows holding a NaN or infinite value (in x, y, z or intensity) are dropped and counted in ``n_dropped``, so
    every later stage sees finite points only; an empty file is a scan of 0 points. A size that is not a whole
    number of points (a truncated copy) is a KittiFormatError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise _not_found("KITTI velodyne scan", path)
    size = path.stat().st_size
    if size % 16:
        raise KittiFormatError(f"{path}: size {size} bytes is not a multiple of 16 (4 float32 per point)")
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    # One whole-array test first: a per-row reduction costs ~2 ms per scan, and almost every scan is clean.
    if np.isfinite(raw).all():
        return Scan(points=raw.astype(np.float32, copy=False), n_dropped=0, path=path)
    finite = np.isfinite(raw).all(axis=1)
    points = np.ascontiguousarray(raw[finite], dtype=np.float32)
    return Scan(points=points, n_dropped=int(np.count_nonzero(~finite)), path=path)


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 4) x, y, z, intensity (velo frame) as a float32 ``.bin``; parent folders are created."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
    points.astype("<f4").tofile(_mkparent(path))


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its header (24 bytes read, nothing decoded).

    KittiFormatError naming the file when it is not a PNG; FileNotFoundError when it is absent.
    """
    path = Path(path)
    if not path.is_file():
        raise _not_found("KITTI image", path)
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise KittiFormatError(f"{path}: not a PNG image (its header does not read as one)")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def read_image(path: str | Path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB (KITTI image_02: H = 375, W = 1242)."""
    path = Path(path)
    if not path.is_file():
        raise _not_found("KITTI image", path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise KittiFormatError(f"{path}: OpenCV could not decode the image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# -------------------- calib

# Every accepted key spelling -> (canonical name, number of values). P keys always carry a colon; the others
# occur without one (tracking benchmark) and with the object benchmark's names and a colon.
_CALIB_SPELLINGS: dict[str, tuple[str, int]] = {
    **{f"P{i}": (f"P{i}", 12) for i in range(4)},
    "R_rect": ("R_rect", 9),
    "R0_rect": ("R_rect", 9),
    "Tr_velo_cam": ("Tr_velo_cam", 12),
    "Tr_velo_to_cam": ("Tr_velo_cam", 12),
    "Tr_imu_velo": ("Tr_imu_velo", 12),
    "Tr_imu_to_velo": ("Tr_imu_velo", 12),
}
_OBJECT_NAMES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}


def _pad4(m: np.ndarray, name: str) -> np.ndarray:
    """A (3, 3), (3, 4) or (4, 4) matrix as (4, 4) float64 (the homogeneous padding the devkit uses)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape not in ((3, 3), (3, 4), (4, 4)):
        raise ValueError(f"{name} must be (3, 3), (3, 4) or (4, 4), got {m.shape}")
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True, eq=False)
class Calib:
    """The calibration of one sequence (or object frame). Matrices are float64; transforms follow T_a_b."""

    P: dict[str, np.ndarray]
    """P0..P3, each (3, 4): rectified camera -> image i (P2: left colour camera, image_02)."""
    R_rect: np.ndarray  # (4, 4) rectifying rotation of the reference camera, padded.
    Tr_velo_cam: np.ndarray  # (4, 4) velo -> unrectified reference camera.
    Tr_imu_velo: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) imu -> velo.
    source: Path | None = None  # The file it was read from, if any.

    def __post_init__(self) -> None:
        P = {k: np.asarray(v, dtype=np.float64) for k, v in self.P.items()}
        bad = {k: v.shape for k, v in P.items() if v.size != 12}
        if bad:
            raise ValueError(f"Calib projections must be (3, 4), got shapes {bad}")
        P = {k: v.reshape(3, 4) for k, v in P.items()}
        missing = [f"P{i}" for i in range(4) if f"P{i}" not in P]
        if missing:
            raise ValueError(f"Calib needs P0..P3, missing {missing}")
        object.__setattr__(self, "P", P)
        for name in ("R_rect", "Tr_velo_cam", "Tr_imu_velo"):
            object.__setattr__(self, name, _pad4(getattr(self, name), name))

    @property
    def P2(self) -> np.ndarray:
        """(3, 4) projection of rectified camera points into image_02."""
        return self.P["P2"]

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics of image_02, P2[:, :3]."""
        return self.P2[:, :3]

    @property
    def T_cam_velo(self) -> np.ndarray:
        """(4, 4) velo -> rectified camera, R_rect @ Tr_velo_cam."""
        return self.R_rect @ self.Tr_velo_cam

    @property
    def T_velo_cam(self) -> np.ndarray:
        """(4, 4) rectified camera -> velo."""
        return np.linalg.inv(self.T_cam_velo)

    @property
    def T_velo_imu(self) -> np.ndarray:
        """(4, 4) imu -> velo (Tr_imu_velo)."""
        return self.Tr_imu_velo

    @property
    def T_cam_imu(self) -> np.ndarray:
        """(4, 4) imu -> rectified camera."""
        return self.T_cam_velo @ self.T_velo_imu

    def velo_to_cam(self, points_velo: np.ndarray) -> np.ndarray:
        """(N, 3) velo points -> (N, 3) rectified camera points."""
        return _apply(self.T_cam_velo, points_velo)

    def cam_to_velo(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera points -> (N, 3) velo points."""
        return _apply(self.T_velo_cam, points_cam)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) cam points -> uv (N, 2) pixels (u column, v row), depth d (N,): [u d, v d, d] = P2 [X, 1].

        Points with d <= 0 (behind the camera) get NaN uv; their depth is still returned.
        """
        hom = _apply(np.vstack([self.P2, [0.0, 0.0, 0.0, 1.0]]), points_cam)  # (N, 3) [u d, v d, d]
        depth = hom[:, 2].copy()
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = hom[:, :2] / depth[:, None]
        uv[~(depth > 0)] = np.nan
        return uv, depth

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """uv (N, 2), depth d (N,) -> (N, 3) cam points X = d K^-1 [u, v, 1] - K^-1 p4 (inverts project)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        K_inv = np.linalg.inv(self.K)
        rays = np.column_stack([uv, np.ones(len(uv))]) @ K_inv.T
        return depth[:, None] * rays - K_inv @ self.P2[:, 3]


def read_calib(path: str | Path, require_imu: bool = True) -> Calib:
    """Read a calib file in either key spelling (``R_rect``/``R0_rect:`` etc.).

    Without Tr_imu_velo the file is rejected unless ``require_imu=False``, which substitutes the identity.
    Other keys (calib_time, P_rect_xx, ...) are ignored. KittiFormatError, naming the file, the line and the key:
    a missing key, a key given twice (in either spelling), a wrong number of values, a non-numeric or non-finite
    value, or a matrix that cannot be inverted (P2's 3x3 part, the rotations of R_rect, Tr_velo_cam and
    Tr_imu_velo), which would otherwise fail much later as a LinAlgError in some transform.
    """
    path = Path(path)
    found: dict[str, np.ndarray] = {}
    where: dict[str, tuple[int, str]] = {}  # canonical name -> (line number, key as spelt in the file)
    for lineno, line in _lines(path, "KITTI calib file"):
        tokens = line.split()
        key, _, rest = tokens[0].partition(":")
        if key not in _CALIB_SPELLINGS:
            continue  # calib_time, P_rect_xx, ...: nothing here needs them
        name, count = _CALIB_SPELLINGS[key]
        if name in where:
            # Two spellings of one matrix (R_rect and R0_rect:) would silently let the later one win.
            raise KittiFormatError(f"{path}:{lineno}: {key} repeats {name}, already given on line {where[name][0]}")
        values = _floats(([rest] if rest else []) + tokens[1:], path, lineno, line, f"for key {key}", finite=True)
        if len(values) != count:
            raise KittiFormatError(f"{path}:{lineno}: {key} has {len(values)} values, expected {count}")
        found[name] = np.array(values).reshape(3, -1)
        where[name] = (lineno, key)
    if "Tr_imu_velo" not in found and not require_imu:
        found["Tr_imu_velo"] = np.eye(4)
    for name in ("P0", "P1", "P2", "P3", "R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        if name not in found:
            alt = f" (or {_OBJECT_NAMES[name]}:)" if name in _OBJECT_NAMES else ":"
            raise KittiFormatError(f"{path}: missing calibration key {name}{alt}")
    for name in ("P2", "R_rect", "Tr_velo_cam", "Tr_imu_velo"):
        if name in where and np.linalg.matrix_rank(found[name][:3, :3]) < 3:
            lineno, key = where[name]
            raise KittiFormatError(f"{path}:{lineno}: {key} is singular (its 3x3 part cannot be inverted)")
    return Calib(
        P={f"P{i}": found[f"P{i}"] for i in range(4)},
        R_rect=found["R_rect"],
        Tr_velo_cam=found["Tr_velo_cam"],
        Tr_imu_velo=found["Tr_imu_velo"],
        source=path,
    )


def write_calib(path: str | Path, calib: Calib, style: Literal["tracking", "object"] = "tracking") -> None:
    """Write P0..P3, R_rect (3x3), Tr_velo_cam, Tr_imu_velo (3x4) with %.12e, in the chosen key spelling."""
    if style not in ("tracking", "object"):
        raise ValueError(f"style must be 'tracking' or 'object', got {style!r}")

    def row(key: str, m: np.ndarray) -> str:
        return key + " " + " ".join(f"{v:.12e}" for v in m.ravel())

    lines = [row(f"P{i}:", calib.P[f"P{i}"]) for i in range(4)]
    matrices = {
        "R_rect": calib.R_rect[:3, :3],
        "Tr_velo_cam": calib.Tr_velo_cam[:3],
        "Tr_imu_velo": calib.Tr_imu_velo[:3],
    }
    for name, m in matrices.items():
        lines.append(row(_OBJECT_NAMES[name] + ":" if style == "object" else name, m))
    _mkparent(path).write_text("\n".join(lines) + "\n")


# -------------------- oxts, poses

OXTS_COLUMNS = (
    "lat lon alt roll pitch yaw vn ve vf vl vu ax ay az af al au wx wy wz wf wl wu "
    "pos_accuracy vel_accuracy navstat numsats posmode velmode orimode"
).split()
"""The 30 OxTS columns in file order (KITTI raw data devkit, dataformat.txt)."""

_EARTH_RADIUS_M = 6378137.0  # the devkit's er
_GRAVITY_MPS2 = 9.80665


def _rot_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll), built as the devkit multiplies them."""
    roll, pitch, yaw = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (roll, pitch, yaw))
    o, z = np.ones_like(roll), np.zeros_like(roll)
    (cr, cp, cy), (sr, sp, sy) = np.cos([roll, pitch, yaw]), np.sin([roll, pitch, yaw])
    Rx = np.stack([o, z, z, z, cr, -sr, z, sr, cr], -1).reshape(-1, 3, 3)
    Ry = np.stack([cp, z, sp, z, o, z, -sp, z, cp], -1).reshape(-1, 3, 3)
    Rz = np.stack([cy, -sy, z, sy, cy, z, z, z, o], -1).reshape(-1, 3, 3)
    return Rz @ Ry @ Rx


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms, [R^T, -R^T t]."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (T, 4, 4), got shape {T.shape}")
    return T


def read_oxts(path: str | Path) -> np.ndarray:
    """Read an OxTS file (one frame per line, the 30 OXTS_COLUMNS) -> (T, 30) float64.

    KittiFormatError naming ``path:line``: not 30 values, a non-numeric or non-finite value, or a latitude outside
    (-90, 90) degrees (where the Mercator projection of oxts_to_poses is undefined and every pose would be NaN).
    """
    path = Path(path)
    rows = []
    for lineno, line in _lines(path, "KITTI oxts file"):
        values = _floats(line.split(), path, lineno, line, finite=True)
        if len(values) != 30:
            raise KittiFormatError(f"{path}:{lineno}: expected 30 OxTS values, got {len(values)}")
        if not -90.0 < values[0] < 90.0:
            raise KittiFormatError(f"{path}:{lineno}: latitude {values[0]!r} is outside (-90, 90) degrees")
        rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, 30)


def write_oxts(path: str | Path, oxts: np.ndarray) -> None:
    """Write (T, 30) OxTS rows: lat/lon with %.14f (1e-9 m), the rest %.10g, the last five as integers."""
    oxts = np.asarray(oxts, dtype=np.float64)
    if oxts.ndim != 2 or oxts.shape[1] != 30:
        raise ValueError(f"oxts must be (T, 30), got shape {oxts.shape}")
    lines = []
    for r in oxts:
        digits = [
            f"{r[0]:.14f}",
            f"{r[1]:.14f}",
            *(f"{v:.10g}" for v in r[2:25]),
            *(str(round(v)) for v in r[25:]),
        ]
        lines.append(" ".join(digits) + "\n")
    _mkparent(path).write_text("".join(lines))


def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """(T, 30) OxTS -> T_w_imu (T, 4, 4), exactly as the KITTI devkit's convertOxtsToPose.

    Mercator scaled by the first frame's latitude; R = Rz(yaw) Ry(pitch) Rx(roll); world = frame 0's imu.
    """
    oxts = np.asarray(oxts, dtype=np.float64)
    if oxts.ndim != 2 or oxts.shape[1] < 6:
        raise ValueError(f"oxts must be (T, 30), got shape {oxts.shape}")
    if len(oxts) == 0:
        return np.zeros((0, 4, 4))
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    scale = np.cos(lat[0] * np.pi / 180.0)
    T_abs = np.tile(np.eye(4), (len(oxts), 1, 1))
    T_abs[:, 0, 3] = scale * lon * np.pi * _EARTH_RADIUS_M / 180.0
    T_abs[:, 1, 3] = scale * _EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    T_abs[:, 2, 3] = alt
    T_abs[:, :3, :3] = _rot_zyx(oxts[:, 3], oxts[:, 4], oxts[:, 5])
    return _inv_rigid(T_abs[0]) @ T_abs


def _so3_log(R: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations -> (T, 3) rotation vectors (angles well below pi, as between 0.1 s frames)."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    sin = np.sin(theta)
    factor = np.where(theta < 1e-8, 1.0, theta / np.where(sin == 0, 1.0, sin))
    return w * factor[:, None]


def poses_to_oxts(
    T_w_imu: np.ndarray,
    lat0_deg: float = 49.0086,
    lon0_deg: float = 8.4036,
    alt0_m: float = 112.0,
    yaw0_rad: float = 0.0,
    time_step_s: float = 0.1,
) -> np.ndarray:
    """T_w_imu (T, 4, 4) -> (T, 30) OxTS rows that oxts_to_poses maps back to the poses (1e-6 m, 1e-7 rad).

    Frame 0 is placed at lat0/lon0/alt0 with heading yaw0: A_i = A_0 @ P_i with P rebased to frame 0 (which
    oxts_to_poses returns anyway). The other columns follow KITTI's dataformat.txt, from finite differences
    over time_step_s: vn/ve world north/east; vf, vl parallel to the earth surface along/left of the heading,
    vu perpendicular to it; ax..az and wx..wz in the vehicle frame, af..au and wf..wu in the heading frame;
    accelerations are specific forces (gravity included, as an accelerometer reads them); pos/vel accuracy
    0.1 / 0.05, navstat 4, numsats 10, posmode/velmode/orimode 4.
    """
    P = _check_poses(T_w_imu, "T_w_imu")
    n = len(P)
    if n == 0:
        return np.zeros((0, 30))
    P = _inv_rigid(P[0]) @ P
    scale = np.cos(lat0_deg * np.pi / 180.0)
    A0 = np.eye(4)
    A0[:3, :3] = _rot_zyx(0.0, 0.0, yaw0_rad)[0]
    A0[:3, 3] = [
        scale * lon0_deg * np.pi * _EARTH_RADIUS_M / 180.0,
        scale * _EARTH_RADIUS_M * np.log(np.tan((90.0 + lat0_deg) * np.pi / 360.0)),
        alt0_m,
    ]
    A = A0 @ P
    pos, R = A[:, :3, 3], A[:, :3, :3]  # (T, 3) Mercator east, north, up; (T, 3, 3) imu -> world
    out = np.zeros((n, 30))
    out[:, 0] = 360.0 / np.pi * np.arctan(np.exp(pos[:, 1] / (scale * _EARTH_RADIUS_M))) - 90.0
    out[:, 1] = pos[:, 0] * 180.0 / (scale * np.pi * _EARTH_RADIUS_M)
    out[:, 2] = pos[:, 2]
    out[:, 3] = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    out[:, 4] = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 0, 0], R[:, 1, 0]))
    out[:, 5] = np.arctan2(R[:, 1, 0], R[:, 0, 0])

    H = _rot_zyx(np.zeros(n), np.zeros(n), out[:, 5])  # (T, 3, 3) heading frame -> world
    to_body = np.swapaxes(R, 1, 2)
    to_heading = np.swapaxes(H, 1, 2)
    if n > 1:
        v_world = np.gradient(pos, time_step_s, axis=0)
        a_world = np.gradient(v_world, time_step_s, axis=0)
        w_body = _so3_log(to_body[:-1] @ R[1:]) / time_step_s  # rate over [t, t+1]
        w_body = np.vstack([w_body, w_body[-1:]])
    else:
        v_world, a_world, w_body = np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))
    a_world = a_world + [0.0, 0.0, _GRAVITY_MPS2]
    out[:, 6], out[:, 7] = v_world[:, 1], v_world[:, 0]
    out[:, 8:11] = (to_heading @ v_world[:, :, None])[..., 0]
    out[:, 11:14] = (to_body @ a_world[:, :, None])[..., 0]
    out[:, 14:17] = (to_heading @ a_world[:, :, None])[..., 0]
    out[:, 17:20] = w_body
    out[:, 20:23] = (to_heading @ R @ w_body[:, :, None])[..., 0]
    out[:, 23:30] = [0.1, 0.05, 4, 10, 4, 4, 4]
    return out


_ROTATION_TOL = 1e-3
"""Largest |R^T R - I| entry of a pose read from a file (its values are printed to a few digits)."""


def read_poses(path: str | Path) -> np.ndarray:
    """Read ``poses/SSSS.txt`` (per line 12 values, a 3x4 camera -> world matrix) -> T_w_cam (T, 4, 4).

    KittiFormatError naming ``path:line`` for a line without 12 values, with a non-numeric or non-finite one, or
    whose 3x3 block is not a rotation (a zero line, say).
    """
    path = Path(path)
    rows = []
    for lineno, line in _lines(path, "KITTI poses file"):
        values = _floats(line.split(), path, lineno, line, finite=True)
        if len(values) != 12:
            raise KittiFormatError(f"{path}:{lineno}: expected 12 pose values (3x4), got {len(values)}")
        R = np.array(values, dtype=np.float64).reshape(3, 4)[:, :3]
        # A pose is rigid: a zero or garbled line would otherwise surface much later as "Singular matrix" from
        # an inversion, with no file named. The files carry about 6 digits, so allow rounding well above that.
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > _ROTATION_TOL or np.linalg.det(R) <= 0.0:
            raise KittiFormatError(
                f"{path}:{lineno}: the pose's 3x3 rotation block is not a rotation (|R^T R - I| = {err:.3g}, "
                f"det {np.linalg.det(R):.3g}); each line is a rigid 3x4 camera-to-world transform"
            )
        rows.append(values)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    return T


def write_poses(path: str | Path, T_w_cam: np.ndarray) -> None:
    """Write T_w_cam (T, 4, 4) as T lines of 12 values (%.12e), the poses/SSSS.txt layout."""
    T = _check_poses(T_w_cam, "T_w_cam")
    _mkparent(path).write_text("".join(" ".join(f"{v:.12e}" for v in m[:3].ravel()) + "\n" for m in T))


def imu_to_camera_poses(T_w_imu: np.ndarray, calib: Calib) -> np.ndarray:
    """T_w_imu (T, 4, 4) -> T_w_cam (T, 4, 4) = T_w_imu @ inv(T_cam_imu): rectified camera t -> world."""
    return _check_poses(T_w_imu, "T_w_imu") @ np.linalg.inv(calib.T_cam_imu)


def relative_pose(T_w_cam: np.ndarray, t: int, k: int) -> np.ndarray:
    """T_t_tk (4, 4) = inv(T_w_cam[t]) @ T_w_cam[t + k]: camera of frame t+k -> camera of frame t."""
    T = _check_poses(T_w_cam, "T_w_cam")
    for i in (t, t + k):
        if not 0 <= i < len(T):
            raise IndexError(f"frame {i} outside the {len(T)} poses")
    return np.linalg.inv(T[t]) @ T[t + k]


# -------------------- labels

# name -> (dtype, shape of one row); the column order of Labels.
_LABEL_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "frame": (np.int64, ()),
    "track_id": (np.int64, ()),
    "type": (np.str_, ()),
    "truncated": (np.float64, ()),
    "occluded": (np.int64, ()),
    "alpha": (np.float64, ()),
    "bbox": (np.float64, (4,)),
    "dims_hwl": (np.float64, (3,)),
    "loc_cam": (np.float64, (3,)),
    "rot_y": (np.float64, ()),
    "score": (np.float64, ()),
}


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class Labels:
    """N labelled (or detected) 3D boxes, one column per field; boxes in the cam frame (boxes_cam layout)."""

    frame: np.ndarray  # (N,) int64 frame number.
    track_id: np.ndarray  # (N,) int64 track id; -1 for DontCare and for untracked detections.
    type: np.ndarray  # (N,) str class name ('Car', 'Pedestrian', 'DontCare', ...).
    truncated: np.ndarray  # (N,) float64 truncation (tracking: level 0..2; object: fraction; -1 unknown).
    occluded: np.ndarray  # (N,) int64 occlusion level 0..3 (-1 unknown).
    alpha: np.ndarray  # (N,) float64 observation angle, ry - arctan2(x, z).
    bbox: np.ndarray  # (N, 4) float64 image_02 box left, top, right, bottom in pixels (NaN when unknown).
    dims_hwl: np.ndarray  # (N, 3) float64 height, width, length in metres.
    loc_cam: np.ndarray  # (N, 3) float64 x, y, z of the bottom-face centre (cam frame).
    rot_y: np.ndarray  # (N,) float64 ry about cam +y.
    score: np.ndarray  # (N,) float64 confidence; NaN where the file had no score.

    def __post_init__(self) -> None:
        n = len(np.atleast_1d(self.frame))
        for name, (dtype, tail) in _LABEL_FIELDS.items():
            arr = np.asarray(getattr(self, name), dtype=dtype)
            if arr.size == 0 and n == 0:
                arr = arr.reshape((0, *tail))
            if arr.shape != (n, *tail):
                raise ValueError(f"Labels.{name} must have shape {(n, *tail)}, got {arr.shape}")
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.frame)

    def __repr__(self) -> str:
        return f"Labels(n={len(self)}, frames={np.unique(self.frame).size}, has_score={self.has_score})"

    @property
    def dontcare(self) -> np.ndarray:
        """(N,) bool, type == 'DontCare'."""
        return self.type == "DontCare"

    @property
    def has_score(self) -> bool:
        """Whether any row carries a score."""
        return bool(np.any(~np.isnan(self.score)))

    @property
    def boxes_cam(self) -> np.ndarray:
        """(N, 7) float64 x, y, z, h, w, l, ry (cam frame, bottom-face centre)."""
        return np.concatenate([self.loc_cam, self.dims_hwl, self.rot_y[:, None]], axis=1)

    def select(self, index: np.ndarray | Sequence[int] | slice | int) -> Labels:
        """The rows picked by a bool mask (N,), an index array, a slice or one index."""
        idx = index if isinstance(index, slice) else np.asarray(index)
        if isinstance(idx, np.ndarray) and idx.ndim == 0:
            idx = idx.reshape(1)
        return Labels(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def at_frame(self, t: int) -> Labels:
        """The rows of frame t."""
        return self.select(self.frame == t)

    @classmethod
    def empty(cls) -> Labels:
        """A table with no rows."""
        return cls(**{name: np.zeros((0, *tail), dtype=dt) for name, (dt, tail) in _LABEL_FIELDS.items()})

    @classmethod
    def concat(cls, parts: Sequence[Labels]) -> Labels:
        """The rows of all parts, in order."""
        if not parts:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in _LABEL_FIELDS})

    @classmethod
    def from_boxes_cam(
        cls,
        frame: int | np.ndarray,
        boxes_cam: np.ndarray,
        type: str | Sequence[str] | np.ndarray,
        score: float | np.ndarray | None = None,
        track_id: int | np.ndarray | None = None,
        bbox: np.ndarray | None = None,
        truncated: float | np.ndarray | None = None,
        occluded: int | np.ndarray | None = None,
    ) -> Labels:
        """Labels from (N, 7) boxes_cam; scalars broadcast to N rows.

        alpha = ry - arctan2(x, z) (KITTI's definition, wrapped); defaults: score NaN, track_id -1, bbox NaN,
        truncated and occluded -1 (KITTI's "unknown", as results files write them).
        """
        boxes = np.asarray(boxes_cam, dtype=np.float64).reshape(-1, 7)
        n = len(boxes)

        def col(value: object, default: object, dtype: object) -> np.ndarray:
            return np.broadcast_to(np.asarray(default if value is None else value, dtype=dtype), (n,)).copy()

        return cls(
            frame=col(frame, 0, np.int64),
            track_id=col(track_id, -1, np.int64),
            type=col(type, "", np.str_),
            truncated=col(truncated, -1.0, np.float64),
            occluded=col(occluded, -1, np.int64),
            alpha=_wrap_angle(boxes[:, 6] - np.arctan2(boxes[:, 0], boxes[:, 2])),
            bbox=np.full((n, 4), np.nan) if bbox is None else np.asarray(bbox, np.float64).reshape(n, 4),
            dims_hwl=boxes[:, 3:6],
            loc_cam=boxes[:, 0:3],
            rot_y=boxes[:, 6],
            score=col(score, np.nan, np.float64),
        )


# A class name is a word: KITTI's Car, Person_sitting, DontCare, ... or any user class such as "Bus". A type that is
# a number or punctuation means the columns are shifted or the line is garbage, so it is rejected.
_TYPE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")

# The numeric columns after the type, in label_02 / label_2 order. NaN is how the writers store an unknown 2D box
# and a missing score (Labels.from_boxes_cam's defaults), so it is accepted there and nowhere else; inf never is.
_LABEL_NUMBER_COLUMNS = ("truncated", "occluded", "alpha", "left", "top", "right", "bottom")
_LABEL_NUMBER_COLUMNS += ("h", "w", "l", "x", "y", "z", "ry", "score")
_AB3DMOT_COLUMNS = ("x1", "y1", "x2", "y2", "score", "h", "w", "l", "x", "y", "z", "ry", "alpha")
_NAN_OK_COLUMNS = frozenset({"left", "top", "right", "bottom", "x1", "y1", "x2", "y2", "score"})


def _label_type(tok: str, path: Path, lineno: int, line: str) -> str:
    if not _TYPE_RE.match(tok):
        raise KittiFormatError(
            f"{path}:{lineno}: object type {tok!r} is not a class name (a word starting with a letter, "
            f"such as Car or DontCare) in line {line!r}"
        )
    return tok


def _label_values(tokens: Sequence[str], columns: Sequence[str], path: Path, lineno: int, line: str) -> list[float]:
    """The numeric label columns named ``columns`` (zip order); occluded must be an integer (stored as int64)."""
    out = []
    for name, tok in zip(columns, tokens, strict=False):
        if name == "occluded":
            out.append(float(_int(tok, path, lineno, line, column="occluded")))
            continue
        value = _floats([tok], path, lineno, line, f"(column {name})")[0]
        if np.isinf(value) or (np.isnan(value) and name not in _NAN_OK_COLUMNS):
            raise KittiFormatError(f"{path}:{lineno}: non-finite value {tok!r} (column {name}) in line {line!r}")
        out.append(value)
    return out


def _labels_from_rows(frame: list[int], track_id: list[int], types: list[str], nums: list) -> Labels:
    """nums: per row truncated, occluded, alpha, bbox (4), h, w, l, x, y, z, ry and optionally score."""
    num = np.full((len(nums), 15), np.nan)
    for i, row in enumerate(nums):
        num[i, : len(row)] = row
    return Labels(
        frame=np.array(frame, dtype=np.int64),
        track_id=np.array(track_id, dtype=np.int64),
        type=np.array(types, dtype=np.str_),
        truncated=num[:, 0],
        occluded=num[:, 1].astype(np.int64),
        alpha=num[:, 2],
        bbox=num[:, 3:7],
        dims_hwl=num[:, 7:10],
        loc_cam=num[:, 10:13],
        rot_y=num[:, 13],
        score=num[:, 14],
    )


def read_labels(path: str | Path) -> Labels:
    """Read a tracking label_02 file (17 columns) or a results file (18, score last); DontCare rows are kept.

    Columns: frame track_id type truncated occluded alpha left top right bottom h w l x y z ry [score];
    each line may have 17 or 18 (no score: NaN). Blank lines are skipped. KittiFormatError naming ``path:line``:
    another column count, a non-numeric value, a frame < 0 or a track id < -1 or either not an integer, an
    occlusion that is not an integer, a type that is not a word (``_TYPE_RE``; any word is accepted, KITTI's
    classes or others), NaN outside the 2D box and score columns, or inf anywhere.
    """
    path = Path(path)
    frame, track_id, types, nums = [], [], [], []
    for lineno, line in _lines(path, "KITTI label file"):
        tok = line.split()
        if len(tok) not in (17, 18):
            raise KittiFormatError(
                f"{path}:{lineno}: expected 17 columns (label_02) or 18 (results, score last), got {len(tok)}: {line!r}"
            )
        frame.append(_int(tok[0], path, lineno, line, column="frame", minimum=0))
        track_id.append(_int(tok[1], path, lineno, line, column="track_id", minimum=-1))
        types.append(_label_type(tok[2], path, lineno, line))
        nums.append(_label_values(tok[3:], _LABEL_NUMBER_COLUMNS, path, lineno, line))
    return _labels_from_rows(frame, track_id, types, nums)


def _check_types(labels: Labels) -> None:
    # The reader's rule, so that whatever is written can be read back.
    bad = [str(t) for t in np.unique(labels.type) if not _TYPE_RE.match(str(t))]
    if bad:
        raise ValueError(f"label types must be non-empty words without spaces, starting with a letter, got {bad}")


def _label_numbers(labels: Labels, with_score: bool) -> list[str]:
    """The columns after the type, per row, as KITTI prints them (%.6f, occluded as an integer).

    Truncation is written as an integer when every row holds an integral level (label_02's 0/1/2, -1 unknown)
    and as a fraction otherwise (the object benchmark's [0, 1]), so each file keeps its own convention.
    """
    integral = bool(np.all(labels.truncated == np.round(labels.truncated)))
    out = []
    for i in range(len(labels)):
        vals = [labels.alpha[i], *labels.bbox[i], *labels.dims_hwl[i], *labels.loc_cam[i], labels.rot_y[i]]
        vals += [labels.score[i]] if with_score else []
        trunc = f"{int(labels.truncated[i]):d}" if integral else f"{labels.truncated[i]:.6f}"
        out.append(f"{trunc} {labels.occluded[i]:d} " + " ".join(f"{v:.6f}" for v in vals))
    return out


def write_labels(path: str | Path, labels: Labels) -> None:
    """Write a label_02 file: 17 columns, or 18 (score last) when any row has a score."""
    _check_types(labels)
    rest = _label_numbers(labels, labels.has_score)
    rows = zip(labels.frame, labels.track_id, labels.type, rest, strict=True)
    lines = [f"{f} {tid} {ty} {r}\n" for f, tid, ty, r in rows]
    _mkparent(path).write_text("".join(lines))


def read_object_labels(path: str | Path, frame: int = 0) -> Labels:
    """Read an object-benchmark label_2 file (15 columns, 16 with score; no frame/track id) as ``frame``.

    The columns are label_02's after the track id, and are checked as :func:`read_labels` checks them.
    """
    path = Path(path)
    types, nums = [], []
    for lineno, line in _lines(path, "KITTI object label file"):
        tok = line.split()
        if len(tok) not in (15, 16):
            raise KittiFormatError(
                f"{path}:{lineno}: expected 15 columns (object label) or 16 (with score), got {len(tok)}: {line!r}"
            )
        types.append(_label_type(tok[0], path, lineno, line))
        nums.append(_label_values(tok[1:], _LABEL_NUMBER_COLUMNS, path, lineno, line))
    return _labels_from_rows([frame] * len(types), [-1] * len(types), types, nums)


def write_object_labels(path: str | Path, labels: Labels) -> None:
    """Write an object-benchmark label_2 file (15 columns, 16 with score); no frame or track id."""
    _check_types(labels)
    rest = _label_numbers(labels, labels.has_score)
    _mkparent(path).write_text("".join(f"{ty} {r}\n" for ty, r in zip(labels.type, rest, strict=True)))


AB3DMOT_TYPES = {1: "Pedestrian", 2: "Car", 3: "Cyclist"}
"""AB3DMOT's class ids in its comma-separated detection files."""


def read_ab3dmot(path: str | Path) -> Labels:
    """Read one AB3DMOT detection file (comma-separated).

    Columns: frame, type id (1 Pedestrian, 2 Car, 3 Cyclist), x1, y1, x2, y2, score, h, w, l, x, y, z, ry,
    alpha; boxes in the cam frame like label_02. Scores are raw detector scores and may be negative.
    track_id, truncated and occluded are -1.
    """
    path = Path(path)
    frame, types, nums = [], [], []
    for lineno, line in _lines(path, "AB3DMOT detection file"):
        tok = [t.strip() for t in line.rstrip(",").split(",")]
        if len(tok) != 15:
            raise KittiFormatError(f"{path}:{lineno}: expected 15 values, got {len(tok)}: {line!r}")
        frame.append(_int(tok[0], path, lineno, line, column="frame", minimum=0))
        type_id = _int(tok[1], path, lineno, line, column="type id")
        if type_id not in AB3DMOT_TYPES:
            raise KittiFormatError(f"{path}:{lineno}: unknown AB3DMOT type id {type_id} (1, 2, 3): {line!r}")
        types.append(AB3DMOT_TYPES[type_id])
        v = _label_values(tok[2:], _AB3DMOT_COLUMNS, path, lineno, line)  # x1 y1 x2 y2 score h w l x y z ry alpha
        nums.append([-1.0, -1.0, v[12], *v[0:4], *v[5:12], v[4]])
    return _labels_from_rows(frame, [-1] * len(frame), types, nums)


def read_ab3dmot_dir(root: str | Path, seq: str | int) -> Labels:
    """Merge ``root/<Class>/SSSS.txt`` over every class folder that has the sequence; rows sorted by frame."""
    root, name = Path(root), seq_name(seq)
    if not root.is_dir():
        raise _not_found("AB3DMOT detection folder", root)
    files = sorted(d / f"{name}.txt" for d in root.iterdir() if (d / f"{name}.txt").is_file())
    if not files:
        raise _not_found(f"AB3DMOT detections of sequence {name}", root / "<Class>" / f"{name}.txt")
    labels = Labels.concat([read_ab3dmot(f) for f in files])
    return labels.select(np.argsort(labels.frame, kind="stable"))


# -------------------- datasets

_SEQ_RE = re.compile(r"^\d{4}$")
_FRAME_RE = re.compile(r"^\d{6}$")
_MODALITIES = {"velodyne": ("velodyne", ".bin"), "image_02": ("image_02", ".png")}
Modality = Literal["velodyne", "image_02"]

IMAGE_SIZE = (1242, 375)
"""(W, H) of KITTI's image_02, for a sequence without images."""


TRAIN_SEQS: tuple[str, ...] = tuple(f"{i:04d}" for i in range(10))
"""The paper's training sequences of KITTI tracking, 0000-0009 (0010 and 0011 are its test split)."""


def seq_name(seq: str | int, option: str = "sequence") -> str:
    """A sequence number as KITTI names it: 0, '0', '10', '0010' -> '0000', '0000', '0010', '0010'.

    ValueError naming ``option`` (e.g. ``--seq``) for anything but a whole number in 0..9999.
    """
    text = str(int(seq)) if isinstance(seq, int | np.integer) else str(seq).strip()
    if not (text.isascii() and text.isdigit() and int(text) <= 9999):
        raise ValueError(f"{option} must be a sequence number in 0000-9999 such as 0010, got {seq!r}")
    return f"{int(text):04d}"


def seq_names(spec: str, option: str = "--seqs") -> list[str]:
    """A list of sequences as KITTI names them: '0000-0011', '0010,0011', '3' or a mix ('0000-0002,0010') ->
    sorted 4-digit names, each once. ValueError naming ``option`` for anything else."""
    bad = f"{option} {spec!r}: use e.g. 0000-0011, 0010,0011 or 3 (sequences 0000-9999)"
    out: set[str] = set()
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        lo, dash, hi = part.partition("-")
        try:
            a = int(seq_name(lo, option))
            b = int(seq_name(hi, option)) if dash else a
        except ValueError:
            raise ValueError(bad) from None
        if b < a:
            raise ValueError(bad)
        out.update(f"{i:04d}" for i in range(a, b + 1))
    if not out:
        raise ValueError(bad)
    return sorted(out)


def _frame_numbers(folder: Path, ext: str) -> list[int]:
    if not folder.is_dir():
        return []
    return sorted(int(p.stem) for p in folder.iterdir() if p.suffix == ext and _FRAME_RE.match(p.stem))


class KittiTracking:
    """A KITTI tracking dataset ``root/<split>/{velodyne,image_02,calib,oxts,poses,label_02}``."""

    def __init__(self, root: str | Path, split: str = "training") -> None:
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise _not_found("KITTI tracking split directory", self.split_dir)

    def __repr__(self) -> str:
        return f"KittiTracking({str(self.split_dir)!r})"

    def sequences(self) -> list[str]:
        """Sorted 4-digit sequence names found in any modality folder."""
        names: set[str] = set()
        for sub in ("velodyne", "image_02"):
            if (d := self.split_dir / sub).is_dir():
                names |= {p.name for p in d.iterdir() if p.is_dir() and _SEQ_RE.match(p.name)}
        for sub in ("label_02", "calib", "oxts", "poses"):
            if (d := self.split_dir / sub).is_dir():
                names |= {p.stem for p in d.glob("*.txt") if _SEQ_RE.match(p.stem)}
        return sorted(names)

    def sequence(self, seq: str | int) -> TrackingSequence:
        """One sequence by name ('0001') or number (1); UnknownSequenceError lists the available ones."""
        name, available = seq_name(seq), self.sequences()
        if name not in available:
            raise UnknownSequenceError(
                f"sequence {name!r} not in {self.split_dir}; available: {', '.join(available) or 'none'}"
            )
        return TrackingSequence(self.split_dir, name)


class TrackingSequence:
    """One tracking sequence; frames are read on demand, calib, labels and poses once (cached)."""

    def __init__(self, split_dir: str | Path, name: str) -> None:
        self.split_dir = Path(split_dir)
        self.name = name

    def __repr__(self) -> str:
        return f"TrackingSequence({str(self.split_dir)!r}, {self.name!r})"

    def velodyne_path(self, t: int) -> Path:
        return self.split_dir / "velodyne" / self.name / f"{int(t):06d}.bin"

    def image_path(self, t: int) -> Path:
        return self.split_dir / "image_02" / self.name / f"{int(t):06d}.png"

    @property
    def calib_path(self) -> Path:
        return self.split_dir / "calib" / f"{self.name}.txt"

    @property
    def oxts_path(self) -> Path:
        return self.split_dir / "oxts" / f"{self.name}.txt"

    @property
    def poses_path(self) -> Path:
        return self.split_dir / "poses" / f"{self.name}.txt"

    @property
    def label_path(self) -> Path:
        return self.split_dir / "label_02" / f"{self.name}.txt"

    def frames(self, modality: Modality = "velodyne") -> list[int]:
        """Sorted frame numbers with a file on disk for the modality."""
        sub, ext = _MODALITIES[modality]
        return _frame_numbers(self.split_dir / sub / self.name, ext)

    @property
    def num_frames(self) -> int:
        """Highest velodyne frame + 1 (image frames when there is no velodyne); gaps count as frames."""
        frames = self.frames("velodyne") or self.frames("image_02")
        return frames[-1] + 1 if frames else 0

    def missing_frames(self) -> dict[str, list[int]]:
        """Per modality, the frames in 0..num_frames-1 without a file."""
        n = self.num_frames
        return {m: sorted(set(range(n)) - set(self.frames(m))) for m in _MODALITIES}

    def frames_with_successors(self, K: int) -> list[int]:
        """Frames t whose scans t, t+1, ..., t+K all exist: the frames the method can track K frames forward.

        Every command that tracks (prepare's tracks, pseudo-gt, train) takes these and skips the others.
        """
        have = set(self.frames("velodyne"))
        return [t for t in sorted(have) if all(t + k in have for k in range(1, K + 1))]

    @functools.cached_property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of the sequence's image_02 frames, read from every PNG header (cheap: no decoding).

        KITTI's sequences differ slightly in size (1224 x 370 to 1242 x 376), so the size is the sequence's own;
        its frames must agree. Without images, KITTI's 1242 x 375. KittiFormatError naming the first frame whose
        size differs from that of most frames (the odd one is named, whichever frame it is).
        """
        frames = self.frames("image_02")
        if not frames:
            return IMAGE_SIZE
        sizes = [png_size(self.image_path(t)) for t in frames]
        values, counts = np.unique(np.array(sizes), axis=0, return_counts=True)
        common = tuple(int(v) for v in values[int(np.argmax(counts))])
        odd = [(t, wh) for t, wh in zip(frames, sizes, strict=True) if wh != common]
        if odd:
            (t, (w, h)), n = odd[0], len(frames) - len(odd)
            raise KittiFormatError(
                f"{self.image_path(t)}: image is {w} x {h} pixels, but {n} of the {len(frames)} image_02 frames "
                f"of sequence {self.name} are {common[0]} x {common[1]}; every frame must have the same size"
                + (f" ({len(odd)} frames differ)" if len(odd) > 1 else "")
            )
        return common  # type: ignore[return-value]

    @functools.cached_property
    def calib(self) -> Calib:
        return read_calib(self.calib_path)

    def velodyne(self, t: int) -> Scan:
        """The scan of frame t, points (N, 4) in the velo frame."""
        return read_velodyne(self.velodyne_path(t))

    def image(self, t: int) -> np.ndarray:
        """image_02 of frame t, (375, 1242, 3) uint8 RGB."""
        return read_image(self.image_path(t))

    @property
    def has_labels(self) -> bool:
        return self.label_path.is_file()

    @functools.cached_property
    def labels(self) -> Labels | None:
        """All label_02 rows of the sequence, or None without a label file."""
        return read_labels(self.label_path) if self.has_labels else None

    @functools.cached_property
    def oxts(self) -> np.ndarray | None:
        """(T, 30) OxTS rows, or None without an oxts file."""
        return read_oxts(self.oxts_path) if self.oxts_path.is_file() else None

    @functools.cached_property
    def T_w_imu(self) -> np.ndarray | None:
        """(T, 4, 4) imu -> world (frame 0's imu), or None without an oxts file."""
        return None if self.oxts is None else oxts_to_poses(self.oxts)

    @functools.cached_property
    def T_w_cam(self) -> np.ndarray:
        """(T, 4, 4) rectified camera of frame t -> world: from OxTS and calib, else from poses/SSSS.txt.

        The file must hold a line for every frame (T >= num_frames; lines past the last frame are ignored by the
        callers): a shorter one is a KittiFormatError naming it, here, rather than an IndexError at the first
        frame past its end (:func:`info` lists the frames without a line).
        """
        if self.T_w_imu is not None:
            T, source = imu_to_camera_poses(self.T_w_imu, self.calib), self.oxts_path
        elif self.poses_path.is_file():
            T, source = read_poses(self.poses_path), self.poses_path
        else:
            raise FileNotFoundError(
                f"no ego poses for sequence {self.name}: neither {self.oxts_path} nor {self.poses_path} exists"
            )
        if len(T) < self.num_frames:
            raise KittiFormatError(
                f"{source}: {len(T)} pose lines, but sequence {self.name} has {self.num_frames} frames "
                f"(scans up to {self.num_frames - 1:06d}); frames {len(T)}..{self.num_frames - 1} have no pose"
            )
        return T

    def T_t_tk(self, t: int, k: int) -> np.ndarray:
        """(4, 4) camera of frame t+k -> camera of frame t."""
        return relative_pose(self.T_w_cam, t, k)


class KittiObject:
    """The single-frame object benchmark ``root/<split>/{velodyne,image_2,calib,label_2}/NNNNNN.*``."""

    def __init__(self, root: str | Path, split: str = "training") -> None:
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise _not_found("KITTI object split directory", self.split_dir)

    def __repr__(self) -> str:
        return f"KittiObject({str(self.split_dir)!r})"

    def _path(self, sub: str, i: int, ext: str) -> Path:
        return self.split_dir / sub / f"{int(i):06d}{ext}"

    def frames(self) -> list[int]:
        """Sorted frame numbers with any file (velodyne, image_2, calib or label_2)."""
        subs = (("velodyne", ".bin"), ("image_2", ".png"), ("calib", ".txt"), ("label_2", ".txt"))
        return sorted({i for sub, ext in subs for i in _frame_numbers(self.split_dir / sub, ext)})

    def velodyne(self, i: int) -> Scan:
        return read_velodyne(self._path("velodyne", i, ".bin"))

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return read_image(self._path("image_2", i, ".png"))

    def calib(self, i: int) -> Calib:
        return read_calib(self._path("calib", i, ".txt"))

    def labels(self, i: int) -> Labels:
        return read_object_labels(self._path("label_2", i, ".txt"), frame=i)


def check_sequence(s: TrackingSequence) -> list[str]:
    """What every command would refuse in a sequence, one line each (empty: it reads cleanly).

    Checked without decoding a scan or an image: the calibration and pose files parse (and the poses cover every
    frame), each scan's size is a whole number of points, every image_02 PNG header has the sequence's size, the
    label file parses.
    """
    problems: list[str] = []

    def check(read: Callable[[], object]) -> None:
        try:
            read()
        except (KittiFormatError, FileNotFoundError, ValueError) as exc:
            line = " ".join(str(exc).split())
            if line not in problems:  # the poses read the calib too: one bad file, one line
                problems.append(line)

    check(lambda: s.calib)
    check(lambda: s.T_w_cam)
    check(lambda: s.image_size)
    check(lambda: s.labels)
    for t in s.frames("velodyne"):
        path = s.velodyne_path(t)
        if (size := path.stat().st_size) % 16:
            problems.append(f"{path}: size {size} bytes is not a multiple of 16 (4 float32 per point)")
    return problems


def info(root: str | Path, seq: str | None = None, split: str = "training") -> dict:
    """A JSON-able summary of a tracking dataset, per sequence (or only ``seq``).

    Per sequence: num_frames; frame counts (velodyne, image_02, label_frames: frames with a label row, oxts
    and poses lines); missing_frames per modality (velodyne and image_02: frames in 0..num_frames-1 without a
    file; oxts and poses: frames past the file's last line, empty when there is no such file);
    label_counts per type (DontCare included); num_tracks; ``problems``: what :func:`check_sequence` finds, one
    line each naming the file (the other commands refuse such a sequence). Nothing is skipped silently.
    """
    dataset = KittiTracking(root, split)
    names = [dataset.sequence(seq).name] if seq is not None else dataset.sequences()
    out: dict = {"root": str(dataset.root), "split": split, "sequences": {}}
    for name in names:
        s = TrackingSequence(dataset.split_dir, name)
        problems = check_sequence(s)
        try:
            labels = s.labels if s.labels is not None else Labels.empty()
        except KittiFormatError:  # listed in problems
            labels = Labels.empty()
        types, counts = np.unique(labels.type, return_counts=True)
        try:
            n_oxts = 0 if s.oxts is None else len(s.oxts)
        except KittiFormatError:
            n_oxts = 0
        try:
            n_poses = len(read_poses(s.poses_path)) if s.poses_path.is_file() else 0
        except KittiFormatError:
            n_poses = 0
        # Frames past a pose file's end: T_w_cam refuses a sequence whose pose source is short, so say which.
        pose_gaps = {
            "oxts": list(range(n_oxts, s.num_frames)) if s.oxts_path.is_file() else [],
            "poses": list(range(n_poses, s.num_frames)) if s.poses_path.is_file() else [],
        }
        out["sequences"][name] = {
            "num_frames": s.num_frames,
            "frames": {
                "velodyne": len(s.frames("velodyne")),
                "image_02": len(s.frames("image_02")),
                "label_frames": int(np.unique(labels.frame).size),
                "oxts": n_oxts,
                "poses": n_poses,
            },
            "missing_frames": {**s.missing_frames(), **pose_gaps},
            "label_counts": {str(t): int(c) for t, c in zip(types, counts, strict=True)},
            "num_tracks": int(np.unique(labels.track_id[labels.track_id >= 0]).size),
            "problems": problems,
        }
    return out
