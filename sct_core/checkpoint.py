"""Checkpoint I/O: model files and training checkpoints are written atomically (:func:`save_model`), loaded
without running code (``weights_only``; :func:`load_model`), and read back as the settings they were trained with
(:func:`checkpoint_settings`, :func:`run_settings`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from sct_core.anchors import cam_from_model_lwh, names_for
from sct_core.config import ExperimentConfig
from sct_core.model import ModelConfig, SCTNet
from sct_core.outputs import atomic_write
from sct_core.pseudo_gt import PseudoGTConfig


def _atomic_save(obj: object, path: Path) -> None:
    """``torch.save`` of ``obj`` at ``path`` through :func:`sct_core.outputs.atomic_write` (``.NAME.tmp``, fsync,
    rename): a process killed at any instant, even by SIGKILL, leaves ``path`` the old file or the new one, never a
    mix, and the next save overwrites a killed one's temporary."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    atomic_write(path, write, single_writer=True)


def save_model(path: Path, model: torch.nn.Module, model_cfg: ModelConfig, extra: dict | None = None) -> None:
    """The weights with the model config (loadable with ``weights_only=True``)."""
    _atomic_save({"model": model.state_dict(), "model_config": dataclasses.asdict(model_cfg), **(extra or {})}, path)


def model_config_from(d: dict, source: str = "model config") -> ModelConfig:
    """ModelConfig from its asdict() form (tuples come back from JSON/torch as lists); ValueError naming
    ``source`` for an entry that is not a dict, an unknown key or a value the config refuses."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: model_config is a {type(d).__name__}, not a dict of settings")
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    if unknown := sorted(set(d) - known):
        raise ValueError(
            f"{source}: model_config has unknown setting(s) {', '.join(map(str, unknown))}; it was not written by "
            f"this version of sct-core train (known: {', '.join(sorted(known))})"
        )
    d = dict(d)
    try:
        if "anchor_dims_lwh" in d:
            d["anchor_dims_lwh"] = tuple(tuple(float(x) for x in a) for a in d["anchor_dims_lwh"])
        return ModelConfig(**d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: bad model_config ({exc})") from None


def _read_checkpoint(path: Path) -> dict:
    """A checkpoint's entries, loaded with ``weights_only=True``; a corrupt or foreign file is a ValueError."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a corrupt or foreign file: say which
        # torch's message suggests loading with weights_only=False, which would run whatever code the file holds:
        # never pass that advice on. The exception's class says enough of what went wrong.
        raise ValueError(
            f"{path}: not a loadable sct checkpoint ({exc.__class__.__name__}; sct loads only plain tensors and "
            "settings, never code: a file written by sct-core train reads)"
        ) from None
    if not isinstance(state, dict) or "model" not in state or "model_config" not in state:
        raise ValueError(f"{path}: not an sct checkpoint (needs 'model' and 'model_config' entries)")
    return state


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[SCTNet, dict]:
    """A model saved by :func:`save_model` or a training checkpoint; loaded with ``weights_only=True``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    state = _read_checkpoint(path)
    model = SCTNet(model_config_from(state["model_config"], str(path)))
    weights = state["model"]
    if not isinstance(weights, dict):
        raise ValueError(f"{path}: its 'model' entry is a {type(weights).__name__}, not the network's weights")
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:  # missing / unexpected keys, or a tensor of another shape: another network
        first = " ".join(str(exc).split())[:300]
        raise ValueError(
            f"{path}: its weights are not those of the network its model_config describes ({first})"
        ) from None
    return model.to(device).eval(), state


# ------------------------------------------------------------------------------------------------------ curves
def run_settings(path: Path) -> ExperimentConfig:
    """The settings of the run whose checkpoint is ``path`` (its ``experiment`` entry), for ``--resume``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    state = _read_checkpoint(path)
    if "experiment" not in state:
        raise ValueError(f"{path}: holds no experiment config to resume with; pass --preset and the run's options")
    return ExperimentConfig.from_json(state["experiment"], source=str(path))


def checkpoint_settings(state: dict, source: str = "checkpoint") -> ExperimentConfig:
    """The settings a loaded checkpoint (:func:`load_model`'s state) was trained with: its ``experiment`` entry,
    or for a bare model file the defaults about its model config. Prediction and the viewer take the BEV grid and
    the pseudo-GT settings (the box refit's anchors) from here, so that a model trained with other settings is
    read as it was trained."""
    model_cfg = model_config_from(state["model_config"], source)
    if "experiment" not in state:  # the pseudo-GT's anchors are the model's, on camera axes (w, h, l)
        anchors = cam_from_model_lwh(model_cfg.anchor_dims_lwh)
        pgt = PseudoGTConfig(anchors_cam=anchors, anchor_names=names_for(len(anchors)))
        return ExperimentConfig(model=model_cfg, pgt=pgt)
    return dataclasses.replace(ExperimentConfig.from_json(state["experiment"], source=source), model=model_cfg)
