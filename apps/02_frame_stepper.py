"""02: the smallest useful viewer: step through a sequence in the browser (points, KITTI GT boxes, camera).

The same app as ``sct-viz serve``, started from Python, which is how to embed it in your own scripts:

    .venv/bin/python apps/02_frame_stepper.py --seq 0010 --port 8080
"""

from __future__ import annotations

from pathlib import Path

import tyro

from sct_core import kitti
from sct_core.data import ensure_sequences, resolve_root
from sct_viz.app import App


def main(seq: str = "0010", root: Path | None = None, port: int = 8080) -> None:
    """Serve one sequence at http://127.0.0.1:PORT until Ctrl-C.

    Args:
        seq: sequence, e.g. 0010.
        root: KITTI tracking root (default: $SCT_KITTI_ROOT, else the embedded synthetic data set).
        port: port to listen on (bound on 127.0.0.1 only).
    """
    name = kitti.seq_name(seq, "--seq")
    data_root = ensure_sequences(resolve_root(root), [name])
    app = App(kitti.KittiTracking(data_root.path).sequence(name), port=port)
    print(f"open {app.url}")
    app.serve_until_interrupted()


if __name__ == "__main__":
    tyro.cli(main)
