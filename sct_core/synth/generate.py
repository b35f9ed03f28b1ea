"""Writing synthetic sequences as a real KITTI tracking folder (the embedded default data set).

``generate(root, seqs, cfg)`` writes, per sequence ``SSSS``, exactly what KITTI ships (velodyne, image_02, calib in
the original tracking key style, oxts, label_02) plus the generator's exact ground truth (flow_02, depth_02, and
``synth/SSSS.json`` with the true ego poses and object tracks); see docs/conventions.md for the layout.

A sequence is finished when its ``synth/SSSS.json`` exists (it is written last, atomically); finished ones are
never touched again. Output is a pure function of (seed, sequence, number of frames): frames may be rendered by
several worker processes, and in any order. So an interrupted sequence continues where it stopped: every frame,
once all its files are written, leaves a record (its label rows, ``synth/.partial/SSSS/NNNNNN.json``, written
atomically, with the settings that made it); the next call renders only the frames without a record made by the
same settings, then writes the label file and ``SSSS.json`` from all records and removes them. Ctrl-C (worker
processes ignore it; the main process stops them after their current frame) raises KeyboardInterrupt with a
one-line account of the sequences finished and the frames kept.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import itertools
import json
import multiprocessing
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from sct_core import kitti
from sct_core.depth import write_depth_png
from sct_core.flow import write_flow_png
from sct_core.geometry import box_corners_cam, boxes_cam_to_image
from sct_core.outputs import atomic_write
from sct_core.synth import FORMAT_VERSION
from sct_core.synth.raycast import PrimitiveArrays, cast
from sct_core.synth.render import (
    IMAGE_H,
    IMAGE_W,
    KITTI_P,
    KITTI_R_RECT,
    KITTI_TR_IMU_VELO,
    KITTI_TR_VELO_CAM,
    CameraLayout,
    LidarLayout,
    Rig,
    render_frame,
)
from sct_core.synth.scene import Scene, make_scene
from sct_core.workers import INTERRUPTS, die_with_parent, is_interrupt, sigint_ignored

#: Frame counts of the KITTI tracking training sequences 0000-0011 (0010 and 0011 are the paper's test split).
KITTI_TRACKING_FRAMES = {
    "0000": 154,
    "0001": 447,
    "0002": 233,
    "0003": 144,
    "0004": 314,
    "0005": 297,
    "0006": 270,
    "0007": 800,
    "0008": 390,
    "0009": 803,
    "0010": 294,
    "0011": 373,
}
TRAIN_SEQS = kitti.TRAIN_SEQS
TEST_SEQS = ["0010", "0011"]


@dataclass(frozen=True)
class SynthConfig:
    """How the synthetic sequences are made."""

    seed: int = 0
    """Master seed: the same seed, sequence and frame count give byte-identical files."""
    frames: int | None = None
    """Frames per sequence; None scales KITTI's own lengths by ``length_scale`` or ``eval_length_scale`` (at least
    ``min_frames``)."""
    length_scale: float = 0.3
    """Fraction of KITTI's lengths for the training split 0000-0009 when ``frames`` is None: 1155 frames, from
    which the tiny preset takes every sixth, a new sixth in each epoch (``train.stride_rotate``). At 0.1 (format 2)
    the same number of steps saw every second frame of a third of the scenes: three seeds scored tcr BEV 0.26-0.33
    at IoU 0.7, four runs at 0.3 0.37-0.39 (docs/method.md, format 3)."""
    eval_length_scale: float = 0.1
    """Fraction of KITTI's lengths for every other sequence (the test split 0010-0011: 66 frames), which keeps
    ``sct-viz serve --seq 0010`` on a fresh machine to a minute of generation."""
    min_frames: int = 20
    """Shortest sequence made when scaling KITTI's lengths."""
    workers: int = 0
    """Worker processes rendering frames; 0 uses every CPU core."""
    azimuth_steps: int = 4000
    """LiDAR columns per sweep (4000 = 0.09 degrees, as the HDL-64E at 10 Hz)."""

    def n_frames(self, seq: str) -> int:
        if self.frames is not None:
            if self.frames < 2:
                raise ValueError(
                    f"--frames must be at least 2 (the method tracks to the next frame), got {self.frames}"
                )
            return int(self.frames)
        base = KITTI_TRACKING_FRAMES.get(seq, 300)
        scale = self.length_scale if seq in TRAIN_SEQS else self.eval_length_scale
        return max(self.min_frames, int(round(base * scale)))


def is_complete(root: Path, seq: str) -> bool:
    """Whether ``seq`` under ``root`` was generated to the end, by this version of the generator.

    Raises:
        ValueError: the sequence was written by another generator version. It is not rewritten in place: the
            prepared caches of ``root`` (depth, flow, tracks, keyed by its path) would no longer match it.
    """
    summary = Path(root) / "training" / "synth" / f"{seq}.json"
    if not summary.is_file():
        return False
    try:
        version = json.loads(summary.read_text()).get("format_version")
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(
            f"{summary}: unreadable sequence summary ({err}); delete the folder to generate it again"
        ) from None
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{summary}: written by synthetic-data format {version}, this version writes format {FORMAT_VERSION}; "
            f"generate into a new folder (the embedded default already uses one per format)"
        )
    return True


_SEQUENCE_FILES = (
    ("velodyne", ""),
    ("image_02", ""),
    ("calib", ".txt"),
    ("oxts", ".txt"),
    ("poses", ".txt"),
    ("label_02", ".txt"),
)


def check_target(root: Path, seqs: Iterable[str]) -> None:
    """Refuse to write synthetic sequences where they would replace or mix with data the generator did not write.

    ``root/training`` must be new or empty, or one this generator wrote (it holds ``training/synth/``), and no
    sequence to write may have files there of another origin (neither a finished summary ``synth/SSSS.json`` nor
    an interrupted run's records). Without this a slip of ``--out`` overwrote a real KITTI download's scans,
    images and calibration, and its new oxts file took the place of the real poses.

    Raises:
        sct_core.outputs.OutputError naming the folder and what it holds.
    """
    from sct_core.outputs import OutputError, check_output

    root = Path(root)
    check_output(root, "--out", kind="dir", command="sct-core synth")
    split = root / "training"
    if not split.is_dir() or not any(split.iterdir()):
        return  # a new data set (whatever else the folder holds, its training/ is the generator's alone)
    if not (split / "synth").is_dir():
        holds = ", ".join(sorted(p.name for p in split.iterdir())[:6])
        raise OutputError(
            f"--out {root} holds a data set the generator did not write ({split}: {holds}); sct-core synth writes "
            "only into a new folder or one it made (with training/synth/): pick another --out"
        )
    for seq in seqs:
        if (split / "synth" / f"{seq}.json").is_file() or _partial_dir(root, seq).is_dir():
            continue
        found = [split / sub / f"{seq}{ext}" for sub, ext in _SEQUENCE_FILES if (split / sub / f"{seq}{ext}").exists()]
        if found:
            raise OutputError(
                f"--out {root}: sequence {seq} there was not written by sct-core synth ({found[0]} exists); "
                "synth never replaces it: pick another --out or other --seqs"
            )


def kitti_calib() -> kitti.Calib:
    """KITTI's real tracking calibration (sequence 0000), the rig the generator simulates."""
    return kitti.Calib(
        P={k: np.asarray(v).reshape(3, 4) for k, v in KITTI_P.items()},
        R_rect=np.asarray(KITTI_R_RECT).reshape(3, 3),
        Tr_velo_cam=np.asarray(KITTI_TR_VELO_CAM).reshape(3, 4),
        Tr_imu_velo=np.asarray(KITTI_TR_IMU_VELO).reshape(3, 4),
    )


# ---------------------------------------------------------------------------------------------------- workers
_WORKER: dict[str, object] = {}


@contextlib.contextmanager
def _single_threaded_env() -> Iterator[None]:
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker(
    scene: Scene, root: str, n_az: int, single_thread: bool = False, record: tuple[str, dict] | None = None
) -> None:
    if single_thread:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a worker process: the main process handles Ctrl-C
        cv2.setNumThreads(1)
        die_with_parent()
    rig = Rig.kitti()
    _WORKER.update(
        scene=scene,
        root=Path(root),
        rig=rig,
        lidar=LidarLayout.hdl64(n_az),
        camera=CameraLayout.from_P2(rig.P2),
        record=record,
    )


def _partial_dir(root: Path, seq: str) -> Path:
    """Per-frame records of a sequence being generated (module docstring)."""
    return Path(root) / "training" / "synth" / ".partial" / seq


def _record_key(cfg: SynthConfig, seq: str) -> dict:
    """Everything a frame's files depend on: a record made with another key is not reused."""
    return {
        "format_version": FORMAT_VERSION,
        "seq": seq,
        "seed": cfg.seed,
        "n_frames": cfg.n_frames(seq),
        "azimuth_steps": cfg.azimuth_steps,
    }


def _write_record(folder: Path, key: dict, res: dict) -> None:
    atomic_write(folder / f"{res['frame']:06d}.json", lambda tmp: tmp.write_text(json.dumps({"key": key, **res})))


def _read_records(root: Path, seq: str, key: dict) -> dict[int, dict]:
    """Frame -> result of the frames an interrupted run finished with the same settings."""
    split = Path(root) / "training"
    found: dict[int, dict] = {}
    for path in sorted(_partial_dir(root, seq).glob("[0-9]*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        frame = rec.get("frame")
        if rec.pop("key", None) != key or not isinstance(frame, int) or not 0 <= frame < key["n_frames"]:
            continue
        if not (split / "velodyne" / seq / f"{frame:06d}.bin").is_file():
            continue  # its files were removed since: render it again
        found[frame] = rec
    return found


def _frame_job(frame: int) -> dict:
    scene: Scene = _WORKER["scene"]  # type: ignore[assignment]
    root: Path = _WORKER["root"]  # type: ignore[assignment]
    rig: Rig = _WORKER["rig"]  # type: ignore[assignment]
    camera: CameraLayout = _WORKER["camera"]  # type: ignore[assignment]
    rng = np.random.default_rng([scene.seed, int(scene.seq), frame, 11])
    t0 = time.perf_counter()
    fr = render_frame(scene, frame, rig, _WORKER["lidar"], camera, rng)  # type: ignore[arg-type]
    name = f"{frame:06d}"
    split = root / "training"
    kitti.write_velodyne(split / "velodyne" / scene.seq / f"{name}.bin", fr.points_velo)
    img_path = split / "image_02" / scene.seq / f"{name}.png"
    img_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(img_path), cv2.cvtColor(fr.image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {img_path}")
    write_depth_png(split / "depth_02" / scene.seq / f"{name}.png", fr.depth)
    if frame + 1 < scene.n_frames:
        write_flow_png(split / "flow_02" / scene.seq / f"{name}.png", fr.flow, fr.flow_valid)
    rows = frame_labels(scene, frame, rig, camera, fr.owner, fr.T_w_cam)
    res = {
        "frame": frame,
        "rows": rows,
        "n_points": int(fr.points_velo.shape[0]),
        "seconds": time.perf_counter() - t0,
    }
    if _WORKER.get("record") is not None:  # after all the frame's files: the record says they are complete
        folder, key = _WORKER["record"]  # type: ignore[misc]
        _write_record(Path(folder), key, res)
    return res


def frame_labels(
    scene: Scene, frame: int, rig: Rig, camera: CameraLayout, owner: np.ndarray, T_w_cam: np.ndarray
) -> list[dict]:
    """KITTI label_02 rows of one frame, as annotators would write them.

    Objects in view get their 3D box in the rectified camera frame, the 2D box of its projected corners clipped to
    the image, a truncation level (0: < 5 % of the projected box outside the image, 1: < 50 %, 2: more) and an
    occlusion level from the fraction of the object's own silhouette hidden by nearer surfaces (0: < 20 %,
    1: < 60 %, 2: more). Objects that are far (> 60 m), tiny (2D box under 20 px tall) or mostly hidden (under
    10 % or 40 pixels visible) become DontCare regions; objects with no visible pixel are not labelled at all.
    """
    T_cam_w = np.linalg.inv(T_w_cam)
    counts = np.bincount(owner[owner >= 0].ravel(), minlength=len(scene.agents))
    prims = scene.agent_primitives(frame).arrays()
    rows: list[dict] = []
    for agent in scene.agents:
        visible = int(counts[agent.id])
        if visible == 0:
            continue
        T = scene.agent_pose_world(agent, frame)
        bottom_cam = T_cam_w[:3, :3] @ T[:3, 3] + T_cam_w[:3, 3]
        heading_cam = T_cam_w[:3, :3] @ T[:3, 0]
        ry = float(np.arctan2(-heading_cam[2], heading_cam[0]))
        l, w, h = (float(v) for v in agent.dims)
        box = np.array([[*bottom_cam, h, w, l, ry]])
        bbox, valid = boxes_cam_to_image(box, camera.P2, (IMAGE_W, IMAGE_H))
        if not valid[0]:
            continue
        corners = box_corners_cam(box)[0]
        uvw = corners @ camera.P2[:, :3].T + camera.P2[:, 3]
        if np.all(uvw[:, 2] > 0.1):
            uv = uvw[:, :2] / uvw[:, 2:3]
            full = (uv[:, 0].max() - uv[:, 0].min()) * (uv[:, 1].max() - uv[:, 1].min())
            clipped = (bbox[0, 2] - bbox[0, 0]) * (bbox[0, 3] - bbox[0, 1])
            trunc = 1.0 - clipped / max(full, 1e-9)
        else:
            trunc = 1.0
        silhouette = _silhouette_pixels(prims, agent.id, camera, T_w_cam, bbox[0])
        vis_frac = min(1.0, visible / max(silhouette, 1))
        box_h = float(bbox[0, 3] - bbox[0, 1])
        dontcare = bottom_cam[2] > 60.0 or box_h < 20.0 or vis_frac < 0.1 or visible < 40
        rows.append(
            {
                "agent": agent.id,
                "type": "DontCare" if dontcare else agent.type,
                "truncated": -1 if dontcare else int(0 if trunc < 0.05 else 1 if trunc < 0.5 else 2),
                "occluded": -1 if dontcare else int(0 if vis_frac > 0.8 else 1 if vis_frac > 0.4 else 2),
                "bbox": [float(v) for v in bbox[0]],
                "box_cam": [float(v) for v in box[0]],
            }
        )
    return rows


def _silhouette_pixels(
    prims: PrimitiveArrays, agent_id: int, camera: CameraLayout, T_w_cam: np.ndarray, bbox: np.ndarray
) -> int:
    """Pixels the object would cover with nothing in front of it (its parts alone, inside its 2D box)."""
    mine = prims.owner == agent_id
    if not np.any(mine):
        return 0
    sub = PrimitiveArrays(
        kind=prims.kind[mine],
        centre=prims.centre[mine],
        half=prims.half[mine],
        yaw=prims.yaw[mine],
        material=prims.material[mine],
        owner=prims.owner[mine],
    )
    u0, v0, u1, v1 = (int(round(x)) for x in bbox)
    rows = np.arange(max(v0 - 1, 0), min(v1 + 2, IMAGE_H))
    cols = np.arange(max(u0 - 1, 0), min(u1 + 2, IMAGE_W))
    idx = (rows[:, None] * IMAGE_W + cols[None, :]).ravel()
    dirs_w = camera.dirs_cam[idx] @ T_w_cam[:3, :3].T
    origin = T_w_cam[:3, :3] @ camera.origin_cam + T_w_cam[:3, 3]
    hits = cast(origin, dirs_w, sub, None, lambda corners: None, 400.0)
    return int(np.count_nonzero(np.isfinite(hits.t)))


# ----------------------------------------------------------------------------------------------- sequences
def generate_sequence(
    root: Path, seq: str, cfg: SynthConfig, on_frame: Callable[[int], None] | None = None, resume: bool = True
) -> dict:
    """Generate one sequence under ``root`` (KITTI tracking layout). Returns its summary (also in the JSON).

    With ``resume``, frames an interrupted call finished (module docstring) are not rendered again; ``on_frame``
    is called for the frames rendered now.
    """
    root = Path(root)
    seq_index = int(seq)
    n_frames = cfg.n_frames(seq)
    t_start = time.perf_counter()
    scene = make_scene(seq, seq_index, n_frames, cfg.seed)
    rig = Rig.kitti()
    split = root / "training"
    partial = _partial_dir(root, seq)
    if not resume:
        shutil.rmtree(partial, ignore_errors=True)
    # Before any file of the sequence: the mark that it is the generator's, which a rerun may redo (check_target).
    partial.mkdir(parents=True, exist_ok=True)
    calib = kitti_calib()
    kitti.write_calib(split / "calib" / f"{seq}.txt", calib, style="tracking")
    T_w_imu = rig.T_w_imu(scene.ego_ground)
    kitti.write_oxts(split / "oxts" / f"{seq}.txt", kitti.poses_to_oxts(T_w_imu))

    key = _record_key(cfg, seq)
    done = _read_records(root, seq, key)
    results: list[dict] = list(done.values())
    todo = [f for f in range(n_frames) if f not in done]
    record = (str(partial), key)
    workers = cfg.workers or (os.cpu_count() or 1)
    workers = max(1, min(workers, len(todo)))
    if workers == 1:
        _init_worker(scene, str(root), cfg.azimuth_steps, record=record)
        for f in todo:
            results.append(_frame_job(f))
            if on_frame:
                on_frame(f)
    elif todo:
        # Each worker renders whole frames: one BLAS/OpenCV thread per process, or the workers fight for the cores.
        # Spawned (not forked) workers read the thread limits from the environment when numpy loads.
        with _single_threaded_env(), sigint_ignored():
            pool = ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(scene, str(root), cfg.azimuth_steps, True, record),
            )
            # One frame per worker in flight (not pool.map, which queues more): on Ctrl-C the running frames finish
            # and keep their records, and no queued one delays the exit. The first submits start the workers, with
            # Ctrl-C ignored.
            queue = iter(todo)
            running = {pool.submit(_frame_job, f) for f in itertools.islice(queue, workers)}
        try:
            while running:
                finished, running = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                for job in finished:
                    res = job.result()
                    results.append(res)
                    if on_frame:
                        on_frame(res["frame"])
                    if (f := next(queue, None)) is not None:
                        running.add(pool.submit(_frame_job, f))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)

    # Track ids are numbered by first appearance, as in KITTI's label_02.
    track_of: dict[int, int] = {}
    label_rows = []
    for res in sorted(results, key=lambda r: r["frame"]):
        for row in res["rows"]:
            if row["type"] != "DontCare" and row["agent"] not in track_of:
                track_of[row["agent"]] = len(track_of)
            label_rows.append((res["frame"], row))
    _write_label_file(split / "label_02" / f"{seq}.txt", label_rows, track_of)

    T0_inv = np.linalg.inv(T_w_imu[0])
    agents_meta = []
    for agent in scene.agents:
        centres = np.stack([(T0_inv @ scene.agent_pose_world(agent, f))[:3, 3] for f in range(n_frames)])
        agents_meta.append(
            {
                "id": agent.id,
                "track_id": track_of.get(agent.id, -1),
                "type": agent.type,
                "parked": agent.parked,
                "dims_lwh": [round(float(v), 4) for v in agent.dims],
                "centre_bottom_world": np.round(centres, 4).tolist(),
                "speed_mps": np.round(agent.speed_mps(), 4).tolist(),
            }
        )
    summary = {
        "format_version": FORMAT_VERSION,
        "seq": seq,
        "n_frames": n_frames,
        "config": asdict(cfg),
        "world": "IMU frame of frame 0 (the KITTI devkit's pose origin)",
        "T_w_imu": np.round(np.einsum("ij,tjk->tik", T0_inv, T_w_imu)[:, :3, :], 7).reshape(n_frames, 12).tolist(),
        "ego_speed_mps": np.round(scene.ego_speed_mps, 4).tolist(),
        "agents": agents_meta,
        "points_per_frame_mean": float(np.mean([r["n_points"] for r in results])),
        "seconds_per_frame_mean": float(np.mean([r["seconds"] for r in results])),
        "seconds_total": time.perf_counter() - t_start,
    }
    atomic_write(split / "synth" / f"{seq}.json", lambda tmp: tmp.write_text(json.dumps(summary)))
    shutil.rmtree(partial, ignore_errors=True)  # the sequence is complete: its records are in the files now
    return summary


def _write_label_file(path: Path, rows: list[tuple[int, dict]], track_of: dict[int, int]) -> None:
    n = len(rows)
    frame = np.array([f for f, _ in rows], dtype=np.int64)
    types = np.array([r["type"] for _, r in rows], dtype="<U16")
    dc = types == "DontCare"
    boxes = np.array([r["box_cam"] for _, r in rows], dtype=np.float64).reshape(n, 7)
    labels = kitti.Labels.from_boxes_cam(
        frame,
        boxes,
        types,
        track_id=np.array([-1 if r["type"] == "DontCare" else track_of[r["agent"]] for _, r in rows], dtype=np.int64),
        bbox=np.array([r["bbox"] for _, r in rows], dtype=np.float64).reshape(n, 4),
        truncated=np.array([r["truncated"] for _, r in rows], dtype=np.float64),
        occluded=np.array([r["occluded"] for _, r in rows], dtype=np.int64),
    )
    # DontCare rows carry only their 2D region, with KITTI's placeholder values.
    alpha = np.where(dc, -10.0, labels.alpha)
    dims = np.where(dc[:, None], -1.0, labels.dims_hwl)
    loc = np.where(dc[:, None], -1000.0, labels.loc_cam)
    rot = np.where(dc, -10.0, labels.rot_y)
    labels = kitti.Labels(
        frame=labels.frame,
        track_id=labels.track_id,
        type=labels.type,
        truncated=labels.truncated,
        occluded=labels.occluded,
        alpha=alpha,
        bbox=labels.bbox,
        dims_hwl=dims,
        loc_cam=loc,
        rot_y=rot,
        score=labels.score,
    )
    kitti.write_labels(path, labels)


def generate(
    root: Path,
    seqs: Iterable[str],
    cfg: SynthConfig = SynthConfig(),
    progress: bool = True,
    force: bool = False,
) -> list[str]:
    """Generate the sequences that are not complete yet; returns the ones generated.

    ``root`` is checked first (:func:`check_target`): the generator never writes over data it did not make.
    Ctrl-C keeps the finished sequences and the finished frames of the current one (the next call continues
    there) and raises KeyboardInterrupt with a one-line message saying so.
    """
    from tqdm import tqdm

    root = Path(root)
    seqs = list(seqs)
    check_target(root, seqs)
    todo = [s for s in seqs if force or not is_complete(root, s)]
    if not todo:
        return []
    total = sum(cfg.n_frames(s) for s in todo)
    resumed = 0 if force else sum(len(_read_records(root, s, _record_key(cfg, s))) for s in todo)
    finished: list[str] = []
    seq = todo[0]
    try:
        with tqdm(
            total=total, initial=resumed, desc="synthesising KITTI sequences", unit="frame", disable=not progress
        ) as bar:
            for seq in todo:
                bar.set_postfix_str(seq)
                _partial_dir(root, seq).mkdir(parents=True, exist_ok=True)  # marks it the generator's (check_target)
                (root / "training" / "synth" / f"{seq}.json").unlink(missing_ok=True)
                generate_sequence(root, seq, cfg, on_frame=lambda _f: bar.update(1), resume=not force)
                finished.append(seq)
    except INTERRUPTS as exc:
        if not is_interrupt(exc):
            raise
        kept = len(_read_records(root, seq, _record_key(cfg, seq)))
        names = f" ({', '.join(finished)})" if finished else ""
        raise KeyboardInterrupt(
            f"interrupted: {len(finished)} of {len(todo)} sequence(s) finished{names} in {root}, and {kept} of "
            f"{cfg.n_frames(seq)} frames of {seq} kept; run the same command again to continue"
        ) from None
    return todo
