"""``sct-core``: the command line of the method (data, preparation; training and evaluation build on these).

Each subcommand is a plain function whose docstring is its ``--help``; ``entrypoint`` turns the expected failures
(bad files, unknown sequences, bad arguments) into one clear line on stderr and exit status 2, and Ctrl-C into
exit status 130 after the finished work has been kept.

Ctrl-C: every long-running command shows a progress bar and writes its results in finished pieces (frames,
sequences, epochs), each atomically; on Ctrl-C it stops, keeps those pieces, and prints one line on stderr saying
what was kept and how to continue (run the same command again; ``train --resume``), then exits with status 130.
Worker processes ignore Ctrl-C (the terminal sends it to them too) and leave the stopping to the main process, so
no traceback is printed.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from sct_core import kitti
from sct_core.data import cache_dir, ensure_sequences, parse_frames, resolve_root
from sct_core.decoding import DecodeConfig
from sct_core.outputs import check_output
from sct_core.workers import INTERRUPTS, interrupt_message, is_interrupt, keep_freed_memory

RootArg = Annotated[
    Path | None,
    tyro.conf.arg(
        help="KITTI tracking root (holds training/); default: $SCT_KITTI_ROOT, else the embedded "
        "synthetic data set, generated on first use."
    ),
]

# `--set` takes several items and may be given more than once (`--set a=1 b=2 --set c=3`): each occurrence is one
# group, and the groups are joined in order (_set_items). A plain tuple would keep the last occurrence alone and drop
# the earlier ones without a word.
Split = Literal["training", "testing"]

SetArg = Annotated[
    tuple[tuple[str, ...], ...],
    tyro.conf.arg(
        name="set",
        metavar="KEY=VALUE",
        help="settings of the run's config (config.json) to change, dotted and JSON-valued, e.g. --set pgt.K=5 "
        "train.lr=5e-4 'pgt.anchors_cam=[[0.66,1.76,0.84],[0.54,1.9,1.75],[1.88,1.63,4.58]]' (a setting with an "
        "option of its own above is set by that option)",
    ),
    tyro.conf.UseAppendAction,
]

PgtSetArg = Annotated[
    tuple[tuple[str, ...], ...],
    tyro.conf.arg(
        name="set",
        metavar="pgt.FIELD=VALUE",
        help="pseudo-GT settings to change from the checkpoint's run's (the paper's without one), JSON-valued, "
        "e.g. --set pgt.sample.n_samples=120 pgt.K=5",
    ),
    tyro.conf.UseAppendAction,
]


def _set_items(groups: tuple[tuple[str, ...], ...]) -> tuple[str, ...]:
    """The ``KEY=VALUE`` items of every ``--set`` occurrence, in the order given (a later one wins on a key)."""
    return tuple(item for group in groups for item in group)


TRAIN_FLAGS: dict[str, str] = {
    "train.epochs": "--epochs",
    "train.batch_size": "--batch-size",
    "train.num_workers": "--workers",
    "seqs": "--seqs",
    "flow": "--flow",
}
"""Settings of a run that ``sct-core train`` takes as options of their own: one route each, so --set refuses them."""


def _train_set_items(groups: tuple[tuple[str, ...], ...]) -> tuple[str, ...]:
    """The ``--set`` items of ``sct-core train``; ValueError naming the option for a setting that has one."""
    items = _set_items(groups)
    for item in items:
        key = item.partition("=")[0].strip()
        if key in TRAIN_FLAGS:
            raise ValueError(f"--set {item!r}: {key} is set by {TRAIN_FLAGS[key]}")
    return items


def info(
    root: RootArg = None,
    seq: str | None = None,
    json_out: Annotated[bool, tyro.conf.arg(name="json")] = False,
    split: Split = "training",
) -> None:
    """Describe a KITTI tracking folder: sequences, frames per modality, missing frames, labels per type.

    Each sequence is also checked as the other commands read it, without decoding scans or images: calibration,
    poses (a line per frame), scan sizes, image sizes (every PNG header), labels. Problems are listed under their
    sequence, and then the exit status is 2.

    Args:
        root: KITTI tracking root.
        seq: only this sequence (e.g. 0010); with the embedded default it is generated if needed.
        json_out: print JSON instead of a table.
        split: training or testing.
    """
    data_root = resolve_root(root)
    if seq is not None:
        seq = kitti.seq_name(seq, "--seq")
        ensure_sequences(data_root, [seq])
    elif data_root.origin == "default" and not data_root.path.is_dir():
        raise FileNotFoundError(
            f"the embedded default data set has not been generated yet ({data_root.path}); "
            "run `sct-core info --seq 0010` or `sct-core synth` first, or pass --root"
        )
    report = kitti.info(data_root.path, seq, split)
    report["root_origin"] = data_root.origin
    bad = {name: s["problems"] for name, s in report["sequences"].items() if s["problems"]}
    if json_out:
        print(json.dumps(report, indent=2))
    else:
        origin = f"{data_root.origin}{', synthetic' if data_root.synthetic else ''}"
        print(f"KITTI tracking root: {data_root.path} ({origin})")
        for name, s in report["sequences"].items():
            counts = ", ".join(f"{k} {v}" for k, v in s["frames"].items())
            print(f"  {name}: {counts}")
            missing = {k: v for k, v in s.get("missing_frames", {}).items() if v}
            for k, v in missing.items():
                shown = ", ".join(map(str, v[:10])) + (" ..." if len(v) > 10 else "")
                print(f"    missing {k}: {len(v)} frames ({shown})")
            if s.get("label_counts"):
                labels = ", ".join(f"{t} {n}" for t, n in sorted(s["label_counts"].items()))
                print(f"    labels: {labels}; tracks {s.get('num_tracks', 0)}")
            for problem in s["problems"]:
                print(f"    problem: {problem}")
    if bad:
        n = sum(len(v) for v in bad.values())
        raise kitti.KittiFormatError(
            f"{n} problem(s) in sequence(s) {', '.join(bad)} of {data_root.path} (listed above); the other "
            f"commands refuse them. The first: {next(iter(bad.values()))[0]}"
        )


def synth(
    out: Path,
    seqs: str = "0000-0011",
    frames: int | None = None,
    seed: int = 0,
    workers: int = 0,
    force: bool = False,
) -> None:
    """Write synthetic sequences in the exact KITTI tracking layout (the embedded default data set).

    A street with buildings, trees, poles, parked and moving cars, cyclists and pedestrians, seen by an
    HDL-64E-like LiDAR and KITTI's left camera, with exact flow (flow_02/) and depth (depth_02/) beside the KITTI
    files. Finished sequences are skipped unless --force; an interrupted one continues from its finished frames.
    --out must be a new folder or one synth made: it never writes into a data set of other origin.

    Args:
        out: output root (training/ is created inside).
        seqs: sequences, e.g. 0000-0011 or 0010,0011.
        frames: frames per sequence; default: KITTI's own lengths scaled by 0.3 for 0000-0009 and by 0.1 for the
            others (at least 20).
        seed: random seed; the same seed gives the same files.
        workers: worker processes, 0 or more; 0 = all CPU cores.
        force: regenerate sequences that are already complete (only ever the generator's own: a folder holding
            data it did not write is refused, with or without --force).
    """
    from sct_core.synth.generate import SynthConfig, generate

    if workers < 0:
        raise ValueError(f"--workers must be 0 (every CPU core) or more, got {workers}")
    names = kitti.seq_names(seqs)
    cfg = SynthConfig(seed=seed, frames=frames, workers=workers)
    for name in names:
        cfg.n_frames(name)  # validates --frames before anything is written
    done = generate(out, names, cfg, progress=True, force=force)
    skipped = [s for s in names if s not in done]
    print(f"wrote {len(done)} sequence(s) to {out}" + (f"; already complete: {', '.join(skipped)}" if skipped else ""))


def import_raw(drive: Path, out: Path, seq: str = "0000", calib_dir: Path | None = None) -> None:
    """Lay a KITTI raw-data drive (or a folder of drives) out as tracking sequences, for every other command.

    Links, nothing copied: OUT/training/velodyne/SSSS/NNNNNN.bin and image_02/SSSS/NNNNNN.png point at the drive's
    velodyne_points/data/ and image_02/data/ files; calib/SSSS.txt is the date's calibration in tracking keys, and
    oxts/SSSS.txt the drive's OxTS rows (the poses come from them as for KITTI tracking; without OxTS, add
    poses/SSSS.txt). Raw drives carry no labels: the viewer and reports then show no GT comparison.

    Args:
        drive: a drive folder DATE_drive_NNNN_sync (holding velodyne_points/data/), or a folder of drives (a date
            folder), laid out in name order as sequences --seq, --seq + 1, ...
        out: the tracking root to write: a new or empty folder, or one import-raw made (a sequence already there is
            replaced); never inside a data set.
        seq: the first sequence number, e.g. 0000.
        calib_dir: folder holding calib_cam_to_cam.txt, calib_velo_to_cam.txt and calib_imu_to_velo.txt; default:
            the drive folder, else its date folder.
    """
    from sct_core.layouts import import_raw as run_import

    done = run_import(drive, out, seq, calib_dir)
    for d in done:
        print(
            f"imported {d.drive} as sequence {d.seq} of {out}: {d.scans} scans, {d.images} images, "
            f"{d.oxts} OxTS rows (links to the drive's files)"
        )
        for note in d.notes:
            print(f"  note: {note}")
    seqs = " ".join(d.seq for d in done)
    print(f"next: for s in {seqs}; do sct-core prepare --root {out} --seq $s --flow dis; done")


def prepare(
    seq: str,
    root: RootArg = None,
    flow: str | None = None,
    workers: int = 1,
    split: Split = "training",
    K: int | None = None,
) -> None:
    """Cache the sparse depth images, optic flow, poses and point tracks of a sequence for training and the viewer.

    Resumable: frames already prepared are skipped; an interrupted run keeps every finished frame.

    Args:
        seq: sequence, e.g. 0010.
        root: KITTI tracking root.
        flow: 'synthetic' (the generator's exact flow), 'dis' / 'dis:fast' / 'dis:ultrafast' / 'dis:medium'
            (OpenCV DIS), or a folder of NNNNNN.npy / .png flow files (e.g. RAFT output); default: synthetic
            where available, else dis.
        workers: worker processes, 1 or more (1: in this process).
        split: training or testing.
        K: frames each point is tracked forward, 1 .. the sequence's frames - 1; default: the pseudo-GT's K (3),
            and no tracks for a sequence too short for it (training prepares its own).
    """
    from sct_core.prepare import prepare_sequence
    from sct_core.pseudo_gt import PseudoGTConfig

    if workers < 1:
        raise ValueError(f"--workers must be at least 1 (1: in this process), got {workers}")
    if K is not None and K < 1:
        raise ValueError(f"--K must be at least 1, got {K}")
    name = kitti.seq_name(seq, "--seq")
    data_root = ensure_sequences(resolve_root(root), [name])
    sequence = kitti.KittiTracking(data_root.path, split).sequence(name)
    n = sequence.num_frames
    if K is not None and K >= n:
        raise ValueError(f"--K must be less than the {n} frames of sequence {name} (1..{n - 1}), got {K}")
    K = PseudoGTConfig().K if K is None else K
    meta = prepare_sequence(sequence, cache_dir(data_root.path) / split / name, flow, workers=workers, K=K)
    print(
        f"prepared {meta['seq']}: {meta['frames']} frames (flow {meta['flow']}), "
        f"{meta['prepared_now']} now, {meta['prepared_before']} already; tracks (K = {K}) of "
        f"{meta['tracks_now'] + meta['tracks_before']} frames, {meta['tracks_now']} now; cache {meta['cache']}"
    )
    if meta["frames_without_scan"]:
        print(f"  skipped {meta['frames_without_scan']} frame(s) without a scan (nothing cached for them)")
    if meta["cache_files_repaired"]:
        print(f"  recomputed {meta['cache_files_repaired']} damaged cache file(s)")


def _frames_text(frames: list[int]) -> str:
    """``[3, 4, 9]`` -> ``"3 frames (3, 4, 9)"``, the first ten shown."""
    shown = ", ".join(map(str, frames[:10])) + (" ..." if len(frames) > 10 else "")
    return f"{len(frames)} frame{'s' if len(frames) != 1 else ''} ({shown})"


def _frame_range(spec: str | None) -> tuple[int, int] | None:
    """``--frames A:B`` of pseudo-gt (either end may be left out) as (A, B); B past the end means to the last."""
    if spec is None:
        return None
    a, b, step = parse_frames(spec, open_end=True)
    if step != 1:
        raise ValueError(f"--frames takes A:B here (every frame from A to B-1), got {spec!r}")
    return a, (1 << 30) if b is None else b


def pseudo_gt(
    seq: str,
    out: Path,
    root: RootArg = None,
    frames: str | None = None,
    checkpoint: Path | None = None,
    dense: bool = False,
    flow: str | None = None,
    device: str = "cpu",
    split: Split = "training",
    overrides: PgtSetArg = (),
    force: bool = False,
) -> None:
    """Generate pseudo-GT boxes for frames of a sequence: KITTI results files, per-frame traces and summary.json.

    Without a checkpoint the box centres come from an untrained model (offset 0 from the pillar centres), as at the
    start of training. The settings are the checkpoint's run's (the paper's without one); --set pgt.FIELD=VALUE
    changes them. With GT present, summary.json holds the pseudo-GT precision and the recall of moving objects;
    without a label file (a drive of one's own), null for both.
    Resumable: traces already in --out made with the same settings are reused (the draws of frame t are seeded by t).
    A frame whose scans t..t+K are not all there is skipped, and the skipped frames are printed.

    Args:
        seq: sequence, e.g. 0010.
        out: output folder (SSSS.txt, traces/SSSS/NNNNNN.npz, summary.json); never in a data set's modality
            folders, and files there that are not a pseudo-GT output are replaced only with --force.
        root: KITTI tracking root.
        frames: frame range A:B (B excluded); default: every frame with K frames after it.
        checkpoint: trained model checkpoint (from sct-core train).
        dense: every output pixel and every anchor instead of N = 60 drawn pixels.
        flow: optic flow source, as for `sct-core prepare`.
        device: cpu or cuda.
        split: training or testing.
        force: write into an --out holding files that are not a pseudo-GT output.
    """
    from sct_core.pseudo_gt_job import run_pseudo_gt

    name = kitti.seq_name(seq, "--seq")
    data_root = ensure_sequences(resolve_root(root), [name])
    summary = run_pseudo_gt(
        data_root.path,
        name,
        out,
        cache_dir(data_root.path) / split / name,
        _frame_range(frames),
        checkpoint,
        dense,
        flow=flow,
        device=device,
        split=split,
        overrides=_set_items(overrides),
        force=force,
    )
    line = (
        f"pseudo-gt {name} ({summary['mode']}): {summary['n_frames']} frames, "
        f"{summary['seconds_per_frame'] * 1000:.1f} ms/frame, |U+| {summary['n_positive']}, "
        f"|U-| {summary['n_negative']}, anchors {summary['anchors_chosen']}"
        + (f", static held at confidence 1 {summary['n_held']}" if summary.get("n_held") else "")
    )
    print(line)
    if skipped := summary["frames_skipped"]:
        print(f"  skipped {_frames_text(skipped)} without scans at t..t+{summary['K']} to track")
    q = summary.get("quality")
    if q and q.get("precision") is None:
        print(f"  {q.get('note', 'no labels: no precision or recall')}")
    elif q:

        def fmt(d: dict) -> str:
            return ", ".join(f"{k} {'-' if v is None else f'{v:.2f}'}" for k, v in d.items())

        print(f"  precision (BEV IoU >= {q['iou_threshold_bev']}): {fmt(q['precision'])}")
        print(f"  recall of GT moving > {q['moving_mps']} m/s: {fmt(q['recall_moving'])}")
        st = q.get("static_boxes")
        if st:
            print(f"  of them static boxes from frame t ({st['n']['all']}): precision {fmt(st['precision'])}")
        ig = q.get("ignored")
        if ig and ig["n_ignored"]:
            pct = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            print(
                f"  U- left out of the confidence loss: {ig['n_ignored']}, in a GT box {pct(ig['precision'])} "
                f"(static {pct(ig['precision_static'])}); of the U- in static GT boxes {pct(ig['recall_static'])}, "
                f"of those outside GT {pct(ig['false_rate'])}"
            )
    print(f"  wrote {out}")


def evaluate(
    predictions: Path,
    out: Path,
    root: RootArg = None,
    seqs: str = "0010,0011",
    format: Literal["kitti", "ab3dmot"] = "kitti",
    protocol: Literal["tcr", "pooled"] = "tcr",
    split: Split = "training",
    pred_region: bool = False,
    force: bool = False,
) -> None:
    """Class-agnostic object discovery mAP (BEV and 2D, IoU 0.1-0.7) and per-class accuracy against KITTI GT.

    Reads label_02, calib and the predictions, the scans' file names (a sequence's frames are those with a scan:
    a label of a frame without one is an error) and the images' PNG headers (the image size; they must agree),
    never a scan's or an image's content. GT rows of types that are neither evaluated nor ignored on purpose
    (DontCare, Misc), e.g. a misspelt 'car', are counted and printed per type. Both protocols are always computed
    and written to the metrics file; --protocol picks the one shown first.

    Args:
        predictions: folder of predictions: SSSS.txt results files (kitti) or <Class>/SSSS.txt (ab3dmot).
        out: metrics JSON to write; an existing file is replaced only if it is a metrics file (else --force), and
            never one of the prediction or label files read.
        root: KITTI tracking root.
        seqs: sequences to evaluate, e.g. 0010,0011.
        format: prediction file layout.
        protocol: tcr (per-frame AP averaged over frames, as TCR's public evaluation) or pooled.
        split: training or testing.
        pred_region: also drop the predictions whose centre lies outside the ground-truth region (-16 <= X <= 16,
            2 <= Z <= 34 m); TCR's code keeps every one whose centre is in the image.
        force: replace an existing --out that is not a metrics file.
    """
    from sct_core.evaluate import GT_TYPES, IGNORED_TYPES, EvalConfig, markdown_table, run_evaluate

    names = kitti.seq_names(seqs)
    data_root = ensure_sequences(resolve_root(root), names)
    cfg = EvalConfig(pred_region=pred_region)
    metrics = run_evaluate(data_root.path, names, predictions, format, protocol, out, cfg, split, force=force)
    print(markdown_table(metrics, protocol))
    if unknown := metrics["gt_unknown_types"]:
        counts = ", ".join(f"{t} {n}" for t, n in unknown.items())
        print(
            f"note: {sum(unknown.values())} GT row(s) of types not evaluated, by type: {counts} "
            f"(evaluated: {', '.join(GT_TYPES)}; ignored: {', '.join(IGNORED_TYPES)})"
        )
    print(f"wrote {out}")


def train(
    out: Path,
    root: RootArg = None,
    preset: Literal["kitti", "tiny"] | None = None,
    epochs: int | None = None,
    resume: bool = False,
    device: Literal["auto", "cpu", "cuda"] = "auto",
    seqs: str | None = None,
    batch_size: int | None = None,
    workers: int | None = None,
    flow: str | None = None,
    overrides: SetArg = (),
) -> None:
    """Train the detector without labels: pseudo-GT generated online every step from the current model.

    The kitti preset is the paper's (ResNet-18 + FPN, Adam 1e-3, cosine annealing, 300 epochs on 0000-0009); tiny
    trains a narrow network on a CPU (26 epochs of every sixth frame, a new sixth each epoch; 25-40 minutes).
    Checkpoints are written every epoch; --resume continues a killed run exactly, with the run's own settings (any
    option given with it must agree with them). Under torchrun the same command trains on several GPUs
    (DistributedDataParallel).

    Args:
        out: run folder (config.json, metrics.jsonl, curves.png, checkpoint.pt, model.pt).
        root: KITTI tracking root.
        preset: kitti (the paper's settings; the default) or tiny (CPU); with --resume, the run's own.
        epochs: the number of epochs, at least 1; default from the preset.
        resume: continue the run in --out from its last checkpoint.
        device: auto (CUDA when available), cpu or cuda.
        seqs: training sequences (default 0000-0009).
        batch_size: frames per step (per GPU under torchrun), at least 1; default from the preset.
        workers: data-loading worker processes, 0 (in the main process) or more; default from the preset.
        flow: optic flow of the point tracks, as for `sct-core prepare` (synthetic, dis, dis:<preset> or a folder
            of flow files); default: the generator's exact flow where the data set has it, else dis.
    """
    import dataclasses

    from sct_core.checkpoint import run_settings
    from sct_core.config import PRESETS
    from sct_core.train import is_run_folder
    from sct_core.train import train as run_train

    # Checked as given: 0 is a value, not "the preset's" (which leaving the option out means).
    for option, value, least in (("--epochs", epochs, 1), ("--batch-size", batch_size, 1), ("--workers", workers, 0)):
        if value is not None and value < least:
            raise ValueError(f"{option} must be at least {least}, got {value}")
    items = _train_set_items(overrides)
    check_output(
        out,
        "--out",
        kind="dir",
        writes=["config.json", "metrics.jsonl", "curves.png", "model.pt", "checkpoint.pt"],
        inputs={"--root": root},
        own=lambda _path: is_run_folder(Path(out)),
        command="sct-core train",
    )
    cfg = run_settings(Path(out) / "checkpoint.pt") if resume and preset is None else PRESETS[preset or "kitti"]()
    names = tuple(kitti.seq_names(seqs)) if seqs else cfg.seqs
    t = cfg.train
    t = dataclasses.replace(
        t,
        epochs=t.epochs if epochs is None else epochs,
        batch_size=t.batch_size if batch_size is None else batch_size,
        num_workers=t.num_workers if workers is None else workers,
    )
    cfg = dataclasses.replace(cfg, seqs=names, train=t, flow=flow or cfg.flow).with_overrides(items)
    data_root = ensure_sequences(resolve_root(root), list(names))
    summary = run_train(data_root.path, out, cfg, resume=resume, device=device)
    if summary:
        print(
            f"trained {summary['epoch'] + 1} epochs ({summary['step']} steps), last epoch loss {summary['loss']:.4f}; "
            f"run in {out}"
        )


@dataclasses.dataclass(frozen=True)
class _DecodeOptions(DecodeConfig):
    """DecodeConfig as `sct-core predict` parses it: checked when predict builds the DecodeConfig, so that a value
    out of range is the command's one-line error rather than the parser's."""

    def __post_init__(self) -> None:
        pass


DEFAULT_DECODE = _DecodeOptions()


def predict(
    checkpoint: Path,
    seq: str,
    out: Path,
    root: RootArg = None,
    decode: Annotated[_DecodeOptions, tyro.conf.OmitArgPrefixes] = DEFAULT_DECODE,
    device: Literal["cpu", "cuda"] = "cpu",
    split: Split = "training",
    force: bool = False,
) -> None:
    """Detect boxes in every frame of a sequence (peaks, rotated NMS, the refit to the scan) as a KITTI results
    file.

    Frames without a scan are skipped and counted. Beside the results, predict.json records per sequence what made
    them: the checkpoint and its sha256, every decode setting, the frames predicted and skipped.

    Args:
        checkpoint: model.pt or checkpoint.pt written by `sct-core train`.
        seq: sequence, e.g. 0010.
        out: output folder; SSSS.txt is written there (type from the nearest anchor, track id -1, score last), and
            predict.json; never in a data set's modality folders (label_02 ...), and a file there that is not an
            earlier prediction (one predict.json lists) is replaced only with --force.
        root: KITTI tracking root.
        decode: the decoding settings, one option per field of DecodeConfig.
        device: cpu or cuda.
        split: training or testing.
        force: replace files in --out that are not an earlier prediction.
    """
    from sct_core.predict import read_prediction_records, run_predict

    name = kitti.seq_name(seq, "--seq")
    cfg = DecodeConfig(**{f.name: getattr(decode, f.name) for f in dataclasses.fields(DecodeConfig)})
    data_root = ensure_sequences(resolve_root(root), [name])
    path = run_predict(checkpoint, data_root.path, name, out, cfg, device, split, force=force)
    record = (read_prediction_records(Path(out)) or {}).get(name)
    if record is None:  # predict.json unreadable after the run: the results file is still whole
        print(f"wrote {path}")
        return
    skipped = record["frames_without_scan"]
    print(
        f"wrote {path}: {record['boxes']} boxes in {record['frames']} frames"
        + (f"; skipped {_frames_text(skipped)} without a scan" if skipped else "")
    )


COMMANDS = {
    "info": info,
    "synth": synth,
    "import-raw": import_raw,
    "prepare": prepare,
    "pseudo-gt": pseudo_gt,
    "train": train,
    "predict": predict,
    "evaluate": evaluate,
}


def _interrupted(exc: BaseException) -> str:
    """The message a command attached to its KeyboardInterrupt (one line), else a generic one."""
    return interrupt_message(exc) or "interrupted; finished work is kept"


def run(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status."""
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="sct-core",
            description="Sample, Crop, Track: self-supervised mobile 3D object detection.",
            args=argv,
        )
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        # Long-running commands re-raise Ctrl-C with a one-line account of what was kept (see _interrupted).
        print(f"sct-core: {_interrupted(exc)}", file=sys.stderr, flush=True)
        return 130
    except (kitti.KittiFormatError, kitti.UnknownSequenceError, FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"sct-core: error: {exc}", file=sys.stderr)
        return 2
    return 0


def entrypoint() -> None:
    keep_freed_memory()  # the process is this command's alone: freed tensors stay for reuse
    sys.exit(run())
