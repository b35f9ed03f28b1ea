"""What the app shows, loaded on demand and shared by every browser client: predictions, pseudo-GT traces, the
model's input and confidence images, per-frame comparison summaries.

Nothing here is loaded for the whole sequence at once except label-sized data (KITTI labels and prediction rows);
scans, images and traces are read (or computed) for the frame a client asks for and kept in a small LRU cache.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from sct_core import kitti
from sct_core.bev import BevConfig, encode_bev
from sct_core.evaluate import EvalConfig, evaluate_frames, filter_gt, markdown_table
from sct_core.model import decode
from sct_core.prepare import PreparedSequence
from sct_core.pseudo_gt import PseudoGTConfig, Trace, pseudo_gt_frame
from sct_viz.scene import match_to_gt


class _LRU:
    def __init__(self, size: int) -> None:
        self.size = size
        self.data: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: object, make: Callable[[], object]) -> object:
        with self.lock:
            if key in self.data:
                self.data.move_to_end(key)
                return self.data[key]
        value = make()
        with self.lock:
            self.data[key] = value
            while len(self.data) > self.size:
                self.data.popitem(last=False)
        return value


class CachedSequence:
    """A :class:`~sct_core.kitti.TrackingSequence` whose scans and images are kept in a small LRU cache, so that
    frames prefetched in the background (the next one while a person looks at this one) switch instantly."""

    def __init__(self, seq: kitti.TrackingSequence, size: int = 8) -> None:
        self._seq = seq
        self._cache = _LRU(size)

    def velodyne(self, t: int) -> kitti.Scan:
        return self._cache.get(("scan", t), lambda: self._seq.velodyne(t))  # type: ignore[return-value]

    def image(self, t: int) -> np.ndarray:
        return self._cache.get(("image", t), lambda: self._seq.image(t))  # type: ignore[return-value]

    def __getattr__(self, name: str) -> object:
        return getattr(self._seq, name)


def predictions_file(predictions: Path, name: str, per_frame: bool = False) -> Path:
    """The results of sequence ``name`` that ``--predictions`` names: ``SSSS.txt`` in the folder given, or that file
    itself; with ``per_frame``, also a folder ``SSSS/`` of per-frame files (``NNNNNN.txt``), which is returned.
    FileNotFoundError naming the option when there is none."""
    path = Path(predictions)
    if path.is_file():
        if path.name != f"{name}.txt":
            raise FileNotFoundError(
                f"--predictions {path} is not named {name}.txt: pass the folder holding {name}.txt of sequence {name}"
            )
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"--predictions {path}: no such folder")
    if (path / f"{name}.txt").is_file():
        return path / f"{name}.txt"
    if per_frame and (path / name).is_dir():
        return path / name
    also = f" nor {name}/NNNNNN.txt" if per_frame else ""
    raise FileNotFoundError(f"--predictions {path} has no {name}.txt{also}: no predictions of sequence {name} there")


def traces_folder(traces: Path, name: str) -> Path:
    """The folder ``TRACES/SSSS`` of sequence ``name``'s traces that ``--traces`` names; FileNotFoundError naming
    the option when it is missing."""
    path = Path(traces)
    if not path.is_dir():
        raise FileNotFoundError(f"--traces {path}: no such folder")
    if not (path / name).is_dir():
        # sct-core pseudo-gt --out OUT writes OUT/traces/SSSS: passing OUT is the likely slip
        hint = f"; did you mean --traces {path / 'traces'}?" if (path / "traces" / name).is_dir() else ""
        raise FileNotFoundError(
            f"--traces {path} has no folder {name}/ of sequence {name} (traces are TRACES/{name}/NNNNNN.npz){hint}"
        )
    return path / name


class Sources:
    """The sequence and everything derived from it that the app draws.

    Args:
        seq: the sequence.
        prepared: its depth/flow/track cache (tracks are computed on demand when not prepared).
        predictions_dir: folder with ``SSSS.txt`` KITTI results files (or that file itself), or None.
        checkpoint: a trained model (predictions and B~ come from it when given), or None (untrained B~).
        traces_dir: folder with ``SSSS/NNNNNN.npz`` pseudo-GT traces, or None (computed per frame on demand).

    Raises:
        FileNotFoundError: a given ``predictions_dir`` or ``traces_dir`` does not exist or holds nothing of this
            sequence (``SSSS.txt``, ``SSSS/``); the message names the option. Shown instead, the checkpoint's boxes
            or computed traces would pass for the ones asked for.
    """

    def __init__(
        self,
        seq: kitti.TrackingSequence,
        prepared: PreparedSequence,
        predictions_dir: Path | None = None,
        checkpoint: Path | None = None,
        traces_dir: Path | None = None,
    ) -> None:
        from sct_core.pseudo_gt_job import load_model

        # Checked before the model loads: a missing folder is a slip of the command line, told at once.
        predictions_path = predictions_file(predictions_dir, seq.name) if predictions_dir is not None else None
        self.traces_dir = traces_folder(traces_dir, seq.name) if traces_dir is not None else None
        self.seq = CachedSequence(seq)  # type: ignore[assignment]
        self.prepared = prepared
        self._prefetcher = ThreadPoolExecutor(1, thread_name_prefix="sct-prefetch")
        # The grid the model reads and the pseudo-GT it is audited against are those of its training run.
        self.model, self.model_origin, run = load_model(checkpoint, torch.device("cpu"))
        self.bev_cfg: BevConfig = run.bev
        self.pgt_cfg: PseudoGTConfig = run.pgt
        self.notes: list[str] = []
        self.predictions: kitti.Labels | None = None
        if predictions_path is not None:
            self.predictions = kitti.read_labels(predictions_path)
        self.predict_online = self.predictions is None and checkpoint is not None
        self._cache = _LRU(16)
        self._lock = threading.Lock()  # torch modules are not re-entrant across threads
        self.frames = seq.frames("velodyne")
        self.last_trace_frame = seq.num_frames - self.pgt_cfg.K - 1

    # ------------------------------------------------------------------------------------------- per frame
    def _network(self, frame: int) -> dict:
        def make() -> dict:
            points = self.seq.velodyne(frame).points
            bev = encode_bev(points, self.bev_cfg)
            with self._lock, torch.no_grad():
                raw = self.model(torch.from_numpy(bev)[None])
                decoded = decode(raw, self.model.cfg, self.bev_cfg)
            return {"bev": bev, "raw": raw, "decoded": decoded}

        return self._cache.get(("net", frame), make)  # type: ignore[return-value]

    def frame_predictions(self, frame: int) -> kitti.Labels | None:
        """This frame's predictions (from the file, or the checkpoint run on this frame)."""
        if self.predictions is not None:
            return self.predictions.at_frame(frame)
        if not self.predict_online:
            return None

        def make() -> kitti.Labels:
            from sct_core.predict import DecodeConfig, labels_from_output, network_output

            cfg = DecodeConfig()
            net = self._network(frame)
            points = self.seq.velodyne(frame).points
            # The boxes are `sct-core predict`'s (with its test-time flip); the network layers show the one pass.
            with self._lock, torch.no_grad():
                bev = torch.from_numpy(net["bev"])[None]
                raw = network_output(self.model, points, self.bev_cfg, cfg, bev=bev, raw=net["raw"])
            points_cam = self.prepared.frame_points(frame, self.bev_cfg, points)[1]
            calib = self.seq.calib
            return labels_from_output(raw, self.model.cfg, calib, frame, self.bev_cfg, cfg, points_cam, self.pgt_cfg)

        return self._cache.get(("pred", frame), make)  # type: ignore[return-value]

    def prefetch(self, frame: int) -> None:
        """Load ``frame``'s scan, image and trace in the background (no-op outside the sequence)."""
        if frame in self.frames:
            self._prefetcher.submit(self._warm, frame)

    def _warm(self, frame: int) -> None:
        try:
            self.seq.velodyne(frame)
            if self.seq.image_path(frame).is_file():
                self.seq.image(frame)
            self.trace(frame)
            self.frame_predictions(frame)
        except Exception:  # a bad frame is reported when it is shown, not by the prefetcher
            pass

    def trace(self, frame: int) -> dict | None:
        """This frame's pseudo-GT trace arrays (from disk, or computed now), None past the last trackable frame."""
        if frame > self.last_trace_frame:
            return None
        if self.traces_dir is not None:
            path = self.traces_dir / f"{frame:06d}.npz"
            if not path.is_file():
                return None
            return self._cache.get(("trace", frame), lambda: Trace.load(path).arrays)  # type: ignore[return-value]

        def make() -> dict:
            net = self._network(frame)
            cfg = self.pgt_cfg
            tracks, points_t = self.prepared.pseudo_gt_inputs(frame, cfg.K, self.bev_cfg)
            d = net["decoded"]
            with self._lock:
                _, trace = pseudo_gt_frame(
                    d["centre_velo"][0].reshape(-1, 3),
                    d["kappa"][0].reshape(-1),
                    torch.from_numpy(tracks.positions),
                    torch.from_numpy(self.seq.calib.T_cam_velo).float(),
                    cfg,
                    generator=torch.Generator().manual_seed(frame),
                    point_index=tracks.point_index,
                    points_t=torch.from_numpy(points_t),
                )
            return trace.arrays  # type: ignore[union-attr]

        return self._cache.get(("trace", frame), make)  # type: ignore[return-value]

    def input_images(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(608, 608, 3) uint8 BEV input (height, intensity, density as RGB; forward up) and (304, 304, 3) uint8
        predicted confidence map (magma-like ramp)."""
        net = self._network(frame)
        bev = (np.clip(net["bev"].transpose(1, 2, 0), 0, 1) ** 0.5 * 255).astype(np.uint8)
        kappa = net["decoded"]["kappa"][0].numpy()
        k = np.clip(kappa / max(float(kappa.max()), 1e-6), 0, 1)
        conf = np.stack([k, k**2, 0.3 + 0.4 * (1 - k) * k], axis=-1)
        conf = (np.kron(conf, np.ones((2, 2, 1))) * 255).astype(np.uint8)
        return bev, conf

    # --------------------------------------------------------------------------------------- whole sequence
    def frame_summaries(self, iou_threshold: float, mode: str = "bev") -> dict[int, dict]:
        """Per frame: missed GT and false alarms of the predictions at the threshold (labels only, no scans)."""
        if self.predictions is None or not self.seq.has_labels:
            return {}

        def make() -> dict[int, dict]:
            out = {}
            cfg = EvalConfig()
            for f in self.frames:
                gt = filter_gt(self.seq.labels.at_frame(f), cfg)
                p = self.predictions.at_frame(f)
                p = p.select(~p.dontcare)
                tp, _, matched = match_to_gt(
                    p.boxes_cam, np.nan_to_num(p.score, nan=1.0), gt, self.seq.calib.P2, iou_threshold, mode
                )  # type: ignore[arg-type]
                out[f] = {"missed": int((~matched).sum()), "false_alarms": int((~tp).sum())}
            return out

        return self._cache.get(("summary", iou_threshold, mode), make)  # type: ignore[return-value]

    def metrics_table(self) -> str:
        """The sequence's mAP table (markdown) for the loaded predictions, or a note why there is none."""
        if not self.seq.has_labels:  # first: with no labels, no predictions would give a table
            return f"_no labels ({self.seq.label_path} is missing): nothing to compare with, no mAP table_"
        if self.predictions is None:
            return "_no predictions loaded: start with --predictions DIR or --checkpoint C for the mAP table_"

        def make() -> str:
            gt = {(self.seq.name, f): self.seq.labels.at_frame(f) for f in range(self.seq.num_frames - 1)}
            pred = {(self.seq.name, f): self.predictions.at_frame(f) for f in range(self.seq.num_frames - 1)}
            metrics = evaluate_frames(gt, pred, {self.seq.name: self.seq.calib.P2}, EvalConfig())
            return markdown_table(metrics, "tcr")

        return self._cache.get(("metrics",), make)  # type: ignore[return-value]
