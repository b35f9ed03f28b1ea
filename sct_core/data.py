"""Where the data lives: the user's KITTI folder, or the embedded synthetic default.

Resolution order for the KITTI tracking root (every command that reads data uses it):

1. ``--root R`` on the command line;
2. the environment variable ``SCT_KITTI_ROOT``;
3. the embedded default: ``<data dir>/kitti_synth_v<N>``, a synthetic KITTI tracking folder written by
   :mod:`sct_core.synth` on first use, only the sequences a command needs. ``N`` is the generator's format version
   (:data:`sct_core.synth.FORMAT_VERSION`), so a new generator writes a new folder and never meets the prepared
   caches of an old one.

The data dir is ``$SCT_DATA``, else ``$XDG_CACHE_HOME/sct``, else ``~/.cache/sct``. Prepared caches (depth, flow,
poses) go under ``<data dir>/prepared`` unless ``SCT_CACHE`` says otherwise.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from sct_core import kitti
from sct_core.layouts import check_tracking_root
from sct_core.synth import FORMAT_VERSION


def data_dir() -> Path:
    """The user data folder of sct (created on demand by the writers)."""
    if os.environ.get("SCT_DATA"):
        return Path(os.environ["SCT_DATA"]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache).expanduser() / "sct"


def default_synthetic_root() -> Path:
    return data_dir() / f"kitti_synth_v{FORMAT_VERSION}"


def cache_dir(root: Path) -> Path:
    """Prepared-data folder for a given KITTI root (one per root, so several roots never mix)."""
    base = Path(os.environ["SCT_CACHE"]).expanduser() if os.environ.get("SCT_CACHE") else data_dir() / "prepared"
    digest = hashlib.sha1(str(Path(root).resolve()).encode()).hexdigest()[:10]
    return base / f"{Path(root).resolve().name}-{digest}"


@dataclass(frozen=True)
class DataRoot:
    """A resolved KITTI tracking root and whether it is the embedded synthetic default."""

    path: Path
    synthetic: bool
    origin: str  # "--root", "SCT_KITTI_ROOT" or "default"

    def dataset(self, split: str = "training") -> kitti.KittiTracking:
        return kitti.KittiTracking(self.path, split)


def resolve_root(root: Path | str | None) -> DataRoot:
    """Apply the resolution order above; a given root must exist and hold the KITTI tracking layout (the error says
    which setting named it, what the folder holds and what is expected: :func:`sct_core.layouts.check_tracking_root`).
    """
    if root is not None:
        path, origin = Path(root).expanduser(), "--root"
    elif os.environ.get("SCT_KITTI_ROOT"):
        path, origin = Path(os.environ["SCT_KITTI_ROOT"]).expanduser(), "SCT_KITTI_ROOT"
    else:
        return DataRoot(default_synthetic_root(), synthetic=True, origin="default")
    if not path.is_dir():
        raise FileNotFoundError(f"KITTI root {path} (from {origin}) is not a directory")
    # An object-benchmark folder, a raw-data drive, ROOT/training for ROOT, an empty or unrelated folder: one line
    # saying what it is and what is expected, here, rather than "no sequence" (or an empty listing) later.
    check_tracking_root(path, origin)
    synthetic = (path / "training" / "synth").is_dir()
    return DataRoot(path, synthetic=synthetic, origin=origin)


def ensure_sequences(data_root: DataRoot, seqs: Iterable[str], progress: bool = True) -> DataRoot:
    """For the embedded default, generate the missing sequences (with a progress bar); for a user root, check.

    A user root is never written to: a missing sequence there is an error listing the ones it has.
    """
    seqs = list(seqs)
    if data_root.origin == "default":
        from sct_core.synth.generate import KITTI_TRACKING_FRAMES, SynthConfig, generate, is_complete

        # Only the embedded set's own sequences are generated on demand (minutes each): a typo such as 9999 is an
        # error, not a long wait. A sequence written there with `sct-core synth` is used as it is.
        unknown = [s for s in seqs if s not in KITTI_TRACKING_FRAMES and not is_complete(data_root.path, s)]
        if unknown:
            ids = sorted(KITTI_TRACKING_FRAMES)
            raise kitti.UnknownSequenceError(
                f"sequence {', '.join(unknown)} is not in the embedded synthetic data set, which has {ids[0]}-"
                f"{ids[-1]} (KITTI tracking's training sequences); pass --root for a KITTI folder of your own"
            )
        generate(data_root.path, seqs, SynthConfig(), progress=progress)
        return data_root
    ds = data_root.dataset()
    available = ds.sequences()
    for s in seqs:
        if s not in available:
            raise kitti.UnknownSequenceError(
                f"sequence {s} not found under {ds.split_dir}; available: {', '.join(available) or 'none'}"
            )
    return data_root


def parse_frames(spec: str, open_end: bool = False, option: str = "--frames") -> tuple[int, int | None, int]:
    """A frame range ``"A:B"`` or ``"A:B:STEP"`` (B exclusive) as ``(A, B, STEP)``; ValueError naming the spec.

    With ``open_end``, A or B may be left out (``":20"``, ``"5:"``): A defaults to 0 and B to None (to the last
    frame).
    """
    parts = str(spec).strip().split(":")
    ends = "A:B or A:B:STEP" + (" (A or B may be left out)" if open_end else "")
    usage = f"{option} must be {ends} with integers 0 <= A < B and STEP >= 1 (B exclusive), got {spec!r}"
    if len(parts) not in (2, 3):
        raise ValueError(usage)
    a_text, b_text, step_text = (*parts, "1")[:3]
    if not open_end and not (a_text and b_text):
        raise ValueError(usage)
    try:
        a = int(a_text) if a_text else 0
        b = int(b_text) if b_text else None
        step = int(step_text)
    except ValueError:
        raise ValueError(usage) from None
    if a < 0 or (b is not None and b <= a) or step < 1:
        raise ValueError(usage)
    return a, b, step
