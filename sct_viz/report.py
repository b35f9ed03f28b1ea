"""``sct-viz render``: a static HTML report of a sequence's frames, rendered headless (CI, remote machines).

Per frame the same :class:`~sct_viz.scene.FrameScene` the browser app draws, rendered by
:mod:`sct_viz.render`: a chase view and a BEV view of points and box layers, the camera image with every box
projected, and a close-up of the pseudo-GT trace's highest-kappa sampled pixel (its crops, tracked point sets and
fitted boxes, and the static crop of a held pixel). Inputs beside the KITTI root:

- predictions: ``PRED/SSSS.txt`` (KITTI results, score last; :func:`sct_core.evaluate.load_predictions`); or a
  checkpoint, from which predictions are made first (``OUT/predictions/SSSS.txt``, :mod:`sct_core.predict`);
- pseudo-GT traces: ``TRACES/SSSS/NNNNNN.npz``; without them, traces are generated for the rendered frames
  (sampled mode, :func:`sct_core.pseudo_gt_job.run_pseudo_gt`, the checkpoint's model or an untrained one) into
  ``OUT/pseudo_gt``; frames with fewer than K frames after them have no trace;
- an audit database (sqlite, table ``actions(seq, frame, box, action, note, time, client)``), read only.

Outputs under ``OUT``:

    render.json                 the record that OUT is a report folder, written first: what made it (the
                                checkpoint and its sha256, the inputs, the settings) and when
    frames/NNNNNN_3d.png        chase view          frames/NNNNNN_bev.png      top-down view of the BEV volume
    frames/NNNNNN_camera.png    image_02 + boxes    frames/NNNNNN_trace.png    close-up of the selected pixel
    pr_curves.png               pooled BEV precision-recall curves (with predictions and labels)
    index.html                  the page: images, per-frame counts, metrics table, PR curves, audit flags
    summary.json                seq, frames, frames_skipped (requested, without a scan), images, counts per frame,
                                labels (the label file, or null), totals (counts summed, precision, recall),
                                metrics, seconds_per_view (median)

A sequence without labels (a drive of one's own) gets no mAP table and no PR curves, and the page says why; its
boxes are coloured by class and score, and every GT-dependent count and ratio in summary.json is null, not 0.

``sct-viz render`` checks ``OUT`` before any work (:func:`sct_core.outputs.check_output`): never inside a data
set's modality folders, never one of its inputs, and an existing file there is replaced only when ``OUT`` is a
report folder already (its ``render.json`` or ``summary.json``) or with ``--force``.

Missing modalities never stop a report: a frame without an image gets a placeholder camera panel, one without a
trace a placeholder close-up, each with the reason in the page.

Ctrl-C keeps every image already written (each PNG is a whole file) and the generated pseudo-GT traces, which a
rerun reuses (:mod:`sct_core.pseudo_gt_job`); index.html and summary.json, written last, then cover all frames.
"""

from __future__ import annotations

import html
import json
import sqlite3
import statistics
import time
from pathlib import Path

import numpy as np

from sct_core import data, kitti
from sct_core.outputs import atomic_write, file_sha256, write_json_atomic
from sct_core.workers import INTERRUPTS, is_interrupt

VIEWS = ("3d", "bev", "camera", "trace")
AUDIT_COLUMNS = ("seq", "frame", "box", "action", "note", "time", "client")
RENDER_RECORD = "render.json"
#: Side of a rendered view in pixels. Open3D's CPU renderer (Filament on Mesa's llvmpipe) aborts the process when
#: its colour buffer cannot be allocated (100000 x 720 did: "Unable to bind image"; 8192 x 8192 rendered, in 20 s):
#: 4096 per side keeps a quarter of that below the largest seen to work, far more than a report page shows.
VIEW_SIZE_PX = (16, 4096)


# ------------------------------------------------------------------------------------------------- inputs
def parse_frames(spec: str) -> tuple[int, int, int]:
    """``"A:B:STEP"`` (B exclusive; ``"A:B"`` means step 1) as ``(A, B, STEP)``; ValueError naming the spec."""
    a, b, step = data.parse_frames(spec)
    assert b is not None  # a closed range is required here
    return a, b, step


def check_numbers(iou_threshold: float, width: int, height: int) -> None:
    """ValueError naming the option unless --iou-threshold is in (0, 1] and the view size within
    :data:`VIEW_SIZE_PX`."""
    if not 0.0 < iou_threshold <= 1.0:  # NaN fails too
        raise ValueError(f"--iou-threshold must be in (0, 1], got {iou_threshold}")
    lo, hi = VIEW_SIZE_PX
    for option, value in (("--width", width), ("--height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise ValueError(f"{option} must be {lo}..{hi} pixels (what the CPU renderer handles), got {value!r}")


def check_inputs(name: str, predictions: Path | None, traces: Path | None) -> None:
    """FileNotFoundError naming the option when a given --predictions or --traces holds nothing of sequence
    ``name``: a report without the layer asked for would pass for one with it."""
    from sct_viz.sources import predictions_file, traces_folder

    if predictions is not None:
        predictions_file(predictions, name, per_frame=True)
    if traces is not None:
        traces_folder(traces, name)


def is_report_folder(out: Path) -> bool:
    """Whether ``out`` holds a report of :func:`run_render` (its render.json, or a summary.json of a report), whose
    files a new render may replace."""
    for name, keys in ((RENDER_RECORD, {"command"}), ("summary.json", {"seq", "frames_spec", "images", "index"})):
        try:
            record = json.loads((Path(out) / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and keys <= record.keys():
            if name != RENDER_RECORD or record["command"] == "sct-viz render":
                return True
    return False


def _writes(out: Path, name: str, frames: tuple[int, int, int], predicting: bool, generating: bool) -> list[str]:
    """The files a render into ``out`` writes that may be there already (relative to ``out``)."""
    files = [RENDER_RECORD, "index.html", "summary.json", "pr_curves.png"]
    if predicting:
        files += [f"predictions/{name}.txt", "predictions/predict.json"]
    if generating:
        runs = [Path("pseudo_gt")] + [p.relative_to(out) for p in (out / "pseudo_gt").glob("*-*") if p.is_dir()]
        files += [str(r / f) for r in runs for f in (f"{name}.txt", "summary.json")]
    wanted = range(*frames)
    if (out / "frames").is_dir():  # only what is there can be replaced: no need to list a long range's names
        for path in (out / "frames").glob("*_*.png"):
            t, _, view = path.stem.partition("_")
            if t.isdigit() and int(t) in wanted and view in VIEWS:
                files.append(f"frames/{path.name}")
    return files


def check_render_out(
    out: Path,
    name: str,
    frames: tuple[int, int, int],
    *,
    root: Path,
    predictions: Path | None,
    traces: Path | None,
    checkpoint: Path | None,
    audit_db: Path | None,
    force: bool,
) -> None:
    """Refuse an ``--out`` a render must not write (:func:`sct_core.outputs.check_output`), before any work: inside a
    data set's modality folders, one of the inputs, or a folder with files that are not a report's without
    ``force``."""
    from sct_core.outputs import check_output

    out = Path(out)
    check_output(
        out,
        "--out",
        kind="dir",
        writes=_writes(
            out, name, frames, predicting=predictions is None and checkpoint is not None, generating=traces is None
        ),
        inputs={
            "--root": root,
            "--predictions": predictions,
            "--traces": traces,
            "--checkpoint": checkpoint,
            "--audit-db": audit_db,
        },
        own=lambda _path: is_report_folder(out),
        force=force,
        command="sct-viz render",
    )


def _select_frames(seq: kitti.TrackingSequence, frames: tuple[int, int, int]) -> tuple[list[int], list[int]]:
    """The requested frames that have a scan, and the requested ones without (skipped); ValueError when none has."""
    a, b, step = frames
    have = set(seq.frames("velodyne"))
    wanted = range(a, min(b, seq.num_frames), step)  # past the last scan is only the end of the sequence
    chosen = [t for t in wanted if t in have]
    if not chosen:
        span = _ranges(sorted(have)) if have else "none"
        raise ValueError(f"--frames {a}:{b}:{step} selects no frame of sequence {seq.name} (frames with scans: {span})")
    skipped = [t for t in wanted if t not in have]
    return chosen, skipped


def _skip_note(skipped: list[int]) -> str:
    n = len(skipped)
    return f"skipped {n} requested frame{'s' if n != 1 else ''} without a scan: {_ranges(skipped)}"


def _ranges(values: list[int], most: int = 8) -> str:
    """Frame numbers in compact runs, ``[0, 1, 2, 3, 5, 8, 9]`` -> ``"0..3, 5, 8, 9"``; past ``most`` runs, the
    first ones and how many more."""
    runs = _runs(sorted(values))
    parts = [f"{a}" if b - a == 1 else f"{a}, {a + 1}" if b - a == 2 else f"{a}..{b - 1}" for a, b in runs[:most]]
    if len(runs) > most:
        parts.append(f"... ({len(runs) - most} more)")
    return ", ".join(parts)


def _runs(frames: list[int]) -> list[tuple[int, int]]:
    """Contiguous [a, b) runs of a sorted frame list."""
    runs: list[tuple[int, int]] = []
    for t in frames:
        if runs and runs[-1][1] == t:
            runs[-1] = (runs[-1][0], t + 1)
        else:
            runs.append((t, t + 1))
    return runs


def _predictions(
    root: Path,
    seq: kitti.TrackingSequence,
    out: Path,
    predictions: Path | None,
    checkpoint: Path | None,
    progress: bool,
    force: bool = False,
) -> tuple[kitti.Labels | None, Path | None]:
    """The sequence's predictions and the folder holding ``SSSS.txt`` (for the evaluation), or (None, None)."""
    from sct_core.evaluate import load_predictions

    if predictions is None and checkpoint is None:
        return None, None
    if predictions is None:
        from sct_core.predict import run_predict

        pred_dir = out / "predictions"
        pred_dir.mkdir(parents=True, exist_ok=True)
        run_predict(Path(checkpoint), root, seq.name, pred_dir, progress=progress, force=force)
    else:
        pred_dir = Path(predictions)
        if pred_dir.is_file():  # the results file itself was given
            if pred_dir.stem != seq.name:
                raise ValueError(
                    f"predictions file {pred_dir} is not named {seq.name}.txt: pass the folder holding {seq.name}.txt"
                )
            pred_dir = pred_dir.parent
    return load_predictions(pred_dir, seq.name), pred_dir


def _traces(
    root: Path,
    seq: kitti.TrackingSequence,
    frames: list[int],
    out: Path,
    traces: Path | None,
    checkpoint: Path | None,
    progress: bool,
    K: int,
    force: bool = False,
) -> tuple[dict[int, Path], list[str], float]:
    """Trace file per frame (where one exists or could be made), notes, and the seconds spent generating. ``K``:
    the frames the checkpoint's run tracks forward (run_pseudo_gt tracks with it)."""
    notes: list[str] = []
    if traces is not None:
        folder = Path(traces) / seq.name
        if not Path(traces).is_dir():
            raise FileNotFoundError(f"trace folder not found: {traces}")
        found = {t: folder / f"{t:06d}.npz" for t in frames if (folder / f"{t:06d}.npz").is_file()}
        if len(found) < len(frames):
            notes.append(f"no trace in {folder} for frame(s) {_ranges([t for t in frames if t not in found])}")
        return found, notes, 0.0

    from sct_core.data import cache_dir
    from sct_core.pseudo_gt_job import run_pseudo_gt

    last = seq.num_frames - K  # frames with K successors
    # Only frames whose scans t..t+K all exist can be tracked (the rule of every command that tracks): a frame
    # before a missing scan gets a note like one near the end, not a failed pseudo-GT run that stops the report.
    trackable = set(seq.frames_with_successors(K))
    can = [t for t in frames if t in trackable]
    if past := [t for t in frames if t >= last]:
        notes.append(f"no pseudo-GT for frame(s) {_ranges(past)}: tracking needs {K} frames after them")
    if gaps := [t for t in frames if t < last and t not in trackable]:
        notes.append(f"no pseudo-GT for frame(s) {_ranges(gaps)}: a scan of the {K} frames after them is missing")
    runs = _runs(can)
    start = time.perf_counter()
    found: dict[int, Path] = {}
    for a, b in runs:
        dest = out / "pseudo_gt" if len(runs) == 1 else out / "pseudo_gt" / f"{a:06d}-{b:06d}"
        run_pseudo_gt(
            root,
            seq.name,
            dest,
            cache=cache_dir(root) / seq.split_dir.name / seq.name,
            frames=(a, b),
            checkpoint=checkpoint,
            progress=progress,
            split=seq.split_dir.name,
            force=force,
        )
        found.update({t: dest / "traces" / seq.name / f"{t:06d}.npz" for t in range(a, b)})
    return found, notes, time.perf_counter() - start


def read_audit(audit_db: Path, seq: str) -> tuple[list[dict], str | None]:
    """Rows of table ``actions`` for ``seq`` from an sqlite audit database opened read-only, and a note when the
    file is absent or is not such a database (rows are then empty)."""
    path = Path(audit_db)
    if not path.is_file():
        return [], f"audit database {path} not found"
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        return [], f"audit database {path} cannot be opened: {exc}"
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "actions" not in tables:
            return [], f"{path} has no table 'actions' (tables: {', '.join(sorted(tables)) or 'none'})"
        columns = {r[1] for r in con.execute("PRAGMA table_info(actions)")}
        lacking = [c for c in AUDIT_COLUMNS if c not in columns]
        if lacking:
            return [], f"{path}: table 'actions' lacks column(s) {', '.join(lacking)}"
        cur = con.execute(
            f"SELECT {', '.join(AUDIT_COLUMNS)} FROM actions WHERE CAST(seq AS TEXT) IN (?, ?) ORDER BY frame, time",
            (seq, str(int(seq)) if seq.isdigit() else seq),
        )
        return [dict(zip(AUDIT_COLUMNS, r, strict=True)) for r in cur.fetchall()], None
    except sqlite3.DatabaseError as exc:
        return [], f"{path} is not an audit database ({exc})"
    finally:
        con.close()


# ------------------------------------------------------------------------------------------------- outputs
def plot_pr_curves(metrics: dict, path: Path, protocol: str = "pooled", mode: str = "bev") -> Path:
    """Precision-recall curves per IoU threshold of ``metrics["pr_curves"][protocol][mode]`` as a PNG
    (matplotlib, Agg canvas: no display, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    curves = metrics["pr_curves"][protocol][mode]
    fig = Figure(figsize=(6.4, 4.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for thr, curve in curves.items():
        ap = metrics.get(protocol, {}).get(mode, {}).get(thr)
        label = f"IoU {thr}" + (f" (AP {ap:.3f})" if isinstance(ap, float) else "")
        ax.plot(curve["recall"], curve["precision"], label=label, drawstyle="steps-post")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(f"{mode.upper()} precision-recall ({protocol})")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    return path


def markdown_to_html(md: str) -> str:
    """The markdown of :func:`sct_core.evaluate.markdown_table` (pipe tables and paragraphs) as HTML."""
    out: list[str] = []
    table: list[list[str]] = []

    def flush() -> None:
        if not table:
            return
        head, *body = table
        out.append("<table class='metrics'><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>")
        for row in body:
            out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
        out.append("</table>")
        table.clear()

    for line in md.splitlines():
        s = line.strip()
        if s.startswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if all(set(c) <= set("-: ") and c for c in cells):
                continue  # the rule under the header
            table.append(cells)
        else:
            flush()
            if s:
                out.append(f"<p>{html.escape(s)}</p>")
    flush()
    return "\n".join(out)


def _count_rows(counts: dict) -> list[tuple[str, str]]:
    """(label, value) of the per-frame counts shown in the page; without labels, no TP, FP or missed row."""
    labelled = counts.get("labelled", True)
    rows = [
        ("points", str(counts.get("points", "-"))),
        ("GT (evaluated)", f"{counts.get('gt', 0)} ({counts.get('gt_evaluated', 0)})" if labelled else "no labels"),
    ]
    if "pred" in counts:
        if labelled:
            tp = counts.get("pred_tp", 0)
            rows += [
                ("predictions TP / FP", f"{tp} / {counts['pred'] - tp}"),
                ("missed GT", str(counts.get("missed", 0))),
            ]
        else:
            rows.append(("predictions (not compared: no labels)", str(counts["pred"])))
    if "pgt" in counts:
        tp = counts.get("pgt_tp", 0)
        rows += [
            ("pseudo-GT TP / FP", f"{tp} / {counts['pgt'] - tp}")
            if labelled
            else ("pseudo-GT (not compared: no labels)", str(counts["pgt"])),
            ("|U+| (of sampled)", f"{counts.get('positive', 0)} ({counts.get('sampled', 0)})"),
            ("ignored (object-like static, or no anchor holds it)", str(counts.get("ignored", 0))),
        ]
    return rows


_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em; background: #fafafa; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 2px 8px; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
.frame { border-top: 2px solid #999; padding-top: 0.6em; margin-top: 1.2em; }
.views { display: grid; grid-template-columns: repeat(2, minmax(0, 1fr)); gap: 6px; }
.views figure { margin: 0; } .views img { width: 100%; border: 1px solid #bbb; }
figcaption { font-size: 0.8em; color: #555; } .note { color: #a40; font-size: 0.9em; }
"""


def _write_html(
    path: Path,
    name: str,
    root: Path,
    frames: list[dict],
    metrics_html: str | None,
    pr_png: str | None,
    audit: dict | None,
    notes: list[str],
) -> None:
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>sct report: sequence {e(name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>sct report: sequence {e(name)}</h1>",
        f"<p>root <code>{e(str(root))}</code> &middot; {len(frames)} frame(s): "
        + ", ".join(f"<a href='#f{f['frame']}'>{f['frame']}</a>" for f in frames)
        + "</p>",
    ]
    parts += [f"<p class='note'>{e(n)}</p>" for n in notes]
    parts.append("<h2>Metrics</h2>")
    parts.append(metrics_html or "<p>no predictions given (--predictions or --checkpoint): no metrics</p>")
    if pr_png:
        parts.append(f"<img src='{e(pr_png)}' alt='PR curves' style='max-width:640px'>")
    if audit is not None:
        parts.append("<h2>Audit flags</h2>")
        if audit["note"]:
            parts.append(f"<p class='note'>{e(audit['note'])}</p>")
        elif not audit["rows"]:
            parts.append(f"<p>no audit actions for sequence {e(name)}</p>")
        else:
            parts.append(_rows_table(audit["rows"]))
    for f in frames:
        parts.append(f"<div class='frame' id='f{f['frame']}'><h2>Frame {f['frame']}</h2>")
        parts.append(
            "<table>" + "".join(f"<tr><td>{e(k)}</td><td>{e(v)}</td></tr>" for k, v in _count_rows(f["counts"]))
        )
        parts.append("</table>")
        parts += [f"<p class='note'>{e(n)}</p>" for n in f["notes"]]
        if f.get("audit"):
            parts.append("<p>audit flags of this frame:</p>" + _rows_table(f["audit"]))
        parts.append("<div class='views'>")
        captions = {
            "3d": "chase view",
            "bev": "BEV (2.5-40 m x ±18 m, forward up)",
            "camera": "camera image_02",
            "trace": "close-up: highest-kappa sampled pixel",
        }
        for view in VIEWS:
            src = f["images"][view]
            parts.append(
                f"<figure><a href='{e(src)}'><img src='{e(src)}' alt='{e(view)}' loading='lazy'></a>"
                f"<figcaption>{e(captions[view])}</figcaption></figure>"
            )
        parts.append("</div></div>")
    parts.append("</body></html>")
    _write_text_atomic(path, "\n".join(parts))


def _rows_table(rows: list[dict]) -> str:
    e = html.escape
    head = "".join(f"<th>{c}</th>" for c in AUDIT_COLUMNS)
    body = "".join("<tr>" + "".join(f"<td>{e(str(r[c]))}</td>" for c in AUDIT_COLUMNS) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _write_text_atomic(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


# --------------------------------------------------------------------------------------------------- driver
def run_render(
    root: Path,
    seq: str,
    frames: tuple[int, int, int],
    out: Path,
    predictions: Path | None = None,
    checkpoint: Path | None = None,
    traces: Path | None = None,
    iou_threshold: float = 0.5,
    width: int = 1280,
    height: int = 720,
    audit_db: Path | None = None,
    split: str = "training",
    progress: bool = True,
    force: bool = False,
) -> dict:
    """Render the report of frames ``range(*frames)`` of one sequence into ``out`` (module docstring).

    Args:
        root: KITTI tracking root.
        seq: sequence name ("0010") or number; UnknownSequenceError lists the available ones.
        frames: (A, B, STEP), B exclusive; frames without a scan are skipped (none left: ValueError).
        out: output folder (created).
        predictions: folder holding ``SSSS.txt`` KITTI results (or that file), or None.
        checkpoint: model checkpoint; predicts into ``out/predictions`` when no predictions are given, and drives
            the pseudo-GT sampling when traces are generated.
        traces: folder holding ``SSSS/NNNNNN.npz`` traces, or None to generate them.
        iou_threshold: BEV IoU at which predictions and pseudo-GT count as matching a GT box.
        width, height: size of the rendered views in pixels, each within :data:`VIEW_SIZE_PX`.
        audit_db: sqlite audit database (read only), or None.
        split: "training" or "testing".
        progress: show progress bars.
        force: passed to the predictions and pseudo-GT runs into ``out`` (replace files not of their making).

    Every argument is checked before anything is written (a missing --predictions or --traces folder included:
    FileNotFoundError naming it); ``out`` itself is checked by :func:`check_render_out`, which ``sct-viz render``
    calls first.

    Returns:
        The summary written to ``out/summary.json``.
    """
    from tqdm import tqdm

    from sct_core.evaluate import EvalConfig, evaluate_sequences, markdown_table
    from sct_core.pseudo_gt import Trace
    from sct_core.workers import sigint_deferred
    from sct_viz.render import SceneRenderer, placeholder, write_png
    from sct_viz.scene import best_pixel, frame_scene

    t_start = time.perf_counter()
    root, out = Path(root), Path(out)
    a, b, step = (int(v) for v in frames)
    if a < 0 or b <= a or step < 1:
        raise ValueError(f"frames must be (A, B, STEP) with 0 <= A < B and STEP >= 1 (B exclusive), got {frames}")
    check_numbers(iou_threshold, width, height)
    sequence = kitti.KittiTracking(root, split).sequence(seq)
    name = sequence.name
    check_inputs(name, predictions, traces)
    frame_list, skipped = _select_frames(sequence, (a, b, step))
    notes = [_skip_note(skipped)] if skipped else []
    if past := len(range(a, b, step)) - len(range(a, min(b, sequence.num_frames), step)):
        notes.append(f"{past} requested frame(s) past the end of the sequence (last frame {sequence.num_frames - 1})")
    # First: the record that this folder is a report, so that a rerun after Ctrl-C may replace what this run wrote.
    write_json_atomic(
        out / RENDER_RECORD,
        {
            "command": "sct-viz render",
            "seq": name,
            "frames_spec": f"{a}:{b}:{step}",
            "started": time.time(),
            "root": str(root),
            "split": split,
            "checkpoint": None if checkpoint is None else str(checkpoint),
            "checkpoint_sha256": None if checkpoint is None else file_sha256(checkpoint),
            "predictions": None if predictions is None else str(predictions),
            "traces": None if traces is None else str(traces),
            "iou_threshold": iou_threshold,
            "size": [width, height],
        },
    )
    (out / "frames").mkdir(exist_ok=True)

    pred_labels, pred_dir = _predictions(root, sequence, out, predictions, checkpoint, progress, force)
    import torch

    from sct_core.pseudo_gt_job import load_model

    run = load_model(checkpoint, torch.device("cpu"))[2]  # the model's run: its grid (outlined) and its K
    bev_cfg = run.bev
    trace_paths, trace_notes, pgt_seconds = _traces(
        root, sequence, frame_list, out, traces, checkpoint, progress, run.pgt.K, force
    )
    notes += trace_notes

    audit = None
    if audit_db is not None:
        rows, note = read_audit(Path(audit_db), name)
        audit = {"path": str(audit_db), "rows": rows, "note": note}

    view_seconds: dict[str, list[float]] = {"3d": [], "bev": [], "trace": []}
    records: list[dict] = []
    renderer = SceneRenderer(width, height)
    bar = tqdm(frame_list, desc=f"render {name}", unit="frame", disable=not progress)
    try:
        for t in bar:
            arrays = Trace.load(trace_paths[t]).arrays if t in trace_paths else None
            fs = frame_scene(
                sequence,
                t,
                predictions=pred_labels,
                trace_arrays=arrays,
                iou_threshold=iou_threshold,
                selected_row=best_pixel(arrays) if arrays is not None and len(arrays["pixel_index"]) else None,
                bev_cfg=bev_cfg,
            )
            frame_notes = list(fs.notes)
            if arrays is None:
                frame_notes.append("no pseudo-GT trace for this frame: no markers, pseudo-GT boxes or close-up")
            images: dict[str, str] = {}
            for view in VIEWS:
                start = time.perf_counter()
                if view in ("3d", "bev"):
                    img = renderer.render_3d(fs, "chase" if view == "3d" else "bev")
                elif view == "trace":
                    img = renderer.render_close_up(fs)
                else:
                    img = fs.image if fs.image is not None else placeholder(1242, 375, ["no camera image", *fs.notes])
                if view in view_seconds:
                    view_seconds[view].append(time.perf_counter() - start)
                rel = f"frames/{t:06d}_{view}.png"
                # a Ctrl-C waits until the image is written and, after the last view, the frame is recorded: the
                # message below then counts exactly the frames whose four images are on disk
                with sigint_deferred():
                    write_png(str(out / rel), img)
                    images[view] = rel
                    if len(images) == len(VIEWS):
                        rec = {"frame": t, "images": images, "counts": fs.counts, "notes": frame_notes}
                        if audit is not None:
                            rec["audit"] = [r for r in audit["rows"] if str(r["frame"]) == str(t)]
                        records.append(rec)
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        bar.close()  # end the bar's line before the message
        raise KeyboardInterrupt(
            f"interrupted: {len(records)} of {len(frame_list)} frames rendered into {out / 'frames'}; index.html and "
            "summary.json are written at the end: run the same command again (pseudo-GT traces made for the "
            "report are reused)"
        ) from None
    finally:
        bar.close()
        renderer.close()

    metrics = None
    metrics_html = pr_png = None
    if not sequence.has_labels:
        metrics_html = f"<p>{html.escape(no_labels_note(sequence.label_path))}</p>"
    elif pred_dir is not None:
        metrics = evaluate_sequences(root, [name], pred_dir, cfg=EvalConfig(), split=split)
        metrics_html = markdown_to_html(markdown_table(metrics))
        plot_pr_curves(metrics, out / "pr_curves.png")
        pr_png = "pr_curves.png"
    _write_html(out / "index.html", name, root, records, metrics_html, pr_png, audit, notes)

    all_views = [s for v in view_seconds.values() for s in v]
    summary = {
        "seq": name,
        "root": str(root),
        "frames": frame_list,
        "frames_spec": f"{a}:{b}:{step}",
        "frames_skipped": skipped,
        "images": [str(out / p) for r in records for p in r["images"].values()],
        "counts": {str(r["frame"]): r["counts"] for r in records},
        "notes": {"report": notes, **{str(r["frame"]): r["notes"] for r in records if r["notes"]}},
        "labels": str(sequence.label_path) if sequence.has_labels else None,
        "totals": totals(records, sequence.has_labels),
        "metrics": metrics,
        "predictions": str(pred_dir) if pred_dir is not None else None,
        "traces": {str(t): str(p) for t, p in trace_paths.items()},
        "audit": None if audit is None else {"path": audit["path"], "rows": len(audit["rows"]), "note": audit["note"]},
        "seconds_per_view": statistics.median(all_views) if all_views else None,
        "seconds_per_view_by_view": {v: (statistics.median(s) if s else None) for v, s in view_seconds.items()},
        "seconds_pseudo_gt": round(pgt_seconds, 3),
        "seconds_total": round(time.perf_counter() - t_start, 3),
        "size": [int(width), int(height)],
        "index": str(out / "index.html"),
    }
    _write_text_atomic(out / "summary.json", json.dumps(summary, indent=1, allow_nan=False, default=_json_default))
    return summary


def no_labels_note(label_path: Path) -> str:
    """Why a report of a sequence without labels has no mAP table."""
    return (
        f"no labels: {label_path} is missing, so there is nothing to compare the boxes with: no mAP table, no PR "
        "curves, and no box is counted a true or false positive (boxes are coloured by class and score)"
    )


def totals(records: list[dict], labelled: bool) -> dict:
    """The rendered frames' counts summed, with the predictions' and pseudo-GT's precision and the predictions'
    recall at the report's IoU threshold; every GT-dependent value None without labels (0 would read as "all
    wrong")."""
    counts = [r["counts"] for r in records]

    def total(key: str) -> int | None:
        if not labelled:
            return None
        have = [c[key] for c in counts if c.get(key) is not None]
        return int(sum(have)) if have else None  # None: no frame has the layer (no predictions, say)

    out: dict = {k: total(k) for k in ("gt", "gt_evaluated", "pred_tp", "missed", "pgt_tp")}
    out["pred"] = sum(c.get("pred", 0) for c in counts) if any("pred" in c for c in counts) else None
    out["pgt"] = sum(c.get("pgt", 0) for c in counts) if any("pgt" in c for c in counts) else None

    def ratio(num: int | None, den: int | None) -> float | None:
        return None if num is None or not den else round(num / den, 4)

    found = None if out["gt_evaluated"] is None or out["missed"] is None else out["gt_evaluated"] - out["missed"]
    out["precision"] = ratio(out["pred_tp"], out["pred"]) if out["pred"] is not None else None
    out["recall"] = ratio(found, out["gt_evaluated"]) if out["pred"] is not None else None
    out["pgt_precision"] = ratio(out["pgt_tp"], out["pgt"]) if out["pgt"] is not None else None
    return out


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-able: {type(value).__name__}")


# ------------------------------------------------------------------------------------------------- command
def render(
    seq: str,
    out: Path,
    root: Path | None = None,
    frames: str = "0:10:1",
    predictions: Path | None = None,
    checkpoint: Path | None = None,
    traces: Path | None = None,
    audit_db: Path | None = None,
    width: int = 1280,
    height: int = 720,
    iou_threshold: float = 0.5,
    force: bool = False,
) -> None:
    """Render a static HTML report of a sequence's frames (no display needed): chase and BEV views of points and
    boxes, the camera image, a close-up of the pseudo-GT trace, per-frame counts, metrics and PR curves.

    Args:
        seq: sequence to render, e.g. 0010.
        out: output folder; gets render.json, index.html, summary.json, pr_curves.png and
            frames/NNNNNN_{3d,bev,camera,trace}.png. Checked first: never inside a data set's folders (label_02, ...)
            nor one of the inputs; files already there are replaced only when it holds a report (or with --force).
        root: KITTI tracking root; default: $SCT_KITTI_ROOT, else the embedded synthetic data set (generated on
            first use).
        frames: frames A:B:STEP (B exclusive; A:B means step 1); requested frames without a scan are skipped,
            counted and printed; frames past the end of the sequence are left out.
        predictions: folder holding SSSS.txt KITTI results files (score last) to compare with the GT; it must hold
            the sequence's SSSS.txt (or SSSS/NNNNNN.txt).
        checkpoint: sct checkpoint; makes the predictions (into OUT/predictions) when --predictions is not given,
            and drives the pseudo-GT sampling when traces are generated; default without --predictions: the
            checkpoint shipped in assets/.
        traces: folder holding pseudo-GT traces SSSS/NNNNNN.npz (sct-core pseudo-gt's traces/; it must hold SSSS/);
            default: generate them for the rendered frames into OUT/pseudo_gt (sampled mode; untrained model
            without --checkpoint).
        audit_db: sqlite audit database (table actions) whose flags of this sequence the report lists; read only.
        width: width of the rendered views in pixels, 16..4096.
        height: height of the rendered views in pixels, 16..4096.
        iou_threshold: BEV IoU at which a prediction or pseudo-GT box matches a GT box (TP green, FP red), in (0, 1].
        force: replace files in --out that are not a report's.
    """
    from sct_core.data import ensure_sequences, resolve_root
    from sct_viz import DEFAULT_CHECKPOINT

    name = kitti.seq_name(seq, "--seq")
    spec = parse_frames(frames)
    check_numbers(iou_threshold, width, height)
    check_inputs(name, predictions, traces)
    data_root = resolve_root(root)
    if checkpoint is None and predictions is None and DEFAULT_CHECKPOINT.is_file():
        checkpoint = DEFAULT_CHECKPOINT
    # Before any work (generating the data set included): a refused --out has nothing written.
    check_render_out(
        Path(out),
        name,
        spec,
        root=data_root.path,
        predictions=predictions,
        traces=traces,
        checkpoint=checkpoint,
        audit_db=audit_db,
        force=force,
    )
    data_root = ensure_sequences(data_root, [name])
    summary = run_render(
        data_root.path,
        name,
        spec,
        Path(out),
        predictions=predictions,
        checkpoint=checkpoint,
        traces=traces,
        iou_threshold=iou_threshold,
        width=width,
        height=height,
        audit_db=audit_db,
        force=force,
    )
    per_view = summary["seconds_per_view"]
    print(
        f"sct-viz: report of sequence {name}, {len(summary['frames'])} frame(s) "
        f"({per_view:.2f} s per view): {summary['index']}",
        flush=True,
    )
    if summary["frames_skipped"]:
        print(f"  {_skip_note(summary['frames_skipped'])}", flush=True)
