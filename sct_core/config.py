"""A training run's settings: :class:`ExperimentConfig` (every section a run depends on, written to
``RUN/config.json`` and into each checkpoint), :class:`TrainConfig`, the presets, and the settings this version
removed (:func:`without_removed`). Training, prediction, the pseudo-GT command and the viewer all read a run's
settings through here."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field

import msgspec

from sct_core.anchors import model_lwh
from sct_core.bev import BevConfig
from sct_core.kitti import TRAIN_SEQS
from sct_core.loss import (
    LossWeights,
)
from sct_core.model import ModelConfig
from sct_core.pseudo_gt import MOVED_SETTINGS, REMOVED_SETTINGS, PseudoGTConfig, nested_settings


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings."""

    epochs: int = 300
    """Epochs (the paper: 300)."""
    lr: float = 1e-3
    """Initial Adam learning rate, annealed to 0 by a cosine over all steps."""
    batch_size: int = 4
    """Frames per step (per process under torchrun)."""
    frame_stride: int = 1
    """Use every n-th frame of each sequence (1: all)."""
    stride_rotate: bool = False
    """Start the stride one frame later in each epoch: epoch e takes the frames t = e (mod ``frame_stride``) of each
    sequence, ``floor((frames - K) / frame_stride)`` of them (one for a sequence shorter than the stride), so every
    epoch has as many steps and each run of ``frame_stride`` epochs sees every frame once. False: frames 0, n, 2n,
    ... in every epoch."""
    seed: int = 0
    """Seed of model initialisation, data order and pseudo-GT draws."""
    amp: bool = True
    """bfloat16 autocast of the network on CUDA (ignored on CPU)."""
    num_workers: int = 0
    """Data-loading worker processes."""
    log_every: int = 10
    """Steps between metrics lines."""
    grad_clip: float = 10.0
    """Gradient norm clip (0: off)."""
    drop_points: float = 0.3
    """Probability that a scan point is left out of a frame's BEV input in an epoch (drawn from the seed, epoch and
    frame): the network sees a sparser scan each time while the pseudo-GT uses every point. 0: off."""

    swa: float = 0.0
    """Share of the epochs, the last ones, whose end-of-epoch weights (and BatchNorm statistics) model.pt averages
    (:func:`swa_first_epoch`); the pseudo-GT is always sampled from the network being trained. 0: the last weights."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.swa <= 1.0:
            raise ValueError(f"train.swa must be a share of the epochs in [0, 1] (0: off), got {self.swa}")
        if not 0.0 <= self.drop_points < 1.0:
            raise ValueError(f"train.drop_points must be in [0, 1) (1 would leave no point), got {self.drop_points}")


#: Settings removed from the train and loss sections, with the one value each now always has (docs/experiments.md
#: says why); the pseudo-GT's are :data:`sct_core.pseudo_gt.REMOVED_SETTINGS`.
REMOVED_TRAIN_SETTINGS: dict[str, object] = {
    "flip_y": 0.0,
    "shadows": 0,
    "shadow_deg": [2.0, 12.0],
    "shadow_range_m": [5.0, 30.0],
    "rotate_deg": 0.0,
}
REMOVED_LOSS_SETTINGS: dict[str, object] = {"offset_prior_on": "all"}


def without_removed(d: object, source: str) -> object:
    """A stored experiment config (:meth:`ExperimentConfig.to_json` form) without the settings this version removed,
    where it names them with the value they always have now (a checkpoint saved before they went does), and with a
    flat pseudo-GT section moved into its steps' sections (:func:`sct_core.pseudo_gt.nested_settings`).

    Raises:
        ValueError naming ``source`` and the setting when one holds another value: the run used an alternative
        this version no longer has, and loading it as today's method would misreport what made the model.
    """
    if not isinstance(d, dict):
        return d
    out = dict(d)
    removed = {"pgt": REMOVED_SETTINGS, "train": REMOVED_TRAIN_SETTINGS, "loss": REMOVED_LOSS_SETTINGS}
    for section, table in removed.items():
        if not isinstance(out.get(section), dict):
            continue
        kept = dict(out[section])
        for key, value_now in table.items():
            if key in kept and kept.pop(key) != value_now:
                raise ValueError(
                    f"{source}: {section}.{key}={d[section][key]!r} is no longer supported: this version always "
                    f"works as {section}.{key}={value_now!r} did (docs/experiments.md says why)"
                )
        out[section] = kept
    if isinstance(out.get("pgt"), dict):  # a flat pseudo-GT section, as configs were stored before its steps had theirs
        try:
            out["pgt"] = nested_settings(out["pgt"])
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
    return out


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a training run depends on; written to ``RUN/config.json``."""

    name: str = "kitti"
    seqs: tuple[str, ...] = TRAIN_SEQS
    flow: str | None = None
    """Flow spec for the tracks (None: exact flow where the generator wrote it, else DIS)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    model: ModelConfig = field(default_factory=ModelConfig.kitti)
    pgt: PseudoGTConfig = field(default_factory=PseudoGTConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        if self.bev.stride != self.model.stride or any(n % 32 for n in self.bev.size):
            raise ValueError(
                f"bev.size {list(self.bev.size)} must be multiples of 32 (the ResNet's stride) and bev.stride "
                f"{self.bev.stride} must equal model.stride {self.model.stride}"
            )
        # The two sections describe one set of anchors: the pseudo-GT crops and completes with pgt.anchors_cam
        # (a_x, a_y, a_z) = (width, height, length), the model takes its reference size and box types from
        # model.anchor_dims_lwh; a run that changed one alone would train with a half-changed prior.
        want = tuple(tuple(round(v, 6) for v in a) for a in model_lwh(self.pgt.anchors_cam))
        have = tuple(tuple(round(v, 6) for v in a) for a in self.model.anchor_dims_lwh)
        if want != have:
            lwh = json.dumps([list(a) for a in want]).replace(" ", "")
            raise ValueError(
                f"pgt.anchors_cam {json.dumps([list(a) for a in self.pgt.anchors_cam])} and model.anchor_dims_lwh "
                f"{json.dumps([list(a) for a in have])} must be the same anchors, (l, w, h) = (a_z, a_x, a_y): "
                f"set model.anchor_dims_lwh={lwh}"
            )

    @staticmethod
    def kitti() -> ExperimentConfig:
        """The paper's settings: ResNet-18 width, 300 epochs."""
        return ExperimentConfig()

    @staticmethod
    def tiny() -> ExperimentConfig:
        """A narrow network (0.76 M parameters) and a short schedule for a CPU: 26 epochs of every sixth frame of
        0000-0009, a new sixth in each epoch (2392 steps of 2 frames on the embedded data; 25-40 minutes on one or
        two threads), model.pt the mean of the weights after each epoch of the second half (``train.swa``); the
        checkpoint shipped in ``assets/`` is this preset's with ``train.seed=1`` (assets/README.md)."""
        return ExperimentConfig(
            name="tiny",
            train=TrainConfig(epochs=26, batch_size=2, frame_stride=6, stride_rotate=True, log_every=5, swa=0.5),
            model=ModelConfig.tiny(),
        )

    def to_json(self) -> dict:
        """The config as JSON types (lists for tuples), as config.json and a checkpoint's ``experiment`` hold it."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_json(d: dict, source: str = "experiment config") -> ExperimentConfig:
        """The config from its :meth:`to_json` form; fields it lacks take their defaults, and every section is
        checked as its constructor checks it. ``source`` names the file or argument in the error."""
        d = without_removed(d, source)
        try:
            return msgspec.convert(d, ExperimentConfig)
        except msgspec.ValidationError as exc:
            raise ValueError(f"{source}: {exc}") from None

    def with_overrides(self, items: Sequence[str]) -> ExperimentConfig:
        """This config with ``KEY=VALUE`` items applied (``sct-core train --set``).

        KEY is a dotted path (``pgt.K``, ``train.lr``, ``flow``); VALUE is read as JSON (numbers, true / false,
        null, lists: ``pgt.anchors_cam=[[0.66,1.76,0.84],[0.54,1.9,1.75],[1.88,1.63,4.58]]``), else as a plain
        string (``pgt.fit.yaw_pca=3d``). Unknown keys, whole sections and values of the wrong type are errors that
        name the item.
        """
        d = self.to_json()
        for item in items:
            key, sep, text = item.partition("=")
            path = key.strip().split(".")
            if not sep or not all(path):
                raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. pgt.K=5")
            if len(path) == 2 and path[0] == "pgt" and path[1] in MOVED_SETTINGS:
                section, name = MOVED_SETTINGS[path[1]]
                raise ValueError(f"--set {item!r}: {key} is pgt.{section}.{name} (the pseudo-GT's {section} step)")
            node = d
            for depth, name in enumerate(path):
                where = ".".join(path[:depth]) or "the experiment config"
                if not isinstance(node, dict) or name not in node:
                    known = ", ".join(sorted(node)) if isinstance(node, dict) else "none (not a section)"
                    raise ValueError(f"--set {item!r}: {where} has no setting {name!r} (it has: {known})")
                if depth < len(path) - 1:
                    node = node[name]
            if isinstance(node[path[-1]], dict):
                raise ValueError(
                    f"--set {item!r}: {key} is a section; set one of its fields ({', '.join(node[path[-1]])})"
                )
            try:
                node[path[-1]] = json.loads(text)
            except json.JSONDecodeError:
                node[path[-1]] = text
        return ExperimentConfig.from_json(d, source=f"--set {' '.join(items)}")

    def differences(self, other: ExperimentConfig) -> list[str]:
        """``key: mine vs other`` for every leaf setting that differs (dotted keys)."""

        def leaves(d: dict, prefix: str = "") -> dict[str, object]:
            out: dict[str, object] = {}
            for k, v in d.items():
                out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
            return out

        a, b = leaves(self.to_json()), leaves(other.to_json())
        return [
            f"{k}: {json.dumps(a.get(k))} vs {json.dumps(b.get(k))}"
            for k in sorted(a.keys() | b.keys())
            if a.get(k) != b.get(k)
        ]


PRESETS = {"kitti": ExperimentConfig.kitti, "tiny": ExperimentConfig.tiny}


# -------------------------------------------------------------------------------------------------------- data
