"""04: a headless report of a sequence, as CI renders it: chase and BEV views, the camera image and a close-up of
the highest-kappa sampled pixel per frame, with per-frame counts, the mAP table and PR curves, in one HTML page.

The same as ``sct-viz render``, from Python. Open3D renders on the CPU (no display needed).

    .venv/bin/python apps/04_render_report.py --seq 0010 --frames 0:6:2 --out report_0010
"""

from __future__ import annotations

from pathlib import Path

import tyro

from sct_core import kitti
from sct_core.data import ensure_sequences, resolve_root
from sct_viz.report import parse_frames, run_render


def main(
    seq: str = "0010",
    frames: str = "0:6:2",
    out: Path = Path("report"),
    root: Path | None = None,
    predictions: Path | None = None,
    checkpoint: Path | None = None,
) -> None:
    """Render the report and print where it is.

    Args:
        seq: sequence, e.g. 0010.
        frames: frames A:B:STEP (B excluded).
        out: report folder (index.html, summary.json, frames/*.png).
        root: KITTI tracking root (default: $SCT_KITTI_ROOT, else the embedded synthetic data set).
        predictions: folder of SSSS.txt KITTI results files to compare with the GT.
        checkpoint: trained model (makes predictions when --predictions is not given).
    """
    name = kitti.seq_name(seq, "--seq")
    data_root = ensure_sequences(resolve_root(root), [name])
    summary = run_render(data_root.path, name, parse_frames(frames), out, predictions, checkpoint)
    print(f"{len(summary['frames'])} frames rendered: open {Path(out) / 'index.html'}")


if __name__ == "__main__":
    tyro.cli(main)
