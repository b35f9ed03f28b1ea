"""Sensors of the synthetic street: an HDL-64E-like LiDAR and KITTI's left colour camera, both ray-cast.

Per frame this module produces what KITTI records (a scan in the velo frame, a 1242 x 375 RGB image) and what
KITTI cannot give but the synthetic world knows exactly: dense depth d per pixel (the P2 projective depth, see
docs/conventions.md), optic flow from the image at t to the image at t+1 (every pixel's 3D surface point moved
with its owner's rigid motion and re-projected), and the owner of every pixel (for occlusion levels).

LiDAR model: 64 beams from +2.0 to -24.8 degrees (upper block 1/3-degree spacing, lower block 1/2-degree, as the
HDL-64E), 4000 azimuth steps of 0.09 degrees, 120 m range, 2 cm range noise, dropouts from dark, glassy and grazing
surfaces, intensity = reflectivity x incidence, in [0, 1] as KITTI's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sct_core.synth.raycast import GROUND_PAVEMENT, GROUND_ROAD, MISS, Hits, PrimitiveArrays, cast
from sct_core.synth.scene import MATERIAL_INDEX, Scene

IMAGE_W, IMAGE_H = 1242, 375
LIDAR_HEIGHT_M = 1.73
MAX_RANGE_M = 120.0

# KITTI tracking calibration (sequence 0000, as published with the benchmark): the synthetic rig is KITTI's rig.
KITTI_P = {
    "P0": [721.5377, 0.0, 609.5593, 0.0, 0.0, 721.5377, 172.854, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [721.5377, 0.0, 609.5593, -387.5744, 0.0, 721.5377, 172.854, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [721.5377, 0.0, 609.5593, 44.85728, 0.0, 721.5377, 172.854, 0.2163791, 0.0, 0.0, 1.0, 0.002745884],
    "P3": [721.5377, 0.0, 609.5593, -339.5242, 0.0, 721.5377, 172.854, 2.199936, 0.0, 0.0, 1.0, 0.002729905],
}
KITTI_R_RECT = [
    0.9999239,
    0.00983776,
    -0.007445048,
    -0.009869795,
    0.9999421,
    -0.004278459,
    0.007402527,
    0.004351614,
    0.9999631,
]
KITTI_TR_VELO_CAM = [
    0.007533745,
    -0.9999714,
    -0.000616602,
    -0.004069766,
    0.01480249,
    0.0007280733,
    -0.9998902,
    -0.07631618,
    0.9998621,
    0.00752379,
    0.01480755,
    -0.2717806,
]
KITTI_TR_IMU_VELO = [
    0.9999976,
    0.0007553071,
    -0.002035826,
    -0.8086759,
    -0.0007854027,
    0.9998898,
    -0.01482298,
    0.3195559,
    0.002024406,
    0.01482454,
    0.9998881,
    -0.7997231,
]


def _pad(m: list[float], rows: int) -> np.ndarray:
    T = np.eye(4)
    a = np.asarray(m, dtype=np.float64).reshape(rows, -1)
    T[: a.shape[0], : a.shape[1]] = a
    return T


@dataclass(frozen=True)
class Rig:
    """The sensor rig: fixed transforms (see docs/conventions.md) and the camera matrix."""

    P2: np.ndarray  # (3, 4)
    T_cam_velo: np.ndarray  # (4, 4) velo -> rectified camera
    T_velo_imu: np.ndarray  # (4, 4) imu -> velo
    imu_height_m: float  # IMU origin above the road, chosen so that the LiDAR sits LIDAR_HEIGHT_M above it

    @staticmethod
    def kitti() -> Rig:
        P2 = np.asarray(KITTI_P["P2"]).reshape(3, 4)
        T_cam_velo = _pad(KITTI_R_RECT, 3) @ _pad(KITTI_TR_VELO_CAM, 3)
        T_velo_imu = _pad(KITTI_TR_IMU_VELO, 3)
        velo_in_imu = np.linalg.inv(T_velo_imu)[:3, 3]
        return Rig(
            P2=P2,
            T_cam_velo=T_cam_velo,
            T_velo_imu=T_velo_imu,
            imu_height_m=LIDAR_HEIGHT_M - float(velo_in_imu[2]),
        )

    def T_w_imu(self, ego_ground: np.ndarray) -> np.ndarray:
        """(..., 4, 4) IMU poses from the ego road-contact frames (the IMU sits imu_height_m above the road)."""
        lift = np.eye(4)
        lift[2, 3] = self.imu_height_m
        return ego_ground @ lift

    def T_w_velo(self, ego_ground: np.ndarray) -> np.ndarray:
        return self.T_w_imu(ego_ground) @ np.linalg.inv(self.T_velo_imu)

    def T_w_cam(self, ego_ground: np.ndarray) -> np.ndarray:
        return self.T_w_velo(ego_ground) @ np.linalg.inv(self.T_cam_velo)


# ------------------------------------------------------------------------------------------------ ray layouts
def lidar_beams_deg() -> np.ndarray:
    """(64,) beam elevations in degrees, top to bottom, as the HDL-64E's two laser blocks."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


@dataclass(frozen=True)
class LidarLayout:
    """Ray directions (velo frame) of one sweep: ``dirs`` (64 * n_az, 3), beam-major."""

    elevation_rad: np.ndarray  # (64,)
    azimuth_rad: np.ndarray  # (n_az,) starting at -pi
    dirs: np.ndarray

    @staticmethod
    def hdl64(n_az: int = 4000) -> LidarLayout:
        el = np.deg2rad(lidar_beams_deg())
        az = -np.pi + (np.arange(n_az) + 0.5) * (2 * np.pi / n_az)
        ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
        dirs = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (el.size, n_az))], -1)
        return LidarLayout(elevation_rad=el, azimuth_rad=az, dirs=dirs.reshape(-1, 3))

    def window(self, corners_velo: np.ndarray) -> np.ndarray | None:
        """Indices of the rays that may meet a box with corners (8, 3) in the velo frame, or None for all."""
        xy = corners_velo[:, :2]
        centre = xy.mean(axis=0)
        rel = xy - centre
        # Distance from the sensor axis to the footprint (a parallelogram), by its nearest edge point.
        rho_min = _point_polygon_distance(-centre, _footprint(rel))
        if rho_min < 0.3:
            return None
        rho_max = float(np.max(np.linalg.norm(xy, axis=1)))
        z_lo, z_hi = float(corners_velo[:, 2].min()), float(corners_velo[:, 2].max())
        els = np.arctan2(np.array([z_lo, z_lo, z_hi, z_hi]), np.array([rho_min, rho_max, rho_min, rho_max]))
        beams = np.nonzero((self.elevation_rad >= els.min() - 1e-3) & (self.elevation_rad <= els.max() + 1e-3))[0]
        if beams.size == 0:
            return np.empty(0, dtype=np.int64)
        n_az = self.azimuth_rad.size
        step = 2 * np.pi / n_az
        az_c = float(np.arctan2(centre[1], centre[0]))
        rel_az = np.mod(np.arctan2(xy[:, 1], xy[:, 0]) - az_c + np.pi, 2 * np.pi) - np.pi
        lo = int(np.floor((az_c + rel_az.min() + np.pi) / step)) - 1
        hi = int(np.ceil((az_c + rel_az.max() + np.pi) / step)) + 1
        cols = np.unique(np.arange(lo, hi + 1) % n_az)
        return (beams[:, None] * n_az + cols[None, :]).ravel()


def _footprint(rel_xy: np.ndarray) -> np.ndarray:
    """(4, 2) convex footprint (counter-clockwise) of a box's 8 corners given relative to their centre."""
    ang = np.arctan2(rel_xy[:, 1], rel_xy[:, 0])
    order = np.argsort(ang)
    pts = rel_xy[order]
    # Top and bottom corners share x, y: keep one of each pair.
    keep = [0]
    for i in range(1, len(pts)):
        if np.linalg.norm(pts[i] - pts[keep[-1]]) > 1e-9:
            keep.append(i)
    return pts[keep]


def _point_polygon_distance(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from ``p`` (2,) to a convex polygon (K, 2) counter-clockwise; 0 inside."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    edge = b - a
    cross = edge[:, 0] * (p[1] - a[:, 1]) - edge[:, 1] * (p[0] - a[:, 0])
    if np.all(cross >= 0):
        return 0.0
    t = np.clip(np.sum((p - a) * edge, axis=1) / np.maximum(np.sum(edge * edge, axis=1), 1e-12), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * edge - p, axis=1)))


@dataclass(frozen=True)
class CameraLayout:
    """Unit ray directions in the camera-2 frame for every pixel centre (row-major, H * W)."""

    P2: np.ndarray
    dirs_cam: np.ndarray  # (H * W, 3)
    origin_cam: np.ndarray  # (3,) camera-2 centre in the rectified camera frame

    @staticmethod
    def from_P2(P2: np.ndarray, width: int = IMAGE_W, height: int = IMAGE_H) -> CameraLayout:
        K = P2[:, :3]
        K_inv = np.linalg.inv(K)
        v, u = np.mgrid[0:height, 0:width]
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1).astype(np.float64)
        rays = pix @ K_inv.T
        dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return CameraLayout(P2=P2, dirs_cam=dirs, origin_cam=-(K_inv @ P2[:, 3]))

    def window(self, corners_cam: np.ndarray) -> np.ndarray | None:
        """Pixel indices whose rays may meet a box with corners (8, 3) in the rectified camera frame (None: all)."""
        c2 = corners_cam - self.origin_cam  # camera-2 frame
        if np.all(c2[:, 2] < 0.05):
            return np.empty(0, dtype=np.int64)
        if np.any(c2[:, 2] < 0.05):
            return None
        # A convex box in front of the camera projects inside the hull of its projected corners.
        uvw = c2 @ self.P2[:, :3].T
        uv = uvw[:, :2] / uvw[:, 2:3]
        u0, v0 = np.floor(uv.min(axis=0)).astype(int)
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int)
        u0, u1 = max(u0, 0), min(u1, IMAGE_W - 1)
        v0, v1 = max(v0, 0), min(v1, IMAGE_H - 1)
        if u0 > u1 or v0 > v1:
            return np.empty(0, dtype=np.int64)
        rows = np.arange(v0, v1 + 1)
        cols = np.arange(u0, u1 + 1)
        return (rows[:, None] * IMAGE_W + cols[None, :]).ravel()


# ------------------------------------------------------------------------------------------------- textures
def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic lattice hash in [0, 1)."""
    h = (
        (ix.astype(np.uint64) * np.uint64(73856093))
        ^ (iy.astype(np.uint64) * np.uint64(19349663))
        ^ (iz.astype(np.uint64) * np.uint64(83492791))
        ^ np.uint64(seed * 2654435761 % (1 << 32))
    )
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(1 << 24)


def value_noise(p: np.ndarray, freq: float, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points ``p`` (N, 3) with ``freq`` cells per metre."""
    q = p * freq
    i = np.floor(q)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    out = np.zeros(p.shape[0])
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


@dataclass
class Surface:
    """Per-hit surface attributes used by both sensors (M hits)."""

    albedo: np.ndarray  # (M, 3) in [0, 1]
    reflectivity: np.ndarray  # (M,)
    dropout: np.ndarray  # (M,) extra dropout probability
    owner: np.ndarray  # (M,) agent id or -1


def surface(
    scene: Scene,
    frame: int,
    points_w: np.ndarray,
    prim: np.ndarray,
    prims: PrimitiveArrays,
    window_pitch: dict[int, tuple[float, float]],
) -> Surface:
    """Materials and textures at hit points ``points_w`` (M, 3) with primitive codes ``prim`` (M,).

    ``window_pitch`` maps the row of each building in ``prims`` to its window grid (horizontal, vertical pitch).
    """
    m = points_w.shape[0]
    albedo = np.zeros((m, 3))
    refl = np.zeros(m)
    drop = np.zeros(m)
    owner = np.full(m, -1, dtype=np.int64)
    mats = scene.materials

    # Ground: asphalt with lane markings, pavement with tiles.
    g = (prim == GROUND_ROAD) | (prim == GROUND_PAVEMENT)
    if np.any(g):
        pg = points_w[g]
        s, lat = scene.road.frenet(pg[:, :2])
        fine = value_noise(pg, 9.0, scene.seed + 1)
        coarse = value_noise(pg, 0.6, scene.seed + 2)
        road = prim[g] == GROUND_ROAD
        base = np.where(
            road[:, None],
            np.asarray(mats[MATERIAL_INDEX["road"]].rgb),
            np.asarray(mats[MATERIAL_INDEX["pavement"]].rgb),
        )
        shade = 0.75 + 0.3 * fine + 0.25 * (coarse - 0.5)
        lanes_half = scene.road.lanes_half_m
        on_line = np.zeros(pg.shape[0], dtype=bool)
        for k in range(-scene.road.lanes_per_direction, scene.road.lanes_per_direction + 1):
            centre_line = k * 3.3
            dashed = abs(centre_line) < lanes_half - 0.1
            near = np.abs(lat - centre_line) < (0.07 if dashed else 0.1)
            if dashed:
                near &= np.mod(s, 9.0) < 3.0
            on_line |= near & road
        tile = ~road & ((np.mod(s, 0.6) < 0.04) | (np.mod(lat, 0.6) < 0.04))
        shade = np.where(tile, shade * 0.8, shade)
        col = base * shade[:, None]
        col[on_line] = 0.85 + 0.1 * fine[on_line, None]
        albedo[g] = col
        refl[g] = np.where(
            road, mats[MATERIAL_INDEX["road"]].reflectivity, mats[MATERIAL_INDEX["pavement"]].reflectivity
        ) * (0.8 + 0.4 * fine)
        refl[g] = np.where(on_line, 0.65, refl[g])

    p_idx = np.nonzero(prim >= 0)[0]
    if p_idx.size:
        pid = prim[p_idx]
        pts = points_w[p_idx]
        own = prims.owner[pid]
        owner[p_idx] = own
        # Texture coordinates move with the surface: agent-local for agents, world for the static scene.
        local = pts.copy()
        for a in np.unique(own[own >= 0]):
            sel = own == a
            T = scene.agent_pose_world(scene.agents[int(a)], frame)
            local[sel] = (pts[sel] - T[:3, 3]) @ T[:3, :3]
        mat_id = prims.material[pid]
        for mid in np.unique(mat_id):
            sel = mat_id == mid
            mat = mats[int(mid)]
            q = local[sel]
            base = np.asarray(mat.rgb)
            r = mat.reflectivity * np.ones(q.shape[0])
            d = mat.dropout * np.ones(q.shape[0])
            if mat.texture == "leaves":
                n = value_noise(q, 7.0, scene.seed + 3)
                col = base * (0.55 + 0.9 * n)[:, None]
                d = d + 0.1 * n
            elif mat.texture == "paint":
                n = value_noise(q, 3.0, scene.seed + 4 + int(mid))
                col = base * (0.85 + 0.3 * n)[:, None] + 0.04
            elif mat.texture == "cloth":
                n = value_noise(q, 6.0, scene.seed + 5 + int(mid))
                col = base * (0.7 + 0.6 * n)[:, None]
            elif mat.texture == "glass":
                n = value_noise(q, 1.5, scene.seed + 6)
                col = base + 0.15 * n[:, None]
            elif mat.texture == "facade":
                n = value_noise(q, 4.0, scene.seed + 7 + int(mid))
                col = base * (0.8 + 0.35 * n)[:, None]
                col, r, d = _windows(scene, pid[sel], prims, pts[sel], col, r, d, window_pitch)
            else:
                n = value_noise(q, 5.0, scene.seed + 8)
                col = base * (0.85 + 0.3 * n)[:, None]
            albedo[p_idx[sel]] = col
            refl[p_idx[sel]] = r
            drop[p_idx[sel]] = d
    return Surface(albedo=np.clip(albedo, 0, 1), reflectivity=np.clip(refl, 0, 1), dropout=drop, owner=owner)


def _windows(
    scene: Scene,
    pid: np.ndarray,
    prims: PrimitiveArrays,
    pts: np.ndarray,
    col: np.ndarray,
    r: np.ndarray,
    d: np.ndarray,
    window_pitch: dict[int, tuple[float, float]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window grid on building facades: dark, reflective glass that the LiDAR mostly sees through."""
    col, r, d = col.copy(), r.copy(), d.copy()
    for b in np.unique(pid):
        if int(b) not in window_pitch:
            continue
        sel = pid == b
        c, s = np.cos(prims.yaw[b]), np.sin(prims.yaw[b])
        rel = pts[sel] - prims.centre[b]
        u_along = rel[:, 0] * c + rel[:, 1] * s
        v_across = -rel[:, 0] * s + rel[:, 1] * c
        half = prims.half[b]
        on_long_face = np.abs(np.abs(v_across) - half[1]) < 0.05
        u = np.where(on_long_face, u_along, v_across)
        # Buildings stand beyond the pavement, so their floor is the road plane plus the kerb.
        z = pts[sel, 2] - scene.ground.height(pts[sel, :2]) - scene.ground.kerb_m
        pu, pz = window_pitch[int(b)]
        fu = np.mod(u, pu) / pu
        fz = np.mod(z, pz) / pz
        win = (fu > 0.25) & (fu < 0.75) & (fz > 0.3) & (fz < 0.8) & (z > 3.0)
        shop = (z > 0.4) & (z < 2.6) & (np.mod(u, 2 * pu) / (2 * pu) > 0.15) & (np.mod(u, 2 * pu) / (2 * pu) < 0.85)
        glass = win | shop
        idx = np.nonzero(sel)[0][glass]
        col[idx] = np.array([0.16, 0.19, 0.24]) + 0.1 * col[idx]
        r[idx] = 0.05
        d[idx] = 0.6
    return col, r, d


def sky(dirs_w: np.ndarray) -> np.ndarray:
    """(N, 3) sky colour by elevation of world directions (N, 3)."""
    e = np.clip(dirs_w[:, 2], 0, 1)[:, None]
    horizon = np.array([0.80, 0.85, 0.90])
    zenith = np.array([0.40, 0.56, 0.82])
    return horizon * (1 - np.sqrt(e)) + zenith * np.sqrt(e)


# ------------------------------------------------------------------------------------------------ one frame
@dataclass
class FrameRender:
    """Everything rendered for one frame."""

    points_velo: np.ndarray  # (N, 4) float32 x, y, z, intensity
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 P2 projective depth, 0 = sky
    flow: np.ndarray  # (H, W, 2) float32 flow to frame t+1 (zeros on the last frame)
    flow_valid: np.ndarray  # (H, W) bool
    owner: np.ndarray  # (H, W) int64 agent id per pixel, -1 background, -2 sky
    T_w_cam: np.ndarray  # (4, 4)


def render_frame(
    scene: Scene, frame: int, rig: Rig, lidar: LidarLayout, camera: CameraLayout, rng: np.random.Generator
) -> FrameRender:
    """Ray-cast the LiDAR sweep and the camera image of ``frame``, with exact depth and flow."""
    T_w_velo = rig.T_w_velo(scene.ego_ground[frame])
    T_w_cam = rig.T_w_cam(scene.ego_ground[frame])
    prims, pitch = _prims_with_windows(scene, frame, T_w_velo[:3, 3])

    # --- LiDAR
    R_wv, o_v = T_w_velo[:3, :3], T_w_velo[:3, 3]
    dirs_w = lidar.dirs @ R_wv.T

    def lidar_window(corners_w: np.ndarray) -> np.ndarray | None:
        return lidar.window((corners_w - o_v) @ R_wv)

    hits = cast(o_v, dirs_w, prims, scene.ground, lidar_window, MAX_RANGE_M)
    points_velo = _lidar_points(scene, frame, hits, lidar, o_v, dirs_w, prims, pitch, rng)

    # --- Camera
    R_wc = T_w_cam[:3, :3]
    o_c = T_w_cam[:3, :3] @ camera.origin_cam + T_w_cam[:3, 3]
    cam_dirs_w = camera.dirs_cam @ R_wc.T
    T_cam_w = np.linalg.inv(T_w_cam)

    def cam_window(corners_w: np.ndarray) -> np.ndarray | None:
        return camera.window(corners_w @ T_cam_w[:3, :3].T + T_cam_w[:3, 3])

    chits = cast(o_c, cam_dirs_w, prims, scene.ground, cam_window, 400.0)
    image, owner, X_w = _shade(scene, frame, chits, o_c, cam_dirs_w, prims, pitch, rng)
    depth = np.where(np.isfinite(chits.t), chits.t * camera.dirs_cam[:, 2], 0.0).reshape(IMAGE_H, IMAGE_W)
    flow, valid = _exact_flow(scene, frame, rig, camera, X_w, owner, chits)
    return FrameRender(
        points_velo=points_velo,
        image=image,
        depth=depth.astype(np.float32),
        flow=flow,
        flow_valid=valid,
        owner=owner.reshape(IMAGE_H, IMAGE_W),
        T_w_cam=T_w_cam,
    )


def _prims_with_windows(
    scene: Scene, frame: int, centre_w: np.ndarray
) -> tuple[PrimitiveArrays, dict[int, tuple[float, float]]]:
    """Primitives for this frame; facade window pitches are re-keyed to the merged indices."""
    stat = scene.static.arrays()
    keep = np.nonzero(
        np.linalg.norm(stat.centre[:, :2] - centre_w[:2], axis=1) - stat.bounding_radius < MAX_RANGE_M + 10.0
    )[0]
    agents = scene.agent_primitives(frame).arrays()
    prims = PrimitiveArrays(
        kind=np.concatenate([stat.kind[keep], agents.kind]),
        centre=np.concatenate([stat.centre[keep], agents.centre]),
        half=np.concatenate([stat.half[keep], agents.half]),
        yaw=np.concatenate([stat.yaw[keep], agents.yaw]),
        material=np.concatenate([stat.material[keep], agents.material]),
        owner=np.concatenate([stat.owner[keep], agents.owner]),
    )
    pitch = {int(j): scene.window_pitch[int(i)] for j, i in enumerate(keep) if int(i) in scene.window_pitch}
    return prims, pitch


def _lidar_points(
    scene: Scene,
    frame: int,
    hits: Hits,
    lidar: LidarLayout,
    o_v: np.ndarray,
    dirs_w: np.ndarray,
    prims: PrimitiveArrays,
    pitch: dict[int, tuple[float, float]],
    rng: np.random.Generator,
) -> np.ndarray:
    ok = np.isfinite(hits.t) & (hits.prim != MISS)
    idx = np.nonzero(ok)[0]
    t = hits.t[idx]
    pts_w = o_v + t[:, None] * dirs_w[idx]
    surf = surface(scene, frame, pts_w, hits.prim[idx], prims, pitch)
    cos_inc = np.abs(np.sum(hits.normal[idx] * dirs_w[idx], axis=1))
    # Returns fade with range for dark surfaces and vanish at grazing incidence, as real LiDAR returns do.
    signal = surf.reflectivity * (0.35 + 0.65 * cos_inc) / (1.0 + (t / 60.0) ** 2)
    p_drop = 0.25 + surf.dropout + 0.5 * np.clip(1.0 - cos_inc / 0.12, 0, 1) + 0.4 * (signal < 0.012)
    keep = rng.uniform(size=idx.size) >= np.clip(p_drop, 0, 1)
    t_noisy = t + rng.normal(0.0, 0.02, size=t.size)
    intensity = np.clip(surf.reflectivity * (0.4 + 0.6 * cos_inc) + rng.normal(0, 0.02, t.size), 0, 0.99)
    pts_v = lidar.dirs[idx] * t_noisy[:, None]
    out = np.concatenate([pts_v, intensity[:, None]], axis=1)[keep]
    return out.astype(np.float32)


def _shade(
    scene: Scene,
    frame: int,
    hits: Hits,
    o_c: np.ndarray,
    dirs_w: np.ndarray,
    prims: PrimitiveArrays,
    pitch: dict[int, tuple[float, float]],
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hit = np.isfinite(hits.t)
    idx = np.nonzero(hit)[0]
    X_w = np.full((dirs_w.shape[0], 3), np.nan)
    X_w[idx] = o_c + hits.t[idx, None] * dirs_w[idx]
    surf = surface(scene, frame, X_w[idx], hits.prim[idx], prims, pitch)
    n = hits.normal[idx]
    # Normals face the viewer (ellipsoid and cylinder normals are outward already; boxes by construction).
    lambert = np.clip(n @ scene.sun, 0, 1)
    light = 0.42 + 0.62 * lambert
    rgb = sky(dirs_w)
    rgb[idx] = surf.albedo * light[:, None]
    owner = np.full(dirs_w.shape[0], -2, dtype=np.int64)
    owner[idx] = surf.owner
    img = rgb.reshape(IMAGE_H, IMAGE_W, 3)
    # A camera is not a ray caster: slight optical blur and sensor noise.
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6)
    img = img + rng.normal(0, 0.008, img.shape).astype(np.float32)
    image = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return image, owner, X_w


def _exact_flow(
    scene: Scene, frame: int, rig: Rig, camera: CameraLayout, X_w: np.ndarray, owner: np.ndarray, hits: Hits
) -> tuple[np.ndarray, np.ndarray]:
    """Flow of every pixel's surface point from frame t to t+1 (rigid motion of its owner), KITTI style."""
    flow = np.zeros((IMAGE_H * IMAGE_W, 2), dtype=np.float32)
    valid = np.zeros(IMAGE_H * IMAGE_W, dtype=bool)
    if frame + 1 >= scene.n_frames:
        return flow.reshape(IMAGE_H, IMAGE_W, 2), valid.reshape(IMAGE_H, IMAGE_W)
    hit = np.isfinite(hits.t)
    X_next = X_w.copy()
    for a in np.unique(owner[owner >= 0]):
        sel = owner == a
        agent = scene.agents[int(a)]
        T0 = scene.agent_pose_world(agent, frame)
        T1 = scene.agent_pose_world(agent, frame + 1)
        M = T1 @ np.linalg.inv(T0)
        X_next[sel] = X_w[sel] @ M[:3, :3].T + M[:3, 3]
    T_cam_w1 = np.linalg.inv(rig.T_w_cam(scene.ego_ground[frame + 1]))
    idx = np.nonzero(hit)[0]
    X_c1 = X_next[idx] @ T_cam_w1[:3, :3].T + T_cam_w1[:3, 3]
    uvw = X_c1 @ camera.P2[:, :3].T + camera.P2[:, 3]
    front = uvw[:, 2] > 0.1
    u1 = uvw[:, 0] / np.where(front, uvw[:, 2], 1.0)
    v1 = uvw[:, 1] / np.where(front, uvw[:, 2], 1.0)
    u0 = (idx % IMAGE_W).astype(np.float64)
    v0 = (idx // IMAGE_W).astype(np.float64)
    flow[idx, 0] = np.where(front, u1 - u0, 0.0)
    flow[idx, 1] = np.where(front, v1 - v0, 0.0)
    # KITTI's 16-bit encoding holds +-512 px; larger flows are marked invalid.
    valid[idx] = front & (np.abs(flow[idx, 0]) < 511) & (np.abs(flow[idx, 1]) < 511)
    return flow.reshape(IMAGE_H, IMAGE_W, 2), valid.reshape(IMAGE_H, IMAGE_W)
