"""Tests of sct_core.loss (kornia-style: known values, continuity, gradients, reductions, module == function)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sct_core.loss import (
    BalancedL1Loss,
    LossWeights,
    SCTLoss,
    balanced_l1_loss,
    gather_pixels,
    iou_kappa_target,
    sct_loss,
    wrap_half_turn,
)

ALPHA, GAMMA, BETA = 0.5, 1.5, 1.0
B = math.exp(GAMMA / ALPHA) - 1.0  # e^3 - 1 = 19.0855...


def bl1_reference(x: float, alpha: float = ALPHA, gamma: float = GAMMA, beta: float = BETA) -> float:
    """The docstring's formula in plain Python floats."""
    b = math.exp(gamma / alpha) - 1.0
    x = abs(x)
    if x < beta:
        return alpha / b * (b * x + 1) * math.log(b * x / beta + 1) - alpha * x
    return gamma * x + gamma / b - alpha * beta


# ---------------------------------------------------------------------------------------------------------------
# balanced L1


def test_bl1_known_values() -> None:
    x = torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=torch.float64)
    got = balanced_l1_loss(x, torch.zeros_like(x))
    # by hand: b = e^3 - 1; x = 0.5: 0.5/b (b/2 + 1) ln(b/2 + 1) - 0.25; x >= 1: 1.5 x + 1.5/b - 0.5
    want = [
        0.0,
        0.5 / B * (B / 2 + 1) * math.log(B / 2 + 1) - 0.25,
        1.5 + 1.5 / B - 0.5,
        3.0 + 1.5 / B - 0.5,
    ]
    assert got.tolist() == pytest.approx(want, rel=1e-12)
    assert got.tolist() == pytest.approx([0.0, 0.4005675, 1.0785935, 2.5785935], abs=1e-6)
    assert got.tolist() == pytest.approx([bl1_reference(v) for v in x.tolist()], rel=1e-12)


@pytest.mark.parametrize("beta", [1.0, 0.5, 1.0 / 9])
def test_bl1_continuous_at_beta(beta: float) -> None:
    eps = 1e-9
    x = torch.tensor([beta - eps, beta, beta + eps], dtype=torch.float64)
    v = balanced_l1_loss(x, torch.zeros_like(x), beta=beta)
    assert v[0].item() == pytest.approx(v[1].item(), abs=1e-7)
    assert v[2].item() == pytest.approx(v[1].item(), abs=1e-7)
    assert v[1].item() == pytest.approx(GAMMA * beta + GAMMA / B - ALPHA * beta, rel=1e-12)


def test_bl1_derivative_is_alpha_log_form() -> None:
    # beta = 1: dL/dx = alpha ln(b|x| + 1) sign(x) inside, gamma outside; equal (gamma) at |x| = 1
    x = torch.tensor([0.1, 0.5, 0.9, 1.0 - 1e-9, 1.5, 3.0, -0.5, -2.0], dtype=torch.float64, requires_grad=True)
    balanced_l1_loss(x, torch.zeros_like(x), reduction="sum").backward()
    a = x.detach().abs()
    want = torch.where(a < 1, ALPHA * torch.log(B * a + 1), torch.full_like(a, GAMMA)) * x.detach().sign()
    assert torch.allclose(x.grad, want, rtol=1e-7, atol=1e-9)
    assert ALPHA * math.log(B + 1) == pytest.approx(GAMMA)


def test_bl1_gradcheck() -> None:
    gen = torch.Generator().manual_seed(0)
    pred = (torch.randn(4, 5, generator=gen, dtype=torch.float64) * 1.5).requires_grad_()
    target = torch.randn(4, 5, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, t: balanced_l1_loss(p, t), (pred, target))
    assert torch.autograd.gradcheck(lambda p, t: balanced_l1_loss(p, t, beta=0.3, reduction="mean"), (pred, target))


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50))
def test_bl1_symmetric_and_nonnegative(p: float, t: float) -> None:
    a = balanced_l1_loss(torch.tensor([p], dtype=torch.float64), torch.tensor([t], dtype=torch.float64))
    b = balanced_l1_loss(torch.tensor([t], dtype=torch.float64), torch.tensor([p], dtype=torch.float64))
    c = balanced_l1_loss(torch.tensor([-p], dtype=torch.float64), torch.tensor([-t], dtype=torch.float64))
    assert a.item() == pytest.approx(b.item(), abs=1e-12) == pytest.approx(c.item(), abs=1e-12)
    assert a.item() >= 0
    assert a.item() == pytest.approx(bl1_reference(p - t), rel=1e-9, abs=1e-12)


def test_bl1_reductions_and_module() -> None:
    gen = torch.Generator().manual_seed(1)
    pred, target = torch.randn(3, 7, generator=gen), torch.randn(3, 7, generator=gen)
    none = balanced_l1_loss(pred, target)
    assert none.shape == (3, 7)
    assert torch.allclose(balanced_l1_loss(pred, target, reduction="sum"), none.sum())
    assert torch.allclose(balanced_l1_loss(pred, target, reduction="mean"), none.mean())
    assert torch.equal(BalancedL1Loss()(pred, target), balanced_l1_loss(pred, target, reduction="mean"))
    assert torch.equal(
        BalancedL1Loss(0.4, 1.2, 0.5, "none")(pred, target), balanced_l1_loss(pred, target, 0.4, 1.2, 0.5)
    )
    empty = torch.zeros(0, requires_grad=True)
    m = balanced_l1_loss(empty, torch.zeros(0), reduction="mean")
    assert m.item() == 0.0
    m.backward()


def test_bl1_bad_inputs() -> None:
    with pytest.raises(ValueError):
        balanced_l1_loss(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError):
        balanced_l1_loss(torch.zeros(3), torch.zeros(3), beta=0.0)
    with pytest.raises(ValueError):
        balanced_l1_loss(torch.zeros(3), torch.zeros(3), reduction="max")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        BalancedL1Loss(reduction="avg")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------------
# the SCT loss


def four_pixels(requires_grad: bool = True) -> tuple[dict, dict, torch.Tensor]:
    """P = 4: pixels 0, 1 in U+, pixels 2, 3 in U- (their box targets are NaN: never read)."""
    pred = {
        "centre": torch.tensor([[10.0, 1.0, -0.7], [20.0, -3.0, -0.5], [5.0, 0.0, 0.0], [6.0, 0.0, 0.0]]),
        "dims": torch.tensor([[4.0, 1.8, 1.5], [0.5, 0.5, 1.7], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]),
        "yaw": torch.tensor([0.1, 1.5, 0.0, 0.0]),
        "kappa": torch.tensor([0.3, 0.9, 0.2, 0.05]),
    }
    nan = float("nan")
    target = {
        "centre": torch.tensor([[10.5, 1.0, -0.7], [22.0, -3.0, -0.5], [nan] * 3, [nan] * 3]),
        "dims": torch.tensor([[4.0, 1.8, 1.0], [0.5, 0.5, 1.7], [nan] * 3, [nan] * 3]),
        "yaw": torch.tensor([0.1, -1.6, nan, nan]),
        "kappa": torch.tensor([0.8, 0.6, 0.0, 0.0]),
    }
    if requires_grad:
        pred = {k: v.clone().requires_grad_() for k, v in pred.items()}
    return pred, target, torch.tensor([True, True, False, False])


def test_sct_loss_hand_computed() -> None:
    pred, target, positive = four_pixels()
    total, parts = sct_loss(pred, target, positive, normalise="sum")
    # hand computation, term by term (errors: centre 0.5 and 2.0, dims 0.5, yaw 1.5 - (-1.6) - pi = 3.1 - pi)
    centre = bl1_reference(0.5) + bl1_reference(2.0)
    dims = bl1_reference(0.5)
    yaw = bl1_reference(0.0) + bl1_reference(3.1 - math.pi)
    kappa_pos = 0.5**2 + 0.3**2
    kappa_neg = 0.2**2 + 0.05**2
    assert parts["centre"].item() == pytest.approx(centre, rel=1e-6)
    assert parts["dims"].item() == pytest.approx(dims, rel=1e-6)
    assert parts["yaw"].item() == pytest.approx(yaw, rel=1e-4)
    assert parts["kappa_pos"].item() == pytest.approx(kappa_pos, rel=1e-6)
    assert parts["kappa_neg"].item() == pytest.approx(kappa_neg, rel=1e-6)
    assert parts["n_pos"].item() == 2 and parts["n_neg"].item() == 2
    assert total.item() == pytest.approx(centre + dims + yaw + kappa_pos + kappa_neg, rel=1e-6)
    assert total.item() == pytest.approx(2.5785935 + 2 * 0.4005675 + 0.0066645 + 0.34 + 0.0425, abs=1e-5)
    total.backward()
    for k in ("centre", "dims", "yaw", "kappa"):
        assert torch.isfinite(pred[k].grad).all(), k
    assert (pred["centre"].grad[2:] == 0).all()  # U- boxes are not supervised

    mean, mean_parts = sct_loss(pred, target, positive)  # default: mean_per_pixel
    assert mean.item() == pytest.approx(total.item() / 4, rel=1e-6)
    assert mean_parts["centre"].item() == pytest.approx(centre / 4, rel=1e-6)


def test_sct_loss_weights_kappa_abs_and_module() -> None:
    pred, target, positive = four_pixels(requires_grad=False)
    w = LossWeights(centre=2.0, dims=0.0, yaw=3.0, kappa=0.5)
    total, parts = sct_loss(pred, target, positive, w, "sum", kappa_loss="abs")
    assert parts["kappa_pos"].item() == pytest.approx(0.5 + 0.3)
    assert parts["kappa_neg"].item() == pytest.approx(0.2 + 0.05)
    want = 2 * parts["centre"] + 3 * parts["yaw"] + 0.5 * (parts["kappa_pos"] + parts["kappa_neg"])
    assert total.item() == pytest.approx(want.item(), rel=1e-6)
    m_total, m_parts = SCTLoss(w, "sum", kappa_loss="abs")(pred, target, positive)
    assert torch.equal(m_total, total)
    assert all(torch.equal(m_parts[k], parts[k]) for k in parts)


def test_sct_loss_batch_of_frames_sums() -> None:
    """Two frames' pixels concatenated: the paper's sum is the sum of the frames' losses."""
    pred, target, positive = four_pixels(requires_grad=False)
    a, _ = sct_loss(pred, target, positive, normalise="sum")
    cat = {k: torch.cat([v, v]) for k, v in pred.items()}
    tcat = {k: torch.cat([v, v]) for k, v in target.items()}
    both, parts = sct_loss(cat, tcat, torch.cat([positive, positive]), normalise="sum")
    assert both.item() == pytest.approx(2 * a.item(), rel=1e-6)
    assert parts["n_pos"].item() == 4
    mean, _ = sct_loss(cat, tcat, torch.cat([positive, positive]))
    assert mean.item() == pytest.approx(a.item() / 4, rel=1e-6)  # independent of the number of pixels


@pytest.mark.parametrize("normalise", ["sum", "mean_per_pixel"])
def test_sct_loss_no_positives(normalise: str) -> None:
    pred, target, _ = four_pixels()
    total, parts = sct_loss(pred, target, torch.zeros(4, dtype=torch.bool), normalise=normalise)  # type: ignore[arg-type]
    assert torch.isfinite(total)
    assert parts["centre"].item() == parts["dims"].item() == parts["yaw"].item() == 0.0
    assert parts["kappa_pos"].item() == 0.0 and parts["n_pos"].item() == 0
    assert parts["kappa_neg"].item() > 0
    total.backward()
    assert torch.equal(pred["centre"].grad, torch.zeros(4, 3))
    assert torch.isfinite(pred["kappa"].grad).all() and pred["kappa"].grad.abs().sum() > 0


@pytest.mark.parametrize("normalise", ["sum", "mean_per_pixel"])
def test_sct_loss_empty(normalise: str) -> None:
    pred = {
        "centre": torch.zeros(0, 3, requires_grad=True),
        "dims": torch.ones(0, 3, requires_grad=True),
        "yaw": torch.zeros(0, requires_grad=True),
        "kappa": torch.zeros(0, requires_grad=True),
    }
    target = {k: v.detach().clone() for k, v in pred.items()}
    total, parts = sct_loss(pred, target, torch.zeros(0, dtype=torch.bool), normalise=normalise)  # type: ignore[arg-type]
    assert total.item() == 0.0 and total.requires_grad
    assert parts["n_pos"].item() == 0 and parts["n_neg"].item() == 0
    total.backward()
    assert pred["kappa"].grad is not None


def test_yaw_wrap_half_turn() -> None:
    pred, target, positive = four_pixels(requires_grad=False)
    # pixel 1 alone: pred yaw 1.5, target -1.6 differ by 3.1 rad, i.e. -0.0416 modulo pi: a small error
    _, parts = sct_loss(pred, target, positive, normalise="sum")
    assert parts["yaw"].item() < 0.01
    assert parts["yaw"].item() < bl1_reference(3.1) / 100
    d = torch.tensor([0.0, 3.1, -3.1, math.pi / 2, -math.pi / 2, math.pi, 10.0])
    w = wrap_half_turn(d)
    assert ((w >= -math.pi / 2) & (w < math.pi / 2)).all()
    assert torch.allclose(torch.remainder(w - d, math.pi).clamp(max=math.pi - 1e-4), torch.zeros(7), atol=1e-4)
    assert w[1].item() == pytest.approx(3.1 - math.pi, abs=1e-6)
    assert w[3].item() == pytest.approx(-math.pi / 2, abs=1e-6)


def test_sct_loss_bad_inputs() -> None:
    pred, target, positive = four_pixels(requires_grad=False)
    with pytest.raises(ValueError):
        sct_loss(pred, target, positive.float())  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        sct_loss(pred, target, positive[:3])
    with pytest.raises(KeyError):
        sct_loss({k: v for k, v in pred.items() if k != "yaw"}, target, positive)
    with pytest.raises(ValueError):
        sct_loss(pred, target, positive, normalise="mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SCTLoss(kappa_loss="l1")  # type: ignore[arg-type]


def test_sct_loss_gradcheck() -> None:
    pred, target, positive = four_pixels(requires_grad=False)
    keys = ["centre", "dims", "yaw", "kappa"]
    inputs = tuple(pred[k].double().requires_grad_() for k in keys)
    tgt = {k: v.double() for k, v in target.items()}

    def f(*xs: torch.Tensor) -> torch.Tensor:
        return sct_loss(dict(zip(keys, xs, strict=True)), tgt, positive)[0]

    assert torch.autograd.gradcheck(f, inputs)


def test_gather_pixels() -> None:
    gen = torch.Generator().manual_seed(0)
    out = torch.randn(2, 8, 5, 6, generator=gen, requires_grad=True)
    decoded = {
        "centre_velo": out[:, 0:3].permute(0, 2, 3, 1) + 1.0,
        "dims_lwh": out[:, 3:6].permute(0, 2, 3, 1).exp(),
        "yaw": out[:, 6],
        "kappa": out[:, 7].sigmoid(),
    }
    b, r, c = torch.tensor([0, 1, 1]), torch.tensor([4, 0, 2]), torch.tensor([5, 1, 3])
    g = gather_pixels(out, decoded, b, r, c)
    assert g["centre"].shape == (3, 3) and g["dims"].shape == (3, 3)
    assert g["yaw"].shape == (3,) and g["kappa"].shape == (3,) and g["raw"].shape == (3, 8)
    for k in range(3):
        assert torch.equal(g["raw"][k], out[b[k], :, r[k], c[k]])
        assert torch.equal(g["centre"][k], out[b[k], 0:3, r[k], c[k]] + 1.0)
        assert torch.equal(g["kappa"][k], out[b[k], 7, r[k], c[k]].sigmoid())
    g["yaw"].sum().backward()
    assert out.grad[1, 6, 0, 1] == 1.0 and out.grad.sum() == 3.0
    with pytest.raises(ValueError):
        gather_pixels(out, decoded, b.float(), r, c)
    with pytest.raises(ValueError):
        gather_pixels(out, decoded, b, r[:2], c)
    empty = gather_pixels(out, decoded, *(torch.zeros(0, dtype=torch.long),) * 3)
    assert empty["centre"].shape == (0, 3) and empty["raw"].shape == (0, 8)


def test_offset_prior_pulls_only_the_negatives_offsets_to_their_pillars() -> None:
    n = 4
    positive = torch.tensor([True, False, False, True])
    pred = {
        "centre": torch.zeros(n, 3),
        "dims": torch.ones(n, 3),
        "yaw": torch.zeros(n),
        "kappa": torch.full((n,), 0.5),
        "offset": torch.tensor([[5.0, 0, 0], [0.5, 0, 0], [0, -2.0, 0], [3.0, 3, 3]], requires_grad=True),
    }
    target = {k: v.detach().clone() for k, v in pred.items() if k != "offset"}
    total, parts = sct_loss(pred, target, positive, LossWeights(offset_prior=0.1))
    expected = (
        balanced_l1_loss(torch.tensor(0.5), torch.tensor(0.0)) + balanced_l1_loss(torch.tensor(-2.0), torch.tensor(0.0))
    ) / n
    assert parts["offset_prior"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert total.item() == pytest.approx(
        0.1 * expected.item() + parts["kappa_pos"].item() + parts["kappa_neg"].item(), rel=1e-6
    )
    total.backward()
    g = pred["offset"].grad
    assert torch.all(g[positive] == 0) and g[1, 0] > 0 and g[2, 1] < 0
    off, parts0 = sct_loss(pred, target, positive, LossWeights(offset_prior=0.0))
    assert off.item() == pytest.approx(total.item() - 0.1 * expected.item(), abs=1e-6)
    without = {k: v for k, v in pred.items() if k != "offset"}
    _, parts1 = sct_loss(without, target, positive)
    assert parts1["offset_prior"].item() == 0.0


def test_offset_prior_holds_every_negative_at_its_pillar() -> None:
    """The offset prior is the BL1 of the offsets of every U- pixel (plain, left out of the confidence loss, or
    held), and nothing of the U+ ones: pixel 0 U+; 1 a plain U- (target 0); 2 an ignored U-; 3 a held U-."""
    positive = torch.tensor([True, False, False, False])
    ignore = torch.tensor([False, False, True, False])
    offsets = torch.tensor([[5.0, 0, 0], [0.5, 0, 0], [0, -2.0, 0], [0, 0, 1.5]])
    pred = {
        "centre": torch.zeros(4, 3),
        "dims": torch.ones(4, 3),
        "yaw": torch.zeros(4),
        "kappa": torch.full((4,), 0.5),
        "offset": offsets.clone().requires_grad_(),
    }
    target = {k: v.detach().clone() for k, v in pred.items() if k != "offset"}
    target["kappa"] = torch.tensor([1.0, 0.0, 0.0, 1.0])
    total, parts = sct_loss(pred, target, positive, LossWeights(offset_prior=0.1), normalise="sum", ignore=ignore)
    expected = sum(float(balanced_l1_loss(offsets[i], torch.zeros(3)).sum()) for i in (1, 2, 3))
    assert parts["offset_prior"].item() == pytest.approx(expected, rel=1e-6)
    total.backward()
    grad = pred["offset"].grad
    assert torch.all(grad[0] == 0) and grad[1, 0] > 0 and grad[2, 1] < 0 and grad[3, 2] > 0


def test_ignored_negatives_are_left_out_of_the_confidence_term() -> None:
    pred, target, positive = four_pixels()
    ignore = torch.tensor([True, False, True, False])  # row 0 is U+: an ignore there is itself ignored
    total, parts = sct_loss(pred, target, positive, normalise="sum", ignore=ignore)
    assert parts["kappa_neg"].item() == pytest.approx(0.05**2, rel=1e-6)
    assert parts["kappa_pos"].item() == pytest.approx(0.5**2 + 0.3**2, rel=1e-6)
    assert parts["n_ignored"].item() == 1 and parts["n_neg"].item() == 2
    total.backward()
    assert pred["kappa"].grad[2] == 0 and pred["kappa"].grad[3] != 0 and pred["kappa"].grad[0] != 0
    plain, _ = sct_loss(*four_pixels(requires_grad=False), normalise="sum")
    assert plain.item() - total.item() == pytest.approx(0.2**2, rel=1e-5)
    with pytest.raises(ValueError, match=r"ignore must have shape \(4,\)"):
        sct_loss(pred, target, positive, ignore=torch.zeros(3, dtype=torch.bool))


def test_box_weight_scales_each_positive_pixels_box_terms_only() -> None:
    pred, target, positive = four_pixels()
    plain, pp = sct_loss(pred, target, positive, normalise="sum")
    # pixel 0 (U+) at 0.25, pixel 1 (U+) at 1; the weights of the U- pixels are never read
    w = torch.tensor([0.25, 1.0, 7.0, float("nan")])
    total, parts = sct_loss(pred, target, positive, normalise="sum", box_weight=w)
    assert parts["centre"].item() == pytest.approx(0.25 * bl1_reference(0.5) + bl1_reference(2.0), rel=1e-6)
    assert parts["dims"].item() == pytest.approx(0.25 * bl1_reference(0.5), rel=1e-6)
    assert parts["yaw"].item() == pytest.approx(pp["yaw"].item() - 0.75 * bl1_reference(0.0), rel=1e-4)
    assert parts["kappa_pos"].item() == pp["kappa_pos"].item() and parts["kappa_neg"].item() == pp["kappa_neg"].item()
    total.backward()
    p2, t2, pos2 = four_pixels()
    sct_loss(p2, t2, pos2, normalise="sum")[0].backward()
    torch.testing.assert_close(pred["centre"].grad[0], 0.25 * p2["centre"].grad[0])
    torch.testing.assert_close(pred["centre"].grad[1:], p2["centre"].grad[1:])
    torch.testing.assert_close(pred["kappa"].grad, p2["kappa"].grad)
    ones, _ = sct_loss(pred, target, positive, normalise="sum", box_weight=torch.ones(4))
    assert ones.item() == pytest.approx(plain.item(), rel=1e-6)
    with pytest.raises(ValueError, match=r"box_weight must have shape \(4,\)"):
        sct_loss(pred, target, positive, box_weight=torch.ones(3))


def test_iou_kappa_target_is_the_bev_iou_of_each_positive_pixels_box() -> None:
    """A 4 x 2 m box against itself (1), shifted 2 m along its length (overlap 4 of 12 m^2: 1/3), turned a
    quarter about its centre (2 x 2 of 12: 1/3), shifted a whole length (0); U- pixels keep their target, the
    height and z do not count, and no gradient reaches the prediction through the IoU."""
    target = {
        "centre": torch.tensor([[10.0, 0.0, -1.0]] * 5),
        "dims": torch.tensor([[4.0, 2.0, 1.5]] * 5),
        "yaw": torch.zeros(5),
        "kappa": torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0]),
    }
    centre = torch.tensor([[10.0, 0.0, -0.4], [12.0, 0.0, -1.0], [10.0, 0.0, -1.0], [14.0, 0.0, -1.0], [10.0, 0, -1]])
    pred = {
        "centre": centre.requires_grad_(),
        "dims": torch.tensor([[4.0, 2.0, 0.9]] + [[4.0, 2.0, 1.5]] * 4),
        "yaw": torch.tensor([math.pi, 0.0, math.pi / 2, 0.0, 0.0]),  # a half turn is the same box
        "kappa": torch.full((5,), 0.5),
    }
    positive = torch.tensor([True, True, True, True, False])
    kappa = iou_kappa_target(pred, target, positive)
    torch.testing.assert_close(kappa, torch.tensor([1.0, 1 / 3, 1 / 3, 0.0, 0.0]), atol=1e-6, rtol=0)
    assert not kappa.requires_grad and target["kappa"].tolist() == [1.0, 1.0, 1.0, 1.0, 0.0]
    none = iou_kappa_target(pred, target, torch.zeros(5, dtype=torch.bool))
    assert none.tolist() == target["kappa"].tolist()


def test_footprint_pixels_are_the_pillars_inside_each_rotated_box() -> None:
    from sct_core.loss import footprint_pixels

    # A 5 x 5 grid of pillars 1 m apart, x and y in -2..2.
    g = torch.arange(-2.0, 3.0)
    xs, ys = torch.meshgrid(g, g, indexing="ij")
    pillars = torch.stack([xs, ys, torch.zeros_like(xs)], dim=-1)  # (5, 5, 3)
    boxes = torch.tensor(
        [
            [0.0, 0.0, -1.0, 2.5, 0.5, 1.5, 0.0],  # along x: (-1, 0), (0, 0), (1, 0)
            [0.0, 0.0, -1.0, 2.5, 0.5, 1.5, math.pi / 2],  # the same turned onto y
            [10.0, 10.0, -1.0, 2.0, 2.0, 1.5, 0.0],  # off the grid
        ]
    )
    box, pixel = footprint_pixels(boxes, pillars)
    rows, cols = pixel // 5, pixel % 5
    got = {(int(b), float(g[r]), float(g[c])) for b, r, c in zip(box, rows, cols, strict=True)}
    assert got == {(0, -1.0, 0.0), (0, 0.0, 0.0), (0, 1.0, 0.0), (1, 0.0, -1.0), (1, 0.0, 0.0), (1, 0.0, 1.0)}
    assert box.tolist() == sorted(box.tolist())


def test_footprint_box_loss_weighs_each_box_as_one_whatever_its_size() -> None:
    from sct_core.loss import footprint_box_loss

    tgt = {"centre": torch.zeros(4, 3), "dims": torch.ones(4, 3), "yaw": torch.zeros(4)}
    centre = torch.zeros(4, 3)
    centre[:, 0] = 0.5  # each pair off by 0.5 m in x
    pred = {"centre": centre.requires_grad_(), "dims": torch.ones(4, 3), "yaw": torch.full((4,), math.pi)}
    # Box 0 covers three pixels, box 1 one: both weigh 1, so the sum is twice one pair's BL1 of 0.5.
    loss = footprint_box_loss(pred, tgt, torch.tensor([0, 0, 0, 1]))
    assert loss.item() == pytest.approx(2 * bl1_reference(0.5), rel=1e-5)
    loss.backward()
    assert pred["centre"].grad[3, 0] == pytest.approx(3 * pred["centre"].grad[0, 0].item(), rel=1e-5)
    halved = footprint_box_loss(pred, tgt, torch.tensor([0, 0, 0, 1]), torch.tensor([1.0, 0.5]))
    assert halved.item() == pytest.approx(1.5 * bl1_reference(0.5), rel=1e-5)
    empty = footprint_box_loss(
        {k: v[:0] for k, v in pred.items()}, {k: v[:0] for k, v in tgt.items()}, box=torch.zeros(0, dtype=torch.long)
    )
    assert empty.item() == 0.0
