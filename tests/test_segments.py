"""The segment reductions (sct_core.segments) against plain loops and torch.segment_reduce, and runs of sets
(set_ranges) with the reductions that use them: cut into runs or not, the same bits."""

from __future__ import annotations

import pytest
import torch

import sct_core.boxfit as boxfit
import sct_core.crop as crop
import sct_core.segments as segments
from sct_core.crop import Crops, nearest_cluster, point_clusters
from sct_core.segments import segment_bounds, segment_sum, set_ranges


def _pairs(lengths: list[int], n_points: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    set_id = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    return set_id, torch.randint(0, n_points, (set_id.numel(),), generator=g)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    ("n_sets", "most", "inner"), [(9, 4, (5,)), (2000, 60, (4, 3)), (3, 20000, ()), (40, 500, (90,))]
)
def test_segment_sums_are_segment_reduce_s_bits(
    monkeypatch: pytest.MonkeyPatch, n_sets: int, most: int, inner: tuple[int, ...], dtype: torch.dtype
) -> None:
    """The CSR product adds each segment's rows in order from 0, as segment_reduce does: equal bit for bit, on values
    over six orders of magnitude (where another order of the additions would round differently)."""
    monkeypatch.setattr(segments, "_CSR_FROM", 1)  # the product at every size
    g = torch.Generator().manual_seed(n_sets)
    lengths = torch.randint(0, most, (n_sets,), generator=g)
    lengths[0] = 0  # an empty segment sums to 0
    n = int(lengths.sum())
    scale = torch.logspace(-3, 3, n, dtype=dtype)[torch.randperm(n, generator=g)]
    values = torch.randn(n, *inner, generator=g, dtype=dtype) * scale.view(-1, *[1] * len(inner))
    want = torch.segment_reduce(values, "sum", lengths=lengths, axis=0, unsafe=True)
    got = segment_sum(values, lengths)
    assert got.shape == (n_sets, *inner) and got.dtype == dtype
    assert torch.equal(got, want)
    assert torch.equal(got[0], torch.zeros(inner, dtype=dtype))
    assert torch.equal(segment_sum(values[:0], torch.zeros(3, dtype=torch.long)), torch.zeros(3, *inner, dtype=dtype))


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("inner", [(5,), (4, 3), (90,)])
def test_segment_bounds_equal_a_loop_over_segments_on_the_helper_thread_or_not(
    monkeypatch: pytest.MonkeyPatch, seed: int, inner: tuple[int, ...]
) -> None:
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(0, 6, (40,), generator=g)
    values = torch.randn(int(lengths.sum()), *inner, generator=g)
    want_lo = torch.stack([v.amin(0) if len(v) else torch.zeros(inner) for v in torch.split(values, lengths.tolist())])
    want_hi = torch.stack([v.amax(0) if len(v) else torch.zeros(inner) for v in torch.split(values, lengths.tolist())])
    for threaded_from in (1 << 30, 1):  # one reduction after the other; the max on the helper thread
        monkeypatch.setattr(segments, "_THREADED_FROM", threaded_from)
        lo, hi = segment_bounds(values, lengths)
        assert torch.equal(lo, want_lo) and torch.equal(hi, want_hi), threaded_from


def test_set_ranges_cut_consecutive_whole_sets_of_at_most_max_pairs() -> None:
    lengths = torch.tensor([3, 0, 4, 9, 1, 1, 0, 2])
    runs = set_ranges(lengths, 5, torch.device("cpu"))
    assert runs == [(0, 2, 0, 3), (2, 3, 3, 7), (3, 4, 7, 16), (4, 8, 16, 20)]  # the set of 9 alone
    assert set_ranges(lengths, 20, torch.device("cpu")) == [(0, 8, 0, 20)]
    assert set_ranges(lengths, 5, torch.device("cuda")) == [(0, 8, 0, 20)]  # a GPU takes the batch whole
    assert set_ranges(torch.zeros(0, dtype=torch.long), 5, torch.device("cpu")) == [(0, 0, 0, 0)]


@pytest.mark.parametrize("pca", ["ground", "3d"])
@pytest.mark.parametrize("centre", ["mean", "extent"])
def test_a_box_fit_in_runs_of_sets_is_the_fit_in_one_piece(
    monkeypatch: pytest.MonkeyPatch, pca: str, centre: str
) -> None:
    g = torch.Generator().manual_seed(0)
    positions = torch.randn(4, 500, 3, generator=g) * 5
    lengths = [int(n) for n in torch.randint(0, 40, (300,), generator=g)] + [900]  # empty sets, one large
    set_id, point = _pairs(lengths, 500, 1)
    fallback = torch.randn(len(lengths), 3, generator=g)
    whole = boxfit.fit_boxes(positions, set_id, point, len(lengths), fallback, pca, centre)
    monkeypatch.setattr(boxfit, "CHUNK_VALUES", 12 * 64)  # 64 pairs of 4 frames a run
    assert len(set_ranges(torch.tensor(lengths), 64, torch.device("cpu"))) > 50
    runs = boxfit.fit_boxes(positions, set_id, point, len(lengths), fallback, pca, centre)
    for name in ("centre", "dims", "ry", "n_points"):
        assert torch.equal(getattr(runs, name), getattr(whole, name)), name


def test_nearest_cluster_in_runs_of_sets_is_the_cut_in_one_piece(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(2)
    points = torch.rand(3000, 3, generator=g) * torch.tensor([20.0, 2.0, 20.0])
    centres = points[torch.randint(0, 3000, (200,), generator=g)]
    anchors = torch.tensor([[0.8, 1.8, 0.8], [1.9, 1.6, 4.6]])
    crops = crop.crop_cylinders(points, centres, anchors, by_point=False)
    labels = point_clusters(points, 0.3)
    whole = nearest_cluster(crops, points, centres, labels)
    monkeypatch.setattr(crop, "CHUNK_VALUES", 4 * 500)
    runs = nearest_cluster(Crops(crops.set_id, crops.point, crops.n_sets), points, centres, labels)
    assert whole.set_id.numel() < crops.set_id.numel()  # the clusters cut some sets
    assert torch.equal(runs.set_id, whole.set_id) and torch.equal(runs.point, whole.point)


def test_lshape_yaw_in_blocks_of_angles_is_the_yaw_of_all_angles_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(3)
    points = torch.randn(2000, 3, generator=g) * 4
    set_id, point = _pairs([int(n) for n in torch.randint(0, 60, (100,), generator=g)], 2000, 4)
    whole = boxfit.lshape_yaw(points, set_id, point, 100)
    monkeypatch.setattr(boxfit, "_LSHAPE_ELEMENTS", point.numel() * 7)  # blocks of 7 angles, the last shorter
    assert torch.equal(boxfit.lshape_yaw(points, set_id, point, 100), whole)
