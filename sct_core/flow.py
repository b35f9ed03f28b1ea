"""Optic flow images ``Phi^(t)``: file I/O and the providers the tracker reads them from.

Paper (``../shared/paper/sct_paper.tex``): the Overview footnote takes flow from a RAFT model trained on
Sintel (following TCR); the Tracking section moves a pixel from frame ``t+k`` to ``t+k+1`` by
``u' = u + Phi^(t+k)(u)``. ``Phi^(t)`` is the flow from image ``t`` to image ``t+1`` of one sequence,
(H', W', 2) with ``(du, dv)`` in pixels (``u`` column, ``v`` row), H' x W' = 375 x 1242 on KITTI.

RAFT weights cannot be downloaded here, so flow comes from one of three providers behind
:class:`FlowProvider`:

- :class:`ExactFlow`: the synthetic generator's exact flow, ``ROOT/<split>/flow_02/SSSS/NNNNNN.png``,
- :class:`FileFlow`: flow the user computed (e.g. RAFT), ``NNNNNN.npy`` / ``.png`` / ``.flo`` in a directory,
- :class:`DisFlow`: OpenCV's DIS optical flow computed from the images (no weights needed).

File formats: KITTI flow PNG (16-bit, 3 channels, in RGB order ``R = u * 64 + 2^15``,
``G = v * 64 + 2^15``, ``B = valid``; OpenCV reads and writes BGR), ``.npy`` (H, W, 2) float, and the
Middlebury ``.flo``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

__all__ = [
    "DIS_PRESETS",
    "DisFlow",
    "ExactFlow",
    "FileFlow",
    "FlowProvider",
    "decode_flow_png",
    "encode_flow_png",
    "flow_as_stored",
    "flow_endpoint_error",
    "flow_folder_stamp",
    "make_flow_provider",
    "read_flow_file",
    "read_flow_png",
    "write_flow_png",
]

DIS_PRESETS: dict[str, int] = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
"""OpenCV DIS presets by name, fastest first."""

_PNG_OFFSET = 2.0**15
_PNG_SCALE = 64.0
FLO_MAGIC = 202021.25
_FLO_UNKNOWN = 1e9  # Middlebury: components above this mean "unknown flow"

FLOW_FILE_SUFFIXES = (".npy", ".png", ".flo")
"""Suffixes :func:`read_flow_file` understands, in the order :class:`FileFlow` looks for them."""


# ----------------------------------------------------------------------------------------------- file I/O


def encode_flow_png(flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 2) float ``(du, dv)`` in pixels (and (H, W) bool ``valid``, None: valid where finite) -> (H, W, 3)
    uint16 KITTI flow PNG values in OpenCV's BGR order: B = valid, G = v, R = u.

    Each component is stored as ``round(f * 64 + 2^15)`` (a step of 1/64 px, range [-512, 511.98] px); pixels
    that are invalid, non-finite or outside that range get B = 0 (invalid) and R = G = 0.
    """
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got shape {flow.shape}")
    if valid is None:
        good = np.ones(flow.shape[:2], bool)
    else:
        good = np.asarray(valid, bool).copy()
        if good.shape != flow.shape[:2]:
            raise ValueError(f"valid must be {flow.shape[:2]}, got shape {good.shape}")
    # float32 flow stays float32 (4x faster than float64 here); rounding f * 64 before adding the offset
    # keeps every step exact.
    encoded = flow.astype(np.result_type(flow.dtype, np.float32)) * _PNG_SCALE  # (H, W, 2)
    np.rint(encoded, out=encoded)
    encoded += _PNG_OFFSET
    with np.errstate(invalid="ignore"):
        in_range = (encoded >= 0) & (encoded <= 65535)  # NaN fails
    good &= in_range[..., 0] & in_range[..., 1]
    encoded[~good] = 0
    bgr = np.empty((*flow.shape[:2], 3), np.uint16)
    bgr[..., 0] = good  # B = valid
    bgr[..., 1] = encoded[..., 1]  # G = v
    bgr[..., 2] = encoded[..., 0]  # R = u
    return bgr


def decode_flow_png(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint16 KITTI flow PNG values (BGR) -> flow (H, W, 2) float32 (0 at invalid pixels), valid (H, W)."""
    valid = bgr[..., 0] > 0
    flow = np.empty((*bgr.shape[:2], 2), np.float32)
    flow[..., 0] = bgr[..., 2]  # R = u
    flow[..., 1] = bgr[..., 1]  # G = v
    flow -= np.float32(_PNG_OFFSET)
    flow /= np.float32(_PNG_SCALE)
    flow[~valid] = 0.0
    return flow, valid


def flow_as_stored(flow: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What a flow PNG of ``flow`` reads back as (1/64 px steps): the flow a cache holds, so that flow computed now
    and flow read from the cache are the same."""
    return decode_flow_png(encode_flow_png(flow, valid))


def write_flow_png(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write a KITTI flow PNG (:func:`encode_flow_png`; parent directories are created).

    Args:
        path: output file.
        flow: (H, W, 2) float ``(du, dv)`` in pixels.
        valid: (H, W) bool, or None for "valid where finite".
    """
    path = Path(path)
    try:
        bgr = encode_flow_png(flow, valid)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), bgr):
        raise OSError(f"{path}: could not write the flow PNG")


def read_flow_png(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI flow PNG.

    Returns:
        flow (H, W, 2) float32 ``(du, dv)`` in pixels (0 at invalid pixels), valid (H, W) bool.

    Raises:
        FileNotFoundError: no such file. ValueError: not a 16-bit 3-channel PNG.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"flow PNG not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise ValueError(f"{path}: not a readable image")
    if bgr.dtype != np.uint16 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"{path}: a KITTI flow PNG is 16-bit with 3 channels, got {bgr.dtype} with shape {bgr.shape}")
    return decode_flow_png(bgr)


def _finite_flow(flow: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """float32 copy with non-finite pixels zeroed, and the (H, W) mask of finite ones."""
    if flow.ndim != 3 or flow.shape[2] != 2:
        hint = " (a (2, H, W) array needs .transpose(1, 2, 0))" if flow.ndim == 3 and flow.shape[0] == 2 else ""
        raise ValueError(f"{path}: flow must be (H, W, 2), got shape {flow.shape}{hint}")
    flow = np.array(flow, np.float32)
    valid = np.isfinite(flow).all(axis=2)
    flow[~valid] = 0.0
    return flow, valid


def _read_flo(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Middlebury .flo: float32 magic 202021.25, int32 width, int32 height, then (H, W, 2) float32."""
    raw = path.read_bytes()
    if len(raw) < 12 or np.frombuffer(raw, np.float32, 1, 0)[0] != np.float32(FLO_MAGIC):
        raise ValueError(f"{path}: not a Middlebury .flo file (bad magic number)")
    w, h = (int(v) for v in np.frombuffer(raw, np.int32, 2, 4))
    if w <= 0 or h <= 0 or len(raw) != 12 + 8 * w * h:
        raise ValueError(f"{path}: .flo header says {w} x {h}, which does not match the file size {len(raw)}")
    flow, valid = _finite_flow(np.frombuffer(raw, np.float32, 2 * w * h, 12).reshape(h, w, 2), path)
    unknown = (np.abs(flow) > _FLO_UNKNOWN).any(axis=2)
    flow[unknown] = 0.0
    return flow, valid & ~unknown


def read_flow_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a flow file by suffix: ``.png`` (KITTI), ``.npy`` ((H, W, 2) float) or ``.flo`` (Middlebury).

    Returns:
        flow (H, W, 2) float32 in pixels (0 where invalid), valid (H, W) bool (for ``.npy``: finite).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FLOW_FILE_SUFFIXES:
        raise ValueError(f"{path}: unknown flow file type {suffix!r}; expected one of {FLOW_FILE_SUFFIXES}")
    if not path.is_file():
        raise FileNotFoundError(f"flow file not found: {path}")
    if suffix == ".png":
        return read_flow_png(path)
    if suffix == ".flo":
        return _read_flo(path)
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{path}: not a plain .npy array ({err})") from err
    return _finite_flow(np.asarray(array), path)


def flow_folder_stamp(flow_dir: str | Path) -> str:
    """10 hex digits that change when a folder of flow files does: a hash of its resolved path and the sorted names,
    sizes and modification times of its flow files (one ``stat`` per file; no file is read).

    Caches computed from the folder (the point tracks) are keyed by it, so that another folder of the same name,
    or the same folder with new flow, is never taken for the one they were computed from.
    """
    folder = Path(flow_dir).expanduser().resolve()
    digest = hashlib.sha1(str(folder).encode())
    with os.scandir(folder) as entries:
        files = sorted((e.name, e.stat()) for e in entries if e.name.lower().endswith(FLOW_FILE_SUFFIXES))
    for name, st in files:
        digest.update(f"\0{name}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    return digest.hexdigest()[:10]


# ---------------------------------------------------------------------------------------------- providers


@runtime_checkable
class FlowProvider(Protocol):
    """Source of the flow images ``Phi^(t)`` of one sequence."""

    name: str
    """Short description for logs and run configs, e.g. ``"dis:medium"``."""

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Flow from image ``t`` to image ``t + 1``: (H, W, 2) float32 pixels, (H, W) bool valid."""
        ...


def _frame_name(t: int) -> str:
    if t < 0:
        raise ValueError(f"frame index must be >= 0, got {t}")
    return f"{t:06d}"


class ExactFlow:
    """Exact flow written by the synthetic generator: ``flow_dir / NNNNNN.png`` (KITTI flow PNG).

    ``flow_dir`` is one sequence's folder, ``ROOT/<split>/flow_02/SSSS``.
    """

    def __init__(self, flow_dir: str | Path) -> None:
        self.flow_dir = Path(flow_dir)
        if not self.flow_dir.is_dir():
            raise FileNotFoundError(
                f"exact flow directory not found: {self.flow_dir} (only the synthetic generator writes exact "
                "flow, as ROOT/<split>/flow_02/SSSS/NNNNNN.png; for real KITTI use 'dis' or a flow directory)"
            )
        self.name = "synthetic"

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        path = self.flow_dir / f"{_frame_name(t)}.png"
        if not path.is_file():
            raise FileNotFoundError(
                f"no exact flow for frame {t} -> {t + 1}: {path} is missing (the last frame of a sequence has none)"
            )
        return read_flow_png(path)

    def __repr__(self) -> str:
        return f"ExactFlow({str(self.flow_dir)!r})"


class FileFlow:
    """User-computed flow (e.g. RAFT): ``flow_dir / NNNNNN.npy`` (H, W, 2), or ``.png`` (KITTI), or ``.flo``.

    ``image_size``: (W, H) of the sequence's images, which every flow file must have (flow of another size, say
    computed on images cropped to 1240 x 370, would be sampled at the wrong pixels); None: not checked.
    """

    def __init__(self, flow_dir: str | Path, image_size: tuple[int, int] | None = None) -> None:
        self.flow_dir = Path(flow_dir)
        if not self.flow_dir.is_dir():
            raise FileNotFoundError(f"flow directory not found: {self.flow_dir}")
        self.name = f"file:{self.flow_dir}"
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))

    def path(self, t: int) -> Path | None:
        """The flow file of frame t -> t+1 (the first of NNNNNN.npy / .png / .flo there), None when there is none."""
        stem = _frame_name(t)
        for suffix in FLOW_FILE_SUFFIXES:
            path = self.flow_dir / f"{stem}{suffix}"
            if path.is_file():
                return path
        return None

    def check_size(self, path: Path, size: tuple[int, int]) -> None:
        """Raise ValueError naming ``path`` when a flow file's (W, H) ``size`` is not :attr:`image_size`."""
        if self.image_size is not None and tuple(size) != self.image_size:
            w, h = self.image_size
            raise ValueError(
                f"{path}: flow is {size[0]} x {size[1]} pixels, but the images are {w} x {h}; the flow files "
                "must be computed on the sequence's own images, at their full size"
            )

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        path = self.path(t)
        if path is None:
            stem = _frame_name(t)
            tried = ", ".join(stem + s for s in FLOW_FILE_SUFFIXES)
            raise FileNotFoundError(f"{self.flow_dir}: no flow file for frame {t} -> {t + 1} (looked for {tried})")
        flow, valid = read_flow_file(path)
        self.check_size(path, (flow.shape[1], flow.shape[0]))
        return flow, valid

    def __repr__(self) -> str:
        return f"FileFlow({str(self.flow_dir)!r})"


def _to_gray(image: np.ndarray, t: int) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image {t}: expected uint8, got {image.dtype}")
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    raise ValueError(f"image {t}: expected (H, W, 3) RGB or (H, W) grey, got shape {image.shape}")


class DisFlow:
    """OpenCV DIS optical flow between the grey versions of images ``t`` and ``t + 1``; valid everywhere.

    Args:
        image_loader: frame index -> (H, W, 3) uint8 RGB image (or (H, W) grey) of the sequence.
        preset: one of :data:`DIS_PRESETS` (``"ultrafast"``, ``"fast"``, ``"medium"``).

    Keeps the two most recent grey images, so consecutive ``flow(t)`` calls load each image once. An
    instance is not thread-safe (the OpenCV object holds state): use one per worker.
    """

    def __init__(self, image_loader: Callable[[int], np.ndarray], preset: str = "medium") -> None:
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; expected one of {list(DIS_PRESETS)}")
        self.image_loader = image_loader
        self.preset = preset
        self.name = f"dis:{preset}"
        self._dis: cv2.DISOpticalFlow | None = None  # created on first use (OpenCV objects do not pickle)
        self._gray: dict[int, np.ndarray] = {}

    def _gray_image(self, t: int) -> np.ndarray:
        if t not in self._gray:
            if len(self._gray) >= 2:
                self._gray.pop(min(self._gray))
            self._gray[t] = _to_gray(self.image_loader(t), t)
        return self._gray[t]

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        g0 = self._gray_image(t)
        g1 = self._gray_image(t + 1)
        if g0.shape != g1.shape:
            raise ValueError(f"images {t} and {t + 1} differ in size: {g0.shape} vs {g1.shape}")
        if self._dis is None:
            self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[self.preset])
        flow = self._dis.calc(g0, g1, None)  # (H, W, 2) float32
        return np.asarray(flow, np.float32), np.ones(g0.shape, bool)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_dis"] = None
        return state

    def __repr__(self) -> str:
        return f"DisFlow(preset={self.preset!r})"


_ACCEPTED_SPECS = (
    "'synthetic' (exact flow written by the synthetic generator), 'dis' or 'dis:<preset>' with preset in "
    f"{list(DIS_PRESETS)} (OpenCV DIS computed from the images; 'dis' = 'dis:medium'), or the path of an "
    "existing directory of NNNNNN.npy / .png / .flo flow files (e.g. RAFT output)"
)


def make_flow_provider(
    spec: str,
    *,
    flow_dir_exact: str | Path | None = None,
    image_loader: Callable[[int], np.ndarray] | None = None,
    image_size: tuple[int, int] | None = None,
) -> FlowProvider:
    """Provider for a flow spec (the CLI's ``--flow`` value).

    Args:
        spec: ``"synthetic"``, ``"dis"``, ``"dis:ultrafast"`` / ``"dis:fast"`` / ``"dis:medium"``, or a
            directory path.
        flow_dir_exact: the sequence's ``ROOT/<split>/flow_02/SSSS`` (needed for ``"synthetic"``).
        image_loader: frame index -> (H, W, 3) uint8 RGB image (needed for ``"dis"``).
        image_size: (W, H) of the images, which the files of a flow directory must have (:class:`FileFlow`).

    Raises:
        ValueError: unknown spec (the message lists the accepted forms), unknown DIS preset, or a missing
            argument. FileNotFoundError: ``"synthetic"`` with a ``flow_dir_exact`` that does not exist.
    """
    text = str(spec).strip()
    if text == "synthetic":
        if flow_dir_exact is None:
            raise ValueError(
                "flow spec 'synthetic' needs flow_dir_exact (ROOT/<split>/flow_02/SSSS): only the synthetic "
                "generator writes exact flow; for real KITTI use 'dis' or a directory of precomputed flow"
            )
        return ExactFlow(Path(flow_dir_exact))
    if text == "dis" or text.startswith("dis:"):
        preset = text.partition(":")[2] or "medium"
        if preset not in DIS_PRESETS:
            raise ValueError(
                f"unknown DIS preset {preset!r} in flow spec {spec!r}; expected one of {list(DIS_PRESETS)}"
            )
        if image_loader is None:
            raise ValueError(f"flow spec {spec!r} computes flow from the images: pass image_loader")
        return DisFlow(image_loader, preset)
    if text and Path(text).expanduser().is_dir():
        return FileFlow(Path(text).expanduser(), image_size)
    raise ValueError(f"unknown flow spec {spec!r} (no such directory either); accepted: {_ACCEPTED_SPECS}")


# ------------------------------------------------------------------------------------------------- metric


def flow_endpoint_error(
    flow_pred: np.ndarray, flow_gt: np.ndarray, valid: np.ndarray | None = None
) -> dict[str, float]:
    """End-point error of a flow against ground truth over the valid pixels.

    Args:
        flow_pred, flow_gt: (H, W, 2) flows in pixels.
        valid: (H, W) bool, or None for all pixels.

    Returns:
        ``epe_mean`` and ``epe_median`` (px), ``frac_epe_gt_3px`` (fraction of pixels with EPE > 3 px),
        ``fl_all`` (KITTI's outlier rate: EPE > 3 px and > 5 % of the true flow's length) and ``n_valid``;
        NaN rates when no pixel is valid.
    """
    pred = np.asarray(flow_pred, np.float64)
    gt = np.asarray(flow_gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[2] != 2:
        raise ValueError(f"flows must both be (H, W, 2), got {pred.shape} and {gt.shape}")
    mask = np.ones(gt.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    if mask.shape != gt.shape[:2]:
        raise ValueError(f"valid must be {gt.shape[:2]}, got shape {mask.shape}")
    epe = np.linalg.norm(pred[mask] - gt[mask], axis=1)
    if len(epe) == 0:
        nan = float("nan")
        return {"epe_mean": nan, "epe_median": nan, "frac_epe_gt_3px": nan, "fl_all": nan, "n_valid": 0}
    magnitude = np.linalg.norm(gt[mask], axis=1)
    return {
        "epe_mean": float(epe.mean()),
        "epe_median": float(np.median(epe)),
        "frac_epe_gt_3px": float((epe > 3.0).mean()),
        "fl_all": float(((epe > 3.0) & (epe > 0.05 * magnitude)).mean()),
        "n_valid": int(len(epe)),
    }
