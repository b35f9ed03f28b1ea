"""Tests of sct_core.bev: the grid convention, the three channels, the edges, and real KITTI scans."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core.bev import (
    DEFAULT_BEV_CONFIG,
    BevConfig,
    bev_pixel_to_velo,
    encode_bev,
    pillar_centres,
    points_to_pixels,
    velo_to_bev_pixel,
)

CFG = DEFAULT_BEV_CONFIG
DX = 37.5 / 608
DY = 36.0 / 608
KITTI_VELODYNE = Path(__file__).resolve().parents[2] / "shared/data/kitti_samples/object/training/velodyne"


def _pts(*rows: tuple[float, float, float, float]) -> np.ndarray:
    return np.array(rows, np.float32).reshape(-1, 4)


def _reference_bev(points: np.ndarray, cfg: BevConfig = CFG) -> np.ndarray:
    """Slow, obviously-correct encoder: a Python loop over the points (float64 throughout)."""
    h, w = cfg.size
    out = np.zeros((3, h, w), np.float32)
    top = {}
    count = {}
    rows, cols, inside = points_to_pixels(points, cfg)
    for k in np.flatnonzero(inside):
        key = (rows[k], cols[k])
        z, i = float(points[k, 2]), float(np.clip(points[k, 3], 0, 1))
        count[key] = count.get(key, 0) + 1
        if key not in top or (z, i) > top[key]:
            top[key] = (z, i)
    z0, z1 = cfg.z_range_m
    for (r, c), (z, i) in top.items():
        out[0, r, c] = np.clip((z - z0) / (z1 - z0), 0, 1)
        out[1, r, c] = i
        out[2, r, c] = min(1.0, math.log(count[(r, c)] + 1) / math.log(cfg.density_norm))
    return out


def _random_points(rng: np.random.Generator, n: int, margin: float = 2.0) -> np.ndarray:
    """Points in and around the volume; z quantised to 1 cm so several points often tie in height."""
    x = rng.uniform(2.5 - margin, 40 + margin, n)
    y = rng.uniform(-18 - margin, 18 + margin, n)
    z = np.round(rng.uniform(-2.73 - 0.5, 1.27 + 0.5, n), 2)
    i = rng.uniform(-0.1, 1.1, n)
    return np.column_stack([x, y, z, i]).astype(np.float32)


# ------------------------------------------------------------------------------------------------- config


def test_config_defaults_and_derived_sizes():
    assert CFG.size == (608, 608) and CFG.stride == 4 and CFG.density_norm == 64
    assert CFG.pixel_size_x_m == pytest.approx(DX)
    assert CFG.pixel_size_y_m == pytest.approx(DY)
    assert CFG.output_size == (152, 152)
    assert CFG.z_mid_m == pytest.approx(-0.73)


@pytest.mark.parametrize(
    "kwargs",
    [{"x_range_m": (40.0, 2.5)}, {"size": (608, 0)}, {"stride": 5}, {"density_norm": 1}, {"z_range_m": (1, 1)}],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        BevConfig(**kwargs)


def test_config_is_frozen():
    with pytest.raises(AttributeError):
        CFG.stride = 2  # type: ignore[misc]


# ------------------------------------------------------------------------------------------- known values


def test_single_point_lands_in_the_convention_pixel_with_its_values():
    points = _pts((10.0, 0.0, 0.0, 0.5))
    bev = encode_bev(points)
    assert bev.shape == (3, 608, 608) and bev.dtype == np.float32
    row, col = math.floor((40 - 10) / DX), math.floor((18 - 0) / DY)
    assert (row, col) == (486, 304)
    # the pixel's footprint contains the point
    assert 40 - (row + 1) * DX <= 10.0 < 40 - row * DX
    assert 18 - (col + 1) * DY <= 0.0 <= 18 - col * DY
    assert bev[0, row, col] == pytest.approx((0 + 2.73) / 4, abs=1e-6)
    assert bev[1, row, col] == pytest.approx(0.5, abs=1e-7)
    assert bev[2, row, col] == pytest.approx(math.log(2) / math.log(64), abs=1e-6)
    assert np.count_nonzero(bev.any(axis=0)) == 1
    rows, cols, inside = points_to_pixels(points)
    assert (rows[0], cols[0], inside[0]) == (row, col, True)


def test_two_points_in_one_pillar_keep_the_higher_ones_height_and_intensity():
    low, high = (10.0, 0.01, -1.0, 0.9), (10.01, 0.02, 0.5, 0.2)
    for points in (_pts(low, high), _pts(high, low)):
        bev = encode_bev(points)
        r, c = 486, 303
        assert bev[0, r, c] == pytest.approx((0.5 + 2.73) / 4, abs=1e-6)
        assert bev[1, r, c] == pytest.approx(0.2, abs=1e-7)
        assert bev[2, r, c] == pytest.approx(math.log(3) / math.log(64), abs=1e-6)
        assert np.count_nonzero(bev[2]) == 1


def test_height_is_exact_to_well_below_a_millimetre():
    z = np.array([-2.7, -1.7345, -0.0001, 0.123456, 1.2699], np.float32)
    points = np.column_stack([np.full(5, 20.0), np.linspace(-10, 10, 5), z, np.full(5, 0.3)]).astype(np.float32)
    bev = encode_bev(points)
    rows, cols, _ = points_to_pixels(points)
    np.testing.assert_allclose(bev[0, rows, cols] * 4 - 2.73, z, atol=1e-6)


def test_equally_high_points_take_the_brightest_intensity():
    bev = encode_bev(_pts((20.0, 1.0, -1.0, 0.3), (20.0, 1.0, -1.0, 0.7), (20.0, 1.0, -1.0, 0.1)))
    rows, cols, _ = points_to_pixels(_pts((20.0, 1.0, -1.0, 0.0)))
    assert bev[1, rows[0], cols[0]] == pytest.approx(0.7)


def test_density_saturates_at_density_norm_minus_one_points():
    one = (30.0, -5.0, -1.0, 0.5)
    rows, cols, _ = points_to_pixels(_pts(one))
    for n, expected in [(1, math.log(2) / math.log(64)), (62, math.log(63) / math.log(64)), (63, 1.0), (500, 1.0)]:
        bev = encode_bev(_pts(*[one] * n))
        assert bev[2, rows[0], cols[0]] == pytest.approx(expected, abs=1e-6), n


def test_intensity_is_clipped_to_unit_range_and_nan_counts_as_zero():
    points = _pts((20.0, -3.0, 0.0, 7.0), (20.0, 3.0, 0.0, -1.0), (30.0, 0.5, 0.0, np.nan))
    bev = encode_bev(points)
    rows, cols, _ = points_to_pixels(points)
    np.testing.assert_array_equal(bev[1, rows, cols], [1.0, 0.0, 0.0])
    assert np.all(bev[2, rows, cols] > 0)


@pytest.mark.parametrize(
    "point",
    [
        (2.49, 0.0, 0.0),
        (40.01, 0.0, 0.0),
        (10.0, 18.01, 0.0),
        (10.0, -18.01, 0.0),
        (10.0, 0.0, -2.74),
        (10.0, 0.0, 1.28),
        (-10.0, 0.0, 0.0),
        (np.nan, 0.0, 0.0),
        (10.0, np.inf, 0.0),
    ],
)
def test_points_outside_any_range_are_ignored(point):
    points = _pts((*point, 0.5))
    assert not encode_bev(points).any()
    rows, cols, inside = points_to_pixels(points)
    assert (rows[0], cols[0], inside[0]) == (-1, -1, False)


@pytest.mark.parametrize(
    ("point", "row", "col", "height"),
    [
        # far edge x = 40 is row 0; the left edge y = +18 is column 0
        ((40.0, 18.0, 0.0), 0, 0, 2.73 / 4),
        # the closed near edge x = 2.5 and right edge y = -18 fall one past the grid: put in the last row/col
        ((2.5, -18.0, 0.0), 607, 607, 2.73 / 4),
        # z bounds are inclusive (compared in float32): bottom -> height 0, top -> height 1
        ((20.0, 0.01, -2.73), 324, 303, 0.0),
        ((20.0, 0.01, 1.27), 324, 303, 1.0),
    ],
)
def test_edges_of_the_volume_are_closed(point, row, col, height):
    points = _pts((*point, 0.5))
    rows, cols, inside = points_to_pixels(points)
    assert (rows[0], cols[0], inside[0]) == (row, col, True)
    bev = encode_bev(points)
    assert bev[0, row, col] == pytest.approx(height, abs=1e-6)
    assert bev[2, row, col] > 0


def test_float64_points_are_accepted_and_agree_with_float32():
    rng = np.random.default_rng(3)
    points = _random_points(rng, 2000)
    # bounds are compared in the points' dtype: float32(-2.73) is inside as float32 but, being below the
    # float64 -2.73, outside as float64; keep such points out of the comparison
    on_bound = np.isin(points[:, 2], np.float32([-2.73, 1.27]))
    points = points[~on_bound]
    np.testing.assert_array_equal(encode_bev(points.astype(np.float64)), encode_bev(points))
    assert not encode_bev(_pts((10.0, 0.0, -2.73, 0.5)).astype(np.float64)).any()


def test_empty_and_bad_inputs():
    assert not encode_bev(np.zeros((0, 4), np.float32)).any()
    with pytest.raises(ValueError, match="N, >=4"):
        encode_bev(np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="N, >=3"):
        points_to_pixels(np.zeros(5))


def test_non_default_grid():
    cfg = BevConfig(x_range_m=(0.0, 10.0), y_range_m=(-5.0, 5.0), z_range_m=(-2.0, 2.0), size=(20, 10), stride=2)
    points = _pts((9.9, 4.9, 0.0, 0.4), (0.1, -4.9, 2.0, 0.6))
    bev = encode_bev(points, cfg)
    assert bev.shape == (3, 20, 10)
    assert bev[0, 0, 0] == pytest.approx(0.5) and bev[1, 0, 0] == pytest.approx(0.4)
    assert bev[0, 19, 9] == pytest.approx(1.0) and bev[1, 19, 9] == pytest.approx(0.6)
    assert pillar_centres(cfg).shape == (10, 5, 3)


# -------------------------------------------------------------------------------------- reference agreement


def test_matches_the_reference_encoder_on_random_points():
    rng = np.random.default_rng(0)
    points = _random_points(rng, 20000)
    # many points per pillar: crowd a small area
    crowd = _random_points(rng, 5000)
    crowd[:, 0] = rng.uniform(10, 11, 5000)
    crowd[:, 1] = rng.uniform(0, 1, 5000)
    points = np.concatenate([points, crowd])
    np.testing.assert_allclose(encode_bev(points), _reference_bev(points), atol=1e-6, rtol=0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 300))
def test_matches_the_reference_encoder_property(seed, n):
    points = _random_points(np.random.default_rng(seed), n, margin=0.5)
    bev = encode_bev(points)
    np.testing.assert_allclose(bev, _reference_bev(points), atol=1e-6, rtol=0)
    assert bev.min() >= 0.0 and bev.max() <= 1.0
    rows, cols, inside = points_to_pixels(points)
    occupied = np.zeros((608, 608), bool)
    occupied[rows[inside], cols[inside]] = True
    np.testing.assert_array_equal(bev[2] > 0, occupied)


# ---------------------------------------------------------------------------------------- pillar centres


def test_pillar_centres_values():
    centres = pillar_centres()
    assert centres.shape == (152, 152, 3) and centres.dtype == np.float32
    np.testing.assert_allclose(centres[0, 0], [40 - 2 * DX, 18 - 2 * DY, -0.73], atol=1e-6)
    np.testing.assert_allclose(centres[151, 151], [2.5 + 2 * DX, -18 + 2 * DY, -0.73], atol=1e-5)
    np.testing.assert_allclose(np.diff(centres[:, 0, 0]), -4 * DX, atol=1e-5)
    np.testing.assert_allclose(np.diff(centres[0, :, 1]), -4 * DY, atol=1e-5)


def test_pillar_centres_round_trip_through_points_to_pixels():
    centres = pillar_centres().reshape(-1, 3)
    rows, cols, inside = points_to_pixels(centres)
    assert inside.all()
    i, j = np.meshgrid(np.arange(152), np.arange(152), indexing="ij")
    assert np.all((rows >= 4 * i.ravel()) & (rows <= 4 * i.ravel() + 3))
    assert np.all((cols >= 4 * j.ravel()) & (cols <= 4 * j.ravel() + 3))
    # the centre of output pixel i lies on the border between input rows 4i+1 and 4i+2
    assert np.all(np.isin(rows - 4 * i.ravel(), [1, 2]))


def test_bev_pixel_to_velo_and_back():
    rng = np.random.default_rng(1)
    rows, cols = rng.uniform(-0.5, 607.5, 500), rng.uniform(-0.5, 607.5, 500)
    xyz = bev_pixel_to_velo(rows, cols)
    assert xyz.shape == (500, 3)
    np.testing.assert_allclose(xyz[:, 2], -0.73)
    back_r, back_c = velo_to_bev_pixel(xyz)
    np.testing.assert_allclose(back_r, rows, atol=1e-9)
    np.testing.assert_allclose(back_c, cols, atol=1e-9)
    # at stride 4, integer coordinates are the pillar centres
    np.testing.assert_allclose(
        bev_pixel_to_velo(np.arange(152), 0, stride=4)[:, 0], pillar_centres()[:, 0, 0], atol=1e-5
    )
    # rounding the continuous coordinates of inside points gives points_to_pixels's pixel
    points = _random_points(rng, 2000, margin=0)
    r, c, inside = points_to_pixels(points)
    fr, fc = velo_to_bev_pixel(points)
    np.testing.assert_array_equal(np.floor(fr[inside] + 0.5).clip(0, 607), r[inside])
    np.testing.assert_array_equal(np.floor(fc[inside] + 0.5).clip(0, 607), c[inside])


# -------------------------------------------------------------------------------------------- real scans


def _real_scans() -> list[np.ndarray]:
    paths = [KITTI_VELODYNE / f"00000{k}.bin" for k in range(3)]
    if not all(p.is_file() for p in paths):
        pytest.skip(f"real KITTI scans not found under {KITTI_VELODYNE} (shared data absent)")
    return [np.fromfile(p, np.float32).reshape(-1, 4) for p in paths]


def test_real_kitti_scans_give_plausible_bev_statistics():
    for points in _real_scans():
        assert 100_000 < len(points) < 140_000
        bev = encode_bev(points)
        occupied = bev[2] > 0
        # measured 4.9 %, 6.0 % and 2.8 % on frames 0-2: a 64-beam scan leaves most 6 cm pillars empty
        assert 0.02 < occupied.mean() < 0.12
        z = bev[0][occupied] * 4 - 2.73
        # the road is ~1.73 m below the sensor: most pillars are ground, their top near z = -1.7
        assert -1.6 < z.mean() < -0.6  # measured -1.01, -1.26, -1.26 (cars, walls and trees raise it)
        assert -2.0 < np.percentile(z, 10) < -1.4
        assert 0.1 < bev[1][occupied].mean() < 0.5  # KITTI reflectances, measured 0.25-0.28
        assert bev.min() >= 0 and bev.max() <= 1
        np.testing.assert_allclose(bev, _reference_bev(points), atol=1e-6, rtol=0)
