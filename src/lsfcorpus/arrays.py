"""Array helpers every wing uses: run lengths of masks and labels, quiet NaN statistics.

One home per concept (issue 15): a wing that needs the runs of a mask or of a label
sequence, or a median that ignores NaN without warning, imports it from here instead
of writing its own. The module imports numpy and pandas only, so any wing may use it
without breaking the one-way flow io → synthesis → annotation → corpus → report.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

__all__ = ["column_runs", "label_runs", "nanmedian", "true_runs"]


def true_runs(mask: Any, lengths: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Half-open ``(starts, stops)`` frame ranges of the runs of True in a 1-D ``mask``.

    ``lengths`` (hmmlearn's sequence lengths, summing to ``mask.size``) splits runs at
    sequence boundaries, so no run crosses from one take into the next.

    Examples
    --------
    >>> s, e = true_runs(np.array([True, True, False, True]))
    >>> s.tolist(), e.tolist()
    ([0, 3], [2, 4])
    >>> s, e = true_runs(np.array([True, True, True, True]), lengths=[3, 1])
    >>> s.tolist(), e.tolist()
    ([0, 3], [3, 4])
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 1:
        raise ValueError(f"mask must be 1-D (n_frames,), got shape {mask.shape}")
    n = mask.size
    new_seq = np.zeros(n, dtype=bool)  # frame i starts a new sequence
    if lengths is not None:
        lengths = np.asarray(lengths, dtype=np.int64)
        if lengths.sum() != n or (lengths < 0).any():
            raise ValueError(f"lengths {lengths.tolist()} must be non-negative and sum to "
                             f"the {n} frames")
        bounds = np.cumsum(lengths)[:-1]
        new_seq[bounds[bounds < n]] = True
    prev = np.concatenate([[False], mask[:-1]]) & ~new_seq
    nxt = np.concatenate([mask[1:], [False]]) & ~np.concatenate([new_seq[1:], [False]])
    return np.flatnonzero(mask & ~prev), np.flatnonzero(mask & ~nxt) + 1


def column_runs(mask: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of True down each column of a 2-D ``(n_frames, n_columns)`` mask.

    Returns ``(column, start, stop)`` arrays, one entry per run, ordered by column then
    start; ranges are half-open.

    Examples
    --------
    >>> c, s, e = column_runs(np.array([[True, False], [False, True], [True, True]]))
    >>> c.tolist(), s.tolist(), e.tolist()
    ([0, 0, 1], [0, 2, 1], [1, 3, 3])
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (n_frames, n_columns), got shape {mask.shape}")
    f, m = mask.shape
    pad = np.zeros((f + 2, m), dtype=np.int8)
    pad[1:-1] = mask
    d = np.diff(pad, axis=0).T  # (m, f + 1)
    col, start = np.nonzero(d == 1)
    _, stop = np.nonzero(d == -1)  # row-major: per column, starts and stops alternate
    return col, start, stop


def label_runs(labels: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of identical labels, skipping missing ones (None or NaN).

    Returns half-open ``starts, stops`` (int) and the label ``values`` (object) of each run.

    Examples
    --------
    >>> s, e, v = label_runs(["a", "a", None, "b", "b", "a"])
    >>> s.tolist(), e.tolist(), v.tolist()
    ([0, 3, 5], [2, 5, 6], ['a', 'b', 'a'])
    """
    if isinstance(labels, pd.Series | pd.Categorical):
        labels = np.asarray(labels, dtype=object)
    a = np.asarray(list(labels) if not isinstance(labels, np.ndarray) else labels, dtype=object)
    if a.ndim != 1:
        raise ValueError(f"labels must be 1-D (n_frames,), got shape {a.shape}")
    if a.size == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, object)
    codes, uniques = pd.factorize(pd.Series(a, dtype=object), use_na_sentinel=True)
    change = np.flatnonzero(np.diff(codes) != 0) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [a.size]])
    keep = codes[starts] >= 0
    starts, stops = starts[keep], stops[keep]
    return starts, stops, np.asarray(uniques, dtype=object)[codes[starts]]


def nanmedian(x: Any, axis: int | None = None) -> Any:
    """``np.nanmedian`` that gives NaN for an all-NaN slice without a RuntimeWarning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = np.nanmedian(np.asarray(x, dtype=np.float64), axis=axis)
    return float(out) if axis is None else out
