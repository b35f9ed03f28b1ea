"""Malformed KITTI inputs, property-based: each is a clear error naming the file, or a documented, counted skip.

A clear error is a KittiFormatError (a ValueError) or FileNotFoundError whose message holds the file's path, and
``path:line:`` for a line of a text file, and says what is wrong; never an IndexError, KeyError, OverflowError,
UnicodeDecodeError, LinAlgError or numpy reshape error from deep inside. The documented skips: velodyne rows with
NaN / inf are dropped and counted (``Scan.n_dropped``; ``points_dropped_now`` in prepare's meta), blank lines of
text files are ignored, and frames without a scan are skipped by prepare and counted (``frames_without_scan``).
``encode_bev`` ignores points with a non-finite coordinate and takes a NaN intensity as 0 (its module docstring).

Hypothesis tests write their files into ``tempfile.TemporaryDirectory()`` in the test body (function-scoped
fixtures do not mix with ``@given``).
"""

from __future__ import annotations

import json
import os
import string
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sct_core import kitti
from sct_core.bev import BevConfig, encode_bev
from sct_core.kitti import Calib, KittiFormatError
from sct_core.prepare import prepare_sequence

SMALL_BEV = BevConfig(size=(32, 32), stride=4)  # the rules do not depend on the grid size; small is fast

GOOD_LABEL = "0 1 Car 0 0 0.1 100 120 300 250 1.5 1.6 4.0 1 2 10 0.2"

_P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
_TR = np.array([[0.0, -1, 0, -0.004], [0, 0, -1, -0.076], [1, 0, 0, -0.27]])
CALIB = Calib(P={f"P{i}": _P2 for i in range(4)}, R_rect=np.eye(3), Tr_velo_cam=_TR, Tr_imu_velo=np.eye(4))


def _expect(
    fn: Callable[[], object], path: Path, lineno: int | None = None, exc: type[Exception] = KittiFormatError
) -> str:
    """Call fn, which must raise exc naming path (as ``path:lineno:`` when given); returns the message."""
    with pytest.raises(exc) as info:
        fn()
    msg = str(info.value)
    if lineno is None:
        assert str(path) in msg, msg
    else:
        assert f"{path}:{lineno}:" in msg, msg
    return msg


def _parses_as_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


# Tokens float() refuses (ASCII, no whitespace): letters and punctuation, never "nan" / "inf" / "1e5".
non_numeric = st.text(string.ascii_letters + "#$%&()*,/:;<=>?@[]^{|}~", min_size=1, max_size=8).filter(
    lambda t: not _parses_as_float(t)
)
# Blank lines as editors leave them: empty, spaces, tabs (all skipped, but counted in line numbers).
blank = st.sampled_from(["", " ", "\t", "   \t "])


def _write_lines(path: Path, lines: list[str], crlf: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\r\n" if crlf else "\n").join(lines).encode() + b"\n")


# ------------------------------------------------------------------------------------------------ velodyne


@settings(max_examples=40, deadline=None)
@given(size=st.integers(1, 400).filter(lambda n: n % 16), data=st.data())
def test_truncated_scan_names_file_and_size(size: int, data: st.DataObject) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "000003.bin"
        path.write_bytes(data.draw(st.binary(min_size=size, max_size=size)))
        msg = _expect(lambda: kitti.read_velodyne(path), path)
        assert f"{size} bytes" in msg and "multiple of 16" in msg


def test_empty_scan_is_zero_points(tmp_path: Path) -> None:
    path = tmp_path / "000000.bin"
    path.write_bytes(b"")
    scan = kitti.read_velodyne(path)
    assert scan.points.shape == (0, 4) and scan.points.dtype == np.float32 and scan.n_dropped == 0
    assert not encode_bev(scan.points, SMALL_BEV).any()


# float32 values with NaN / +-inf in random positions (a quarter of the time each is special).
_special = st.sampled_from([np.nan, np.inf, -np.inf])
_value = st.one_of(st.floats(-60, 60, width=32), st.floats(-60, 60, width=32), st.floats(-60, 60, width=32), _special)
scans = hnp.arrays(np.float32, st.tuples(st.integers(0, 60), st.just(4)), elements=_value)


@settings(max_examples=60, deadline=None)
@given(points=scans)
def test_non_finite_rows_are_dropped_and_counted(points: np.ndarray) -> None:
    finite_rows = np.isfinite(points).all(axis=1)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "000001.bin"
        kitti.write_velodyne(path, points)
        scan = kitti.read_velodyne(path)
    assert scan.n_dropped == int((~finite_rows).sum())
    assert len(scan) + scan.n_dropped == len(points)
    np.testing.assert_array_equal(scan.points, points[finite_rows])  # the others, unchanged and in order
    assert np.isfinite(scan.points).all()


@settings(max_examples=60, deadline=None)
@given(points=scans)
def test_encode_bev_non_finite_rule(points: np.ndarray) -> None:
    """A point with a non-finite coordinate contributes nothing; intensity NaN -> 0, +inf -> 1, -inf -> 0."""
    bev = encode_bev(points, SMALL_BEV)
    assert bev.shape == (3, 32, 32) and np.isfinite(bev).all() and bev.min() >= 0 and bev.max() <= 1
    keep = np.isfinite(points[:, :3]).all(axis=1)
    clean = points[keep].copy()
    clean[:, 3] = np.nan_to_num(clean[:, 3], nan=0.0, posinf=1.0, neginf=0.0)
    np.testing.assert_array_equal(bev, encode_bev(clean, SMALL_BEV))


@pytest.mark.parametrize(
    "points", [np.array([["1", "2", "3", "4"]]), np.ones((2, 4), complex), np.ones((2, 4), bool)], ids=str
)
def test_encode_bev_rejects_non_real_points(points: np.ndarray) -> None:
    with pytest.raises(ValueError, match="real numbers"):
        encode_bev(points, SMALL_BEV)


# ------------------------------------------------------------------------------------------------ label_02


def _bad_label_line(kind: str, data: st.DataObject, object_layout: bool = False) -> str:
    """A label_02 line that must be refused, of the given kind; object_layout: damage no frame / track id column
    (the object benchmark's label_2 has neither)."""
    tok = GOOD_LABEL.split()
    if kind == "columns":  # too few (a short line) or too many
        n = data.draw(st.one_of(st.integers(1, 16), st.integers(19, 25)), label="n columns")
        return " ".join((tok * 2)[:n])
    if kind == "non-numeric":
        i = data.draw(st.sampled_from([*([] if object_layout else [0, 1]), *range(3, 17)]), label="column")
        tok[i] = data.draw(non_numeric, label="token")
    elif kind == "type":  # not a word: a number (shifted columns) or punctuation
        tok[2] = data.draw(st.sampled_from(["3.5", "0", "-1", "_Car", "Car!", "#", "(Car)", "Car/Van"]))
    elif kind == "integer":  # frame, track id or occlusion: fractional, huge, nan, inf, out of range
        i = data.draw(st.sampled_from([0, 1, 4]), label="column")
        choices = ["2.5", "1e30", "1e300", "nan", "inf", "-inf"] + (["-1"] if i == 0 else ["-2"] if i == 1 else [])
        tok[i] = data.draw(st.sampled_from(choices))
    elif kind == "non-finite":  # inf anywhere, NaN outside the 2D box (cols 6-9) and score
        i = data.draw(st.sampled_from([3, 5, *range(6, 17)]), label="column")
        tok[i] = data.draw(st.sampled_from(["inf", "-inf", "Infinity"] if 6 <= i <= 9 else ["nan", "inf", "-inf"]))
    elif kind == "unicode":  # parses with float() but no KITTI writer prints it
        i = data.draw(st.sampled_from([0, 3, 12]), label="column")
        tok[i] = data.draw(st.sampled_from(["\u0661", "1_0", "\uff11.5"]))
    return " ".join(tok)


@settings(max_examples=120, deadline=None)
@given(
    n_before=st.integers(0, 4),
    n_after=st.integers(0, 3),
    blanks=st.lists(blank, max_size=3),
    kind=st.sampled_from(["columns", "non-numeric", "type", "integer", "non-finite", "unicode"]),
    crlf=st.booleans(),
    data=st.data(),
)
def test_bad_label_line_names_file_and_line(
    n_before: int, n_after: int, blanks: list[str], kind: str, crlf: bool, data: st.DataObject
) -> None:
    bad = _bad_label_line(kind, data)
    lines = [GOOD_LABEL] * n_before + blanks + [bad] + [GOOD_LABEL] * n_after
    lineno = n_before + len(blanks) + 1
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "label_02" / "0004.txt"
        _write_lines(path, lines, crlf)
        msg = _expect(lambda: kitti.read_labels(path), path, lineno)
    assert repr(bad.strip()) in msg or kind == "columns" and f"got {len(bad.split())}" in msg


def _garbage_fails(raw: bytes) -> bool:
    """Whether a (non-first) line of these bytes must be refused: not UTF-8, or not blank with 17/18 columns."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return True
    return bool(text.strip()) and len(text.split()) not in (17, 18)


garbage_line = (
    st.binary(min_size=1, max_size=80).map(lambda b: b.replace(b"\n", b" ").replace(b"\r", b" ")).filter(_garbage_fails)
)


@settings(max_examples=100, deadline=None)
@given(n_before=st.integers(1, 3), blanks=st.lists(blank, max_size=2), raw=garbage_line)
def test_garbage_label_bytes_name_file_and_line(n_before: int, blanks: list[str], raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "0000.txt"
        head = "\n".join([GOOD_LABEL] * n_before + blanks).encode() + b"\n"
        path.write_bytes(head + raw + b"\n" + GOOD_LABEL.encode() + b"\n")
        _expect(lambda: kitti.read_labels(path), path, n_before + len(blanks) + 1)


@settings(max_examples=40, deadline=None)
@given(
    rows=st.lists(
        st.tuples(st.integers(0, 50), st.integers(-1, 30), st.sampled_from(["Car", "Bus", "Person_sitting"])),
        max_size=6,
    ),
    blanks=st.lists(st.tuples(st.integers(0, 6), blank), max_size=4),
    crlf=st.booleans(),
    bom=st.booleans(),
)
def test_valid_labels_with_blank_lines_and_any_word_type(
    rows: list[tuple[int, int, str]], blanks: list[tuple[int, str]], crlf: bool, bom: bool
) -> None:
    """The other side: blank lines, CRLF, a BOM, NaN in box / score and user classes ("Bus") are all read."""
    lines = [f"{f} {tid} {ty} 0 1 0.1 nan nan nan nan 1.5 1.6 4.0 1 2 10 0.2 nan" for f, tid, ty in rows]
    for pos, b in blanks:
        lines.insert(min(pos, len(lines)), b)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "0000.txt"
        _write_lines(path, lines, crlf)
        if bom:
            path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
        labels = kitti.read_labels(path)
    assert len(labels) == len(rows)
    assert labels.frame.tolist() == [r[0] for r in rows] and labels.type.tolist() == [r[2] for r in rows]
    assert np.isnan(labels.bbox).all() and np.isnan(labels.score).all() and labels.occluded.tolist() == [1] * len(rows)


@settings(max_examples=30, deadline=None)
@given(kind=st.sampled_from(["columns", "non-numeric", "type", "non-finite"]), data=st.data())
def test_bad_object_label_line(kind: str, data: st.DataObject) -> None:
    bad = " ".join(_bad_label_line(kind, data, object_layout=True).split()[2:]) if kind != "columns" else "Car 0 1"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "label_2" / "000007.txt"
        _write_lines(path, [" ".join(GOOD_LABEL.split()[2:]), "", bad])
        _expect(lambda: kitti.read_object_labels(path), path, 3)


# ------------------------------------------------------------------------------------------------ calib

_CALIB_KEYS = {  # style -> canonical name -> key as the file spells it
    "tracking": {**{f"P{i}": f"P{i}:" for i in range(4)}, "R_rect": "R_rect", "Tr_velo_cam": "Tr_velo_cam"}
    | {"Tr_imu_velo": "Tr_imu_velo"},
    "object": {**{f"P{i}": f"P{i}:" for i in range(4)}, "R_rect": "R0_rect:", "Tr_velo_cam": "Tr_velo_to_cam:"}
    | {"Tr_imu_velo": "Tr_imu_to_velo:"},
}


def _calib_lines(style: str) -> list[str]:
    with tempfile.TemporaryDirectory() as d:
        kitti.write_calib(Path(d) / "c.txt", CALIB, style=style)  # type: ignore[arg-type]
        return (Path(d) / "c.txt").read_text().splitlines()


CALIB_LINES = {style: _calib_lines(style) for style in _CALIB_KEYS}


@settings(max_examples=40, deadline=None)
@given(style=st.sampled_from(sorted(_CALIB_KEYS)), name=st.sampled_from(list(_CALIB_KEYS["tracking"])))
def test_calib_missing_key_names_file_and_key(style: str, name: str) -> None:
    key = _CALIB_KEYS[style][name]
    lines = [line for line in CALIB_LINES[style] if line.split()[0] != key]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "calib" / "0001.txt"
        _write_lines(path, ["calib_time: 09-Jan-2012 13:57:47", *lines])
        msg = _expect(lambda: kitti.read_calib(path), path)
        assert f"missing calibration key {name}" in msg
        other = _CALIB_KEYS["object"][name].rstrip(":")
        assert other in msg  # both spellings are named, so either kind of file says what to add
        if name == "Tr_imu_velo":
            np.testing.assert_array_equal(kitti.read_calib(path, require_imu=False).Tr_imu_velo, np.eye(4))


@settings(max_examples=100, deadline=None)
@given(
    style=st.sampled_from(sorted(_CALIB_KEYS)),
    index=st.integers(0, 6),
    kind=st.sampled_from(["fewer", "more", "non-numeric", "non-finite", "duplicate", "singular"]),
    data=st.data(),
)
def test_calib_bad_values_name_file_line_and_key(style: str, index: int, kind: str, data: st.DataObject) -> None:
    lines = list(CALIB_LINES[style])
    key, *values = lines[index].split()
    if kind == "fewer":
        values = values[: data.draw(st.integers(0, len(values) - 1), label="keep")]
    elif kind == "more":
        values = values + ["1.0"] * data.draw(st.integers(1, 4), label="extra")
    elif kind in ("non-numeric", "non-finite"):
        bad = data.draw(non_numeric if kind == "non-numeric" else st.sampled_from(["nan", "inf", "-inf", "NaN"]))
        values[data.draw(st.integers(0, len(values) - 1), label="position")] = bad
    elif kind == "singular":
        if index in (0, 1, 3):  # only P2 of the projections is inverted (backproject)
            index = 2
            key, *values = lines[index].split()
        m = np.array(values, float).reshape(3, -1)
        m[data.draw(st.integers(0, 2), label="row"), :3] = 0.0
        values = [f"{v:.6e}" for v in m.ravel()]
    lines[index] = " ".join([key, *values])
    if kind == "duplicate":  # the other spelling of the same matrix, or the same key again, later in the file
        other = _CALIB_KEYS["object" if style == "tracking" else "tracking"]
        name = next(n for n, k in _CALIB_KEYS[style].items() if k == key)
        lines.append(" ".join([data.draw(st.sampled_from([key, other[name]])), *values]))
        index = len(lines) - 1
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "0002.txt"
        _write_lines(path, lines)
        msg = _expect(lambda: kitti.read_calib(path), path, index + 1)
    assert key.rstrip(":") in msg or kind == "duplicate" and "repeats" in msg


def test_calib_binary_garbage(tmp_path: Path) -> None:
    path = tmp_path / "0000.txt"
    path.write_bytes(CALIB_LINES["tracking"][0].encode() + b"\n\x89PNG\r\n\x1a\n\x00\x00")
    msg = _expect(lambda: kitti.read_calib(path), path, 2)
    assert "UTF-8" in msg


# ------------------------------------------------------------------------------------------------ oxts, poses


def _oxts_lines() -> list[str]:
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, 0, 3] = np.arange(4) * 1.2
    with tempfile.TemporaryDirectory() as d:
        kitti.write_oxts(Path(d) / "o.txt", kitti.poses_to_oxts(T))
        return (Path(d) / "o.txt").read_text().splitlines()


OXTS_LINES = _oxts_lines()
POSE_LINE = " ".join(f"{v:.6e}" for v in np.eye(4)[:3].ravel())


def _mutate_row(tokens: list[str], kind: str, data: st.DataObject) -> list[str]:
    if kind == "fewer":
        return tokens[: data.draw(st.integers(1, len(tokens) - 1), label="keep")]
    if kind == "more":
        return tokens + ["0"] * data.draw(st.integers(1, 5), label="extra")
    tokens = list(tokens)
    bad = non_numeric if kind == "non-numeric" else st.sampled_from(["nan", "inf", "-inf"])
    tokens[data.draw(st.integers(0, len(tokens) - 1), label="position")] = data.draw(bad, label="token")
    return tokens


@settings(max_examples=60, deadline=None)
@given(
    which=st.sampled_from(["oxts", "poses"]),
    row=st.integers(0, 3),
    kind=st.sampled_from(["fewer", "more", "non-numeric", "non-finite"]),
    blanks=st.lists(blank, max_size=2),
    data=st.data(),
)
def test_bad_oxts_or_pose_line(which: str, row: int, kind: str, blanks: list[str], data: st.DataObject) -> None:
    lines = list(OXTS_LINES) if which == "oxts" else [POSE_LINE] * 4
    lines[row] = " ".join(_mutate_row(lines[row].split(), kind, data))
    lines = blanks + lines
    reader = kitti.read_oxts if which == "oxts" else kitti.read_poses
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / which / "0005.txt"
        _write_lines(path, lines)
        msg = _expect(lambda: reader(path), path, len(blanks) + row + 1)
    expected = {"fewer": "expected", "more": "expected", "non-numeric": "non-numeric", "non-finite": "non-finite"}
    assert expected[kind] in msg


@pytest.mark.parametrize("lat", ["90", "-90", "123.5"])
def test_oxts_latitude_out_of_range(tmp_path: Path, lat: str) -> None:
    lines = list(OXTS_LINES)
    lines[2] = " ".join([lat, *lines[2].split()[1:]])
    path = tmp_path / "0000.txt"
    _write_lines(path, lines)
    assert "latitude" in _expect(lambda: kitti.read_oxts(path), path, 3)


# ------------------------------------------------------------------------------------------------ sequences


def _write_sequence(
    split: Path,
    velodyne: set[int],
    images: set[int],
    n_poses: int | None,
    image_size: tuple[int, int] = (40, 24),
    bad_points: int = 0,
) -> None:
    """Sequence 0000 with scans and images (W, H) for the given frames, calib, n_poses pose lines (None: no file).

    The first scan gets ``bad_points`` extra rows holding NaN / inf.
    """
    rng = np.random.default_rng(len(velodyne) * 100 + len(images))
    (split / "velodyne/0000").mkdir(parents=True, exist_ok=True)
    (split / "image_02/0000").mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(sorted(velodyne)):
        points = np.column_stack([rng.uniform(5, 30, (50, 1)), rng.uniform(-3, 3, (50, 2)), rng.uniform(0, 1, 50)])
        if i == 0 and bad_points:
            points = np.vstack([points, np.full((bad_points, 4), np.nan)])
            points[-1, 3] = np.inf
        kitti.write_velodyne(split / f"velodyne/0000/{t:06d}.bin", points.astype(np.float32))
    w, h = image_size
    for t in images:
        cv2.imwrite(str(split / f"image_02/0000/{t:06d}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    kitti.write_calib(split / "calib/0000.txt", CALIB)
    if n_poses is not None:
        T = np.tile(np.eye(4), (n_poses, 1, 1))
        T[:, 2, 3] = np.arange(n_poses) * 1.0
        kitti.write_poses(split / "poses/0000.txt", T)


frame_sets = st.sets(st.integers(0, 7), max_size=8)


@settings(max_examples=30, deadline=None)
@given(velodyne=frame_sets, images=frame_sets, n_poses=st.one_of(st.none(), st.integers(0, 10)))
def test_modalities_with_different_frame_counts(velodyne: set[int], images: set[int], n_poses: int | None) -> None:
    """info lists what is missing; loading a missing frame names its file; too few poses is refused, named."""
    with tempfile.TemporaryDirectory() as d:
        split = Path(d) / "training"
        _write_sequence(split, velodyne, images, n_poses)
        seq = kitti.KittiTracking(d).sequence(0)
        n = max(velodyne or images or {-1}) + 1
        assert seq.num_frames == n
        entry = json.loads(json.dumps(kitti.info(d)))["sequences"]["0000"]
        assert entry["frames"]["velodyne"] == len(velodyne) and entry["frames"]["image_02"] == len(images)
        missing = entry["missing_frames"]
        assert missing["velodyne"] == sorted(set(range(n)) - velodyne)
        assert missing["image_02"] == sorted(set(range(n)) - images)
        assert missing["poses"] == ([] if n_poses is None else list(range(n_poses, n)))
        assert missing["oxts"] == []  # no oxts file: nothing to report
        for t in range(n):
            if t in velodyne:
                assert len(seq.velodyne(t)) == 50
            else:
                _expect(lambda t=t: seq.velodyne(t), seq.velodyne_path(t), exc=FileNotFoundError)
            if t in images:
                assert seq.image(t).shape == (24, 40, 3)
            else:
                _expect(lambda t=t: seq.image(t), seq.image_path(t), exc=FileNotFoundError)
        if n_poses is None:
            _expect(lambda: seq.T_w_cam, seq.poses_path, exc=FileNotFoundError)
        elif n_poses < n:
            msg = _expect(lambda: seq.T_w_cam, seq.poses_path)
            assert f"{n_poses} pose lines" in msg and f"{n} frames" in msg
        else:
            assert seq.T_w_cam.shape == (n_poses, 4, 4)


def test_too_few_oxts_lines_named(tmp_path: Path) -> None:
    split = tmp_path / "training"
    _write_sequence(split, set(range(6)), set(range(6)), None)
    _write_lines(split / "oxts/0000.txt", OXTS_LINES)  # 4 lines for 6 frames
    seq = kitti.KittiTracking(tmp_path).sequence(0)
    assert kitti.info(tmp_path)["sequences"]["0000"]["missing_frames"]["oxts"] == [4, 5]
    assert "4 pose lines" in _expect(lambda: seq.T_w_cam, seq.oxts_path)


@pytest.mark.parametrize("stray", [None, "readme.txt", "12.bin", "0000001.bin"])
def test_empty_sequence(tmp_path: Path, stray: str | None) -> None:
    """A velodyne folder without NNNNNN.bin files: a sequence of 0 frames, which prepare refuses, naming it."""
    split = tmp_path / "training"
    (split / "velodyne/0003").mkdir(parents=True)
    if stray:
        (split / "velodyne/0003" / stray).write_bytes(b"\0" * 16)
    seq = kitti.KittiTracking(tmp_path).sequence(3)
    assert seq.num_frames == 0 and seq.frames() == [] and seq.missing_frames() == {"velodyne": [], "image_02": []}
    entry = kitti.info(tmp_path)["sequences"]["0003"]
    assert entry["num_frames"] == 0 and set(entry["frames"].values()) == {0}
    assert all(v == [] for v in entry["missing_frames"].values())
    msg = _expect(
        lambda: prepare_sequence(seq, tmp_path / "cache", "dis:ultrafast", progress=False),
        split / "velodyne",
        exc=FileNotFoundError,
    )
    assert "no velodyne scans" in msg and not (tmp_path / "cache").exists()


@settings(max_examples=12, deadline=None)
@given(
    velodyne=st.sets(st.integers(0, 5), max_size=6),
    images=st.sets(st.integers(0, 5), max_size=6),
    n_poses=st.integers(2, 7),
    bad_points=st.integers(0, 5),
)
def test_prepare_mismatched_sequence(velodyne: set[int], images: set[int], n_poses: int, bad_points: int) -> None:
    """prepare refuses (naming the file, writing nothing) or succeeds and counts what it skipped."""
    with tempfile.TemporaryDirectory() as d:
        split = Path(d) / "training"
        _write_sequence(split, velodyne, images, n_poses, bad_points=bad_points)
        seq = kitti.KittiTracking(d).sequence(0)
        cache = Path(d) / "cache"
        n = seq.num_frames

        def run() -> dict:
            return prepare_sequence(seq, cache, "dis:ultrafast", progress=False)

        needed = {u for t in velodyne if t + 1 < n for u in (t, t + 1)}
        if not velodyne:
            _expect(run, split / "velodyne", exc=FileNotFoundError)
        elif n_poses < n:
            _expect(run, seq.poses_path)
        elif needed - images:
            _expect(run, seq.image_path(min(needed - images)), exc=FileNotFoundError)
        else:
            meta = run()
            assert meta["frames"] == len(velodyne) and meta["frames_without_scan"] == n - len(velodyne)
            assert meta["points_dropped_now"] == bad_points
            assert json.loads((cache / "meta.json").read_text()) == meta
            return
        assert not cache.exists()  # refused before anything was written


def test_prepare_image_of_another_size_named(tmp_path: Path) -> None:
    split = tmp_path / "training"
    _write_sequence(split, set(range(3)), set(range(3)), 3)
    cv2.imwrite(str(split / "image_02/0000/000002.png"), np.zeros((10, 12, 3), np.uint8))
    seq = kitti.KittiTracking(tmp_path).sequence(0)
    msg = _expect(lambda: prepare_sequence(seq, tmp_path / "cache", "dis:ultrafast", progress=False), seq.image_path(2))
    assert "12 x 10" in msg and "40 x 24" in msg


# ------------------------------------------------------------------------------------------------ CLI


def _good_root(root: Path) -> Path:
    split = root / "training"
    _write_sequence(split, set(range(3)), set(range(3)), 3)
    kitti.write_labels(split / "label_02/0000.txt", _labels())
    return split


def _labels() -> kitti.Labels:
    boxes = np.array([[1.0, 1.6, 10.0, 1.5, 1.6, 4.0, 0.2], [-2.0, 1.6, 15.0, 1.7, 0.6, 0.8, 0.0]])
    return kitti.Labels.from_boxes_cam(frame=[0, 1], boxes_cam=boxes, type=["Car", "Pedestrian"], track_id=[0, 1])


def _break(split: Path, case: str) -> tuple[Path, str]:
    """Damage a good root; returns the file the error must name and a fragment of the message."""
    if case == "label-garbage":
        path = split / "label_02/0000.txt"
        path.write_text(path.read_text() + "\n0 2 Car 0 0 0.1 100 nan\n")
        return path, f"{path}:4: expected 17 columns"
    if case == "label-binary":
        path = split / "label_02/0000.txt"
        path.write_bytes(path.read_bytes() + b"\xff\xd8\xff\xe0 JFIF\n")
        return path, f"{path}:3: not a text line"
    if case == "poses-nan":
        path = split / "poses/0000.txt"
        lines = path.read_text().splitlines()
        path.write_text("\n".join([lines[0], lines[1].replace("0.000000000000e+00", "nan", 1), lines[2]]) + "\n")
        return path, f"{path}:2: non-finite value 'nan'"
    if case == "scan-truncated":
        path = split / "velodyne/0000/000001.bin"
        path.write_bytes(path.read_bytes()[:-5])
        return path, "not a multiple of 16"
    if case == "calib-no-P2":
        path = split / "calib/0000.txt"
        path.write_text("".join(line + "\n" for line in path.read_text().splitlines() if not line.startswith("P2")))
        return path, "missing calibration key P2"
    if case == "poses-short":
        path = split / "poses/0000.txt"
        path.write_text(path.read_text().splitlines()[0] + "\n")
        return path, "1 pose lines, but sequence 0000 has 3 frames"
    if case == "empty-sequence":
        for p in (split / "velodyne/0000").iterdir():
            p.unlink()
        return split / "velodyne", "no velodyne scans"
    raise AssertionError(case)


def _cli(args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SCT_CACHE": str(tmp / "cache"), "SCT_DATA": str(tmp / "data")}
    env.pop("SCT_KITTI_ROOT", None)
    return subprocess.run(
        [sys.executable, "-m", "sct_core", *args], capture_output=True, text=True, env=env, timeout=120
    )


@pytest.mark.parametrize(
    ("command", "case"),
    [
        ("info", "label-garbage"),
        ("info", "label-binary"),
        ("info", "poses-nan"),
        ("prepare", "scan-truncated"),
        ("prepare", "calib-no-P2"),
        ("prepare", "poses-short"),
        ("prepare", "empty-sequence"),
    ],
)
def test_cli_malformed_root_one_clear_line(tmp_path: Path, command: str, case: str) -> None:
    root = tmp_path / "kitti"
    path, fragment = _break(_good_root(root), case)
    args = ["info", "--root", str(root)] if command == "info" else ["prepare", "--root", str(root), "--seq", "0000"]
    proc = _cli(args + (["--flow", "dis:ultrafast"] if command == "prepare" else []), tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("sct-core: error: ") and str(path) in lines[0] and fragment in lines[0], lines[0]
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*.png"))


def test_cli_good_root_still_works(tmp_path: Path) -> None:
    """The same root undamaged: info and prepare succeed (so the failures above are the damage's)."""
    root = tmp_path / "kitti"
    _good_root(root)
    info = _cli(["info", "--root", str(root), "--json"], tmp_path)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["sequences"]["0000"]["frames"]["velodyne"] == 3
    prep = _cli(["prepare", "--root", str(root), "--seq", "0000", "--flow", "dis:ultrafast"], tmp_path)
    assert prep.returncode == 0, prep.stderr
    assert "prepared 0000: 3 frames" in prep.stdout and "3 now" in prep.stdout
