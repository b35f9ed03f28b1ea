"""The synthetic street: road layout, static clutter, traffic and the ego trajectory, all seeded.

World frame: z up, metres; the road centre line starts near the origin heading +x. A scene is built once per
sequence (``make_scene``) and then posed per frame (``Scene.primitives_at``). Everything the sensors see is made
of the analytic primitives of :mod:`sct_core.synth.raycast`.

What is in a street, and why:

- a road with 1 or 2 lanes per direction, parking strips, kerbs and pavements, curves and 90-degree turns, on a
  gentle slope: the ego car drives, turns and stops;
- building facades (with gaps for side streets), street lights, sign posts, trees and bushes: static structure
  whose apparent motion is pure ego-motion, the background the method must reject;
- parked cars and standing pedestrians: mobile objects that do not move (the detector must still find them);
- moving cars (including convoys a car length apart), cyclists, walking pedestrians (in groups side by side),
  pedestrians crossing while the ego waits: the objects whose motion the method learns from, including the
  "close together, moving alike" case that the paper's size prior is for.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from sct_core.synth.raycast import BOX, CYLINDER, ELLIPSOID, Ground, Primitives

DT_S = 0.1  # KITTI records at 10 Hz
LANE_M = 3.3
PARKING_M = 2.2
KERB_M = 0.12
# The ego car's body about its IMU (the origin of ``Scene.ego_ground``): KITTI's Passat estate, 4.8 x 1.8 m, with
# the LiDAR about mid-roof and 0.81 m ahead of the IMU. No other road user may come within EGO_CLEARANCE_M of it:
# one placed on the ego would sit around the sensors and hide most of the scan.
EGO_FRONT_M = 3.2
EGO_REAR_M = 1.6
EGO_HALF_WIDTH_M = 0.9
EGO_CLEARANCE_M = 1.0
CYCLIST_SPAN_FRAMES = 80
"""Frames (8 s) per draw of the cyclists' count (:func:`make_scene`)."""


# --------------------------------------------------------------------------------------------------- materials
@dataclass(frozen=True)
class Material:
    """Surface properties shared by the camera (albedo, texture) and the LiDAR (reflectivity, dropout)."""

    name: str
    rgb: tuple[float, float, float]
    reflectivity: float
    texture: str  # "asphalt", "tiles", "facade", "leaves", "paint", "cloth", "plain", "glass"
    dropout: float = 0.0


BASE_MATERIALS: list[Material] = [
    Material("road", (0.33, 0.33, 0.34), 0.22, "asphalt"),
    Material("pavement", (0.58, 0.56, 0.53), 0.30, "tiles"),
    Material("pole", (0.45, 0.46, 0.48), 0.45, "plain"),
    Material("trunk", (0.32, 0.24, 0.16), 0.18, "leaves"),
    Material("leaves", (0.20, 0.38, 0.14), 0.12, "leaves", dropout=0.08),
    Material("glass", (0.12, 0.14, 0.17), 0.04, "glass", dropout=0.55),
    Material("tyre", (0.07, 0.07, 0.07), 0.05, "plain", dropout=0.2),
    Material("skin", (0.80, 0.62, 0.50), 0.25, "plain"),
    Material("sign", (0.85, 0.85, 0.90), 0.90, "plain"),
    Material("wall", (0.55, 0.50, 0.44), 0.28, "facade"),
]
MATERIAL_INDEX = {m.name: i for i, m in enumerate(BASE_MATERIALS)}

_FACADE_COLOURS = [
    (0.72, 0.62, 0.50),
    (0.62, 0.36, 0.28),
    (0.80, 0.78, 0.70),
    (0.55, 0.58, 0.62),
    (0.85, 0.74, 0.55),
]
_PAINT_COLOURS = [
    (0.80, 0.80, 0.82),
    (0.10, 0.10, 0.12),
    (0.55, 0.05, 0.06),
    (0.12, 0.20, 0.45),
    (0.45, 0.47, 0.50),
    (0.75, 0.70, 0.55),
    (0.15, 0.35, 0.20),
    (0.90, 0.90, 0.88),
]
_CLOTH_COLOURS = [
    (0.15, 0.15, 0.20),
    (0.35, 0.10, 0.10),
    (0.20, 0.30, 0.55),
    (0.55, 0.55, 0.50),
    (0.65, 0.45, 0.20),
    (0.10, 0.25, 0.15),
]


# -------------------------------------------------------------------------------------------------------- road
@dataclass(frozen=True)
class Road:
    """Centre line sampled every 0.5 m: arc length ``s`` (S,), position ``xy`` (S, 2), ``heading`` (S,) rad.

    The cross-section, left positive: oncoming lanes on ``(0, lanes_half_m]``, own lanes on ``[-lanes_half_m, 0)``,
    a parking strip on each side, the kerb at ``+-road_half_m`` and the pavement beyond it.
    """

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    lanes_per_direction: int
    pavement_m: float
    tree: cKDTree = field(repr=False, compare=False)
    raster: tuple[np.ndarray, float, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def lanes_half_m(self) -> float:
        return self.lanes_per_direction * LANE_M

    @property
    def road_half_m(self) -> float:
        return self.lanes_half_m + PARKING_M

    def at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points at arc length ``s`` (N,) and signed ``lateral`` offset (left positive): (xy (N, 2), heading (N,))."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        lat = np.broadcast_to(np.asarray(lateral, dtype=np.float64), s.shape)
        heading = np.interp(s, self.s, np.unwrap(self.heading))
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        nx, ny = -np.sin(heading), np.cos(heading)
        return np.stack([x + lat * nx, y + lat * ny], axis=-1), heading

    def frenet_exact(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (N,) of world points ``xy`` (N, 2), from the nearest sample."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _, i = self.tree.query(xy)
        d = xy - self.xy[i]
        h = self.heading[i]
        along = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
        lateral = -d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h)
        return self.s[i] + along, lateral

    def frenet(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`frenet_exact`, by bilinear lookup in a precomputed 0.5 m raster (mm-accurate on the street).

        The sensors ask this for every ground hit, hundreds of thousands per frame; a KD-tree query each time would
        dominate the frame time. Points outside the raster fall back to the exact query.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.raster is None:
            return self.frenet_exact(xy)
        origin, cell, grid = self.raster
        q = (xy - origin) / cell
        i0 = np.floor(q).astype(np.int64)
        inside = (i0[:, 0] >= 0) & (i0[:, 1] >= 0) & (i0[:, 0] < grid.shape[0] - 1) & (i0[:, 1] < grid.shape[1] - 1)
        s_out = np.empty(xy.shape[0])
        lat_out = np.empty(xy.shape[0])
        if not np.all(inside):
            s_ex, lat_ex = self.frenet_exact(xy[~inside])
            s_out[~inside], lat_out[~inside] = s_ex, lat_ex
        ii = i0[inside]
        f = q[inside] - ii
        g00 = grid[ii[:, 0], ii[:, 1]]
        g10 = grid[ii[:, 0] + 1, ii[:, 1]]
        g01 = grid[ii[:, 0], ii[:, 1] + 1]
        g11 = grid[ii[:, 0] + 1, ii[:, 1] + 1]
        fx, fy = f[:, :1], f[:, 1:]
        val = g00 * (1 - fx) * (1 - fy) + g10 * fx * (1 - fy) + g01 * (1 - fx) * fy + g11 * fx * fy
        s_out[inside], lat_out[inside] = val[:, 0], val[:, 1]
        return s_out, lat_out

    def with_raster(self, margin_m: float = 130.0, cell_m: float = 0.5) -> Road:
        """A copy with the Frenet raster built over the road's bounding box plus ``margin_m``."""
        lo = self.xy.min(axis=0) - margin_m
        hi = self.xy.max(axis=0) + margin_m
        n = np.ceil((hi - lo) / cell_m).astype(int) + 2
        gx, gy = np.meshgrid(lo[0] + cell_m * np.arange(n[0]), lo[1] + cell_m * np.arange(n[1]), indexing="ij")
        s_g, lat_g = self.frenet_exact(np.stack([gx.ravel(), gy.ravel()], axis=1))
        grid = np.stack([s_g, lat_g], axis=1).reshape(n[0], n[1], 2)
        return dataclasses.replace(self, raster=(lo, cell_m, grid))

    def lateral(self, xy: np.ndarray) -> np.ndarray:
        return self.frenet(xy)[1]


def make_road(rng: np.random.Generator, length_m: float, lanes_per_direction: int) -> Road:
    """A centre line from -60 m to ``length_m``: straight stretches, gentle bends and tight 90-degree turns."""
    ds = 0.5
    segments: list[tuple[float, float]] = [(60.0 + rng.uniform(20, 50), 0.0)]  # (length, curvature)
    total = segments[0][0]
    while total < length_m + 120.0:
        r = rng.uniform()
        if r < 0.45:
            seg = (rng.uniform(30, 90), 0.0)
        elif r < 0.75:
            radius = rng.uniform(80, 200)
            angle = rng.uniform(0.15, 0.45)
            seg = (radius * angle, rng.choice([-1, 1]) / radius)
        else:
            radius = rng.uniform(14, 24)
            seg = (radius * np.pi / 2, rng.choice([-1, 1]) / radius)
        segments.append(seg)
        total += seg[0]
    kappa = np.concatenate([np.full(int(round(length / ds)), k) for length, k in segments])
    s = -60.0 + ds * np.arange(kappa.size + 1)
    heading = np.concatenate([[0.0], np.cumsum(kappa) * ds])
    step = np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], axis=1) * ds
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    xy -= xy[np.searchsorted(s, 0.0)]
    return Road(
        s=s,
        xy=xy,
        heading=heading,
        lanes_per_direction=lanes_per_direction,
        pavement_m=float(rng.uniform(2.5, 4.0)),
        tree=cKDTree(xy),
    )


# ------------------------------------------------------------------------------------------------------ agents
AGENT_SIZES = {
    # (mean (l, w, h), std (l, w, h)): KITTI-like spreads around the paper's anchors.
    "Car": ((4.20, 1.76, 1.55), (0.35, 0.09, 0.09)),
    "Van": ((5.10, 1.95, 2.15), (0.35, 0.08, 0.12)),
    "Truck": ((9.50, 2.50, 3.30), (1.50, 0.10, 0.25)),
    "Cyclist": ((1.75, 0.60, 1.75), (0.10, 0.06, 0.07)),
    "Pedestrian": ((0.75, 0.62, 1.74), (0.15, 0.08, 0.09)),
}


@dataclass
class Agent:
    """One movable object over the whole sequence.

    ``poses`` (T, 3): bottom-centre x, y (world) and yaw (rad, length axis direction) per frame; ``dims`` (l, w, h).
    ``phase`` (T,): gait phase in radians for pedestrians and cyclists (legs and pedals move), else 0.
    """

    id: int
    type: str
    dims: np.ndarray
    poses: np.ndarray
    paint: int
    cloth: tuple[int, int]
    phase: np.ndarray
    parked: bool = False

    def speed_mps(self) -> np.ndarray:
        """(T,) ground speed from the poses (forward differences, the last frame repeats)."""
        v = np.linalg.norm(np.diff(self.poses[:, :2], axis=0), axis=1) / DT_S
        return np.concatenate([v, v[-1:]]) if v.size else np.zeros(1)


def _sample_dims(rng: np.random.Generator, kind: str) -> np.ndarray:
    mean, std = AGENT_SIZES[kind]
    dims = rng.normal(mean, std)
    return np.maximum(dims, np.asarray(mean) * 0.6)


def speed_profile(
    rng: np.random.Generator,
    n: int,
    cruise: float,
    stops: list[tuple[int, int]],
    accel: float = 1.5,
    decel: float = 2.5,
    v0: float | None = None,
) -> np.ndarray:
    """(n,) speeds in m/s: rate-limited tracking of a target that is ``cruise`` (gently wandering) or 0 in stops."""
    wander = np.cumsum(rng.normal(0.0, 0.05, n))
    target = np.clip(cruise + wander, 0.0, None)
    for start, length in stops:
        target[max(start, 0) : max(start + length, 0)] = 0.0
    v = np.empty(n)
    v[0] = target[0] if v0 is None else v0
    for k in range(1, n):
        # Anticipate a stop so that braking ends at the stop frame, as a driver does.
        upcoming = target[k : k + int(np.ceil(v[k - 1] / decel / DT_S)) + 1]
        goal = 0.0 if upcoming.size and np.any(upcoming == 0.0) else target[k]
        v[k] = v[k - 1] + np.clip(goal - v[k - 1], -decel * DT_S, accel * DT_S)
    return np.maximum(v, 0.0)


def _path_poses(road: Road, s: np.ndarray, lateral: np.ndarray, direction: int) -> np.ndarray:
    """(T, 3) poses of something driving along the road at arc length s (T,) and lateral (T,)."""
    xy, heading = road.at(s, lateral)
    # The heading follows the road plus the lateral drift (lane changes) and the driving direction.
    dlat = np.gradient(lateral) if lateral.size > 1 else np.zeros_like(lateral)
    dss = np.gradient(s) if s.size > 1 else np.ones_like(s)
    drift = np.arctan2(dlat, np.where(np.abs(dss) < 1e-6, 1e-6, np.abs(dss)))
    yaw = heading + (0.0 if direction > 0 else np.pi) + drift * direction
    return np.concatenate([xy, yaw[:, None]], axis=1)


# ------------------------------------------------------------------------------------------------------- scene
@dataclass
class Scene:
    """Everything needed to pose and render one sequence.

    ``ego_ground`` (T, 4, 4): the ego car's road-contact frame (x forward, z along the ground normal) per frame.
    """

    seq: str
    n_frames: int
    road: Road
    ground: Ground
    static: Primitives
    agents: list[Agent]
    ego_ground: np.ndarray
    ego_speed_mps: np.ndarray
    sun: np.ndarray
    window_pitch: dict[int, tuple[float, float]]
    materials: list[Material]
    seed: int

    def agent_primitives(self, frame: int) -> Primitives:
        """World-frame primitives of every agent at ``frame``."""
        prims = Primitives()
        for agent in self.agents:
            _agent_parts(prims, agent, frame, self.ground)
        return prims

    def agent_pose_world(self, agent: Agent, frame: int) -> np.ndarray:
        """(4, 4) world pose of the agent's bottom-centre frame at ``frame`` (upright, yaw only)."""
        x, y, yaw = agent.poses[frame]
        z = surface_height(self.ground, np.array([x, y]))
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = (x, y, z)
        return T


def _ground_frame(ground: Ground, xy: np.ndarray, yaw: float, lift: float) -> np.ndarray:
    """(4, 4) frame on the ground plane at ``xy`` with heading ``yaw`` and z along the plane normal."""
    n = ground.normal
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    fwd = fwd - n * (fwd @ n)
    fwd /= np.linalg.norm(fwd)
    left = np.cross(n, fwd)
    T = np.eye(4)
    T[:3, :3] = np.stack([fwd, left, n], axis=1)
    T[:3, 3] = (xy[0], xy[1], float(ground.height(xy)) + lift)
    return T


def _agent_parts(prims: Primitives, agent: Agent, frame: int, ground: Ground | None) -> None:
    """Append the agent's body parts (boxes, ellipsoids) posed at ``frame``; parts fill its label box exactly."""
    x, y, yaw = agent.poses[frame]
    z0 = 0.0 if ground is None else surface_height(ground, np.array([x, y]))
    l, w, h = agent.dims
    c, s = np.cos(yaw), np.sin(yaw)
    paint = agent.paint
    glass, tyre, skin = MATERIAL_INDEX["glass"], MATERIAL_INDEX["tyre"], MATERIAL_INDEX["skin"]
    parts: list[tuple[int, tuple[float, float, float], tuple[float, float, float], float, int]] = []
    if agent.type in ("Car", "Van"):
        body_top = 0.58 * h if agent.type == "Car" else 0.5 * h
        cabin_len = 0.52 * l if agent.type == "Car" else 0.78 * l
        cabin_off = -0.06 * l if agent.type == "Car" else -0.09 * l
        clear = 0.16 * h
        parts.append((BOX, (0.0, 0.0, (clear + body_top) / 2), (l / 2, w / 2, (body_top - clear) / 2), 0.0, paint))
        parts.append(
            (
                BOX,
                (cabin_off, 0.0, (body_top + h) / 2),
                (cabin_len / 2, 0.44 * w, (h - body_top) / 2),
                0.0,
                glass,
            )
        )
        # Roof over the glasshouse keeps the top LiDAR returns on paint.
        parts.append(
            (
                BOX,
                (cabin_off, 0.0, h - 0.02 * h),
                (cabin_len / 2 - 0.05, 0.44 * w - 0.03, 0.02 * h),
                0.0,
                paint,
            )
        )
        r_wheel = 0.17 * h + 0.08
        for fx in (0.34 * l, -0.34 * l):
            for fy in (w / 2 - 0.12, -w / 2 + 0.12):
                parts.append((ELLIPSOID, (fx, fy, r_wheel), (r_wheel, 0.12, r_wheel), 0.0, tyre))
    elif agent.type == "Truck":
        cab_len = 2.2
        parts.append((BOX, (l / 2 - cab_len / 2, 0.0, 0.55 * h), (cab_len / 2, w / 2, 0.45 * h), 0.0, paint))
        parts.append(
            (
                BOX,
                (l / 2 - cab_len / 2 + 0.3, 0.0, 0.8 * h),
                (cab_len / 2 - 0.29, w / 2 + 0.0, 0.1 * h),
                0.0,
                glass,
            )
        )
        parts.append(
            (
                BOX,
                (-cab_len / 2, 0.0, 0.58 * h),
                ((l - cab_len) / 2 - 0.1, w / 2, 0.42 * h),
                0.0,
                MATERIAL_INDEX["wall"],
            )
        )
        for fx in (0.38 * l, 0.0, -0.38 * l):
            parts.append((BOX, (fx, 0.0, 0.25), (0.5, w / 2 - 0.05, 0.25), 0.0, tyre))
    elif agent.type == "Pedestrian":
        swing = 0.5 * (l - 0.3) * np.sin(agent.phase[frame])
        leg_h = 0.47 * h
        scale_w = w / 0.62
        for sgn in (1.0, -1.0):
            # Legs swing in opposite phase along the walking direction: a non-rigid motion, as real gaits are.
            parts.append(
                (
                    BOX,
                    (sgn * swing, sgn * 0.1 * scale_w, leg_h / 2),
                    (0.07, 0.07, leg_h / 2),
                    0.0,
                    agent.cloth[1],
                )
            )
        parts.append((BOX, (0.0, 0.0, leg_h + 0.19 * h), (0.12, 0.22 * scale_w, 0.19 * h), 0.0, agent.cloth[0]))
        for sgn in (1.0, -1.0):
            parts.append(
                (
                    BOX,
                    (-sgn * swing * 0.4, sgn * (w / 2 - 0.05), leg_h + 0.2 * h),
                    (0.05, 0.05, 0.16 * h),
                    0.0,
                    agent.cloth[0],
                )
            )
        parts.append((ELLIPSOID, (0.0, 0.0, h - 0.065 * h), (0.1, 0.09, 0.065 * h), 0.0, skin))
    elif agent.type == "Cyclist":
        r_wheel = 0.34
        for fx in (l / 2 - r_wheel, -l / 2 + r_wheel):
            parts.append((ELLIPSOID, (fx, 0.0, r_wheel), (r_wheel, 0.03, r_wheel), 0.0, tyre))
        parts.append((BOX, (0.0, 0.0, 0.62), (0.45, 0.03, 0.12), 0.0, paint))
        pedal = 0.15 * np.sin(agent.phase[frame])
        for sgn in (1.0, -1.0):
            parts.append((BOX, (0.05 + sgn * pedal * 0.5, sgn * 0.12, 0.6), (0.06, 0.06, 0.3), 0.0, agent.cloth[1]))
        parts.append((BOX, (0.0, 0.0, 0.62 * h), (0.14, 0.2, 0.17 * h), -0.0, agent.cloth[0]))
        for sgn in (1.0, -1.0):
            parts.append((BOX, (0.3, sgn * (w / 2 - 0.05), 0.7 * h), (0.22, 0.04, 0.04), 0.0, agent.cloth[0]))
        parts.append((ELLIPSOID, (0.05, 0.0, h - 0.07 * h), (0.11, 0.1, 0.07 * h), 0.0, skin))
    for kind, (px, py, pz), half, dyaw, mat in parts:
        centre = np.array([x + c * px - s * py, y + s * px + c * py, z0 + pz])
        prims.add(kind, centre, np.asarray(half), yaw + dyaw, mat, agent.id)


def surface_height(ground: Ground, xy: np.ndarray) -> float:
    """Height (m) of whatever stands at world ``xy`` (2,): the road plane, plus the kerb on the pavement."""
    z = float(ground.height(xy))
    if abs(float(ground.lateral_of(xy.reshape(1, 2))[0])) >= ground.road_half_m:
        z += ground.kerb_m
    return z


# ------------------------------------------------------------------------------------------------ the builder
class _Placer:
    """Rejection sampling of footprints that must not overlap each other (BEV discs) or the carriageway."""

    def __init__(self, road: Road) -> None:
        self.road = road
        self.discs: list[tuple[float, float, float]] = []

    def free(self, xy: np.ndarray, radius: float, min_lateral: float) -> bool:
        probe = xy + radius * np.array(
            [[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [0.7, 0.7], [-0.7, -0.7], [0.7, -0.7], [-0.7, 0.7]]
        )
        if np.any(np.abs(self.road.lateral(probe)) < min_lateral):
            return False
        return all(np.hypot(xy[0] - x, xy[1] - y) > radius + r for x, y, r in self.discs)

    def take(self, xy: np.ndarray, radius: float) -> None:
        self.discs.append((float(xy[0]), float(xy[1]), radius))


def make_scene(seq: str, seq_index: int, n_frames: int, seed: int) -> Scene:
    """Build the scene of one sequence, deterministically from (seed, seq_index)."""
    rng = np.random.default_rng([seed, seq_index, 7])
    lanes = int(rng.choice([1, 2], p=[0.6, 0.4]))

    # Ego speed: cruise, sometimes a stop at a crossing, sometimes standing still for the whole start.
    cruise = rng.uniform(5.0, 10.0)
    stops: list[tuple[int, int]] = []
    style = rng.uniform()
    if style < 0.45:
        start = int(rng.uniform(0.25, 0.55) * n_frames)
        stops.append((start, int(rng.uniform(0.15, 0.3) * n_frames) + 8))
    elif style < 0.6:
        stops.append((0, int(0.4 * n_frames)))
    ego_v = speed_profile(rng, n_frames, cruise, stops, v0=0.0 if stops and stops[0][0] == 0 else cruise)
    ego_s = np.concatenate([[0.0], np.cumsum(ego_v[:-1]) * DT_S])
    road = make_road(rng, float(ego_s[-1]) + 10.0, lanes).with_raster()

    slope = rng.uniform(0.0, 0.03)
    slope_dir = rng.uniform(0, 2 * np.pi)
    ground = Ground(
        gx=slope * np.cos(slope_dir),
        gy=slope * np.sin(slope_dir),
        road_half_m=road.road_half_m,
        kerb_m=KERB_M,
        lateral_of=road.lateral,
    )

    materials = list(BASE_MATERIALS)

    def add_material(m: Material) -> int:
        materials.append(m)
        return len(materials) - 1

    ego_lat = -LANE_M / 2
    ego_xy, ego_heading = road.at(ego_s, ego_lat)
    ego_ground = np.stack([_ground_frame(ground, ego_xy[k], float(ego_heading[k]), 0.0) for k in range(n_frames)])

    static = Primitives()
    window_pitch: dict[int, tuple[float, float]] = {}
    placer = _Placer(road)
    s_lo, s_hi = -50.0, float(ego_s[-1]) + 110.0
    rh = road.road_half_m

    # Buildings along both sides, with gaps (side streets, yards) and varied set-backs.
    for side in (1.0, -1.0):
        s_cur = s_lo
        while s_cur < s_hi:
            length = rng.uniform(8.0, 22.0)
            if rng.uniform() < 0.18:
                s_cur += rng.uniform(8.0, 18.0)  # a gap
                continue
            depth = rng.uniform(8.0, 14.0)
            height = rng.uniform(6.0, 18.0)
            setback = rng.uniform(0.0, 2.5)
            lat = side * (rh + road.pavement_m + setback + depth / 2)
            xy, hd = road.at(np.array([s_cur + length / 2]), lat)
            corners = xy[0] + _rect(length, depth, float(hd[0]))
            lat_c = road.lateral(corners)
            if np.all(np.abs(lat_c) > rh + road.pavement_m - 0.2) and np.all(np.sign(lat_c) == side):
                mat = add_material(
                    Material(
                        "facade",
                        _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))],
                        float(rng.uniform(0.2, 0.45)),
                        "facade",
                    )
                )
                idx = len(static)
                static.add(
                    BOX,
                    np.array([xy[0, 0], xy[0, 1], height / 2 - 1.0]),
                    np.array([length / 2, depth / 2, height / 2 + 1.0]),
                    float(hd[0]),
                    mat,
                    -1,
                )
                window_pitch[idx] = (rng.uniform(2.4, 3.6), rng.uniform(2.8, 3.4))
            s_cur += length + rng.uniform(0.0, 1.0)

    # Street lights and sign posts on the kerb line; trees and bushes on the pavement.
    for side in (1.0, -1.0):
        s_cur = s_lo + rng.uniform(0, 10)
        while s_cur < s_hi:
            lat = side * (rh + 0.5)
            xy, hd = road.at(np.array([s_cur]), lat)
            if placer.free(xy[0], 0.4, rh + 0.2):
                placer.take(xy[0], 0.4)
                h = rng.uniform(5.0, 7.5)
                z = float(ground.height(xy[0])) + KERB_M
                static.add(
                    CYLINDER,
                    np.array([xy[0, 0], xy[0, 1], z + h / 2]),
                    np.array([0.09, 0.09, h / 2]),
                    0.0,
                    MATERIAL_INDEX["pole"],
                    -1,
                )
                head = xy[0] + np.array([-np.sin(hd[0]), np.cos(hd[0])]) * (-side * 0.8)
                static.add(
                    BOX,
                    np.array([head[0], head[1], z + h]),
                    np.array([0.9, 0.2, 0.08]),
                    float(hd[0]) + np.pi / 2,
                    MATERIAL_INDEX["pole"],
                    -1,
                )
            s_cur += rng.uniform(20.0, 35.0)
        s_cur = s_lo + rng.uniform(0, 8)
        while s_cur < s_hi:
            kind = rng.uniform()
            lat = side * (rh + rng.uniform(0.6, road.pavement_m - 0.5))
            xy, _ = road.at(np.array([s_cur]), lat)
            z = float(ground.height(xy[0])) + KERB_M
            if kind < 0.45 and placer.free(xy[0], 1.0, rh + 0.3):
                placer.take(xy[0], 1.0)
                trunk_h = rng.uniform(2.0, 3.2)
                crown = rng.uniform(1.4, 2.6)
                static.add(
                    CYLINDER,
                    np.array([xy[0, 0], xy[0, 1], z + trunk_h / 2]),
                    np.array([0.17, 0.17, trunk_h / 2]),
                    0.0,
                    MATERIAL_INDEX["trunk"],
                    -1,
                )
                static.add(
                    ELLIPSOID,
                    np.array([xy[0, 0], xy[0, 1], z + trunk_h + crown * 0.8]),
                    np.array([crown, crown * rng.uniform(0.85, 1.0), crown * rng.uniform(0.9, 1.3)]),
                    float(rng.uniform(0, np.pi)),
                    MATERIAL_INDEX["leaves"],
                    -1,
                )
            elif kind < 0.6 and placer.free(xy[0], 0.3, rh + 0.2):
                placer.take(xy[0], 0.3)
                static.add(
                    CYLINDER,
                    np.array([xy[0, 0], xy[0, 1], z + 1.2]),
                    np.array([0.04, 0.04, 1.2]),
                    0.0,
                    MATERIAL_INDEX["pole"],
                    -1,
                )
                static.add(
                    BOX,
                    np.array([xy[0, 0], xy[0, 1], z + 2.5]),
                    np.array([0.03, 0.3, 0.3]),
                    float(rng.uniform(0, np.pi)),
                    MATERIAL_INDEX["sign"],
                    -1,
                )
            elif kind < 0.8:
                bush_lat = side * (rh + road.pavement_m - 0.4)
                bxy, _ = road.at(np.array([s_cur]), bush_lat)
                if placer.free(bxy[0], 0.9, rh + 0.5):
                    placer.take(bxy[0], 0.9)
                    r = rng.uniform(0.5, 1.1)
                    static.add(
                        ELLIPSOID,
                        np.array([bxy[0, 0], bxy[0, 1], z + r * 0.6]),
                        np.array([r * 1.4, r, r * 0.8]),
                        float(rng.uniform(0, np.pi)),
                        MATERIAL_INDEX["leaves"],
                        -1,
                    )
            s_cur += rng.uniform(4.0, 12.0)

    agents: list[Agent] = []

    def new_agent(kind: str, poses: np.ndarray, parked: bool = False, dims: np.ndarray | None = None) -> Agent:
        if dims is None:
            dims = _sample_dims(rng, kind)
        if kind in ("Car", "Van", "Truck"):
            paint = add_material(
                Material(
                    "paint",
                    _PAINT_COLOURS[rng.integers(len(_PAINT_COLOURS))],
                    float(rng.uniform(0.15, 0.6)),
                    "paint",
                )
            )
        else:
            paint = add_material(Material("frame", _PAINT_COLOURS[rng.integers(len(_PAINT_COLOURS))], 0.4, "plain"))
        cloth = tuple(
            add_material(
                Material(
                    "cloth",
                    _CLOTH_COLOURS[rng.integers(len(_CLOTH_COLOURS))],
                    float(rng.uniform(0.1, 0.35)),
                    "cloth",
                )
            )
            for _ in range(2)
        )
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
        stride = 1.4 if kind == "Pedestrian" else 2.0
        phase = 2 * np.pi * dist / stride + rng.uniform(0, 2 * np.pi)
        agent = Agent(
            id=len(agents),
            type=kind,
            dims=dims,
            poses=poses,
            paint=paint,
            cloth=(cloth[0], cloth[1]),
            phase=phase,
            parked=parked,
        )
        agents.append(agent)
        return agent

    frames = np.arange(n_frames)

    # Parked cars in the parking strips, bumper to bumper with gaps, both ways round.
    for side in (1.0, -1.0):
        s_cur = s_lo + rng.uniform(0, 15)
        while s_cur < s_hi - 20:
            if rng.uniform() < 0.35:
                s_cur += rng.uniform(6, 25)
                continue
            kind = "Van" if rng.uniform() < 0.15 else "Car"
            dims = _sample_dims(rng, kind)
            lat = side * (road.lanes_half_m + PARKING_M / 2 + rng.normal(0, 0.1))
            s_mid = s_cur + dims[0] / 2
            xy, hd = road.at(np.array([s_mid]), lat)
            yaw = float(hd[0]) + (np.pi if rng.uniform() < 0.3 else 0.0) + rng.normal(0, 0.03)
            if placer.free(xy[0], 0.5 * dims[0] - 0.2, 0.0):
                poses = np.repeat(np.array([[xy[0, 0], xy[0, 1], yaw]]), n_frames, axis=0)
                new_agent(kind, poses, parked=True, dims=dims)
            s_cur += dims[0] + rng.uniform(0.6, 2.5)

    def clear_of_ego(s_path: np.ndarray, lat: np.ndarray, dims: np.ndarray) -> bool:
        """Whether a road user at arc length ``s_path`` (T,) and lateral ``lat`` (T,) with ``dims`` (l, w, h)
        keeps clear of the ego car's body in every frame."""
        ds = s_path - ego_s
        along = np.where(ds >= 0, ds - EGO_FRONT_M, -ds - EGO_REAR_M) - dims[0] / 2
        across = np.abs(lat - ego_lat) - dims[1] / 2 - EGO_HALF_WIDTH_M
        return bool(np.all((along > EGO_CLEARANCE_M) | (across > 0.1)))

    # Traffic in the ego's direction: a lead convoy pulling away, a follower dropping back, and a second lane.
    # A convoy member that would drive into the ego (a lead convoy starting close, its last cars behind) is left
    # out; the gap it leaves stays.
    def convoy(lateral: float, s_start: float, direction: int, v: np.ndarray, count: int, kinds: list[str]) -> None:
        s_front = s_start
        for m in range(count):
            kind = kinds[m % len(kinds)]
            dims = _sample_dims(rng, kind)
            s_mid = s_front - direction * dims[0] / 2
            s_path = s_mid + direction * np.concatenate([[0.0], np.cumsum(v[:-1]) * DT_S])
            lat = np.full(n_frames, lateral + rng.normal(0, 0.12))
            if clear_of_ego(s_path, lat, dims):
                new_agent(kind, _path_poses(road, s_path, lat, direction), dims=dims)
            s_front = s_mid - direction * (dims[0] / 2 + rng.uniform(1.2, 4.0))

    delta = rng.uniform(0.4, 2.5)
    lead_v = ego_v + delta * np.clip(frames / 20.0, 0, 1)
    convoy(
        ego_lat,
        float(rng.uniform(9, 25)),
        1,
        lead_v,
        int(rng.integers(1, 4)),
        ["Car", "Car", "Van"] if rng.uniform() < 0.3 else ["Car"],
    )
    if rng.uniform() < 0.6:
        follow_v = np.maximum(ego_v - rng.uniform(0.3, 1.5), 0.0)
        convoy(ego_lat, float(-rng.uniform(8, 16)), 1, follow_v, int(rng.integers(1, 3)), ["Car"])
    if lanes == 2:
        v2 = speed_profile(rng, n_frames, rng.uniform(6, 13), [])
        convoy(
            -1.5 * LANE_M,
            float(rng.uniform(-20, 40)),
            1,
            v2,
            int(rng.integers(1, 4)),
            ["Car", "Truck", "Car"],
        )

    # Oncoming traffic, spread along the road so it keeps arriving.
    for lane in range(lanes):
        lat = (lane + 0.5) * LANE_M
        n_groups = int(rng.integers(2, 5))
        for _ in range(n_groups):
            v = speed_profile(rng, n_frames, rng.uniform(6, 13), [])
            s_start = float(rng.uniform(15, 40 + ego_s[-1] + 60 + 1.1 * v.sum() * DT_S))
            kinds = ["Car"] if rng.uniform() < 0.7 else ["Car", "Van"]
            convoy(lat, s_start, -1, v, int(rng.integers(1, 3)), kinds)

    # Cyclists along the lane edges: 1-3 per 8 s of driving, so that a long sequence sees as many as a short one
    # (a sequence of fewer than 120 frames, like 0010 and 0011, draws once).
    spans = max(1, int(n_frames / CYCLIST_SPAN_FRAMES + 0.5))
    for _ in range(sum(int(rng.integers(1, 4)) for _ in range(spans))):
        direction = int(rng.choice([1, -1]))
        lat = direction * -(road.lanes_half_m - 0.3)  # room for the ego to pass it on a one-lane road
        v = speed_profile(rng, n_frames, rng.uniform(3.0, 6.0), [])
        s0 = float(rng.uniform(-10, 60 + ego_s[-1])) if direction > 0 else float(rng.uniform(20, 90 + ego_s[-1]))
        s_path = s0 + direction * np.concatenate([[0.0], np.cumsum(v[:-1]) * DT_S])
        if clear_of_ego(s_path, np.full(n_frames, lat), np.asarray(AGENT_SIZES["Cyclist"][0])):  # the ego passes it
            new_agent("Cyclist", _path_poses(road, s_path, np.full(n_frames, lat), direction))

    # Pedestrians on the pavements: alone or in groups walking side by side, some standing, some stop-and-go.
    # They are rare, as on KITTI's streets: in the real labels of 0000-0009, 0.05 of the GT objects in the
    # evaluation region are pedestrians, in 0.10 of the frames (benchmarks/split_composition.py).
    for side in (1.0, -1.0):
        for _ in range(int(rng.integers(0, 2))):
            direction = int(rng.choice([1, -1]))
            group = int(rng.choice([1, 1, 2, 2, 3]))
            standing = rng.uniform() < 0.2
            v = (
                np.zeros(n_frames)
                if standing
                else speed_profile(
                    rng,
                    n_frames,
                    rng.uniform(0.9, 1.6),
                    [(int(rng.integers(0, n_frames)), int(rng.integers(5, 20)))] if rng.uniform() < 0.3 else [],
                    accel=0.8,
                    decel=1.2,
                )
            )
            s0 = float(rng.uniform(-5, 70 + ego_s[-1]))
            base_lat = side * (rh + rng.uniform(0.9, max(1.0, road.pavement_m - 0.9)))
            s_path = s0 + direction * np.concatenate([[0.0], np.cumsum(v[:-1]) * DT_S])
            for g in range(group):
                lat = np.full(n_frames, base_lat - side * g * rng.uniform(0.55, 0.75))
                new_agent("Pedestrian", _path_poses(road, s_path + rng.normal(0, 0.15), lat, direction))

    # Pedestrians crossing in front of a waiting ego car.
    if stops and stops[0][0] > 0:
        stop_frame = stops[0][0]
        s_cross = float(ego_s[min(stop_frame, n_frames - 1)]) + rng.uniform(6.0, 10.0)
        for _ in range(int(rng.integers(1, 3))):
            direction = int(rng.choice([1, -1]))
            t0 = stop_frame + int(rng.integers(0, 10))
            speed = rng.uniform(1.1, 1.6)
            lat = -direction * (rh + 0.8) + direction * speed * DT_S * np.clip(frames - t0, 0, None)
            lat = np.clip(lat, -(rh + 1.5), rh + 1.5)
            s_ped = np.full(n_frames, s_cross + rng.normal(0, 1.0))
            xy, hd = road.at(s_ped, lat)
            yaw = hd + direction * np.pi / 2
            # One still on the ego's lane when the ego drives on is left out (the ego does not wait for it).
            if clear_of_ego(s_ped, lat, np.asarray(AGENT_SIZES["Pedestrian"][0])):
                new_agent("Pedestrian", np.concatenate([xy, yaw[:, None]], axis=1))

    sun = np.array([np.cos(rng.uniform(0, 2 * np.pi)), np.sin(rng.uniform(0, 2 * np.pi)), rng.uniform(0.6, 1.4)])
    sun /= np.linalg.norm(sun)
    return Scene(
        seq=seq,
        n_frames=n_frames,
        road=road,
        ground=ground,
        static=static,
        agents=agents,
        ego_ground=ego_ground,
        ego_speed_mps=ego_v,
        sun=sun,
        window_pitch=window_pitch,
        materials=materials,
        seed=seed,
    )


def _rect(length: float, width: float, yaw: float) -> np.ndarray:
    """(4, 2) footprint corners of a rectangle centred at the origin."""
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return pts @ np.array([[c, s], [-s, c]])
