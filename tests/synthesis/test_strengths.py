"""The strengths search: its folds solved in one call give the same errors as one solve per
fold, and its rules (lowest error, one standard error) pick what they say."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.synthesis.solve import SolveParams, solve_frames, temporal_chains
from lsfcorpus.synthesis.strengths import (
    CV_RULES,
    _gap_frames,
    _pick,
    _stacked,
    choose_strengths,
    held_out_error_mm,
    held_out_fold_sums,
    held_out_frames_error_mm,
    held_out_grid_sums,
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


def test_the_grid_kernel_equals_one_solve_per_candidate(take):
    """The per-frame search solves every candidate in one kernel, each from its neighbour's
    solution and with shared normal equations: the same held-out sums as one
    held_out_fold_sums per candidate, with frames left invalid by a fold and both bounds
    active."""
    rest, basis, T = take
    T = T.copy()
    T[5, :-4] = np.nan  # 4 markers left: invalid once a fold takes one of them
    folds = marker_folds(basis.shape[1], 4, seed=3)
    grid_t, grid_l = (1e-3, 0.03, 1.0), (0.0, 1e-3, 0.1)
    p = SolveParams(mode="sparse", min_visible=4, l_sup=0.8)
    sq, n = held_out_grid_sums(T, rest, basis, p, folds, grid_t, grid_l)
    assert sq.shape == (9, 4) and n.shape == (4,)
    bound = 0
    for k, (t, lam) in enumerate((t, lam) for t in grid_t for lam in grid_l):
        ref_sq, ref_n = held_out_fold_sums(T, rest, basis, replace(p, tikhonov=t, l1=lam), folds)
        np.testing.assert_array_equal(n, ref_n)
        np.testing.assert_allclose(sq[k], ref_sq, rtol=1e-11)
        X = solve_frames(T, rest, basis, None, replace(p, tikhonov=t, l1=lam)).X
        bound |= (np.nanmax(X) == 0.8) << 1 | (np.nanmin(X) == 0.0)
    assert bound == 3  # both bounds were active somewhere
    seen = np.isfinite(T[..., 0])
    for k, fold in enumerate(folds):
        kept = seen.copy()
        kept[:, fold] = False
        ok = kept.sum(axis=1) >= 4
        assert n[k] == seen[ok][:, fold].sum()
    assert any(not (seen[5] & ~np.isin(np.arange(len(seen[5])), fold)).sum() >= 4
               for fold in folds)  # frame 5 is invalid in some fold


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


def test_fold_sums_are_the_pooled_error_split_by_fold(take):
    rest, basis, T = take
    folds = marker_folds(basis.shape[1], 4, seed=3)
    p = SolveParams(mode="sparse", tikhonov=0.01, l1=0.001)
    sq, n = held_out_fold_sums(T, rest, basis, p, folds)
    assert sq.shape == n.shape == (4,) and (n > 0).all()
    err, total = held_out_error_mm(T, rest, basis, p, folds)
    assert total == n.sum() and err == pytest.approx(np.sqrt(sq.sum() / n.sum()), rel=1e-12)
    # Each fold alone gives its own share.
    for k, fold in enumerate(folds):
        e1, n1 = held_out_error_mm(T, rest, basis, p, [fold])
        assert n1 == n[k] and e1 == pytest.approx(np.sqrt(sq[k] / n[k]), rel=1e-10)


def _candidates(errors: dict[tuple[float, float], list[float]], pooled=None):
    """(table, per-fold errors); the pooled error is the folds' mean unless given."""
    table = pd.DataFrame([{"tikhonov": t, "l1": l1, "cv_error_mm": float(np.mean(e))}
                          for (t, l1), e in errors.items()])
    if pooled is not None:
        table["cv_error_mm"] = pooled
    return table, np.array(list(errors.values()), dtype=float)


def test_one_se_takes_the_sparsest_candidate_the_folds_cannot_tell_from_the_best():
    base = np.array([1.0, 1.4, 0.8, 1.2, 1.1])
    table, fold_err = _candidates({
        (0.01, 0.0): list(base),                                       # the lowest
        (0.01, 0.01): list(base + np.array([0.01, -0.008, 0.012, -0.004, 0.0])),  # within
        (0.03, 0.01): list(base + 0.004 + np.array([0.01, -0.01, 0.01, -0.01, 0.0])),
        (0.01, 0.1): list(base + 0.05 + np.array([0.001, -0.001, 0.0, 0.001, -0.001])),
        (0.1, 0.0): list(base + np.array([0.001, -0.001, 0.0, 0.001, -0.001])),  # within
    })
    at, out = _pick(table, fold_err, "min")
    assert at == 0 and out.loc[0, "cv_excess_mm"] == 0.0 and out.loc[0, "cv_se_mm"] == 0.0
    at, out = _pick(table, fold_err, "one_se")
    # l1 0.1 is 0.05 mm worse on every fold: out. Within one SE: l1 0 at tikhonov 0.1 and
    # l1 0.01 at tikhonov 0.01 and 0.03; l1 first (sparsest), then the larger tikhonov.
    assert (out.loc[at, "tikhonov"], out.loc[at, "l1"]) == (0.03, 0.01)
    assert out.loc[3, "cv_excess_mm"] == pytest.approx(0.05)
    assert out.loc[3, "cv_excess_mm"] > out.loc[3, "cv_se_mm"]
    assert out.loc[2, "cv_excess_mm"] <= out.loc[2, "cv_se_mm"]
    assert out.loc[4, "cv_excess_mm"] <= out.loc[4, "cv_se_mm"]


def test_one_se_compares_the_pooled_excess_not_the_folds_mean():
    base = np.array([1.0, 1.4, 0.8, 1.2, 1.1])
    errors = {(0.01, 0.0): list(base),
              (0.01, 0.01): list(base + 0.004 + np.array([0.01, -0.01, 0.01, -0.01, 0.0]))}
    # The folds' mean excess (0.004) is within the SE (0.0045); a pooled excess of 0.006
    # (the pooled RMS weighs the folds by their samples) is not.
    table, fold_err = _candidates(errors, pooled=[1.1, 1.106])
    at, out = _pick(table, fold_err, "one_se")
    assert at == 0 and out.loc[1, "cv_excess_mm"] == pytest.approx(0.006)
    table, fold_err = _candidates(errors, pooled=[1.1, 1.104])
    assert _pick(table, fold_err, "one_se")[0] == 1


def test_one_se_ignores_a_fold_without_samples_and_a_candidate_without_error():
    table, fold_err = _candidates({(0.01, 0.0): [1.0, 1.2, 0.9], (0.01, 0.01): [1.0, 1.2, 0.9],
                                   (0.01, 0.1): [np.nan, np.nan, np.nan]})
    table.loc[2, "cv_error_mm"] = np.nan
    fold_err[1, 1] = np.nan
    at, out = _pick(table, fold_err, "one_se")
    assert at == 1 and np.isnan(out.loc[2, "cv_excess_mm"]) and out.loc[1, "cv_se_mm"] == 0.0


def test_choose_strengths_records_its_rule_and_the_lowest_error(take):
    rest, basis, T = take
    kw = dict(n_folds=4, max_frames=120, seed=1)
    lo = choose_strengths([T], [100.0], rest, basis, SolveParams(mode="sparse"), rule="min", **kw)
    se = choose_strengths([T], [100.0], rest, basis, SolveParams(mode="sparse"), rule="one_se",
                          **kw)
    assert (lo.rule, se.rule) == ("min", "one_se")
    assert choose_strengths([T], [100.0], rest, basis, SolveParams(mode="sparse"),
                            **kw).rule == "min"  # the default
    assert lo.cv_error_mm == lo.cv_error_min_mm == se.cv_error_min_mm <= se.cv_error_mm
    assert se.l1 >= lo.l1
    row = se.table[(se.table["tikhonov"] == se.tikhonov) & (se.table["l1"] == se.l1)].iloc[0]
    assert row["cv_excess_mm"] <= row["cv_se_mm"]
    assert se.to_dict()["rule"] == "one_se" and "cv_se_mm" in se.to_dict()["candidates"][0]
    with pytest.raises(ValueError, match="unknown strengths rule"):
        choose_strengths([T], [100.0], rest, basis, SolveParams(mode="sparse"), rule="lowest",
                         **kw)


def test_the_rules_are_the_schemas():
    from lsfcorpus.config import key_schema

    assert tuple(key_schema("solve.cv_rule")["enum"]) == CV_RULES
    assert key_schema("solve.cv_rule")["default"] == CV_RULES[0]
