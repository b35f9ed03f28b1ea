"""Tests of sct_core.model: shapes, initialisation semantics, sizes, gradients, a tiny overfit, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sct_core.bev import BevConfig, pillar_centres
from sct_core.loss import gather_pixels, sct_loss
from sct_core.model import (
    CHANNELS,
    DENSE_GROUPS,
    PAPER_ANCHORS_LWH,
    ModelConfig,
    SCTNet,
    StemPool,
    boxes_velo_from,
    decode,
)

SMALL_BEV = BevConfig(size=(256, 256))  # same volume, coarser pillars: (64, 64) outputs


def tiny(seed: int = 0) -> SCTNet:
    torch.manual_seed(seed)
    return SCTNet(ModelConfig.tiny())


def test_output_shape_paper_grid() -> None:
    model = tiny().eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 608, 608))
    assert out.shape == (2, 8, 152, 152)
    assert out.dtype == torch.float32


@pytest.mark.parametrize("train", [True, False])
def test_train_and_eval_shapes(train: bool) -> None:
    model = tiny().train(train)
    out = model(torch.rand(2, 3, 256, 256))
    assert out.shape == (2, 8, 64, 64)
    assert torch.isfinite(out).all()


def test_bad_input_raises() -> None:
    model = tiny()
    with pytest.raises(ValueError):
        model(torch.rand(1, 4, 64, 64))
    with pytest.raises(ValueError):
        model(torch.rand(3, 64, 64))
    with pytest.raises(ValueError):
        model(torch.rand(1, 3, 60, 64))


def test_anchors_converted_from_camera_axes() -> None:
    # paper: (a_x, a_y, a_z) = (width, height, length) on camera axes; here (l, w, h)
    paper_cam = [(0.45, 1.70, 0.27), (0.54, 1.90, 1.75), (1.88, 1.63, 4.58)]
    assert ModelConfig().anchor_dims_lwh == PAPER_ANCHORS_LWH
    assert [(a[2], a[0], a[1]) for a in paper_cam] == list(PAPER_ANCHORS_LWH)
    ref = ModelConfig().reference_dims_lwh
    for k in range(3):
        assert ref[k] == pytest.approx(math.prod(a[k] for a in PAPER_ANCHORS_LWH) ** (1 / 3))


def test_decode_at_initialisation() -> None:
    cfg = ModelConfig.tiny()
    model = tiny().eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 256, 256))
    dec = decode(out, cfg, SMALL_BEV)
    centres = torch.from_numpy(pillar_centres(SMALL_BEV))  # (64, 64, 3)
    assert dec["centre_velo"].shape == (2, 64, 64, 3)
    assert torch.equal(dec["centre_velo"], centres.expand(2, -1, -1, -1))  # offset exactly 0
    assert torch.equal(dec["offset"], torch.zeros(2, 64, 64, 3))
    ref = torch.tensor(cfg.reference_dims_lwh, dtype=torch.float32)
    assert (dec["dims_lwh"] > 0).all()
    assert torch.equal(dec["dims_lwh"], ref.expand(2, 64, 64, 3))
    assert torch.allclose(dec["kappa"], torch.full((2, 64, 64), cfg.init_kappa), rtol=0, atol=1e-7)
    assert dec["yaw"].abs().max() < 0.5  # small random init


def test_offsets_stay_within_their_bound() -> None:
    cfg = ModelConfig.tiny()
    out = torch.zeros(1, 8, 64, 64)
    out[0, 0:3] = 1e4
    dec = decode(out, cfg, SMALL_BEV)
    assert float(dec["offset"].abs().max()) <= cfg.max_offset_m


def test_decode_known_values_and_boxes_velo() -> None:
    cfg = ModelConfig.tiny()
    out = torch.zeros(1, 8, 64, 64)
    out[0, 0:3, 5, 7] = torch.tensor([0.5, -1.0, 0.25])
    out[0, 3:6, 5, 7] = torch.tensor([math.log(2.0), 0.0, -math.log(2.0)])
    out[0, 6, 5, 7] = 3.0 * math.pi / 2  # wraps to -pi/2 in boxes_velo
    out[0, 7, 5, 7] = 0.0
    dec = decode(out, cfg, SMALL_BEV)
    m = cfg.max_offset_m  # the offset is bounded: m * tanh(raw / m)
    centre = pillar_centres(SMALL_BEV)[5, 7] + m * np.tanh(np.array([0.5, -1.0, 0.25], np.float32) / m)
    ref = cfg.reference_dims_lwh
    assert dec["centre_velo"][0, 5, 7].numpy() == pytest.approx(centre, abs=1e-6)
    assert dec["dims_lwh"][0, 5, 7].tolist() == pytest.approx([2 * ref[0], ref[1], ref[2] / 2], rel=1e-6)
    assert dec["kappa"][0, 5, 7].item() == pytest.approx(0.5)
    assert dec["yaw"][0, 5, 7].item() == pytest.approx(3 * math.pi / 2)
    boxes = boxes_velo_from(dec)
    assert boxes.shape == (1, 64, 64, 7)
    assert boxes[0, 5, 7, :3].numpy() == pytest.approx(centre, abs=1e-6)
    assert boxes[0, 5, 7, 6].item() == pytest.approx(-math.pi / 2, abs=1e-6)
    assert ((boxes[..., 6] >= -math.pi) & (boxes[..., 6] < math.pi)).all()


def test_decode_dims_stay_positive_and_finite() -> None:
    out = torch.zeros(1, 8, 64, 64)
    out[0, 3:6] = -1e4
    out[0, 3:6, 0, 0] = 1e4
    dims = decode(out, ModelConfig.tiny(), SMALL_BEV)["dims_lwh"]
    assert (dims > 0).all() and torch.isfinite(dims).all()


def test_decode_rejects_grid_mismatch() -> None:
    with pytest.raises(ValueError):
        decode(torch.zeros(1, 8, 64, 64))  # default grid is 152 x 152
    with pytest.raises(ValueError):
        decode(torch.zeros(1, 7, 64, 64), bev_cfg=SMALL_BEV)


def test_config_validation_and_presets() -> None:
    assert ModelConfig.kitti() == ModelConfig()
    assert ModelConfig.tiny().width == 16
    with pytest.raises(ValueError):
        ModelConfig(init_kappa=0.0)
    with pytest.raises(ValueError):
        ModelConfig(out_channels=7)
    with pytest.raises(ValueError):
        ModelConfig(anchor_dims_lwh=((1.0, -1.0, 1.0),))
    assert ModelConfig().kappa_bias == pytest.approx(-math.log(99.0))


def test_parameter_counts() -> None:
    kitti = SCTNet(ModelConfig.kitti()).num_parameters()
    small = SCTNet(ModelConfig.tiny()).num_parameters()
    assert 11_000_000 < kitti < 14_000_000  # ResNet-18 trunk is 11.18 M without its classifier
    assert small < 1_500_000


def test_gradient_reaches_first_conv_and_heads() -> None:
    model = tiny().train()
    out = model(torch.rand(1, 3, 64, 64))
    (out - 1.0).square().mean().backward()  # offset, dims are 0 at init: pull them off
    first = model.encoder.stem[0].weight.grad
    assert first is not None and first.abs().sum() > 0
    for name in CHANNELS:
        grad = model.heads[name].out.weight.grad
        assert grad is not None and grad.abs().sum() > 0, name


@pytest.mark.parametrize("channels_last", [False, True])
def test_raw_at_is_the_output_at_those_pixels_with_its_gradient(channels_last: bool) -> None:
    """raw_at(p, pixels) equals forward's output there (border pixels read the zero padding as the convs do), and
    weighting it by a gradient that is zero elsewhere gives every parameter the dense backward's gradient."""
    torch.manual_seed(0)
    dense = SCTNet(ModelConfig.tiny()).train()
    with torch.no_grad():  # non-zero last convs, so that every head passes gradient to the trunk
        for p in dense.parameters():
            p.add_(0.05 * torch.randn_like(p))
    sparse = SCTNet(ModelConfig.tiny()).train()
    sparse.load_state_dict(dense.state_dict())
    bev = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    if channels_last:
        sparse, bev = sparse.to(memory_format=torch.channels_last), bev.contiguous(memory_format=torch.channels_last)
    pick = torch.rand(2, 16, 16, generator=torch.Generator().manual_seed(2)) < 0.1
    pick[0, 0, 0] = pick[1, 15, 15] = pick[0, 0, 15] = pick[1, 15, 0] = True  # corners: padded taps
    b, r, c = torch.nonzero(pick, as_tuple=True)
    g = torch.randn(len(b), 8, generator=torch.Generator().manual_seed(3))
    grad_out = torch.zeros(2, 16, 16, 8)
    grad_out[b, r, c] = g

    out = dense(bev)  # (2, 8, 16, 16)
    (out.permute(0, 2, 3, 1) * grad_out).sum().backward()
    raw, p, p2 = sparse(bev, features=True)
    dense_channels = torch.cat([torch.arange(CHANNELS[n].start, CHANNELS[n].stop) for n in DENSE_GROUPS])
    assert not raw.requires_grad and torch.equal(raw[:, dense_channels], out.detach()[:, dense_channels])
    assert torch.isnan(raw).sum() == raw.numel() - raw[:, dense_channels].numel()  # the rest: complete_at's
    sparse.complete_at(raw, p2, b, r, c)
    want = out.detach().permute(0, 2, 3, 1)[b, r, c]
    if channels_last:  # the dense convs ran on another kernel than the patches' (NCHW)
        torch.testing.assert_close(raw.permute(0, 2, 3, 1)[b, r, c], want, rtol=1e-5, atol=1e-5)
    else:
        assert torch.equal(raw.permute(0, 2, 3, 1)[b, r, c], want)
    with torch.no_grad():  # the decoder's two fused convolutions are its groups run one by one
        groups = torch.cat([sparse.heads[name](p2) for name in CHANNELS], dim=1)
    torch.testing.assert_close(out.detach(), groups, rtol=1e-6, atol=1e-6)
    at = sparse.raw_at(p, b, r, c)  # (P, 8)
    torch.testing.assert_close(at, out.detach().permute(0, 2, 3, 1)[b, r, c], rtol=1e-5, atol=1e-5)
    (at * g).sum().backward()
    for (name, pd), ps in zip(dense.named_parameters(), sparse.parameters(), strict=True):
        scale = pd.grad.abs().max().item()
        assert scale > 0, name
        torch.testing.assert_close(ps.grad, pd.grad, rtol=0, atol=1e-5 * scale, msg=name)


@pytest.mark.parametrize("n_pixels", [1, 2, 60, 700])
def test_complete_at_gives_the_dense_decoder_s_sizes_and_yaws_to_the_bit(n_pixels: int) -> None:
    """The sizes and yaws complete_at computes from the pixels' patches are the dense decoder's bits there, border
    pixels (zero padding) and a single pixel included; the pixels not asked for stay NaN."""
    torch.manual_seed(0)
    net = SCTNet(ModelConfig.tiny()).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
        bev = torch.rand(2, 3, 608, 608, generator=torch.Generator().manual_seed(1))
        out = net(bev)  # (2, 8, 152, 152)
        raw, _, p2 = net(bev, features=True)
    g = torch.Generator().manual_seed(n_pixels)
    b, r, c = (torch.randint(0, n, (n_pixels,), generator=g) for n in (2, 152, 152))
    r[0], c[0] = 0, 151  # a corner: two padded sides
    got = net.complete_at(raw, p2, b, r, c)
    assert got is raw and torch.equal(raw[b, :, r, c], out[b, :, r, c])
    asked = torch.zeros(2, 152, 152, dtype=torch.bool)
    asked[b, r, c] = True
    assert torch.isnan(raw.permute(0, 2, 3, 1)[~asked][:, 3:7]).all()


def test_stem_pool_is_max_pooling_to_the_bit() -> None:
    """The stem's pooling gives nn.MaxPool2d(3, 2, 1)'s values and input gradient bit for bit, ties included (the
    ReLU before it leaves many zeros in a window), on even and odd sizes."""
    for shape in ((2, 16, 40, 40), (1, 3, 33, 17)):
        x = torch.relu(torch.randn(shape, generator=torch.Generator().manual_seed(0))).round(decimals=1)
        a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
        ya, yb = StemPool()(a), torch.nn.MaxPool2d(3, 2, 1)(b)
        assert ya.is_contiguous() and torch.equal(ya, yb)
        g = torch.randn(ya.shape, generator=torch.Generator().manual_seed(1))
        ya.backward(g)
        yb.backward(g)
        assert torch.equal(a.grad, b.grad)
        assert (a.grad != 0).sum() > 0


def test_deterministic_with_seed() -> None:
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    a, b = tiny(3).eval(), tiny(3).eval()
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    with torch.no_grad():
        assert torch.equal(a(x), b(x))
    assert not torch.equal(next(tiny(4).encoder.parameters()), next(a.encoder.parameters()))


def test_tiny_model_overfits_one_target() -> None:
    """30 Adam steps on one frame and one fixed pseudo-GT drive the SCT loss down by more than 5x."""
    bev_cfg = BevConfig(size=(128, 128))  # (32, 32) outputs
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    model = SCTNet(cfg).train()
    gen = torch.Generator().manual_seed(0)
    bev = torch.rand(1, 3, 128, 128, generator=gen)
    p = 16
    rows = torch.randint(0, 32, (p,), generator=gen)
    cols = torch.randint(0, 32, (p,), generator=gen)
    batch = torch.zeros(p, dtype=torch.long)
    positive = torch.arange(p) < p // 2
    centres = torch.from_numpy(pillar_centres(bev_cfg))[rows, cols]
    anchors = torch.tensor(PAPER_ANCHORS_LWH)[torch.randint(0, 3, (p,), generator=gen)]
    target = {
        "centre": centres + torch.rand(p, 3, generator=gen) - 0.5,
        "dims": anchors,
        "yaw": torch.rand(p, generator=gen) - 0.5,
        "kappa": positive.float() * 0.8,
    }
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        out = model(bev)
        pred = gather_pixels(out, decode(out, cfg, bev_cfg), batch, rows, cols)
        loss, _ = sct_loss(pred, target, positive)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, losses


def test_autocast_bf16_forward_decode_loss() -> None:
    """Mixed precision (CPU bf16 here; CUDA bf16 / fp16 in training): the raw output is low precision, decoding
    and the loss are float32, and the backward pass is finite."""
    cfg = ModelConfig.tiny()
    bev_cfg = BevConfig(size=(64, 64))
    model = tiny().train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(2, 3, 64, 64))
        dec = decode(out, cfg, bev_cfg)
        idx = torch.tensor([0, 1, 1])
        pred = gather_pixels(out, dec, idx, idx, idx)
        target = {k: v.detach() + 0.1 for k, v in pred.items() if k != "raw"}
        loss, _ = sct_loss(pred, target, torch.tensor([True, False, True]))
    assert out.dtype == torch.bfloat16
    assert dec["centre_velo"].dtype == torch.float32 and loss.dtype == torch.float32
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
