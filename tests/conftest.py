"""Shared fixtures: the real KITTI sample files kept outside the repository (never copied into it)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Beside the repository (../shared/data/kitti_samples), or where $SCT_KITTI_SAMPLES says (a checkout elsewhere).
KITTI_SAMPLES = Path(
    os.environ.get("SCT_KITTI_SAMPLES") or Path(__file__).resolve().parents[1].parent / "shared/data/kitti_samples"
)


@pytest.fixture
def kitti_samples() -> Path:
    """Path of ../shared/data/kitti_samples (real KITTI files); skips the test when it is absent."""
    if not KITTI_SAMPLES.is_dir():
        pytest.skip(f"real KITTI samples not found at {KITTI_SAMPLES} (they live outside the repository)")
    return KITTI_SAMPLES


SYNTH_SEQ = "0010"
SYNTH_FRAMES = 4


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short synthetic KITTI tracking folder (sequence 0010, 4 frames), written once per test session."""
    from sct_core.synth.generate import SynthConfig, generate

    root = tmp_path_factory.mktemp("kitti_synth")
    generate(root, [SYNTH_SEQ], SynthConfig(seed=0, frames=SYNTH_FRAMES, workers=2), progress=False)
    return root
