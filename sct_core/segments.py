"""Reductions over membership pairs (set, point) sorted by set, the form in which :mod:`sct_core.crop` returns its
cylinders and :mod:`sct_core.boxfit` fits them: sums and extremes per set, and runs of sets for the CPU.

A set's pairs are one contiguous run, so a per-set reduction is a segment reduction over ``lengths`` (S,), the
number of pairs of each set (``torch.bincount(set_id, minlength=S)``); every function here works on any device.
"""

from __future__ import annotations

import math
import os
import warnings
from concurrent.futures import ThreadPoolExecutor

import torch


def segment_sum(values: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Sum of ``values`` (P, ...) over consecutive segments of ``lengths`` (S,) -> (S, ...); empty segments 0.

    Floats are summed as the product of the (S, P) 0/1 CSR matrix of the segments with the (P, ...) values: its
    kernels add each segment's rows in order, from 0, as ``torch.segment_reduce`` does (the same bits: tests), but
    over all the cores and vector lanes, where segment_reduce's CPU kernel runs one element at a time on one core
    (1.9 ms against 0.3 for 173 k pairs x 12 values, 2-core CPU). Small inputs (the product's set-up costs
    ~70 us), other dtypes and empty ones go through segment_reduce.
    """
    P, S = values.shape[0], lengths.numel()
    if not values.is_floating_point() or values.numel() < _CSR_FROM or S == 0:
        return torch.segment_reduce(values, "sum", lengths=lengths, axis=0, unsafe=True)
    rows = lengths.new_zeros(S + 1)
    torch.cumsum(lengths, 0, out=rows[1:])
    ones = torch.ones(P, dtype=values.dtype, device=values.device)
    with warnings.catch_warnings():  # torch's note that its CSR tensors are in beta: only their product is used
        warnings.simplefilter("ignore", UserWarning)
        members = torch.sparse_csr_tensor(
            rows, torch.arange(P, device=values.device), ones, size=(S, P), check_invariants=False
        )  # valid by construction: rows ascend from 0 to P, columns ascend
    return (members @ values.reshape(P, -1)).view(S, *values.shape[1:])


_CSR_FROM = 1 << 17
"""Values from which :func:`segment_sum` takes the CSR product (as fast as segment_reduce at ~10 k pairs x 12)."""


def segment_bounds(values: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Min and max of ``values`` (P, ...) over consecutive segments of ``lengths`` (S,) -> two (S, ...); empty
    segments 0.

    On a CPU the two reductions run at once, the max on a helper thread: segment_reduce's CPU kernel runs on one
    core, and torch releases the GIL inside it, so the other core would otherwise wait. A min or max is exact:
    the values are those of one reduction after the other (tests). 4.4 against 7.9 ms for 173 k pairs x 12 values,
    2-core CPU.
    """
    if values.device.type != "cpu" or values.numel() < _THREADED_FROM:
        return _segment_extreme(values, lengths, "min"), _segment_extreme(values, lengths, "max")
    hi = _helper().submit(_segment_extreme, values, lengths, "max")
    lo = _segment_extreme(values, lengths, "min")
    return lo, hi.result()


_THREADED_FROM = 1 << 20
"""Values from which :func:`segment_bounds` runs its max on the helper thread: the dense mode's reductions (2 M values
a run of sets) gain; the sampled mode's of a trained model (up to 0.4 M) lose, a frame 48 against 63 ms."""

_HELPER: tuple[int, ThreadPoolExecutor] | None = None


def _helper() -> ThreadPoolExecutor:
    """The process's helper thread (a forked child starts its own: its parent's thread is not in it)."""
    global _HELPER
    if _HELPER is None or _HELPER[0] != os.getpid():
        _HELPER = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="sct-segments"))
    return _HELPER[1]


def _segment_extreme(values: torch.Tensor, lengths: torch.Tensor, reduce: str) -> torch.Tensor:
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
