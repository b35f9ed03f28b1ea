"""Training: every preset runs on CPU, checkpoints load safely, and a resumed run repeats an uninterrupted one."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from sct_core import kitti
from sct_core.checkpoint import load_model
from sct_core.config import ExperimentConfig, TrainConfig, without_removed
from sct_core.model import CHANNELS
from sct_core.train import train

from .conftest import SYNTH_FRAMES, SYNTH_SEQ


def _cfg(preset: ExperimentConfig, epochs: int) -> ExperimentConfig:
    return dataclasses.replace(
        preset,
        seqs=(SYNTH_SEQ,),
        train=dataclasses.replace(preset.train, epochs=epochs, batch_size=1, frame_stride=1, log_every=1),
    )


@pytest.mark.parametrize("preset", ["tiny", "kitti"])
def test_every_preset_trains_two_steps_on_cpu(
    preset: str, synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    cfg = _cfg(getattr(ExperimentConfig, preset)(), epochs=1)
    summary = train(synth_root, tmp_path / "run", cfg, device="cpu", progress=False, max_steps=2)
    assert summary["step"] == 1 or summary["step"] == 2
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [x for x in lines if x["kind"] == "step"]
    assert steps and all(torch.isfinite(torch.tensor(s["loss"])) for s in steps)
    assert {"n_pos", "n_neg", "anchors", "lr"} <= set(steps[0])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["name"] == preset
    model, state = load_model(tmp_path / "run" / "model.pt")
    assert model.cfg == cfg.model and state["epoch"] == 0


@pytest.mark.parametrize("swa", [0.0, 1.0])
def test_resume_repeats_the_uninterrupted_run(
    swa: float, synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    base = ExperimentConfig.tiny()
    cfg = dataclasses.replace(_cfg(base, epochs=3), train=dataclasses.replace(_cfg(base, 3).train, swa=swa))
    train(synth_root, tmp_path / "whole", cfg, device="cpu", progress=False)
    # The same run killed after its first epoch, then resumed.
    first = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train))
    train(synth_root, tmp_path / "split", first, device="cpu", progress=False, max_steps=1)
    train(synth_root, tmp_path / "split", cfg, device="cpu", progress=False, resume=True)

    def epochs(run: str) -> list[float]:
        rows = [json.loads(x) for x in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]
        return [r["loss"] for r in rows if r["kind"] == "epoch"]

    whole, split = epochs("whole"), epochs("split")
    assert len(whole) == 3 and len(split) == 3
    assert split == pytest.approx(whole, rel=1e-6, abs=1e-7)
    state = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)
    assert state["epoch"] == 2 and not list((tmp_path / "split").glob(".*.tmp"))
    # The model files agree to the last bit: with swa, the mean too was carried over the kill.
    exported = {run: load_model(tmp_path / run / "model.pt")[0].state_dict() for run in ("whole", "split")}
    for k, v in exported["whole"].items():
        assert torch.equal(v, exported["split"][k]), k
    trained = state["model"]
    differs = [k for k, v in trained.items() if v.is_floating_point() and not torch.equal(v, exported["split"][k])]
    if swa == 0:
        assert "swa" not in state and not differs
    else:
        # model.pt holds the mean, not the weights being trained, and is what checkpoint.pt's mean holds.
        assert differs and int(state["swa"]["n_averaged"]) == 3
        for k, v in exported["split"].items():
            assert torch.equal(v, state["swa"][f"module.{k}"]), k


def test_swa_model_is_the_mean_of_the_last_epochs_weights(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """train.swa = 0.5 of 4 epochs: model.pt holds the mean of the weights and BatchNorm statistics after epochs 3
    and 4 (0-based 2 and 3), and before epoch 3 ends the weights themselves."""
    from sct_core.train import swa_first_epoch

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    base = _cfg(ExperimentConfig.tiny(), epochs=4)
    cfg = dataclasses.replace(base, train=dataclasses.replace(base.train, swa=0.5))
    off = dataclasses.replace(base.train, swa=0.0)
    assert swa_first_epoch(cfg.train) == 2 and swa_first_epoch(off) == 4
    assert swa_first_epoch(ExperimentConfig.tiny().train) == 13  # the preset averages epochs 14-26
    run = tmp_path / "run"
    after: list[dict[str, torch.Tensor]] = []
    for epochs in range(1, 5):  # one epoch per call, resumed: the weights after each epoch are in checkpoint.pt
        train(synth_root, run, cfg, device="cpu", progress=False, resume=epochs > 1, max_steps=epochs)
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        assert state["epoch"] == epochs - 1
        after.append(state["model"])
        exported = load_model(run / "model.pt")[0].state_dict()
        if epochs <= 2:
            assert all(torch.equal(v, after[-1][k]) for k, v in exported.items())
    for k, v in exported.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, (after[2][k] + after[3][k]) / 2, rtol=1e-6, atol=1e-7, msg=k)
    assert any(not torch.equal(exported[k], after[3][k]) for k in exported if exported[k].is_floating_point())


def test_swa_is_a_share_of_the_epochs() -> None:
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match=r"train\.swa"):
            TrainConfig(swa=bad)


def test_a_new_run_never_overwrites_an_old_one(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    cfg = _cfg(ExperimentConfig.tiny(), epochs=1)
    train(synth_root, tmp_path / "run", cfg, device="cpu", progress=False, max_steps=1)
    with pytest.raises(FileExistsError, match="--resume"):
        train(synth_root, tmp_path / "run", cfg, device="cpu", progress=False)


def test_foreign_checkpoint_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "x.pt"
    torch.save({"weights": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="not an sct checkpoint"):
        load_model(bad)
    (tmp_path / "y.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="y.pt"):
        load_model(tmp_path / "y.pt")


def test_presets_follow_the_paper() -> None:
    k = ExperimentConfig.kitti()
    assert k.train.epochs == 300 and k.train.lr == 1e-3 and k.seqs == tuple(f"{i:04d}" for i in range(10))
    assert k.pgt.sample.tau == 0.08 and k.pgt.sample.n_samples == 60 and k.pgt.score.eta == 0.08
    assert isinstance(ExperimentConfig.tiny().train, TrainConfig)


def test_torchrun_trains_data_parallel_on_cpu(synth_root: Path, tmp_path: Path) -> None:
    """The same command under torchrun (2 processes, gloo): every rank runs the same steps, rank 0 writes."""
    import os
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    assert torchrun is not None
    env = {**os.environ, "SCT_CACHE": str(tmp_path / "cache")}
    run_dir = tmp_path / "ddp"
    res = subprocess.run(
        [
            torchrun,
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "sct_core",
            "train",
            "--preset",
            "tiny",
            "--root",
            str(synth_root),
            "--seqs",
            SYNTH_SEQ,
            "--out",
            str(run_dir),
            "--epochs",
            "1",
            "--device",
            "cpu",
            "--batch-size",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((run_dir / "config.json").read_text())["world_size"] == 2
    epochs = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in epochs if e["kind"] == "epoch"] == [0]
    load_model(run_dir / "model.pt")


def test_a_mirrored_output_decodes_to_the_mirrored_boxes() -> None:
    from sct_core.model import ModelConfig, boxes_velo_from, decode, mirror_y_raw

    raw = torch.randn(2, 8, 152, 152, generator=torch.Generator().manual_seed(0))
    boxes = boxes_velo_from(decode(raw, ModelConfig.tiny()))  # (2, 152, 152, 7)
    mirrored = boxes_velo_from(decode(mirror_y_raw(raw), ModelConfig.tiny()))
    expect = boxes.flip(2).clone()
    expect[..., 1] *= -1.0  # velo y
    expect[..., 6] *= -1.0  # yaw about z
    diff = mirrored - expect
    diff[..., 6] = torch.remainder(diff[..., 6] + torch.pi, 2 * torch.pi) - torch.pi
    assert diff.abs().max().item() < 1e-4
    # A column's pillar centre mirrors onto the reversed column's: y = 0 lies between columns 75 and 76.
    assert mirrored[0, 10, 75, 1].item() == pytest.approx(-boxes[0, 10, 76, 1].item(), abs=1e-4)


def test_loss_static_box_weighs_the_box_terms_of_static_targets(monkeypatch: pytest.MonkeyPatch) -> None:
    """loss.static_box scales the box terms of the U+ pixels pseudo_gt_frame marks ``static`` and nothing else.
    The frame here moves as a whole, so its U+ pixels are moving ones; the wrapper marks them static."""
    import sct_core.train as train_mod
    from sct_core.model import SCTNet
    from sct_core.train import training_loss

    real = train_mod.pseudo_gt_frame

    def all_static(*args: object, **kwargs: object) -> tuple:
        target, trace = real(*args, **kwargs)
        target.static = target.positive.clone()
        return target, trace

    base = ExperimentConfig.tiny()
    torch.manual_seed(0)
    net = SCTNet(base.model).eval()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-15, -2, 5], [15, 1.5, 35], (3000, 3)).astype(np.float32)
    positions = torch.tensor(np.stack([pts + [0.3 * k, 0, 0] for k in range(base.pgt.K + 1)]))
    T = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    batch = {"bev": torch.rand(1, 3, 608, 608), "positions": [positions], "T_cam_velo": [T], "points_t": [positions[0]]}

    def parts(cfg: ExperimentConfig) -> dict:
        with torch.no_grad():
            return training_loss(net, batch, cfg, torch.Generator().manual_seed(3), torch.device("cpu"), base.model)[1]

    plain = parts(base)
    assert plain["n_pos"] > 0 and plain["centre"] > 0 and plain["footprint"] > 0
    monkeypatch.setattr(train_mod, "pseudo_gt_frame", all_static)
    for w in (1.0, 0.25):
        cfg = dataclasses.replace(base, loss=dataclasses.replace(base.loss, static_box=w))
        got = parts(cfg)
        for k in ("centre", "dims", "yaw", "footprint"):
            assert got[k] == pytest.approx(w * plain[k], rel=1e-5), (w, k)
        assert got["kappa_pos"] == plain["kappa_pos"] and got["kappa_neg"] == plain["kappa_neg"]


def test_training_loss_backward_at_the_read_pixels_gives_the_dense_gradient() -> None:
    """For SCTNet, training_loss runs the decoder's backward at the pixels the loss reads (SCTNet.raw_at); its
    loss and the gradient of every parameter are those of the plain dense backward (another module type)."""
    from sct_core.model import SCTNet
    from sct_core.train import training_loss

    base = ExperimentConfig.tiny()
    torch.manual_seed(0)
    net = SCTNet(base.model).train()
    with torch.no_grad():  # non-zero last convs: every decoder group passes gradient to the trunk
        for p in net.parameters():
            p.add_(0.02 * torch.randn_like(p))

    class Dense(torch.nn.Module):  # not an SCTNet: training_loss takes the plain path
        def __init__(self, inner: SCTNet) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, bev: torch.Tensor) -> torch.Tensor:
            return self.inner(bev)

    rng = np.random.default_rng(0)
    pts = rng.uniform([-15, -2, 5], [15, 1.5, 35], (3000, 3)).astype(np.float32)
    positions = torch.tensor(np.stack([pts + [0.3 * k, 0, 0] for k in range(base.pgt.K + 1)]))
    T = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    bev = torch.rand(1, 3, 608, 608, generator=torch.Generator().manual_seed(1))
    batch = {"bev": bev, "positions": [positions], "T_cam_velo": [T], "points_t": [positions[0]]}

    def grads(model: torch.nn.Module) -> tuple[float, dict, list[torch.Tensor]]:
        net.zero_grad(set_to_none=True)
        gen = torch.Generator().manual_seed(3)
        total, stats = training_loss(model, batch, base, gen, torch.device("cpu"), base.model)
        total.backward()
        return total.item(), stats, [p.grad.clone() for p in net.parameters()]

    sparse_loss, sparse_stats, sparse_grads = grads(net)
    dense_loss, dense_stats, dense_grads = grads(Dense(net))
    timing = ("forward_seconds", "pgt_seconds")  # clocks, not values
    untimed = lambda stats: {k: v for k, v in stats.items() if k not in timing}  # noqa: E731
    assert sparse_stats["n_pos"] > 0 and untimed(sparse_stats) == untimed(dense_stats) and sparse_loss == dense_loss
    for (name, _), gs, gd in zip(net.named_parameters(), sparse_grads, dense_grads, strict=True):
        scale = gd.abs().max().item()
        assert scale > 0, name
        # float32 sums in another order (with cancellation over ~10^3 pixels in the bias gradients)
        torch.testing.assert_close(gs, gd, rtol=1e-4, atol=1e-4 * scale, msg=name)


def test_frames_carry_every_candidate_point_of_frame_t(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each training frame carries every candidate point of frame t (tracked or not: what the static extensions
    look at), the tracked ones among them, and training runs on them."""
    from sct_core.train import FrameDataset, collate

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    cfg = _cfg(ExperimentConfig.tiny(), epochs=1)
    item = FrameDataset(synth_root, cfg.seqs, cfg)[0]
    pts, tracked = item["points_t"].numpy(), item["positions"][0].numpy()
    assert pts.shape[1] == 3 and len(pts) > len(tracked) > 0
    # every tracked point is one of them (same frame, same camera frame)
    nearest = np.abs(pts[None, :, :] - tracked[:50, None, :]).sum(-1).min(axis=1)
    assert float(nearest.max()) < 1e-4
    assert torch.equal(collate([item])["points_t"][0], item["points_t"])
    summary = train(synth_root, tmp_path / "run", cfg, device="cpu", progress=False, max_steps=1)
    assert summary["step"] >= 1


def test_drop_points_thins_the_bev_input_per_epoch_and_nothing_else(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """train.drop_points: a frame's BEV input is made from a random part of its scan, the same draw for the same
    seed, epoch and frame (a resumed run sees what the killed one saw) and another in the next epoch; the tracks and
    the frame-t points of the pseudo-GT keep every point. Out-of-range values are refused."""
    from sct_core.train import FrameDataset

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    tiny = _cfg(ExperimentConfig.tiny(), epochs=1)
    base = dataclasses.replace(tiny, train=dataclasses.replace(tiny.train, drop_points=0.0))
    full = FrameDataset(synth_root, base.seqs, base)[0]
    cfg = dataclasses.replace(base, train=dataclasses.replace(base.train, drop_points=0.5))
    ds = FrameDataset(synth_root, cfg.seqs, cfg)
    thin, again = ds[0], ds[0]
    density = lambda item: float(item["bev"][2].sum())  # noqa: E731
    assert 0.3 * density(full) < density(thin) < 0.7 * density(full)
    assert torch.equal(thin["bev"], again["bev"])
    ds.epoch = 1
    assert not torch.equal(ds[0]["bev"], thin["bev"])
    assert torch.equal(thin["positions"], full["positions"]) and torch.equal(thin["points_t"], full["points_t"])
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="drop_points"):
            TrainConfig(drop_points=bad)


def test_stride_rotate_uses_every_frame_once_per_stride_of_epochs() -> None:
    """train.stride_rotate: each run of frame_stride epochs covers every usable frame of every sequence exactly once
    (bar the last n mod stride of each), with the same number of frames in every epoch (the cosine schedule counts
    steps from the first); a sequence shorter than the stride gives one frame an epoch, in turn; without it, every
    epoch takes frames 0, n, 2n, ..."""
    from sct_core.train import epoch_frames

    usable = {"0000": 43, "0001": 131, "0002": 6}
    epochs = [epoch_frames(usable, 6, True, e) for e in range(12)]
    assert {len(f) for f in epochs} == {7 + 21 + 1}
    first, second = sum(epochs[:6], []), sum(epochs[6:], [])
    assert sorted(first) == sorted(second) and len(set(first)) == len(first)
    assert set(first) == {(s, t) for s, n in usable.items() for t in range(n // 6 * 6)}
    assert epoch_frames(usable, 6, True, 1)[:2] == [("0000", 1), ("0000", 7)]
    short = [epoch_frames({"0010": 4, "0011": 0}, 6, True, e) for e in range(6)]
    assert [f for (f,) in short] == [("0010", t) for t in (0, 1, 2, 3, 0, 1)]
    fixed = [epoch_frames(usable, 6, False, e) for e in range(3)]
    assert fixed[0] == fixed[1] == fixed[2] and fixed[0][:3] == [("0000", 0), ("0000", 6), ("0000", 12)]
    assert len(fixed[0]) == 8 + 22 + 1


def test_prepare_caches_the_tracks_training_reads(synth_root: Path, tmp_path: Path) -> None:
    """prepare_sequence writes the tracks of every frame with K frames after it; training frames read them, equal
    to tracks computed on the fly, and take frame t's candidate points from their stored rows instead of a second
    ground fit, the same points. A grid other than the cache's computes them."""
    from sct_core.bev import BevConfig
    from sct_core.prepare import PreparedSequence, prepare_sequence
    from sct_core.track import candidate_points

    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    cache = tmp_path / "cache" / SYNTH_SEQ
    K = 2
    meta = prepare_sequence(seq, cache, progress=False, K=K)
    assert meta["tracks_now"] == SYNTH_FRAMES - K and meta["tracks_before"] == 0
    assert prepare_sequence(seq, cache, progress=False, K=K)["tracks_now"] == 0
    prepared = PreparedSequence(seq, cache)
    assert sorted(f.name for f in prepared.tracks_path(0, K).parent.iterdir()) == [
        f"{t:06d}.npz" for t in range(SYNTH_FRAMES - K)
    ]
    for t in range(SYNTH_FRAMES - K):
        cached, fresh = prepared.tracks(t, K), prepared.compute_tracks(t, K)
        np.testing.assert_array_equal(cached.point_index, fresh.point_index[fresh.valid])
        np.testing.assert_array_equal(cached.positions, fresh.positions[:, fresh.valid])
        scan = seq.velodyne(t).points
        rows, cam = candidate_points(scan, seq.calib.T_cam_velo, seq.calib.P2, prepared.image_size, BevConfig())
        np.testing.assert_array_equal(cached.candidates, rows)
        got_rows, got_cam = prepared.frame_points(t, None, scan, cached)
        np.testing.assert_array_equal(got_rows, rows)
        np.testing.assert_allclose(got_cam, cam, rtol=0, atol=1e-9)
        _, points_t = prepared.pseudo_gt_inputs(t, K, None, scan)
        np.testing.assert_allclose(points_t, cam, rtol=0, atol=1e-9)
    narrow = BevConfig(x_range_m=(2.5, 20.0))
    rows_narrow, _ = prepared.frame_points(0, narrow, None, prepared.tracks(0, K))
    assert 0 < len(rows_narrow) < len(prepared.tracks(0, K).candidates)


ADDED_AFTER_THE_CHECKPOINT: dict[str, object] = {}
"""Settings the shipped checkpoint's config predates, with the value that reproduces its training (none: the
checkpoint of 2026-12-21 stores every setting there is)."""


def shipped_command_overrides(readme: Path) -> list[str]:
    """The ``--set`` overrides of the training command on the ``| command |`` row of assets/README.md."""
    rows = [line for line in readme.read_text().splitlines() if line.startswith("| command |")]
    assert len(rows) == 1, f"{readme}: expected one '| command |' row, found {len(rows)}"
    command = re.search(r"`([^`]*sct-core train[^`]*)`", rows[0])
    assert command is not None, f"{readme}: the command row names no `sct-core train ...` command"
    words = shlex.split(command.group(1))  # as a shell splits it: a quoted override stays one word
    overrides, taking = [], False
    for word in words:
        if word.startswith("--"):
            taking = word == "--set"
        elif taking:
            overrides.append(word)
    return overrides


def test_the_shipped_checkpoint_is_the_documented_command_with_todays_defaults() -> None:
    """assets/README.md gives the `sct-core train --preset tiny [--set ...]` command that made
    assets/sct_tiny.pt: its stored experiment config is that command's as the code defines it now (a changed
    default needs a new checkpoint, or a note there)."""
    repo = Path(__file__).resolve().parents[1]
    path = repo / "assets" / "sct_tiny.pt"
    stored = torch.load(path, map_location="cpu", weights_only=True)["experiment"]
    overrides = shipped_command_overrides(repo / "assets" / "README.md")
    want = json.loads(json.dumps(dataclasses.asdict(ExperimentConfig.tiny().with_overrides(overrides))))
    # Read as every stored config is read: settings removed since with the value they always have now dropped,
    # the flat pseudo-GT section of older configs moved into its steps' sections.
    stored = without_removed(json.loads(json.dumps(stored)), str(path))
    # Settings added after the checkpoint was trained: absent from its config, and today's default must be the
    # value that does what the code did before they existed.
    for key, before in ADDED_AFTER_THE_CHECKPOINT.items():
        *sections, k = key.split(".")
        node = stored
        for sec in sections:
            node = node.setdefault(sec, {})
        node.setdefault(k, before)

    def leaves(d: dict, prefix: str = "") -> dict[str, object]:
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    have, now = leaves(stored), leaves(want)
    diff = {k: (have.get(k), v) for k, v in now.items() if have.get(k) != v}
    assert diff == {}, f"assets/sct_tiny.pt was trained with other settings than {overrides} (stored, now): {diff}"


def test_the_command_row_gives_its_overrides(tmp_path: Path) -> None:
    """The overrides are read from the command row alone, each word after --set up to the next option."""
    readme = tmp_path / "README.md"
    readme.write_text(
        "| data | `sct-core train --set train.seed=5` |\n"
        "| command | `SCT_DATA=D sct-core train --preset tiny --set train.seed=1 model.width=8 --out RUN`,"
        " then `cp` |\n"
    )
    assert shipped_command_overrides(readme) == ["train.seed=1", "model.width=8"]
    readme.write_text("| command | `SCT_DATA=D sct-core train --preset tiny --out RUN` |\n")
    assert shipped_command_overrides(readme) == []
    readme.write_text("| data | nothing |\n")
    with pytest.raises(AssertionError, match=re.escape("one '| command |' row")):
        shipped_command_overrides(readme)


def test_loss_footprint_supervises_the_box_of_every_pixel_in_a_target_footprint() -> None:
    """loss.footprint: the box channels get a gradient at the pixels inside each U+ target's footprint, not only
    at the drawn U+ pixels; the part is added to the total with its weight."""
    from sct_core.train import training_loss

    base = ExperimentConfig.tiny()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-15, -2, 5], [15, 1.5, 35], (3000, 3)).astype(np.float32)
    positions = torch.tensor(np.stack([pts + [0.3 * k, 0, 0] for k in range(base.pgt.K + 1)]))
    T = torch.tensor([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])
    batch = {
        "bev": torch.zeros(1, 3, 608, 608),
        "positions": [positions],
        "T_cam_velo": [T],
        "points_t": [positions[0]],
    }

    class Fixed(torch.nn.Module):  # the raw output itself is the parameter: its gradient shows which pixels learn
        def __init__(self) -> None:
            super().__init__()
            self.raw = torch.nn.Parameter(torch.zeros(1, 8, 152, 152))

        def forward(self, bev: torch.Tensor) -> torch.Tensor:
            return self.raw

    def run(weight: float) -> tuple[torch.Tensor, dict, int]:
        net = Fixed()
        cfg = dataclasses.replace(base, loss=dataclasses.replace(base.loss, footprint=weight))
        total, stats = training_loss(net, batch, cfg, torch.Generator().manual_seed(3), torch.device("cpu"), cfg.model)
        total.backward()
        dims_grad = net.raw.grad[0, CHANNELS["dims"]].abs().sum(0)  # (152, 152): box terms only
        return total, stats, int((dims_grad > 0).sum())

    plain, s0, n0 = run(0.0)
    dense, s1, n1 = run(2.0)
    assert s0["n_pos"] == s1["n_pos"] > 0 and "footprint" not in s0
    assert n0 <= s0["n_pos"] and n1 > 20 * s1["n_pos"]
    assert dense.item() == pytest.approx(plain.item() + 2.0 * s1["footprint"], rel=1e-5) and s1["footprint"] > 0
