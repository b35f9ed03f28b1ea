"""The synthetic generator writes real KITTI tracking data: layout, calibration, poses, scans, labels, exact
flow and depth that agree with each other."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sct_core import kitti
from sct_core.depth import read_depth_png
from sct_core.flow import read_flow_png
from sct_core.geometry import bev_intersection_area_pairs, boxes_cam_to_velo, points_in_boxes_velo
from sct_core.kitti import seq_names
from sct_core.synth import FORMAT_VERSION
from sct_core.synth.generate import KITTI_TRACKING_FRAMES, SynthConfig, generate, is_complete
from sct_core.synth.render import IMAGE_W, CameraLayout, LidarLayout, Rig, lidar_beams_deg, render_frame
from sct_core.synth.scene import EGO_FRONT_M, EGO_HALF_WIDTH_M, EGO_REAR_M, make_scene

from .conftest import SYNTH_FRAMES, SYNTH_SEQ


@pytest.fixture(scope="module")
def seq(synth_root: Path) -> kitti.TrackingSequence:
    return kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)


@pytest.fixture(scope="module")
def meta(synth_root: Path) -> dict:
    return json.loads((synth_root / "training" / "synth" / f"{SYNTH_SEQ}.json").read_text())


def test_layout_is_kitti_tracking(synth_root: Path, seq: kitti.TrackingSequence) -> None:
    split = synth_root / "training"
    assert seq.num_frames == SYNTH_FRAMES
    assert seq.frames("velodyne") == list(range(SYNTH_FRAMES)) == seq.frames("image_02")
    assert seq.missing_frames() == {"velodyne": [], "image_02": []}
    assert len(kitti.read_oxts(split / "oxts" / f"{SYNTH_SEQ}.txt")) == SYNTH_FRAMES
    # Calibration in the original tracking key style, with KITTI's real values.
    text = (split / "calib" / f"{SYNTH_SEQ}.txt").read_text()
    assert "R_rect " in text and "Tr_velo_cam " in text and "Tr_imu_velo " in text and "R0_rect" not in text
    assert seq.calib.P2[0, 0] == pytest.approx(721.5377) and seq.calib.P2[1, 2] == pytest.approx(172.854)
    # Exact flow for every frame but the last, exact depth for every frame.
    assert sorted(p.stem for p in (split / "flow_02" / SYNTH_SEQ).glob("*.png")) == [
        f"{t:06d}" for t in range(SYNTH_FRAMES - 1)
    ]
    assert len(list((split / "depth_02" / SYNTH_SEQ).glob("*.png"))) == SYNTH_FRAMES
    assert seq.image(0).shape == (375, 1242, 3)


def test_oxts_round_trip_recovers_true_poses(seq: kitti.TrackingSequence, meta: dict) -> None:
    true = np.tile(np.eye(4), (SYNTH_FRAMES, 1, 1))
    true[:, :3, :] = np.asarray(meta["T_w_imu"]).reshape(-1, 3, 4)
    got = seq.T_w_imu
    assert np.max(np.linalg.norm(got[:, :3, 3] - true[:, :3, 3], axis=1)) < 0.01  # 1 cm
    rel = np.einsum("tji,tjk->tik", got[:, :3, :3], true[:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.max() < 0.01
    assert np.linalg.norm(true[-1, :3, 3]) > 0.0 or meta["ego_speed_mps"][0] == 0.0


def test_scan_looks_like_an_hdl64(seq: kitti.TrackingSequence) -> None:
    scan = seq.velodyne(0)
    pts = scan.points
    assert scan.n_dropped == 0
    assert 90_000 < len(pts) < 200_000
    assert pts.dtype == np.float32 and np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
    rng_m = np.linalg.norm(pts[:, :3], axis=1)
    assert rng_m.max() <= 120.5
    # The road lies 1.73 m below the sensor: the densest height bin is the ground.
    hist, edges = np.histogram(pts[:, 2], bins=np.arange(-3, 3, 0.05))
    ground_z = edges[np.argmax(hist)] + 0.025
    assert ground_z == pytest.approx(-1.73, abs=0.25)
    # 64 beams between +2 and -24.8 degrees: elevations cluster on the beam table.
    el = np.degrees(np.arcsin(pts[:, 2] / rng_m))
    beams = lidar_beams_deg()
    nearest = np.min(np.abs(el[:, None] - beams[None, :]), axis=1)
    assert np.median(nearest) < 0.05
    assert len(np.unique(np.argmin(np.abs(el[:, None] - beams[None, :]), axis=1))) == 64


def test_lidar_agrees_with_exact_depth(synth_root: Path, seq: kitti.TrackingSequence) -> None:
    calib = seq.calib
    pts = seq.velodyne(1).points
    uv, d = calib.project(calib.velo_to_cam(pts[:, :3]))
    ok = (d > 1.0) & (uv[:, 0] > 0) & (uv[:, 0] < 1241) & (uv[:, 1] > 0) & (uv[:, 1] < 374)
    depth = read_depth_png(synth_root / "training" / "depth_02" / SYNTH_SEQ / "000001.png")
    px = np.round(uv[ok]).astype(int)
    err = depth[px[:, 1], px[:, 0]] - d[ok]
    # Same surfaces: the LiDAR's 2 cm noise, pixel rounding at depth edges aside.
    assert np.median(np.abs(err)) < 0.05
    assert np.mean(np.abs(err) < 0.3) > 0.85


def test_exact_flow_is_ego_motion_on_static_background(synth_root: Path, seq: kitti.TrackingSequence) -> None:
    t = 1
    flow, valid = read_flow_png(synth_root / "training" / "flow_02" / SYNTH_SEQ / f"{t:06d}.png")
    depth = read_depth_png(synth_root / "training" / "depth_02" / SYNTH_SEQ / f"{t:06d}.png")
    labels = seq.labels.at_frame(t)
    static = valid & (depth > 0)
    for l, top, r, b in labels.bbox:  # every object (and DontCare region) out: only the static world remains
        static[int(top) : int(np.ceil(b)) + 1, int(l) : int(np.ceil(r)) + 1] = False
    v, u = np.nonzero(static)
    sel = np.random.default_rng(0).choice(len(u), 2000, replace=False)
    u, v = u[sel], v[sel]
    calib = seq.calib
    X_t = calib.backproject(np.stack([u, v], axis=1).astype(float), depth[v, u].astype(float))
    T_t1_t = np.linalg.inv(seq.T_t_tk(t, 1))  # camera t -> camera t+1
    X_t1 = X_t @ T_t1_t[:3, :3].T + T_t1_t[:3, 3]
    uv1, _ = calib.project(X_t1)
    predicted = uv1 - np.stack([u, v], axis=1)
    err = np.linalg.norm(predicted - flow[v, u], axis=1)
    # Depth is stored to 1/256 m and flow to 1/64 px; the poses went through OxTS and back.
    assert np.median(err) < 0.05
    assert np.percentile(err, 95) < 0.5


def test_exact_flow_warps_the_next_image_onto_this_one(seq: kitti.TrackingSequence, synth_root: Path) -> None:
    import cv2

    flow, valid = read_flow_png(synth_root / "training" / "flow_02" / SYNTH_SEQ / "000000.png")
    img0 = seq.image(0).astype(np.float32)
    img1 = seq.image(1).astype(np.float32)
    gy, gx = np.mgrid[0 : img0.shape[0], 0 : img0.shape[1]].astype(np.float32)
    warped = cv2.remap(img1, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR)
    err_flow = np.abs(warped - img0).mean(axis=2)[valid]
    err_none = np.abs(img1 - img0).mean(axis=2)[valid]
    assert np.median(err_flow) < 0.6 * np.median(err_none)


def test_labels_are_kitti_like(seq: kitti.TrackingSequence) -> None:
    labels = seq.labels
    assert set(np.unique(labels.type)) <= {"Car", "Van", "Truck", "Pedestrian", "Cyclist", "DontCare"}
    obj = labels.select(~labels.dontcare)
    assert len(obj) > 5 and "Car" in set(obj.type)
    assert np.all(obj.bbox[:, 0] >= 0) and np.all(obj.bbox[:, 2] <= 1241) and np.all(obj.bbox[:, 3] <= 374)
    assert np.all(obj.bbox[:, 2] > obj.bbox[:, 0]) and np.all(obj.dims_hwl > 0)
    assert set(np.unique(obj.truncated)) <= {0, 1, 2} and set(np.unique(obj.occluded)) <= {0, 1, 2}
    dc = labels.select(labels.dontcare)
    assert np.all(dc.track_id == -1) and np.all(dc.loc_cam == -1000)
    # A track keeps its size, as KITTI's annotations do.
    for tid in np.unique(obj.track_id):
        dims = obj.dims_hwl[obj.track_id == tid]
        assert np.ptp(dims, axis=0).max() < 1e-5
    # Visible, near objects hold LiDAR points.
    t = 0
    lab = obj.at_frame(t)
    near = (lab.occluded == 0) & (lab.loc_cam[:, 2] < 25)
    assert np.any(near)
    boxes_velo = boxes_cam_to_velo(lab.boxes_cam[near], seq.calib.T_velo_cam)
    inside = points_in_boxes_velo(seq.velodyne(t).points[:, :3], boxes_velo)
    assert np.all(inside.sum(axis=1) >= 10)


def test_scene_has_moving_and_parked_objects(meta: dict) -> None:
    agents = meta["agents"]
    kinds = {a["type"] for a in agents}
    assert {"Car", "Pedestrian"} <= kinds
    moving = [a for a in agents if max(a["speed_mps"]) > 0.5]
    parked = [a for a in agents if a["parked"]]
    assert len(moving) >= 3 and len(parked) >= 3
    assert all(max(a["speed_mps"]) == 0 for a in parked)


def test_rendering_is_deterministic() -> None:
    rig = Rig.kitti()
    lidar, camera = LidarLayout.hdl64(), CameraLayout.from_P2(rig.P2)
    a = render_frame(make_scene("0003", 3, 20, 5), 7, rig, lidar, camera, np.random.default_rng([5, 3, 7]))
    b = render_frame(make_scene("0003", 3, 20, 5), 7, rig, lidar, camera, np.random.default_rng([5, 3, 7]))
    assert np.array_equal(a.points_velo, b.points_velo) and np.array_equal(a.image, b.image)
    c = render_frame(make_scene("0003", 3, 20, 6), 7, rig, lidar, camera, np.random.default_rng([6, 3, 7]))
    assert not np.array_equal(a.image, c.image)


def test_complete_sequences_are_skipped_and_incomplete_ones_redone(tmp_path: Path) -> None:
    cfg = SynthConfig(frames=2, workers=1)
    assert generate(tmp_path, ["0001"], cfg, progress=False) == ["0001"]
    assert is_complete(tmp_path, "0001")
    assert generate(tmp_path, ["0001"], cfg, progress=False) == []
    # As if interrupted before the end: the summary not written yet, the folder of the frames' records there.
    (tmp_path / "training" / "synth" / "0001.json").unlink()
    (tmp_path / "training" / "synth" / ".partial" / "0001").mkdir(parents=True)
    assert generate(tmp_path, ["0001"], cfg, progress=False) == ["0001"]
    # With neither, the generator cannot tell the sequence its own: it keeps it.
    (tmp_path / "training" / "synth" / "0001.json").unlink()
    with pytest.raises(ValueError, match="sequence 0001 there was not written by sct-core synth"):
        generate(tmp_path, ["0001"], cfg, progress=False)


def test_a_sequence_of_another_format_is_refused_and_kept(tmp_path: Path) -> None:
    cfg = SynthConfig(frames=2, workers=1)
    generate(tmp_path, ["0001"], cfg, progress=False)
    summary = tmp_path / "training" / "synth" / "0001.json"
    meta = json.loads(summary.read_text())
    assert meta["format_version"] == FORMAT_VERSION
    summary.write_text(json.dumps({**meta, "format_version": FORMAT_VERSION - 1}))
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for call in (lambda: is_complete(tmp_path, "0001"), lambda: generate(tmp_path, ["0001"], cfg, progress=False)):
        with pytest.raises(ValueError, match=f"0001.json: written by synthetic-data format {FORMAT_VERSION - 1}"):
            call()
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    summary.write_text("{")
    with pytest.raises(ValueError, match="0001.json: unreadable sequence summary"):
        is_complete(tmp_path, "0001")


def test_the_streets_carry_kittis_class_mix() -> None:
    """Agent-frames whose centre lies in the TCR region and projects into the image, from the scenes' geometry.

    Real KITTI 0000-0009 has 0.92 / 0.05 / 0.04 vehicles / pedestrians / cyclists there
    (benchmarks/split_composition.py); format 1 of the generator had 0.66 / 0.31 / 0.03 in its labels. Format 3's
    three times longer training sequences with format 2's 1-3 cyclists per sequence had 0.018 cyclists here.
    """
    cfg, rig = SynthConfig(), Rig.kitti()
    counts = {"Vehicle": 0, "Pedestrian": 0, "Cyclist": 0}
    for i in range(12):
        seq = f"{i:04d}"
        scene = make_scene(seq, i, cfg.n_frames(seq), cfg.seed)
        T_cam_w = np.linalg.inv(rig.T_w_cam(scene.ego_ground))
        for agent in scene.agents:
            centre = np.stack([scene.agent_pose_world(agent, f)[:, 3] for f in range(scene.n_frames)])
            c = np.einsum("tij,tj->ti", T_cam_w, centre)[:, :3]  # bottom centre, cam frame
            u = (c @ rig.P2[:, :3].T + rig.P2[:, 3])[:, 0] / np.maximum(c[:, 2], 1e-6)
            seen = (np.abs(c[:, 0]) <= 16) & (c[:, 2] >= 2) & (c[:, 2] <= 34) & (u >= 0) & (u < IMAGE_W)
            kind = "Vehicle" if agent.type in ("Car", "Van", "Truck") else agent.type
            counts[kind] += int(seen.sum())
    share = {k: v / sum(counts.values()) for k, v in counts.items()}
    assert share["Vehicle"] >= 0.75 and 0.02 <= share["Pedestrian"] <= 0.15 and 0.02 <= share["Cyclist"] <= 0.10


def test_no_road_user_drives_into_the_ego_car() -> None:
    """Every agent's footprint, in every frame of 0000-0011, keeps off the ego car's body (KITTI's 4.8 x 1.8 m
    Passat about its IMU). A car placed on the ego (a lead convoy starting close) would sit around the sensors:
    format 2 before this check had one on the ego in 30 of 0011's 37 frames, with 21 k scan points within 3 m."""
    cfg = SynthConfig()
    body = np.array([(EGO_FRONT_M - EGO_REAR_M) / 2, 0.0, EGO_FRONT_M + EGO_REAR_M, 2 * EGO_HALF_WIDTH_M])
    for i in range(12):
        seq = f"{i:04d}"
        scene = make_scene(seq, i, cfg.n_frames(seq), cfg.seed)
        T = scene.ego_ground
        yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        centre = T[:, :2, 3] + body[0] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        ego = np.concatenate([centre, np.tile(body[2:], (len(T), 1)), yaw[:, None]], axis=1)  # (T, 5)
        for agent in scene.agents:
            rects = np.concatenate([agent.poses[:, :2], np.tile(agent.dims[:2], (len(T), 1)), agent.poses[:, 2:]], 1)
            overlap = bev_intersection_area_pairs(rects, ego)
            assert overlap.max() < 1e-6, (
                f"{seq}: {agent.type} {agent.id} overlaps the ego in {np.sum(overlap > 0)} frames"
            )


def test_sequence_lengths_follow_kitti() -> None:
    """0.3 of KITTI's lengths for the training split, 0.1 for the test split (format 3)."""
    cfg = SynthConfig()
    assert cfg.n_frames("0009") == round(KITTI_TRACKING_FRAMES["0009"] * 0.3) == 241
    assert cfg.n_frames("0010") == round(KITTI_TRACKING_FRAMES["0010"] * 0.1) == 29
    assert sum(cfg.n_frames(f"{i:04d}") for i in range(10)) == 1155
    assert cfg.n_frames("0011") + cfg.n_frames("0010") == 66
    assert cfg.n_frames("0000") >= cfg.min_frames
    assert cfg.n_frames("0007") > cfg.n_frames("0003")


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="--frames"):
        SynthConfig(frames=1).n_frames("0000")
    for bad in ("ten", "0011-0010", "0000-10000", "", " , ", "3-"):
        with pytest.raises(ValueError, match=r"^--seqs '.*': use e\.g\. 0000-0011"):
            seq_names(bad)
    assert seq_names("0000-0002,0010, 1") == ["0000", "0001", "0002", "0010"]


def test_synthetic_scans_look_like_real_kitti(seq: kitti.TrackingSequence, kitti_samples: Path) -> None:
    """BEV occupancy and image depth density of synthetic scans fall where the real HDL-64E scans do."""
    from sct_core.bev import encode_bev
    from sct_core.depth import sparse_depth

    def stats(points: np.ndarray, calib: kitti.Calib) -> tuple[float, float]:
        occupancy = float((encode_bev(points)[2] > 0).mean())
        density = float((sparse_depth(points[:, :3], calib.T_cam_velo, calib.P2, (1242, 375)) > 0).mean())
        return occupancy, density

    obj = kitti.KittiObject(kitti_samples / "object")
    real = np.array([stats(obj.velodyne(i).points, obj.calib(i)) for i in obj.frames()])
    synth = np.array([stats(seq.velodyne(t).points, seq.calib) for t in range(2)])
    lo, hi = real.min(axis=0), real.max(axis=0)
    assert np.all(synth >= 0.6 * lo) and np.all(synth <= 1.5 * hi), (real, synth)
