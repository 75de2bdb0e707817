"""The E-step over frame terms (:mod:`lsfcorpus.annotation.estep`): hmmlearn's numbers."""

from __future__ import annotations

import numpy as np
import pytest
from hmmlearn import _hmmc
from hmmlearn.hmm import GMMHMM

from lsfcorpus.annotation import _hmmlearn, estep
from lsfcorpus.annotation.emfit import initial_parameters
from lsfcorpus.annotation.emissions import logsumexp_axis, normalised_exp
from lsfcorpus.annotation.gmmhmm import make_model, model_parameters

_PARAMS = ("startprob_", "transmat_", "weights_", "means_", "covars_")


def _hmmlearn_fb(pi, A, lse, starts, ends):
    """hmmlearn's per-sequence log-space passes, posteriors and transition counts."""
    total, post = 0.0, np.empty_like(lse)
    start, trans = np.zeros(A.shape[0]), np.zeros_like(A)
    for a, b in zip(starts, ends, strict=True):
        lp, fwd = _hmmlearn.forward_log(pi, A, lse[a:b])
        bwd = _hmmlearn.backward_log(pi, A, lse[a:b])
        g = fwd + bwd
        post[a:b] = normalised_exp(g, logsumexp_axis(g, 1), 1)
        start += post[a]
        if b - a > 1:
            with np.errstate(under="ignore"):
                trans += np.exp(_hmmc.compute_log_xi_sum(fwd, A, bwd, lse[a:b]))
        total += lp
    return total, post, start, trans


@pytest.mark.parametrize("trial", range(20))
def test_scaled_forward_backward_equals_hmmlearns_log_space(trial):
    rng = np.random.default_rng(trial)
    nc, n = int(rng.integers(1, 7)), int(rng.integers(1, 300))
    lse = rng.normal(0, 40.0 if trial % 2 else 3.0, (n, nc))  # far-apart states included
    A = rng.dirichlet(np.ones(nc), nc)
    pi = rng.dirichlet(np.ones(nc))
    cuts = np.sort(rng.choice(np.arange(1, n), size=min(3, n - 1), replace=False))
    starts, ends = np.r_[0, cuts].astype(np.int64), np.r_[cuts, n].astype(np.int64)
    got = estep._forward_backward(pi, A, lse, starts, ends)
    ref = _hmmlearn_fb(pi, A, lse, starts, ends)
    assert got[0] == pytest.approx(ref[0], rel=1e-12)
    for a, b in zip(got[1:], ref[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("gap", [1e4, 690.0])
def test_forward_backward_falls_back_to_log_space_when_a_frame_is_unreachable(gap):
    """A frame only an unreachable state can emit: the scaled normaliser vanishes (or falls
    towards the subnormals, where it would lose precision), the sequence is redone in log
    space and gives hmmlearn's result."""
    pi, A = np.array([0.5, 0.5]), np.array([[0.9, 0.1], [0.0, 1.0]])
    lse = np.zeros((8, 2))
    lse[:4, 1] = -gap  # the path must stay in state 0 ...
    lse[5, 0] = -gap  # ... then move to 1, far below state 0 earlier
    starts, ends = np.array([0]), np.array([8])
    got = estep._forward_backward(pi, A, lse, starts, ends)
    ref = _hmmlearn_fb(pi, A, lse, starts, ends)
    assert got[0] == pytest.approx(ref[0], rel=1e-12)
    np.testing.assert_allclose(got[1], ref[1], atol=1e-12)


def _sequences(rng, nf=4):
    return [rng.normal(size=(int(rng.integers(20, 60)), nf)) + rng.normal(0, 2, nf)
            for _ in range(5)]


def _stock(fast):
    stock = GMMHMM(n_components=fast.n_components, n_mix=fast.n_mix,
                   covariance_type=fast.covariance_type, init_params="")
    stock.n_features = fast.means_.shape[-1]
    for k, v in model_parameters(fast).items():
        setattr(stock, k, v.copy())
    return stock


@pytest.mark.parametrize("ct", ["diag", "full"])
@pytest.mark.parametrize("nf", [4, 24])
def test_fast_estep_and_its_updates_equal_stock_hmmlearn(rng, ct, nf):
    """Six EM iterations of stock hmmlearn GMMHMM; at each, the frame-terms E-step from the
    same parameters gives its log-likelihood, statistics and M-step updates to 1e-10. (Runs
    of 20-60 frames: with 5-40, a 24-feature full covariance of stock EM, which has no floor,
    became singular and, with OpenBLAS's Haswell kernels, failed hmmlearn's own check.)"""
    centres = rng.normal(0, 1.5, (6, nf))
    seqs = []
    for _ in range(9):  # runs of a few 'expressions', standardised-feature-like
        states = rng.integers(0, 6, int(rng.integers(3, 7)))
        seqs.append(np.concatenate([centres[s] + rng.normal(0, rng.uniform(0.2, 0.6, nf),
                                                            (int(rng.integers(20, 60)), nf))
                                    for s in states]))
    X, lengths = np.concatenate(seqs), [len(s) for s in seqs]
    p = initial_parameters(X, np.array(lengths), 4, 3, ct, 0, 0.01)
    stock = _stock(make_model(*(p[k] for k in _PARAMS), covariance_type=ct))
    stock._check()
    terms = estep.frame_terms(X, lengths, ct)
    for _ in range(6):
        fast = make_model(*(getattr(stock, k) for k in _PARAMS), covariance_type=ct)
        fast._check()
        stats, ll = estep.fast_estep(fast, terms)
        ref, ll_ref = stock._do_estep(X, lengths)
        assert ll == pytest.approx(ll_ref, rel=1e-10)
        for key in ("nobs", "start", "trans", "post_sum", "post_mix_sum", "m_n", "c_n"):
            big = np.abs(ref[key]).max()
            np.testing.assert_allclose(stats[key], ref[key], rtol=1e-10, atol=1e-10 * big,
                                       err_msg=key)
        fast._do_mstep(stats)
        stock._do_mstep(ref)
        for key in _PARAMS:
            want = getattr(stock, key)
            np.testing.assert_allclose(getattr(fast, key), want, rtol=1e-10,
                                       atol=1e-10 * np.abs(want).max(), err_msg=key)


@pytest.mark.parametrize("ct", ["diag", "full"])
def test_a_floored_fit_equals_the_fit_on_hmmlearns_estep(rng, ct):
    """EM with the covariance floor (for "full", each E-step reuses the eigendecomposition
    of the previous M-step's floor) equals EM whose E-step is hmmlearn's (implementation
    "scaling": its forward-backward, FastGMMHMM's chunked statistics), to 1e-10."""
    seqs = _sequences(rng, nf=6)
    X, lengths = np.concatenate(seqs), [len(s) for s in seqs]
    X[:, :3] *= 0.2  # three features vary less than the floor
    p = initial_parameters(X, np.array(lengths), 3, 2, ct, 0, 0.3)
    fits = []
    for implementation in ("log", "scaling"):
        m = make_model(*(p[k] for k in _PARAMS), covariance_type=ct, n_iter=8, tol=-np.inf,
                       covar_floor=0.3, repair=True, implementation=implementation)
        fits.append(m.fit(X, lengths))
    fast, ref = fits
    assert fast.repairs_["covars_floored"] > 0  # the floor is active
    np.testing.assert_allclose(fast.monitor_.history, ref.monitor_.history, rtol=1e-10)
    for key in _PARAMS:
        want = getattr(ref, key)
        np.testing.assert_allclose(getattr(fast, key), want, rtol=1e-9,
                                   atol=1e-10 * np.abs(want).max(), err_msg=key)
    assert getattr(fast, "_terms", None) is None and getattr(fast, "_eig_cache", None) is None
