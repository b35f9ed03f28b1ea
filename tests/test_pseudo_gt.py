"""sct_core.pseudo_gt with known geometry: the frame call and its steps, static boxes, traces, the config."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import sct_core.pseudo_gt as pg
from sct_core.anchors import ANCHORS_CAM
from sct_core.boxfit import fit_boxes, fit_to_boxes_cam
from sct_core.crop import PointGrid, crop_cylinders, point_clusters
from sct_core.pseudo_gt import (
    CompletionConfig,
    PseudoGTConfig,
    RefitConfig,
    ScoreConfig,
    StaticConfig,
    Trace,
    pgt_scores,
    pseudo_gt_frame,
    static_boxes,
)

from .scenes import box_surface_points, parked_row_scene, rear_and_side_scene


def frame_targets(
    centres_velo: torch.Tensor, kappa: torch.Tensor, positions: torch.Tensor, T_cam_velo: torch.Tensor, cfg, **kw
):
    """pseudo_gt_frame on a scene whose points all kept their tracks: frame t's points (``points_t``, which the
    object-like test and the static boxes use by default) are ``positions[0]`` unless given."""
    kw.setdefault("points_t", positions[0])
    return pseudo_gt_frame(centres_velo, kappa, positions, T_cam_velo, cfg, **kw)


def test_pseudo_gt_frame_finds_the_moving_car(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    K = 3
    car = box_surface_points(np.array([1.0, 0.9, 12.0]), np.array([4.2, 1.5, 1.8]), 0.0, 800, rng)
    wall = box_surface_points(np.array([-6.0, 0.0, 14.0]), np.array([5.0, 3.0, 0.3]), 0.0, 800, rng)
    frames = [np.concatenate([car + [0.8 * k, 0.0, 0.0], wall]) for k in range(K + 1)]
    positions = torch.tensor(np.stack(frames), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    T_velo_cam = torch.linalg.inv(T_cam_velo)
    cam_centres = torch.tensor([[1.0, 0.9, 12.0], [-6.0, 0.0, 14.0], [10.0, 0.0, 30.0]])
    centres_velo = cam_centres @ T_velo_cam[:3, :3].T
    kappa = torch.tensor([0.5, 0.01, 0.01])
    target, trace = frame_targets(centres_velo, kappa, positions, T_cam_velo, PseudoGTConfig(K=K), dense=True)
    assert target.positive.tolist() == [True, False, False]
    assert target.anchor.tolist()[0] == 2 and target.kappa.tolist() == [1.0, 0.0, 0.0]
    # Every face of this car is sampled, so length and width are measured (the extents at the motion's yaw);
    # the height is completed to the Car anchor's 1.63 m, since a scan never sees the lowest part of an object.
    assert trace.arrays["completed_by"].tolist() == [2, -1, -1]
    assert trace.arrays["ignored"].tolist() == [False, False, False]  # a wall is larger than every anchor
    np.testing.assert_allclose(trace.arrays["pgt_boxes_cam"][0, 3:6], [1.63, 1.8, 4.2], atol=0.02)  # h, w, l
    np.testing.assert_allclose(target.dims_lwh[0].numpy(), [4.2, 1.8, 1.63], atol=0.02)
    # With amodal_min_seen = 1 every box is at least its anchor's size: the anchor's 4.58 x 1.88 m.
    grown = PseudoGTConfig(K=K, complete=CompletionConfig(min_seen=1.0))
    _, trace1 = frame_targets(centres_velo, kappa, positions, T_cam_velo, grown, dense=True)
    np.testing.assert_allclose(trace1.arrays["pgt_boxes_cam"][0, 3:6], [1.63, 1.88, 4.58], atol=0.02)
    assert abs(float(target.yaw_velo[0]) + np.pi / 2) < 0.03 or abs(float(target.yaw_velo[0]) - np.pi / 2) < 0.03
    assert trace.arrays["moving"][0, 2] == pytest.approx(2.4, abs=1e-3)
    # The trace survives a round trip, and a set can be re-assembled from it.
    trace.save(tmp_path / "000000.npz")
    back = Trace.load(tmp_path / "000000.npz")
    assert back.meta["mode"] == "dense" and back.meta["K"] == K
    sets = back.arrays["member_set"]
    members = back.arrays["member_point"][sets == 0 * 3 + 2]
    assert set(members.tolist()) == set(range(800))


def test_the_targets_are_ordinary_tensors_a_loss_saves_for_its_backward() -> None:
    """The steps after the draw run in inference mode; what they return must still enter an autograd graph."""
    rng = np.random.default_rng(4)
    car = box_surface_points(np.array([1.0, 0.9, 12.0]), np.array([4.2, 1.5, 1.8]), 0.0, 800, rng)
    positions = torch.tensor(np.stack([car + [0.8 * k, 0.0, 0.0] for k in range(4)]), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centres_velo = torch.tensor([[1.0, 0.9, 12.0], [10.0, 0.0, 30.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    kappa = torch.tensor([0.5, 0.01], requires_grad=True)
    target, _ = frame_targets(centres_velo, kappa, positions, T_cam_velo, PseudoGTConfig(), dense=True)
    fields = {f.name: getattr(target, f.name) for f in dataclasses.fields(target)}
    assert [name for name, t in fields.items() if t.is_inference()] == []
    assert target.positive.tolist() == [True, False]
    # Products save both factors for the backward: an inference tensor among them would raise here.
    loss = (target.kappa * target.kappa_robust_pred).sum() + (target.centre_velo * kappa[:, None]).sum()
    loss.backward()
    assert kappa.grad is not None and bool((kappa.grad != 0).all())


def test_gt_speeds_from_world_tracks_and_the_gt_of_each_frame() -> None:
    from types import SimpleNamespace

    from sct_core import kitti
    from sct_core.pseudo_gt_job import gt_by_frame, gt_speeds

    T_w_cam = np.repeat(np.eye(4)[None], 3, axis=0)
    T_w_cam[:, 2, 3] = [0.0, 0.5, 1.0]  # the ego camera drives 0.5 m per frame along its z
    # Track 7 holds still in the world (its camera z falls by 0.5 m per frame); track 8 drives 1 m per frame in
    # the camera of each frame, 1.5 m per frame in the world; track 9 has one row; a row of frame 5 has no pose.
    boxes = np.array(
        [[0, 1.5, 10.0, 1.5, 1.6, 4.0, 0.0], [0, 1.5, 9.5, 1.5, 1.6, 4.0, 0.0], [0, 1.5, 9.0, 1.5, 1.6, 4.0, 0.0]]
        + [[3, 1.5, 5.0, 1.5, 1.6, 4.0, 0.0], [3, 1.5, 6.0, 1.5, 1.6, 4.0, 0.0], [3, 1.5, 7.0, 1.5, 1.6, 4.0, 0.0]]
        + [[5, 1.5, 5.0, 1.7, 0.6, 0.8, 0.0], [5, 1.5, 5.0, 1.7, 0.6, 0.8, 0.0]]
    )
    labels = kitti.Labels.from_boxes_cam(
        np.array([0, 1, 2, 0, 1, 2, 1, 5]),
        boxes,
        ["Car"] * 6 + ["Pedestrian"] * 2,
        track_id=np.array([7, 7, 7, 8, 8, 8, 9, 8]),
    )
    speed = gt_speeds(SimpleNamespace(T_w_cam=T_w_cam), labels)
    np.testing.assert_allclose(speed[:3], 0.0, atol=1e-9)
    np.testing.assert_allclose(speed[3:6], 15.0)
    assert np.isnan(speed[6:]).all()
    # Per frame: frame 1 holds the still car, the moving car and the one-row pedestrian (speed unknown: static).
    dontcare = kitti.Labels.from_boxes_cam(np.array([1]), boxes[:1], ["DontCare"], track_id=np.array([-1]))
    seq = SimpleNamespace(T_w_cam=T_w_cam, labels=kitti.Labels.concat([labels, dontcare]), name="0000")
    frames = gt_by_frame(seq, [1, 4])
    one = frames[1]
    assert one.labels.track_id.tolist() == [7, 8, 9]  # DontCare left out
    assert one.moving.tolist() == [False, True, False] and one.mobile.all()
    assert frames[4].select(frames[4].mobile).labels.track_id.size == 0
    missing = SimpleNamespace(labels=None, name="0003", label_path=Path("/data/label_02/0003.txt"))
    with pytest.raises(FileNotFoundError, match="label_02/0003.txt"):
        gt_by_frame(missing, [0])


def _two_lanes(gap_z: float, K: int, rng: np.random.Generator) -> torch.Tensor:
    """(K+1, M, 3) two cars (4.2 x 1.5 x 1.8 m) side by side, gap_z apart (camera z), driving along +x alike."""
    a = box_surface_points(np.array([1.0, 0.9, 12.0]), np.array([4.2, 1.5, 1.8]), 0.0, 1500, rng)
    b = box_surface_points(np.array([1.0, 0.9, 12.0 + gap_z]), np.array([4.2, 1.5, 1.8]), 0.0, 1500, rng)
    scene = np.concatenate([a, b])
    return torch.tensor(np.stack([scene + [0.8 * k, 0.0, 0.0] for k in range(K + 1)]), dtype=torch.float32)


def test_a_crop_holding_two_cars_keeps_its_measured_box() -> None:
    """The Car cylinder (radius 2.47 m) about a car also holds the near side of the car in the next lane, 3 m
    away, and both move alike: the set is 3.3 m wide, more than any anchor holds, and its measured box is the
    target, not completed. Lanes 6 m apart: the crop holds one car, completed to the Car anchor's width."""
    K = 3
    positions = _two_lanes(3.0, K, np.random.default_rng(8))
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centre_velo = torch.tensor([[1.0, 0.9, 12.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    kappa = torch.tensor([0.5])
    keep, trace = frame_targets(centre_velo, kappa, positions, T_cam_velo, PseudoGTConfig(K=K), dense=True)
    assert keep.positive.tolist() == [True] and trace.arrays["completed_by"].tolist() == [-1]
    assert keep.dims_lwh[0, 1].item() > 1.88 * 1.25  # velo width: both cars' near sides
    apart = _two_lanes(6.0, K, np.random.default_rng(8))
    one, trace = frame_targets(centre_velo, kappa, apart, T_cam_velo, PseudoGTConfig(K=K), dense=True)
    assert one.positive.tolist() == [True] and trace.arrays["completed_by"].tolist() == [2]
    np.testing.assert_allclose(one.dims_lwh[0].numpy(), [4.2, 1.8, 1.63], atol=0.03)


def test_a_short_stretch_of_a_moving_car_is_completed_to_the_chosen_anchor() -> None:
    """1.5 m of a car's side moving along its length: with the paper's anchor rule (anchor_hold None) the Car crop
    is chosen (the largest anchor that passes) and the box completed to the Car anchor. With anchor_hold 0.9 (the
    default) the Cyclist crop, which holds the whole stretch, is chosen and completed: a 1.5 m box, the price of
    boxing cyclists as cyclists."""
    rng = np.random.default_rng(9)
    K = 3
    side = np.c_[rng.uniform(-0.6, 0.6, 400) * 1.25, rng.uniform(0.2, 1.2, 400), rng.uniform(11.97, 12.03, 400)]
    positions = torch.tensor(np.stack([side + [0.8 * k, 0.0, 0.0] for k in range(K + 1)]), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centre_velo = torch.tensor([[0.0, 0.7, 12.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    kappa = torch.tensor([0.5])
    cfg = PseudoGTConfig(K=K, score=ScoreConfig(anchor_hold=None))
    chosen, trace = frame_targets(centre_velo, kappa, positions, T_cam_velo, cfg, dense=True)
    assert chosen.positive.tolist() == [True] and chosen.anchor.tolist() == [2]
    assert trace.arrays["completed_by"].tolist() == [2]
    np.testing.assert_allclose(chosen.dims_lwh[0].numpy(), [4.58, 1.88, 1.63], atol=0.02)
    held, trace = frame_targets(centre_velo, kappa, positions, T_cam_velo, PseudoGTConfig(K=K), dense=True)
    assert held.anchor.tolist() == [1] and trace.arrays["completed_by"].tolist() == [1]
    np.testing.assert_allclose(held.dims_lwh[0, :2].numpy(), [1.5, 0.54], atol=0.02)


def test_recentred_crops_recover_a_car_the_first_crop_cut() -> None:
    """The crop centre sits 1.8 m ahead of the car's: the Car cylinder (radius 2.47 m) cuts the car's rear 1.4 m
    off, so the box of the first crop is 2.8 m long and 0.7 m off; re-cropping around each new box converges on
    the whole car."""
    rng = np.random.default_rng(5)
    K = 3
    car = box_surface_points(np.array([0.0, 0.9, 12.0]), np.array([4.2, 1.5, 1.8]), 0.0, 1500, rng)
    positions = torch.tensor(np.stack([car + [0.8 * k, 0.0, 0.0] for k in range(K + 1)]), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centre_velo = torch.tensor([[1.8, 0.9, 12.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    kappa = torch.tensor([0.5])
    # Extents seen at 60% of the anchor's are kept as measured, so that the lengths show what each crop held.
    cfg0 = PseudoGTConfig(K=K, complete=CompletionConfig(recentre=0, min_seen=0.6))
    first, _ = frame_targets(centre_velo, kappa, positions, T_cam_velo, cfg0, dense=True)
    cfg3 = PseudoGTConfig(K=K, complete=CompletionConfig(recentre=3, min_seen=0.6))
    final, _ = frame_targets(centre_velo, kappa, positions, T_cam_velo, cfg3, dense=True)
    assert first.positive.tolist() == final.positive.tolist() == [True]
    assert first.dims_lwh[0, 0].item() == pytest.approx(4.2 - 1.42, abs=0.1)
    # velo x = cam z, velo y = -cam x: the car's centre is (12, 0) in velo x-y.
    assert abs(first.centre_velo[0, 1].item() + 0.71) < 0.1
    assert final.dims_lwh[0, 0].item() == pytest.approx(4.2, abs=0.05)
    torch.testing.assert_close(final.centre_velo[0, :2], torch.tensor([12.0, 0.0]), atol=0.05, rtol=0)


def test_a_parked_car_is_left_out_of_the_confidence_loss_a_wall_and_a_pole_are_not() -> None:
    rng = np.random.default_rng(7)
    K = 3
    # Seen from behind (the sensor at the origin): a face as wide as the car, a few centimetres deep.
    parked = box_surface_points(np.array([3.0, 0.8, 15.0]), np.array([0.05, 1.4, 1.8]), 0.0, 400, rng)
    wall = box_surface_points(np.array([-7.0, -0.5, 14.0]), np.array([8.0, 4.0, 0.3]), np.pi / 2, 800, rng)
    pole = box_surface_points(np.array([-2.0, -1.5, 10.0]), np.array([0.2, 6.0, 0.2]), 0.0, 300, rng)
    litter = box_surface_points(np.array([6.0, 1.4, 8.0]), np.array([0.3, 0.2, 0.3]), 0.0, 40, rng)
    scene = np.concatenate([parked, wall, pole, litter])
    noise = [rng.normal(0.0, 0.3, scene.shape) * (k > 0) for k in range(K + 1)]  # parked tracks are noisy
    positions = torch.tensor(np.stack([scene + n for n in noise]), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    cam_centres = torch.tensor([[3.0, 0.8, 15.0], [-7.0, -0.5, 14.0], [-2.0, -1.5, 10.0], [6.0, 1.4, 8.0]])
    centres_velo = cam_centres @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    kappa = torch.full((4,), 0.01)
    target, trace = frame_targets(centres_velo, kappa, positions, T_cam_velo, PseudoGTConfig(K=K), dense=True)
    assert not target.positive.any()
    assert target.ignore.tolist() == [True, False, False, False]
    assert trace.arrays["ignored"].tolist() == [True, False, False, False]
    off = PseudoGTConfig(K=K, static=StaticConfig(ignore=False))
    target, _ = frame_targets(centres_velo, kappa, positions, T_cam_velo, off, dense=True)
    assert not target.ignore.any()


def test_a_parked_car_the_network_finds_keeps_a_confidence_target_of_one() -> None:
    """static_confident: an object-like static U- pixel above the threshold is pulled up, not left out."""
    rng = np.random.default_rng(7)
    K = 3
    parked = box_surface_points(np.array([3.0, 0.8, 15.0]), np.array([0.05, 1.4, 1.8]), 0.0, 400, rng)
    wall = box_surface_points(np.array([-7.0, -0.5, 14.0]), np.array([8.0, 4.0, 0.3]), np.pi / 2, 800, rng)
    positions = torch.tensor(np.stack([np.concatenate([parked, wall])] * (K + 1)), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centres_velo = torch.tensor([[3.0, 0.8, 15.0], [-7.0, -0.5, 14.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    cfg = PseudoGTConfig(K=K, static=StaticConfig(confident=0.3, box=False))
    for kappa, held in ((0.6, [True, False]), (0.1, [False, False])):
        target, _ = frame_targets(centres_velo, torch.full((2,), kappa), positions, T_cam_velo, cfg, dense=True)
        assert not target.positive.any()
        assert target.kappa.tolist() == [float(h) for h in held]
        # Held pixels are supervised (not ignored); below the threshold the parked car is left out as before.
        assert target.ignore.tolist() == [not held[0], False]


def test_held_static_cars_get_boxes_from_frame_t_unless_they_show_one_short_face() -> None:
    """static_box: one car shows a 1.8 m face (its rear, or a side cut short: frame t alone cannot tell), the other
    a 4.2 m side; both are static and held. The side gets a box of its length from frame t, grown to the Car
    anchor's width away from the sensor; the short face gets none and stays held at 1."""
    K, positions, T_cam_velo, centres_velo = rear_and_side_scene()
    cfg = PseudoGTConfig(K=K, static=StaticConfig(confident=0.3, box=True))
    target, trace = frame_targets(centres_velo, torch.full((2,), 0.6), positions, T_cam_velo, cfg, dense=True)
    assert target.positive.tolist() == [False, True] and target.static.tolist() == [False, True]
    assert target.anchor.tolist()[1] == 2
    assert target.kappa.tolist() == [1.0, 1.0] and trace.arrays["held"].tolist() == [True, True]
    assert trace.arrays["short_face"].tolist() == [True, False]
    # It passed no motion test: its kappa of equation 5 is not its score.
    assert pgt_scores(trace.arrays).tolist() == [0.0]
    box = trace.arrays["pgt_boxes_cam"][0]  # x, y, z, h, w, l, ry
    assert box[5] == pytest.approx(4.2, abs=0.02) and box[4] == pytest.approx(1.88, abs=0.02)
    # The side lies along z at x = -4: the box beside it, away from the sensor.
    assert box[2] == pytest.approx(15.0, abs=0.05) and abs(np.cos(box[6])) < 0.05
    assert box[0] == pytest.approx(-4.0 - 1.88 / 2, abs=0.05)
    without = PseudoGTConfig(K=K, static=StaticConfig(confident=0.3, box=False))
    target, _ = frame_targets(centres_velo, torch.full((2,), 0.6), positions, T_cam_velo, without, dense=True)
    assert not target.positive.any() and target.kappa.tolist() == [1.0, 1.0] and not target.static.any()


def test_clusters_let_a_car_parked_in_a_row_pass_the_object_like_test_and_get_its_box() -> None:
    """The object-like test's wider cylinder about the middle car of a row holds 6.3 m of cars, longer than any
    anchor, so without clusters the car is a plain negative (confidence target 0); with cluster_m it is held
    and boxed along its side, centred on it."""
    K = 3
    pts, T_cam_velo, centre_velo = parked_row_scene(np.random.default_rng(8))
    positions = torch.tensor(np.stack([pts] * (K + 1)), dtype=torch.float32)
    kappa = torch.tensor([0.6])
    plain = PseudoGTConfig(K=K, static=StaticConfig(cluster_m=None))
    target, _ = frame_targets(centre_velo, kappa, positions, T_cam_velo, plain, dense=True)
    assert target.positive.tolist() == [False] and target.kappa.tolist() == [0.0] and not target.ignore.any()
    clustered = PseudoGTConfig(K=K)  # cluster_m = 0.3, the default
    target, trace = frame_targets(centre_velo, kappa, positions, T_cam_velo, clustered, dense=True)
    assert trace.arrays["held"].tolist() == [True]
    assert target.positive.tolist() == [True] and target.static.tolist() == [True]
    box = trace.arrays["pgt_boxes_cam"][0]  # x, y, z, h, w, l, ry
    assert box[2] == pytest.approx(15.0, abs=0.1) and box[5] == pytest.approx(4.2, abs=0.05)
    assert abs(np.cos(box[6])) < 0.05  # along z, the row's direction
    with pytest.raises(ValueError, match="cluster_m"):
        frame_targets(
            centre_velo,
            kappa,
            positions,
            T_cam_velo,
            PseudoGTConfig(K=K, static=StaticConfig(cluster_m=0.0)),
            dense=True,
        )


def test_object_like_s_early_height_test_decides_as_the_fit_of_every_set(monkeypatch: pytest.MonkeyPatch) -> None:
    """Sets of a car's width and length whose heights run from far too short to far too tall for the car anchor, and
    some with too few points: the early test on the y extent rejects before the fit only sets that the full fit
    rejects too, and the sets at its bounds (heights within a few millimetres of margin x anchor and
    min_height x anchor) are decided by the fit, as when every set is fitted."""
    cfg = PseudoGTConfig()
    lwh = pg.fit_lhw(torch.tensor(ANCHORS_CAM))
    car = lwh[-1]  # length, height, width of the largest anchor
    g = torch.Generator().manual_seed(5)
    bounds = [float(cfg.static.min_height * car[1]), float(cfg.complete.margin * car[1])]
    heights = [0.2, 3.5, *[b + e for b in bounds for e in (-2e-3, -2e-4, 0.0, 2e-4, 2e-3)], 1.2, 1.5]
    sets, points = [], []
    for k, h in enumerate(heights):
        n = 3 if k == len(heights) - 1 else 60  # the last set has too few points
        p = torch.rand(n, 3, generator=g) * torch.stack([car[0] * 0.9, torch.tensor(1.0), car[2] * 0.9])
        p[:, 1] = torch.linspace(0.0, h, n)  # its y extent is h exactly at both ends
        points.append(p + torch.tensor([4.0 * k, 0.0, 20.0]))
        sets.append(torch.full((n,), k * 3 + 2))  # anchor row 2 (the car) of crop k
    pts = torch.cat(points)
    set_id, point = torch.cat(sets), torch.arange(pts.shape[0])
    n_sets = len(heights) * 3
    monkeypatch.setattr(pg, "_EARLY_TEST_FROM", 1)  # the early test at every size
    got = pg.object_like(pts, set_id, point, n_sets, lwh, cfg)
    monkeypatch.setattr(pg, "_EARLY_TEST_FROM", 1 << 40)
    assert torch.equal(pg.object_like(pts, set_id, point, n_sets, lwh, cfg), got)  # every set fitted
    # The decision of the fit of every set, without the early test.
    fit = fit_boxes(pts[None], set_id, point, n_sets, pts.new_zeros(n_sets, 3), cfg.fit.yaw_pca, "extent")
    d = fit.dims[:, 0]
    dims = torch.stack([d[:, [0, 2]].amax(1), d[:, 1], d[:, [0, 2]].amin(1)], dim=-1)
    a = lwh.repeat(len(heights), 1)
    want = (fit.n_points >= cfg.min_points) & (dims <= a * cfg.complete.margin).all(dim=1)
    want &= (dims[:, 0] >= cfg.static.min_side * a[:, 2]) & (dims[:, 1] >= cfg.static.min_height * a[:, 1])
    assert torch.equal(got, want)
    car_rows = got.view(-1, 3)[:, 2].tolist()
    assert car_rows[:2] == [False, False] and car_rows[-2:] == [True, False]  # too short, too tall; 1.2 m; 3 points
    # Each bound: 2 mm and 0.2 mm either side of it, and at it; within the early test's 1 mm slack the fit decides.
    assert car_rows[2:7] == [False, False, True, True, True] and car_rows[7:12] == [True, True, True, False, False]


def test_static_boxes_use_every_point_of_frame_t_a_parked_car_whose_tracks_were_mostly_lost() -> None:
    """Only a 1.5 m stretch of the middle car's side kept its tracks. A static box of the tracked points alone would
    see a face no longer than a width, which gets no box; from every point of frame t (``points_t``) the car is
    boxed whole."""
    K = 3
    pts, T_cam_velo, centre_velo = parked_row_scene(np.random.default_rng(9))
    middle = pts[1500:3000]
    kept = middle[np.abs(middle[:, 2] - 15.0) < 0.75]
    positions = torch.tensor(np.stack([kept] * (K + 1)), dtype=torch.float32)
    kappa = torch.tensor([0.6])
    cfg = PseudoGTConfig(K=K)  # static.cluster_m=0.3: the default
    tracked, trace = frame_targets(centre_velo, kappa, positions, T_cam_velo, cfg, dense=True)  # points_t: tracked
    assert trace.arrays["held"].tolist() == [True] and trace.arrays["short_face"].tolist() == [True]
    assert tracked.positive.tolist() == [False]
    every, trace = frame_targets(
        centre_velo, kappa, positions, T_cam_velo, cfg, dense=True, points_t=torch.tensor(pts, dtype=torch.float32)
    )
    assert every.positive.tolist() == [True] and every.static.tolist() == [True]
    assert trace.arrays["pgt_boxes_cam"][0, 5] == pytest.approx(4.2, abs=0.05)


def test_the_trace_keeps_the_points_and_the_final_crop_each_static_box_was_fitted_to(tmp_path: Path) -> None:
    """Only a 1.5 m stretch of the middle car of a parked row kept its tracks, and the pixel's centre is 1.5 m off
    the car's, so the first crop cuts it; a second pixel (row 0) crops nothing. The trace keeps every point of
    frame t the static box saw (``frame_points``) and the crop of its last recentring (``static_member_*``): row 1,
    the whole middle car, its neighbours cut off by the clusters. The box fitted to those points is the pseudo-GT
    box."""
    K = 3
    pts, T_cam_velo, _ = parked_row_scene(np.random.default_rng(9))
    centre_velo = torch.tensor([[10.0, 0.8, 30.0], [-4.0, 0.8, 16.5]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    middle = pts[1500:3000]
    positions = torch.tensor(np.stack([middle[np.abs(middle[:, 2] - 15.0) < 0.75]] * (K + 1)), dtype=torch.float32)
    cfg = PseudoGTConfig(K=K)  # static.cluster_m=0.3, static.box: the defaults
    points_t = torch.tensor(pts, dtype=torch.float32)
    kappa = torch.tensor([0.6, 0.6])
    target, trace = pseudo_gt_frame(centre_velo, kappa, positions, T_cam_velo, cfg, dense=True, points_t=points_t)
    assert trace is not None and trace.arrays["held"].tolist() == [False, True]
    assert target.static.tolist() == [False, True]
    trace.save(tmp_path / "000000.npz")
    a = Trace.load(tmp_path / "000000.npz").arrays
    assert a["frame_points"].dtype == np.float32 and a["static_member_point"].dtype == np.int32
    np.testing.assert_array_equal(a["frame_points"], pts.astype(np.float32))
    assert a["static_member_row"].dtype == np.int32 and a["static_member_row"].tolist() == [1] * 1500
    assert np.sort(a["static_member_point"]).tolist() == list(range(1500, 3000))  # the middle car, all of it
    # The call the pseudo-GT stage makes, on the stored arrays, crops exactly the stored members and gives the
    # stored box; the first crop alone held less of the car (so the members are the last recentring's).
    fp = torch.from_numpy(a["frame_points"])
    held = np.nonzero(a["held"])[0]
    args = (torch.from_numpy(a["centre_cam"][held]), torch.tensor([2]), torch.from_numpy(a["anchors_cam"]))
    box, n_pts, _, sid, pid = static_boxes(fp, *args, cfg, point_clusters(fp, cfg.static.cluster_m))
    np.testing.assert_array_equal(held[sid.numpy()], a["static_member_row"])
    np.testing.assert_array_equal(pid.numpy(), a["static_member_point"])
    assert n_pts.tolist() == [1500]
    np.testing.assert_allclose(fit_to_boxes_cam(box.centre, box.dims, box.ry).numpy(), a["pgt_boxes_cam"], atol=1e-5)
    first = static_boxes(
        fp,
        *args,
        dataclasses.replace(cfg, complete=CompletionConfig(recentre=0)),
        point_clusters(fp, cfg.static.cluster_m),
    )
    assert 0 < first[1].item() < 1500
    # The stored member points alone give the same box.
    members = fp[a["static_member_point"]]
    box, *_ = static_boxes(members, *args, cfg)
    np.testing.assert_allclose(fit_to_boxes_cam(box.centre, box.dims, box.ry).numpy(), a["pgt_boxes_cam"], atol=1e-4)
    # With only the tracked points as frame t's, the short face they show gets no box, but the crop it would be
    # fitted to is kept.
    _, trace = pseudo_gt_frame(centre_velo, kappa, positions, T_cam_velo, cfg, dense=True, points_t=positions[0])
    assert trace is not None and trace.arrays["short_face"].tolist() == [False, True]
    np.testing.assert_array_equal(trace.arrays["frame_points"], positions[0].numpy())
    assert len(trace.arrays["static_member_point"]) > 0 and set(trace.arrays["static_member_row"].tolist()) == {1}
    # No static box, or no held pixel: no members, and the arrays keep their dtype.
    for off in (
        dataclasses.replace(cfg, static=StaticConfig(box=False)),
        dataclasses.replace(cfg, static=StaticConfig(confident=None)),
    ):
        _, trace = pseudo_gt_frame(centre_velo, kappa, positions, T_cam_velo, off, dense=True, points_t=points_t)
        assert trace is not None and trace.arrays["frame_points"].shape == (len(pts), 3)
        for key in ("static_member_row", "static_member_point"):
            assert trace.arrays[key].shape == (0,) and trace.arrays[key].dtype == np.int32


def test_anchor_hold_boxes_a_moving_cyclist_as_a_cyclist_where_the_paper_picks_the_car_anchor() -> None:
    """A cyclist riding 0.8 m a frame: its Cyclist and Car crops hold the same points and both pass the score, so
    the paper's rule (the largest survivor) completes it to a 4.58 m Car box. anchor_hold picks the smallest
    survivor that holds as many points: the Cyclist anchor, and a box of the cyclist's own 1.7 m. A car keeps its
    Car anchor either way."""
    rng = np.random.default_rng(12)
    K = 3
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])

    def chosen(dims_lhw: np.ndarray, hold: float | None) -> tuple[int, float]:
        pts = box_surface_points(np.array([2.0, 0.8, 12.0]), dims_lhw, 0.0, 1500, rng)
        positions = torch.tensor(np.stack([pts + [0.8 * k, 0.0, 0.0] for k in range(K + 1)]), dtype=torch.float32)
        centre_velo = torch.tensor([[2.0, 0.8, 12.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
        cfg = PseudoGTConfig(K=K, score=ScoreConfig(anchor_hold=hold))
        target, trace = frame_targets(centre_velo, torch.tensor([0.5]), positions, T_cam_velo, cfg, dense=True)
        assert target.positive.tolist() == [True]
        return int(target.anchor[0]), float(trace.arrays["pgt_boxes_cam"][0, 5])

    cyclist = np.array([1.7, 1.6, 0.5])
    assert chosen(cyclist, None) == (2, pytest.approx(4.58, abs=0.02))
    assert chosen(cyclist, 0.9) == (1, pytest.approx(1.7, abs=0.02))
    car = np.array([4.2, 1.4, 1.8])
    assert chosen(car, 0.9)[0] == chosen(car, None)[0] == 2


def test_stored_configs_naming_removed_settings_load_only_with_their_kept_value(tmp_path: Path) -> None:
    """A checkpoint's run config may name a setting this version removed: with the value it always has now it
    loads (the shipped checkpoint's config names all of them); with another it is an error naming the file and
    the setting, and ``--set`` of a removed setting names it as unknown."""
    from sct_core.config import ExperimentConfig
    from sct_core.pseudo_gt import REMOVED_SETTINGS
    from sct_core.pseudo_gt_job import load_model

    asset = Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt"
    state = torch.load(asset, map_location="cpu", weights_only=True)
    assert set(REMOVED_SETTINGS) <= set(state["experiment"]["pgt"])  # stored before they were removed
    cfg = ExperimentConfig.from_json(state["experiment"], source=str(asset))
    assert cfg.pgt == PseudoGTConfig()
    changed = tmp_path / "old.pt"
    state["experiment"]["pgt"]["box_points"] = "all"
    torch.save(state, changed)
    with pytest.raises(ValueError, match=r"old\.pt: pgt\.box_points='all' is no longer supported"):
        load_model(changed, torch.device("cpu"))
    with pytest.raises(ValueError, match="has no setting 'low_draws'"):
        ExperimentConfig.tiny().with_overrides(["pgt.low_draws=near_points"])


def test_crop_of_each_centres_own_anchor_is_the_full_crop_kept_to_it() -> None:
    """crop_chosen gives exactly the pairs of crop_cylinders over every anchor restricted to each centre's own
    anchor, in the same order, and set_means exactly fit_boxes' centres of those sets at the frames asked for."""
    from sct_core.boxfit import set_means
    from sct_core.pseudo_gt import crop_chosen

    g = torch.Generator().manual_seed(5)
    pts = torch.rand(4000, 3, generator=g) * torch.tensor([30.0, 2.0, 40.0]) - torch.tensor([15.0, 0.0, 0.0])
    centres = torch.rand(300, 3, generator=g) * torch.tensor([30.0, 2.0, 40.0]) - torch.tensor([15.0, 0.0, 0.0])
    anchors = torch.tensor(ANCHORS_CAM)
    row = torch.randint(0, 3, (300,), generator=g)
    full = crop_cylinders(pts, centres, anchors)
    own = (full.set_id % 3) == row[full.set_id // 3]
    sid, pid = crop_chosen(pts, centres, row, anchors)
    assert torch.equal(sid, full.set_id[own] // 3) and torch.equal(pid, full.point[own])
    # Over a grid built once for the points: the same pairs.
    sid_g, pid_g = crop_chosen(pts, centres, row, anchors, PointGrid.build(pts))
    assert torch.equal(sid_g, sid) and torch.equal(pid_g, pid)
    assert sid.numel() > 1000 and torch.unique(sid).numel() > 200
    positions = torch.stack([pts + k * torch.tensor([0.5, 0.0, 0.2]) for k in range(4)])
    mean, n = set_means(positions, sid, pid, 300, [0, 3])
    boxes = fit_boxes(positions, sid, pid, 300, centres, "ground", "mean")
    has = n > 0
    assert torch.equal(n, boxes.n_points)
    assert torch.equal(mean[has][:, 0], boxes.centre[has][:, 0]) and torch.equal(
        mean[has][:, 1], boxes.centre[has][:, 3]
    )


def _draw(centres_cam: torch.Tensor, robust: float) -> pg._Draw:
    """A draw of the given crop centres (camera frame), each with robust confidence ``robust``."""
    n = centres_cam.shape[0]
    return pg._Draw(torch.arange(n), torch.ones(n, dtype=torch.bool), torch.full((n,), robust), centres_cam)


def test_static_pixels_step_leaves_out_or_holds_object_like_negatives_and_nothing_else() -> None:
    """The extension step alone: two static cars (a 1.8 m rear, a 4.2 m side) and a wall as long as a row of cars,
    all U-. The cars are object-like: left out of the confidence loss below static_confident, held above it; the
    wall is neither; a U+ pixel is never left out; static_ignore off leaves every pixel in."""
    rng = np.random.default_rng(7)
    K, positions, _, _ = rear_and_side_scene()
    wall = torch.tensor(
        box_surface_points(np.array([-7.0, -0.5, 30.0]), np.array([8.0, 4.0, 0.3]), np.pi / 2, 800, rng)
    )
    points = torch.cat([positions[0], wall.float()])
    centres = torch.tensor([[3.0, 0.8, 15.5], [-4.0, 0.8, 15.0], [-7.0, -0.5, 30.0]])
    cfg, anchors = PseudoGTConfig(K=K), torch.tensor(ANCHORS_CAM)
    labels = point_clusters(points, cfg.static.cluster_m)
    none = torch.zeros(3, dtype=torch.bool)
    ignore, held, like = pg.static_pixels_step(points, labels, _draw(centres, 0.1), none, anchors, cfg)
    assert like.any(dim=1).tolist() == [True, True, False] and bool(like[:2, 2].all())  # the Car anchor holds both
    assert ignore.tolist() == [True, True, False] and not held.any()
    ignore, held, _ = pg.static_pixels_step(points, labels, _draw(centres, 0.6), none, anchors, cfg)
    assert held.tolist() == [True, True, False] and not ignore.any()
    positive = torch.tensor([True, False, False])
    ignore, held, _ = pg.static_pixels_step(points, labels, _draw(centres, 0.1), positive, anchors, cfg)
    assert ignore.tolist() == [False, True, False]
    off = dataclasses.replace(cfg, static=StaticConfig(ignore=False))
    ignore, held, like = pg.static_pixels_step(points, labels, _draw(centres, 0.6), none, anchors, off)
    assert not ignore.any() and not held.any() and not like.any()


def test_refit_step_turns_a_rear_seen_car_along_its_motion_and_completes_it_to_the_car_anchor() -> None:
    """The extension step alone: a car driving away, seen from behind (its 1.8 m rear), moving 0.8 m a frame along
    camera z. The paper's fit (principal axis of the rear) runs across the car; the refit takes the yaw of the
    motion and grows the 0.05 m deep rear to the Car anchor's length away from the sensor, keeping the width it
    saw (1.8 m, more than 0.6 of the anchor's). With both extensions off the target is the paper's box of frame t."""
    rng = np.random.default_rng(4)
    K = 3
    rear = box_surface_points(np.array([0.5, 0.9, 12.0]), np.array([0.05, 1.4, 1.8]), np.pi / 2, 500, rng)
    positions = torch.tensor(np.stack([rear + [0.0, 0.0, 0.8 * k] for k in range(K + 1)]), dtype=torch.float32)
    centres = torch.tensor([[0.5, 0.9, 13.5]])
    cfg, anchors = PseudoGTConfig(K=K), torch.tensor(ANCHORS_CAM)
    draw = _draw(centres, 0.5)
    tracked = pg.crop_and_track_step(positions, centres, anchors, cfg)
    scores = pg.score_step(tracked, anchors, cfg)
    assert scores.positive.tolist() == [True] and scores.anchor.tolist() == [2]
    centre, dims, ry, completed_by = pg.refit_step(positions, draw, tracked, scores, anchors, cfg)
    assert completed_by.tolist() == [2]
    assert dims[0, 0].item() == pytest.approx(4.58, abs=0.02) and dims[0, 2].item() == pytest.approx(1.8, abs=0.02)
    assert abs(np.cos(ry[0].item())) < 0.05  # KITTI ry: length along (cos ry, -sin ry) in (x, z), here along z
    rear_z = float(positions[0, :, 2].min())
    assert centre[0, 2].item() == pytest.approx(rear_z + 4.58 / 2, abs=0.05)  # grown away from the sensor
    paper = dataclasses.replace(cfg, refit=RefitConfig(target_yaw="pca", amodal=False))
    centre, dims, ry, completed_by = pg.refit_step(positions, draw, tracked, scores, anchors, paper)
    row = 2  # set 0 * A + chosen anchor
    assert completed_by.tolist() == [-1] and torch.equal(dims[0], tracked.boxes.dims[row, 0])


def test_static_targets_step_boxes_held_pixels_from_frame_t_unless_one_short_face() -> None:
    """The extension step alone, on the held rear and side of rear_and_side_scene: the side becomes U+ with a
    static box of its length and the Car anchor; the rear, one short face, stays held with no box."""
    K, positions, T_cam_velo, centres_velo = rear_and_side_scene()
    centres = centres_velo @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
    cfg, anchors = PseudoGTConfig(K=K), torch.tensor(ANCHORS_CAM)
    points = positions[0]
    labels = point_clusters(points, cfg.static.cluster_m)
    draw = _draw(centres, 0.6)
    none = torch.zeros(2, dtype=torch.bool)
    _, held, like = pg.static_pixels_step(points, labels, draw, none, anchors, cfg)
    empty = torch.zeros(0, dtype=torch.long)
    targets = pg._Targets(
        positive=none.clone(),
        ignore=none.clone(),
        held=held,
        anchor=torch.full((2,), -1),
        centre=torch.zeros(2, 3),
        dims=torch.zeros(2, 3),
        ry=torch.zeros(2),
        completed_by=torch.full((2,), -1),
        static=none.clone(),
        short_face=none.clone(),
        static_row=empty,
        static_point=empty,
    )
    pg.static_targets_step(points, labels, draw, targets, like, anchors, cfg)
    assert targets.positive.tolist() == [False, True] and targets.static.tolist() == [False, True]
    assert targets.short_face.tolist() == [True, False] and targets.anchor.tolist() == [-1, 2]
    assert targets.dims[1, 0].item() == pytest.approx(4.2, abs=0.02) and targets.completed_by.tolist() == [-1, 2]
    assert set(targets.static_row.tolist()) == {0, 1}  # both crops kept, the skipped one's too


def test_static_boxes_of_rows_sharing_a_centre_are_those_of_one_row_alone() -> None:
    """Each recentring crops once per distinct centre and anchor: three rows on one car's crop centre (two equal,
    one 1 m off the car's middle, so it moves before it settles) and a row on the neighbouring car get the boxes and
    members that each gets cropped on its own."""
    pts, _, _ = parked_row_scene(np.random.default_rng(9))
    fp = torch.tensor(pts, dtype=torch.float32)
    cfg = PseudoGTConfig()
    labels = point_clusters(fp, cfg.static.cluster_m)
    anchors = cfg.anchors()
    centres = torch.tensor([[-4.0, 0.8, 15.0], [-4.0, 0.8, 15.0], [-4.0, 0.8, 16.0], [-4.0, 0.8, 9.0]])
    rows = torch.tensor([2, 2, 2, 2])
    box, n_pts, short, sid, pid = static_boxes(fp, centres, rows, anchors, cfg, labels)
    for r in range(4):
        one, n_one, short_one, _, pid_one = static_boxes(fp, centres[r : r + 1], rows[:1], anchors, cfg, labels)
        for k in ("centre", "dims", "ry", "visible_dims", "completed_by"):
            assert torch.equal(getattr(box, k)[r], getattr(one, k)[0]), k
        assert n_pts[r] == n_one[0] and short[r] == short_one[0] and n_one[0] > 0
        assert torch.equal(pid[sid == r], pid_one)
    assert torch.equal(box.centre[0], box.centre[1]) and not torch.equal(box.centre[0], box.centre[3])


def test_an_older_trace_s_fitted_boxes_load_as_boxes_cam(tmp_path: Path) -> None:
    """A trace holding the fit's own form (box_centre, box_dims (length, height, width), box_ry) loads with box_cam
    in geometry's boxes_cam layout (bottom-face centre, h, w, l) and without the old keys."""
    centre = np.array([[[[1.0, 1.2, 10.0], [1.5, 1.2, 11.0]]]], np.float32)  # (P=1, A=1, K+1=2, 3)
    dims = np.array([[[[4.0, 1.6, 1.8], [4.2, 1.5, 1.7]]]], np.float32)
    ry = np.array([[[0.3, -0.2]]], np.float32)
    Trace({"box_centre": centre, "box_dims": dims, "box_ry": ry}, {"frame": 0}).save(tmp_path / "old.npz")
    arrays = Trace.load(tmp_path / "old.npz").arrays
    assert set(arrays) == {"box_cam"} and arrays["box_cam"].dtype == np.float32
    expected = [[1.0, 1.2 + 0.8, 10.0, 1.6, 1.8, 4.0, 0.3], [1.5, 1.2 + 0.75, 11.0, 1.5, 1.7, 4.2, -0.2]]
    np.testing.assert_allclose(arrays["box_cam"][0, 0], expected, rtol=1e-6)
