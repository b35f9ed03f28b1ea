"""Real consecutive scans: ``kitti_samples/raw_run`` (12 frames of a 2011_09_26 KITTI raw drive in slow traffic: a
lead car about 8 m ahead, a queue of cars, a truck and a tanker beside; a poses file, no OxTS, no labels) through
``prepare --flow dis`` -> ``pseudo-gt`` -> ``predict`` -> ``render``, as a user would run it on a drive of their own,
and the app on it in a browser.

The commands run once per module (about 1.5-2 minutes on 2 shared cores, the model's 12 frames of predictions most
of it) in a temporary folder; the data are read in place. Everything is skipped, with the reason, when the shared
samples are absent.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.cli import run as core_run
from sct_core.prepare import PreparedSequence
from sct_viz import DEFAULT_CHECKPOINT
from sct_viz.cli import run as viz_run

from .conftest import KITTI_SAMPLES
from .net import free_port, wait_for

SEQ = "0000"
PGT_FRAMES = "0:4"
REPORT_FRAMES = "0:12:5"  # 0, 5, 10: frames 0 and 5 have traces (K = 3 frames after them), 10 has none


def _step(run, argv: list[str], log: dict) -> str:  # noqa: ANN001
    """Run one command in this process; its stdout, and the seconds it took in ``log``. Exit status 0 asserted."""
    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = run(argv)
    log[argv[0]] = round(time.perf_counter() - start, 1)
    assert status == 0, f"{argv}: {err.getvalue()[-2000:]}"
    return out.getvalue()


@pytest.fixture(scope="module")
def raw_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """The four commands run on raw_run; what they wrote and printed, and how long each took."""
    root = KITTI_SAMPLES / "raw_run"
    if not (root / "training" / "velodyne" / SEQ).is_dir():
        pytest.skip(f"real KITTI raw frames not found at {root} (shared data, outside the repository)")
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"the shipped checkpoint {DEFAULT_CHECKPOINT} is absent")
    work = tmp_path_factory.mktemp("raw_run")
    seconds: dict[str, float] = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SCT_CACHE", str(work / "cache"))  # the prepared cache of this test alone
        mp.delenv("SCT_KITTI_ROOT", raising=False)
        r, ckpt = str(root), str(DEFAULT_CHECKPOINT)
        printed = {
            "prepare": _step(core_run, ["prepare", "--root", r, "--seq", SEQ, "--flow", "dis"], seconds),
            "pseudo-gt": _step(
                core_run,
                [
                    "pseudo-gt",
                    "--root",
                    r,
                    "--seq",
                    SEQ,
                    "--frames",
                    PGT_FRAMES,
                    "--checkpoint",
                    ckpt,
                    "--flow",
                    "dis",
                    "--out",
                    str(work / "pgt"),
                ],
                seconds,
            ),
            "predict": _step(
                core_run,
                ["predict", "--root", r, "--seq", SEQ, "--checkpoint", ckpt, "--out", str(work / "pred")],
                seconds,
            ),
            "render": _step(
                viz_run,
                [
                    "render",
                    "--root",
                    r,
                    "--seq",
                    SEQ,
                    "--frames",
                    REPORT_FRAMES,
                    "--predictions",
                    str(work / "pred"),
                    "--traces",
                    str(work / "pgt" / "traces"),
                    "--checkpoint",
                    ckpt,
                    "--width",
                    "480",
                    "--height",
                    "270",
                    "--out",
                    str(work / "report"),
                ],
                seconds,
            ),
        }
        seq = kitti.KittiTracking(root).sequence(SEQ)
        from sct_core.data import cache_dir

        prepared = PreparedSequence(seq, cache_dir(root) / "training" / SEQ, "dis")
        yield {"root": root, "work": work, "seq": seq, "prepared": prepared, "printed": printed, "seconds": seconds}


def test_the_poses_file_is_read_and_cached(raw_run: dict) -> None:
    seq, prepared = raw_run["seq"], raw_run["prepared"]
    assert seq.oxts_path.exists() is False and seq.poses_path.is_file()
    assert (prepared.cache / "poses.npy").is_file()
    np.testing.assert_allclose(prepared.T_w_cam[:12], kitti.read_poses(seq.poses_path), atol=1e-12)
    steps = np.diff(prepared.T_w_cam[:12, 2, 3])  # camera z is forward
    assert np.all((steps > 0.05) & (steps < 0.3)), steps  # creeping forward, 0.5-3 m/s, every frame
    assert 1.0 < prepared.T_w_cam[11, 2, 3] < 2.0
    assert "prepared 0000: 12 frames (flow dis)" in raw_run["printed"]["prepare"]


def test_depth_is_where_the_scan_projects_and_nowhere_else(raw_run: dict) -> None:
    seq, prepared = raw_run["seq"], raw_run["prepared"]
    calib = seq.calib
    w, h = seq.image_size
    for t in (0, 6, 11):
        assert prepared.depth_path(t).is_file()
        depth = prepared.depth(t)
        assert depth.shape == (h, w)
        valid = depth > 0
        pts = calib.velo_to_cam(seq.velodyne(t).points[:, :3])
        uv, d = calib.project(pts)
        inside = (d > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        hit = np.unique(np.floor(uv[inside]).astype(int) @ np.array([1, w]))
        # One depth pixel per pixel a scan point lands in (the nearest return kept), give or take the rounding.
        assert 0.8 * len(hit) < valid.sum() < 1.2 * len(hit) and valid.sum() > 10_000
        # The HDL-64E sees up to 2 degrees above the horizon: the top of the image (trees, sky) has no return ...
        assert not valid[:40].any()
        # ... and the road in front of the car is densely sampled (its rows 4-6 px apart).
        assert valid[250:350].mean() > 0.04
        assert 2.0 < depth[valid].min() and depth[valid].max() < 90.0


def test_dis_flow_agrees_with_the_ego_motion_on_the_road(raw_run: dict) -> None:
    """On road points (1.3 m or more below the camera, depth > 3 m, above the image's bottom 30 rows, where DIS
    has no frame to look past) the cached DIS flow points where the poses move the point (median cosine > 0.9)
    and is closer to it than no flow would be. A flipped flow, a pose of the wrong direction or a flow of the
    wrong frame pair fails."""
    seq, prepared = raw_run["seq"], raw_run["prepared"]
    calib = seq.calib
    w, h = seq.image_size
    for t in (0, 5, 10):
        assert prepared.flow_path(t).is_file()
        flow, valid = prepared.flow(t)
        assert flow.shape == (h, w, 2) and np.isfinite(flow).all() and valid.all()  # DIS: a vector at every pixel
        pts = calib.velo_to_cam(seq.velodyne(t).points[:, :3])
        uv, d = calib.project(pts)
        road = (
            (d > 3) & (pts[:, 1] > 1.3) & (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < h - 30)
        )
        T_next_t = np.linalg.inv(prepared.T_t_tk(t, 1))  # camera t -> camera t+1
        moved = pts[road] @ T_next_t[:3, :3].T + T_next_t[:3, 3]
        expected = calib.project(moved)[0] - uv[road]
        px = np.round(uv[road]).astype(int)
        got = flow[px[:, 1], px[:, 0]]
        cos = (got * expected).sum(1) / np.maximum(np.linalg.norm(got, axis=1) * np.linalg.norm(expected, axis=1), 1e-9)
        err = np.linalg.norm(got - expected, axis=1)
        assert road.sum() > 3000
        assert np.median(cos) > 0.9, (t, np.median(cos))
        # Closer than no flow at all (measured: 1.7-1.9 px against 2.0-3.3 px of motion; DIS on a real road).
        assert np.median(err) < np.median(np.linalg.norm(expected, axis=1)), (t, np.median(err))


def _points_in_box(points_cam: np.ndarray, box: np.ndarray, margin_m: float = 0.05) -> int:
    """Scan points (N, 3) camera frame inside a KITTI box (x, y, z, h, w, l, ry; y at the bottom face), grown by
    ``margin_m`` (a fitted box's faces pass through its extreme points)."""
    x, y, z, h, w, l, ry = box
    c, s = np.cos(ry), np.sin(ry)
    dx, dz = points_cam[:, 0] - x, points_cam[:, 2] - z
    along, across = c * dx - s * dz, s * dx + c * dz
    inside = (np.abs(along) <= l / 2 + margin_m) & (np.abs(across) <= w / 2 + margin_m)
    inside &= (points_cam[:, 1] <= y + margin_m) & (points_cam[:, 1] >= y - h - margin_m)
    return int(inside.sum())


def test_every_pseudo_gt_box_holds_scan_points_and_no_precision_is_claimed(raw_run: dict) -> None:
    seq, work = raw_run["seq"], raw_run["work"]
    pgt = kitti.read_labels(work / "pgt" / f"{SEQ}.txt")
    frames = sorted(set(pgt.frame.tolist()))
    assert frames == [0, 1, 2, 3]  # every frame of --frames 0:4 has pseudo-GT on this busy street
    counts = []
    for t in frames:
        points_cam = seq.calib.velo_to_cam(seq.velodyne(t).points[:, :3])
        counts += [_points_in_box(points_cam, b) for b in pgt.at_frame(t).boxes_cam]
    assert min(counts) >= 1 and np.median(counts) >= 50, counts
    summary = json.loads((work / "pgt" / "summary.json").read_text())
    q = summary["quality"]
    assert q["labels"] is None and q["precision"] is None and q["recall_moving"] is None
    assert "no labels" in raw_run["printed"]["pseudo-gt"] and "precision (BEV" not in raw_run["printed"]["pseudo-gt"]


def test_the_car_ahead_gets_a_box_in_every_frame(raw_run: dict) -> None:
    """The lead car, its rear about 7.5 m ahead of the camera (box centre 9-10 m), is boxed in each of the 12
    frames by the model trained on generated scans alone, at a low score (0.02-0.4: real scans are not what it
    learnt from)."""
    pred = kitti.read_labels(raw_run["work"] / "pred" / f"{SEQ}.txt")
    best = []
    for t in range(12):
        p = pred.at_frame(t)
        ahead = (np.abs(p.loc_cam[:, 0]) < 1.0) & (p.loc_cam[:, 2] > 7.5) & (p.loc_cam[:, 2] < 11.0)
        assert ahead.any(), f"frame {t}: no box on the car ahead"
        i = int(np.flatnonzero(ahead)[np.argmax(p.score[ahead])])
        assert p.type[i] == "Car" and 3.0 < p.dims_hwl[i, 2] < 5.5  # a car-sized box, not a sliver
        best.append(float(p.score[i]))
    assert 0.0 < min(best) and max(best) < 0.6, best
    record = json.loads((raw_run["work"] / "pred" / "predict.json").read_text())["sequences"][SEQ]
    assert record["frames"] == 12 and record["frames_without_scan"] == []
    print("score of the box on the car ahead, frames 0-11:", [round(s, 3) for s in best])


def test_the_report_has_pictures_and_no_gt_number(raw_run: dict) -> None:
    import cv2

    from sct_viz.scene import FP_COLOUR, TP_COLOUR, class_score_colours

    work, seq = raw_run["work"], raw_run["seq"]
    report = work / "report"
    summary = json.loads((report / "summary.json").read_text())
    assert summary["frames"] == [0, 5, 10] and len(summary["images"]) == 12
    for path in summary["images"]:
        img = cv2.imread(path)
        assert img is not None and img.std() > 10, path  # not blank
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50, path  # points, boxes, text: many colours
    for t in (0, 5):
        drawn = cv2.cvtColor(cv2.imread(str(report / "frames" / f"{t:06d}_camera.png")), cv2.COLOR_BGR2RGB)
        raw = seq.image(t)
        changed = np.any(drawn != raw, axis=2)
        assert changed.mean() > 0.005  # the boxes are drawn over the image
        # ...in class-and-score colours, never in the TP green or FP red of a GT comparison.
        for colour in (TP_COLOUR, FP_COLOUR):
            assert np.all(drawn == colour, axis=2).sum() <= np.all(raw == colour, axis=2).sum()
        car = class_score_colours(np.array(["Car"] * 11), np.linspace(0, 1, 11))
        ramp = np.abs(drawn[changed][:, None, :].astype(int) - car[None].astype(int)).max(axis=2).min(axis=1)
        assert (ramp <= 12).mean() > 0.3  # most drawn pixels are on the Car colour's score ramp (or its blend)
    for frame, c in summary["counts"].items():
        assert c["labelled"] is False and c["pred"] > 0, frame
        for key in ("gt", "gt_evaluated", "pred_tp", "missed"):
            assert c[key] is None, (frame, key)
        if "pgt" in c:
            assert c["pgt_tp"] is None
    assert "pgt" in summary["counts"]["0"] and "pgt" not in summary["counts"]["10"]
    totals = summary["totals"]
    assert totals["pred"] > 0 and all(
        totals[k] is None for k in ("gt", "gt_evaluated", "pred_tp", "missed", "pgt_tp", "precision", "recall")
    )
    assert summary["metrics"] is None and summary["labels"] is None and not (report / "pr_curves.png").exists()
    page = (report / "index.html").read_text()
    assert "no labels" in page and "no mAP table" in page and "TP" not in page and "class='metrics'" not in page


def test_evaluate_names_the_missing_label_file(raw_run: dict, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    from .misuse import fails

    out = tmp_path / "metrics.json"
    argv = ["evaluate", "--root", str(raw_run["root"]), "--seqs", SEQ, "--predictions", str(raw_run["work"] / "pred"),
            "--out", str(out)]  # fmt: skip
    fails(core_run, "sct-core", argv, capsys, "label_02/0000.txt", "no labels")
    assert not out.exists()


def test_the_run_took(raw_run: dict) -> None:
    """The seconds of each command (printed with -s; the report's numbers come from here)."""
    print("raw_run seconds per command:", raw_run["seconds"])
    assert set(raw_run["seconds"]) == {"prepare", "pseudo-gt", "predict", "render"}


# ----------------------------------------------------------------------------------------------- browser


def test_the_app_on_an_unlabelled_drive(raw_run: dict, tmp_path: Path) -> None:
    """The browser app on raw_run: the GT panel says there are no labels and has no IoU slider, the miss and
    false-alarm buttons are disabled, boxes are not TP/FP, and "Missing GT here" on a prediction is recorded."""
    from sct_viz.browser import CHROMIUM, launch

    if not Path(CHROMIUM).exists():
        pytest.skip("Chromium is not installed (scripts/setup.sh)")
    playwright = pytest.importorskip("playwright.sync_api")
    from sct_viz.app import App
    from sct_viz.sources import Sources

    work, seq = raw_run["work"], raw_run["seq"]
    sources = Sources(seq, raw_run["prepared"], work / "pred", DEFAULT_CHECKPOINT, work / "pgt" / "traces")
    app = App(seq, port=free_port(), sources=sources, audit_db=tmp_path / "audit.db")
    stop = threading.Event()
    thread = threading.Thread(target=app.run, args=(stop,), daemon=True)
    thread.start()
    try:
        with playwright.sync_playwright() as p, launch(p) as ctx:
            page = ctx.new_page()
            page.goto(app.url)
            wait_for(lambda: len(app.sessions) == 1)
            session = next(iter(app.sessions.values()))
            wait_for(lambda: session.shown is not None and session.shown.frame == 0)
            page.get_by_text("This sequence has no labels").wait_for(timeout=20_000)
            assert page.get_by_text("IoU threshold").count() == 0
            for name in ("miss", "false alarm"):
                assert page.get_by_role("button", name=name, exact=True).is_disabled()
            assert page.get_by_role("button", name="Next flagged frame").is_enabled()
            shown = session.shown
            assert len(shown.gt) == 0 and len(shown.missed) == 0 and len(shown.pred) > 0
            assert all("match" not in f for f in shown.pred.fields + shown.pgt.fields)
            assert "TP" not in session.counts_md.content and "no labels" in session.counts_md.content
            # The lead car's box, selected, and marked as a missing label: how labelling a drive starts.
            ahead = [
                i
                for i, f in enumerate(shown.pred.fields)
                if abs(f["location_cam"][0]) < 1.0 and 7.5 < f["location_cam"][2] < 11.0
            ]
            assert ahead, "no box on the car ahead above the default score slider in frame 0"
            box = shown.pred.ids[ahead[0]]
            session.select_box(box)
            button = page.get_by_role("button", name="Missing GT here")
            button.wait_for(state="visible", timeout=20_000)
            for _ in range(3):  # a click can be lost on a loaded machine; the row is written once it arrives
                button.click()
                try:
                    wait_for(lambda: len(app.audit.actions(seq=SEQ)) >= 1, timeout=15.0)
                    break
                except AssertionError:
                    continue
            row = app.audit.actions(seq=SEQ)[0]
            assert row["box"] == box and row["action"] == "mark_missing_gt" and row["frame"] == 0
    finally:
        stop.set()
        thread.join(timeout=10)
        app.stop()
