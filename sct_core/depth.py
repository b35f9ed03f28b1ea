"""Sparse depth images ``D^(t)`` and the nearest-valid-pixel look-up of the tracker.

Paper (``../shared/paper/sct_paper.tex``): the Overview footnote builds each ``D^(t)`` by projecting the
scan ``P^(t)`` into the image plane (LiDAR-to-camera transform, then the camera's perspective projection);
the Tracking section moves a pixel by the flow and then takes "the nearest pixel ``u''`` that has a valid
depth in ``D^(t+k+1)``" and back-projects it, ``chi_{k+1} = pi^-1(u'', D^(t+k+1))``.

Conventions (``docs/conventions.md``, "Image projection"): ``[u d, v d, d]^T = P2 @ [x, y, z, 1]^T`` for
rectified-camera points; ``d`` is what depth images store; pixel coordinates are continuous with integers
at pixel centres (``u`` = column, ``v`` = row) and a point's pixel is ``(round(u), round(v))`` (halves
round up here); back-projection ``X = d K^-1 [u, v, 1]^T - K^-1 p4`` with ``K = P2[:, :3]``,
``p4 = P2[:, 3]``.

Inputs and outputs:

- ``sparse_depth``: (N, >=3) velo points, ``T_cam_velo`` (4, 4), ``P2`` (3, 4) -> (H, W) float32, 0 = no return,
- ``DepthLookup``: built from an (H, W) depth image, answers (N, 2) ``uv`` queries,
- ``backproject_pixels`` / ``project_points_cam``: (N, 2) ``uv`` + (N,) ``d`` <-> (N, 3) cam points,
- KITTI depth PNGs: uint16, value = metres * 256, 0 = invalid.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

__all__ = [
    "DEPTH_PNG_MAX_M",
    "DepthLookup",
    "backproject_pixels",
    "decode_depth_png",
    "depth_as_stored",
    "encode_depth_png",
    "project_points_cam",
    "read_depth_png",
    "sparse_depth",
    "write_depth_png",
]

DEPTH_PNG_MAX_M = 65535 / 256.0
"""Largest depth a KITTI depth PNG can hold (255.996 m); deeper pixels are written as 0 (invalid)."""


def _check_p2(P2: np.ndarray) -> np.ndarray:
    P2 = np.asarray(P2, np.float64)
    if P2.shape != (3, 4):
        raise ValueError(f"P2 must be (3, 4), got shape {P2.shape}")
    return P2


def sparse_depth(
    points_velo: np.ndarray,
    T_cam_velo: np.ndarray,
    P2: np.ndarray,
    image_size: tuple[int, int] = (1242, 375),
    min_depth_m: float = 0.1,
) -> np.ndarray:
    """Sparse depth image ``D`` of a scan: the nearest return per pixel.

    Args:
        points_velo: (N, >=3) velo-frame points (extra columns ignored).
        T_cam_velo: (4, 4) velo -> rectified camera (``R_rect @ Tr_velo_cam``).
        P2: (3, 4) projection of the rectified camera into the image.
        image_size: ``(W, H)`` in pixels (KITTI: 1242 x 375; some object-benchmark frames are 1224 x 370).
        min_depth_m: returns with ``d <= min_depth_m`` (behind or at the camera) are dropped.

    Returns:
        (H, W) float32: at each pixel the minimum ``d`` of the points whose ``(round(u), round(v))`` is that
        pixel, 0 where there is none.
    """
    points = np.asarray(points_velo)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points_velo must be (N, >=3), got shape {points.shape}")
    T_cam_velo = np.asarray(T_cam_velo, np.float64)
    if T_cam_velo.shape != (4, 4):
        raise ValueError(f"T_cam_velo must be (4, 4), got shape {T_cam_velo.shape}")
    if not min_depth_m > 0:
        raise ValueError(f"min_depth_m must be > 0, got {min_depth_m}")
    w, h = int(image_size[0]), int(image_size[1])
    M = _check_p2(P2) @ T_cam_velo  # (3, 4) velo -> [u d, v d, d]
    out = np.zeros(h * w, np.float32)

    # A float32 pre-test keeps the points in front of the camera whose pixel is within a pixel of the
    # image (about a sixth of a scan), so the exact float64 projection runs on few points; its margins
    # (1 cm, 1 px) are far above float32 round-off at LiDAR ranges.
    M32 = M.astype(np.float32)
    xyz = points[:, :3].astype(np.float32, copy=False)
    ud32, vd32, d32 = (xyz @ M32[k, :3] + M32[k, 3] for k in range(3))  # (N,) each; u d, v d, d
    near = (d32 > min_depth_m - 0.01) & (ud32 >= -1.5 * d32) & (ud32 <= (w + 0.5) * d32)
    near &= (vd32 >= -1.5 * d32) & (vd32 <= (h + 0.5) * d32)
    q = np.compress(near, points, axis=0)
    # Element-wise float64 projection: numpy's (N, 3) @ (3, 3) in float64 is several times slower.
    x, y, z = (q[:, k].astype(np.float64) for k in range(3))
    d = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
    u = (M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]) / d
    v = (M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]) / d
    # round-half-up(u) in [0, W - 1]  <=>  -0.5 <= u < W - 0.5 (NaN fails every test)
    keep = (d > min_depth_m) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    cols = (u[keep] + 0.5).astype(np.int64)  # non-negative: truncation = floor
    rows = (v[keep] + 0.5).astype(np.int64)
    pix = rows * w + cols
    depth = d[keep].astype(np.float32)

    # Scatter-min into a zero-initialised image, with 0 staying "no return": positive float32 values order
    # like their int32 bit patterns, so the largest ``BIG - bits`` is the nearest return (every key > 0).
    bits = depth.view(np.int32)
    key = np.int32(0x7F800000) - bits  # 0x7F800000 = bits of +inf
    out_bits = out.view(np.int32)
    np.maximum.at(out_bits, pix, key)
    winner = out_bits[pix] == key  # (M,) the nearest return of each hit pixel (equal depths: all of them)
    out_bits[pix[winner]] = bits[winner]  # every hit pixel has a winner, so every key is replaced
    return out.reshape(h, w)


def project_points_cam(points_cam: np.ndarray, P2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Perspective projection ``pi`` of rectified-camera points.

    Args:
        points_cam: (N, 3) cam-frame points.
        P2: (3, 4) projection.

    Returns:
        uv (N, 2) float64 continuous pixel coordinates (``u`` column, ``v`` row), d (N,) float64
        (the third homogeneous coordinate; points with ``d <= 0`` give meaningless ``uv``).
    """
    P2 = _check_p2(P2)
    X = np.asarray(points_cam, np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"points_cam must be (N, 3), got shape {X.shape}")
    hom = X @ P2[:, :3].T + P2[:, 3]  # (N, 3) [u d, v d, d]
    d = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / d[:, None]
    return uv, d


def backproject_pixels(uv: np.ndarray, depth: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """Inverse projection ``pi^-1``: ``X = d K^-1 [u, v, 1]^T - K^-1 p4`` (exact inverse of ``P2``).

    Args:
        uv: (N, 2) pixel coordinates (``u`` column, ``v`` row), integers at pixel centres.
        depth: (N,) ``d`` of each pixel (as stored in depth images).
        P2: (3, 4) projection.

    Returns:
        (N, 3) float64 rectified-camera points.
    """
    P2 = _check_p2(P2)
    uv = np.asarray(uv, np.float64)
    d = np.asarray(depth, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or d.shape != (len(uv),):
        raise ValueError(f"uv must be (N, 2) and depth (N,), got {uv.shape} and {d.shape}")
    K_inv = np.linalg.inv(P2[:, :3])
    rays = np.column_stack([uv, np.ones(len(uv))]) @ K_inv.T  # (N, 3) K^-1 [u, v, 1]
    return d[:, None] * rays - K_inv @ P2[:, 3]


@dataclass
class DepthLookup:
    """Nearest pixel with valid depth, O(1) per query after an O(HW) build.

    Built with :meth:`build`; ``nearest_rows[r, c], nearest_cols[r, c]`` is the valid pixel nearest (in
    Euclidean pixel distance; ties as scipy's distance transform breaks them) to pixel ``(r, c)``.
    """

    depth: np.ndarray
    """(H, W) float32 depth image, 0 = invalid."""

    nearest_rows: np.ndarray
    """(H, W) int16 (int32 for images over 32767 px) row of the nearest valid pixel."""

    nearest_cols: np.ndarray
    """(H, W) int16 / int32 column of the nearest valid pixel."""

    has_valid: bool
    """False when the image holds no valid depth at all (every look-up then misses)."""

    @classmethod
    def build(cls, depth: np.ndarray) -> DepthLookup:
        """Index an (H, W) depth image (values <= 0 or non-finite are invalid)."""
        depth = np.asarray(depth, np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
        invalid = depth == 0
        index_dtype = np.int16 if max(depth.shape) <= np.iinfo(np.int16).max else np.int32
        if invalid.all():
            empty = np.zeros(depth.shape, index_dtype)
            return cls(depth, empty, empty.copy(), False)
        indices = ndimage.distance_transform_edt(invalid, return_distances=False, return_indices=True)
        return cls(depth, indices[0].astype(index_dtype), indices[1].astype(index_dtype), True)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image."""
        h, w = self.depth.shape
        return h, w

    def lookup(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest valid pixel of each query.

        Args:
            uv: (N, 2) continuous pixel coordinates (``u`` column, ``v`` row).

        Returns:
            uv_valid (N, 2) int64: the valid pixel nearest to the query's pixel (rounded half up, then
            clamped to the image); depth (N,) float32 its depth; dist_px (N,) float32 the Euclidean distance
            from the query as given (before rounding and clamping) to that pixel, so callers can reject far
            matches. A non-finite query, or any query into an image without valid depth, gives
            uv_valid (-1, -1), depth 0 and dist_px inf.
        """
        uv = np.asarray(uv, np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must be (N, 2), got shape {uv.shape}")
        n = len(uv)
        uv_valid = np.full((n, 2), -1, np.int64)
        depth = np.zeros(n, np.float32)
        dist = np.full(n, np.inf, np.float32)
        ok = np.isfinite(uv).all(axis=1)
        if not self.has_valid or not ok.any():
            return uv_valid, depth, dist
        h, w = self.depth.shape
        q = uv[ok]
        cols = np.clip(np.floor(q[:, 0] + 0.5), 0, w - 1).astype(np.int64)
        rows = np.clip(np.floor(q[:, 1] + 0.5), 0, h - 1).astype(np.int64)
        nr = self.nearest_rows[rows, cols].astype(np.int64)
        nc = self.nearest_cols[rows, cols].astype(np.int64)
        uv_valid[ok] = np.column_stack([nc, nr])
        depth[ok] = self.depth[nr, nc]
        dist[ok] = np.hypot(q[:, 0] - nc, q[:, 1] - nr)
        return uv_valid, depth, dist

    def lookup_near_depth(
        self, uv: np.ndarray, expected: np.ndarray, radius_px: float = 4.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Of the valid pixels within ``radius_px`` of each query, the one whose depth is nearest ``expected``.

        The nearest valid pixel of :meth:`lookup` lies on whichever surface is closest in the image, so a query
        beside a depth edge lands on the nearer object in front of it; the point being tracked is at about its
        previous depth, and the candidate nearest that depth is on its own surface. Queries with no valid pixel
        within the radius fall back to :meth:`lookup`'s answer (its distance tells the caller).

        Args:
            uv: (N, 2) continuous pixel coordinates (``u`` column, ``v`` row).
            expected: (N,) depth (m) each query's surface should have, e.g. the tracked point's previous depth.
            radius_px: search radius in pixels.

        Returns:
            As :meth:`lookup`: uv_valid (N, 2) int64, depth (N,) float32, dist_px (N,) float32.
        """
        uv_valid, depth, dist = self.lookup(uv)
        expected = np.asarray(expected, np.float64)
        if expected.shape != (len(uv_valid),):
            raise ValueError(f"expected must be ({len(uv_valid)},), got shape {expected.shape}")
        ok = np.isfinite(dist) & np.isfinite(expected)
        if not ok.any():
            return uv_valid, depth, dist
        h, w = self.depth.shape
        q = np.asarray(uv, np.float64)[ok]
        r = int(np.ceil(radius_px))
        du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
        base_c = np.floor(q[:, 0] + 0.5).astype(np.int64)[:, None]
        base_r = np.floor(q[:, 1] + 0.5).astype(np.int64)[:, None]
        cols, rows = base_c + du.ravel()[None], base_r + dv.ravel()[None]  # (n, (2r+1)^2)
        inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
        d = np.where(inside, self.depth[rows.clip(0, h - 1), cols.clip(0, w - 1)], 0.0)
        px = np.hypot(q[:, :1] - cols, q[:, 1:] - rows)
        usable = inside & (d > 0) & (px <= radius_px)
        cost = np.where(usable, np.abs(d - expected[ok][:, None]), np.inf)
        best = cost.argmin(axis=1)
        found = np.isfinite(cost[np.arange(len(q)), best])
        idx = np.nonzero(ok)[0][found]
        b = best[found]
        sel = np.arange(len(q))[found]
        uv_valid[idx] = np.column_stack([cols[sel, b], rows[sel, b]])
        depth[idx] = d[sel, b]
        dist[idx] = px[sel, b]
        return uv_valid, depth, dist


def encode_depth_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres -> (H, W) uint16 KITTI depth PNG values ``round(depth * 256)``, 0 = invalid.

    Pixels with depth <= 0, non-finite, or above ``DEPTH_PNG_MAX_M`` (255.996 m, the 16-bit limit) are invalid;
    so are positive depths below 1/512 m, which round to 0.
    """
    depth = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(depth) & (depth > 0) & (depth <= DEPTH_PNG_MAX_M)
    encoded = np.zeros(depth.shape, np.uint16)
    encoded[good] = np.rint(depth[good] * 256.0).astype(np.uint16)
    return encoded


def decode_depth_png(encoded: np.ndarray) -> np.ndarray:
    """(H, W) uint16 KITTI depth PNG values -> (H, W) float32 metres, 0 = invalid."""
    return encoded.astype(np.float32) / np.float32(256.0)


def depth_as_stored(depth: np.ndarray) -> np.ndarray:
    """What a depth PNG of ``depth`` reads back as (exact to 1/512 m): the depth a cache holds, so that a value
    computed now and one read from the cache are the same and nothing depends on which it was."""
    return decode_depth_png(encode_depth_png(depth))


def write_depth_png(path: str | Path, depth: np.ndarray) -> None:
    """Write a KITTI depth PNG (:func:`encode_depth_png`); the round trip is exact to 1/512 m. The parent
    directory is created."""
    path = Path(path)
    if np.ndim(depth) != 2:
        raise ValueError(f"{path}: depth must be (H, W), got shape {np.shape(depth)}")
    encoded = encode_depth_png(depth)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), encoded):
        raise OSError(f"{path}: could not write the depth PNG")


def read_depth_png(path: str | Path, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a KITTI depth PNG.

    Args:
        path: a 16-bit single-channel PNG (value = metres * 256, 0 = invalid).
        expected_shape: (H, W) to check, if given.

    Returns:
        (H, W) float32 metres, 0 = invalid.

    Raises:
        FileNotFoundError: no such file. ValueError: not a 16-bit single-channel PNG, or the wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth PNG not found: {path}")
    encoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if encoded is None:
        raise ValueError(f"{path}: not a readable image")
    if encoded.dtype != np.uint16 or encoded.ndim != 2:
        raise ValueError(
            f"{path}: a KITTI depth PNG is 16-bit single-channel, got {encoded.dtype} with shape {encoded.shape}"
        )
    if expected_shape is not None and encoded.shape != tuple(expected_shape):
        raise ValueError(f"{path}: expected shape {tuple(expected_shape)}, got {encoded.shape}")
    return decode_depth_png(encoded)
