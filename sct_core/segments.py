"""Reductions over membership pairs (set, point) sorted by set, the form in which :mod:`sct_core.crop` returns its
cylinders and :mod:`sct_core.boxfit` fits them: sums and extremes per set, and runs of sets for the CPU.

A set's pairs are one contiguous run, so a per-set reduction is a segment reduction over ``lengths`` (S,), the
number of pairs of each set (``torch.bincount(set_id, minlength=S)``); every function here works on any device.
"""

from __future__ import annotations

import math

import torch


def segment_sum(values: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Sum of ``values`` (P, ...) over consecutive segments of ``lengths`` (S,) -> (S, ...); empty segments 0."""
    return torch.segment_reduce(values, "sum", lengths=lengths, axis=0, unsafe=True)


def segment_extreme(values: torch.Tensor, lengths: torch.Tensor, reduce: str) -> torch.Tensor:
    """Max or min of ``values`` (P, ...) over consecutive segments -> (S, ...); empty segments 0."""
    # Both ways give the same extremes (a max is exact). Measured on a 2-core CPU (torch 2.13): for rows of a few
    # values (a box's K+1 x 3 extents) segment_reduce is 4-7 times faster than scatter_reduce; for wide rows (the
    # 90 angles of lshape_yaw) scatter_reduce is 1.5 times faster.
    if math.prod(values.shape[1:]) <= 16:
        out = torch.segment_reduce(values, reduce, lengths=lengths, axis=0, unsafe=True)
        empty = (lengths == 0).view(-1, *([1] * (values.dim() - 1)))
        return out.masked_fill(empty, 0.0)
    seg = torch.repeat_interleave(torch.arange(len(lengths), device=values.device), lengths)
    index = seg.view(-1, *([1] * (values.dim() - 1))).expand_as(values)
    out = torch.zeros((len(lengths), *values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.scatter_reduce(0, index, values, {"max": "amax", "min": "amin"}[reduce], include_self=False)


def sorted_by_set(set_id: torch.Tensor, point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Membership pairs (P,) sorted by set (stable), as the segment reductions need; already sorted pairs pass."""
    if set_id.numel() > 1 and bool((set_id[1:] < set_id[:-1]).any()):
        order = torch.argsort(set_id, stable=True)
        set_id, point = set_id[order], point[order]
    return set_id, point


CHUNK_VALUES = 1 << 21
"""Floats of a (pairs, ...) temporary up to which a reduction over pairs runs in one piece on a CPU (8 MB): the
passes over a run's pairs then stay in the cache, and no temporary is large enough for the allocator to map it
afresh from the kernel. The dense mode's box fit of 1.8 M pairs x 4 frames in one piece takes twice as long on a
2-core CPU."""


def set_ranges(lengths: torch.Tensor, max_pairs: int, device: torch.device) -> list[tuple[int, int, int, int]]:
    """Consecutive sets cut into runs of at most ``max_pairs`` pairs (a larger set alone), for the reductions
    over pairs sorted by set: ``(first set, end set, first pair, end pair)`` of each run, from the (S,) pairs of
    each set. One run on a GPU, whose memory bandwidth suits the whole batch."""
    S = lengths.numel()
    total = int(lengths.sum()) if S else 0
    if device.type != "cpu" or total <= max_pairs:
        return [(0, S, 0, total)]
    ends = torch.cumsum(lengths, 0)
    runs, s0, p0 = [], 0, 0
    while s0 < S:
        s1 = max(s0 + 1, int(torch.searchsorted(ends, p0 + max_pairs, right=True)))  # at least one set
        p1 = int(ends[s1 - 1])
        runs.append((s0, s1, p0, p1))
        s0, p0 = s1, p1
    return runs
