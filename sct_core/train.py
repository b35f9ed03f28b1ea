"""Self-supervised training (paper: "Loss Formulation" and "Experiments": sequences 0000-0009, Adam 1e-3, cosine
annealing, 300 epochs).

Every step: the current model predicts the dense box image B~ for a batch of BEV images; pseudo-GT is generated
online from it (:func:`sct_core.pseudo_gt.pseudo_gt_frame`: sampling, crops, cached point tracks, box fitting,
scoring); the loss compares the predictions at the drawn pixels with their pseudo-GT (:func:`sct_core.loss.sct_loss`).

Run folder ``RUN/``:

    config.json        the resolved experiment config
    metrics.jsonl      one JSON line per logged step and per epoch (loss terms, |U+|, |U-|, anchors, lr, timing)
    curves.png         loss and |U+| curves, redrawn after every epoch
    checkpoint.pt      the latest epoch: model, optimiser, scheduler, epoch, step, RNG states, configs; written to a
                       temporary file and renamed, so a killed run never leaves half a checkpoint
    model.pt           the model alone (weights and its config), for ``predict`` and the viewer

``--resume`` restarts from ``checkpoint.pt`` exactly: the data order of an epoch and the draws of every step are
seeded by (seed, epoch, step), so a resumed run repeats the interrupted epoch with the same numbers an
uninterrupted one computes. Under ``torchrun`` the same command trains data-parallel (DistributedDataParallel),
rank 0 writing the run folder.

Interruptions. A run killed at any instant (Ctrl-C, SIGKILL, a lost machine) keeps its last finished epoch:

- checkpoint.pt and model.pt are only ever replaced by a rename (``_atomic_save``); Ctrl-C is held back while an
  epoch's metrics line, checkpoint.pt and model.pt are written, so it never lands between them;
- ``--resume`` first cuts metrics.jsonl back to the epochs of the checkpoint (a killed run may have logged steps
  of the epoch it did not finish, or a half line), and rewrites model.pt if a kill left it an epoch behind; the
  file then reads as one uninterrupted run, line for line (timings aside);
- a new run (no checkpoint.pt yet) starts metrics.jsonl afresh, dropping what a first epoch killed early logged;
- on Ctrl-C :func:`train` raises KeyboardInterrupt with a one-line message (what was kept; ``--resume``
  continues) that ``sct-core`` prints before exiting with status 130.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader, Dataset

from sct_core import kitti
from sct_core.bev import BevConfig, encode_bev
from sct_core.data import cache_dir
from sct_core.loss import (
    LossWeights,
    footprint_box_loss,
    footprint_pixels,
    gather_pixels,
    iou_kappa_target,
    sct_loss,
)
from sct_core.model import ModelConfig, SCTNet, decode
from sct_core.outputs import atomic_write
from sct_core.prepare import PreparedSequence, prepare_sequence
from sct_core.pseudo_gt import ANCHOR_NAMES, REMOVED_SETTINGS, PseudoGTConfig, pseudo_gt_frame
from sct_core.workers import sigint_deferred

TRAIN_SEQS = tuple(f"{i:04d}" for i in range(10))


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
    where it names them with the value they always have now (a checkpoint saved before they went does).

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
        want = tuple((round(a_z, 6), round(a_x, 6), round(a_y, 6)) for a_x, a_y, a_z in self.pgt.anchors_cam)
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
        string (``pgt.yaw_pca=3d``). Unknown keys, whole sections and values of the wrong type are errors that
        name the item.
        """
        d = self.to_json()
        for item in items:
            key, sep, text = item.partition("=")
            path = key.strip().split(".")
            if not sep or not all(path):
                raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. pgt.K=5")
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
def epoch_frames(n_usable: dict[str, int], stride: int, rotate: bool, epoch: int) -> list[tuple[str, int]]:
    """The (seq, t) training frames of one epoch.

    Args:
        n_usable: sequence -> number of frames usable (with K frames after them); the picks are indices 0 .. n - 1
            into them (the frames themselves where none is missing).
        stride: ``train.frame_stride``.
        rotate: ``train.stride_rotate``: epoch e takes t = e mod stride, e mod stride + stride, ... (floor(n /
            stride) frames of each sequence, the same number in every epoch; a sequence shorter than the stride
            gives one frame, t = (e mod stride) mod n); else t = 0, stride, 2 stride, ...
        epoch: the epoch (0-based).
    """
    if rotate:
        off = epoch % stride
        return [(s, (off + k * stride) % n) for s, n in n_usable.items() if n > 0 for k in range(max(1, n // stride))]
    return [(s, t) for s, n in n_usable.items() for t in range(0, n, stride)]


class FrameDataset(Dataset):
    """(seq, t) training frames with K frames after them: BEV image, cached tracks, calibration."""

    def __init__(self, root: Path, seqs: tuple[str, ...], cfg: ExperimentConfig, split: str = "training") -> None:
        self.root = Path(root)
        self.cfg = cfg
        self.prepared: dict[str, PreparedSequence] = {}
        self._usable: dict[str, list[int]] = {}
        """Sequence -> its frames whose scans t..t+K all exist (the others are skipped, as every command does)."""
        self.items: list[tuple[str, int]] = []
        """(seq, t) of the epoch under way, set with :attr:`epoch`."""
        self.skipped: dict[str, list[int]] = {}
        """Sequence -> its frames left out for a missing scan at t..t+K (only sequences with such frames)."""
        ds = kitti.KittiTracking(self.root, split)
        for s in seqs:
            seq = ds.sequence(s)
            self.prepared[s] = PreparedSequence(seq, cache_dir(self.root) / split / s, cfg.flow)
            self._usable[s] = seq.frames_with_successors(cfg.pgt.K)
            gaps = sorted(set(range(seq.num_frames - cfg.pgt.K)) - set(self._usable[s]))
            if gaps:
                self.skipped[s] = gaps
        self.epoch = 0
        if not self.items:
            raise ValueError(f"no training frames with {cfg.pgt.K} frames after them in sequences {list(seqs)}")

    @property
    def epoch(self) -> int:
        """The epoch under way (set by the training loop): the draws of ``train.drop_points`` depend on it, and
        with ``train.stride_rotate`` the frames too."""
        return self._epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self._epoch = value
        counts = {s: len(frames) for s, frames in self._usable.items()}
        picks = epoch_frames(counts, self.cfg.train.frame_stride, self.cfg.train.stride_rotate, value)
        self.items = [(s, self._usable[s][i]) for s, i in picks]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        s, t = self.items[i]
        p = self.prepared[s]
        points = p.seq.velodyne(t).points
        tracks, points_t = p.pseudo_gt_inputs(t, self.cfg.pgt.K, self.cfg.bev, points)
        seen = points
        T_cam_velo = p.seq.calib.T_cam_velo
        if self.cfg.train.drop_points > 0:
            rng = np.random.default_rng((self.cfg.train.seed, self.epoch, i))
            seen = points[rng.random(len(points)) >= self.cfg.train.drop_points]
        item = {
            "bev": torch.from_numpy(encode_bev(seen, self.cfg.bev)),
            "positions": torch.from_numpy(tracks.positions),
            "T_cam_velo": torch.from_numpy(T_cam_velo).float(),
            "seq": s,
            "frame": t,
            "points_t": torch.from_numpy(points_t),
        }
        return item


def collate(items: list[dict]) -> dict:
    return {
        "bev": torch.stack([it["bev"] for it in items]),
        "positions": [it["positions"] for it in items],
        "T_cam_velo": [it["T_cam_velo"] for it in items],
        "seq": [it["seq"] for it in items],
        "frame": [it["frame"] for it in items],
        "points_t": [it["points_t"] for it in items],
    }


# ------------------------------------------------------------------------------------------------------- steps
def training_loss(
    model: torch.nn.Module,
    batch: dict,
    cfg: ExperimentConfig,
    generator: torch.Generator,
    device: torch.device,
    model_cfg: ModelConfig,
) -> tuple[torch.Tensor, dict]:
    """One batch: forward, online pseudo-GT per frame, loss. Returns (loss, statistics)."""
    bev = batch["bev"].to(device, non_blocking=True)
    use_amp = cfg.train.amp and device.type == "cuda"
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        raw = model(bev)  # (B, 8, 152, 152)
    decoded = decode(raw.float(), model_cfg, cfg.bev)
    B = raw.shape[0]
    w = raw.shape[-1]
    preds, targets, positives, ignores, statics = [], [], [], [], []
    footprint = raw.new_zeros(())
    n_pos = n_neg = 0
    anchors = torch.zeros(len(cfg.pgt.anchor_names), dtype=torch.long)
    for b in range(B):
        target, _ = pseudo_gt_frame(
            decoded["centre_velo"][b].reshape(-1, 3).detach(),
            decoded["kappa"][b].reshape(-1),
            batch["positions"][b].to(device),
            batch["T_cam_velo"][b].to(device),
            cfg.pgt,
            generator=generator,
            with_trace=False,
            points_t=batch["points_t"][b].to(device),
        )
        idx = target.pixel_index
        rows, cols = idx // w, idx % w
        pred = gather_pixels(raw.float(), decoded, torch.full_like(idx, b), rows, cols)
        pred["kappa"] = target.kappa_robust_pred  # the 8-NN robust confidence is what the loss sees
        preds.append(pred)
        targets.append(
            {"centre": target.centre_velo, "dims": target.dims_lwh, "yaw": target.yaw_velo, "kappa": target.kappa}
        )
        positives.append(target.positive)
        if cfg.loss.footprint > 0 and bool(target.positive.any()):
            u = torch.nonzero(target.positive, as_tuple=True)[0]
            boxes = torch.cat([target.centre_velo[u], target.dims_lwh[u], target.yaw_velo[u, None]], dim=1)
            box, pix = footprint_pixels(boxes, decoded["centre_velo"][b] - decoded["offset"][b])
            at = gather_pixels(raw.float(), decoded, torch.full_like(pix, b), pix // w, pix % w)
            fp_target = {"centre": boxes[box, :3], "dims": boxes[box, 3:6], "yaw": boxes[box, 6]}
            weight = None if cfg.loss.static_box == 1.0 else torch.where(target.static[u], cfg.loss.static_box, 1.0)
            footprint = footprint + footprint_box_loss(at, fp_target, box, weight)
        ignores.append(target.ignore)
        statics.append(target.static)
        n_pos += int(target.positive.sum())
        n_neg += int((~target.positive).sum())
        chosen = target.anchor[target.positive]
        anchors += torch.bincount(chosen.cpu(), minlength=len(cfg.pgt.anchor_names))
    cat = lambda key, parts: torch.cat([p[key] for p in parts])  # noqa: E731
    pred = {k: cat(k, preds) for k in ("centre", "dims", "yaw", "kappa", "offset")}
    tgt = {k: cat(k, targets) for k in ("centre", "dims", "yaw", "kappa")}
    if cfg.loss.kappa_target == "iou":
        tgt["kappa"] = iou_kappa_target(pred, tgt, torch.cat(positives))
    elif cfg.loss.kappa_target != "one":
        raise ValueError(f"loss.kappa_target must be 'one' or 'iou', got {cfg.loss.kappa_target!r}")
    static = torch.cat(statics)
    box_weight = None if cfg.loss.static_box == 1.0 else torch.where(static, cfg.loss.static_box, 1.0)
    total, parts = sct_loss(pred, tgt, torch.cat(positives), cfg.loss, ignore=torch.cat(ignores), box_weight=box_weight)
    if cfg.loss.footprint > 0:
        parts["footprint"] = footprint / max(pred["kappa"].numel(), 1)  # normalised as sct_loss's terms
        total = total + cfg.loss.footprint * parts["footprint"]
    stats = {k: float(v.detach()) for k, v in parts.items()}
    stats.update(
        loss=float(total.detach()),
        n_pos=n_pos,
        n_neg=n_neg,
        anchors=dict(zip(cfg.pgt.anchor_names, anchors.tolist(), strict=True)),
    )
    return total, stats


# -------------------------------------------------------------------------------------------------- run state
def _rng_state() -> dict:
    """Global torch RNG states (every draw of a step uses its own seeded generator; these cover the rest)."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _atomic_save(obj: object, path: Path) -> None:
    """``torch.save`` of ``obj`` at ``path`` through :func:`sct_core.outputs.atomic_write` (``.NAME.tmp``, fsync,
    rename): a process killed at any instant, even by SIGKILL, leaves ``path`` the old file or the new one, never a
    mix, and the next save overwrites a killed one's temporary."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)

    atomic_write(path, write, single_writer=True)


def _metrics_upto(path: Path, last_epoch: int) -> None:
    """Keep only the metrics lines of epochs ``<= last_epoch`` (atomically), for ``--resume``.

    A killed run may have logged steps (or, killed between the two writes, the summary) of the epoch after its
    last checkpoint, and SIGKILL may cut a line in half; the resumed run repeats that epoch, so without this the
    file would hold two versions of it. After it, metrics.jsonl reads as one uninterrupted run.
    """
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:  # the half-written last line of a killed run
            continue
        if int(rec.get("epoch", -1)) <= last_epoch:
            keep.append(line)
    atomic_write(path, lambda tmp: tmp.write_text("".join(f"{line}\n" for line in keep)), single_writer=True)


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
def plot_curves(metrics_path: Path, out: Path) -> None:
    """Draw loss and |U+| per logged step into a PNG (OpenCV: sct_core stays free of plotting libraries)."""
    import cv2

    steps, loss, npos = [], [], []
    for line in metrics_path.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("kind") == "step":
            steps.append(rec["step"])
            loss.append(rec["loss"])
            npos.append(rec["n_pos"])
    if len(steps) < 2:
        return
    W, H, pad = 900, 360, 50
    img = np.full((H * 2, W, 3), 255, np.uint8)
    for row, (name, ys, colour) in enumerate((("loss", loss, (200, 60, 30)), ("|U+| per step", npos, (30, 120, 200)))):
        y0 = row * H
        ys_a = np.asarray(ys, float)
        lo, hi = float(np.min(ys_a)), float(np.max(ys_a))
        hi = hi if hi > lo else lo + 1.0
        xs = pad + (np.asarray(steps, float) - steps[0]) / max(steps[-1] - steps[0], 1) * (W - 2 * pad)
        yy = y0 + H - pad - (ys_a - lo) / (hi - lo) * (H - 2 * pad)
        cv2.rectangle(img, (pad, y0 + pad), (W - pad, y0 + H - pad), (180, 180, 180), 1)
        cv2.polylines(img, [np.stack([xs, yy], 1).astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(
            img,
            f"{name}: {ys_a[-1]:.4g} (min {lo:.4g}, max {hi:.4g})",
            (pad, y0 + pad - 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (20, 20, 20),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img,
            f"step {steps[0]}..{steps[-1]}",
            (W - pad - 200, y0 + H - pad + 25),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (90, 90, 90),
            1,
            cv2.LINE_AA,
        )

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"{out}: OpenCV could not write the curves image")

    atomic_write(out, write)


# --------------------------------------------------------------------------------------------------------- run
def _dist_info() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(
    root: Path,
    out: Path,
    cfg: ExperimentConfig,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    max_steps: int | None = None,
) -> dict:
    """Train (or resume) a run in ``out``; returns the last epoch's summary. ``max_steps`` stops early (tests).

    Ctrl-C stops at once and keeps the last finished epoch (checkpoint.pt, model.pt, its metrics lines); the
    KeyboardInterrupt raised then carries a one-line message saying what was kept and that ``--resume`` continues.
    """
    rank, world, local_rank = _dist_info()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(f"cuda:{local_rank}" if device == "cuda" and world > 1 else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1:
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    out = Path(out)
    ckpt_path = out / "checkpoint.pt"
    metrics = out / "metrics.jsonl"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if not resume and ckpt_path.exists():
            raise FileExistsError(f"{out} already holds a run (checkpoint.pt); pass --resume or another --out")
        if resume and not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        for s in cfg.seqs:  # tracks once, before the first step, so no step ever recomputes them
            seq = kitti.KittiTracking(root).sequence(s)
            prepare_sequence(seq, cache_dir(root) / "training" / s, cfg.flow, progress=progress, K=cfg.pgt.K)
    if world > 1:
        torch.distributed.barrier()

    state = None
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = _read_checkpoint(ckpt_path)
        check_resume_settings(cfg, state, ckpt_path)

    torch.manual_seed(cfg.train.seed)
    model = SCTNet(cfg.model).to(dev)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    dataset = FrameDataset(root, cfg.seqs, cfg)
    if rank == 0:
        for s, gaps in dataset.skipped.items():
            shown = ", ".join(map(str, gaps[:10])) + (" ..." if len(gaps) > 10 else "")
            print(f"sequence {s}: skipped {len(gaps)} frame(s) without scans at t..t+{cfg.pgt.K} ({shown})")
    steps_per_epoch = math.ceil(len(dataset) / (cfg.train.batch_size * world))
    total_steps = steps_per_epoch * cfg.train.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )
    # The mean is of the underlying module, never of a DDP wrapper: every rank holds the same weights after a
    # step, so each keeps the same mean and rank 0 writes it.
    swa = AveragedModel(model, use_buffers=True) if cfg.train.swa > 0 else None
    swa_first = swa_first_epoch(cfg.train)
    start_epoch, step = 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        if swa is not None:
            if "swa" not in state:
                raise ValueError(f"--resume: {ckpt_path} holds no weight average (train.swa) to continue")
            swa.load_state_dict(state["swa"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, step = int(state["epoch"]) + 1, int(state["step"])
        _set_rng_state(state["rng"])
    if rank == 0:
        if resume:
            _metrics_upto(metrics, start_epoch - 1)  # drop what the killed run logged after its checkpoint
            _repair_model_file(out / "model.pt", _exported(model, swa), cfg, start_epoch - 1)
        else:
            # No checkpoint: whatever a killed first epoch logged belongs to no finished epoch.
            metrics.unlink(missing_ok=True)
        (out / "config.json").write_text(
            json.dumps({**cfg.to_json(), "root": str(root), "device": str(dev), "world_size": world}, indent=2)
        )
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    summary: dict = {}
    last_done = start_epoch - 1  # the last epoch whose checkpoint is on disk
    epoch = start_epoch
    try:
        for epoch in range(start_epoch, cfg.train.epochs):
            summary = _train_epoch(
                net,
                model,
                optimiser,
                scheduler,
                dataset,
                cfg,
                epoch,
                step,
                dev,
                rank,
                world,
                metrics,
                progress,
                max_steps,
            )
            step = summary["step"]
            if swa is not None and epoch >= swa_first:
                swa.update_parameters(model)
            if rank == 0:
                with sigint_deferred():
                    with metrics.open("a") as f:
                        f.write(json.dumps(summary) + "\n")
                    _atomic_save(
                        {
                            "model": model.state_dict(),
                            "optimiser": optimiser.state_dict(),
                            "scheduler": scheduler.state_dict(),
                            "epoch": epoch,
                            "step": step,
                            "rng": _rng_state(),
                            "model_config": dataclasses.asdict(cfg.model),
                            "experiment": cfg.to_json(),
                            **({"swa": swa.state_dict()} if swa is not None else {}),
                        },
                        ckpt_path,
                    )
                    save_model(
                        out / "model.pt",
                        _exported(model, swa),
                        cfg.model,
                        {"epoch": epoch, "experiment": cfg.to_json()},
                    )
                    last_done = epoch
                    plot_curves(metrics, out / "curves.png")
            if max_steps is not None and step >= max_steps:
                break
    except KeyboardInterrupt:
        if world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        if last_done < 0:
            msg = (
                f"interrupted in the first epoch (of {cfg.train.epochs}): no epoch had finished, so there is nothing "
                "to resume; run the same command again to start over"
            )
        else:
            msg = (
                f"interrupted: {last_done + 1} of {cfg.train.epochs} epochs finished and kept in {ckpt_path} (the "
                "epoch under way is dropped); run the same command again with --resume to continue"
            )
        raise KeyboardInterrupt(msg) from None
    if world > 1:
        torch.distributed.destroy_process_group()
    return summary


def swa_first_epoch(train_cfg: TrainConfig) -> int:
    """The first epoch (0-based) whose end-of-epoch weights ``train.swa`` averages: the last
    ``round(epochs * swa)`` epochs, at least the last one; ``epochs`` (none) when it is off."""
    if train_cfg.swa <= 0:
        return train_cfg.epochs
    return train_cfg.epochs - max(1, round(train_cfg.epochs * train_cfg.swa))


def _exported(model: torch.nn.Module, swa: AveragedModel | None) -> torch.nn.Module:
    """The network model.pt holds: the weight mean once ``train.swa`` has averaged an epoch, else the trained
    weights."""
    return model if swa is None or int(swa.n_averaged) == 0 else swa.module


def _train_epoch(
    net: torch.nn.Module,
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    dataset: FrameDataset,
    cfg: ExperimentConfig,
    epoch: int,
    step: int,
    dev: torch.device,
    rank: int,
    world: int,
    metrics: Path,
    progress: bool,
    max_steps: int | None,
) -> dict:
    """One epoch from global step ``step``; logs step lines (rank 0) and returns the epoch summary."""
    from tqdm import tqdm

    dataset.epoch = epoch
    order = torch.Generator().manual_seed(cfg.train.seed * 1000003 + epoch)
    perm = torch.randperm(len(dataset), generator=order).tolist()
    # Every rank takes the same number of frames (wrapping around, as DistributedSampler does): DDP needs all
    # ranks to run the same number of steps.
    perm += perm[: (-len(perm)) % world]
    perm = perm[rank::world]
    loader = DataLoader(
        torch.utils.data.Subset(dataset, perm),
        batch_size=cfg.train.batch_size,
        shuffle=False,
        num_workers=cfg.train.num_workers,
        collate_fn=collate,
    )
    net.train()
    epoch_loss, epoch_pos, n_batches, t_epoch = 0.0, 0, 0, time.perf_counter()
    # A context manager, so that on Ctrl-C the bar is closed (its line ended) before the message is printed.
    with tqdm(
        loader, desc=f"epoch {epoch + 1}/{cfg.train.epochs}", unit="step", disable=not progress or rank != 0
    ) as bar:
        t_ready = time.perf_counter()  # when the step before ended: the wait for the next batch is loading
        for batch in bar:
            t0 = time.perf_counter()
            gen = torch.Generator(device="cpu").manual_seed(cfg.train.seed * 7919 + step * 31 + rank)
            loss, stats = training_loss(net, batch, cfg, gen, dev, cfg.model)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            optimiser.step()
            scheduler.step()
            step += 1
            n_batches += 1
            epoch_loss += stats["loss"]
            epoch_pos += stats["n_pos"]
            bar.set_postfix(
                loss=f"{stats['loss']:.4f}",
                Upos=stats["n_pos"],
                Uneg=stats["n_neg"],
                anchors="/".join(str(v) for v in stats["anchors"].values()),
            )
            if rank == 0 and (step % cfg.train.log_every == 0 or n_batches == 1):
                rec = {
                    "kind": "step",
                    "epoch": epoch,
                    "step": step,
                    "lr": scheduler.get_last_lr()[0],
                    "seconds": time.perf_counter() - t0,
                    "data_seconds": t0 - t_ready,
                    **stats,
                }
                with metrics.open("a") as f:
                    f.write(json.dumps(rec) + "\n")
            if max_steps is not None and step >= max_steps:
                break
            t_ready = time.perf_counter()
    return {
        "kind": "epoch",
        "epoch": epoch,
        "step": step,
        "loss": epoch_loss / max(n_batches, 1),
        "n_pos_per_frame": epoch_pos / max(n_batches * cfg.train.batch_size, 1),
        "seconds": time.perf_counter() - t_epoch,
        "lr": scheduler.get_last_lr()[0],
    }


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a training run (its config.json is an experiment config), whose files
    :func:`train` may write again (a run killed before its first checkpoint is started afresh)."""
    try:
        config = json.loads((Path(folder) / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and {f.name for f in dataclasses.fields(ExperimentConfig)} <= config.keys()


RESUME_FREE_SETTINGS = frozenset({"train.num_workers"})
"""Settings a resumed run may change: they do not change a single number it computes."""


def check_resume_settings(cfg: ExperimentConfig, state: dict, path: Path) -> None:
    """Raise ValueError naming every setting in which ``cfg`` differs from the run in checkpoint ``path``
    (its ``experiment`` entry), bar :data:`RESUME_FREE_SETTINGS`: a resumed run repeats the run it continues."""
    if "experiment" not in state:
        return
    saved = ExperimentConfig.from_json(state["experiment"], source=str(path))
    diffs = [d for d in saved.differences(cfg) if d.split(":")[0] not in RESUME_FREE_SETTINGS]
    if diffs:
        raise ValueError(
            f"--resume: {path} was trained with other settings (the run's vs this command's): {'; '.join(diffs)}. "
            "Resume with the run's settings (`sct-core train --out RUN --resume` alone takes them from the run), or "
            "start a new run in another --out"
        )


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
        anchors = tuple((w, h, l) for l, w, h in model_cfg.anchor_dims_lwh)
        names = ANCHOR_NAMES if len(anchors) == len(ANCHOR_NAMES) else tuple(f"Anchor{i}" for i in range(len(anchors)))
        pgt = PseudoGTConfig(anchors_cam=anchors, anchor_names=names)
        return ExperimentConfig(model=model_cfg, pgt=pgt)
    return dataclasses.replace(ExperimentConfig.from_json(state["experiment"], source=source), model=model_cfg)


def _repair_model_file(path: Path, model: torch.nn.Module, cfg: ExperimentConfig, epoch: int) -> None:
    """Rewrite model.pt from the checkpoint when a kill fell between writing the two (model.pt one epoch older)."""
    try:
        have = torch.load(path, map_location="cpu", weights_only=True).get("epoch")
    except Exception:  # missing or unreadable: rewrite
        have = None
    if have != epoch:
        save_model(path, model, cfg.model, {"epoch": epoch, "experiment": cfg.to_json()})
