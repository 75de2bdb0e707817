"""Feature scaling, constant dimensions, runs of valid frames, decimation."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation.features import (
    FeatureScaler,
    decimate,
    fit_feature_scaler,
    runs,
    split_runs,
    undecimate,
    valid_frames,
)


def test_runs_split_at_invalid_frames_and_sequence_boundaries():
    mask = np.array([True, True, False, True, True, True, False, False, True])
    assert runs(mask) == [(0, 2), (3, 6), (8, 9)]
    assert runs(mask, lengths=[4, 5]) == [(0, 2), (3, 4), (4, 6), (8, 9)]
    assert runs(np.zeros(3, dtype=bool)) == []
    with pytest.raises(ValueError, match="sum to"):
        runs(mask, lengths=[4, 4])


def test_split_runs_drops_nan_rows_and_short_runs():
    X = np.arange(20, dtype=float).reshape(10, 2)
    X[4] = np.nan
    mask = np.ones(10, dtype=bool)
    mask[8] = False
    parts = split_runs(X, mask, min_length=2)
    assert [p[:, 0].tolist() for p in parts] == [[0, 2, 4, 6], [10, 12, 14]]


def test_valid_frames_flags_any_nan():
    X = np.ones((4, 3))
    X[1, 2] = np.nan
    X[3, 0] = np.inf
    assert valid_frames(X).tolist() == [True, False, True, False]
    with pytest.raises(ValueError, match="n_frames, n_shapes"):
        valid_frames(np.ones(3))


def test_scaler_standardises_drops_constant_dims_and_keeps_nan_rows(rng):
    a = rng.normal(2.0, 3.0, (200, 4))
    a[:, 2] = 0.0  # never moves
    a[:, 3] = 0.5 + 1e-5 * rng.normal(size=200)  # below min_std
    b = a[:50].copy()
    b[10] = np.nan
    sc = fit_feature_scaler([a, b], standardise=True, min_std=1e-3)
    assert sc.keep.tolist() == [True, True, False, False]
    F = sc.transform(a)
    assert F.shape == (200, 2)
    train = np.concatenate([a, b[~np.isnan(b).any(1)]])
    Ft = sc.transform(train)
    np.testing.assert_allclose(Ft.mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(Ft.std(0), 1.0, rtol=1e-12)
    Fb = sc.transform(b)
    assert np.isnan(Fb[10]).all() and np.isfinite(np.delete(Fb, 10, 0)).all()
    raw = fit_feature_scaler([a], standardise=False)
    np.testing.assert_array_equal(raw.transform(a), a[:, :2])


def test_scaler_round_trips_through_dict_exactly(rng):
    sc = fit_feature_scaler([rng.random((30, 5))], names=list("abcde"))
    back = FeatureScaler.from_dict(sc.to_dict())
    X = rng.random((7, 5))
    np.testing.assert_array_equal(back.transform(X), sc.transform(X))
    assert back.names == list("abcde")


def test_scaler_errors():
    with pytest.raises(ValueError, match="constant"):
        fit_feature_scaler([np.zeros((10, 3))])
    sc = fit_feature_scaler([np.random.default_rng(0).random((10, 3))])
    with pytest.raises(ValueError, match=r"\(n_frames, 3\)"):
        sc.transform(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="same n_shapes"):
        fit_feature_scaler([np.zeros((4, 2)), np.zeros((4, 3))])


def test_decimate_then_undecimate_holds_values():
    x = np.arange(10)
    d = decimate(x, 3)
    assert d.tolist() == [0, 3, 6, 9]
    assert undecimate(d, 10, 3).tolist() == [0, 0, 0, 3, 3, 3, 6, 6, 6, 9]
    with pytest.raises(ValueError, match="positive"):
        decimate(x, 0)
