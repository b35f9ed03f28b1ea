"""01: one frame through the foundation stages: scan -> BEV image, scan -> sparse depth D(t), images -> flow.

Reads a KITTI tracking frame (your ``--root`` or the embedded synthetic default), builds the model's BEV input
(height, intensity, density), the sparse depth image the tracker back-projects from, and the optic flow to the
next frame (OpenCV DIS, and the exact flow where the synthetic generator wrote one), and saves them as one figure.

    .venv/bin/python apps/01_inspect_frame.py --seq 0010 --frame 3 --out frame.png
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from sct_core import kitti  # noqa: E402
from sct_core.bev import encode_bev  # noqa: E402
from sct_core.data import ensure_sequences, resolve_root  # noqa: E402
from sct_core.depth import sparse_depth  # noqa: E402
from sct_core.flow import DisFlow, ExactFlow, flow_endpoint_error  # noqa: E402


def flow_to_rgb(flow: np.ndarray, max_px: float = 40.0) -> np.ndarray:
    """(H, W, 2) flow -> (H, W, 3) colour wheel image (hue = direction, saturation = magnitude)."""
    mag = np.clip(np.linalg.norm(flow, axis=2) / max_px, 0, 1)
    hue = (np.arctan2(flow[..., 1], flow[..., 0]) + np.pi) / (2 * np.pi)
    return matplotlib.colors.hsv_to_rgb(np.stack([hue, mag, np.ones_like(mag)], axis=2))


def main(seq: str = "0010", frame: int = 0, root: Path | None = None, out: Path = Path("frame.png")) -> None:
    """Save a figure of one frame's BEV channels, sparse depth and optic flow.

    Args:
        seq: sequence, e.g. 0010.
        frame: frame number (must have a next frame for the flow).
        root: KITTI tracking root (default: $SCT_KITTI_ROOT, else the embedded synthetic data set).
        out: PNG to write.
    """
    name = kitti.seq_name(seq, "--seq")
    data_root = ensure_sequences(resolve_root(root), [name])
    sequence = kitti.KittiTracking(data_root.path).sequence(name)
    calib = sequence.calib
    points = sequence.velodyne(frame).points
    bev = encode_bev(points)  # (3, 608, 608): height, intensity, density; forward is up
    depth = sparse_depth(points[:, :3], calib.T_cam_velo, calib.P2)  # (375, 1242), 0 = no return
    dis, _ = DisFlow(sequence.image, "medium").flow(frame)

    panels = [
        ("camera image_02", sequence.image(frame)),
        ("BEV height", bev[0]),
        ("BEV density", bev[2]),
        ("sparse depth D(t) [m]", np.where(depth > 0, depth, np.nan)),
        ("DIS flow to t+1", flow_to_rgb(dis)),
    ]
    exact_dir = sequence.split_dir / "flow_02" / name
    title = f"{name} frame {frame}: {len(points):,} points, {np.mean(depth > 0):.1%} of pixels with depth"
    if exact_dir.is_dir():
        exact, valid = ExactFlow(exact_dir).flow(frame)
        panels.append(("exact flow (synthetic)", flow_to_rgb(exact)))
        epe = flow_endpoint_error(dis, exact, valid)
        title += f"; DIS vs exact: median EPE {epe['epe_median']:.2f} px"
    wide = [panels[0], panels[3], *panels[4:]]
    fig = plt.figure(figsize=(16, 2.4 * len(wide)))
    grid = fig.add_gridspec(len(wide), 4)
    for row, (label, img) in enumerate(wide):
        ax = fig.add_subplot(grid[row, :3])
        ax.imshow(img, cmap="turbo", interpolation="nearest", aspect="auto")
        ax.set_title(label)
        ax.axis("off")
    half = max(1, len(wide) // 2)
    for k, (label, img) in enumerate(panels[1:3]):
        ax = fig.add_subplot(grid[k * half : (k + 1) * half if k == 0 else len(wide), 3])
        ax.imshow(np.sqrt(img), cmap="magma", interpolation="nearest")  # sqrt: sparse pillars stay visible
        ax.set_title(f"{label} (forward up)")
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    print(f"{title}\nwrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
