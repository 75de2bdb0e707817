"""Actor-independent features stored with the model (issue 14, 2): each actor's coefficients
normalised by its own neutral pose and expression range; smoothing applied by annotate()."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from synth_annotation import make_corpus

from lsfcorpus.annotation.composite import build_composite
from lsfcorpus.annotation.decode import annotate
from lsfcorpus.annotation.discriminative import annotate_discriminative, train_discriminative
from lsfcorpus.annotation.features import (
    FeatureScaler,
    fit_actor_norm,
    fit_feature_scaler,
    smooth_features,
)
from lsfcorpus.annotation.gmmhmm import make_model
from lsfcorpus.annotation.persist import load_model, save_model
from lsfcorpus.io.tables import read_table, write_table


def _actor(rng, gain, offset, n=400):
    """Two shapes; neutral at ``offset``, peak at ``offset + gain``; phases known."""
    ph = np.array((["neutral"] * 100 + ["transition"] * 20 + ["peak"] * 80) * (n // 200),
                  dtype=object)
    level = np.where(ph == "peak", 1.0, np.where(ph == "transition", 0.5, 0.0))
    X = offset + gain * level[:, None] * np.array([1.0, 0.5]) + rng.normal(0, 0.01, (n, 2))
    return X, ph


def test_fit_actor_norm_neutral_pose_and_range(rng):
    X, ph = _actor(rng, gain=np.array([0.8, 0.4]), offset=np.array([0.1, 0.0]))
    X[5] = np.nan  # invalid frames are left out
    n = fit_actor_norm([X], [ph], normalise="range", range_quantile=50.0, range_floor=0.05)
    np.testing.assert_allclose(n.offset, [0.1, 0.0], atol=0.01)
    np.testing.assert_allclose(n.scale, [0.8, 0.2], atol=0.01)
    assert (n.n_neutral, n.n_peak) == (199, 160)
    only = fit_actor_norm([X], [ph], normalise="neutral")
    np.testing.assert_allclose(only.scale, 1.0)
    np.testing.assert_allclose(np.nanmean(only.apply(X[ph == "neutral"]), 0), 0.0, atol=0.01)
    tiny = fit_actor_norm([X * 1e-3], [ph], range_floor=0.05)
    np.testing.assert_allclose(tiny.scale, 0.05)  # a barely used shape is not blown up
    none = fit_actor_norm([X], [np.full(len(X), "transition", dtype=object)])
    assert (none.n_neutral, none.n_peak) == (0, 0)
    np.testing.assert_allclose(none.apply(X[:3]), X[:3])


def test_two_actors_with_different_morphology_get_the_same_features(rng):
    a = _actor(rng, gain=np.array([0.8, 0.4]), offset=np.array([0.1, 0.0]))
    b = _actor(rng, gain=np.array([0.3, 0.9]), offset=np.array([0.0, 0.05]))
    na, nb = (fit_actor_norm([X], [ph]) for X, ph in (a, b))
    pa, pb = na.apply(a[0]), nb.apply(b[0])
    peak = a[1] == "peak"
    np.testing.assert_allclose(pa[peak].mean(0), pb[peak].mean(0), atol=0.05)
    raw_gap = np.abs(a[0][peak].mean(0) - b[0][peak].mean(0)).max()
    assert raw_gap > 0.4


def test_prepare_needs_rate_and_actor_and_checks_the_rule(rng):
    X, ph = _actor(rng, gain=np.array([0.8, 0.4]), offset=np.array([0.1, 0.0]))
    norm = fit_actor_norm([X], [ph], normalise="range")
    sc = fit_feature_scaler([norm.apply(X)], smooth_s=0.02, normalise="range")
    with pytest.raises(ValueError, match="pass actor="):
        sc.prepare(X, rate=100.0)
    with pytest.raises(ValueError, match="frame rate"):
        sc.prepare(X, actor=norm)
    other = fit_actor_norm([X], [ph], normalise="range", range_quantile=50.0)
    with pytest.raises(ValueError, match="recompute"):
        sc.prepare(X, rate=100.0, actor=other)
    np.testing.assert_allclose(sc.prepare(X, 100.0, norm),
                               smooth_features(norm.apply(X), 100.0, 0.02))


def test_annotate_applies_the_stored_definition(rng, tmp_path):
    """A library caller decoding raw coefficients gets what the workflow gets: the features
    of the model (normalised, smoothed, scaled) without preparing them itself."""
    takes = [t for t in make_corpus(seed=3, actors=2, reps=2) if t.kind == "IE"][:4]
    phases = [np.where(t.manual == "neutral", "neutral",
                       np.where(pd.isna(t.manual), None, "peak")) for t in takes]
    norm = fit_actor_norm([t.X for t in takes], phases)
    rate = takes[0].rate
    prepared = [smooth_features(norm.apply(t.X), rate, 0.05) for t in takes]
    sc = fit_feature_scaler(prepared, smooth_s=0.05, normalise="range")
    y = [t.manual for t in takes]
    disc = train_discriminative(prepared, y, scaler=sc)
    X = takes[0].X
    ann = annotate_discriminative(disc, X, rate=rate, actor=norm)
    by_hand = FeatureScaler(sc.mean, sc.scale, sc.keep, standardise=sc.standardise)
    disc_hand = train_discriminative(prepared, y, scaler=by_hand)
    np.testing.assert_array_equal(ann.label, annotate_discriminative(disc_hand,
                                                                     prepared[0]).label)
    save_model(tmp_path / "n.npz", norm)
    save_model(tmp_path / "d.npz", disc)
    back = load_model(tmp_path / "d.npz")
    assert (back.scaler.smooth_s, back.scaler.normalise) == (0.05, "range")
    n2 = load_model(tmp_path / "n.npz")
    np.testing.assert_array_equal(n2.scale, norm.scale)
    np.testing.assert_array_equal(annotate_discriminative(back, X, rate=rate, actor=n2).label,
                                  ann.label)
    # the composite too: raw coefficients with rate and actor == prepared features, scaled
    k = sc.n_features_out
    m = {c: make_model(np.ones(1), np.ones((1, 1)), np.ones((1, 1)),
                       np.full((1, 1, k), mu), np.ones((1, 1, k)))
         for c, mu in (("joy", 1.0), ("neutral_joy", -0.5))}
    comp = build_composite(m, scaler=sc)
    np.testing.assert_array_equal(annotate(comp, X, rate=rate, actor=norm).label,
                                  annotate(comp, sc.transform(prepared[0]), scaled=True).label)
    with pytest.raises(ValueError, match="frame rate"):
        annotate(comp, X, actor=norm)


def _table(path, X, rate, extra=None, meta=None):
    shapes = [f"s{i}" for i in range(X.shape[1])]
    df = pd.DataFrame({f"bs_{s}": X[:, i] for i, s in enumerate(shapes)})
    for k, v in (extra or {}).items():
        df[k] = v
    write_table(path, df, {"rate": rate, "shapes": shapes, **(meta or {})})


def test_actor_norm_and_features_commands(rng, tmp_path):
    X, ph = _actor(rng, gain=np.array([0.8, 0.4]), offset=np.array([0.1, 0.0]))
    _table(tmp_path / "IE_joy.parquet", X, 100.0)
    _table(tmp_path / "seg.parquet", np.empty((len(X), 0)), 100.0, {"phase": ph},
           {"emotion": "joy"})
    run = [sys.executable, "-m", "lsfcorpus"]
    p = subprocess.run([*run, "actor-norm", "--coefficients", tmp_path / "IE_joy.parquet",
                        "--segments", tmp_path / "seg.parquet", "--actor", "a1",
                        "--normalise", "range", "--out", tmp_path / "a1.npz"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    norm = load_model(tmp_path / "a1.npz")
    assert norm.actor == "a1" and norm.n_peak == 160
    p = subprocess.run([*run, "features", "--coefficients", tmp_path / "IE_joy.parquet",
                        "--actor-norm", tmp_path / "a1.npz", "--smooth-s", "0.02",
                        "--normalise", "range", "--out", tmp_path / "scaler.npz"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    sc = load_model(tmp_path / "scaler.npz")
    assert (sc.smooth_s, sc.normalise) == (0.02, "range")
    np.testing.assert_allclose(sc.mean, smooth_features(norm.apply(X), 100.0, 0.02).mean(0))
    p = subprocess.run([*run, "features", "--coefficients", tmp_path / "IE_joy.parquet",
                        "--normalise", "range", "--out", tmp_path / "bad.npz"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "--actor-norm: 0 actor normalisations for 1 coefficient tables" in p.stderr
    assert not (tmp_path / "bad.npz").exists()
    assert read_table(tmp_path / "seg.parquet")[1]["emotion"] == "joy"


def test_an_actor_without_ie_takes_gets_the_identity_and_a_warning(rng, tmp_path):
    """An actor with SE takes only (no IE segmentation): one line says its coefficients are
    not normalised, and the identity of the right width is written (never a usage line)."""
    X, _ = _actor(rng, gain=np.array([0.8, 0.4]), offset=np.array([0.1, 0.0]))
    _table(tmp_path / "SE_joy.parquet", X, 100.0)
    p = subprocess.run([sys.executable, "-m", "lsfcorpus", "actor-norm", "--coefficients",
                        tmp_path / "SE_joy.parquet", "--actor", "a2", "--normalise", "range",
                        "--out", tmp_path / "a2.npz"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "a2: warning: no IE take" in p.stderr and "usage:" not in p.stderr
    norm = load_model(tmp_path / "a2.npz")
    np.testing.assert_array_equal(norm.offset, np.zeros(2))
    np.testing.assert_array_equal(norm.scale, np.ones(2))
    np.testing.assert_allclose(norm.apply(X), X)
