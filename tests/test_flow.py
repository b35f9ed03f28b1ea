"""Tests of sct_core.flow: KITTI flow PNGs and other files, the providers, the spec dispatch, the metric."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from sct_core.flow import (
    DIS_PRESETS,
    DisFlow,
    ExactFlow,
    FileFlow,
    FlowProvider,
    flow_endpoint_error,
    make_flow_provider,
    read_flow_file,
    read_flow_png,
    write_flow_png,
)

KITTI_IMAGES = Path(__file__).resolve().parents[2] / "shared/data/kitti_samples/tracking/training/image_02/0001"


def _random_flow(shape=(31, 47), scale=200.0, seed=0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    flow = rng.uniform(-scale, scale, (*shape, 2)).astype(np.float32)
    valid = rng.random(shape) < 0.8
    return flow, valid


def _textured_pair(shift=(3.0, -2.0), size=(375, 1242), seed=0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random texture (RGB uint8) and the same texture moved by ``shift = (du, dv)`` pixels."""
    rng = np.random.default_rng(seed)
    noise = rng.random((size[0], size[1])).astype(np.float32)
    texture = cv2.GaussianBlur(noise, (0, 0), 2.0)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    image0 = cv2.cvtColor((texture * 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    warp = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
    image1 = cv2.warpAffine(image0, warp, (size[1], size[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return image0, image1


# ------------------------------------------------------------------------------------------------- files


def test_flow_png_round_trip_with_negative_values_and_mask(tmp_path):
    flow, valid = _random_flow()
    path = tmp_path / "a" / "000003.png"
    write_flow_png(path, flow, valid)
    back, back_valid = read_flow_png(path)
    assert back.shape == flow.shape and back.dtype == np.float32 and back_valid.dtype == bool
    np.testing.assert_array_equal(back_valid, valid)
    assert np.abs(back[valid] - flow[valid]).max() <= 1 / 128 + 1e-6  # rounded to 1/64 px
    assert (back[valid] < 0).any()
    np.testing.assert_array_equal(back[~valid], 0.0)


def test_flow_png_channels_are_in_kitti_rgb_order(tmp_path):
    flow = np.zeros((2, 3, 2), np.float32)
    flow[0, 0] = [1.0, -0.5]
    write_flow_png(tmp_path / "f.png", flow)
    bgr = cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED)
    assert bgr.dtype == np.uint16 and bgr.shape == (2, 3, 3)
    assert bgr[0, 0].tolist() == [1, 2**15 - 32, 2**15 + 64]  # B = valid, G = v, R = u (BGR in memory)
    # a file written by someone else in KITTI's encoding: R = u, G = v, B = valid
    bgr = np.zeros((1, 2, 3), np.uint16)
    bgr[0, 0] = [1, 2**15 + 640, 2**15 - 128]
    bgr[0, 1] = [0, 2**15 + 640, 2**15 - 128]
    cv2.imwrite(str(tmp_path / "k.png"), bgr)
    flow, valid = read_flow_png(tmp_path / "k.png")
    np.testing.assert_allclose(flow[0, 0], [-2.0, 10.0])
    assert valid.tolist() == [[True, False]]
    np.testing.assert_array_equal(flow[0, 1], 0.0)


def test_flow_png_invalid_nonfinite_and_out_of_range(tmp_path):
    flow = np.array([[[1.0, 2.0], [np.nan, 0.0], [600.0, 0.0], [-512.0, 511.98]]], np.float32)
    write_flow_png(tmp_path / "f.png", flow)  # valid=None: valid where finite and representable
    back, valid = read_flow_png(tmp_path / "f.png")
    assert valid.tolist() == [[True, False, False, True]]
    np.testing.assert_allclose(back[0, 3], [-512.0, 511.984375])
    with pytest.raises(ValueError, match="H, W, 2"):
        write_flow_png(tmp_path / "g.png", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="valid"):
        write_flow_png(tmp_path / "g.png", np.zeros((4, 4, 2)), np.ones((3, 4), bool))


def test_flow_png_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_flow_png(tmp_path / "missing.png")
    cv2.imwrite(str(tmp_path / "eight.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="eight.png.*16-bit"):
        read_flow_png(tmp_path / "eight.png")
    cv2.imwrite(str(tmp_path / "grey16.png"), np.zeros((4, 4), np.uint16))
    with pytest.raises(ValueError, match="grey16.png"):
        read_flow_png(tmp_path / "grey16.png")
    (tmp_path / "junk.png").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.png"):
        read_flow_png(tmp_path / "junk.png")


def test_read_flow_file_dispatches_on_suffix(tmp_path):
    flow, valid = _random_flow(seed=1)
    write_flow_png(tmp_path / "a.png", flow, valid)
    np.testing.assert_array_equal(read_flow_file(tmp_path / "a.png")[1], valid)

    npy = flow.astype(np.float64)
    npy[0, 0, 1] = np.nan
    np.save(tmp_path / "b.npy", npy)
    got, got_valid = read_flow_file(tmp_path / "b.npy")
    assert got.dtype == np.float32 and got_valid.sum() == got_valid.size - 1 and not got_valid[0, 0]
    np.testing.assert_array_equal(got[0, 0], 0.0)
    np.testing.assert_allclose(got[1:], flow[1:])

    # Middlebury .flo: magic, width, height, then (H, W, 2) float32; components > 1e9 mean unknown
    flo = flow.copy()
    flo[2, 3] = [1e10, 0.0]
    h, w = flow.shape[:2]
    header = np.array([202021.25], np.float32).tobytes() + np.array([w, h], np.int32).tobytes()
    (tmp_path / "c.flo").write_bytes(header + flo.tobytes())
    got, got_valid = read_flow_file(tmp_path / "c.flo")
    np.testing.assert_array_equal(got[0], flow[0])
    assert not got_valid[2, 3] and got_valid.sum() == got_valid.size - 1
    (tmp_path / "bad.flo").write_bytes(header + flo.tobytes()[:-8])
    with pytest.raises(ValueError, match="bad.flo"):
        read_flow_file(tmp_path / "bad.flo")

    np.save(tmp_path / "chw.npy", np.zeros((2, 8, 9), np.float32))
    with pytest.raises(ValueError, match=r"chw.npy.*transpose"):
        read_flow_file(tmp_path / "chw.npy")
    with pytest.raises(ValueError, match="unknown flow file type"):
        read_flow_file(tmp_path / "d.txt")
    with pytest.raises(FileNotFoundError, match="e.npy"):
        read_flow_file(tmp_path / "e.npy")


# --------------------------------------------------------------------------------------------- providers


def _write_generator_flow(root: Path, n: int = 2) -> Path:
    flow_dir = root / "training" / "flow_02" / "0000"
    for t in range(n):
        flow, valid = _random_flow(seed=t)
        write_flow_png(flow_dir / f"{t:06d}.png", flow, valid)
    return flow_dir


def test_exact_flow_reads_the_generator_layout(tmp_path):
    flow_dir = _write_generator_flow(tmp_path)
    provider = ExactFlow(flow_dir)
    assert isinstance(provider, FlowProvider) and provider.name == "synthetic"
    flow, valid = provider.flow(1)
    expected, expected_valid = _random_flow(seed=1)
    np.testing.assert_array_equal(valid, expected_valid)
    assert np.abs(flow[valid] - expected[valid]).max() <= 1 / 128 + 1e-6
    with pytest.raises(FileNotFoundError, match=r"frame 2 -> 3.*000002.png"):
        provider.flow(2)
    with pytest.raises(FileNotFoundError, match="synthetic generator"):
        ExactFlow(tmp_path / "nowhere")


def test_file_flow_reads_npy_and_png_and_names_missing_frames(tmp_path):
    flow, valid = _random_flow(seed=3)
    np.save(tmp_path / "000000.npy", flow)
    write_flow_png(tmp_path / "000001.png", flow, valid)
    provider = FileFlow(tmp_path)
    assert isinstance(provider, FlowProvider) and str(tmp_path) in provider.name
    got, got_valid = provider.flow(0)
    np.testing.assert_array_equal(got, flow)
    assert got_valid.all()
    got, got_valid = provider.flow(1)
    np.testing.assert_array_equal(got_valid, valid)
    with pytest.raises(FileNotFoundError) as err:
        provider.flow(7)
    assert "frame 7" in str(err.value) and "000007.npy" in str(err.value) and str(tmp_path) in str(err.value)
    with pytest.raises(ValueError, match=">= 0"):
        provider.flow(-1)
    with pytest.raises(FileNotFoundError, match="flow directory"):
        FileFlow(tmp_path / "absent")


@pytest.mark.parametrize(("preset", "tolerance_px"), [("medium", 0.3), ("fast", 0.3), ("ultrafast", 0.3)])
def test_dis_flow_recovers_a_known_shift(preset, tolerance_px):
    image0, image1 = _textured_pair((3.0, -2.0))
    images = {5: image0, 6: image1}
    provider = DisFlow(images.__getitem__, preset)
    assert isinstance(provider, FlowProvider) and provider.name == f"dis:{preset}"
    flow, valid = provider.flow(5)
    assert flow.shape == (375, 1242, 2) and flow.dtype == np.float32 and valid.all()
    interior = flow[20:-20, 20:-20].reshape(-1, 2)
    error = np.linalg.norm(interior - [3.0, -2.0], axis=1)
    assert np.median(error) < tolerance_px
    metrics = flow_endpoint_error(flow, np.broadcast_to(np.float32([3.0, -2.0]), flow.shape), None)
    assert metrics["epe_median"] < tolerance_px


def test_dis_flow_loads_each_image_once_and_pickles():
    image0, image1 = _textured_pair((1.0, 0.0), size=(64, 96))
    calls = []

    def loader(t: int) -> np.ndarray:
        calls.append(t)
        return [image0, image1, image0][t]

    provider = DisFlow(loader, "ultrafast")
    provider.flow(0)
    provider.flow(1)
    assert calls == [0, 1, 2]
    clone = pickle.loads(pickle.dumps(DisFlow(np.zeros, "fast")))
    assert clone.name == "dis:fast"
    with pytest.raises(ValueError, match="preset"):
        DisFlow(loader, "slow")
    with pytest.raises(ValueError, match="uint8"):
        DisFlow(lambda t: np.zeros((8, 8, 3), np.float32)).flow(0)


def test_dis_flow_on_real_kitti_images():
    paths = [KITTI_IMAGES / f"{f}.png" for f in ("000010", "000015")]
    if not all(p.is_file() for p in paths):
        pytest.skip(f"real KITTI tracking images not found under {KITTI_IMAGES} (shared data absent)")
    images = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    flow, valid = DisFlow(lambda t: images[t], "medium").flow(0)
    assert flow.shape == (375, 1242, 2) and valid.all() and np.isfinite(flow).all()
    # frames 10 and 15 are half a second apart (measured median 52 px with "medium")
    magnitude = np.linalg.norm(flow, axis=2)
    assert 5.0 < np.median(magnitude) < 300.0


# ------------------------------------------------------------------------------------------------ dispatch


def test_make_flow_provider_dispatch(tmp_path):
    flow_dir = _write_generator_flow(tmp_path)

    def loader() -> np.ndarray:
        return np.zeros((16, 16, 3), np.uint8)

    exact = make_flow_provider("synthetic", flow_dir_exact=flow_dir, image_loader=None)
    assert isinstance(exact, ExactFlow) and exact.flow_dir == flow_dir
    dis = make_flow_provider("dis", flow_dir_exact=None, image_loader=lambda t: loader())
    assert isinstance(dis, DisFlow) and dis.preset == "medium"
    for preset in DIS_PRESETS:
        assert make_flow_provider(f"dis:{preset}", image_loader=lambda t: loader()).name == f"dis:{preset}"
    files = make_flow_provider(str(flow_dir))
    assert isinstance(files, FileFlow) and files.flow(0)[0].shape == (31, 47, 2)


def test_make_flow_provider_errors(tmp_path):
    with pytest.raises(ValueError, match="only the synthetic generator writes exact flow"):
        make_flow_provider("synthetic", flow_dir_exact=None)
    with pytest.raises(FileNotFoundError, match="only the synthetic generator writes exact flow"):
        make_flow_provider("synthetic", flow_dir_exact=tmp_path / "absent")
    with pytest.raises(ValueError, match="unknown DIS preset 'slow'"):
        make_flow_provider("dis:slow", image_loader=np.zeros)
    with pytest.raises(ValueError, match="image_loader"):
        make_flow_provider("dis:fast")
    for spec in ("raft", str(tmp_path / "absent"), ""):
        with pytest.raises(ValueError) as err:
            make_flow_provider(spec)
        message = str(err.value)
        assert "'synthetic'" in message and "'dis'" in message and "directory" in message


# -------------------------------------------------------------------------------------------------- metric


def test_flow_endpoint_error_known_values():
    gt = np.zeros((4, 5, 2))
    gt[..., 0] = 100.0
    pred = gt.copy()
    pred[:2, :, 0] += 3.0
    pred[:2, :, 1] += 4.0  # EPE 5 on half the pixels, but 5 % of |gt| = 5: not a KITTI outlier
    metrics = flow_endpoint_error(pred, gt)
    assert metrics["epe_mean"] == pytest.approx(2.5)
    assert metrics["frac_epe_gt_3px"] == pytest.approx(0.5)
    assert metrics["fl_all"] == pytest.approx(0.0)
    assert metrics["n_valid"] == 20
    pred[0, 0] = [100.0, 10.0]  # EPE 10 > 3 and > 5: an outlier
    valid = np.zeros((4, 5), bool)
    valid[0] = True
    metrics = flow_endpoint_error(pred, gt, valid)
    assert metrics["n_valid"] == 5 and metrics["epe_mean"] == pytest.approx((10 + 4 * 5) / 5)
    assert metrics["fl_all"] == pytest.approx(0.2) and metrics["frac_epe_gt_3px"] == pytest.approx(1.0)
    empty = flow_endpoint_error(pred, gt, np.zeros((4, 5), bool))
    assert empty["n_valid"] == 0 and np.isnan(empty["epe_mean"])
    with pytest.raises(ValueError):
        flow_endpoint_error(pred, gt[:3])
