"""Run settings: `--set` overrides, a resumed run's settings, and a checkpoint read with the settings it was
trained with (BEV grid, pseudo-GT anchors) by predict, the pseudo-GT job and the viewer."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core import kitti
from sct_core.bev import BevConfig
from sct_core.checkpoint import checkpoint_settings, load_model, save_model
from sct_core.config import ExperimentConfig
from sct_core.model import ModelConfig, SCTNet
from sct_core.predict import DecodeConfig, run_predict
from sct_core.train import train

from .conftest import SYNTH_SEQ
from .test_train import shipped_command_overrides

ASSET = Path(__file__).resolve().parents[1] / "assets" / "sct_tiny.pt"


def test_overrides_set_typed_values_at_dotted_keys() -> None:
    base = ExperimentConfig.tiny()
    cfg = base.with_overrides(
        [
            "pgt.K=5",
            "train.lr=5e-4",
            "train.grad_clip=2",  # an int where a float is due
            "pgt.fit.yaw_pca=3d",  # not JSON: a plain string
            "pgt.fit.max_track_residual_m=null",
            "flow=dis",
            "pgt.anchors_cam=[[0.66,1.76,0.84],[0.54,1.9,1.75],[1.88,1.63,4.58]]",
            "model.anchor_dims_lwh=[[0.84,0.66,1.76],[1.75,0.54,1.9],[4.58,1.88,1.63]]",
        ]
    )
    assert cfg.pgt.K == 5 and cfg.train.lr == 5e-4 and cfg.pgt.fit.yaw_pca == "3d" and cfg.flow == "dis"
    assert cfg.train.grad_clip == 2.0 and isinstance(cfg.train.grad_clip, float)
    assert cfg.pgt.fit.max_track_residual_m is None
    assert cfg.pgt.anchors_cam == ((0.66, 1.76, 0.84), (0.54, 1.9, 1.75), (1.88, 1.63, 4.58))
    assert cfg.model.anchor_dims_lwh == ((0.84, 0.66, 1.76), (1.75, 0.54, 1.9), (4.58, 1.88, 1.63))
    assert cfg.model.width == base.model.width and cfg.bev == base.bev  # nothing else moved
    assert sorted(d.split(":")[0] for d in cfg.differences(base)) == [
        "flow",
        "model.anchor_dims_lwh",
        "pgt.K",
        "pgt.anchors_cam",
        "pgt.fit.max_track_residual_m",
        "pgt.fit.yaw_pca",
        "train.grad_clip",
        "train.lr",
    ]
    assert base.with_overrides([]) == base


@pytest.mark.parametrize(
    ("item", "says"),
    [
        ("pgt.K", "expected KEY=VALUE"),
        ("=3", "expected KEY=VALUE"),
        ("pgtt.K=3", "has no setting 'pgtt'"),
        ("pgt.KK=3", "pgt has no setting 'KK' (it has: K,"),
        ("pgt.K.x=3", "pgt.K has no setting 'x'"),
        ("pgt=3", "pgt is a section"),
        ("pgt.K=three", "at `$.pgt.K`"),
        ("pgt.fit.yaw_pca=sideways", "at `$.pgt.fit.yaw_pca`"),
        ("bev.size=[608,608,3]", "at `$.bev.size`"),
        ("bev.size=[600,600]", "multiples of 32"),
        ("train.swa=2", "train.swa must be a share of the epochs"),
        ("train.rotate_deg=10", "train has no setting 'rotate_deg'"),
        ('pgt.anchor_names=["Car"]', "must name each of the 3"),
        ("pgt.K=0", "at least 1"),
        # One set of anchors in two sections: changing one alone is refused, with the other's value to set.
        (
            "pgt.anchors_cam=[[0.66,1.76,0.84],[0.54,1.9,1.75],[1.88,1.63,4.58]]",
            "set model.anchor_dims_lwh=[[0.84,0.66,1.76],[1.75,0.54,1.9],[4.58,1.88,1.63]]",
        ),
    ],
)
def test_a_bad_override_names_itself(item: str, says: str) -> None:
    with pytest.raises(ValueError, match="--set") as err:
        ExperimentConfig.tiny().with_overrides([item])
    assert says in str(err.value) and item.split("=")[0] in str(err.value)


def test_configs_round_trip_through_json_and_missing_fields_take_defaults() -> None:
    for cfg in (ExperimentConfig.tiny(), ExperimentConfig.kitti()):
        again = ExperimentConfig.from_json(json.loads(json.dumps(cfg.to_json())))
        assert again == cfg and isinstance(again.pgt.anchors_cam[0], tuple)
    d = ExperimentConfig.tiny().to_json()
    del d["train"]["drop_points"], d["loss"]
    assert ExperimentConfig.from_json(d) == ExperimentConfig.tiny()
    d["pgt"]["sample"]["tau"] = "high"
    with pytest.raises(ValueError, match=r"run/config.json: .*\$\.pgt\.sample\.tau"):
        ExperimentConfig.from_json(d, source="run/config.json")


def test_the_shipped_checkpoint_reads_as_its_command() -> None:
    """The settings read back from assets/sct_tiny.pt are the tiny preset with the overrides of the training
    command in assets/README.md."""
    _, state = load_model(ASSET)
    overrides = shipped_command_overrides(ASSET.parent / "README.md")
    assert checkpoint_settings(state, str(ASSET)) == ExperimentConfig.tiny().with_overrides(overrides)


def test_a_bare_model_file_reads_with_its_own_anchors(tmp_path: Path) -> None:
    cfg = dataclasses.replace(ModelConfig.tiny(), anchor_dims_lwh=((0.84, 0.66, 1.76), (4.58, 1.88, 1.63)))
    save_model(tmp_path / "bare.pt", SCTNet(cfg), cfg)  # no experiment entry
    _, state = load_model(tmp_path / "bare.pt")
    run = checkpoint_settings(state)
    assert run.model == cfg and run.pgt.anchors_cam == ((0.66, 1.76, 0.84), (1.88, 1.63, 4.58))
    assert run.pgt.anchor_names == ("Anchor0", "Anchor1")
    assert run.bev == BevConfig()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    from sct_core.checkpoint import run_settings

    with pytest.raises(ValueError, match="junk.pt: not a loadable sct checkpoint"):
        run_settings(tmp_path / "junk.pt")


def _small_run(tiny: ExperimentConfig) -> ExperimentConfig:
    return dataclasses.replace(
        tiny,
        seqs=(SYNTH_SEQ,),
        train=dataclasses.replace(tiny.train, epochs=1, batch_size=1, frame_stride=1, log_every=1),
    )


def test_resume_refuses_other_settings_and_touches_nothing(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sct_core.cli import run

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    cfg = _small_run(ExperimentConfig.tiny())
    out = tmp_path / "run"
    train(synth_root, out, cfg, device="cpu", progress=False, max_steps=1)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    with pytest.raises(ValueError, match=r"--resume: .*pgt\.K: 3 vs 5") as err:
        train(synth_root, out, cfg.with_overrides(["pgt.K=5"]), device="cpu", progress=False, resume=True)
    assert "train.num_workers" not in str(err.value)
    # The command line: the preset alone differs from the run's (kitti's is the default without --resume).
    argv = ["train", "--out", str(out), "--root", str(synth_root), "--device", "cpu", "--resume"]
    assert run([*argv, "--preset", "kitti", "--seqs", SYNTH_SEQ]) == 2
    assert "model.width: 16 vs 64" in capsys.readouterr().err.replace("\n", " ")
    assert run([*argv, "--set", "pgt.K=5"]) == 2
    assert "pgt.K: 3 vs 5" in capsys.readouterr().err
    # --set given twice: both groups count (a later occurrence must not drop an earlier one).
    assert run([*argv, "--set", "pgt.K=5", "--set", "pgt.sample.n_samples=7"]) == 2
    err = capsys.readouterr().err.replace("\n", " ")
    assert "pgt.K: 3 vs 5" in err and "pgt.sample.n_samples:" in err and "vs 7" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # --resume alone takes the run's settings (its one epoch is done: nothing left to train), and so does a
    # change that no number depends on.
    assert run(argv) == 0
    assert run([*argv, "--workers", "1"]) == 0
    assert (out / "checkpoint.pt").read_bytes() == before["checkpoint.pt"]


def test_train_command_applies_set(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sct_core.cli import run

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    argv = ["train", "--out", str(out), "--root", str(synth_root), "--device", "cpu", "--preset", "tiny"]
    argv += ["--seqs", SYNTH_SEQ, "--epochs", "1", "--batch-size", "4"]
    assert (
        run([*argv, "--set", "train.frame_stride=2", "pgt.sample.n_samples=5", "--set", "pgt.sample.n_samples=20"]) == 0
    )
    saved = json.loads((out / "config.json").read_text())
    assert saved["train"]["frame_stride"] == 2 and saved["pgt"]["sample"]["n_samples"] == 20
    _, state = load_model(out / "model.pt")
    assert checkpoint_settings(state).pgt.sample.n_samples == 20
    assert run([*argv[:-6], "--out", str(tmp_path / "other"), "--set", "pgt.n_sample=20"]) == 2


def test_predict_reads_the_scan_on_the_grid_the_model_was_trained_on(synth_root: Path, tmp_path: Path) -> None:
    """A model trained on a grid 20 m deep (the paper's: 37.5 m) boxes nothing beyond it."""
    near = dataclasses.replace(ExperimentConfig.tiny(), bev=BevConfig(x_range_m=(2.5, 22.5), size=(320, 608)))
    model, _ = load_model(ASSET)
    decode = DecodeConfig(score_threshold=0.0, refine=False)
    depth = {}
    for name, experiment in (("bare", None), ("near", near)):
        ckpt = tmp_path / f"{name}.pt"
        save_model(ckpt, model, model.cfg, None if experiment is None else {"experiment": experiment.to_json()})
        path = run_predict(ckpt, synth_root, SYNTH_SEQ, tmp_path / name, decode, progress=False)
        depth[name] = float(np.max(kitti.read_labels(path).loc_cam[:, 2]))
    assert depth["bare"] > 30.0  # the paper's grid, for a model file without its run's settings
    assert depth["near"] < 22.5 + ModelConfig().max_offset_m


def test_predict_decodes_and_refits_with_the_settings_the_model_was_trained_with(
    synth_root: Path, tmp_path: Path
) -> None:
    """The same weights under three runs' settings: a 5.5 m vehicle anchor decodes longer cars, and a refit that
    needs more points than any crop holds (``pgt.min_points``) leaves exactly the network's boxes (with every box
    kept after the refit: the NMS after it also drops network boxes that overlap), which the paper's settings
    refit."""
    trained, _ = load_model(ASSET)
    runs = {
        "paper": ExperimentConfig.tiny(),
        "long": ExperimentConfig.tiny().with_overrides(
            [
                "pgt.anchors_cam=[[0.45,1.7,0.27],[0.54,1.9,1.75],[1.88,1.63,5.5]]",
                "model.anchor_dims_lwh=[[0.27,0.45,1.7],[1.75,0.54,1.9],[5.5,1.88,1.63]]",
            ]
        ),
        "no_fit": ExperimentConfig.tiny().with_overrides(["pgt.min_points=1000000"]),
    }
    out = {}
    for name, experiment in runs.items():
        model = SCTNet(experiment.model)
        model.load_state_dict(trained.state_dict())
        ckpt = tmp_path / f"{name}.pt"
        save_model(ckpt, model, model.cfg, {"experiment": experiment.to_json()})
        out[name] = run_predict(ckpt, synth_root, SYNTH_SEQ, tmp_path / name, progress=False).read_bytes()
    every = DecodeConfig(refit_nms_iou=1.0)
    unfitted = run_predict(tmp_path / "no_fit.pt", synth_root, SYNTH_SEQ, tmp_path / "unfitted", every, progress=False)
    raw = run_predict(
        tmp_path / "paper.pt", synth_root, SYNTH_SEQ, tmp_path / "raw", DecodeConfig(refine=False), progress=False
    )
    assert unfitted.read_bytes() == raw.read_bytes() != out["paper"]
    assert out["no_fit"] != out["paper"]
    lengths = {}
    for name in ("paper", "long"):
        labels = kitti.read_labels(tmp_path / name / f"{SYNTH_SEQ}.txt")
        lengths[name] = labels.dims_hwl[labels.type == "Car", 2]
    assert len(lengths["paper"]) and len(lengths["long"])
    # On 0010's first frames: medians 4.22 against 4.07 m, longest 5.01 against 4.72 m.
    assert np.median(lengths["long"]) > np.median(lengths["paper"]) + 0.05


def test_the_viewer_and_the_pseudo_gt_job_take_the_run_settings(synth_root: Path, tmp_path: Path) -> None:
    from sct_core.data import cache_dir
    from sct_core.prepare import PreparedSequence
    from sct_core.pseudo_gt_job import run_pseudo_gt
    from sct_viz.sources import Sources

    model, _ = load_model(ASSET)
    run = ExperimentConfig.tiny().with_overrides(["pgt.K=2", "pgt.sample.n_samples=7"])
    ckpt = tmp_path / "k2.pt"
    save_model(ckpt, model, model.cfg, {"experiment": run.to_json()})
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    cache = cache_dir(synth_root) / "training" / SYNTH_SEQ
    src = Sources(seq, PreparedSequence(seq, cache), checkpoint=ckpt)
    assert src.pgt_cfg == run.pgt and src.bev_cfg == run.bev
    assert src.last_trace_frame == seq.num_frames - 2 - 1
    summary = run_pseudo_gt(synth_root, SYNTH_SEQ, tmp_path / "pg", cache, None, ckpt, progress=False)
    assert summary["K"] == 2 and summary["config"]["sample"]["n_samples"] == 7
    from sct_core.outputs import file_sha256

    assert summary["checkpoint"] == str(ckpt) and summary["checkpoint_sha256"] == file_sha256(ckpt)
    # The views outline the grid the model reads.
    from sct_viz.scene import frame_scene

    near = dataclasses.replace(run, bev=BevConfig(x_range_m=(2.5, 22.5), size=(320, 608)))
    save_model(ckpt, model, model.cfg, {"experiment": near.to_json()})
    src = Sources(seq, PreparedSequence(seq, cache), checkpoint=ckpt)
    assert float(frame_scene(seq, 0, bev_cfg=src.bev_cfg).grid[..., 0].max()) == 22.5
    assert float(frame_scene(seq, 0).grid[..., 0].max()) == 40.0
    assert summary["n_frames"] == seq.num_frames - 2


def test_the_pseudo_gt_command_takes_pgt_settings(
    synth_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sct_core.cli import run

    argv = ["pseudo-gt", "--root", str(synth_root), "--seq", SYNTH_SEQ, "--out", str(tmp_path / "pg")]
    assert run([*argv, "--checkpoint", str(ASSET), "--set", "pgt.sample.n_samples=5", "pgt.K=2"]) == 0
    summary = json.loads((tmp_path / "pg" / "summary.json").read_text())
    assert summary["config"]["sample"]["n_samples"] == 5 and summary["K"] == 2 and summary["model"] == str(ASSET)
    capsys.readouterr()
    assert run([*argv, "--set", "train.lr=1"]) == 2
    assert "pgt.* settings only" in capsys.readouterr().err


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.text(max_size=40),
            st.builds(
                lambda k, v: f"{k}={v}",
                st.sampled_from(["pgt.K", "train.lr", "bev.size", "pgt.anchors_cam", "model.width", "flow", "pgt"]),
                st.one_of(st.text(max_size=20), st.sampled_from(["[]", "[[1,2]]", "null", "-1", "1e400", "{}"])),
            ),
        ),
        max_size=3,
    )
)
def test_any_set_items_give_a_config_or_a_clear_error(items: list[str]) -> None:
    try:
        cfg = ExperimentConfig.tiny().with_overrides(items)
    except ValueError as exc:
        assert str(exc).startswith("--set"), exc
    else:
        assert isinstance(cfg, ExperimentConfig)


def test_removed_train_and_loss_settings_load_only_with_the_value_they_always_have() -> None:
    """A run config saved before train.flip_y / shadows / rotate_deg and loss.offset_prior_on were removed loads
    when it holds their value of today's method, and is an error naming the source and the setting otherwise."""
    from sct_core.config import REMOVED_LOSS_SETTINGS, REMOVED_TRAIN_SETTINGS

    d = ExperimentConfig.tiny().to_json()
    d["train"].update(REMOVED_TRAIN_SETTINGS)
    d["loss"].update(REMOVED_LOSS_SETTINGS)
    assert ExperimentConfig.from_json(d, source="old/config.json") == ExperimentConfig.tiny()
    for section, key, value in (
        ("train", "flip_y", 0.5),
        ("train", "shadows", 3),
        ("loss", "offset_prior_on", "background"),
    ):
        bad = json.loads(json.dumps(d))
        bad[section][key] = value
        with pytest.raises(ValueError, match=rf"old/config\.json: {section}\.{key}={value!r} is no longer supported"):
            ExperimentConfig.from_json(bad, source="old/config.json")


def test_a_flat_pseudo_gt_section_loads_into_the_steps_sections() -> None:
    """A config stored before the pseudo-GT's steps had sections of their own (the shipped checkpoint's) loads with
    each setting in its step's section; a flat name in --set says where the setting is now; one setting given both
    ways is an error naming it."""
    flat = {"tau": 0.1, "recentre": 2, "cluster_m": None, "amodal_margin": 1.5, "K": 4}
    cfg = ExperimentConfig.from_json({"pgt": flat}, source="old.json").pgt
    assert (cfg.sample.tau, cfg.complete.recentre, cfg.static.cluster_m, cfg.complete.margin, cfg.K) == (
        0.1,
        2,
        None,
        1.5,
        4,
    )
    assert cfg.sample.n_samples == 60 and cfg.static.box  # the rest: defaults
    with pytest.raises(ValueError, match=r"--set 'pgt.tau=0.2': pgt.tau is pgt.sample.tau"):
        ExperimentConfig().with_overrides(["pgt.tau=0.2"])
    with pytest.raises(ValueError, match=r"^old.json: pgt.tau and pgt.sample.tau are one setting, given twice"):
        ExperimentConfig.from_json({"pgt": {"tau": 0.1, "sample": {"tau": 0.2}}}, source="old.json")


@pytest.mark.parametrize(
    ("item", "flag"),
    [
        ("train.epochs=2", "--epochs"),
        ("train.batch_size=4", "--batch-size"),
        ("train.num_workers=1", "--workers"),
        ('seqs=["0010"]', "--seqs"),
        ("flow=dis", "--flow"),
    ],
)
def test_train_takes_each_setting_by_one_route(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], item: str, flag: str
) -> None:
    """A setting that sct-core train has an option for is refused in --set, with the option named, before anything
    is read or written."""
    from sct_core.cli import run

    out = tmp_path / "run"
    assert run(["train", "--out", str(out), "--preset", "tiny", "--set", item]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"sct-core: error: --set {item!r}: {item.partition('=')[0]} is set by {flag}"]
    assert not out.exists()
