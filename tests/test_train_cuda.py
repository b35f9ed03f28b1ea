"""CUDA paths of :func:`sct_core.train.train` that a CPU can check: the calls into ``torch.cuda`` get what CUDA
itself accepts."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sct_core.config import ExperimentConfig
from sct_core.train import train


class _Stop(Exception):
    """Raised by the stand-in of ``torch.cuda.set_device``: what came before it is all the test needs."""


@pytest.mark.parametrize(("env", "index"), [({}, 0), ({"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1"}, 1)])
def test_train_on_cuda_selects_a_device_with_its_index(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, env: dict[str, str], index: int
) -> None:
    """``torch.cuda.set_device`` raises ValueError for a device without an index (``torch.device("cuda")``), which
    made ``sct-core train --device cuda`` fail at once on one GPU; alone and under torchrun it gets the local
    rank's device."""
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    seen: list[int] = []

    def set_device(device: torch.device) -> None:
        seen.append(torch.cuda._utils._get_device_index(device))  # CUDA's own check: ValueError without an index
        raise _Stop

    monkeypatch.setattr(torch.cuda, "set_device", set_device)
    with pytest.raises(_Stop):
        train(tmp_path / "data", tmp_path / "run", ExperimentConfig.tiny(), device="cuda", progress=False)
    assert seen == [index]
