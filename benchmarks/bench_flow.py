"""Benchmark of sct_core.flow.DisFlow on 1242 x 375 images, per preset; and the KITTI flow PNG I/O.

Uses the real tracking images ``kitti_samples/tracking/training/image_02/0001/000010.png`` and ``000015.png``
when present, else a textured synthetic pair. Also reports each preset's accuracy on a synthetic pair shifted
by a known (3.0, -2.0) px. Times the flow computation (the provider's two grey images are cached).

    .venv/bin/python benchmarks/bench_flow.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
from _common import KITTI_SAMPLES, emit, emit_machine, timeit

from sct_core.flow import DIS_PRESETS, DisFlow, flow_endpoint_error, read_flow_png, write_flow_png

W, H = 1242, 375


def textured_pair(shift: tuple[float, float] = (3.0, -2.0), seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.0)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    image0 = cv2.cvtColor((texture * 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    warp = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
    image1 = cv2.warpAffine(image0, warp, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return image0, image1


def real_pair() -> tuple[list[np.ndarray], str]:
    folder = KITTI_SAMPLES / "tracking" / "training" / "image_02" / "0001"
    paths = [folder / "000010.png", folder / "000015.png"]
    if all(p.is_file() for p in paths):
        return [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths], "KITTI tracking 0001 10->15"
    return list(textured_pair()), "synthetic textured pair (KITTI samples absent)"


def main() -> None:
    emit_machine()
    images, source = real_pair()
    shifted = list(textured_pair())
    truth = np.broadcast_to(np.float32([3.0, -2.0]), (H, W, 2))
    base = {"bench": "flow", "image_size": [W, H], "source": source}
    summary = []
    for preset in DIS_PRESETS:
        provider = DisFlow(images.__getitem__, preset)
        stats = timeit(lambda provider=provider: provider.flow(0), 10, warmup=2)
        flow, _ = DisFlow(shifted.__getitem__, preset).flow(0)
        interior = np.zeros((H, W), bool)
        interior[20:-20, 20:-20] = True
        accuracy = flow_endpoint_error(flow, truth, interior)
        emit({**base, "case": f"DisFlow:{preset}", **stats, "shift_epe_median_px": round(accuracy["epe_median"], 4)})
        summary.append(f"{preset} {stats['median_ms']:.1f} ms (EPE {accuracy['epe_median']:.3f} px)")

    flow, _ = DisFlow(images.__getitem__, "medium").flow(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "000000.png"
        write_stats = timeit(lambda: write_flow_png(path, flow), 10)
        read_stats = timeit(lambda: read_flow_png(path), 20)
    emit({**base, "case": "write_flow_png", **write_stats})
    emit({**base, "case": "read_flow_png", **read_stats})
    print(
        f"DisFlow on {W}x{H} [{source}], median: {', '.join(summary)}; flow PNG write "
        f"{write_stats['median_ms']:.1f} ms, read {read_stats['median_ms']:.1f} ms"
    )


if __name__ == "__main__":
    main()
