"""The headless renderer: PNG views of a :class:`~sct_viz.scene.FrameScene` with Open3D's offscreen renderer.

It draws exactly what the scene holds (points, the box layers gt/pred/pgt/missed, sampled-pixel markers, the
selected pixel's crops, tracked point sets and fitted boxes, its static crop when it is held, the BEV grid outline)
and loads nothing itself, so a PNG and the browser app (:mod:`sct_viz.app`) cannot disagree about where a box is or
which colour it has.

Views (all in the velo frame: x forward, y left, z up):

- ``chase``: perspective from behind and above the ego vehicle, eye (-12, 0, 9) looking at (15, 0, 0), vertical
  field of view 60 degrees;
- ``bev``: top-down, a narrow-angle (20 degrees, nearly orthographic) perspective from high above the middle of
  the BEV volume (2.5-40 m x +-18 m), up = +x so that forward is up in the image and left (+y) is on the left,
  like the BEV grid of docs/conventions.md; the height is chosen so that the volume (and a margin) fits the image;
- close-up (:meth:`SceneRenderer.render_close_up`): from ~8 m, looking at the selected pixel's crop centre.

:func:`project_to_pixels` applies the same camera (intrinsics from the field of view, extrinsics from the look-at)
to points, so tests and reports can say where a box must appear. Pixel coordinates follow docs/conventions.md:
integer values at pixel centres, ``u`` = column, ``v`` = row from the top.

Open3D is imported inside functions only (STYLE.md): importing this module costs nothing. One
:class:`SceneRenderer` owns one ``OffscreenRenderer`` and reuses it for every frame (creating one costs ~1.3 s,
and the first render another ~2 s on the CPU renderer, Mesa llvmpipe through Vulkan). Post-processing (tone
mapping) is switched off so that unlit colours come out exactly as the scene gives them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sct_viz.scene import (
    FN_COLOUR,
    FP_COLOUR,
    STATIC_CROP_COLOUR,
    TP_COLOUR,
    TYPE_COLOURS,
    Boxes,
    FrameScene,
    PixelDetail,
    class_score_colours,
    trace_markers,
)

View = Literal["chase", "bev"]

#: BEV volume (velo frame, metres) the ``bev`` camera must show: docs/conventions.md, "BEV grid".
BEV_X_RANGE_M = (2.5, 40.0)
BEV_Y_RANGE_M = (-18.0, 18.0)
GROUND_Z_M = -1.73  # the road, 1.73 m below the sensor

BACKGROUND = (30, 30, 30)  # dark grey: the height-coloured points and the yellow missed boxes stay visible
GRID_COLOUR = (170, 170, 170)


def line_width_units(width_px: float, fov_deg: float) -> float:
    """Open3D's ``unlitLine`` ``line_width`` that draws lines ``width_px`` pixels wide: measured on Open3D 0.20
    (CPU renderer) as ``width_px = 0.5 * line_width / tan(fov / 2)``, independent of image size and aspect."""
    return 2.0 * width_px * math.tan(math.radians(fov_deg) / 2)


@dataclass(frozen=True)
class Camera:
    """A perspective camera by look-at: ``eye`` and ``centre`` (velo frame, m), ``up`` direction and vertical
    field of view ``fov_deg``; ``near_m`` is the near clipping plane (the far plane is at infinity)."""

    eye: tuple[float, float, float]
    centre: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 60.0
    near_m: float = 0.1


CHASE_CAMERA = Camera(eye=(-12.0, 0.0, 9.0), centre=(15.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov_deg=60.0)


def bev_camera(width: int, height: int, fov_deg: float = 20.0, margin_m: float = 2.0) -> Camera:
    """Top-down camera above the middle of the BEV volume, high enough that the volume plus ``margin_m`` fits an
    image of ``width`` x ``height`` pixels at ground level (forward = up in the image, left = left)."""
    x0, x1 = BEV_X_RANGE_M
    y0, y1 = BEV_Y_RANGE_M
    half_x = (x1 - x0) / 2 + margin_m  # along the image's vertical axis
    half_y = (y1 - y0) / 2 + margin_m  # along the image's horizontal axis
    t = math.tan(math.radians(fov_deg) / 2)
    dist = max(half_x / t, half_y / (t * width / height))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return Camera(eye=(cx, cy, GROUND_Z_M + dist), centre=(cx, cy, GROUND_Z_M), up=(1.0, 0.0, 0.0), fov_deg=fov_deg)


def camera_for(view: View | Camera, width: int, height: int) -> Camera:
    """The :class:`Camera` of a named view at a given image size (a Camera is returned unchanged)."""
    if isinstance(view, Camera):
        return view
    if view == "chase":
        return CHASE_CAMERA
    if view == "bev":
        return bev_camera(width, height)
    raise ValueError(f"camera must be 'chase' or 'bev' (or a Camera), got {view!r}")


def close_up_camera(detail: PixelDetail, distance_m: float = 8.0) -> Camera:
    """Camera ``distance_m`` from the selected pixel's crop centre, behind it as seen from the sensor, raised by
    35 degrees and turned 25 degrees aside (so the cylinder's height and the tracks' motion both show)."""
    centre = np.asarray(detail.cylinders[0].centre if detail.cylinders else (10.0, 0.0, -0.73), float)
    azimuth = math.atan2(centre[1], centre[0]) + math.radians(25.0)
    elevation = math.radians(35.0)
    back = np.array([math.cos(azimuth), math.sin(azimuth), 0.0]) * math.cos(elevation)
    eye = centre - distance_m * back + np.array([0.0, 0.0, distance_m * math.sin(elevation)])
    return Camera(eye=tuple(float(v) for v in eye), centre=tuple(float(v) for v in centre), fov_deg=60.0)


# ------------------------------------------------------------------------------------------------ projection
def view_matrix(cam: Camera) -> np.ndarray:
    """(4, 4) world (velo) -> camera transform, OpenGL convention (camera looks along its -z, y up)."""
    eye, centre, up = (np.asarray(v, float) for v in (cam.eye, cam.centre, cam.up))
    f = centre - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-9:
        raise ValueError(f"camera up {cam.up} is parallel to the viewing direction {tuple(f)}")
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    V = np.eye(4)
    V[0, :3], V[1, :3], V[2, :3] = s, u, -f
    V[:3, 3] = -V[:3, :3] @ eye
    return V


def projection_matrix(cam: Camera, width: int, height: int) -> np.ndarray:
    """(4, 4) OpenGL perspective projection with a vertical field of view and an infinite far plane (what
    Open3D builds for ``set_projection(fov, aspect, near, inf, Vertical)``)."""
    f = 1.0 / math.tan(math.radians(cam.fov_deg) / 2)
    P = np.zeros((4, 4))
    P[0, 0] = f * height / width
    P[1, 1] = f
    P[2, 2] = -1.0
    P[2, 3] = -2.0 * cam.near_m
    P[3, 2] = -1.0
    return P


def project_to_pixels(
    points_velo: np.ndarray, camera: View | Camera, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Where velo-frame points appear in a rendered view.

    Args:
        points_velo: (N, 3) points.
        camera: "chase", "bev" or a :class:`Camera`.
        width, height: image size in pixels.

    Returns:
        ``uv`` (N, 2) float pixel coordinates (integer values at pixel centres; u = column, v = row from the top)
        and ``visible`` (N,) bool: in front of the near plane and inside the image.
    """
    cam = camera_for(camera, width, height)
    p = np.asarray(points_velo, float).reshape(-1, 3)
    pc = p @ view_matrix(cam)[:3, :3].T + view_matrix(cam)[:3, 3]
    depth = -pc[:, 2]
    front = depth > cam.near_m
    f = 1.0 / math.tan(math.radians(cam.fov_deg) / 2)
    d = np.where(front, depth, 1.0)
    x_ndc = f * height / width * pc[:, 0] / d
    y_ndc = f * pc[:, 1] / d
    u = (x_ndc + 1.0) / 2.0 * width - 0.5
    v = (1.0 - y_ndc) / 2.0 * height - 0.5
    uv = np.column_stack([u, v])
    visible = front & (u > -0.5) & (u < width - 0.5) & (v > -0.5) & (v < height - 0.5)
    return uv, visible


# ---------------------------------------------------------------------------------------- 2D helpers (cv2)
def placeholder(width: int, height: int, lines: list[str], background: tuple[int, int, int] = BACKGROUND) -> np.ndarray:
    """(height, width, 3) uint8 image with a note in its middle (a view that has nothing to show)."""
    import textwrap

    import cv2

    img = np.full((height, width, 3), background, np.uint8)
    scale = max(0.4, min(width, 2 * height) / 1400)
    chars = max(20, int(width / (19 * scale)))  # Hershey simplex glyphs are ~19 px wide at scale 1
    lines = [part for line in lines for part in (textwrap.wrap(line, chars) or [""])]
    y = height // 2 - 14 * len(lines) * scale
    for line in lines:
        (tw, th), _ = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(
            img, line, (max(4, (width - tw) // 2), int(y)), cv2.FONT_HERSHEY_SIMPLEX, scale, (230, 230, 230), 1, 16
        )
        y += th * 2.0
    return img


def _legend(img: np.ndarray, title: str, items: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """Title and colour key drawn into the top-left corner (in place)."""
    import cv2

    scale = max(0.4, img.shape[0] / 1400)
    line_h = int(22 * scale / 0.5)
    width = int(230 * scale / 0.5)
    height = line_h * (len(items) + 1) + 8
    corner = img[:height, :width]
    corner[:] = (corner * 0.35 + np.array(BACKGROUND) * 0.65).astype(np.uint8)
    cv2.putText(img, title, (6, line_h - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (240, 240, 240), 1, 16)
    for k, (text, colour) in enumerate(items, start=1):
        y = line_h * (k + 1) - 6
        cv2.rectangle(img, (8, y - line_h // 2), (8 + line_h // 2, y), colour, -1)
        cv2.putText(img, text, (14 + line_h // 2, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (220, 220, 220), 1, 16)
    return img


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055)


# --------------------------------------------------------------------------------------------- the renderer
@dataclass
class _Lines:
    """Segments gathered per line width before they become one Open3D LineSet."""

    segments: list[np.ndarray]
    colours: list[np.ndarray]

    def add(self, seg: np.ndarray, col: np.ndarray | tuple[int, int, int]) -> None:
        seg = np.asarray(seg, float).reshape(-1, 2, 3)
        if len(seg) == 0:
            return
        col = np.broadcast_to(np.asarray(col, np.uint8).reshape(-1, 3)[:, None, :], (len(seg), 2, 3))
        self.segments.append(seg)
        self.colours.append(col[:, 0])

    def add_boxes(self, boxes: Boxes) -> None:
        if len(boxes):
            seg, col = boxes.segments()
            self.add(seg, col[:, 0])


class SceneRenderer:
    """PNG views of FrameScenes with one reused Open3D ``OffscreenRenderer``.

    Args:
        width, height: image size in pixels.
        background: RGB 0-255 background.
        point_size_px: size of LiDAR points; markers and tracked points are drawn larger.
        annotate: draw a title and colour key into the top-left corner.
    """

    def __init__(
        self,
        width: int = 1280,
        height: int = 720,
        background: tuple[int, int, int] = BACKGROUND,
        point_size_px: float = 2.0,
        annotate: bool = True,
    ) -> None:
        if width < 16 or height < 16:
            raise ValueError(f"image size must be at least 16 x 16 pixels, got {width} x {height}")
        from open3d.visualization import rendering

        self.width, self.height = int(width), int(height)
        self.background = tuple(int(c) for c in background)
        self.point_size_px = float(point_size_px)
        self.annotate = annotate
        self._rendering = rendering
        self._renderer = rendering.OffscreenRenderer(self.width, self.height)
        scene = self._renderer.scene
        scene.view.set_post_processing(False)  # no tone mapping: unlit colours come out as given
        # With post-processing off the background is taken as sRGB and written linear: pre-compensate.
        bg = _linear_to_srgb(np.asarray(self.background, float) / 255.0)
        scene.set_background([*(float(c) for c in bg), 1.0])
        self._materials: dict[tuple[str, float], object] = {}
        self._camera = CHASE_CAMERA

    # --------------------------------------------------------------------------------------------- helpers
    def _material(self, shader: str, size: float) -> object:
        """Material of a point size or (for "unlitLine") a line width in pixels under the current camera."""
        if shader == "unlitLine":
            size = round(line_width_units(size, self._camera.fov_deg), 6)
        key = (shader, size)
        if key not in self._materials:
            m = self._rendering.MaterialRecord()
            m.shader = shader
            if shader == "unlitLine":
                m.line_width = float(size)
            else:
                m.point_size = float(size)
            self._materials[key] = m
        return self._materials[key]

    def _add_points(self, name: str, points: np.ndarray, colours: np.ndarray, size_px: float) -> None:
        import open3d as o3d

        if len(points) == 0:
            return
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)))
        pc.point.colors = o3d.core.Tensor(np.ascontiguousarray(np.asarray(colours, np.float32) / 255.0))
        self._renderer.scene.add_geometry(name, pc, self._material("defaultUnlit", size_px))

    def _add_lines(self, name: str, lines: _Lines, width_px: float) -> None:
        import open3d as o3d

        if not lines.segments:
            return
        seg = np.concatenate(lines.segments)
        col = np.concatenate(lines.colours).astype(np.float64) / 255.0
        ls = o3d.geometry.LineSet(
            o3d.utility.Vector3dVector(seg.reshape(-1, 3)),
            o3d.utility.Vector2iVector(np.arange(2 * len(seg), dtype=np.int32).reshape(-1, 2)),
        )
        ls.colors = o3d.utility.Vector3dVector(col)
        self._renderer.scene.add_geometry(name, ls, self._material("unlitLine", width_px))

    def _set_camera(self, cam: Camera) -> None:
        c = self._renderer.scene.camera
        c.set_projection(
            cam.fov_deg,
            self.width / self.height,
            cam.near_m,
            float("inf"),
            self._rendering.Camera.FovType.Vertical,
        )
        c.look_at(list(cam.centre), list(cam.eye), list(cam.up))

    def _begin(self, cam: Camera) -> None:
        """Clear the scene and set the camera (line widths depend on its field of view)."""
        self._renderer.scene.clear_geometry()
        self._camera = cam
        self._set_camera(cam)

    def _draw(self) -> np.ndarray:
        img = np.asarray(self._renderer.render_to_image())
        return np.ascontiguousarray(img[..., :3], dtype=np.uint8)

    def _detail(self, d: PixelDetail, thin: _Lines, thick: _Lines, prefix: str) -> None:
        for cyl in d.cylinders:
            thin.add(cyl.rings(), cyl.colour)
        for an, boxes in enumerate(d.boxes):
            (thick if an == d.chosen_anchor else thin).add_boxes(boxes)
        for an, sets in enumerate(d.tracked):
            cols = d.boxes[an].colours if an < len(d.boxes) else None
            for k, pts in enumerate(sets):
                if len(pts) == 0:
                    continue
                colour = cols[k] if cols is not None and k < len(cols) else np.array((255, 255, 255), np.uint8)
                self._add_points(f"{prefix}track_{an}_{k}", pts, np.tile(colour, (len(pts), 1)), 5.0)
        # Larger than the tracked points: it rings the k = 0 points it shares with them (as in the app).
        colour = np.array(STATIC_CROP_COLOUR, np.uint8)
        self._add_points(f"{prefix}static_crop", d.static_points, np.tile(colour, (len(d.static_points), 1)), 7.0)

    def _legend_items(self, fs: FrameScene) -> list[tuple[str, tuple[int, int, int]]]:
        items: list[tuple[str, tuple[int, int, int]]] = []
        if len(fs.gt):
            items.append(("GT (by class)", TYPE_COLOURS["Car"]))
        if (len(fs.pred) or len(fs.pgt)) and not fs.counts.get("labelled", True):
            # Nothing to compare with: the boxes carry their class and score, not TP / FP (scene.class_score_colours).
            car, score = np.array(["Car", "Car"]), np.array([1.0, 0.0])
            hi, lo = (tuple(int(v) for v in c) for c in class_score_colours(car, score))
            items += [("no labels: class, score 1", hi), ("score 0", lo)]
            if len(fs.pgt):
                items.append(
                    ("pseudo-GT (paler)", tuple(int(v) for v in class_score_colours(car[:1], score[:1], True)[0]))
                )
        elif len(fs.pred) or len(fs.pgt):
            items += [("TP (pred thick, pseudo-GT thin)", TP_COLOUR), ("FP", FP_COLOUR)]
        if len(fs.missed):
            items.append(("missed GT", FN_COLOUR))
        if len(fs.markers):
            # The scene's own marker colours of robust kappa 0 and 1 (high-set pixels).
            _, ends = trace_markers(
                {"centre_velo": np.zeros((2, 3)), "kappa_robust": np.array([0.0, 1.0]), "pixel_high": np.ones(2, bool)}
            )
            items += [(f"sampled pixel, kappa {k}", tuple(int(c) for c in ends[k])) for k in (0, 1)]
        return items

    # ------------------------------------------------------------------------------------------------- views
    def render_3d(self, fs: FrameScene, camera: View | Camera = "chase") -> np.ndarray:
        """(height, width, 3) uint8 RGB view of a frame: points, every box layer, markers, the selected pixel's
        crops / tracks / fitted boxes, the BEV grid outline."""
        self._begin(camera_for(camera, self.width, self.height))
        self._add_points("points", fs.points_velo, fs.point_colours, self.point_size_px)
        self._add_points("markers", fs.markers, fs.marker_colours, 3.0 * self.point_size_px)
        thin, normal, thick = _Lines([], []), _Lines([], []), _Lines([], [])
        thin.add(fs.grid, GRID_COLOUR)
        thin.add_boxes(fs.pgt)
        normal.add_boxes(fs.gt)
        normal.add_boxes(fs.pred)
        thick.add_boxes(fs.missed)
        if fs.detail is not None:
            self._detail(fs.detail, thin, thick, "")
        self._add_lines("lines_thin", thin, 1.0)
        self._add_lines("lines", normal, 2.0)
        self._add_lines("lines_thick", thick, 3.5)
        img = self._draw()
        if self.annotate:
            name = camera if isinstance(camera, str) else "camera"
            _legend(img, f"frame {fs.frame}  {name}", self._legend_items(fs))
        return img

    def render_close_up(self, fs: FrameScene, detail_row: int | None = None) -> np.ndarray:
        """(height, width, 3) uint8 RGB view centred on the selected pixel's cylinder from ~8 m: its crops per
        anchor, tracked point sets coloured by k, fitted box sequences (the chosen anchor's drawn thicker), the
        static crop of a held pixel (frame t's points its static box is fitted to), with the frame's points dimmed
        and its boxes for context.

        Args:
            fs: a scene built with ``selected_row`` (its ``detail``); without one the view is a placeholder note.
            detail_row: the trace row expected (checked against ``fs.detail.row``); None takes ``fs.detail``.
        """
        d = fs.detail
        if d is None:
            return placeholder(self.width, self.height, [f"frame {fs.frame}: no sampled pixel to show", *fs.notes])
        if detail_row is not None and d.row != detail_row:
            raise ValueError(
                f"scene of frame {fs.frame} holds pixel row {d.row}, not {detail_row}: "
                f"build it with frame_scene(..., selected_row={detail_row})"
            )
        self._begin(close_up_camera(d))
        self._add_points("points", fs.points_velo, (fs.point_colours * 0.45).astype(np.uint8), self.point_size_px)
        thin, normal, thick = _Lines([], []), _Lines([], []), _Lines([], [])
        thin.add_boxes(fs.gt)
        thin.add_boxes(fs.pgt)
        thin.add_boxes(fs.pred)
        self._detail(d, normal, thick, "")
        self._add_lines("lines_thin", thin, 1.0)
        self._add_lines("lines", normal, 1.5)
        self._add_lines("lines_thick", thick, 3.0)
        img = self._draw()
        if self.annotate:
            chosen = d.table[d.chosen_anchor]["anchor"] if 0 <= d.chosen_anchor < len(d.table) else "-"
            title = (
                f"frame {fs.frame}  pixel {d.pixel}  kappa {d.kappa_robust:.2f} (raw {d.kappa_raw:.2f})  "
                f"{d.status}  anchor {chosen}"
            )
            items = [(f"{c.label}: crop", c.colour) for c in d.cylinders]
            if d.boxes and len(d.boxes[0]):
                items += [(f"tracks, boxes k={k}", tuple(int(v) for v in c)) for k, c in enumerate(d.boxes[0].colours)]
            if len(d.static_points):
                items.append(("static crop (frame t)", STATIC_CROP_COLOUR))
            _legend(img, title, items)
        return img

    def close(self) -> None:
        """Release the Open3D renderer (also done when the object is garbage collected)."""
        if getattr(self, "_renderer", None) is not None:
            self._renderer.scene.clear_geometry()
            self._renderer = None

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def render_close_up(fs: FrameScene, detail_row: int | None = None, renderer: SceneRenderer | None = None) -> np.ndarray:
    """Close-up of the selected pixel (:meth:`SceneRenderer.render_close_up`); makes a 1280 x 720 renderer when
    none is given (pass one to render many frames: creating it costs ~1.3 s)."""
    if renderer is not None:
        return renderer.render_close_up(fs, detail_row)
    with SceneRenderer() as r:
        return r.render_close_up(fs, detail_row)


def write_png(path: str, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG (parent folders created).

    Encoded in memory and renamed into place, so a PNG at ``path`` is always whole: a killed render leaves the
    previous image or none, never a cut one.
    """
    import cv2

    from sct_core.outputs import atomic_write

    try:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    except cv2.error:  # an empty or malformed array: OpenCV raises instead of returning False
        ok = False
    if not ok:
        raise OSError(f"cannot encode {path} as PNG (image of shape {image.shape}, dtype {image.dtype})")
    atomic_write(path, lambda tmp: tmp.write_bytes(buf.tobytes()))
