"""Prepared inputs of the tracking stage, cached per sequence (paper: Overview footnotes; Tracking).

Training and the viewer need, for every frame t, the sparse depth image D^(t) from the scan, the optic flow
Phi^(t) from image t to t+1, the camera poses T_w_cam and the point tracks made from them. ``prepare_sequence``
computes what is missing and caches it; :class:`PreparedSequence` reads it back (computing on the fly whatever
was not prepared, so nothing depends on having run ``prepare`` first; it is only faster).

Cache layout, under ``cache_dir(root)/<split>/<seq>/`` (see :mod:`sct_core.data`):

    poses.npy                    (T, 4, 4) float64 T_w_cam
    depth/NNNNNN.png             D^(t), KITTI depth PNG (metres * 256, 0 = no return)
    flow-<name>/NNNNNN.png       Phi^(t) for computed flows (DIS), KITTI flow PNG; exact synthetic flow and
                                 user flow folders are read where they are and never copied
    tracks-<flow>-K<K>/NNNNNN.npz  point tracks of frame t (sct_core.track.Tracks) and the rows of all its
                                 candidate points, for frames whose K successors have scans
    meta.json                    what was prepared, with which settings

Every file is written to a temporary name and renamed, so an interrupted ``prepare`` leaves only whole files
and the next run continues where it stopped. On Ctrl-C (worker processes ignore it and finish their current
frame) :func:`prepare_sequence` raises KeyboardInterrupt with a one-line count of the frames kept.

Malformed inputs are refused before anything is written, with the file named (see :func:`prepare_sequence`); the
only skips are documented and counted in ``meta.json``: frames without a scan (``frames_without_scan``) and scan
rows holding NaN / inf (``points_dropped_now``, dropped by :func:`sct_core.kitti.read_velodyne`).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import uuid
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Literal

import numpy as np

from sct_core import kitti
from sct_core.bev import BevConfig
from sct_core.depth import DepthLookup, read_depth_png, sparse_depth, write_depth_png
from sct_core.flow import FlowProvider, make_flow_provider, read_flow_png, write_flow_png
from sct_core.track import Tracks, candidate_points, track_points, velo_rows_to_cam
from sct_core.workers import sigint_ignored

IMAGE_SIZE = (1242, 375)  # (W, H) of KITTI's image_02


def default_flow_spec(seq: kitti.TrackingSequence) -> str:
    """'synthetic' where the generator wrote exact flow, else OpenCV DIS."""
    return "synthetic" if (seq.split_dir / "flow_02" / seq.name).is_dir() else "dis"


def flow_cache_name(spec: str) -> str | None:
    """Cache folder name of a flow spec, or None when the flow is read from where it already is."""
    if spec == "dis" or spec.startswith("dis:"):
        preset = spec.partition(":")[2] or "medium"
        return f"flow-dis-{preset}"
    return None


def _atomic_write(path: Path, writer: Callable[[Path], None]) -> None:
    """``writer(tmp)`` then rename ``tmp`` over ``path``: a reader never sees a half-written file. The temporary
    name is the process's own (pid and a random token; the suffix stays, the writers pick the format by it), so
    two runs preparing the same cache at once do not rename each other's file away."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        writer(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def image_size_of(seq: kitti.TrackingSequence) -> tuple[int, int]:
    """(W, H) of the sequence's images (KITTI's 1242 x 375 when there are none to look at)."""
    frames = seq.frames("image_02")
    if not frames:
        return IMAGE_SIZE
    img = seq.image(frames[0])
    return int(img.shape[1]), int(img.shape[0])


class PreparedSequence:
    """Depth, flow and poses of one sequence, from the cache when present, computed otherwise.

    Args:
        seq: the sequence.
        cache: its cache folder (``cache_dir(root) / split / seq``).
        flow_spec: ``"synthetic"``, ``"dis"``, ``"dis:<preset>"`` or a folder of flow files; None picks
            :func:`default_flow_spec`.
    """

    def __init__(self, seq: kitti.TrackingSequence, cache: Path, flow_spec: str | None = None) -> None:
        self.seq = seq
        self.cache = Path(cache)
        self.flow_spec = flow_spec or default_flow_spec(seq)
        self._provider: FlowProvider | None = None
        self._image_size: tuple[int, int] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        if self._image_size is None:
            self._image_size = image_size_of(self.seq)
        return self._image_size

    def depth_path(self, t: int) -> Path:
        return self.cache / "depth" / f"{t:06d}.png"

    def flow_path(self, t: int) -> Path | None:
        name = flow_cache_name(self.flow_spec)
        return None if name is None else self.cache / name / f"{t:06d}.png"

    def image(self, t: int) -> np.ndarray:
        """image_02 of frame t, checked to have the sequence's size (that of its first image).

        A differing image would give a flow field of another size than the depth images, and DIS's own check
        names frame numbers, not the file.
        """
        image = self.seq.image(t)
        w, h = self.image_size
        if image.shape[:2] != (h, w):
            raise kitti.KittiFormatError(
                f"{self.seq.image_path(t)}: image is {image.shape[1]} x {image.shape[0]} pixels, but the first "
                f"image of sequence {self.seq.name} is {w} x {h}; every image_02 frame must have the same size"
            )
        return image

    def _depth_and_dropped(self, t: int) -> tuple[np.ndarray, int]:
        calib = self.seq.calib
        scan = self.seq.velodyne(t)
        return sparse_depth(scan.points[:, :3], calib.T_cam_velo, calib.P2, self.image_size), scan.n_dropped

    def compute_depth(self, t: int) -> np.ndarray:
        """(H, W) float32 sparse depth D^(t) from scan t: nearest return per pixel, 0 elsewhere.

        Scan rows holding NaN / inf were dropped by the reader (``Scan.n_dropped``); an empty scan gives D = 0.
        """
        return self._depth_and_dropped(t)[0]

    def depth(self, t: int) -> np.ndarray:
        """(H, W) float32 D^(t) (P2 projective depth in metres, 0 = no return)."""
        path = self.depth_path(t)
        if path.is_file():
            return read_depth_png(path)
        return self.compute_depth(t)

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
            )
        return self._provider

    def flow(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Phi^(t): (H, W, 2) float32 flow from image t to t+1 and (H, W) bool valid mask."""
        path = self.flow_path(t)
        if path is not None and path.is_file():
            return read_flow_png(path)
        return self.provider.flow(t)

    @property
    def T_w_cam(self) -> np.ndarray:
        """(T, 4, 4) camera-to-world poses (from the cache, else from OxTS / poses.txt)."""
        path = self.cache / "poses.npy"
        if path.is_file():
            T = np.load(path)
            # A cache written for another version of the sequence (or damaged) must not index out of range later.
            if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < self.seq.num_frames:
                raise ValueError(
                    f"{path}: cached poses have shape {T.shape}, expected ({self.seq.num_frames}, 4, 4) or more "
                    "rows; delete it to recompute"
                )
            return T
        return self.seq.T_w_cam

    def T_t_tk(self, t: int, k: int) -> np.ndarray:
        """(4, 4) camera t+k -> camera t (the paper's T_{t+k}^t)."""
        return kitti.relative_pose(self.T_w_cam, t, k)

    def tracks_path(self, t: int, K: int) -> Path:
        flow = (flow_cache_name(self.flow_spec) or f"flow-{Path(self.flow_spec).name}").removeprefix("flow-")
        return self.cache / f"tracks-{flow}-K{K}" / f"{t:06d}.npz"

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
        self, t: int, K: int, all_points: bool, bev: BevConfig | None = None, points: np.ndarray | None = None
    ) -> tuple[Tracks, np.ndarray | None]:
        """What the pseudo-GT of frame t reads from the cache: its valid tracks and, with ``all_points``
        (``PseudoGTConfig.needs_points_t``), every candidate point of frame t, (M', 3) float64 rectified camera
        frame (:meth:`frame_points`, from the tracks' candidates); None otherwise. ``points``: frame t's (N, 4)
        velo scan when the caller has read it."""
        tracks = self.tracks(t, K)
        return tracks, self.frame_points(t, bev, points, tracks)[1] if all_points else None

    def tracks(self, t: int, K: int) -> Tracks:
        """Valid tracks of frame t (from the cache when prepared, computed otherwise)."""
        path = self.tracks_path(t, K)
        if path.is_file():
            return Tracks.load(str(path))
        tr = self.compute_tracks(t, K)
        keep = tr.valid
        return Tracks(tr.point_index[keep], tr.positions[:, keep], np.ones(int(keep.sum()), bool), tr.candidates)


# ------------------------------------------------------------------------------------------------ prepare
_STATE: dict[str, PreparedSequence] = {}


def _init(split_dir: str, name: str, cache: str, flow_spec: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a worker process: the main process handles Ctrl-C
    _STATE["p"] = PreparedSequence(kitti.TrackingSequence(Path(split_dir), name), Path(cache), flow_spec)


def _tracks_job(args: tuple[int, int]) -> int:
    t, K = args
    p = _STATE["p"]
    path = p.tracks_path(t, K)
    if not path.is_file():
        tracks = p.compute_tracks(t, K)
        _atomic_write(path, lambda tmp: tracks.save(str(tmp)))
    return t


def _job(t: int) -> int:
    """Prepare frame t; returns the number of NaN / inf scan rows the reader dropped (0 if depth was cached)."""
    p = _STATE["p"]
    dropped = 0
    dpath = p.depth_path(t)
    if not dpath.is_file():
        depth, dropped = p._depth_and_dropped(t)
        _atomic_write(dpath, lambda tmp: write_depth_png(tmp, depth))
    fpath = p.flow_path(t)
    if fpath is not None and t + 1 < p.seq.num_frames and not fpath.is_file():
        flow, valid = p.provider.flow(t)
        _atomic_write(fpath, lambda tmp: write_flow_png(tmp, flow, valid))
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
                initargs=(str(seq.split_dir), seq.name, str(prepared.cache), prepared.flow_spec),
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
    _ = prepared.T_w_cam  # a pose line per frame (kitti.TrackingSequence.T_w_cam)
    for t in todo:
        path = seq.velodyne_path(t)
        if (size := path.stat().st_size) % 16:
            raise kitti.KittiFormatError(f"{path}: size {size} bytes is not a multiple of 16 (4 float32 per point)")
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

    Raises, before anything is written, naming the file: FileNotFoundError for a sequence without scans, a missing
    calib or pose file, or (for computed flows) a missing image of a frame pair; KittiFormatError for a malformed
    calib / oxts / poses file, fewer pose lines than frames, or a scan whose size is not a whole number of points.
    Later, a corrupt image or one of another size than the first is a KittiFormatError naming it.
    """
    cache = Path(cache)
    prepared = PreparedSequence(seq, cache, flow_spec)
    spec = prepared.flow_spec
    _ = prepared.provider  # validate the flow spec before any work
    frames = seq.frames("velodyne")
    if not frames:
        raise FileNotFoundError(f"sequence {seq.name} has no velodyne scans under {seq.split_dir / 'velodyne'}")

    def done(t: int) -> bool:
        f = prepared.flow_path(t)
        return prepared.depth_path(t).is_file() and (f is None or t + 1 >= seq.num_frames or f.is_file())

    todo = [t for t in frames if not done(t)]
    _check_inputs(prepared, todo)
    poses_path = cache / "poses.npy"
    if not poses_path.is_file():
        T_w_cam = seq.T_w_cam
        _atomic_write(poses_path, lambda tmp: np.save(tmp, T_w_cam))
    have = set(frames)
    # Tracks of t need the depth of t+1..t+K and the flow of t..t+K-1: frames whose K successors all have scans.
    track_frames = [] if K is None else [t for t in frames if all(t + k in have for k in range(1, K + 1))]

    def tracked(t: int) -> bool:
        return K is not None and prepared.tracks_path(t, K).is_file()

    tracks_todo = [t for t in track_frames if not tracked(t)]
    dropped = 0
    try:
        dropped = sum(_run_jobs(prepared, _job, todo, workers, f"prepare {seq.name}", len(frames), progress))
        if tracks_todo:
            jobs = [(t, K) for t in tracks_todo]
            _run_jobs(prepared, _tracks_job, jobs, workers, f"tracks {seq.name}", len(track_frames), progress)
    except KeyboardInterrupt:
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
        "flow_cache": flow_cache_name(spec),
        "prepared_now": len(todo),
        "prepared_before": len(frames) - len(todo),
        "tracks_K": K,
        "tracks_now": len(tracks_todo),
        "tracks_before": len(track_frames) - len(tracks_todo),
        "frames_without_scan": seq.num_frames - len(frames),
        "points_dropped_now": dropped,
        "cache": str(cache),
    }
    _atomic_write(cache / "meta.json", lambda tmp: tmp.write_text(json.dumps(meta, indent=2)))
    return meta
