"""Analytic ray casting against the synthetic street: the sensor model behind both the LiDAR and the camera.

The scene is a handful of primitive kinds that have closed-form ray intersections, all in the ``world`` frame
(z up): a sloped ground plane with a raised pavement, oriented boxes (buildings, car bodies, limbs), vertical
cylinders (poles, trunks) and oriented ellipsoids (tree crowns, heads, wheels). Rays come as one origin and a
grid of unit directions; each primitive is only tested against the rays inside its conservative angular or pixel
window (``windows`` callback), which is what keeps a 256k-ray scan and a 466k-pixel image at a fraction of a
second in numpy.

Output per ray: distance ``t`` (inf for a miss), the primitive index and the unit surface normal.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
_EPS = 1e-9


@dataclass
class Primitives:
    """A flat table of primitives, world frame.

    Every row is one primitive: ``kind`` (BOX, CYLINDER or ELLIPSOID), ``centre`` (3,) (for a cylinder: the
    centre of its axis), ``half`` (3,) half extents along the primitive's own x, y, z (cylinder: radius, radius,
    half height; ellipsoid: the three radii), ``yaw`` about world z, ``material`` (index into the material
    table) and ``owner`` (agent id, or -1 for the static background).
    """

    kind: list[int] = field(default_factory=list)
    centre: list[np.ndarray] = field(default_factory=list)
    half: list[np.ndarray] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    material: list[int] = field(default_factory=list)
    owner: list[int] = field(default_factory=list)

    def add(self, kind: int, centre: np.ndarray, half: np.ndarray, yaw: float, material: int, owner: int) -> None:
        self.kind.append(kind)
        self.centre.append(np.asarray(centre, dtype=np.float64))
        self.half.append(np.asarray(half, dtype=np.float64))
        self.yaw.append(float(yaw))
        self.material.append(int(material))
        self.owner.append(int(owner))

    def __len__(self) -> int:
        return len(self.kind)

    def arrays(self) -> PrimitiveArrays:
        n = len(self)
        return PrimitiveArrays(
            kind=np.asarray(self.kind, dtype=np.int64).reshape(n),
            centre=np.asarray(self.centre, dtype=np.float64).reshape(n, 3),
            half=np.asarray(self.half, dtype=np.float64).reshape(n, 3),
            yaw=np.asarray(self.yaw, dtype=np.float64).reshape(n),
            material=np.asarray(self.material, dtype=np.int64).reshape(n),
            owner=np.asarray(self.owner, dtype=np.int64).reshape(n),
        )


@dataclass(frozen=True)
class PrimitiveArrays:
    """Array form of :class:`Primitives` (P rows)."""

    kind: np.ndarray  # (P,)
    centre: np.ndarray  # (P, 3)
    half: np.ndarray  # (P, 3)
    yaw: np.ndarray  # (P,)
    material: np.ndarray  # (P,)
    owner: np.ndarray  # (P,)

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @property
    def bounding_radius(self) -> np.ndarray:
        """(P,) radius of a sphere around ``centre`` that contains the primitive."""
        return np.linalg.norm(self.half, axis=1)

    def corners(self) -> np.ndarray:
        """(P, 8, 3) world-frame corners of each primitive's oriented bounding box."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        local = signs[None] * self.half[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], axis=-1) + self.centre[:, None, :]


@dataclass(frozen=True)
class Ground:
    """The street surface: the plane ``z = gx * x + gy * y`` with a pavement ``kerb_m`` higher beyond the kerb.

    ``lateral_of(xy (N, 2)) -> (N,)`` gives each point's signed distance from the road centre line; points with
    ``|lateral| >= road_half_m`` are on the raised pavement/verge.
    """

    gx: float
    gy: float
    road_half_m: float
    kerb_m: float
    lateral_of: Callable[[np.ndarray], np.ndarray]

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N,) road-surface height under ``xy`` (N, 2), kerb excluded."""
        return self.gx * xy[..., 0] + self.gy * xy[..., 1]

    @property
    def normal(self) -> np.ndarray:
        n = np.array([-self.gx, -self.gy, 1.0])
        return n / np.linalg.norm(n)


@dataclass
class Hits:
    """Per-ray result of :func:`cast`: ``t`` (R,) distance along the unit ray (inf: miss), ``prim`` (R,) index of
    the primitive hit (-1: ground road surface, -2: ground pavement, -3: miss), ``normal`` (R, 3) world frame."""

    t: np.ndarray
    prim: np.ndarray
    normal: np.ndarray


GROUND_ROAD, GROUND_PAVEMENT, MISS = -1, -2, -3


def _intersect_ground(origin: np.ndarray, dirs: np.ndarray, ground: Ground, max_t: float) -> Hits:
    """Rays against the road plane and the raised pavement plane (the kerb face is approximated by the road)."""
    n_rays = dirs.shape[0]
    t_out = np.full(n_rays, np.inf)
    prim = np.full(n_rays, MISS, dtype=np.int64)
    denom = dirs[:, 2] - ground.gx * dirs[:, 0] - ground.gy * dirs[:, 1]
    down = denom < -1e-6
    idx = np.nonzero(down)[0]
    if idx.size:
        o_off = ground.gx * origin[0] + ground.gy * origin[1] - origin[2]
        t_road = o_off / denom[idx]
        t_pave = (o_off + ground.kerb_m) / denom[idx]
        p_road = origin[:2] + t_road[:, None] * dirs[idx, :2]
        p_pave = origin[:2] + t_pave[:, None] * dirs[idx, :2]
        on_road = np.abs(ground.lateral_of(p_road)) < ground.road_half_m
        on_pave = np.abs(ground.lateral_of(p_pave)) >= ground.road_half_m
        t = np.where(on_pave & ~on_road, t_pave, t_road)
        kind = np.where(on_pave & ~on_road, GROUND_PAVEMENT, GROUND_ROAD)
        # A ray that lands on the road plane beyond the kerb without meeting the pavement plane first hits the
        # kerb's vertical face: keep the road-plane distance but call it pavement.
        kind = np.where(~on_road & ~on_pave, GROUND_PAVEMENT, kind)
        ok = (t > 0) & (t < max_t)
        t_out[idx[ok]] = t[ok]
        prim[idx[ok]] = kind[ok]
    normal = np.broadcast_to(ground.normal, (n_rays, 3)).copy()
    return Hits(t=t_out, prim=prim, normal=normal)


def _local(origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray origin (3,) and directions (R, 3) in a primitive's frame (rotated by -yaw about z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot_t = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # R_z(yaw)^T
    return rot_t @ (origin - centre), dirs @ rot_t.T


def _to_world(normals_local: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return normals_local @ rot.T


def _intersect_box(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test in the box frame. Returns t (R,) (inf for a miss) and local normals (R, 3)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < _EPS, _EPS, d)
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    axis = np.argmax(t_near, axis=1)
    t_min = np.take_along_axis(t_near, axis[:, None], axis=1)[:, 0]
    t_max = np.min(t_far, axis=1)
    hit = (t_max >= t_min) & (t_min > 1e-6)
    t = np.where(hit, t_min, np.inf)
    normal = np.zeros_like(d)
    rows = np.arange(d.shape[0])
    normal[rows, axis] = -np.sign(d[rows, axis])
    return t, normal


def _intersect_cylinder(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertical cylinder (radius half[0], half height half[2]) with its top cap, in its own frame."""
    r, hz = half[0], half[2]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.maximum(a, _EPS))
    z_side = o[2] + t_side * d[:, 2]
    side_ok = (disc > 0) & (a > _EPS) & (t_side > 1e-6) & (np.abs(z_side) <= hz)
    t = np.where(side_ok, t_side, np.inf)
    normal = np.zeros_like(d)
    p = o[None, :2] + t_side[:, None] * d[:, :2]
    normal[:, :2] = p / r
    # Top cap, seen from above (the LiDAR looks down on bollards and short poles).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = (hz - o[2]) / np.where(np.abs(d[:, 2]) < _EPS, _EPS, d[:, 2])
    p_cap = o[None, :2] + t_cap[:, None] * d[:, :2]
    cap_ok = (o[2] > hz) & (t_cap > 1e-6) & (np.sum(p_cap**2, axis=1) <= r * r) & (t_cap < t)
    t = np.where(cap_ok, t_cap, t)
    normal[cap_ok] = (0.0, 0.0, 1.0)
    return t, normal


def _intersect_ellipsoid(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ellipsoid with radii ``half`` in its own frame."""
    os_ = o / half
    ds = d / half
    a = np.sum(ds * ds, axis=1)
    b = 2.0 * ds @ os_
    c = float(os_ @ os_) - 1.0
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    ok = (disc > 0) & (t > 1e-6)
    p = o[None, :] + np.where(ok, t, 0.0)[:, None] * d
    t = np.where(ok, t, np.inf)
    normal = p / (half * half)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), _EPS)
    return t, normal


_INTERSECT = {BOX: _intersect_box, CYLINDER: _intersect_cylinder, ELLIPSOID: _intersect_ellipsoid}


def cast(
    origin: np.ndarray,
    dirs: np.ndarray,
    prims: PrimitiveArrays,
    ground: Ground | None,
    windows: Callable[[np.ndarray], np.ndarray | None],
    max_t: float = np.inf,
) -> Hits:
    """Nearest hit of each ray.

    Args:
        origin: (3,) world-frame ray origin shared by all rays (the sensor centre).
        dirs: (R, 3) world-frame unit directions.
        prims: the primitives to test.
        ground: the street surface, or None for no ground.
        windows: ``windows(corners (8, 3)) -> indices of the rays that may meet the box with these world-frame
            corners`` (None: all rays, an empty array: none). Each sensor supplies its own, from its angular or pixel
            layout; every primitive passes its oriented bounding box.
        max_t: hits farther than this are misses.

    Returns:
        :class:`Hits` with one entry per ray.
    """
    if ground is not None:
        hits = _intersect_ground(origin, dirs, ground, max_t)
    else:
        n_rays = dirs.shape[0]
        hits = Hits(np.full(n_rays, np.inf), np.full(n_rays, MISS, dtype=np.int64), np.zeros((n_rays, 3)))
    corners = prims.corners()
    for p in range(len(prims)):
        idx = windows(corners[p])
        if idx is not None and idx.size == 0:
            continue
        sub = dirs if idx is None else dirs[idx]
        o_l, d_l = _local(origin, sub, prims.centre[p], prims.yaw[p])
        t, n_l = _INTERSECT[int(prims.kind[p])](o_l, d_l, prims.half[p])
        cur = hits.t if idx is None else hits.t[idx]
        better = (t < cur) & (t < max_t)
        if not np.any(better):
            continue
        sel = np.nonzero(better)[0] if idx is None else idx[better]
        hits.t[sel] = t[better]
        hits.prim[sel] = p
        hits.normal[sel] = _to_world(n_l[better], prims.yaw[p])
    return hits
