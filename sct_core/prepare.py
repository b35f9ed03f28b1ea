"""Prepared inputs of the tracking stage, cached per sequence (paper: Overview footnotes; Tracking).

Training and the viewer need, for every frame t, the sparse depth image D^(t) from the scan, the optic flow
Phi^(t) from image t to t+1, the camera poses T_w_cam and the point tracks made from them. ``prepare_sequence``
computes what is missing and caches it; :class:`PreparedSequence` reads it back (computing on the fly whatever
was not prepared, so nothing depends on having run ``prepare`` first; it is only faster).

Cache layout, under ``cache_dir(root)/<split>/<seq>/`` (see :mod:`sct_core.data`):

    poses.npy                    (T, 4, 4) float64 T_w_cam
    depth/NNNNNN.png             D^(t), KITTI depth PNG (metres * 256, 0 = no return)
    flow-dis-<preset>/NNNNNN.png Phi^(t) computed by DIS, KITTI flow PNG; exact synthetic flow and user flow
                                 folders are read where they are and never copied
    tracks-<key>-K<K>/NNNNNN.npz point tracks of frame t (sct_core.track.Tracks) and the rows of all its
                                 candidate points, for frames whose K successors have scans
    meta.json                    what was prepared, with which settings (the flow spec and its key)

``<key>`` (:attr:`PreparedSequence.flow_key`) says what the tracks were computed from: ``dis-<preset>`` for DIS
(computed from the sequence's own images), ``synthetic-<stamp>`` for the exact flow, ``<folder name>-<stamp>``
for a folder of the user's flow, where ``<stamp>`` (:func:`sct_core.flow.flow_folder_stamp`) hashes the folder's
resolved path and its files' names, sizes and modification times. Another folder of the same name, or new flow
in the same folder, gets tracks of its own; the tracks of the old key are no longer read.

Every file is written to a temporary name and renamed, so an interrupted ``prepare`` leaves only whole files
and the next run continues where it stopped. On Ctrl-C (worker processes ignore it and finish their current
frame) :func:`prepare_sequence` raises KeyboardInterrupt with a one-line count of the frames kept. Worker
processes die with the main process, even when it is killed outright (:func:`sct_core.workers.die_with_parent`).

A cache file damaged all the same (a full disk, a copy cut short, a file edited by hand) is recomputed, never an
error: ``prepare`` checks each file cheaply (:meth:`PreparedSequence.is_cached`) and rewrites those that fail,
counting them in ``meta.json`` (``cache_files_repaired``); the readers recompute, and rewrite, a file that fails to
decode.

Malformed inputs are refused before anything is written, with the file named (see :func:`prepare_sequence`); the
only skips are documented and counted in ``meta.json``: frames without a scan (``frames_without_scan``) and scan
rows holding NaN / inf (``points_dropped_now``, dropped by :func:`sct_core.kitti.read_velodyne`).
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import struct
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Literal

import numpy as np

from sct_core import kitti
from sct_core.bev import BevConfig
from sct_core.depth import DepthLookup, depth_as_stored, read_depth_png, sparse_depth, write_depth_png
from sct_core.flow import (
    FLO_MAGIC,
    FLOW_FILE_SUFFIXES,
    ExactFlow,
    FileFlow,
    FlowProvider,
    flow_as_stored,
    flow_folder_stamp,
    make_flow_provider,
    read_flow_png,
    write_flow_png,
)
from sct_core.outputs import atomic_write
from sct_core.track import Tracks, candidate_points, track_points, velo_rows_to_cam
from sct_core.workers import INTERRUPTS, die_with_parent, is_interrupt, sigint_ignored

_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # a PNG's last 12 bytes: the empty IEND chunk and its CRC


def default_flow_spec(seq: kitti.TrackingSequence) -> str:
    """'synthetic' where the generator wrote exact flow, else OpenCV DIS."""
    return "synthetic" if (seq.split_dir / "flow_02" / seq.name).is_dir() else "dis"


def flow_cache_name(spec: str) -> str | None:
    """Cache folder name of a flow spec, or None when the flow is read from where it already is."""
    if spec == "dis" or spec.startswith("dis:"):
        preset = spec.partition(":")[2] or "medium"
        return f"flow-dis-{preset}"
    return None


def flow_file_size(path: str | Path) -> tuple[int, int]:
    """(W, H) of a flow file from its header alone (:func:`read_flow_file`'s formats), for checking a folder of
    flow against the images before reading it.

    Raises:
        FileNotFoundError: no such file. ValueError: not a flow file of its suffix's format.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        return kitti.png_size(path)
    if suffix == ".flo":
        with path.open("rb") as fh:
            head = fh.read(12)
        if len(head) < 12 or struct.unpack("<f", head[:4])[0] != np.float32(FLO_MAGIC):
            raise ValueError(f"{path}: not a Middlebury .flo file (bad magic number)")
        w, h = struct.unpack("<ii", head[4:12])
        return int(w), int(h)
    if suffix == ".npy":
        try:
            shape = np.load(path, mmap_mode="r", allow_pickle=False).shape  # maps the file: reads the header only
        except FileNotFoundError:
            raise
        except (OSError, ValueError, EOFError) as err:
            raise ValueError(f"{path}: not a plain .npy array ({err})") from err
        if len(shape) != 3 or shape[2] != 2:
            raise ValueError(f"{path}: flow must be (H, W, 2), got shape {shape}")
        return int(shape[1]), int(shape[0])
    raise ValueError(f"{path}: unknown flow file type {suffix!r}; expected one of {FLOW_FILE_SUFFIXES}")


def _png_whole(path: Path, size: tuple[int, int]) -> bool:
    """Whether a cached PNG is of (W, H) ``size`` and not cut short, from its first 24 and last 12 bytes (the IHDR
    header and the IEND chunk; nothing is decoded). Damage inside passes here and fails the reader's decode."""
    try:
        if kitti.png_size(path) != size:
            return False
        with path.open("rb") as fh:
            fh.seek(-len(_PNG_END), os.SEEK_END)
            return fh.read() == _PNG_END
    except (OSError, ValueError):
        return False


def _rewrite(path: Path, writer: Callable[[Path], None]) -> None:
    """Replace a damaged cache file by its recomputed content, atomically. A cache that cannot be written (read-only,
    full) is left as it is: the caller has the recomputed value all the same, and ``prepare`` reports the file."""
    try:
        atomic_write(path, writer)
    except OSError:
        pass


class PreparedSequence:
    """Depth, flow and poses of one sequence, from the cache when present, computed otherwise.

    Args:
        seq: the sequence.
        cache: its cache folder (``cache_dir(root) / split / seq``).
        flow_spec: ``"synthetic"``, ``"dis"``, ``"dis:<preset>"`` or a folder of flow files; None picks
            :func:`default_flow_spec`.

    A cache file that fails to load (truncated, damaged, of another image size) is recomputed and rewritten by
    the reader that meets it; the happy path decodes each file once, as before.
    """

    def __init__(self, seq: kitti.TrackingSequence, cache: Path, flow_spec: str | None = None) -> None:
        self.seq = seq
        self.cache = Path(cache)
        self.flow_spec = flow_spec or default_flow_spec(seq)
        self._provider: FlowProvider | None = None
        self._flow_key: str | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of the sequence's images (:attr:`sct_core.kitti.TrackingSequence.image_size`)."""
        return self.seq.image_size

    def depth_path(self, t: int) -> Path:
        return self.cache / "depth" / f"{t:06d}.png"

    def flow_path(self, t: int) -> Path | None:
        name = flow_cache_name(self.flow_spec)
        return None if name is None else self.cache / name / f"{t:06d}.png"

    def image(self, t: int) -> np.ndarray:
        """image_02 of frame t, checked to have the sequence's size (:attr:`image_size`).

        A differing image would give a flow field of another size than the depth images, and DIS's own check
        names frame numbers, not the file.
        """
        image = self.seq.image(t)
        w, h = self.image_size
        if image.shape[:2] != (h, w):
            raise kitti.KittiFormatError(
                f"{self.seq.image_path(t)}: image is {image.shape[1]} x {image.shape[0]} pixels, but the images "
                f"of sequence {self.seq.name} are {w} x {h}; every image_02 frame must have the same size"
            )
        return image

    def _depth_and_dropped(self, t: int) -> tuple[np.ndarray, int]:
        calib = self.seq.calib
        scan = self.seq.velodyne(t)
        return sparse_depth(scan.points[:, :3], calib.T_cam_velo, calib.P2, self.image_size), scan.n_dropped

    def compute_depth(self, t: int) -> np.ndarray:
        """(H, W) float32 sparse depth D^(t) from scan t: nearest return per pixel, 0 elsewhere, as the cache
        stores it (:func:`sct_core.depth.depth_as_stored`, 1/256 m steps): the tracks are the same whether the depth
        was cached when they were computed or not.

        Scan rows holding NaN / inf were dropped by the reader (``Scan.n_dropped``); an empty scan gives D = 0.
        """
        return depth_as_stored(self._depth_and_dropped(t)[0])

    def is_cached(self, path: Path) -> bool:
        """Whether the cache file ``path`` (a depth or flow PNG, a tracks ``.npz``, ``poses.npy``) is there and
        whole, judged cheaply: a PNG by its first 24 and last 12 bytes (IHDR size = the images', IEND present), an
        ``.npz`` by its zip directory (at its end, under a kilobyte), ``poses.npy`` by loading it (T x 128 bytes).
        A file cut short fails; damage inside a file passes and is caught by the reader when it decodes it."""
        if path.suffix == ".png":
            return _png_whole(path, self.image_size)
        if path.suffix == ".npz":
            return Tracks.file_is_whole(str(path))
        if path == self.cache / "poses.npy":
            return self._cached_poses() is not None
        raise ValueError(f"{path}: not a file of the prepared cache")

    def depth(self, t: int) -> np.ndarray:
        """(H, W) float32 D^(t) (P2 projective depth in metres, 0 = no return); a cached file that does not decode
        as a depth PNG of the images' size is recomputed and rewritten."""
        path = self.depth_path(t)
        if not path.is_file():
            return self.compute_depth(t)
        w, h = self.image_size
        try:
            return read_depth_png(path, expected_shape=(h, w))
        except ValueError:
            pass  # damaged: recomputed below from the scan, which is what the file held
        depth = self.compute_depth(t)
        _rewrite(path, lambda tmp: write_depth_png(tmp, depth))
        return depth

    def depth_lookup(self, t: int) -> DepthLookup:
        """Nearest-valid-depth index of D^(t) (built in O(HW); look-ups are O(1))."""
        return DepthLookup.build(self.depth(t))

    @property
    def provider(self) -> FlowProvider:
        if self._provider is None:
            self._provider = make_flow_provider(
                self.flow_spec,
                flow_dir_exact=self.seq.split_dir / "flow_02" / self.seq.name,
                image_loader=self.image,
                image_size=self.image_size,
            )
        return self._provider

    @property
    def flow_key(self) -> str:
        """What the caches computed from the flow (the tracks) are keyed by: ``dis-<preset>`` for DIS, else the
        folder the flow is read from (the synthetic exact flow, a user's folder), as ``synthetic-<stamp>`` /
        ``<folder name>-<stamp>`` (:func:`sct_core.flow.flow_folder_stamp`: its path and files' sizes and times)."""
        if self._flow_key is None:
            name = flow_cache_name(self.flow_spec)
            if name is not None:
                self._flow_key = name.removeprefix("flow-")
            else:
                provider = self.provider
                if not isinstance(provider, ExactFlow | FileFlow):
                    raise TypeError(f"flow provider {provider!r} reads no folder to key its caches by")
                folder = provider.flow_dir.expanduser().resolve()
                # The name is for people reading the cache folder; the stamp is what tells folders apart.
                label = "synthetic" if isinstance(provider, ExactFlow) else re.sub(r"[^\w.-]+", "_", folder.name)
                self._flow_key = f"{label or 'flow'}-{flow_folder_stamp(folder)}"
        return self._flow_key

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Phi^(t): (H, W, 2) float32 flow from image t to t+1 and (H, W) bool valid mask; a cached file that does
        not decode as a flow PNG of the images' size is recomputed and rewritten."""
        path = self.flow_path(t)
        if path is None:  # flow read where it is (exact synthetic, a user's folder): never cached
            return self.provider.flow(t)
        if not path.is_file():  # a computed flow not cached yet: as the cache would hold it
            return flow_as_stored(*self.provider.flow(t))
        w, h = self.image_size
        try:
            flow, valid = read_flow_png(path)
            if flow.shape[:2] == (h, w):
                return flow, valid
        except ValueError:
            pass  # damaged: recomputed below from the images
        flow, valid = flow_as_stored(*self.provider.flow(t))
        _rewrite(path, lambda tmp: write_flow_png(tmp, flow, valid))
        return flow, valid

    def _cached_poses(self) -> np.ndarray | None:
        """poses.npy, or None when it is missing, does not load, or is not (>= T, 4, 4): damaged, or written for a
        shorter version of the sequence (its rows must not index out of range later)."""
        try:
            T = np.load(self.cache / "poses.npy", allow_pickle=False)
        except (OSError, ValueError, EOFError):  # FileNotFoundError among them
            return None
        if not isinstance(T, np.ndarray) or T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < self.seq.num_frames:
            return None
        return T

    @property
    def T_w_cam(self) -> np.ndarray:
        """(T, 4, 4) camera-to-world poses (from the cache, else from OxTS / poses.txt); a cached poses.npy that
        does not load as (>= T, 4, 4) is recomputed and rewritten."""
        T = self._cached_poses()
        if T is not None:
            return T
        T = self.seq.T_w_cam
        path = self.cache / "poses.npy"
        if path.exists():
            _rewrite(path, lambda tmp: np.save(tmp, T))
        return T

    def T_t_tk(self, t: int, k: int) -> np.ndarray:
        """(4, 4) camera t+k -> camera t (the paper's T_{t+k}^t)."""
        return kitti.relative_pose(self.T_w_cam, t, k)

    def tracks_path(self, t: int, K: int) -> Path:
        """``cache / tracks-<flow_key>-K<K> / NNNNNN.npz``: tracks of other flow, or another K, never mix."""
        return self.cache / f"tracks-{self.flow_key}-K{K}" / f"{t:06d}.npz"

    def compute_tracks(
        self, t: int, K: int, bev: BevConfig | None = None, match: Literal["image", "depth"] = "image"
    ) -> Tracks:
        """Tracks of the candidate points of frame t through frames t+1..t+K (paper: "Tracking"); ``match`` as
        :func:`sct_core.track.track_points`' (the cache holds "image" tracks)."""
        if t + K >= self.seq.num_frames:
            raise ValueError(
                f"frame {t} of sequence {self.seq.name} has no {K} frames after it ({self.seq.num_frames} frames)"
            )
        idx, cam = self.frame_points(t, bev)
        flows = [self.flow(t + k) for k in range(K)]
        depths = [self.depth_lookup(t + k + 1) for k in range(K)]
        poses = [self.T_t_tk(t, k + 1) for k in range(K)]
        positions, valid = track_points(cam, flows, depths, poses, self.seq.calib.P2, match=match)
        return Tracks(point_index=idx, positions=positions, valid=valid, candidates=idx)

    def frame_points(
        self,
        t: int,
        bev: BevConfig | None = None,
        points: np.ndarray | None = None,
        tracks: Tracks | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate point of frame t, tracked or not: (M',) scan rows and (M', 3) float64 rectified camera
        frame (track.candidate_points; compute_tracks tracks these). ``points``: frame t's (N, 4) velo scan when
        the caller has read it already (it is read here otherwise). ``tracks``: frame t's, when the caller holds
        them; their ``candidates`` spare the ground fit (18 ms a frame) where they were made with the same grid
        (the cache is made with the default one)."""
        calib = self.seq.calib
        scan = self.seq.velodyne(t).points if points is None else points
        bev = bev or BevConfig()
        if tracks is not None and tracks.candidates is not None and bev == BevConfig():
            return tracks.candidates, velo_rows_to_cam(scan, tracks.candidates, calib.T_cam_velo)
        return candidate_points(scan, calib.T_cam_velo, calib.P2, self.image_size, bev)

    def pseudo_gt_inputs(
        self, t: int, K: int, bev: BevConfig | None = None, points: np.ndarray | None = None
    ) -> tuple[Tracks, np.ndarray]:
        """What the pseudo-GT of frame t reads from the cache: its valid tracks and every candidate point of frame
        t, (M', 3) float64 rectified camera frame (:meth:`frame_points`, from the tracks' candidates). ``points``:
        frame t's (N, 4) velo scan when the caller has read it."""
        tracks = self.tracks(t, K)
        return tracks, self.frame_points(t, bev, points, tracks)[1]

    def tracks(self, t: int, K: int) -> Tracks:
        """Valid tracks of frame t (from the cache when prepared, computed otherwise); a cached file that does not
        load as tracks over K frames is recomputed and rewritten."""
        path = self.tracks_path(t, K)
        on_disk = path.is_file()
        if on_disk:
            try:
                tracks = Tracks.load(str(path))
                if tracks.K == K:
                    return tracks
            except ValueError:
                pass  # damaged: recomputed below
        tr = self.compute_tracks(t, K)
        if on_disk:  # there but damaged: rewritten
            _rewrite(path, lambda tmp: tr.save(str(tmp)))
        keep = tr.valid
        return Tracks(tr.point_index[keep], tr.positions[:, keep], np.ones(int(keep.sum()), bool), tr.candidates)


# ------------------------------------------------------------------------------------------------ prepare
_STATE: dict[str, PreparedSequence] = {}


def _init(split_dir: str, name: str, cache: str, flow_spec: str, flow_key: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a worker process: the main process handles Ctrl-C
    die_with_parent()
    p = PreparedSequence(kitti.TrackingSequence(Path(split_dir), name), Path(cache), flow_spec)
    p._flow_key = flow_key  # the main process's: the workers write where it counts, even if the folder changes
    _STATE["p"] = p


def _tracks_job(args: tuple[int, int]) -> int:
    t, K = args
    p = _STATE["p"]
    path = p.tracks_path(t, K)
    if not p.is_cached(path):
        tracks = p.compute_tracks(t, K)
        atomic_write(path, lambda tmp: tracks.save(str(tmp)))
    return t


def _job(t: int) -> int:
    """Prepare frame t; returns the number of NaN / inf scan rows the reader dropped (0 if depth was cached)."""
    p = _STATE["p"]
    dropped = 0
    dpath = p.depth_path(t)
    if not p.is_cached(dpath):
        depth, dropped = p._depth_and_dropped(t)
        atomic_write(dpath, lambda tmp: write_depth_png(tmp, depth))
    fpath = p.flow_path(t)
    if fpath is not None and t + 1 < p.seq.num_frames and not p.is_cached(fpath):
        flow, valid = p.provider.flow(t)
        atomic_write(fpath, lambda tmp: write_flow_png(tmp, flow, valid))
    return dropped


def _run_jobs(
    prepared: PreparedSequence, job: Callable, todo: list, workers: int, desc: str, total: int, progress: bool
) -> list:
    """``job`` of every item of ``todo``, in this process or in ``workers`` processes, under a progress bar of
    ``total`` items of which those not in ``todo`` were done before.

    Ctrl-C: the workers ignore it (they finish their current item, no new one starts) and KeyboardInterrupt
    reaches the caller once they have.
    """
    from tqdm import tqdm

    results = []
    with tqdm(total=total, initial=total - len(todo), desc=desc, unit="frame", disable=not progress) as bar:
        if workers <= 1 or len(todo) <= 1:
            _STATE["p"] = prepared
            for item in todo:
                results.append(job(item))
                bar.update(1)
            return results
        seq = prepared.seq
        with sigint_ignored():
            pool = ProcessPoolExecutor(
                workers,
                initializer=_init,
                initargs=(str(seq.split_dir), seq.name, str(prepared.cache), prepared.flow_spec, prepared.flow_key),
            )
            jobs = pool.map(job, todo)  # submits every item, starting the workers, with Ctrl-C ignored
        try:
            for n in jobs:
                results.append(n)
                bar.update(1)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # Ctrl-C: running items finish, no new ones
            raise
        pool.shutdown(wait=True)
    return results


def _check_inputs(prepared: PreparedSequence, todo: list[int]) -> None:
    """Refuse a malformed sequence before any work: calib, poses, scan sizes, and the images a computed flow needs.

    Each check names the file; without it the same error would come after minutes of work, from a worker.
    """
    seq = prepared.seq
    _ = seq.calib  # KittiFormatError (path:line, key) or FileNotFoundError
    if prepared._cached_poses() is None:  # (not prepared.T_w_cam, which would rewrite a damaged cache file)
        _ = seq.T_w_cam  # a pose line per frame (kitti.TrackingSequence.T_w_cam)
    for t in todo:
        path = seq.velodyne_path(t)
        if (size := path.stat().st_size) % 16:
            raise kitti.KittiFormatError(f"{path}: size {size} bytes is not a multiple of 16 (4 float32 per point)")
    provider = prepared.provider
    if isinstance(provider, FileFlow):
        # The first flow file's header only: flow of another size than the images would otherwise fail in the
        # tracks, after the depth of every frame. Every file is checked again when it is read (FileFlow.flow).
        first = next((path for t in range(seq.num_frames - 1) if (path := provider.path(t)) is not None), None)
        if first is not None:
            provider.check_size(first, flow_file_size(first))
    if prepared.flow_path(0) is None:
        return  # flow read from files: no images needed here
    needed = sorted({u for t in todo if t + 1 < seq.num_frames for u in (t, t + 1)})
    missing = sorted(set(needed) - set(seq.frames("image_02")))
    if missing:
        first = seq.image_path(missing[0])
        raise FileNotFoundError(
            errno.ENOENT,
            f"{len(missing)} image_02 frame(s) needed for {prepared.flow_spec} flow are missing "
            f"(frames {', '.join(map(str, missing[:10]))}{' ...' if len(missing) > 10 else ''}), the first",
            str(first),
        )


def prepare_sequence(
    seq: kitti.TrackingSequence,
    cache: Path,
    flow_spec: str | None = None,
    workers: int = 1,
    progress: bool = True,
    K: int | None = 3,
) -> dict:
    """Cache poses, D^(t) for every scan, (for computed flows) Phi^(t), and the point tracks of every frame with
    K frames after it (K = None: no tracks); skip whatever is already there.

    Returns the summary also written to ``cache/meta.json``: frames, flow spec, counts done now and before (of
    frames, and of frames' tracks: ``tracks_now``, ``tracks_before``, for frames whose K successors have scans),
    ``frames_without_scan`` (frames in 0..num_frames-1 with no velodyne file: skipped, nothing cached for them)
    and ``points_dropped_now`` (NaN / inf scan rows dropped by the reader in the frames prepared now).

    A cached file that is there but not whole (:meth:`PreparedSequence.is_cached`: cut short, of another image
    size) counts as not done: it is recomputed, and counted in ``cache_files_repaired``. ``flow_key`` names the
    flow the tracks were computed from (:attr:`PreparedSequence.flow_key`).

    A sequence too short for K (no frame with K successors) gets no tracks: ``tracks_now`` and ``tracks_before``
    are 0.

    Raises, before anything is written, naming the option: ValueError for ``workers`` < 1 or ``K`` < 1. Naming
    the file: FileNotFoundError for a sequence without scans, a missing calib or pose file, or (for computed
    flows) a missing image of a frame pair; KittiFormatError for a malformed calib / oxts / poses file, fewer pose
    lines than frames, a scan whose size is not a whole number of points, or images of differing sizes;
    ValueError for a folder of flow files whose first file is not of the images' size. Later, a corrupt image is
    a KittiFormatError naming it, and a flow file of another size a ValueError.
    """
    if workers < 1:
        raise ValueError(
            f"--workers must be at least 1 (1 = in this process, N > 1 = N worker processes), got {workers}"
        )
    if K is not None and K < 1:
        raise ValueError(f"--K must be at least 1 (frames each point is tracked forward), got {K}")
    cache = Path(cache)
    prepared = PreparedSequence(seq, cache, flow_spec)
    spec = prepared.flow_spec
    _ = prepared.provider  # validate the flow spec before any work
    frames = seq.frames("velodyne")
    if not frames:
        raise FileNotFoundError(f"sequence {seq.name} has no velodyne scans under {seq.split_dir / 'velodyne'}")
    broken: set[Path] = set()

    def cached(path: Path) -> bool:
        """Whether ``path`` is cached and whole (a few small reads); one there but broken is noted, to be counted
        once the jobs have rewritten it."""
        if prepared.is_cached(path):
            return True
        if path.exists():
            broken.add(path)
        return False

    def done(t: int) -> bool:
        f = prepared.flow_path(t)
        files = [prepared.depth_path(t)] + ([] if f is None or t + 1 >= seq.num_frames else [f])
        return all([cached(path) for path in files])  # a list, not a generator: every broken file is noted

    todo = [t for t in frames if not done(t)]
    _check_inputs(prepared, todo)
    poses_path = cache / "poses.npy"
    if not cached(poses_path):
        T_w_cam = seq.T_w_cam
        atomic_write(poses_path, lambda tmp: np.save(tmp, T_w_cam))
    have = set(frames)
    # Tracks of t need the depth of t+1..t+K and the flow of t..t+K-1: frames whose K successors all have scans.
    track_frames = [] if K is None else [t for t in frames if all(t + k in have for k in range(1, K + 1))]

    def tracked(t: int) -> bool:
        return K is not None and cached(prepared.tracks_path(t, K))

    tracks_todo = [t for t in track_frames if not tracked(t)]
    dropped = 0
    try:
        dropped = sum(_run_jobs(prepared, _job, todo, workers, f"prepare {seq.name}", len(frames), progress))
        if tracks_todo:
            jobs = [(t, K) for t in tracks_todo]
            _run_jobs(prepared, _tracks_job, jobs, workers, f"tracks {seq.name}", len(track_frames), progress)
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        kept = sum(done(t) for t in frames)
        kept_tracks = sum(tracked(t) for t in track_frames)
        raise KeyboardInterrupt(
            f"interrupted: {kept} of {len(frames)} frames of {seq.name} prepared in {cache}, the tracks of "
            f"{kept_tracks} of {len(track_frames)}; run the same command again to continue"
        ) from None
    meta = {
        "seq": seq.name,
        "frames": len(frames),
        "flow": spec,
        "flow_key": prepared.flow_key,
        "flow_cache": flow_cache_name(spec),
        "prepared_now": len(todo),
        "prepared_before": len(frames) - len(todo),
        "tracks_K": K,
        "tracks_now": len(tracks_todo),
        "tracks_before": len(track_frames) - len(tracks_todo),
        "frames_without_scan": seq.num_frames - len(frames),
        "points_dropped_now": dropped,
        "cache_files_repaired": len(broken),
        "cache": str(cache),
    }
    atomic_write(cache / "meta.json", lambda tmp: tmp.write_text(json.dumps(meta, indent=2)))
    return meta
