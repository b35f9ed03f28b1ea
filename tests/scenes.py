"""Seeded synthetic scenes shared by the pseudo-GT tests: points on known boxes, parked rows, static cars."""

from __future__ import annotations

import numpy as np
import torch

from sct_core.anchors import ANCHORS_CAM

ANCHORS = torch.tensor(ANCHORS_CAM)


def box_surface_points(centre: np.ndarray, dims_lhw: np.ndarray, ry: float, n: int, rng: np.random.Generator):
    """(n, 3) points on the surface of a camera-frame box (centre, (length, height, width), KITTI ry)."""
    half = dims_lhw / 2
    local = rng.uniform(-1, 1, (n, 3)) * half
    face = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    local[np.arange(n), face] = sign * half[face]
    c, s = np.cos(ry), np.sin(ry)
    # local x runs along the length axis (cos ry, 0, -sin ry); local z along (sin ry, 0, cos ry)
    x = local[:, 0] * c + local[:, 2] * s
    z = -local[:, 0] * s + local[:, 2] * c
    return np.stack([x, local[:, 1], z], axis=1) + centre


def parked_row_scene(rng: np.random.Generator) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Three parked cars in a row at the kerb, sides to the sensor, 0.8 m apart; the crop is about the middle one
    at 15 m. Returns the points (M, 3) (camera frame; the middle car's are rows 1500-2999), T_cam_velo and the
    crop centre (1, 3) in velo."""
    cars = [
        box_surface_points(np.array([-4.0, 0.8, z]), np.array([4.2, 1.4, 1.8]), np.pi / 2, 1500, rng)
        for z in (10.0, 15.0, 20.0)
    ]
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centre_velo = torch.tensor([[-4.0, 0.8, 15.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    return np.concatenate(cars), T_cam_velo, centre_velo


def rear_and_side_scene() -> tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two static cars at 15 m: one shows a 1.8 m face, the other a 4.2 m side. Returns K, the candidate points'
    positions (K+1, M, 3) in the camera frame, T_cam_velo (4, 4) and the two crop centres (2, 3) in velo."""
    rng = np.random.default_rng(7)
    K = 3
    rear = box_surface_points(np.array([3.0, 0.8, 15.0]), np.array([0.05, 1.4, 1.8]), 0.0, 400, rng)
    side = box_surface_points(np.array([-4.0, 0.8, 15.0]), np.array([4.2, 1.4, 0.05]), np.pi / 2, 400, rng)
    positions = torch.tensor(np.stack([np.concatenate([rear, side])] * (K + 1)), dtype=torch.float32)
    T_cam_velo = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    centres_velo = torch.tensor([[3.0, 0.8, 15.5], [-4.0, 0.8, 15.0]]) @ torch.linalg.inv(T_cam_velo)[:3, :3].T
    return K, positions, T_cam_velo, centres_velo
