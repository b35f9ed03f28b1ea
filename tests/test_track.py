"""sct_core.track: point tracks through exact flow and depth under a known ego-motion."""

from __future__ import annotations

import numpy as np
import pytest

from sct_core.depth import DepthLookup
from sct_core.track import track_points

P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])


def test_tracking_a_static_wall_under_ego_motion() -> None:
    """A fronto-parallel wall 12 m ahead, the camera drives 1 m forward per frame: exact flow and depth give
    tracks that stay where the points are, once ego-motion is removed."""
    w, h = 1242, 375
    K = 2
    K_inv = np.linalg.inv(P2[:, :3])
    t_off = K_inv @ P2[:, 3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    flows, depths, Ts = [], [], []
    for k in range(K):
        dist = 12.0 - k  # wall distance from camera at frame k
        X = (pix @ K_inv.T) * (dist + t_off[2]) - t_off  # points of the wall seen at each pixel at frame k
        X_next = X - [0.0, 0.0, 1.0]
        uvw = X_next @ P2[:, :3].T + P2[:, 3]
        flow = (uvw[:, :2] / uvw[:, 2:3] - pix[:, :2]).reshape(h, w, 2).astype(np.float32)
        flows.append((flow, np.ones((h, w), bool)))
        depth = np.zeros((h, w), np.float32)
        depth[::3, ::2] = dist - 1.0 + t_off[2]  # sparse, LiDAR-like rows
        depths.append(DepthLookup.build(depth))
        T = np.eye(4)
        T[2, 3] = k + 1.0  # camera t+k+1 -> camera t
        Ts.append(T)
    pts = np.array([[0.5, 0.2, 12.0], [-2.0, -0.5, 12.0], [3.0, 1.0, 12.0]])
    pos, valid = track_points(pts, flows, depths, Ts, P2, max_match_px=4.0)
    assert valid.all()
    assert np.abs(pos[:, :, 2] - 12.0).max() < 1e-4
    assert np.abs(pos - pts[None]).max() < 0.05  # off by at most the distance to the nearest depth pixel
    # Nothing within 4 px: the track ends.
    empty = [DepthLookup.build(np.pad(np.ones((1, 1), np.float32) * 11, ((0, h - 1), (0, w - 1))))] * K
    _, valid2 = track_points(pts, flows, empty, Ts, P2, max_match_px=4.0)
    assert not valid2.any()
    # A nearer surface's depth pixels interleaved with the wall's: the nearest pixel is often the near one and
    # the step limit ends those tracks; matching by depth keeps every track on the wall.
    cluttered = []
    for k in range(K):
        depth = depths[k].depth.copy()
        depth[1::3, ::2] = 3.0  # rows of an occluder's edge, 1 px from the wall's rows
        cluttered.append(DepthLookup.build(depth))
    queries = np.array([[x, y, 12.0] for x in np.linspace(-3, 3, 7) for y in np.linspace(-1, 1, 5)])
    _, by_image = track_points(queries, flows, cluttered, Ts, P2, max_match_px=4.0, max_step_m=3.0)
    pos3, by_depth = track_points(queries, flows, cluttered, Ts, P2, max_match_px=4.0, match="depth")
    assert by_depth.all() and by_image.mean() < 0.9
    assert np.abs(pos3[:, :, 2] - 12.0).max() < 1e-4
    with pytest.raises(ValueError, match="match"):
        track_points(pts, flows, depths, Ts, P2, match="nearest")  # type: ignore[arg-type]
