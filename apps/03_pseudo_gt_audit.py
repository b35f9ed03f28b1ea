"""03: audit pseudo-GT in the browser: why each box was made, and accept / reject it into an audit database.

Generates the pseudo-GT traces of a few frames (sampled mode; an untrained model unless ``--checkpoint``), then
opens the viewer on them with an audit database. In the browser: pick a sampled pixel (list sorted by kappa, or
click its marker) to see its cylinder per anchor, its tracked point sets for k = 0..K and the fitted boxes; click a
pseudo-GT box and press "Accept pseudo-GT" / "Reject pseudo-GT". Afterwards:

    .venv/bin/sct-viz audit summary --db audit.db
    .venv/bin/sct-viz audit export --db audit.db --out audit.csv --format csv

    .venv/bin/python apps/03_pseudo_gt_audit.py --seq 0010 --frames 0:10 --out pgt_0010 --audit-db audit.db
"""

from __future__ import annotations

from pathlib import Path

import tyro

from sct_core import kitti
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt_job import run_pseudo_gt
from sct_viz.app import App
from sct_viz.sources import Sources


def main(
    seq: str = "0010",
    frames: str = "0:10",
    out: Path = Path("pgt_audit"),
    audit_db: Path = Path("audit.db"),
    checkpoint: Path | None = None,
    root: Path | None = None,
    port: int = 8080,
    serve: bool = True,
) -> None:
    """Write pseudo-GT traces for a frame range and audit them in the browser.

    Args:
        seq: sequence, e.g. 0010.
        frames: frame range A:B (B excluded).
        out: folder for the pseudo-GT files and traces.
        audit_db: SQLite audit database (created if absent).
        checkpoint: trained model (default: untrained, as at the start of training).
        root: KITTI tracking root (default: $SCT_KITTI_ROOT, else the embedded synthetic data set).
        port: port of the viewer (bound on 127.0.0.1).
        serve: open the viewer after writing the traces (--no-serve: only write them).
    """
    name = kitti.seq_name(seq, "--seq")
    a, b = (int(x) for x in frames.split(":"))
    data_root = ensure_sequences(resolve_root(root), [name])
    cache = cache_dir(data_root.path) / "training" / name
    summary = run_pseudo_gt(data_root.path, name, out, cache, (a, b), checkpoint)
    q = summary.get("quality", {})
    print(f"pseudo-GT of {summary['n_frames']} frames: |U+| {summary['n_positive']}; precision {q.get('precision')}")
    if not serve:
        return
    sequence = kitti.KittiTracking(data_root.path).sequence(name)
    sources = Sources(sequence, PreparedSequence(sequence, cache), None, checkpoint, out / "traces")
    app = App(sequence, port=port, sources=sources, audit_db=audit_db)
    print(f"open {app.url}  (Ctrl-C to stop)")
    app.serve_until_interrupted()


if __name__ == "__main__":
    tyro.cli(main)
