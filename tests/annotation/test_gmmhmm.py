"""FastGMMHMM against stock hmmlearn GMMHMM: same emissions, paths, likelihoods and EM."""

from __future__ import annotations

import numpy as np
import pytest
from hmmlearn.base import ConvergenceMonitor
from hmmlearn.hmm import GMMHMM

from lsfcorpus.annotation.gmmhmm import (
    FastGMMHMM,
    logsumexp_axis,
    make_model,
    model_parameters,
    viterbi_with_posteriors,
)

COV_TYPES = ("diag", "spherical", "full", "tied")


def random_params(rng, nc=4, nm=3, nf=5, ct="diag"):
    p = {
        "startprob": rng.dirichlet(np.ones(nc)),
        "transmat": rng.dirichlet(np.ones(nc) * 2, size=nc),
        "weights": rng.dirichlet(np.ones(nm), size=nc),
        "means": rng.normal(size=(nc, nm, nf)),
    }
    if ct == "diag":
        p["covars"] = rng.uniform(0.2, 1.0, (nc, nm, nf))
    elif ct == "spherical":
        p["covars"] = rng.uniform(0.2, 1.0, (nc, nm))
    elif ct == "full":
        a = rng.normal(size=(nc, nm, nf, nf))
        p["covars"] = a @ np.swapaxes(a, -1, -2) / nf + 0.3 * np.eye(nf)
    else:
        a = rng.normal(size=(nc, nf, nf))
        p["covars"] = a @ np.swapaxes(a, -1, -2) / nf + 0.3 * np.eye(nf)
    return p


def stock_from(fast: FastGMMHMM, **kw) -> GMMHMM:
    m = GMMHMM(n_components=fast.n_components, n_mix=fast.n_mix,
               covariance_type=fast.covariance_type, init_params="", **kw)
    m.n_features = fast.means_.shape[-1]
    for k, v in model_parameters(fast).items():
        setattr(m, k, v.copy())
    return m


def stock_em(model: GMMHMM, X, lengths, n_iter: int) -> list[float]:
    """hmmlearn's fit loop without ``_init`` (stock ``_init`` runs k-means even when
    ``init_params=""``, which only costs time here)."""
    model._check()
    history = []
    for _ in range(n_iter):
        stats, lp = model._do_estep(X, lengths)
        model._do_mstep(stats)
        history.append(lp)
    return history


def rel(a, b):
    return abs(a - b) / max(abs(a), abs(b))


@pytest.mark.parametrize("ct", COV_TYPES)
def test_emissions_path_and_likelihood_match_stock(rng, ct):
    p = random_params(rng, ct=ct)
    X = rng.normal(size=(300, 5)) * 1.5
    fast = make_model(**p, covariance_type=ct, chunk_size=64)
    stock = stock_from(fast)
    np.testing.assert_allclose(fast._compute_log_likelihood(X),
                               stock._compute_log_likelihood(X), rtol=1e-10, atol=1e-9)
    lp_f, path_f = fast.decode(X)
    lp_s, path_s = stock.decode(X)
    assert np.array_equal(path_f, path_s)
    assert rel(lp_f, lp_s) < 1e-6
    assert rel(fast.score(X), stock.score(X)) < 1e-6
    np.testing.assert_allclose(fast.predict_proba(X), stock.predict_proba(X), atol=1e-9)


@pytest.mark.parametrize("ct", COV_TYPES)
def test_em_iterations_match_stock(rng, ct):
    p = random_params(rng, ct=ct)
    X = rng.normal(size=(400, 5)) * 1.5
    lengths = [150, 250]
    fast = make_model(**p, covariance_type=ct, n_iter=4, tol=-np.inf)
    stock = stock_from(fast)
    fast.fit(X, lengths)
    history = stock_em(stock, X, lengths, 4)
    np.testing.assert_allclose(list(fast.monitor_.history), history, rtol=1e-9)
    for k, v in model_parameters(stock).items():
        np.testing.assert_allclose(getattr(fast, k), v, rtol=1e-7, atol=1e-10, err_msg=k)


def test_chunk_size_does_not_change_the_result(rng):
    p = random_params(rng, nc=3, nm=4, nf=6)
    X = rng.normal(size=(257, 6))
    a = make_model(**p, chunk_size=7)._compute_log_likelihood(X)
    b = make_model(**p, chunk_size=10_000)._compute_log_likelihood(X)
    c = make_model(**p, blas_threads=None)._compute_log_likelihood(X)
    np.testing.assert_allclose(a, b, rtol=1e-12)
    np.testing.assert_allclose(a, c, rtol=1e-12)


def test_zero_variance_dimension_matches_stock(rng):
    """A dimension that sits at exactly 0 with variance 0 (hmmlearn's degenerate case)."""
    p = random_params(rng, nc=2, nm=2, nf=4)
    p["means"][:, :, 3] = 0.0
    p["covars"][:, :, 3] = 0.0
    X = rng.normal(size=(50, 4))
    X[:, 3] = 0.0
    fast = make_model(**p)
    stock = stock_from(fast)
    a, b = fast._compute_log_likelihood(X), stock._compute_log_likelihood(X)
    assert np.isfinite(a).all()
    np.testing.assert_allclose(a, b, rtol=1e-10)


def test_zero_weight_components_are_ignored(rng):
    p = random_params(rng, nc=2, nm=3, nf=3)
    X = rng.normal(size=(40, 3))
    padded = {k: v.copy() for k, v in p.items()}
    padded["weights"] = np.concatenate([p["weights"], np.zeros((2, 1))], axis=1)
    padded["means"] = np.concatenate([p["means"], p["means"][:, :1] + 50], axis=1)
    padded["covars"] = np.concatenate([p["covars"], p["covars"][:, :1]], axis=1)
    a = make_model(**p)._compute_log_likelihood(X)
    b = make_model(**padded)._compute_log_likelihood(X)
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_logsumexp_axis_edge_cases():
    a = np.array([[0.0, -np.inf], [-np.inf, -np.inf], [1000.0, 1000.0], [0.0, -5000.0]])
    out = logsumexp_axis(a, axis=1)
    np.testing.assert_allclose(out[[0, 2, 3]], [0.0, 1000.0 + np.log(2), 0.0])
    assert out[1] == -np.inf


def _dead_state_model():
    """3 states, one of them far from every frame: it loses all responsibility in EM."""
    rng = np.random.default_rng(7)
    X = np.concatenate([rng.normal(0, 1, (100, 2)), rng.normal(5, 1, (100, 2))])
    means = np.array([[[0.0, 0.0]], [[5.0, 5.0]], [[1e4, 1e4]]])
    kw = dict(startprob=np.array([0.5, 0.5, 0.0]),
              transmat=np.array([[0.9, 0.1, 0.0], [0.1, 0.9, 0.0], [0.4, 0.3, 0.3]]),
              weights=np.ones((3, 1)), means=means, covars=np.ones((3, 1, 2)))
    return X, kw


def test_stock_gives_nan_for_a_dead_state_and_repair_keeps_it_finite():
    X, kw = _dead_state_model()
    stock = stock_from(make_model(**kw))
    with np.errstate(all="ignore"):
        stock_em(stock, X, None, 3)
    assert np.isnan(stock.weights_[2]).all()  # the failure mode the repair exists for

    fast = make_model(**kw, n_iter=3, tol=-np.inf, repair=True)
    fast.fit(X)
    assert fast.repairs_["dead_states"] > 0
    for k, v in model_parameters(fast).items():
        assert np.isfinite(v).all(), k
    np.testing.assert_allclose(fast.transmat_.sum(axis=1), 1.0)
    np.testing.assert_array_equal(fast.means_[2], kw["means"][2])  # kept previous


def test_covar_floor_holds_and_em_stays_monotone(rng):
    X = np.zeros((300, 3))
    X[:, 0] = rng.normal(0, 1, 300)  # dims 1, 2 constant: ML variance 0
    p = random_params(rng, nc=2, nm=2, nf=3)
    fast = make_model(**p, n_iter=20, tol=-np.inf, covar_floor=np.array([1e-2, 1e-3, 1e-4]),
                      repair=True)
    fast.fit(X)
    assert (fast.covars_ >= np.array([1e-2, 1e-3, 1e-4]) * (1 - 1e-12)).all()
    assert np.isclose(fast.covars_[..., 1].min(), 1e-3)
    h = np.array(fast.monitor_.history)
    assert (np.diff(h) >= -1e-8 * np.abs(h[1:])).all()
    assert fast.repairs_["covars_floored"] > 0


def test_eigenvalue_floor_for_full_covariances(rng):
    p = random_params(rng, nc=2, nm=1, nf=3, ct="full")
    X = np.zeros((200, 3))
    X[:, 0] = rng.normal(size=200)
    X[:, 1] = 2 * X[:, 0]  # rank-1 data
    fast = make_model(**p, covariance_type="full", n_iter=5, tol=-np.inf, covar_floor=1e-3,
                      repair=True)
    fast.fit(X)
    assert np.linalg.eigvalsh(fast.covars_).min() >= 1e-3 * (1 - 1e-9)


def test_viterbi_with_posteriors_matches_decode_and_score(rng):
    p = random_params(rng)
    X = rng.normal(size=(120, 5))
    m = make_model(**p)
    lp, states, post, ll = viterbi_with_posteriors(m, X)
    lp2, states2 = m.decode(X)
    assert np.array_equal(states, states2) and np.isclose(lp, lp2)
    assert np.isclose(ll, m.score(X))
    np.testing.assert_allclose(post.sum(axis=1), 1.0)


def test_hmmlearn_monitor_reports_converged_on_a_fall():
    """The hmmlearn behaviour our own check exists for (see test_train)."""
    mon = ConvergenceMonitor(tol=1e-2, n_iter=100, verbose=False)
    mon.history.extend([-10.0, -5.0, -6.0])
    mon.iter = 3
    assert mon.converged


# ---- decoding without hmmlearn's model classes -------------------------------------------

@pytest.mark.parametrize("ct", COV_TYPES)
def test_mixture_chain_decodes_exactly_as_fast_and_as_stock(rng, ct):
    """A MixtureChain made from a model's parameters gives its emissions, Viterbi path,
    posteriors and likelihood; against stock hmmlearn the path is the same."""
    from lsfcorpus.annotation.emissions import MixtureChain

    p = random_params(rng, ct=ct)
    fast = make_model(**p, covariance_type=ct)
    chain = MixtureChain(**p, covariance_type=ct)
    X = rng.normal(size=(300, 5))
    np.testing.assert_array_equal(chain._compute_log_likelihood(X),
                                  fast._compute_log_likelihood(X))
    a, b = viterbi_with_posteriors(chain, X), viterbi_with_posteriors(fast, X)
    assert a[0] == b[0] and a[3] == b[3]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    stock_lp, stock_path = stock_from(fast).decode(X)
    np.testing.assert_array_equal(a[1], stock_path)
    assert rel(a[0], stock_lp) < 1e-12


def test_mixture_chain_refuses_inconsistent_parameters(rng):
    from lsfcorpus.annotation.emissions import MixtureChain

    p = random_params(rng)
    with pytest.raises(ValueError, match=r"transmat_ must have shape \(4, 4\)"):
        MixtureChain(**{**p, "transmat": p["transmat"][:3]})
    with pytest.raises(ValueError, match="startprob_ rows must sum to 1"):
        MixtureChain(**{**p, "startprob": p["startprob"] * 2})
    with pytest.raises(ValueError, match="covariance_type must be one of"):
        MixtureChain(**p, covariance_type="banded")
