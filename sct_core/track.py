"""Point tracking through optic flow and depth (paper: Method, "Tracking", equation 2).

For every LiDAR point q of frame t that the camera sees, its track chi_0(q), ..., chi_K(q):

    chi_0 = q (rectified camera frame of t),
    u_k = pi(chi_k)                          project into image t+k (P2),
    u'_{k+1} = u_k + Phi^(t+k)(u_k)          follow the flow (bilinear sample),
    u''_{k+1} = nearest pixel of u'_{k+1} with a depth in D^(t+k+1),
    chi_{k+1} = pi^-1(u''_{k+1}, D^(t+k+1))  back-project (camera frame of t+k+1),

and the tracked positions expressed in frame t, ``Q^(t~>k) = T_{t+k}^t chi_k``. A point's track does not depend on
any pixel or anchor, so it is computed once per frame for all points and cached (``sct-core prepare``); cropping
then only selects indices into it.

A track is valid when every step stays inside the image with valid flow and the depth images are not empty. Points
with invalid tracks are dropped from all K+1 point sets (docs/method.md), so that the boxes of a set over k are
fitted to the same points.
"""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sct_core.bev import BevConfig
from sct_core.depth import DepthLookup, backproject_pixels


@dataclass(frozen=True)
class Tracks:
    """Tracks of M points of frame t (the candidates for cropping).

    ``point_index`` (M,) int64 rows of the frame's scan; ``positions`` (K+1, M, 3) float32 tracked positions
    Q^(t~>k) in the rectified camera frame of t (k = 0: the points themselves); ``valid`` (M,) bool.
    ``candidates`` (M',) int64 rows of every candidate point of frame t (:func:`candidate_points`), tracked or
    not, so that the parts of the pseudo-GT that look at frame t alone get them without a second ground fit; None
    in a file written without them.
    """

    point_index: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    candidates: np.ndarray | None = None

    @property
    def K(self) -> int:
        return int(self.positions.shape[0]) - 1

    def save(self, path: str) -> None:
        """Write as ``.npz`` (keys point_index, positions, valid, candidates when known); only valid tracks are
        kept."""
        keep = self.valid
        extra = {} if self.candidates is None else {"candidates": self.candidates.astype(np.int32)}
        np.savez(
            path,
            point_index=self.point_index[keep].astype(np.int32),
            positions=self.positions[:, keep],
            valid=np.ones(int(keep.sum()), dtype=bool),
            **extra,
        )

    @staticmethod
    def load(path: str) -> Tracks:
        """Read a file written by :meth:`save`.

        Raises:
            FileNotFoundError: no such file. ValueError naming the file: it does not load (truncated, damaged: a zip
                member's CRC fails, a key is missing) or its arrays do not fit together.
        """
        try:
            with np.load(path) as z:
                tracks = Tracks(
                    point_index=z["point_index"].astype(np.int64),
                    positions=z["positions"].astype(np.float32),
                    valid=z["valid"].astype(bool),
                    candidates=z["candidates"].astype(np.int64) if "candidates" in z.files else None,
                )
        except FileNotFoundError:
            raise
        # What numpy and zipfile raise for a truncated or damaged .npz; none of them names the file.
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            raise ValueError(f"{path}: not a readable tracks file ({type(err).__name__}: {err})") from err
        m = len(tracks.point_index)
        if tracks.positions.ndim != 3 or tracks.positions.shape[1:] != (m, 3) or tracks.valid.shape != (m,):
            raise ValueError(
                f"{path}: tracks of {m} points with positions {tracks.positions.shape} and valid "
                f"{tracks.valid.shape}; expected (K+1, {m}, 3) and ({m},)"
            )
        return tracks

    @staticmethod
    def file_is_whole(path: str) -> bool:
        """Whether a file written by :meth:`save` is whole, judged cheaply: its zip directory (at the file's end,
        under a kilobyte) reads and names the arrays :meth:`load` needs. A truncated file fails; damage inside a
        member passes here and fails :meth:`load`'s CRC check."""
        try:
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
        except (OSError, zipfile.BadZipFile):
            return False
        return {"point_index.npy", "positions.npy", "valid.npy"} <= names


def ground_plane(
    points_velo: np.ndarray, seed: int = 0, iterations: int = 200, threshold_m: float = 0.15, max_tilt_deg: float = 15.0
) -> np.ndarray | None:
    """RANSAC fit of the road plane ``n . p + d = 0`` (velo frame, unit n pointing up) to a scan; None if not found.

    Hypotheses come from points below the sensor (z < -1 m) whose plane normal is within ``max_tilt_deg`` of
    vertical; the plane with most inliers within ``threshold_m`` is refined by least squares on its inliers.
    Deterministic for a seed. Returns (4,) ``(n_x, n_y, n_z, d)``.
    """
    low = points_velo[points_velo[:, 2] < -1.0, :3].astype(np.float64)
    if low.shape[0] < 50:
        return None
    rng = np.random.default_rng(seed)
    sub = low[rng.choice(low.shape[0], min(5000, low.shape[0]), replace=False)]
    tri = sub[rng.integers(0, sub.shape[0], (iterations, 3))]  # (I, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    n *= np.where(n[:, 2:3] < 0, -1.0, 1.0)
    ok = n[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))
    if not np.any(ok):
        return None
    n, d = n[ok], -np.einsum("ij,ij->i", n[ok], tri[ok][:, 0])
    inliers = np.abs(sub @ n.T + d) < threshold_m  # (S, I)
    pts = sub[inliers[:, int(np.argmax(inliers.sum(axis=0)))]]
    # Least squares z = a x + b y + c on the inliers.
    A = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
    (a, b, c), *_ = np.linalg.lstsq(A, pts[:, 2], rcond=None)
    plane = np.array([-a, -b, 1.0, -c])
    return plane / np.linalg.norm(plane[:3])


def candidate_points(
    points_velo: np.ndarray,
    T_cam_velo: np.ndarray,
    P2: np.ndarray,
    image_size: tuple[int, int],
    bev: BevConfig,
    ground_m: float | None = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """Points of a scan that can be cropped and tracked: inside the BEV volume, in front of and inside the image,
    and (``ground_m`` not None) more than ``ground_m`` above the RANSAC road plane.

    Ground points are left out because the road has no depth edges to track along: the nearest LiDAR pixel of a
    flowed road pixel lies rows away, so road tracks "move" by tens of centimetres per frame while keeping a flat,
    consistent shape, which the score would take for a moving object (docs/method.md).

    Returns (index (M,) into the scan, points_cam (M, 3) float64 rectified camera frame).
    """
    p = points_velo[:, :3].astype(np.float64)
    (x0, x1), (y0, y1), (z0, z1) = bev.x_range_m, bev.y_range_m, bev.z_range_m
    inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
    if ground_m is not None:
        plane = ground_plane(points_velo)
        if plane is not None:
            inside &= p @ plane[:3] + plane[3] > ground_m
    idx = np.nonzero(inside)[0]
    cam = velo_rows_to_cam(points_velo, idx, T_cam_velo)
    uvw = cam @ P2[:, :3].T + P2[:, 3]
    w, h = image_size
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    seen = (uvw[:, 2] > 0.1) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    return idx[seen], cam[seen]


def velo_rows_to_cam(points_velo: np.ndarray, rows: np.ndarray, T_cam_velo: np.ndarray) -> np.ndarray:
    """(M, 3) float64 rectified camera frame of the scan rows ``rows`` of ``points_velo`` (N, >= 3) velo frame:
    the transform candidate_points applies, for rows it chose before (Tracks.candidates)."""
    return points_velo[rows, :3].astype(np.float64) @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of (H, W, C) ``img`` at continuous pixels ``uv`` (N, 2) (clamped to the image)."""
    h, w = img.shape[:2]
    u = np.clip(uv[:, 0], 0, w - 1.000001)
    v = np.clip(uv[:, 1], 0, h - 1.000001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    return (
        img[v0, u0] * (1 - fu) * (1 - fv)
        + img[v0, u0 + 1] * fu * (1 - fv)
        + img[v0 + 1, u0] * (1 - fu) * fv
        + img[v0 + 1, u0 + 1] * fu * fv
    )


def track_points(
    points_cam: np.ndarray,
    flows: list[tuple[np.ndarray, np.ndarray]],
    depths: list[DepthLookup],
    T_t_tk: list[np.ndarray],
    P2: np.ndarray,
    max_match_px: float = 4.0,
    max_step_m: float = 3.0,
    match: Literal["image", "depth"] = "image",
) -> tuple[np.ndarray, np.ndarray]:
    """Track points K frames forward.

    Args:
        points_cam: (M, 3) points of frame t, rectified camera frame of t.
        flows: K pairs (flow (H, W, 2) from image t+k to t+k+1, valid (H, W)), k = 0..K-1.
        depths: K nearest-valid-depth indices of D^(t+k+1), k = 0..K-1.
        T_t_tk: K transforms camera t+k -> camera t, k = 1..K.
        P2: (3, 4) projection of the left colour camera.
        max_match_px: a step whose nearest valid depth pixel is farther than this from the flowed pixel ends the
            track. The paper sets no limit (inf); LiDAR rows lie 4-6 px apart in KITTI's image, so a farther match
            has landed on another surface (docs/method.md).
        max_step_m: a step that moves the point farther than this (in the camera frame of t, ego-motion removed)
            ends the track: 3 m per 0.1 s is 108 km/h, faster than anything in a street, so such a step is a jump
            to the background through a depth edge, not motion.
        match: "image", the paper's nearest valid pixel to the flowed pixel; or "depth", of the valid pixels within
            ``max_match_px`` the one whose depth is nearest the point's depth in camera t+k
            (:meth:`sct_core.depth.DepthLookup.lookup_near_depth`): beside a depth edge the nearest pixel lies on
            the nearer surface, and a track ends there (benchmarks/track_survival.py; docs/method.md, cause 4).

    Returns:
        positions (K+1, M, 3) float32 in the camera frame of t, and valid (M,) bool.
    """
    if match not in ("image", "depth"):
        raise ValueError(f"match must be 'image' or 'depth', got {match!r}")
    K = len(flows)
    if not (len(depths) == len(T_t_tk) == K):
        raise ValueError(f"need K flows, depths and poses alike, got {len(flows)}, {len(depths)}, {len(T_t_tk)}")
    m = points_cam.shape[0]
    out = np.zeros((K + 1, m, 3), dtype=np.float32)
    out[0] = points_cam
    valid = np.ones(m, dtype=bool)
    chi = points_cam.astype(np.float64)  # current positions, camera frame of t+k
    for k in range(K):
        flow, flow_valid = flows[k]
        h, w = flow.shape[:2]
        uvw = chi @ P2[:, :3].T + P2[:, 3]
        front = uvw[:, 2] > 0.1
        uv = uvw[:, :2] / np.where(front, uvw[:, 2], 1.0)[:, None]
        inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
        pix = np.clip(np.floor(uv + 0.5).astype(np.int64), 0, [w - 1, h - 1])
        valid &= inside & flow_valid[pix[:, 1], pix[:, 0]]
        moved = uv + _bilinear(flow, uv)
        valid &= (moved[:, 0] >= -0.5) & (moved[:, 0] < w - 0.5) & (moved[:, 1] >= -0.5) & (moved[:, 1] < h - 0.5)
        if match == "depth":
            uv_hit, d, dist = depths[k].lookup_near_depth(moved, chi[:, 2], max_match_px)
        else:
            uv_hit, d, dist = depths[k].lookup(moved)
        valid &= (d > 0) & (dist <= max_match_px)
        chi = backproject_pixels(uv_hit.astype(np.float64), d.astype(np.float64), P2)
        T = T_t_tk[k]
        out[k + 1] = chi @ T[:3, :3].T + T[:3, 3]
        valid &= np.linalg.norm(out[k + 1] - out[k], axis=1) <= max_step_m
    out[:, ~valid] = 0.0
    return out, valid
