"""sct_core.sampling: the pixel sampling, the exact grid k-NN and the robust confidence."""

from __future__ import annotations

import pytest
import torch

from sct_core.sampling import _knn_bruteforce, knn_indices, robust_confidence, sample_pixels


def test_sampling_draws_half_from_each_set() -> None:
    kappa = torch.cat([torch.full((100,), 0.5), torch.full((200,), 0.01)])
    s = sample_pixels(kappa, 60, 0.08, torch.Generator().manual_seed(0))
    assert s.index.numel() == 60 and int(s.high.sum()) == 30
    assert bool((kappa[s.index[s.high]] > 0.08).all()) and bool((kappa[s.index[~s.high]] <= 0.08).all())
    assert len(set(s.index.tolist())) == 60
    again = sample_pixels(kappa, 60, 0.08, torch.Generator().manual_seed(0))
    assert torch.equal(s.index, again.index)
    untrained = sample_pixels(torch.full((300,), 0.01), 60)  # nothing above tau: all 60 from the low set
    assert untrained.index.numel() == 60 and not untrained.high.any()


def test_robust_confidence_is_the_mean_over_the_8_nearest() -> None:
    # A 5 x 5 grid of unit spacing: the centre's 8 nearest are its 8 grid neighbours.
    yy, xx = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    centres = torch.stack([xx.ravel(), yy.ravel(), torch.zeros(25)], dim=1)
    kappa = torch.arange(25.0, requires_grad=True)
    r = robust_confidence(kappa, centres, torch.tensor([12]))
    assert r.item() == pytest.approx(12.0)  # mean of 6, 7, 8, 11, 12, 13, 16, 17, 18
    r.sum().backward()
    assert kappa.grad is not None and int((kappa.grad > 0).sum()) == 9


def test_grid_knn_is_exact() -> None:
    g = torch.Generator().manual_seed(1)
    c = torch.rand(6000, 3, generator=g) * torch.tensor([37.5, 36.0, 0.5])
    c[:200] = c[:200] * 0.01 + 5.0  # a pile-up of centres on one object
    fast = knn_indices(c, c, 8)
    ref = _knn_bruteforce(c, c, 9)
    d_fast = torch.linalg.norm(c[fast] - c[:, None], dim=-1).sort(dim=1).values
    d_ref = torch.linalg.norm(c[ref] - c[:, None], dim=-1).sort(dim=1).values
    torch.testing.assert_close(d_fast, d_ref, atol=0.0, rtol=0.0)


def test_grid_knn_is_exact_where_centres_pile_up_and_where_they_are_sparse() -> None:
    """A trained model's box image: most centres piled onto a few objects, the rest spread more than a cell apart
    (the search widens its cells there), as many queries as centres (the dense mode)."""
    g = torch.Generator().manual_seed(2)
    piles = [torch.randn(800, 3, generator=g) * 0.2 + torch.tensor([8.0 * i, 3.0, -0.7]) for i in range(1, 5)]
    sparse = torch.rand(3000, 3, generator=g) * torch.tensor([40.0, 36.0, 0.3]) - torch.tensor([0.0, 18.0, 0.9])
    c = torch.cat([*piles, sparse])
    fast = knn_indices(c, c, 8)
    ref = _knn_bruteforce(c, c, 9)
    d_fast = torch.linalg.norm(c[fast] - c[:, None], dim=-1).sort(dim=1).values
    d_ref = torch.linalg.norm(c[ref] - c[:, None], dim=-1).sort(dim=1).values
    assert float(d_ref[:, -1].max()) > 1.0  # some queries need wider cells than the first
    torch.testing.assert_close(d_fast, d_ref, atol=0.0, rtol=0.0)
