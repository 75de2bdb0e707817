"""The strengths search solves its folds in one call: the same errors as one solve per fold."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lsfcorpus.synthesis.solve import SolveParams, solve_frames, temporal_chains
from lsfcorpus.synthesis.strengths import (
    _gap_frames,
    _stacked,
    held_out_error_mm,
    held_out_frames_error_mm,
    marker_folds,
)


@pytest.fixture
def take(toy, rng):
    """(rest, basis, targets): a smooth 120-frame take of the toy rig, noisy, 5 % missing."""
    v, _, deltas, markers = toy
    rest, basis = v[markers], deltas[:, markers]
    t = np.arange(120) / 100.0
    X = np.clip(0.5 + 0.5 * np.sin(2 * np.pi * np.outer(t, rng.uniform(0.3, 2.0, len(basis)))
                                   + rng.uniform(0, 6, len(basis))), 0.0, 1.0)
    targets = rest + np.einsum("fb,bmc->fmc", X, basis) + 0.2 * rng.normal(size=(120, *rest.shape))
    targets[rng.random(targets.shape[:2]) < 0.05] = np.nan
    return rest, basis, targets


def _rms(sq_n):
    sq = sum(s for s, _ in sq_n)
    n = sum(k for _, k in sq_n)
    return np.sqrt(sq / n), n


def test_marker_folds_in_one_call_equal_one_solve_per_fold(take):
    rest, basis, T = take
    b, m, _ = basis.shape
    folds = marker_folds(m, 4, seed=3)
    p = SolveParams(mode="sparse", tikhonov=0.01, l1=0.001)
    err, n = held_out_error_mm(T, rest, basis, p, folds)
    parts = []
    for fold in folds:
        masked = T.copy()
        masked[:, fold] = np.nan
        res = solve_frames(masked, rest, basis, None, p)
        pred = rest + (res.X[res.valid] @ basis.reshape(b, -1)).reshape(-1, m, 3)
        d2 = np.sum((T[res.valid][:, fold] - pred[:, fold]) ** 2, axis=-1)
        parts.append((np.nansum(d2), int(np.isfinite(d2).sum())))
    ref, n_ref = _rms(parts)
    assert n == n_ref > 0
    assert err == pytest.approx(ref, rel=1e-10)


def test_frame_folds_in_one_call_are_separate_chains_with_the_same_error(take):
    rest, basis, T = take
    b, m, _ = basis.shape
    p = SolveParams(mode="temporal", tikhonov=0.01, l1=0.001, temporal_s=0.02, admm_tol=1e-8,
                    admm_iter=20000)
    err, n = held_out_frames_error_mm(T, rest, basis, p, 4, 100.0)
    parts = []
    idx = np.arange(len(T))
    for k in range(4):
        out = idx[(idx % 4 == k) & (idx > 0) & (idx < len(T) - 1)]
        masked = T.copy()
        masked[out] = np.nan
        X = solve_frames(masked, rest, basis, None, replace(p, bridge_invalid=True),
                         rate=100.0).X[out]
        pred = rest + (X @ basis.reshape(b, -1)).reshape(-1, m, 3)
        d2 = np.sum((T[out] - pred) ** 2, axis=-1)
        parts.append((np.nansum(d2), int(np.isfinite(d2).sum())))
    ref, n_ref = _rms(parts)
    assert n == n_ref > 0
    assert err == pytest.approx(ref, rel=1e-6)


def test_stacked_blocks_are_cut_into_one_chain_each(take):
    _, _, T = take
    p = SolveParams(mode="temporal")
    gap = _gap_frames(p, 200.0)
    assert gap > p.temporal_gap_s * 200.0
    stack, rows = _stacked([T[:50], T[50:], T[:30]], gap)
    assert len(stack) == 120 + 30 + 2 * gap
    np.testing.assert_array_equal(stack[rows[1]], T[50:])
    assert np.isnan(stack[rows[0].stop:rows[1].start]).all()
    starts, ends = temporal_chains(np.isfinite(stack).any(axis=(1, 2)), 200.0, p.temporal_gap_s)
    assert len(starts) == 3
    for (a, e), r in zip(zip(starts, ends, strict=True), rows, strict=True):
        assert r.start <= a < e <= r.stop
    assert _gap_frames(replace(p, mode="sparse"), 200.0) == 0
