"""sct_core.boxfit with known geometry: PCA boxes, amodal completion, L-shape and motion yaw, consistent members."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sct_core.boxfit import (
    consistent_members,
    fit_amodal,
    fit_boxes,
    fit_to_boxes_cam,
    fit_to_boxes_velo,
    lshape_yaw,
    motion_yaw,
)

from .scenes import box_surface_points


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


def test_fitted_boxes_in_geometry_s_two_layouts() -> None:
    """(centre, (length, height, width), ry) -> boxes_cam x, y at the bottom face, z, h, w, l, ry; -> boxes_velo by
    an axis permutation (velo x = cam z, y = -cam x, z = -cam y), the yaw wrapped to [-pi/2, pi/2)."""
    centre, dims, ry = torch.tensor([[1.0, 2.0, 10.0]]), torch.tensor([[4.0, 1.5, 1.8]]), torch.tensor([0.0])
    cam = fit_to_boxes_cam(centre, dims, ry)
    np.testing.assert_allclose(cam[0].numpy(), [1.0, 2.75, 10.0, 1.5, 1.8, 4.0, 0.0])
    assert fit_to_boxes_cam(centre[None], dims[None], ry[None]).shape == (1, 1, 7)  # any leading shape
    T_velo_cam = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    velo = fit_to_boxes_velo(centre, dims, ry, T_velo_cam)
    np.testing.assert_allclose(velo[0].numpy(), [10.0, -1.0, -2.0, 4.0, 1.8, 1.5, -np.pi / 2], atol=1e-6)
