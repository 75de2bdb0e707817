"""The shared run-length and NaN helpers (lsfcorpus.arrays) against brute-force loops."""

from __future__ import annotations

import doctest
import warnings

import numpy as np
import pytest

from lsfcorpus import arrays
from lsfcorpus.arrays import column_runs, label_runs, nanmedian, true_runs


def _loop_runs(mask, lengths=None):
    bounds = set(np.cumsum(lengths)[:-1].tolist()) if lengths is not None else set()
    out, start = [], None
    for i, v in enumerate(mask):
        if start is not None and (not v or i in bounds):
            out.append((start, i))
            start = None
        if v and start is None:
            start = i
    if start is not None:
        out.append((start, len(mask)))
    return out


def test_doctests() -> None:
    assert doctest.testmod(arrays).failed == 0


@pytest.mark.parametrize("seed", range(20))
def test_true_runs_matches_a_loop(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random(rng.integers(0, 60)) < 0.6
    s, e = true_runs(mask)
    assert list(zip(s.tolist(), e.tolist(), strict=True)) == _loop_runs(mask)
    if mask.size:
        cuts = np.sort(rng.integers(0, mask.size + 1, 3))
        lengths = np.diff(np.concatenate([[0], cuts, [mask.size]]))
        s, e = true_runs(mask, lengths)
        assert list(zip(s.tolist(), e.tolist(), strict=True)) == _loop_runs(mask, lengths)


def test_true_runs_refuses_bad_lengths_and_2d() -> None:
    with pytest.raises(ValueError, match="sum to"):
        true_runs(np.ones(4, bool), lengths=[2, 1])
    with pytest.raises(ValueError, match="1-D"):
        true_runs(np.ones((2, 2), bool))


def test_column_runs_matches_per_column_runs() -> None:
    mask = np.random.default_rng(3).random((40, 5)) < 0.5
    col, s, e = column_runs(mask)
    got = [(int(c), int(a), int(b)) for c, a, b in zip(col, s, e, strict=True)]
    want = [(j, a, b) for j in range(5) for a, b in _loop_runs(mask[:, j])]
    assert got == want


def test_label_runs_skips_missing_and_splits_changes() -> None:
    s, e, v = label_runs(["a", "a", float("nan"), None, "b", "a", "a"])
    assert (s.tolist(), e.tolist(), v.tolist()) == ([0, 4, 5], [2, 5, 7], ["a", "b", "a"])
    s, e, v = label_runs([])
    assert s.size == e.size == v.size == 0


def test_nanmedian_is_quiet_on_all_nan() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isnan(nanmedian([np.nan, np.nan]))
        out = nanmedian(np.array([[1.0, np.nan], [3.0, np.nan]]), axis=0)
    assert out[0] == 2.0 and np.isnan(out[1])
    assert nanmedian([1.0, np.nan, 5.0]) == 3.0
