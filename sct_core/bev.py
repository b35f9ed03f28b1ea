"""Birds-eye-view (BEV) encoding of a LiDAR scan: the model's input image ``I``.

Paper (``../shared/paper/sct_paper.tex``), section "Overview" and its footnote on the grid: an axis-aligned
grid of ``H x W = 608 x 608`` vertical pillars over ``2.5 <= x <= 40 m``, ``-18 <= y <= 18 m``,
``-2.73 <= z <= 1.27 m`` in the velodyne frame; three values per pillar from the heights, intensities and
density of its points. The model's output ``B~`` lives on the same grid downsampled by ``s = 4``
(152 x 152), each output pixel anchored at a pillar centre.

Conventions (``docs/conventions.md``, "BEV grid"): row ``i = floor((x_max - x) / dx)`` counts from the far
edge, column ``j = floor((y_max - y) / dy)`` from the left edge, so the image shows the scene from above
with forward up. Channels, each in ``[0, 1]``:

- 0 height: ``(z_top - z_min) / (z_max - z_min)`` of the highest point ``z_top`` in the pillar,
- 1 intensity of that highest point,
- 2 density ``min(1, log(n + 1) / log(density_norm))`` of the ``n`` points in the pillar;

empty pillars are 0 in all channels.

Inputs and outputs:

- ``points_velo``: (N, 4) float ``x, y, z, intensity`` in the velo frame (metres; KITTI intensity in [0, 1]),
- ``encode_bev`` -> (3, H, W) float32,
- ``pillar_centres`` -> (H/s, W/s, 3) float32 velo-frame centres of the output grid.

Non-finite values never raise: a point with a NaN or infinite coordinate is outside every range and ignored, and
an intensity is clipped to [0, 1] with NaN taken as 0 (so +inf is 1). Scans read by
:func:`sct_core.kitti.read_velodyne` never hold such values: it drops those rows and counts them in
``Scan.n_dropped``; the rules here only matter for points from elsewhere.

Edges of the volume are closed, as in the paper (``<=`` on both sides): a point exactly on the near edge
``x = x_min`` or the right edge ``y = y_min`` would fall one past the last row / column and is put in the
last one (607); a point on ``x = x_max`` or ``y = y_max`` is in row / column 0. Bounds are compared in the
points' own dtype, so a float32 point written as ``z = -2.73`` is inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_BEV_CONFIG",
    "BevConfig",
    "bev_pixel_to_velo",
    "encode_bev",
    "pillar_centres",
    "points_to_pixels",
    "velo_to_bev_pixel",
]


@dataclass(frozen=True)
class BevConfig:
    """The BEV grid of the paper's Overview footnote (velo frame, metres)."""

    x_range_m: tuple[float, float] = (2.5, 40.0)
    """Forward extent ``(x_min, x_max)``; row 0 is at ``x_max`` (the far edge)."""

    y_range_m: tuple[float, float] = (-18.0, 18.0)
    """Lateral extent ``(y_min, y_max)`` (y points left); column 0 is at ``y_max`` (the left edge)."""

    z_range_m: tuple[float, float] = (-2.73, 1.27)
    """Vertical extent ``(z_min, z_max)``; the sensor is at z = 0, 1.73 m above the road."""

    size: tuple[int, int] = (608, 608)
    """Grid size ``(H rows, W cols)`` of the input image, one pillar per pixel."""

    stride: int = 4
    """Downsampling factor ``s`` of the model's output grid (152 x 152 for the defaults)."""

    density_norm: int = 64
    """Point count ``n`` at which the density channel saturates: ``min(1, log(n + 1) / log(density_norm))``."""

    def __post_init__(self) -> None:
        for name in ("x_range_m", "y_range_m", "z_range_m"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"BevConfig.{name} must be increasing, got {(lo, hi)}")
        h, w = self.size
        if h <= 0 or w <= 0:
            raise ValueError(f"BevConfig.size must be positive, got {self.size}")
        if self.stride <= 0 or h % self.stride or w % self.stride:
            raise ValueError(f"BevConfig.stride={self.stride} must divide size={self.size}")
        if self.density_norm < 2:
            raise ValueError(f"BevConfig.density_norm must be >= 2, got {self.density_norm}")

    @property
    def pixel_size_x_m(self) -> float:
        """Extent of one input pixel (row step) along velo x: ``dx = 37.5 / 608`` m by default."""
        return (self.x_range_m[1] - self.x_range_m[0]) / self.size[0]

    @property
    def pixel_size_y_m(self) -> float:
        """Extent of one input pixel (column step) along velo y: ``dy = 36 / 608`` m by default."""
        return (self.y_range_m[1] - self.y_range_m[0]) / self.size[1]

    @property
    def output_size(self) -> tuple[int, int]:
        """``(H / s, W / s)``: the model's output grid, (152, 152) by default."""
        return self.size[0] // self.stride, self.size[1] // self.stride

    @property
    def z_mid_m(self) -> float:
        """Middle of the z range (-0.73 m by default): the z of every pillar centre."""
        return 0.5 * (self.z_range_m[0] + self.z_range_m[1])


DEFAULT_BEV_CONFIG = BevConfig()
"""The paper's grid (608 x 608 pillars, stride 4)."""


def _inside(x: np.ndarray, y: np.ndarray, z: np.ndarray, cfg: BevConfig) -> np.ndarray:
    """(N,) bool: inside the closed volume; compared in the points' dtype (NaN is outside)."""
    (x0, x1), (y0, y1), (z0, z1) = cfg.x_range_m, cfg.y_range_m, cfg.z_range_m
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


def _rows_cols(x: np.ndarray, y: np.ndarray, cfg: BevConfig) -> tuple[np.ndarray, np.ndarray]:
    """Row and column (int64) of points already known to be inside; float64 so it matches the formula."""
    h, w = cfg.size
    # (x_max - x) >= 0 inside, so truncation is floor; the closed near / right edges land on index H / W.
    rows = ((cfg.x_range_m[1] - x.astype(np.float64)) / cfg.pixel_size_x_m).astype(np.int64)
    cols = ((cfg.y_range_m[1] - y.astype(np.float64)) / cfg.pixel_size_y_m).astype(np.int64)
    np.minimum(rows, h - 1, out=rows)
    np.minimum(cols, w - 1, out=cols)
    return rows, cols


def _check_points(points_velo: np.ndarray, min_cols: int) -> np.ndarray:
    points = np.asarray(points_velo)
    if points.ndim != 2 or points.shape[1] < min_cols:
        raise ValueError(f"points_velo must be (N, >={min_cols}), got shape {points.shape}")
    # Strings, objects, complex numbers or booleans are a caller's bug; casting them would raise a numpy error
    # from deep inside (or, for complex, silently drop the imaginary part).
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise ValueError(f"points_velo must hold real numbers, got dtype {points.dtype}")
    if not np.issubdtype(points.dtype, np.floating):
        points = points.astype(np.float32)
    return points


def points_to_pixels(
    points_velo: np.ndarray, cfg: BevConfig = DEFAULT_BEV_CONFIG
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Input-grid pixel of each point.

    Args:
        points_velo: (N, >=3) velo-frame points (extra columns ignored).
        cfg: the grid.

    Returns:
        rows (N,) int64, cols (N,) int64, inside (N,) bool. ``rows = floor((x_max - x) / dx)``,
        ``cols = floor((y_max - y) / dy)`` for points inside the closed volume (all three ranges);
        -1 for points outside.
    """
    points = _check_points(points_velo, 3)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    inside = _inside(x, y, z, cfg)
    rows = np.full(len(points), -1, np.int64)
    cols = np.full(len(points), -1, np.int64)
    r, c = _rows_cols(x[inside], y[inside], cfg)
    rows[inside] = r
    cols[inside] = c
    return rows, cols, inside


def encode_bev(points_velo: np.ndarray, cfg: BevConfig = DEFAULT_BEV_CONFIG) -> np.ndarray:
    """BEV image of a scan: channels [height, intensity, density] (see the module docstring).

    Args:
        points_velo: (N, 4) velo-frame points ``x, y, z, intensity``; points outside the volume (or with a
            non-finite coordinate) are ignored; intensities are clipped to [0, 1] (NaN counts as 0).
        cfg: the grid.

    Returns:
        (3, H, W) float32. Height is exact: the highest point's own z (points closer in z than the ranking's
        step, about 1 um for scans of under 16M points, count as equally high, and among equally high points
        the brightest wins).
    """
    points = _check_points(points_velo, 4)
    h, w = cfg.size
    z0, z1 = cfg.z_range_m
    out = np.zeros((3, h * w), np.float32)
    # Scratch for the per-pillar max lives in the output's first two channels (H*W float32 pairs viewed as
    # H*W int64), and the counts accumulate in channel 2: on the 2-core target, allocating and page-faulting
    # grid-sized temporaries cost more than the arithmetic.
    best = out[:2].reshape(-1).view(np.int64)  # (H*W,) 0 = empty, else the winning key
    counts = out[2]  # (H*W,) float32, exact integers

    # Temporaries are few and updated in place: a fresh process's malloc returns heap memory to the OS
    # when more than ~2x the largest freed block sits free at the top, and re-faulting those pages each
    # call (about 2 us per 4 KiB page on the target VM) nearly doubled the time when the peak crossed it.
    # Filter on x first (the most selective range) so the other tests run on fewer points.
    x = points[:, 0]
    mask = x >= cfg.x_range_m[0]
    mask &= x <= cfg.x_range_m[1]
    q = np.compress(mask, points, axis=0)
    y, z = q[:, 1], q[:, 2]
    mask = y >= cfg.y_range_m[0]
    mask &= y <= cfg.y_range_m[1]
    mask &= z >= z0
    mask &= z <= z1
    q = np.compress(mask, q, axis=0)  # (M, >=4) inside
    del mask, x, y, z
    n_in = len(q)
    if n_in == 0:
        return out.reshape(3, h, w)

    # Flat pillar index, in float64 as the convention's formula; (x_max - x) >= 0 inside, so truncation is
    # floor, and the closed near / right edges (index H / W) are put in the last row / column.
    tmp = np.subtract(cfg.x_range_m[1], q[:, 0], dtype=np.float64)  # (M,) float64 scratch
    tmp /= cfg.pixel_size_x_m
    np.minimum(tmp, h - 1, out=tmp)
    pix = tmp.astype(np.int64)
    pix *= w
    np.subtract(cfg.y_range_m[1], q[:, 1], out=tmp, dtype=np.float64)
    tmp /= cfg.pixel_size_y_m
    np.minimum(tmp, w - 1, out=tmp)
    pix += tmp.astype(np.int64)  # (M,) row * W + col

    # One scatter-max over a key that orders the points of a pillar by (height, intensity) and makes every
    # key unique by the point's index: height in the high bits, 16 bits of intensity, then index + 1
    # (so that 0, the initial value, is below every key). The winner's own z and intensity are then read
    # back exactly.
    idx_bits = max(1, (n_in + 1).bit_length())
    h_bits = min(22, 62 - 16 - idx_bits)  # 22 bits over 4 m: ~1 um steps
    np.subtract(q[:, 2], z0, out=tmp, dtype=np.float64)
    tmp *= (1 << h_bits) / (z1 - z0)
    np.clip(tmp, 0, (1 << h_bits) - 1, out=tmp)
    key = tmp.astype(np.int64)
    key <<= 16 + idx_bits
    inten = np.fmax(q[:, 3], np.float32(0.0))  # (M,) float32, NaN -> 0
    np.minimum(inten, np.float32(1.0), out=inten)
    np.multiply(inten, 65535.0, out=tmp)
    iq = tmp.astype(np.int64)
    del tmp
    iq <<= idx_bits
    key |= iq
    del iq
    key |= np.arange(1, n_in + 1, dtype=np.int64)
    # numpy >= 2 has a fast path for ufunc.at; torch's scatter_reduce was no faster here, and torch's
    # threaded element-wise ops stalled (2-3x) whenever the other core was busy.
    np.maximum.at(best, pix, key)
    winner = np.flatnonzero(best[pix] == key)  # (P,) one point per occupied pillar
    del key
    occupied = pix[winner]  # (P,) distinct
    np.add.at(counts, pix, np.float32(1.0))
    del pix

    best[occupied] = 0  # clear the scratch: only occupied pillars were touched
    z_top = q[winner, 2].astype(np.float64)
    out[0][occupied] = np.clip((z_top - z0) / (z1 - z0), 0.0, 1.0)
    out[1][occupied] = inten[winner]
    n = counts[occupied].astype(np.float64)
    out[2][occupied] = np.minimum(1.0, np.log1p(n) / math.log(cfg.density_norm))
    return out.reshape(3, h, w)


def pillar_centres(cfg: BevConfig = DEFAULT_BEV_CONFIG) -> np.ndarray:
    """Velo-frame centres of the output grid's pillars.

    Returns:
        (H/s, W/s, 3) float32: ``x = x_max - (i + 0.5) s dx``, ``y = y_max - (j + 0.5) s dy``,
        ``z`` = middle of the z range.
    """
    hs, ws = cfg.output_size
    rows, cols = np.meshgrid(np.arange(hs), np.arange(ws), indexing="ij")
    return bev_pixel_to_velo(rows, cols, cfg, stride=cfg.stride).astype(np.float32)


def bev_pixel_to_velo(
    rows: np.ndarray | float, cols: np.ndarray | float, cfg: BevConfig = DEFAULT_BEV_CONFIG, stride: int = 1
) -> np.ndarray:
    """Velo-frame point of (continuous) BEV pixel coordinates, integers at pixel centres.

    Args:
        rows, cols: broadcastable arrays of pixel coordinates on the grid downsampled by ``stride``
            (1: the 608 x 608 input; ``cfg.stride``: the model's output).
        cfg: the grid.
        stride: downsampling of the grid the coordinates refer to.

    Returns:
        (..., 3) float64 ``x, y, z`` with ``z`` the middle of the z range.
    """
    r, c = np.broadcast_arrays(np.asarray(rows, np.float64), np.asarray(cols, np.float64))
    x = cfg.x_range_m[1] - (r + 0.5) * (stride * cfg.pixel_size_x_m)
    y = cfg.y_range_m[1] - (c + 0.5) * (stride * cfg.pixel_size_y_m)
    return np.stack([x, y, np.full_like(x, cfg.z_mid_m)], axis=-1)


def velo_to_bev_pixel(
    points_velo: np.ndarray, cfg: BevConfig = DEFAULT_BEV_CONFIG, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`bev_pixel_to_velo` (for the viewer): continuous pixel coordinates of points.

    Args:
        points_velo: (N, >=2) velo-frame points (z and beyond ignored).
        cfg: the grid.
        stride: downsampling of the target grid.

    Returns:
        rows (N,) float64, cols (N,) float64, integers at pixel centres, not clipped to the grid; at stride 1,
        ``floor(rows + 0.5)``, clipped to ``[0, H - 1]``, is :func:`points_to_pixels`'s row for points inside.
    """
    points = np.asarray(points_velo, np.float64)
    if points.ndim != 2 or points.shape[1] < 2:
        raise ValueError(f"points_velo must be (N, >=2), got shape {points.shape}")
    rows = (cfg.x_range_m[1] - points[:, 0]) / (stride * cfg.pixel_size_x_m) - 0.5
    cols = (cfg.y_range_m[1] - points[:, 1]) / (stride * cfg.pixel_size_y_m) - 0.5
    return rows, cols
