"""One scene description for both renderers: what a frame looks like, as plain arrays (no viser, no Open3D).

A :class:`FrameScene` holds coloured points and coloured box edges in the velo frame, plus the camera image with
its 2D boxes. The viser app and the headless renderer draw exactly this, so the browser and a PNG report cannot
disagree about where a box is or which colour it has.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sct_core import kitti
from sct_core.geometry import box_corners_velo, boxes_cam_to_velo

#: Box colours per KITTI type (RGB, 0-255).
TYPE_COLOURS: dict[str, tuple[int, int, int]] = {
    "Car": (255, 140, 0),
    "Van": (255, 200, 0),
    "Truck": (200, 120, 40),
    "Tram": (200, 120, 40),
    "Pedestrian": (230, 40, 200),
    "Person_sitting": (230, 40, 200),
    "Cyclist": (40, 200, 255),
    "Misc": (160, 160, 160),
    "DontCare": (120, 120, 120),
}
# The 12 edges of a box in the corner order of docs/conventions.md, plus a heading tick on the front face.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7], [0, 5], [1, 4]]
)


@dataclass
class Boxes:
    """N boxes to draw: ``corners`` (N, 8, 3) velo frame, ``colours`` (N, 3) uint8, ``texts`` per box."""

    corners: np.ndarray
    colours: np.ndarray
    texts: list[str] = field(default_factory=list)

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """(N * 14, 2, 3) line segments and (N * 14, 2, 3) uint8 colours of every box edge."""
        seg = self.corners[:, BOX_EDGES]  # (N, 14, 2, 3)
        col = np.broadcast_to(self.colours[:, None, None, :], (*seg.shape[:3], 3))
        return seg.reshape(-1, 2, 3), col.reshape(-1, 2, 3).astype(np.uint8)


@dataclass
class FrameScene:
    """Everything drawn for one frame."""

    frame: int
    points_velo: np.ndarray  # (N, 3) float32
    point_colours: np.ndarray  # (N, 3) uint8
    gt: Boxes
    image: np.ndarray | None  # (H, W, 3) uint8 with the 2D boxes drawn, or None without images
    notes: list[str] = field(default_factory=list)


def height_colours(points_velo: np.ndarray, z_min: float = -2.5, z_max: float = 1.5) -> np.ndarray:
    """(N, 3) uint8 turbo-like colours by height z (velo frame): blue low, red high."""
    t = np.clip((points_velo[:, 2] - z_min) / (z_max - z_min), 0.0, 1.0)
    r = np.clip(1.5 - np.abs(4.0 * t - 3.0), 0, 1)
    g = np.clip(1.5 - np.abs(4.0 * t - 2.0), 0, 1)
    b = np.clip(1.5 - np.abs(4.0 * t - 1.0), 0, 1)
    return (np.stack([r, g, b], axis=1) * 255).astype(np.uint8)


def gt_boxes(labels: kitti.Labels, calib: kitti.Calib) -> Boxes:
    """KITTI labels of one frame as velo-frame boxes (DontCare regions have no 3D box and are left out)."""
    obj = labels.select(~labels.dontcare)
    if len(obj) == 0:
        return Boxes(np.zeros((0, 8, 3)), np.zeros((0, 3), np.uint8), [])
    corners = box_corners_velo(boxes_cam_to_velo(obj.boxes_cam, calib.T_velo_cam))
    colours = np.array([TYPE_COLOURS.get(str(t), (255, 255, 255)) for t in obj.type], dtype=np.uint8)
    texts = [f"{t} #{tid}" for t, tid in zip(obj.type, obj.track_id, strict=True)]
    return Boxes(corners, colours, texts)


def draw_2d_boxes(image: np.ndarray, labels: kitti.Labels) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 RGB with each label's 2D box outlined in its type colour."""
    import cv2

    out = image.copy()
    for box, t in zip(labels.bbox, labels.type, strict=True):
        if not np.all(np.isfinite(box)):
            continue
        l, top, r, b = (int(round(v)) for v in box)
        cv2.rectangle(out, (l, top), (r, b), TYPE_COLOURS.get(str(t), (255, 255, 255)), 2 if t != "DontCare" else 1)
    return out


def frame_scene(seq: kitti.TrackingSequence, frame: int) -> FrameScene:
    """Load one frame (only that frame) and describe it; missing modalities become notes, not errors."""
    notes: list[str] = []
    scan = seq.velodyne(frame)
    pts = scan.points[:, :3]
    labels = seq.labels.at_frame(frame) if seq.has_labels else kitti.Labels.empty()
    if not seq.has_labels:
        notes.append(f"no labels: {seq.label_path} is missing, GT layer off")
    gt = gt_boxes(labels, seq.calib)
    image = None
    if seq.image_path(frame).is_file():
        image = draw_2d_boxes(seq.image(frame), labels)
    else:
        notes.append(f"no image: {seq.image_path(frame)} is missing, camera panel off")
    return FrameScene(frame, pts.astype(np.float32), height_colours(pts), gt, image, notes)
