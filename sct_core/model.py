"""The detector ``F``: BEV image ``I`` -> box image ``B~`` (paper ``../shared/paper/sct_paper.tex``, "Overview").

Architecture (the Overview's first footnote): an encoder-decoder with no pre-trained weights. The encoder is a
ResNet-18 (BasicBlock x [2, 2, 2, 2], BatchNorm, ReLU, Kaiming init) under a Feature Pyramid Network (lateral 1x1
convs, top-down nearest upsampling, a 3x3 smoothing conv) whose stride-4 level ``P2`` feeds a CenterNet-style
decoder: per output group a 3x3 conv -> ReLU -> 1x1 conv.

Inputs and outputs:

- ``bev``: (B, 3, H, W) float BEV image (channels height, intensity, density, each in [0, 1]; ``sct_core.bev``),
  ``H = W = 608`` for the paper's grid (any multiple of 32 works).
- ``SCTNet.forward`` -> (B, 8, H/4, W/4) **raw** outputs (152 x 152 for the paper's grid). The forward pass stops
  at the raw channels so that mixed precision and the losses stay simple; :func:`decode` turns them into boxes.

Channels of the raw output and their physical meaning (:func:`decode`, always computed in float32):

====== ============= ================================================================================
 chan   name          raw -> physical
====== ============= ================================================================================
 0-2    offset delta  ``delta = m tanh(raw / m)``, m = max_offset_m (metres, velo x, y, z) from the pillar centre
                      (``sct_core.bev.pillar_centres``): ``centre_velo = pillar_centre + delta``
 3-5    dims l, w, h  ``dims = exp(raw) * reference_dims_lwh`` (metres; always > 0)
 6      yaw           ``yaw = raw`` (rad, about velo +z; ``yaw = 0``: length along velo +x), not wrapped
 7      kappa         ``kappa = sigmoid(raw)``: confidence in [0, 1]
====== ============= ================================================================================

Initialisation makes the decoded boxes at the start of training exact and plausible: the last convs of the offset,
dims and kappa groups have zero weights, so ``delta = 0`` (every centre sits on its pillar centre, as the
Overview's centre-offset footnote wants), ``dims = reference_dims_lwh`` (the per-axis geometric mean of the anchors,
a mid-size box) and ``kappa = init_kappa`` (bias ``-log((1 - p) / p)``, CenterNet's focal-loss prior). Those last
convs get gradient from the first step (their input features are non-zero) and pass it to the trunk from the
second step on. The yaw group's last conv is drawn from N(0, 0.01^2) with zero bias (yaw ~ 0), so the trunk also
receives gradient at step 0.

Box layout of :func:`boxes_velo_from`: ``boxes_velo`` of ``docs/conventions.md`` (x, y, z, l, w, h, yaw), geometric
centre in the velo frame, yaw wrapped to [-pi, pi).

The module does no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sct_core.anchors import ANCHORS_CAM, model_lwh
from sct_core.bev import DEFAULT_BEV_CONFIG, BevConfig, pillar_centres, velo_to_bev_pixel
from sct_core.geometry import rot_z

__all__ = [
    "CHANNELS",
    "DIMS_LOG_CLAMP",
    "ModelConfig",
    "SCTNet",
    "boxes_velo_from",
    "decode",
    "mean_of_looks",
    "mirror_y_raw",
    "pillar_centres_tensor",
    "unturn_raw",
]

CHANNELS: dict[str, slice] = {
    "offset": slice(0, 3),
    "dims": slice(3, 6),
    "yaw": slice(6, 7),
    "kappa": slice(7, 8),
}
"""Channel slices of the raw (B, 8, h, w) output, one per decoder group, in output order."""

DENSE_GROUPS: tuple[str, ...] = ("offset", "kappa")
"""The decoder groups a training step needs at every pixel: the pseudo-GT reads every box centre and confidence; the
sizes and yaws are read at the few per cent of pixels the loss reads (:meth:`SCTNet.complete_at`), which halves
the dense decoder's work."""


def _channel_index(groups: tuple[str, ...], device: torch.device) -> Tensor:
    """(C,) the raw output's channels of ``groups``, in CHANNELS order."""
    return torch.tensor(
        [k for name, sl in CHANNELS.items() if name in groups for k in range(sl.start, sl.stop)], device=device
    )


DIMS_LOG_CLAMP = 8.0
"""``|raw dims|`` is clamped to this before ``exp`` (factor e^8 ~ 3000 either way): dims stay finite and > 0."""

PAPER_ANCHORS_LWH: tuple[tuple[float, float, float], ...] = model_lwh(ANCHORS_CAM)
"""The paper's three anchors (:mod:`sct_core.anchors`) as velo-frame (l, w, h) = (a_z, a_x, a_y) in metres."""


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of :class:`SCTNet` and the decoding of its output."""

    width: int = 64
    """Channels of the ResNet stem and stage 1; stages 1-4 have width, 2w, 4w, 8w (ResNet-18: 64/128/256/512)."""

    fpn_channels: int = 128
    """Channels of every FPN level (lateral 1x1 convs, top-down path and the 3x3 smoothing conv of P2)."""

    head_channels: int = 64
    """Hidden channels of each decoder group's 3x3 conv."""

    in_channels: int = 3
    """Channels of the BEV input (height, intensity, density)."""

    out_channels: int = 8
    """Channels of the raw output: offset (3), dims (3), yaw (1), kappa (1). Fixed by the paper."""

    stride: int = 4
    """Output stride ``s`` (the FPN level P2); must equal ``BevConfig.stride``."""

    init_kappa: float = 0.01
    """Confidence prior p at initialisation: the kappa bias is ``-log((1 - p) / p)`` (CenterNet / focal-loss init)."""

    max_offset_m: float = 4.0
    """Bound of the centre offset: ``delta = m * tanh(raw / m)``, the identity near 0. Only U+ pixels supervise the
    offset; unbounded, the others drifted tens of metres from their pillars within a few epochs, their crops then
    held no points and no new object could be discovered (docs/method.md). 4 m exceeds the largest anchor's radius."""

    anchor_dims_lwh: tuple[tuple[float, float, float], ...] = field(default=PAPER_ANCHORS_LWH)
    """Anchors as velo (l, w, h) in metres: pedestrian, cyclist, vehicle from the paper's Overview footnote. Their
    per-axis geometric mean is the reference size that ``exp(raw dims)`` multiplies."""

    def __post_init__(self) -> None:
        if self.out_channels != 8:
            raise ValueError(f"ModelConfig.out_channels must be 8 (offset 3, dims 3, yaw 1, kappa 1), got {self}")
        if self.stride != 4:
            raise ValueError(f"ModelConfig.stride must be 4 (the FPN level P2), got {self.stride}")
        if min(self.width, self.fpn_channels, self.head_channels, self.in_channels) <= 0:
            raise ValueError(f"ModelConfig channel counts must be positive, got {self}")
        if not 0.0 < self.init_kappa < 1.0:
            raise ValueError(f"ModelConfig.init_kappa must be in (0, 1), got {self.init_kappa}")
        if not self.anchor_dims_lwh or any(len(a) != 3 or min(a) <= 0 for a in self.anchor_dims_lwh):
            raise ValueError(f"ModelConfig.anchor_dims_lwh must be non-empty positive (l, w, h) triples, got {self}")

    @property
    def reference_dims_lwh(self) -> tuple[float, float, float]:
        """Per-axis geometric mean of the anchors (l, w, h): the decoded dims when the raw dims are 0."""
        l, w, h = np.exp(np.log(np.asarray(self.anchor_dims_lwh, np.float64)).mean(axis=0))
        return float(l), float(w), float(h)

    @property
    def kappa_bias(self) -> float:
        """Initial bias of the kappa logit: ``-log((1 - p) / p)`` with ``p = init_kappa``."""
        return -math.log((1.0 - self.init_kappa) / self.init_kappa)

    @classmethod
    def kitti(cls) -> ModelConfig:
        """The paper's model: ResNet-18 (width 64) + FPN 128 + head 64 (about 12 M parameters)."""
        return cls()

    @classmethod
    def tiny(cls) -> ModelConfig:
        """A CPU-sized model for tests and laptops: width 16, FPN 32, head 32 (under 1 M parameters)."""
        return cls(width=16, fpn_channels=32, head_channels=32)


# ----------------------------------------------------------------------------------------------------------------
# Encoder: ResNet-18


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 conv-BN, identity (or 1x1 conv-BN projection) shortcut, ReLU after the sum."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.conv1(x)))  # (B, C_out, H', W')
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class _StemPool(torch.autograd.Function):
    """3x3 / stride-2 / pad-1 max pooling whose forward runs on a channels-last copy of the input.

    PyTorch's CPU kernel for NCHW max pooling is about three times slower than its NHWC one at the stem's size
    (16 x 304 x 304 per frame: 14 ms against 5 ms for two frames, conversions included); both scan each window in
    the same order, so values and argmax indices (ties included) are the same bits. The backward is the NCHW kernel
    on those indices, as ``nn.MaxPool2d``'s own.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # noqa: ANN001 - autograd's context
        out, idx = F.max_pool2d(x.contiguous(memory_format=torch.channels_last), 3, 2, 1, return_indices=True)
        idx = idx.contiguous()
        ctx.save_for_backward(x, idx)
        return out.contiguous()

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # noqa: ANN001
        x, idx = ctx.saved_tensors
        return torch.ops.aten.max_pool2d_with_indices_backward(
            grad.contiguous(), x, [3, 3], [2, 2], [1, 1], [1, 1], False, idx
        )


class StemPool(nn.Module):
    """The stem's 3x3 / stride-2 max pooling (ResNet's), through :class:`_StemPool` on a CPU."""

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type != "cpu" or not x.is_contiguous():
            return F.max_pool2d(x, 3, 2, 1)
        return _StemPool.apply(x)


class ResNet18(nn.Module):
    """ResNet-18 trunk without the classifier; returns the four stage outputs C2..C5 (strides 4, 8, 16, 32)."""

    def __init__(self, in_channels: int, width: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 7, 2, 3, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            StemPool(),
        )
        chans = [width, 2 * width, 4 * width, 8 * width]
        self.stages = nn.ModuleList()
        c_in = width
        for k, c in enumerate(chans):
            stride = 1 if k == 0 else 2
            self.stages.append(nn.Sequential(BasicBlock(c_in, c, stride), BasicBlock(c, c, 1)))
            c_in = c
        self.channels = chans

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)  # (B, w, H/4, W/4)
        feats = []
        for stage in self.stages:
            x = stage(x)  # (B, w, H/4, W/4), (B, 2w, H/8, W/8), (B, 4w, H/16, W/16), (B, 8w, H/32, W/32)
            feats.append(x)
        return feats


# ----------------------------------------------------------------------------------------------------------------
# Neck: FPN down to P2


class FPN(nn.Module):
    """Feature Pyramid Network (Lin et al. 2017) reduced to what the decoder reads: the smoothed P2.

    Lateral 1x1 convs bring C2..C5 to ``channels``; the top-down path adds each level to the nearest-neighbour
    upsampling of the coarser one; a 3x3 conv smooths the result at stride 4. The smoothing convs of P3..P5 are
    left out: their outputs would be unused (and unused parameters upset DistributedDataParallel).
    """

    def __init__(self, in_channels: list[int], channels: int) -> None:
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.smooth = nn.Conv2d(channels, channels, 3, 1, 1)

    def forward(self, feats: list[Tensor]) -> Tensor:
        return self.smooth(self.top_down(feats))  # (B, F, H/4, W/4)

    def top_down(self, feats: list[Tensor]) -> Tensor:
        """(B, F, H/4, W/4) the top-down sum at stride 4, before the smoothing conv."""
        p = self.lateral[-1](feats[-1])  # (B, F, H/32, W/32)
        for lateral, c in zip(reversed(self.lateral[:-1]), reversed(feats[:-1]), strict=True):
            lat = lateral(c)  # (B, F, H/16 .. H/4, W/16 .. W/4)
            p = lat + F.interpolate(p, size=lat.shape[-2:], mode="nearest")
        return p


# ----------------------------------------------------------------------------------------------------------------
# Decoder: CenterNet-style heads


class Head(nn.Module):
    """One decoder group: 3x3 conv -> ReLU -> 1x1 conv."""

    def __init__(self, c_in: int, c_hidden: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_hidden, 3, 1, 1)
        self.out = nn.Conv2d(c_hidden, c_out, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(F.relu(self.conv(x)))  # (B, c_out, H/4, W/4)


class SCTNet(nn.Module):
    """``F``: (B, 3, H, W) BEV image -> (B, 8, H/4, W/4) raw box image (decode with :func:`decode`)."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else ModelConfig()
        self.encoder = ResNet18(cfg.in_channels, cfg.width)
        self.fpn = FPN(self.encoder.channels, cfg.fpn_channels)
        self.heads = nn.ModuleDict(
            {name: Head(cfg.fpn_channels, cfg.head_channels, s.stop - s.start) for name, s in CHANNELS.items()}
        )
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # The FPN has no normalisation: variance-preserving init as torchvision's FPN (uniform, a = 1), so P2 keeps
        # the trunk's scale instead of growing ~3x per conv (fan_out init), and the head's hidden convs use fan_in.
        for m in self.fpn.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
        for head in self.heads.values():
            nn.init.kaiming_normal_(head.conv.weight, mode="fan_in", nonlinearity="relu")
        # Exact, plausible boxes at the start (module docstring): delta = 0, dims = reference, kappa = prior.
        for name in ("offset", "dims", "kappa"):
            nn.init.zeros_(self.heads[name].out.weight)
            nn.init.zeros_(self.heads[name].out.bias)
        nn.init.constant_(self.heads["kappa"].out.bias, self.cfg.kappa_bias)
        nn.init.normal_(self.heads["yaw"].out.weight, std=0.01)
        nn.init.zeros_(self.heads["yaw"].out.bias)

    def forward(self, bev: Tensor, features: bool = False) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """(B, 8, H/4, W/4) raw output; with ``features``, what a training step reads: ``(raw, p, p2)``, the raw
        output without gradient and with only the :data:`DENSE_GROUPS` computed (the other channels NaN until
        :meth:`complete_at` fills them at the pixels the loss reads), the FPN's top-down sum ``p`` (B, F, H/4, W/4)
        before its smoothing conv, which :meth:`raw_at` turns into the raw output at chosen pixels with gradient,
        and the smoothed ``p2`` (B, F, H/4, W/4) without gradient."""
        if bev.ndim != 4 or bev.shape[1] != self.cfg.in_channels:
            raise ValueError(f"bev must be (B, {self.cfg.in_channels}, H, W), got {tuple(bev.shape)}")
        if bev.shape[-2] % 32 or bev.shape[-1] % 32:
            raise ValueError(f"bev H and W must be multiples of 32 (ResNet stride), got {tuple(bev.shape)}")
        feats = self.encoder(bev)  # C2..C5: (B, w, H/4, W/4) .. (B, 8w, H/32, W/32)
        if not features:
            return self._decoder(self.fpn(feats))  # (B, 8, H/4, W/4)
        p = self.fpn.top_down(feats)  # (B, F, H/4, W/4)
        with torch.no_grad():
            p2 = self.fpn.smooth(p)
            dense = self._decoder(p2, DENSE_GROUPS)  # (B, 4, H/4, W/4)
            raw = dense.new_full((dense.shape[0], 8, *dense.shape[2:]), float("nan"))
            raw[:, _channel_index(DENSE_GROUPS, dense.device)] = dense
        return raw, p, p2

    def _decoder(self, p2: Tensor, groups: tuple[str, ...] = tuple(CHANNELS)) -> Tensor:
        """(B, C, h, w) the decoder ``groups`` (their channels, in CHANNELS order) on P2 (B, F, h, w).

        The groups run as one 3x3 conv (their hidden convs' weights stacked) and one 1x1 conv (their output convs'
        weights block-diagonal): per output channel the same sums as group by group (bit for bit on CPU), in two
        convolutions instead of eight, which use the cores better at this width.
        """
        w, b, w_out, b_out = self._group_weights(groups)
        hidden = F.relu(F.conv2d(p2, w, b, padding=1))  # (B, n C, h, w)
        return F.conv2d(hidden, w_out[:, :, None, None], b_out)

    def _group_weights(self, groups: tuple[str, ...]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The decoder ``groups``' convs as one: hidden (n C, F, 3, 3) and (n C,) stacked, output (channels, n C)
        block-diagonal and (channels,), in CHANNELS order."""
        heads = [self.heads[name] for name in CHANNELS if name in groups]
        w, b = torch.cat([h.conv.weight for h in heads]), torch.cat([h.conv.bias for h in heads])
        w_out = torch.block_diag(*(h.out.weight.flatten(1) for h in heads))
        return w, b, w_out, torch.cat([h.out.bias for h in heads])

    @torch.no_grad()
    def complete_at(self, raw: Tensor, p2: Tensor, batch_idx: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """``raw`` (B, 8, h, w) of :meth:`forward` with ``features`` with the other groups' channels than
        :data:`DENSE_GROUPS` filled in at P pixels (in place; returned), from ``p2`` (B, F, h, w).

        The decoder's convs run on the pixels' 3x3 patches of ``p2`` (zero-padded at the border), stacked as a
        batch: per pixel the sums of the dense convolution, whose values it gives bit for bit on a CPU in the
        default (NCHW) layout (tests; up to rounding in others). One patch alone would run another kernel whose
        rounding differs, so a single pixel is taken twice.
        """
        groups = tuple(name for name in CHANNELS if name not in DENSE_GROUPS)
        b, r, c = (t.to(device=p2.device, dtype=torch.long) for t in (batch_idx, rows, cols))
        if b.numel() == 0:
            return raw
        one = b.numel() == 1
        if one:
            b, r, c = b.repeat(2), r.repeat(2), c.repeat(2)
        h, w = p2.shape[-2:]
        pixels = p2.permute(0, 2, 3, 1)  # (B, h, w, F), a view
        taps = []
        for ky, kx in _TAP_OFFSETS:  # the padding read as zeros, without a padded copy of the whole image
            tr, tc = r + ky - 1, c + kx - 1
            inside = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
            tap = pixels[b, tr.clamp(0, h - 1), tc.clamp(0, w - 1)]  # (P, F)
            taps.append(torch.where(inside[:, None], tap, torch.zeros((), dtype=tap.dtype, device=tap.device)))
        patches = torch.stack(taps, dim=2).view(b.numel(), -1, 3, 3)  # (P, F, 3, 3)
        w_h, bias, w_out, b_out = self._group_weights(groups)
        hidden = F.relu(F.conv2d(patches, w_h, bias))  # (P, n C, 1, 1)
        out = F.conv2d(hidden, w_out[:, :, None, None], b_out)[:, :, 0, 0]  # (P, channels)
        if one:
            b, r, c, out = b[:1], r[:1], c[:1], out[:1]
        chans = _channel_index(groups, raw.device)
        raw[b[:, None], chans[None, :], r[:, None], c[:, None]] = out.to(raw.dtype)
        return raw

    def raw_at(self, p: Tensor, batch_idx: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """(P, 8) the raw output at P pixels, as :meth:`forward` computes it there (up to float rounding),
        differentiable w.r.t. ``p`` and the weights of the FPN's smoothing conv and the decoder.

        After ``p`` every layer is a 3x3 conv (zero padding 1) or works pixel by pixel, so a pixel's output depends
        on the 5x5 patch of ``p`` about it alone: the smoothing conv is evaluated at the pixels and their 8
        neighbours, the decoder at the pixels, each conv as a matrix product of 3x3 patches. The backward pass then
        costs a share of the dense convs' as small as the share of pixels (the training loss reads a few per cent).

        Args:
            p: (B, F, h, w) the FPN's top-down sum (``forward(bev, features=True)[1]``).
            batch_idx, rows, cols: (P,) integer pixel indices (frame, output row, column).
        """
        b, r, c = (t.to(device=p.device, dtype=torch.long) for t in (batch_idx, rows, cols))
        near = _taps(p.shape, b, r, c)  # (B, h, w): where the decoder reads P2
        nb, nr, nc = torch.nonzero(near, as_tuple=True)  # (Q,)
        pb, pr, pc = torch.nonzero(_taps(p.shape, nb, nr, nc), as_tuple=True)  # (R,): where the smoothing reads p
        p_rows = p.permute(0, 2, 3, 1)[pb, pr, pc]  # (R, F)
        smooth = self.fpn.smooth
        p2_near = _conv3x3_at(p_rows, p.shape, (pb, pr, pc), smooth.weight, smooth.bias, (nb, nr, nc))  # (Q, F)
        heads = [self.heads[name] for name in CHANNELS]
        w3, b3, _, _ = self._group_weights(tuple(CHANNELS))  # the groups' hidden layers in one product
        hidden = F.relu(_conv3x3_at(p2_near, p.shape, (nb, nr, nc), w3, b3, (b, r, c)))  # (P, 4 C)
        parts = hidden.split([h.conv.out_channels for h in heads], dim=1)
        outs = [F.linear(x, h.out.weight.flatten(1), h.out.bias) for x, h in zip(parts, heads, strict=True)]
        return torch.cat(outs, dim=1)  # (P, 8)

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Number of parameters (BatchNorm running statistics are buffers, not counted)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


_TAP_OFFSETS = ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2))
"""The taps (ky, kx) of a 3x3 kernel in weight order; on a grid padded by 1 the tap of pixel (y, x) is (y + ky,
x + kx)."""


def _taps(shape: torch.Size, b: Tensor, r: Tensor, c: Tensor) -> Tensor:
    """(B, h, w) bool: the pixels of a (B, C, h, w) grid that the 3x3 taps of pixels (b, r, c) read (the padding
    they read is no pixel)."""
    B, _, h, w = shape
    read = torch.zeros(B, h + 2, w + 2, dtype=torch.bool, device=b.device)
    for ky, kx in _TAP_OFFSETS:
        read[b, r + ky, c + kx] = True
    return read[:, 1:-1, 1:-1]


def _conv3x3_at(
    x_rows: Tensor,
    shape: torch.Size,
    at: tuple[Tensor, Tensor, Tensor],
    weight: Tensor,
    bias: Tensor | None,
    out: tuple[Tensor, Tensor, Tensor],
) -> Tensor:
    """(P, C_out) a 3x3 conv (stride 1, zero padding 1) of a (B, C_in, h, w) grid at P pixels ``out``, given the
    grid only at the pixels ``at`` it reads (``x_rows`` (R, C_in), one row per pixel of ``at``, which holds every
    tap of ``out`` that is no padding).

    The product of the pixels' 3x3 patches (P, 9 C_in) with the weights (C_out, C_in, 3, 3) laid out alike. Each
    patch column is gathered on its own: a tap's P pixels are distinct rows, so the backward pass adds each
    gradient once per row and gives the same numbers every run (gathering all 9 P rows at once accumulates
    overlapping patches in an order that varies between runs on a multi-core CPU).
    """
    B, _, h, w = shape
    R = x_rows.shape[0]
    row = torch.full((B, h + 2, w + 2), R, dtype=torch.long, device=x_rows.device)  # R: the padding's zero row
    row[at[0], at[1] + 1, at[2] + 1] = torch.arange(R, device=x_rows.device)
    table = torch.cat([x_rows, x_rows.new_zeros(1, x_rows.shape[1])])  # (R + 1, C_in)
    b, r, c = out
    patches = torch.cat([table[row[b, r + ky, c + kx]] for ky, kx in _TAP_OFFSETS], dim=1)  # (P, 9 C_in)
    return F.linear(patches, weight.permute(0, 2, 3, 1).flatten(1), bias)  # weights tap-major, channels inner


# ----------------------------------------------------------------------------------------------------------------
# Decoding: raw output -> boxes (pure functions)


@lru_cache(maxsize=16)
def _pillar_centres_cached(bev_cfg: BevConfig) -> np.ndarray:
    centres = pillar_centres(bev_cfg)
    centres.setflags(write=False)
    return centres


def pillar_centres_tensor(bev_cfg: BevConfig = DEFAULT_BEV_CONFIG, device: torch.device | str | None = None) -> Tensor:
    """(h, w, 3) float32 tensor of ``sct_core.bev.pillar_centres`` (velo frame, metres) on ``device``."""
    return torch.tensor(_pillar_centres_cached(bev_cfg), dtype=torch.float32, device=device)


def decode(out: Tensor, cfg: ModelConfig | None = None, bev_cfg: BevConfig = DEFAULT_BEV_CONFIG) -> dict[str, Tensor]:
    """Physical boxes of a raw output (see the module docstring's channel table).

    Args:
        out: (B, 8, h, w) raw output of :class:`SCTNet`, any float dtype; ``(h, w) == bev_cfg.output_size``.
        cfg: the model's config (for the reference dims); default ``ModelConfig()``.
        bev_cfg: the grid the input was encoded on (for the pillar centres).

    Returns:
        float32 tensors, differentiable w.r.t. ``out``:
        ``centre_velo`` (B, h, w, 3) box centre ``pillar_centre + delta`` (velo, metres),
        ``offset`` (B, h, w, 3) ``delta = max_offset_m * tanh(raw / max_offset_m)``,
        ``dims_lwh`` (B, h, w, 3) ``exp(clamp(raw)) * reference_dims_lwh`` (metres, > 0),
        ``yaw`` (B, h, w) raw yaw (rad, not wrapped, so that the loss regresses the angle itself),
        ``kappa`` (B, h, w) ``sigmoid(raw)`` in [0, 1],
        ``kappa_logit`` (B, h, w) the raw confidence.
    """
    cfg = cfg if cfg is not None else ModelConfig()
    if out.ndim != 4 or out.shape[1] != cfg.out_channels:
        raise ValueError(f"out must be (B, {cfg.out_channels}, h, w), got {tuple(out.shape)}")
    if tuple(out.shape[-2:]) != bev_cfg.output_size:
        raise ValueError(f"out grid {tuple(out.shape[-2:])} != bev_cfg.output_size {bev_cfg.output_size}")
    if cfg.stride != bev_cfg.stride:
        raise ValueError(f"ModelConfig.stride={cfg.stride} != BevConfig.stride={bev_cfg.stride}")
    x = out.float().permute(0, 2, 3, 1)  # (B, h, w, 8)
    m = cfg.max_offset_m
    offset = m * torch.tanh(x[..., CHANNELS["offset"]] / m)  # (B, h, w, 3), |delta| < m
    centres = pillar_centres_tensor(bev_cfg, x.device)  # (h, w, 3)
    ref = torch.tensor(cfg.reference_dims_lwh, dtype=torch.float32, device=x.device)  # (3,)
    raw_dims = x[..., CHANNELS["dims"]].clamp(-DIMS_LOG_CLAMP, DIMS_LOG_CLAMP)  # (B, h, w, 3)
    kappa_logit = x[..., CHANNELS["kappa"].start]  # (B, h, w)
    return {
        "centre_velo": centres + offset,
        "offset": offset,
        "dims_lwh": torch.exp(raw_dims) * ref,
        "yaw": x[..., CHANNELS["yaw"].start],
        "kappa": torch.sigmoid(kappa_logit),
        "kappa_logit": kappa_logit,
    }


def boxes_velo_from(decoded: dict[str, Tensor]) -> Tensor:
    """(..., 7) ``boxes_velo`` (x, y, z, l, w, h, yaw) of :func:`decode`'s output, yaw wrapped to [-pi, pi).

    Args:
        decoded: :func:`decode`'s dict (or the same keys gathered at some pixels): ``centre_velo`` (..., 3),
            ``dims_lwh`` (..., 3), ``yaw`` (...).

    Returns:
        (B, h, w, 7) for a full decoded image.
    """
    yaw = decoded["yaw"]
    yaw = yaw - 2 * math.pi * torch.floor((yaw + math.pi) / (2 * math.pi))  # [-pi, pi)
    return torch.cat([decoded["centre_velo"], decoded["dims_lwh"], yaw.unsqueeze(-1)], dim=-1)


def mirror_y_raw(raw: Tensor) -> Tensor:
    """The raw output for a scene mirrored in the velo x-z plane (y -> -y), rewritten for the scene itself.

    The grid's y range is symmetric (BevConfig: -18..18 m), so mirroring the scene reverses the columns of the BEV
    image and of the (B, 8, h, w) output exactly (pillar centre y of column w-1-c is minus that of column c). The
    y offset and the yaw change sign; lengths, widths, heights and confidences do not. Applied to the network's
    output for a mirrored BEV image, it gives boxes in the frame of the real scan.
    """
    sign = torch.ones(raw.shape[1], dtype=raw.dtype, device=raw.device)
    sign[CHANNELS["offset"].start + 1] = -1.0
    sign[CHANNELS["yaw"]] = -1.0
    return raw.flip(-1) * sign.view(1, -1, 1, 1)


def unturn_raw(raw: Tensor, deg: float, cfg: ModelConfig, bev_cfg: BevConfig) -> tuple[Tensor, Tensor]:
    """The raw output for a scan turned by ``deg`` about the velo z axis through the sensor, read back on the grid of
    the scan itself: each output pixel takes the output (bilinear) at where its pillar centre lies once turned, with
    the offset (velo x, y) and the yaw turned back.

    Args:
        raw: (B, 8, h, w) the network's output for the turned scan's BEV image.
        deg: the turn, degrees (counter-clockwise seen from above).

    Returns:
        (B, 8, h, w) raw output in the frame of the scan, and (h, w) bool: the pixels whose turned centre lies on the
        grid (the others are read from its border and hold nothing).
    """
    th = math.radians(deg)
    c, s = math.cos(th), math.sin(th)
    centres = _pillar_centres_cached(bev_cfg)  # (h, w, 3) velo
    turned = centres[..., :2] @ rot_z(th)[:2, :2].T  # (h, w, 2): each centre turned
    rows, cols = velo_to_bev_pixel(turned.reshape(-1, 2), bev_cfg, stride=bev_cfg.stride)
    h, w = bev_cfg.output_size
    rows, cols = rows.reshape(h, w), cols.reshape(h, w)
    valid = torch.from_numpy((rows >= 0) & (rows <= h - 1) & (cols >= 0) & (cols <= w - 1)).to(raw.device)
    grid = np.stack([cols / (w - 1) * 2 - 1, rows / (h - 1) * 2 - 1], axis=-1)  # grid_sample's (x, y) in [-1, 1]
    grid_t = torch.as_tensor(grid, dtype=raw.dtype, device=raw.device)[None].expand(raw.shape[0], -1, -1, -1)
    out = F.grid_sample(raw, grid_t, mode="bilinear", padding_mode="border", align_corners=True)
    # The offset is m tanh(raw / m) per axis: turn the metres back, then return to raw (a turned vector can have a
    # component a little past m, which tanh cannot reach).
    m = cfg.max_offset_m
    off = CHANNELS["offset"]
    d = m * torch.tanh(out[:, off] / m)
    dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    back = torch.stack([dx, dy], dim=1).clamp(-m * (1 - 1e-6), m * (1 - 1e-6))
    out[:, off.start : off.start + 2] = m * torch.atanh(back / m)
    out[:, CHANNELS["yaw"]] = out[:, CHANNELS["yaw"]] - th
    return out, valid


def mean_of_looks(raws: Tensor, weights: Tensor) -> Tensor:
    """(1, 8, h, w) the weighted mean of L raw outputs of one scan, each already in the scan's frame
    (:func:`mirror_y_raw`, :func:`unturn_raw`), channel by channel as each is read.

    Offsets and log-dims are averaged as they are; the confidence as a probability (the logit of the mean
    sigmoid); the yaw as an axis, since a box turned by pi is the same box: the mean of the doubled angles, halved,
    on the branch nearest the first look's own yaw (raw yaw is not wrapped).

    Args:
        raws: (L, 8, h, w).
        weights: (L, h, w) >= 0, each pixel's summing to more than 0 (the first look's: 1 everywhere).
    """
    wt = weights[:, None].to(raws.dtype)  # (L, 1, h, w)
    total = wt.sum(0)  # (1, h, w)
    out = (raws * wt).sum(0) / total  # (8, h, w)
    k, y = CHANNELS["kappa"].start, CHANNELS["yaw"].start
    p = (torch.sigmoid(raws[:, k]) * wt[:, 0]).sum(0) / total[0]
    out[k] = torch.logit(p, eps=torch.finfo(raws.dtype).eps)
    yaws = raws[:, y]
    axis = 0.5 * torch.atan2((torch.sin(2 * yaws) * wt[:, 0]).sum(0), (torch.cos(2 * yaws) * wt[:, 0]).sum(0))
    d = axis - yaws[0]
    out[y] = yaws[0] + d - math.pi * torch.round(d / math.pi)
    return out[None]
