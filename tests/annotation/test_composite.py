"""The composite model against eqs. 7-9, element by element."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation.composite import (
    build_composite,
    class_label,
    composite_startprob,
    composite_transmat,
    neutral_class,
)
from lsfcorpus.annotation.gmmhmm import make_model


def class_model(rng, n_states, n_mix=2, nf=3, ct="diag"):
    cov = {"diag": rng.uniform(0.1, 1, (n_states, n_mix, nf)),
           "spherical": rng.uniform(0.1, 1, (n_states, n_mix))}.get(ct)
    if ct == "full":
        a = rng.normal(size=(n_states, n_mix, nf, nf))
        cov = a @ np.swapaxes(a, -1, -2) / nf + 0.2 * np.eye(nf)
    return make_model(rng.dirichlet(np.ones(n_states)),
                      rng.dirichlet(np.ones(n_states), size=n_states),
                      rng.dirichlet(np.ones(n_mix), size=n_states),
                      rng.normal(size=(n_states, n_mix, nf)), cov, ct)


def test_composite_follows_equations_7_to_9(rng):
    sizes = {"joy": 2, "neutral_joy": 3, "anger": 1, "neutral_anger": 2}
    models = {name: class_model(rng, k) for name, k in sizes.items()}
    p_out = 0.05
    comp = build_composite(models, prob_out=p_out)
    n_class = len(models)
    pi_concat = np.concatenate([m.startprob_ for m in models.values()])
    owner = np.repeat(np.arange(n_class), list(sizes.values()))
    local = np.concatenate([np.arange(k) for k in sizes.values()])
    mlist = list(models.values())
    N = pi_concat.size
    assert comp.model.n_components == N == 8
    # eq. 7
    np.testing.assert_allclose(comp.model.startprob_, pi_concat / n_class, rtol=0, atol=1e-15)
    # eq. 8, element by element
    A = comp.model.transmat_
    for i in range(N):
        for j in range(N):
            if owner[i] != owner[j]:
                expect = p_out / (n_class - 1) * pi_concat[j]
            else:
                expect = (1 - p_out) * mlist[owner[i]].transmat_[local[i], local[j]]
            assert A[i, j] == pytest.approx(expect, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    # eq. 9: emissions unchanged, state by state
    for i in range(N):
        m = mlist[owner[i]]
        np.testing.assert_array_equal(comp.model.means_[i], m.means_[local[i]])
        np.testing.assert_array_equal(comp.model.covars_[i], m.covars_[local[i]])
        np.testing.assert_array_equal(comp.model.weights_[i], m.weights_[local[i]])
    assert comp.state_class.tolist() == [n for n, k in sizes.items() for _ in range(k)]
    assert comp.classes == list(sizes)
    X = rng.normal(size=(20, 3))
    ll = comp.model._compute_log_likelihood(X)
    for c, (_name, m) in enumerate(models.items()):
        np.testing.assert_allclose(ll[:, owner == c], m._compute_log_likelihood(X), rtol=1e-12)


def test_twelve_classes_rows_sum_to_one_for_the_paper_sizes(rng):
    emotions = ["joy", "surprise", "anger", "fear", "sadness", "disgust"]
    models = {}
    for e in emotions:
        models[e] = class_model(rng, 5, n_mix=2)
        models[neutral_class(e)] = class_model(rng, 5, n_mix=2)
    comp = build_composite(models, prob_out=0.01)
    assert comp.model.n_components == 60
    np.testing.assert_allclose(comp.model.transmat_.sum(axis=1), 1.0, atol=1e-12)
    # leaving a class: total probOut, spread as Pi_concat / (nbClass - 1)
    first = comp.model.transmat_[0]
    assert first[5:].sum() == pytest.approx(0.01)
    assert first[:5].sum() == pytest.approx(0.99)


def test_equation_functions_directly():
    pis = [np.array([0.25, 0.75]), np.array([1.0])]
    As = [np.array([[0.5, 0.5], [0.1, 0.9]]), np.array([[1.0]])]
    np.testing.assert_allclose(composite_startprob(pis), [0.125, 0.375, 0.5])
    A = composite_transmat(As, pis, 0.2)
    expect = np.array([[0.4, 0.4, 0.2], [0.08, 0.72, 0.2], [0.05, 0.15, 0.8]])
    np.testing.assert_allclose(A, expect)
    with pytest.raises(ValueError, match="at least 2 classes"):
        composite_transmat(As[:1], pis[:1], 0.2)


def test_bad_class_model_is_named(rng):
    good = class_model(rng, 2)
    bad = class_model(rng, 2)
    bad.transmat_ = np.array([[1.0, 0.0], [0.0, 0.0]])  # hmmlearn's all-zero row
    with pytest.raises(ValueError, match=r"class 'anger': transmat_ rows must sum to 1"):
        build_composite({"joy": good, "anger": bad})
    with pytest.raises(ValueError, match="at least 2 classes"):
        build_composite({"joy": good})
    with pytest.raises(ValueError, match="prob_out"):
        build_composite({"joy": good, "anger": good}, prob_out=1.5)


def test_mixture_padding_and_covariance_widening_keep_densities(rng):
    a = class_model(rng, 2, n_mix=3)
    b = class_model(rng, 3, n_mix=1)
    c = class_model(rng, 1, n_mix=2, ct="spherical")
    comp = build_composite({"joy": a, "neutral_joy": b, "fear": c})
    assert comp.model.n_mix == 3 and comp.model.covariance_type == "diag"
    assert comp.padded == {"joy": 0, "neutral_joy": 2, "fear": 1}
    X = rng.normal(size=(15, 3))
    ll = comp.model._compute_log_likelihood(X)
    np.testing.assert_allclose(ll[:, :2], a._compute_log_likelihood(X), rtol=1e-12)
    np.testing.assert_allclose(ll[:, 2:5], b._compute_log_likelihood(X), rtol=1e-12)
    np.testing.assert_allclose(ll[:, 5:], c._compute_log_likelihood(X), rtol=1e-12)
    d = class_model(rng, 2, n_mix=2, ct="full")
    comp = build_composite({"joy": a, "anger": d})
    assert comp.model.covariance_type == "full"
    ll = comp.model._compute_log_likelihood(X)
    np.testing.assert_allclose(ll[:, :2], a._compute_log_likelihood(X), rtol=1e-10)
    np.testing.assert_allclose(ll[:, 2:], d._compute_log_likelihood(X), rtol=1e-10)


def test_class_label_reads_neutral_classes_as_neutral(rng):
    assert [class_label(c) for c in ("joy", "neutral_joy", "neutral")] == ["joy", "neutral",
                                                                          "neutral"]
    comp = build_composite({"joy": class_model(rng, 1), "neutral_joy": class_model(rng, 2)})
    assert comp.state_label.tolist() == ["joy", "neutral", "neutral"]
