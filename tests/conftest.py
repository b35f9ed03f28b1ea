"""Shared fixtures: the real KITTI sample files kept outside the repository (never copied into it)."""

from __future__ import annotations

from pathlib import Path

import pytest

KITTI_SAMPLES = Path(__file__).resolve().parents[1].parent / "shared/data/kitti_samples"


@pytest.fixture
def kitti_samples() -> Path:
    """Path of ../shared/data/kitti_samples (real KITTI files); skips the test when it is absent."""
    if not KITTI_SAMPLES.is_dir():
        pytest.skip(f"real KITTI samples not found at {KITTI_SAMPLES} (they live outside the repository)")
    return KITTI_SAMPLES
