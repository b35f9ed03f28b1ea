"""The pseudo-GT stages with known geometry: cropping, tracking, box fitting, scoring, sampling, the frame call."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from sct_core.boxfit import consistent_members, fit_amodal, fit_boxes, lshape_yaw, motion_yaw
from sct_core.crop import crop_cylinders, crop_cylinders_bruteforce, nearest_cluster, point_clusters
from sct_core.depth import DepthLookup
from sct_core.pseudo_gt import (
    ANCHORS_CAM,
    PseudoGTConfig,
    Trace,
    boxes_fit_to_kitti,
    boxes_fit_to_velo,
    pgt_scores,
    pseudo_gt_frame,
    static_boxes,
)
from sct_core.sampling import _knn_bruteforce, knn_indices, robust_confidence, sample_pixels
from sct_core.score import score_boxes
from sct_core.track import track_points

ANCHORS = torch.tensor(ANCHORS_CAM)
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])


def box_surface_points(centre: np.ndarray, dims_lhw: np.ndarray, ry: float, n: int, rng: np.random.Generator):
    """(n, 3) points on the surface of a camera-frame box (centre, (length, height, width), KITTI ry)."""
    half = dims_lhw / 2
    local = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    local[np.arange(n), face] = sign * half[face]
    c, s = np.cos(ry), np.sin(ry)
    # local x runs along the length axis (cos ry, 0, -sin ry); local z along (sin ry, 0, cos ry)
    x = local[:, 0] * c + local[:, 2] * s
    z = -local[:, 0] * s + local[:, 2] * c
    return np.stack([x, local[:, 1], z], axis=1) + centre


def frame_targets(
    centres_velo: torch.Tensor, kappa: torch.Tensor, positions: torch.Tensor, T_cam_velo: torch.Tensor, cfg, **kw
):
    """pseudo_gt_frame on a scene whose points all kept their tracks: frame t's points (``points_t``, which the
    object-like test and the static boxes use by default) are ``positions[0]`` unless given."""
    kw.setdefault("points_t", positions[0])
    return pseudo_gt_frame(centres_velo, kappa, positions, T_cam_velo, cfg, **kw)


# ------------------------------------------------------------------------------------------------------ crop
def test_crop_grid_equals_bruteforce() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3000, 3, generator=g) * torch.tensor([20.0, 3.0, 30.0]) - torch.tensor([10.0, 1.5, 0.0])
    centres = torch.rand(40, 3, generator=g) * torch.tensor([20.0, 1.0, 30.0]) - torch.tensor([10.0, 0.5, 0.0])
    for cell in (0.3, 0.5, 2.0):
        fast = crop_cylinders(pts, centres, ANCHORS, cell_m=cell, max_pairs_per_chunk=5000)
        ref = crop_cylinders_bruteforce(pts, centres, ANCHORS)
        assert torch.equal(fast.set_id, ref.set_id) and torch.equal(fast.point, ref.point)
    assert ref.n_sets == 120 and len(ref.set_id) > 100


def test_crop_is_the_cylinder_of_equation_1() -> None:
    a = ANCHORS[2]  # vehicle: half height 0.815, radius ||(1.88, 4.58)|| / 2 = 2.4755
    r = float(torch.linalg.norm(a[[0, 2]]) / 2)
    pts = torch.tensor([[r - 1e-3, 0.0, 0.0], [r + 1e-3, 0.0, 0.0], [0.0, 0.8, 0.0], [0.0, 0.82, 0.0], [1.0, 0.0, 1.0]])
    crops = crop_cylinders(pts, torch.zeros(1, 3), a[None])
    assert crops.members(0).tolist() == [0, 2, 4]


# ---------------------------------------------------------------------------------------------------- boxfit
def _fit(points_k: list[np.ndarray]):
    pos = torch.tensor(np.stack(points_k), dtype=torch.float32)  # (K+1, M, 3)
    m = pos.shape[1]
    return fit_boxes(pos, torch.zeros(m, dtype=torch.long), torch.arange(m), 1, torch.zeros(1, 3))


@pytest.mark.parametrize("ry", [0.0, 0.4, -1.2, 1.5])
def test_box_fit_recovers_a_box(ry: float) -> None:
    rng = np.random.default_rng(1)
    centre, dims = np.array([2.0, 1.0, 15.0]), np.array([4.2, 1.5, 1.8])
    pts = box_surface_points(centre, dims, ry, 4000, rng)
    box = _fit([pts])
    np.testing.assert_allclose(box.centre[0, 0].numpy(), pts.mean(axis=0), atol=1e-4)
    np.testing.assert_allclose(box.dims[0, 0].numpy(), dims, atol=0.05)
    err = (box.ry[0, 0].item() - ry + np.pi / 2) % np.pi - np.pi / 2  # a box has no front
    assert abs(err) < 0.02


def test_box_fit_degenerate_sets_are_defined() -> None:
    pos = torch.tensor([[[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 5.0], [2.0, 0.0, 7.0]]])
    # set 0: empty, set 1: one point, set 2: two identical points, set 3: a line along (1, 0, 1)
    set_id = torch.tensor([1, 2, 2, 3, 3])
    point = torch.tensor([0, 0, 1, 2, 3])
    fallback = torch.tensor([[9.0, 9.0, 9.0]] * 4)
    box = fit_boxes(pos, set_id, point, 4, fallback)
    assert torch.isfinite(box.centre).all() and torch.isfinite(box.dims).all() and torch.isfinite(box.ry).all()
    assert box.centre[0, 0].tolist() == [9.0, 9.0, 9.0] and box.dims[0].abs().sum() == 0
    assert box.n_points.tolist() == [0, 1, 2, 2]
    assert box.dims[1].abs().sum() == 0 and box.dims[2].abs().sum() == 0
    assert box.ry[3, 0].item() == pytest.approx(-np.pi / 4, abs=1e-6)  # axis (1, 0, 1): ry = -45 degrees
    assert box.dims[3, 0, 0].item() == pytest.approx(np.sqrt(8), abs=1e-5)


def test_box_fit_3d_pca_agrees_for_long_objects() -> None:
    rng = np.random.default_rng(2)
    pts = torch.tensor(
        box_surface_points(np.array([0.0, 1.0, 10.0]), np.array([4.5, 1.5, 1.8]), 0.3, 3000, rng), dtype=torch.float32
    )[None]
    m = pts.shape[1]
    args = (pts, torch.zeros(m, dtype=torch.long), torch.arange(m), 1, torch.zeros(1, 3))
    assert fit_boxes(*args, pca="3d").ry.item() == pytest.approx(fit_boxes(*args, pca="ground").ry.item(), abs=0.02)


# ----------------------------------------------------------------------------------------------------- score
def test_scores_of_a_moving_rigid_set_and_a_static_one() -> None:
    rng = np.random.default_rng(3)
    car = box_surface_points(np.array([0.0, 1.0, 10.0]), np.array([4.2, 1.5, 1.8]), 0.0, 500, rng)
    wall = box_surface_points(np.array([6.0, 0.0, 10.0]), np.array([0.2, 3.0, 4.0]), 0.0, 500, rng)
    K = 3
    frames = [np.concatenate([car + [0.0, 0.0, 1.0 * k], wall]) for k in range(K + 1)]
    pos = torch.tensor(np.stack(frames), dtype=torch.float32)
    # pixel 0 x 3 anchors holds the car, pixel 1 x 3 anchors the wall (sets s * 3 + a)
    set_id = torch.cat([torch.full((500,), a) for a in range(3)] + [torch.full((500,), 3 + a) for a in range(3)])
    point = torch.cat([torch.arange(500)] * 3 + [torch.arange(500, 1000)] * 3)
    boxes = fit_boxes(pos, set_id, point, 6, torch.zeros(6, 3))
    sc = score_boxes(boxes, 3, ANCHORS.prod(dim=1))
    assert sc.moving[0].tolist() == pytest.approx([3.0] * 3, abs=1e-4)
    assert sc.inconsistency[0].tolist() == pytest.approx([0.0] * 3, abs=1e-4)
    assert sc.kappa[0].tolist() == pytest.approx([1.2] * 3, abs=1e-4)
    assert sc.positive.tolist() == [True, False] and sc.anchor.tolist() == [2, -1]  # the largest anchor wins
    assert sc.moving[1].abs().max() < 1e-4


def test_too_small_sets_are_not_candidates() -> None:
    pos = torch.tensor([[[0.0, 0.0, 10.0]], [[0.0, 0.0, 11.0]], [[0.0, 0.0, 12.0]], [[0.0, 0.0, 13.0]]])
    boxes = fit_boxes(pos, torch.tensor([0]), torch.tensor([0]), 1, torch.zeros(1, 3))
    sc = score_boxes(boxes, 1, torch.tensor([1.0]), min_points=5)
    assert not sc.positive[0] and sc.kappa[0, 0] == -torch.inf
    assert score_boxes(boxes, 1, torch.tensor([1.0]), min_points=1).positive[0]


# -------------------------------------------------------------------------------------------------- sampling
def test_sampling_draws_half_from_each_set() -> None:
    kappa = torch.cat([torch.full((100,), 0.5), torch.full((200,), 0.01)])
    s = sample_pixels(kappa, 60, 0.08, torch.Generator().manual_seed(0))
    assert s.index.numel() == 60 and int(s.high.sum()) == 30
    assert bool((kappa[s.index[s.high]] > 0.08).all()) and bool((kappa[s.index[~s.high]] <= 0.08).all())
    assert len(set(s.index.tolist())) == 60
    again = sample_pixels(kappa, 60, 0.08, torch.Generator().manual_seed(0))
    assert torch.equal(s.index, again.index)
    untrained = sample_pixels(torch.full((300,), 0.01), 60)  # nothing above tau: all 60 from the low set
    assert untrained.index.numel() == 60 and not untrained.high.any()


def test_robust_confidence_is_the_mean_over_the_8_nearest() -> None:
    # A 5 x 5 grid of unit spacing: the centre's 8 nearest are its 8 grid neighbours.
    yy, xx = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    centres = torch.stack([xx.ravel(), yy.ravel(), torch.zeros(25)], dim=1)
    kappa = torch.arange(25.0, requires_grad=True)
    r = robust_confidence(kappa, centres, torch.tensor([12]))
    assert r.item() == pytest.approx(12.0)  # mean of 6, 7, 8, 11, 12, 13, 16, 17, 18
    r.sum().backward()
    assert kappa.grad is not None and int((kappa.grad > 0).sum()) == 9


def test_grid_knn_is_exact() -> None:
    g = torch.Generator().manual_seed(1)
    c = torch.rand(6000, 3, generator=g) * torch.tensor([37.5, 36.0, 0.5])
    c[:200] = c[:200] * 0.01 + 5.0  # a pile-up of centres on one object
    fast = knn_indices(c, c, 8)
    ref = _knn_bruteforce(c, c, 9)
    d_fast = torch.linalg.norm(c[fast] - c[:, None], dim=-1).sort(dim=1).values
    d_ref = torch.linalg.norm(c[ref] - c[:, None], dim=-1).sort(dim=1).values
    torch.testing.assert_close(d_fast, d_ref, atol=0.0, rtol=0.0)


# ----------------------------------------------------------------------------------------------------- track
def test_tracking_a_static_wall_under_ego_motion() -> None:
    """A fronto-parallel wall 12 m ahead, the camera drives 1 m forward per frame: exact flow and depth give
    tracks that stay where the points are, once ego-motion is removed."""
    w, h = 1242, 375
    K = 2
    K_inv = np.linalg.inv(P2[:, :3])
    t_off = K_inv @ P2[:, 3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    flows, depths, Ts = [], [], []
    for k in range(K):
        dist = 12.0 - k  # wall distance from camera at frame k
        X = (pix @ K_inv.T) * (dist + t_off[2]) - t_off  # points of the wall seen at each pixel at frame k
        X_next = X - [0.0, 0.0, 1.0]
        uvw = X_next @ P2[:, :3].T + P2[:, 3]
        flow = (uvw[:, :2] / uvw[:, 2:3] - pix[:, :2]).reshape(h, w, 2).astype(np.float32)
        flows.append((flow, np.ones((h, w), bool)))
        depth = np.zeros((h, w), np.float32)
        depth[::3, ::2] = dist - 1.0 + t_off[2]  # sparse, LiDAR-like rows
        depths.append(DepthLookup.build(depth))
        T = np.eye(4)
        T[2, 3] = k + 1.0  # camera t+k+1 -> camera t
        Ts.append(T)
    pts = np.array([[0.5, 0.2, 12.0], [-2.0, -0.5, 12.0], [3.0, 1.0, 12.0]])
    pos, valid = track_points(pts, flows, depths, Ts, P2, max_match_px=4.0)
    assert valid.all()
    assert np.abs(pos[:, :, 2] - 12.0).max() < 1e-4
    assert np.abs(pos - pts[None]).max() < 0.05  # off by at most the distance to the nearest depth pixel
    # Nothing within 4 px: the track ends.
    empty = [DepthLookup.build(np.pad(np.ones((1, 1), np.float32) * 11, ((0, h - 1), (0, w - 1))))] * K
    _, valid2 = track_points(pts, flows, empty, Ts, P2, max_match_px=4.0)
    assert not valid2.any()
    # A nearer surface's depth pixels interleaved with the wall's: the nearest pixel is often the near one and
    # the step limit ends those tracks; matching by depth keeps every track on the wall.
    cluttered = []
    for k in range(K):
        depth = depths[k].depth.copy()
        depth[1::3, ::2] = 3.0  # rows of an occluder's edge, 1 px from the wall's rows
        cluttered.append(DepthLookup.build(depth))
    queries = np.array([[x, y, 12.0] for x in np.linspace(-3, 3, 7) for y in np.linspace(-1, 1, 5)])
    _, by_image = track_points(queries, flows, cluttered, Ts, P2, max_match_px=4.0, max_step_m=3.0)
    pos3, by_depth = track_points(queries, flows, cluttered, Ts, P2, max_match_px=4.0, match="depth")
    assert by_depth.all() and by_image.mean() < 0.9
    assert np.abs(pos3[:, :, 2] - 12.0).max() < 1e-4
    with pytest.raises(ValueError, match="match"):
        track_points(pts, flows, depths, Ts, P2, match="nearest")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------- pseudo-GT target box
LWH = torch.tensor([[0.45, 1.70, 0.27], [1.75, 1.90, 0.54], [4.58, 1.63, 1.88]])  # anchors as (l, h, w)


def test_motion_yaw_follows_the_displacement_modulo_a_half_turn() -> None:
    first = torch.zeros(4, 3)
    last = torch.tensor([[2.0, 0.3, 0.0], [0.0, 0.0, 3.0], [-1.0, 0.0, -1.0], [-1.0, 0.0, 1.0]])
    phi = motion_yaw(first, last)
    torch.testing.assert_close(phi, torch.tensor([0.0, np.pi / 2, np.pi / 4, -np.pi / 4]))


def _pairs(sizes: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    set_id = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    return set_id, torch.arange(int(sum(sizes)))


def test_amodal_box_of_a_car_seen_from_behind_grows_away_from_the_sensor() -> None:
    """The rear of a car 10 m ahead driving away (+z): a 1.8 m wide, 1.2 m tall plane of points. Its length is
    unseen, so it is the Car anchor's 4.58 m, behind the visible face; the measured width is kept."""
    rng = np.random.default_rng(0)
    rear = np.c_[rng.uniform(-0.9, 0.9, 400), rng.uniform(-0.5, 0.7, 400), rng.uniform(10.0, 10.05, 400)]
    set_id, point = _pairs([400])
    box = fit_amodal(torch.tensor(rear, dtype=torch.float32), set_id, point, 1, torch.tensor([np.pi / 2]), LWH)
    assert box.completed_by.tolist() == [2]
    length, height, width = box.dims[0].tolist()
    assert length == pytest.approx(4.58, abs=1e-4) and height == pytest.approx(1.63, abs=1e-4)
    assert width == pytest.approx(1.8, abs=0.01)
    x, y, z = box.centre[0].tolist()
    assert z == pytest.approx(10.0 + 4.58 / 2, abs=0.01)  # the near face stays at z = 10
    assert y == pytest.approx(-0.5 + 1.63 / 2, abs=0.01)  # the roof stays, the box grows downwards
    assert abs(x) < 0.01 and box.ry[0].item() == pytest.approx(-np.pi / 2)
    # The same face seen from the far side (sensor beyond it): the box grows towards -z instead.
    box = fit_amodal(
        torch.tensor(rear, dtype=torch.float32),
        set_id,
        point,
        1,
        torch.tensor([np.pi / 2]),
        LWH,
        torch.tensor([0.0, 0, 30]),
    )
    assert box.centre[0, 2].item() == pytest.approx(10.05 - 4.58 / 2, abs=0.01)


def test_amodal_box_stands_on_the_road_when_its_crop_holds_the_bottom() -> None:
    """The side of a 1.5 m tall car standing on the road (cam y = 1.7 at its bottom, the roof at 0.2), 10 m to the
    right; the ground removal left its points from 0.25 m above the road. A crop band that sits 0.9 m too low
    holds only the car's lower part: growing down from that part's top would give the band itself, 0.9 m low.
    With the band known, the bottom in it is put 0.2 m below the lowest point and the box grows up to the
    anchor's 1.63 m. A band cut at its lower bound keeps the old rule (the roof stays, the box grows down)."""
    rng = np.random.default_rng(4)
    side = np.c_[rng.uniform(10.0, 10.05, 2000), rng.uniform(0.2, 1.45, 2000), rng.uniform(8.0, 12.5, 2000)]
    car = LWH[2:3][None]
    phi = torch.tensor([np.pi / 2])
    for band_top, band_bottom, want_top, want_bottom in (
        (0.1 + 0.9, 1.73 + 0.9, 1.45 + 0.2 - 1.63, 1.45 + 0.2),  # band too low: on the road
        (0.1, 1.73, 1.45 + 0.2 - 1.63, 1.45 + 0.2),  # a band that holds all of it
        (-0.6, 1.0, 0.2, 0.2 + 1.63),  # band too high, cut at its lower bound: grows down from the roof
    ):
        keep = (side[:, 1] > band_top) & (side[:, 1] < band_bottom)
        pts = torch.tensor(side[keep], dtype=torch.float32)
        set_id, point = _pairs([int(keep.sum())])
        window = torch.tensor([[band_top, band_bottom]])
        box = fit_amodal(pts, set_id, point, 1, phi, car, window_y=window)
        top = box.centre[0, 1].item() - box.dims[0, 1].item() / 2
        bottom = box.centre[0, 1].item() + box.dims[0, 1].item() / 2
        assert (top, bottom) == pytest.approx((want_top, want_bottom), abs=0.02), (band_top, band_bottom)
        if band_top > 0.5:  # without the band the box is the band's part of the car grown down: 0.9 m low
            plain = fit_amodal(pts, set_id, point, 1, phi, car)
            assert plain.centre[0, 1].item() - plain.dims[0, 1].item() / 2 == pytest.approx(band_top, abs=0.02)


def test_amodal_keeps_seen_extents_and_leaves_sets_larger_than_every_anchor() -> None:
    rng = np.random.default_rng(1)
    # An L-shape: the side (3.9 m) and the rear (1.7 m) of a car are seen, so nothing horizontal is completed.
    side = np.c_[rng.uniform(-0.85, -0.8, 300), rng.uniform(-0.6, 0.8, 300), rng.uniform(10.0, 13.9, 300)]
    back = np.c_[rng.uniform(-0.85, 0.85, 200), rng.uniform(-0.6, 0.8, 200), rng.uniform(10.0, 10.05, 200)]
    # A 12 m wall: larger than every anchor.
    wall = np.c_[rng.uniform(-6.0, 6.0, 300), rng.uniform(-1.0, 1.0, 300), rng.uniform(20.0, 20.1, 300)]
    pts = torch.tensor(np.concatenate([side, back, wall]), dtype=torch.float32)
    set_id, point = _pairs([500, 300])
    box = fit_amodal(pts, set_id, point, 2, torch.tensor([np.pi / 2, 0.0]), LWH)
    assert box.completed_by.tolist() == [2, -1]
    torch.testing.assert_close(box.dims[0], torch.tensor([3.9, 1.63, 1.7]), atol=0.02, rtol=0)
    torch.testing.assert_close(box.dims[1], box.visible_dims[1])
    torch.testing.assert_close(box.centre[0], torch.tensor([0.0, -0.6 + 1.63 / 2, 11.95]), atol=0.02, rtol=0)


def test_amodal_per_set_anchors_complete_a_short_side_to_the_car() -> None:
    """1.5 m of a car's side, 10 m ahead, the rest occluded. Shared anchors complete it to the smallest that holds
    it, the Cyclist's, and keep the 1.5 m seen (over 0.6 of 1.75 m); a per-set Car anchor grows it to 4.58 m."""
    rng = np.random.default_rng(2)
    side = np.c_[rng.uniform(-0.03, 0.03, 300), rng.uniform(-0.6, 0.6, 300), rng.uniform(10.0, 11.5, 300)]
    pts = torch.tensor(side, dtype=torch.float32)
    set_id, point = _pairs([300])
    phi = torch.tensor([np.pi / 2])  # the length runs along +z
    shared = fit_amodal(pts, set_id, point, 1, phi, LWH)
    assert shared.completed_by.tolist() == [1]
    torch.testing.assert_close(shared.dims[0, [0, 2]], torch.tensor([1.5, 0.54]), atol=0.02, rtol=0)
    own = fit_amodal(pts, set_id, point, 1, phi, LWH[2:3][None])  # (S, 1, 3): this set's anchor only
    assert own.completed_by.tolist() == [0]
    torch.testing.assert_close(own.dims[0], LWH[2], atol=1e-4, rtol=0)
    assert own.centre[0, 2].item() == pytest.approx(10.0 + 4.58 / 2, abs=0.02)  # the near end stays at z = 10
    # A per-set anchor that cannot hold the set leaves it as measured.
    tiny = fit_amodal(pts, set_id, point, 1, phi, LWH[0:1][None])
    assert tiny.completed_by.tolist() == [-1]
    torch.testing.assert_close(tiny.dims[0], tiny.visible_dims[0])


def test_points_that_left_their_set_are_dropped() -> None:
    """Set 0: 20 points moving 1.5 m along +z and 3 tracks that slid 6 m onto the background; set 1: five of
    set 0's moving points with two points that moved 0.9 m and 1.2 m along x instead."""
    K = 3
    start = torch.zeros(25, 3)
    end = torch.zeros(25, 3)
    end[:20, 2] = 1.5
    end[20:23, 2] = 6.0
    end[23, 0], end[24, 0] = 0.9, 1.2
    positions = torch.stack([start + (end - start) * k / K for k in range(K + 1)])
    set_id = torch.tensor([0] * 23 + [1] * 2 + [1] * 5)
    point = torch.cat([torch.arange(25), torch.arange(5)])  # set 1 also holds 5 of set 0's points
    keep = consistent_members(positions, set_id, point, 2, 1.0)
    assert keep[:20].all() and not keep[20:23].any()
    # Set 1's first mean, (0.3, 0, 1.07), is nearer to its five z-movers (0.52 m) than to the two x-movers (1.23,
    # 1.40 m): those two are dropped, and the second round, about (0, 0, 1.5), keeps the five.
    assert keep[25:].all() and not keep[23:25].any()
    assert consistent_members(positions, set_id, point, 2, 100.0).all()


def test_amodal_empty_sets_and_no_anchors_give_the_plain_extents() -> None:
    pts = torch.tensor([[0.0, 0.0, 5.0], [1.0, 0.5, 5.0], [0.0, 0.0, 6.0]])
    set_id, point = torch.tensor([1, 1, 1]), torch.tensor([0, 1, 2])
    box = fit_amodal(pts, set_id, point, 2, torch.zeros(2), None)
    assert box.completed_by.tolist() == [-1, -1]
    torch.testing.assert_close(box.dims, torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.5, 1.0]]))
    torch.testing.assert_close(box.centre[1], torch.tensor([0.5, 0.25, 5.5]))
    assert torch.isfinite(box.centre).all()


# ---------------------------------------------------------------------------------------------- whole frame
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
    grown = PseudoGTConfig(K=K, amodal_min_seen=1.0)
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


def test_boxes_fit_to_velo_with_an_axis_permutation() -> None:
    T_velo_cam = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    b = boxes_fit_to_velo(
        torch.tensor([[1.0, 2.0, 10.0]]), torch.tensor([[4.0, 1.5, 1.8]]), torch.tensor([0.0]), T_velo_cam
    )
    np.testing.assert_allclose(b[0].numpy(), [10.0, -1.0, -2.0, 4.0, 1.8, 1.5, -np.pi / 2], atol=1e-6)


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
    cfg = PseudoGTConfig(K=K, anchor_hold=None)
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
    cfg0 = PseudoGTConfig(K=K, recentre=0, amodal_min_seen=0.6)
    first, _ = frame_targets(centre_velo, kappa, positions, T_cam_velo, cfg0, dense=True)
    cfg3 = PseudoGTConfig(K=K, recentre=3, amodal_min_seen=0.6)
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
    off = PseudoGTConfig(K=K, static_ignore=False)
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
    cfg = PseudoGTConfig(K=K, static_confident=0.3, static_box=False)
    for kappa, held in ((0.6, [True, False]), (0.1, [False, False])):
        target, _ = frame_targets(centres_velo, torch.full((2,), kappa), positions, T_cam_velo, cfg, dense=True)
        assert not target.positive.any()
        assert target.kappa.tolist() == [float(h) for h in held]
        # Held pixels are supervised (not ignored); below the threshold the parked car is left out as before.
        assert target.ignore.tolist() == [not held[0], False]


def rear_and_side_scene() -> tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two static cars at 15 m: one shows a 1.8 m face, the other a 4.2 m side. Returns K, the candidate points'
    positions (K+1, M, 3) in the camera frame, T_cam_velo (4, 4) and the two crop centres (2, 3) in velo."""
    rng = np.random.default_rng(7)
    K = 3
    rear = box_surface_points(np.array([3.0, 0.8, 15.0]), np.array([0.05, 1.4, 1.8]), 0.0, 400, rng)
    side = box_surface_points(np.array([-4.0, 0.8, 15.0]), np.array([4.2, 1.4, 0.05]), np.pi / 2, 400, rng)
    positions = torch.tensor(np.stack([np.concatenate([rear, side])] * (K + 1)), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centres_velo = torch.tensor([[3.0, 0.8, 15.5], [-4.0, 0.8, 15.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    return K, positions, T_cam_velo, centres_velo


def test_held_static_cars_get_boxes_from_frame_t_unless_they_show_one_short_face() -> None:
    """static_box: one car shows a 1.8 m face (its rear, or a side cut short: frame t alone cannot tell), the other
    a 4.2 m side; both are static and held. The side gets a box of its length from frame t, grown to the Car
    anchor's width away from the sensor; the short face gets none and stays held at 1."""
    K, positions, T_cam_velo, centres_velo = rear_and_side_scene()
    cfg = PseudoGTConfig(K=K, static_confident=0.3, static_box=True)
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
    without = PseudoGTConfig(K=K, static_confident=0.3, static_box=False)
    target, _ = frame_targets(centres_velo, torch.full((2,), 0.6), positions, T_cam_velo, without, dense=True)
    assert not target.positive.any() and target.kappa.tolist() == [1.0, 1.0] and not target.static.any()


def test_lshape_yaw_finds_the_edges_of_an_l_where_the_principal_axis_runs_between_them() -> None:
    """Two faces of a 4.4 x 1.8 m car turned 0.5 rad, seen from the corner between them: the principal axis of
    the L lies between the faces, the L-shape fit on an edge (phi or phi + pi/2)."""
    rng = np.random.default_rng(3)
    phi = 0.5
    e1, e2 = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    corner = np.array([2.0, 12.0])
    side = corner + rng.uniform(0, 4.4, (300, 1)) * e1 + rng.normal(0, 0.02, (300, 1)) * e2
    rear = corner + rng.uniform(0, 1.8, (150, 1)) * e2 + rng.normal(0, 0.02, (150, 1)) * e1
    xz = np.concatenate([side, rear])
    pts = np.stack([xz[:, 0], rng.uniform(0, 1.4, len(xz)), xz[:, 1]], axis=1)
    points = torch.tensor(pts, dtype=torch.float32)
    members = torch.arange(len(pts))
    got = lshape_yaw(points, torch.zeros_like(members), members, 1).item()
    assert got == pytest.approx(phi, abs=np.deg2rad(2))
    pca = -fit_boxes(points[None], torch.zeros_like(members), members, 1, torch.zeros(1, 3)).ry[0, 0].item()
    assert abs(pca - phi) > np.deg2rad(8)  # the principal axis is not an edge
    # An empty set gets 0; a second set's points do not move the first's edge.
    two = lshape_yaw(
        points,
        torch.cat([torch.zeros_like(members), torch.ones(1, dtype=torch.long)]),
        torch.cat([members, torch.tensor([0])]),
        3,
    )
    assert two[0].item() == pytest.approx(got) and two[2].item() == 0.0


# -------------------------------------------------------------------------------------------------- clusters
def test_point_clusters_split_at_gaps_and_keep_sparse_scan_lines_together() -> None:
    """Two cars 0.7 m apart fall into two clusters at 0.3 m voxels; scan lines 0.28 m apart (a car at 40 m) stay
    one; points the same distance apart as the voxel never split."""
    rng = np.random.default_rng(5)
    a = box_surface_points(np.array([0.0, 0.8, 10.0]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 2000, rng)
    b = box_surface_points(np.array([0.0, 0.8, 14.9]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 2000, rng)
    labels = point_clusters(torch.tensor(np.concatenate([a, b]), dtype=torch.float32), 0.3)
    assert len(set(labels[:2000].tolist())) == 1 and len(set(labels[2000:].tolist())) == 1
    assert labels[0] != labels[2000]
    rows = torch.stack(torch.meshgrid(torch.arange(0, 4, 0.05), torch.arange(0, 1.4, 0.28), indexing="ij"), -1)
    lines = torch.cat(
        [rows.reshape(-1, 2)[:, :1], rows.reshape(-1, 2)[:, 1:], torch.full((rows[..., 0].numel(), 1), 40.0)], 1
    )
    assert point_clusters(lines, 0.3).unique().numel() == 1
    assert point_clusters(torch.zeros(0, 3), 0.3).shape == (0,)
    with pytest.raises(ValueError, match="voxel_m"):
        point_clusters(lines, 0.0)


def test_nearest_cluster_drops_the_neighbour_a_crop_caught() -> None:
    """A car anchor's cylinder about the middle car of a parked row also holds the ends of the cars before and
    behind it; cut to the nearest cluster it holds exactly the middle car's points."""
    rng = np.random.default_rng(6)
    cars = [
        box_surface_points(np.array([-4.0, 0.8, z]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 1500, rng)
        for z in (10.0, 15.0, 20.0)
    ]
    pts = torch.tensor(np.concatenate(cars), dtype=torch.float32)
    centre = torch.tensor([[-4.0, 0.8, 15.0]])
    anchor = torch.tensor([ANCHORS_CAM[2]]) + torch.tensor([1.0, 0.0, 1.0])
    crops = crop_cylinders(pts, centre, anchor)
    assert (crops.point < 1500).any() and (crops.point >= 3000).any()  # both neighbours caught
    cut = nearest_cluster(crops, pts, centre, point_clusters(pts, 0.3))
    assert cut.point.tolist() == list(range(1500, 3000)) and cut.n_sets == crops.n_sets


def parked_row_scene(rng: np.random.Generator) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Three parked cars in a row at the kerb, sides to the sensor, 0.8 m apart; the crop is about the middle one
    at 15 m. Returns the points (M, 3) (camera frame; the middle car's are rows 1500-2999), T_cam_velo and the
    crop centre (1, 3) in velo."""
    cars = [
        box_surface_points(np.array([-4.0, 0.8, z]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 1500, rng)
        for z in (10.0, 15.0, 20.0)
    ]
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centre_velo = torch.tensor([[-4.0, 0.8, 15.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    return np.concatenate(cars), T_cam_velo, centre_velo


def test_clusters_let_a_car_parked_in_a_row_pass_the_object_like_test_and_get_its_box() -> None:
    """The object-like test's wider cylinder about the middle car of a row holds 6.3 m of cars, longer than any
    anchor, so without clusters the car is a plain negative (confidence target 0); with cluster_m it is held
    and boxed along its side, centred on it."""
    K = 3
    pts, T_cam_velo, centre_velo = parked_row_scene(np.random.default_rng(8))
    positions = torch.tensor(np.stack([pts] * (K + 1)), dtype=torch.float32)
    kappa = torch.tensor([0.6])
    plain = PseudoGTConfig(K=K, cluster_m=None)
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
        frame_targets(centre_velo, kappa, positions, T_cam_velo, PseudoGTConfig(K=K, cluster_m=0.0), dense=True)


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
    cfg = PseudoGTConfig(K=K)  # cluster_m=0.3: the default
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
    cfg = PseudoGTConfig(K=K)  # cluster_m=0.3, static_box: the defaults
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
    box, n_pts, _, sid, pid = static_boxes(fp, *args, cfg, point_clusters(fp, cfg.cluster_m))
    np.testing.assert_array_equal(held[sid.numpy()], a["static_member_row"])
    np.testing.assert_array_equal(pid.numpy(), a["static_member_point"])
    assert n_pts.tolist() == [1500]
    np.testing.assert_allclose(boxes_fit_to_kitti(box.centre, box.dims, box.ry).numpy(), a["pgt_boxes_cam"], atol=1e-5)
    first = static_boxes(fp, *args, dataclasses.replace(cfg, recentre=0), point_clusters(fp, cfg.cluster_m))
    assert 0 < first[1].item() < 1500
    # The stored member points alone give the same box.
    members = fp[a["static_member_point"]]
    box, *_ = static_boxes(members, *args, cfg)
    np.testing.assert_allclose(boxes_fit_to_kitti(box.centre, box.dims, box.ry).numpy(), a["pgt_boxes_cam"], atol=1e-4)
    # With only the tracked points as frame t's, the short face they show gets no box, but the crop it would be
    # fitted to is kept.
    _, trace = pseudo_gt_frame(centre_velo, kappa, positions, T_cam_velo, cfg, dense=True, points_t=positions[0])
    assert trace is not None and trace.arrays["short_face"].tolist() == [False, True]
    np.testing.assert_array_equal(trace.arrays["frame_points"], positions[0].numpy())
    assert len(trace.arrays["static_member_point"]) > 0 and set(trace.arrays["static_member_row"].tolist()) == {1}
    # No static box, or no held pixel: no members, and the arrays keep their dtype.
    for off in (dataclasses.replace(cfg, static_box=False), dataclasses.replace(cfg, static_confident=None)):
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
        cfg = PseudoGTConfig(K=K, anchor_hold=hold)
        target, trace = frame_targets(centre_velo, torch.tensor([0.5]), positions, T_cam_velo, cfg, dense=True)
        assert target.positive.tolist() == [True]
        return int(target.anchor[0]), float(trace.arrays["pgt_boxes_cam"][0, 5])

    cyclist = np.array([1.7, 1.6, 0.5])
    assert chosen(cyclist, None) == (2, pytest.approx(4.58, abs=0.02))
    assert chosen(cyclist, 0.9) == (1, pytest.approx(1.7, abs=0.02))
    car = np.array([4.2, 1.4, 1.8])
    assert chosen(car, 0.9)[0] == chosen(car, None)[0] == 2


@pytest.mark.parametrize("seed", range(5))
def test_segment_extremes_equal_a_loop_over_segments_and_zero_the_empty_ones(seed: int) -> None:
    from sct_core.boxfit import _segment_extreme

    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(0, 4, (9,), generator=g)
    values = torch.randn(int(lengths.sum()), 5, generator=g)
    for reduce, fn in (("max", torch.amax), ("min", torch.amin)):
        out = _segment_extreme(values, lengths, reduce)
        want = torch.stack([fn(v, 0) if len(v) else torch.zeros(5) for v in torch.split(values, lengths.tolist())])
        assert torch.equal(out, want), reduce


def test_stored_configs_naming_removed_settings_load_only_with_their_kept_value(tmp_path: Path) -> None:
    """A checkpoint's run config may name a setting this version removed: with the value it always has now it
    loads (the shipped checkpoint's config names all of them); with another it is an error naming the file and
    the setting, and ``--set`` of a removed setting names it as unknown."""
    from sct_core.pseudo_gt import REMOVED_SETTINGS
    from sct_core.pseudo_gt_job import load_model
    from sct_core.train import ExperimentConfig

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
    from sct_core.pseudo_gt import ANCHORS_CAM, crop_chosen

    g = torch.Generator().manual_seed(5)
    pts = torch.rand(4000, 3, generator=g) * torch.tensor([30.0, 2.0, 40.0]) - torch.tensor([15.0, 0.0, 0.0])
    centres = torch.rand(300, 3, generator=g) * torch.tensor([30.0, 2.0, 40.0]) - torch.tensor([15.0, 0.0, 0.0])
    anchors = torch.tensor(ANCHORS_CAM)
    row = torch.randint(0, 3, (300,), generator=g)
    full = crop_cylinders(pts, centres, anchors)
    own = (full.set_id % 3) == row[full.set_id // 3]
    sid, pid = crop_chosen(pts, centres, row, anchors)
    assert torch.equal(sid, full.set_id[own] // 3) and torch.equal(pid, full.point[own])
    assert sid.numel() > 1000 and torch.unique(sid).numel() > 200
    positions = torch.stack([pts + k * torch.tensor([0.5, 0.0, 0.2]) for k in range(4)])
    mean, n = set_means(positions, sid, pid, 300, [0, 3])
    boxes = fit_boxes(positions, sid, pid, 300, centres, "ground", "mean")
    has = n > 0
    assert torch.equal(n, boxes.n_points)
    assert torch.equal(mean[has][:, 0], boxes.centre[has][:, 0]) and torch.equal(
        mean[has][:, 1], boxes.centre[has][:, 3]
    )
