"""Neural-guided sampling of output pixels (paper: "Sampling").

The pixels of the dense box image B~ are split by confidence at tau = 0.08 into a high set (kappa > tau) and a low
set (kappa <= tau); N/2 = 30 pixels are drawn uniformly from each (from the other set when one runs short, so N
pixels are drawn whenever B~ has N). Each drawn box then gets a robust confidence: the mean of its own confidence
and those of the 8 boxes of B~ whose centres are nearest to its centre in 3D. The robust value is what the loss
compares with the pseudo-GT confidence (docs/method.md), so its gradient reaches the neighbours too.

Batched torch, any device; the generator makes the draw reproducible.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Sample:
    """Drawn pixels: ``index`` (P,) flat index into the h * w output, ``high`` (P,) bool (from the high set)."""

    index: torch.Tensor
    high: torch.Tensor


def sample_pixels(
    kappa: torch.Tensor,
    n: int = 60,
    tau: float = 0.08,
    generator: torch.Generator | None = None,
) -> Sample:
    """Draw ``n`` pixels, ``n // 2`` from each side of ``tau``.

    Args:
        kappa: (h * w,) or (h, w) predicted confidences.
        n: N; ``n >= h * w`` returns every pixel (the dense mode).
        tau: the split threshold.
        generator: random generator (on the device of ``kappa``) for reproducible draws.
    """
    flat = kappa.detach().reshape(-1)
    total = flat.numel()
    high_mask = flat > tau
    if n >= total:
        idx = torch.arange(total, device=flat.device)
        return Sample(index=idx, high=high_mask)
    hi_idx = torch.nonzero(high_mask, as_tuple=True)[0]
    lo_idx = torch.nonzero(~high_mask, as_tuple=True)[0]
    want_hi = min(n // 2, hi_idx.numel())
    want_lo = min(n - want_hi, lo_idx.numel())
    want_hi = min(n - want_lo, hi_idx.numel())  # give back what the low set could not fill

    def draw(pool: torch.Tensor, k: int) -> torch.Tensor:
        if k == 0:
            return pool[:0]
        perm = torch.randperm(pool.numel(), generator=generator, device="cpu").to(pool.device)
        return pool[perm[:k]]

    chosen_hi = draw(hi_idx, want_hi)
    chosen_lo = draw(lo_idx, want_lo)
    index = torch.cat([chosen_hi, chosen_lo])
    high = torch.cat([torch.ones_like(chosen_hi, dtype=torch.bool), torch.zeros_like(chosen_lo, dtype=torch.bool)])
    return Sample(index=index, high=high)


BRUTE_PAIRS = 200_000
"""Query x centre pairs up to which :func:`knn_indices` compares every pair: above, the grid is faster (the
sampled mode's 60 queries of 23,104 centres: 3 ms against 10, 2-core CPU)."""


def _knn_bruteforce(queries: torch.Tensor, centres: torch.Tensor, kk: int, chunk: int = 2048) -> torch.Tensor:
    out = []
    for q0 in range(0, queries.shape[0], chunk):
        # Exact differences, not the |a|^2 + |b|^2 - 2ab expansion, whose float32 error (~1e-3 m) reorders ties.
        dist = torch.cdist(
            queries[q0 : q0 + chunk].float(), centres.float(), compute_mode="donot_use_mm_for_euclid_dist"
        )
        out.append(torch.topk(dist, kk, dim=1, largest=False).indices)
    return torch.cat(out) if out else torch.zeros((0, kk), dtype=torch.long, device=centres.device)


def knn_indices(
    queries: torch.Tensor, centres: torch.Tensor, k: int = 8, cell_m: float = 0.5, max_candidates: int = 20_000_000
) -> torch.Tensor:
    """(Q, k + 1) indices of the k + 1 nearest centres in 3D, exactly.

    Centres are binned on a ``cell_m`` grid over their first two coordinates; each query compares itself with the
    centres of its 3 x 3 cells only, which is exact whenever its (k+1)-th distance found is at most ``cell_m`` (no
    centre outside those cells can be nearer). The queries where that does not hold search again with cells twice
    as large. This keeps the dense mode (23,104 queries against 23,104 centres) at tens of milliseconds, whether
    the centres are spread evenly (an untrained model) or piled onto the objects (a trained one).

    Args:
        queries: (Q, 3) box centres of the drawn pixels.
        centres: (M, 3) all box centres of B~.
    """
    kk = min(k + 1, centres.shape[0])
    if queries.shape[0] == 0 or queries.shape[0] * centres.shape[0] <= BRUTE_PAIRS:
        return _knn_bruteforce(queries, centres, kk)
    q = queries.float()
    c = centres.float()
    dev = c.device
    origin = torch.minimum(q[:, :2].min(0).values, c[:, :2].min(0).values) - 2 * cell_m
    cc = torch.floor((c[:, :2] - origin) / cell_m).long()
    qc = torch.floor((q[:, :2] - origin) / cell_m).long()
    ny = int(max(cc[:, 1].max(), qc[:, 1].max())) + 3
    nx = int(max(cc[:, 0].max(), qc[:, 0].max())) + 3
    key = cc[:, 0] * ny + cc[:, 1]
    order = torch.argsort(key)
    starts = torch.searchsorted(key[order], torch.arange(nx * ny + 1, device=dev))
    off = torch.tensor([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)], device=dev)
    cells = (qc[:, None, :] + off[None]).clamp(min=0)
    cid = cells[..., 0] * ny + cells[..., 1]  # (Q, 9)
    lo, cnt = starts[cid], starts[cid + 1] - starts[cid]
    cum = torch.cumsum(cnt, dim=1)  # (Q, 9)
    total = cum[:, -1]
    result = torch.empty((q.shape[0], kk), dtype=torch.long, device=dev)
    exact = torch.zeros(q.shape[0], dtype=torch.bool, device=dev)
    # Queries in order of their candidate count, in chunks whose counts differ at most twofold (each row is padded
    # to its chunk's largest) and of at most ``max_candidates`` slots: a trained model piles its centres onto the
    # objects, and a crowded cell must not pad every query to its size.
    by_count = torch.argsort(total)
    counts = total[by_count]
    octave = torch.floor(torch.log2(counts.clamp(min=1).to(torch.float32))).long()
    edges = [0, *(torch.nonzero(octave[1:] != octave[:-1], as_tuple=True)[0] + 1).tolist(), q.shape[0]]
    chunks = []
    for a, b in itertools.pairwise(edges):
        cmax = max(int(counts[b - 1]), 1)
        step = max(1, max_candidates // cmax)
        chunks += [(by_count[q0 : min(q0 + step, b)], cmax) for q0 in range(a, b, step)]
    for rows, cmax in chunks:
        j = torch.arange(cmax, device=dev)[None, :].expand(rows.numel(), cmax).contiguous()
        run = torch.searchsorted(cum[rows], j, right=True).clamp(max=8)  # which of the 9 cells slot j falls in
        before = torch.gather(torch.nn.functional.pad(cum[rows], (1, 0))[:, :-1], 1, run)
        cand = order[(torch.gather(lo[rows], 1, run) + j - before).clamp(max=c.shape[0] - 1)]
        dist = torch.linalg.norm(c[cand] - q[rows, None, :], dim=-1)
        dist = torch.where(j < total[rows, None], dist, torch.full_like(dist, torch.inf))
        top = torch.topk(dist, min(kk, cmax), dim=1, largest=False)
        if top.indices.shape[1] == kk:
            result[rows] = torch.gather(cand, 1, top.indices)
            exact[rows] = top.values[:, -1] <= cell_m
    rest = torch.nonzero(~exact, as_tuple=True)[0]
    if rest.numel():
        # Queries whose neighbours lie farther than a cell (sparse regions) search again with cells twice as large,
        # until the cells span the centres (then every centre is a candidate: the full search).
        span = float((c[:, :2].max(0).values - c[:, :2].min(0).values).max())
        result[rest] = (
            knn_indices(q[rest], c, k, 2 * cell_m, max_candidates)
            if 2 * cell_m < span
            else _knn_bruteforce(q[rest], c, kk)
        )
    return result


def robust_confidence(kappa: torch.Tensor, centres: torch.Tensor, index: torch.Tensor, k: int = 8) -> torch.Tensor:
    """(P,) mean confidence of each drawn box and its k nearest boxes in 3D (differentiable in ``kappa``).

    The drawn box itself is always included, plus its k nearest other boxes.

    Args:
        kappa: (M,) confidences of all boxes of B~.
        centres: (M, 3) their centres.
        index: (P,) the drawn boxes.
    """
    if index.numel() == 0:
        return kappa[:0]
    with torch.inference_mode():  # the neighbours are chosen, not differentiated: no autograd bookkeeping
        nn = knn_indices(centres[index].detach(), centres.detach(), k + 1)  # k + 2 boxes: itself and k + 1 others
    nn = nn.clone()  # a normal tensor: the gather below saves it for the backward
    # Drop the box itself from its neighbour list (wherever it appears), keep its k nearest others.
    is_self = nn == index[:, None]
    order = torch.argsort(is_self.to(torch.int8), dim=1, stable=True)
    others = torch.gather(nn, 1, order)[:, :k]
    return (kappa[index] + kappa[others].sum(dim=1)) / (1 + others.shape[1])
