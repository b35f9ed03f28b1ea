"""sct_viz.render and sct_viz.report: where boxes land in rendered PNGs, and the report on synthetic frames.

Everything that creates an Open3D renderer runs in a subprocess with a timeout (STYLE.md): the offscreen
renderer may abort the whole process where its system libraries are missing.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from sct_core import kitti
from sct_core.data import cache_dir
from sct_core.evaluate import GT_TYPES
from sct_core.geometry import box_corners_velo
from sct_viz.render import (
    BACKGROUND,
    CHASE_CAMERA,
    bev_camera,
    line_width_units,
    project_to_pixels,
    projection_matrix,
    view_matrix,
)
from sct_viz.report import markdown_to_html, parse_frames, read_audit, render, run_render
from sct_viz.scene import BOX_EDGES

from .conftest import SYNTH_SEQ

REPO = Path(__file__).resolve().parents[1]
BOX_VELO = np.array([[20.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.3]])  # x, y, z, l, w, h, yaw
BOX_COLOUR = (255, 140, 0)


def _run_py(code: str, *args: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (repository on the path); fail the test with its output on error."""
    full_env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=full_env,
        cwd=str(REPO),
    )
    assert proc.returncode == 0, f"subprocess failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc


def _read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"not a PNG: {path}"
    return img[..., ::-1]  # RGB


def _has_colour(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], r: int = 2) -> np.ndarray:
    """(N,) whether the (2r+1)^2 neighbourhood of each pixel holds exactly ``colour``."""
    out = []
    for u, v in np.round(uv).astype(int):
        patch = img[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]
        out.append(bool(np.all(patch == colour, axis=-1).any()))
    return np.array(out)


# ----------------------------------------------------------------------------------------- pure cameras
def test_bev_camera_shows_the_bev_volume_forward_up_left_left() -> None:
    w, h = 1280, 720
    corners = np.array([[2.5, 18, -1.73], [40, 18, -1.73], [40, -18, -1.73], [2.5, -18, -1.73]])
    uv, vis = project_to_pixels(corners, "bev", w, h)
    assert vis.all()
    assert uv[1, 1] < uv[0, 1]  # 40 m ahead is above 2.5 m
    assert uv[0, 0] < uv[3, 0]  # left (+y) is left
    # Square pillars stay square: the BEV volume's aspect is kept (37.5 m x 36 m).
    assert abs((uv[0, 1] - uv[1, 1]) / (uv[3, 0] - uv[0, 0]) - 37.5 / 36) < 0.01
    assert bev_camera(w, h).up == (1.0, 0.0, 0.0)
    # A portrait image fits the volume too (the camera rises until the width fits).
    uv, vis = project_to_pixels(corners, "bev", 300, 900)
    assert vis.all()


def test_chase_camera_looks_down_the_road() -> None:
    uv, vis = project_to_pixels(np.array([[15.0, 0, 0], [-20.0, 0, 0], [15.0, 5.0, 0]]), "chase", 1280, 720)
    np.testing.assert_allclose(uv[0], [639.5, 359.5], atol=1e-6)  # the look-at point is the image centre
    assert vis[0] and not vis[1]  # behind the eye
    assert uv[2, 0] < uv[0, 0]  # +y (left) is left


def test_view_matrix_is_a_rigid_look_at() -> None:
    V = view_matrix(CHASE_CAMERA)
    np.testing.assert_allclose(V[:3, :3] @ V[:3, :3].T, np.eye(3), atol=1e-12)
    eye = np.array([*CHASE_CAMERA.eye, 1.0])
    np.testing.assert_allclose(V @ eye, [0, 0, 0, 1], atol=1e-12)
    P = projection_matrix(CHASE_CAMERA, 1280, 720)
    assert P[1, 1] == pytest.approx(1 / np.tan(np.radians(30))) and P[0, 0] == pytest.approx(P[1, 1] * 720 / 1280)
    assert line_width_units(2.0, 60.0) == pytest.approx(4 * np.tan(np.radians(30)))


def test_importing_the_renderer_does_not_import_open3d() -> None:
    proc = _run_py(
        "import sys, sct_viz.render, sct_viz.report; print('open3d' in sys.modules, 'matplotlib' in sys.modules)",
        timeout=60,
    )
    assert proc.stdout.split() == ["False", "False"]


# ----------------------------------------------------------------------------------------- rendered PNGs
_RENDER_ONE_BOX = """
import json, sys
import numpy as np
from sct_core.geometry import box_corners_velo
from sct_viz.render import SceneRenderer, camera_for, write_png
from sct_viz.scene import Boxes, FrameScene

out = sys.argv[1]
corners = box_corners_velo(np.array([[20.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.3]]))
# A few white points far from the box, so that points are drawn too.
points = np.array([[10.0, -10.0, -1.7], [30.0, -12.0, -1.7], [8.0, 12.0, -1.7]], np.float32)
fs = FrameScene(
    frame=0,
    points_velo=points,
    point_colours=np.full((3, 3), 255, np.uint8),
    gt=Boxes(corners, np.array([[255, 140, 0]], np.uint8)),
    image=None,
)
r = SceneRenderer(640, 360, annotate=False)
mats = {}
for view in ("bev", "chase"):
    write_png(f"{out}/{view}.png", r.render_3d(fs, view))
    cam = r._renderer.scene.camera
    mats[view] = {"view": np.asarray(cam.get_view_matrix()).tolist(),
                  "proj": np.asarray(cam.get_projection_matrix()).tolist()}
r.close()
print(json.dumps(mats))
"""


@pytest.fixture(scope="module")
def one_box_renders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("one_box")
    proc = _run_py(_RENDER_ONE_BOX, str(out))
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("view", ["bev", "chase"])
def test_box_edges_appear_where_they_project(one_box_renders: tuple[Path, dict], view: str) -> None:
    out, _ = one_box_renders
    img = _read_png(out / f"{view}.png")
    assert img.shape == (360, 640, 3)
    corners = box_corners_velo(BOX_VELO)[0]
    edges = BOX_EDGES[:12]
    samples = np.concatenate([corners, (corners[edges[:, 0]] + corners[edges[:, 1]]) / 2])
    uv, vis = project_to_pixels(samples, view, 640, 360)
    assert vis.all()
    hit = _has_colour(img, uv, BOX_COLOUR)
    assert hit.all(), f"box colour missing near {uv[~hit].round(1).tolist()}"
    # Nowhere else: every pixel of the box colour lies within a few pixels of the projected box.
    ys, xs = np.nonzero(np.all(img == BOX_COLOUR, axis=-1))
    lo, hi = uv.min(axis=0) - 4, uv.max(axis=0) + 4
    assert len(xs) > 50
    assert ((xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1])).all()
    # Far from the box (and from the three points): background.
    far, far_vis = project_to_pixels(np.array([[35.0, 12.0, -1.7], [5.0, -2.0, -1.7]]), view, 640, 360)
    assert far_vis.all()
    for u, v in np.round(far).astype(int):
        assert tuple(img[v, u]) == BACKGROUND
    assert tuple(img[0, 0]) == BACKGROUND and tuple(img[-1, -1]) == BACKGROUND


def test_points_are_drawn_white(one_box_renders: tuple[Path, dict]) -> None:
    out, _ = one_box_renders
    img = _read_png(out / "bev.png")
    uv, _ = project_to_pixels(np.array([[10.0, -10.0, -1.7], [30.0, -12.0, -1.7]]), "bev", 640, 360)
    assert _has_colour(img, uv, (255, 255, 255), r=1).all()


def test_open3d_uses_our_camera_matrices(one_box_renders: tuple[Path, dict]) -> None:
    from sct_viz.render import camera_for

    _, mats = one_box_renders
    for view in ("bev", "chase"):
        cam = camera_for(view, 640, 360)
        np.testing.assert_allclose(mats[view]["view"], view_matrix(cam), atol=1e-4)
        np.testing.assert_allclose(mats[view]["proj"], projection_matrix(cam, 640, 360), atol=1e-5)


_RENDER_STATIC_CROP = """
import sys
import numpy as np
from sct_viz.render import SceneRenderer, write_png
from sct_viz.scene import Boxes, Cylinder, FrameScene, PixelDetail

static = np.array([[15.0, 4.0, -1.0], [15.6, 3.0, -0.4], [14.4, 5.0, -1.3]])
cylinder = Cylinder(np.array([15.0, 4.0, -0.9]), 2.5, -1.7, -0.1, (255, 140, 0), "Car")
detail = PixelDetail(
    1, (0, 0), True, 0.6, 0.6, [cylinder], [[]], [Boxes.empty()], [], True, 0, held=True, static_points=static
)
fs = FrameScene(0, np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), Boxes.empty(), None, detail=detail)
with SceneRenderer(640, 360, annotate=False) as r:
    write_png(f"{sys.argv[1]}/plain.png", r.render_close_up(fs))
with SceneRenderer(640, 360) as r:
    write_png(f"{sys.argv[1]}/annotated.png", r.render_close_up(fs))
"""


def test_the_close_up_draws_a_held_pixels_static_crop(tmp_path: Path) -> None:
    """The static crop's points appear in its colour where the close-up camera projects them, and in the key."""
    from sct_viz.render import close_up_camera
    from sct_viz.scene import STATIC_CROP_COLOUR, Boxes, Cylinder, PixelDetail

    _run_py(_RENDER_STATIC_CROP, str(tmp_path))
    static = np.array([[15.0, 4.0, -1.0], [15.6, 3.0, -0.4], [14.4, 5.0, -1.3]])
    cylinder = Cylinder(np.array([15.0, 4.0, -0.9]), 2.5, -1.7, -0.1, (255, 140, 0), "Car")
    detail = PixelDetail(1, (0, 0), True, 0.6, 0.6, [cylinder], [[]], [Boxes.empty()], [], True, 0)
    uv, visible = project_to_pixels(static, close_up_camera(detail), 640, 360)
    assert visible.all()
    plain = _read_png(tmp_path / "plain.png")
    assert _has_colour(plain, uv, STATIC_CROP_COLOUR).all()
    ys, xs = np.nonzero(np.all(plain == STATIC_CROP_COLOUR, axis=-1))
    assert len(xs) and (np.hypot(xs[:, None] - uv[None, :, 0], ys[:, None] - uv[None, :, 1]).min(axis=1) < 6).all()
    key = _read_png(tmp_path / "annotated.png")[:120, :320]
    assert np.all(key == STATIC_CROP_COLOUR, axis=-1).sum() > 20  # the swatch of "static crop (frame t)"


# ----------------------------------------------------------------------------------------------- report
_RUN_RENDER = """
import json, sys
from pathlib import Path
from sct_viz.report import run_render

args = json.loads(sys.argv[1])
summary = run_render(
    Path(args["root"]), args["seq"], tuple(args["frames"]), Path(args["out"]),
    predictions=Path(args["predictions"]) if args.get("predictions") else None,
    audit_db=Path(args["audit_db"]) if args.get("audit_db") else None,
    width=480, height=270, progress=False,
)
print(json.dumps({"ok": True, "n": len(summary["frames"])}))
"""


def _report(args: dict, env: dict, timeout: float = 180) -> dict:
    _run_py(_RUN_RENDER, json.dumps(args), env=env, timeout=timeout)
    return json.loads((Path(args["out"]) / "summary.json").read_text())


def test_run_render_writes_the_report(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out, cache = tmp_path / "report", tmp_path / "cache"
    env = {"SCT_CACHE": str(cache)}  # keep the user's prepared-data cache untouched
    summary = _report({"root": str(synth_root), "seq": SYNTH_SEQ, "frames": [0, 2, 1], "out": str(out)}, env)
    assert summary["seq"] == SYNTH_SEQ and summary["frames"] == [0, 1]
    # render.json says what made the report: no checkpoint (an untrained model), the root, the settings.
    record = json.loads((out / "render.json").read_text())
    assert record["command"] == "sct-viz render" and record["checkpoint"] is None and record["root"] == str(synth_root)
    assert record["checkpoint_sha256"] is None and record["size"] == [480, 270] and record["iou_threshold"] == 0.5
    # sct-core pseudo-gt's summary.json, for the traces the report generated, likewise.
    pgt = json.loads((out / "pseudo_gt" / "summary.json").read_text())
    assert pgt["checkpoint"] is None and pgt["root"] == str(synth_root) and pgt["split"] == "training"
    for t in (0, 1):
        for view in ("3d", "bev", "trace"):
            assert _read_png(out / "frames" / f"{t:06d}_{view}.png").shape == (270, 480, 3)
        assert _read_png(out / "frames" / f"{t:06d}_camera.png").shape == (375, 1242, 3)
    assert len(summary["images"]) == 8 and all(Path(p).is_file() for p in summary["images"])
    # Pseudo-GT traces were generated (frame 0 only: tracking needs K = 3 frames after a frame of 4).
    assert (out / "pseudo_gt" / "traces" / SYNTH_SEQ / "000000.npz").is_file()
    assert list(summary["traces"]) == ["0"]
    monkeypatch.delenv("SCT_CACHE", raising=False)
    assert not cache_dir(synth_root).exists(), "the report wrote into the user's prepared-data cache"
    c0 = summary["counts"]["0"]
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    assert c0["gt"] == int((~seq.labels.at_frame(0).dontcare).sum())
    assert {"pgt", "pgt_tp", "positive", "sampled"} <= set(c0)
    assert "pgt" not in summary["counts"]["1"] and summary["notes"]["1"]
    assert summary["metrics"] is None and summary["seconds_per_view"] > 0
    page = (out / "index.html").read_text()
    for t in (0, 1):
        for view in ("3d", "bev", "camera", "trace"):
            assert f"frames/{t:06d}_{view}.png" in page
    assert "pseudo-GT TP / FP" in page and "no predictions given" in page
    # The close-up of frame 0 shows something (crops, tracks), the one of frame 1 is a placeholder note.
    trace0 = _read_png(out / "frames" / "000000_trace.png")
    assert (np.abs(trace0.astype(int) - BACKGROUND).sum(axis=-1) > 60).mean() > 0.01


def test_run_render_with_predictions_audit_and_missing_image(synth_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (root / "training" / "image_02" / SYNTH_SEQ / "000001.png").unlink()
    # Predictions: the GT boxes (scored), per frame one evaluated GT box moved 3 m aside (an FP and a miss).
    seq = kitti.KittiTracking(root).sequence(SYNTH_SEQ)
    gt = seq.labels.select(~seq.labels.dontcare)
    evaluated = np.isin(gt.type, GT_TYPES) & (np.abs(gt.loc_cam[:, 0]) < 12) & (gt.loc_cam[:, 2] > 5)
    evaluated &= (gt.loc_cam[:, 2] < 30) & (gt.loc_cam[:, 1] - gt.dims_hwl[:, 0] / 2 > 0.2)
    moved = np.zeros(len(gt), bool)
    for t in np.unique(gt.frame):
        moved[np.flatnonzero((gt.frame == t) & evaluated)[0]] = True
    loc = gt.loc_cam + np.where(moved[:, None], [3.0, 0.0, 0.0], 0.0)
    pred = kitti.Labels.from_boxes_cam(
        gt.frame, np.column_stack([loc, gt.dims_hwl, gt.rot_y]), list(gt.type), score=np.linspace(0.9, 0.3, len(gt))
    )
    (tmp_path / "preds").mkdir()
    kitti.write_labels(tmp_path / "preds" / f"{SYNTH_SEQ}.txt", pred)
    db = tmp_path / "audit.db"
    con = sqlite3.connect(db)
    con.execute(
        "CREATE TABLE actions (seq TEXT, frame INTEGER, box TEXT, action TEXT, note TEXT, time REAL, client TEXT)"
    )
    con.execute("INSERT INTO actions VALUES (?, 1, 'gt:2', 'wrong_box', 'too <long>', 1.5, 'c1')", (SYNTH_SEQ,))
    con.execute("INSERT INTO actions VALUES ('0011', 1, 'gt:0', 'missing', '', 2.0, 'c1')")
    con.commit()
    con.close()
    out = tmp_path / "report"
    args = {
        "root": str(root),
        "seq": SYNTH_SEQ,
        "frames": [0, 2, 1],
        "out": str(out),
        "predictions": str(tmp_path / "preds"),
        "audit_db": str(db),
    }
    summary = _report(args, {"SCT_CACHE": str(tmp_path / "cache")})
    for t in ("0", "1"):
        c = summary["counts"][t]
        n_eval = c["gt_evaluated"]
        assert c["pred"] == c["gt"] and c["missed"] >= 1 and c["pred_tp"] == n_eval - c["missed"]
    assert summary["metrics"] is not None and 0 < summary["metrics"]["pooled"]["bev"]["0.5"] < 1
    assert _read_png(out / "pr_curves.png").shape[0] > 100
    assert summary["audit"] == {"path": str(db), "rows": 1, "note": None}
    assert any("no image" in n for n in summary["notes"]["1"])
    camera1 = _read_png(out / "frames" / "000001_camera.png")
    assert camera1.shape == (375, 1242, 3) and (camera1 == BACKGROUND).all(axis=-1).mean() > 0.9  # placeholder
    page = (out / "index.html").read_text()
    assert "<table class='metrics'>" in page and "pr_curves.png" in page
    assert "wrong_box" in page and "too &lt;long&gt;" in page and "gt:0" not in page  # only this sequence's rows
    # Missed GT boxes are drawn in their own colour in the BEV view.
    from sct_viz.scene import FN_COLOUR

    bev = _read_png(out / "frames" / "000000_bev.png")
    assert np.all(bev == FN_COLOUR, axis=-1).sum() > 20


# ---------------------------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("spec", ["0:x", "5", "3:1", "0:4:0", "-1:3", "a:b:c:d"])
def test_bad_frames_spec_is_named(spec: str) -> None:
    with pytest.raises(ValueError, match=spec.replace("-", r"\-")):
        parse_frames(spec)


def test_frames_spec_parses() -> None:
    assert parse_frames("0:10:1") == (0, 10, 1)
    assert parse_frames(" 2:8 ") == (2, 8, 1)
    assert parse_frames("0:20:5") == (0, 20, 5)


def test_render_command_rejects_bad_frames_before_any_work(synth_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="0:x"):
        render(SYNTH_SEQ, tmp_path / "out", root=synth_root, frames="0:x")
    with pytest.raises(ValueError, match="sequence number"):
        render("ten", tmp_path / "out", root=synth_root)
    assert not (tmp_path / "out").exists()


def test_run_render_names_unknown_sequences_and_empty_frame_ranges(synth_root: Path, tmp_path: Path) -> None:
    with pytest.raises(kitti.UnknownSequenceError, match=f"available: {SYNTH_SEQ}"):
        run_render(synth_root, "0004", (0, 2, 1), tmp_path / "out")
    with pytest.raises(ValueError, match="100:104:1"):
        run_render(synth_root, SYNTH_SEQ, (100, 104, 1), tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        run_render(synth_root, SYNTH_SEQ, (0, 1, 1), tmp_path / "out", predictions=tmp_path / "nowhere")


def test_read_audit_tolerates_absent_and_foreign_files(tmp_path: Path) -> None:
    rows, note = read_audit(tmp_path / "absent.db", SYNTH_SEQ)
    assert rows == [] and "not found" in note
    (tmp_path / "text.db").write_text("not sqlite at all " * 20)
    rows, note = read_audit(tmp_path / "text.db", SYNTH_SEQ)
    assert rows == [] and "not an audit database" in note
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE things (a)")
    con.commit()
    con.close()
    rows, note = read_audit(other, SYNTH_SEQ)
    assert rows == [] and "no table 'actions'" in note
    good = tmp_path / "good.db"
    con = sqlite3.connect(good)
    con.execute("CREATE TABLE actions (seq, frame, box, action, note, time, client)")
    con.executemany(
        "INSERT INTO actions VALUES (?, ?, ?, ?, ?, ?, ?)",
        [(10, 3, "pred:1", "false_alarm", "", 2.0, "a"), ("0010", 1, "gt:0", "ok", "x", 1.0, "b")],
    )
    con.commit()
    con.close()
    before = good.read_bytes()
    rows, note = read_audit(good, "0010")
    assert note is None and [r["frame"] for r in rows] == [1, 3]  # both spellings of the sequence, by frame
    assert good.read_bytes() == before  # opened read-only


def test_markdown_table_becomes_html() -> None:
    md = "| Eval. | Protocol | 0.1 |\n|---|---|---|\n| BEV | tcr | 0.500 |\n\nframes 3 <all>\n"
    page = markdown_to_html(md)
    assert "<th>Eval.</th>" in page and "<td>0.500</td>" in page and "---" not in page
    assert "<p>frames 3 &lt;all&gt;</p>" in page
