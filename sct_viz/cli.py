"""``sct-viz``: the debugging and annotation-audit tool."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro

from sct_core import kitti
from sct_core.data import ensure_sequences, resolve_root


def serve(
    seq: str,
    root: Annotated[
        Path | None,
        tyro.conf.arg(
            help="KITTI tracking root; default: $SCT_KITTI_ROOT, else the "
            "embedded synthetic data set (generated on first use)."
        ),
    ] = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    split: str = "training",
) -> None:
    """Open the browser app on one sequence: step through frames, LiDAR points, KITTI GT boxes, camera image.

    Args:
        seq: sequence to show, e.g. 0010.
        root: KITTI tracking root.
        host: address to bind; 127.0.0.1 keeps the app private to this machine.
        port: port to listen on.
        split: training or testing.
    """
    from sct_viz.app import App

    try:
        name = f"{int(seq):04d}"
    except ValueError:
        raise ValueError(f"--seq must be a sequence number such as 0010, got {seq!r}") from None
    data_root = ensure_sequences(resolve_root(root), [name])
    sequence = kitti.KittiTracking(data_root.path, split).sequence(name)
    app = App(sequence, host=host, port=port)
    print(f"sct-viz: sequence {name} of {data_root.path} at {app.url}  (Ctrl-C to stop)", flush=True)
    try:
        app.run()
    finally:
        app.stop()


COMMANDS = {"serve": serve}


def run(argv: list[str] | None = None) -> int:
    from sct_viz.app import PortInUseError

    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS, prog="sct-viz", args=argv, description="Debugging and annotation-audit tool for SCT."
        )
    except KeyboardInterrupt:
        print("sct-viz: stopped", file=sys.stderr)
        return 130
    except (kitti.KittiFormatError, kitti.UnknownSequenceError, FileNotFoundError, ValueError, PortInUseError) as exc:
        print(f"sct-viz: error: {exc}", file=sys.stderr)
        return 2
    return 0


def entrypoint() -> None:
    sys.exit(run())
