"""The structured passes of lsfcorpus.annotation.passes against hmmlearn's dense passes.

The sparse passes (duration chains) must give hmmlearn's lattices to the bit and its Viterbi
path, tie rules included; the block passes (the composite, eq. 8) its Viterbi path and
lattice to the bit and its forward / backward lattices to rounding. The decoders built on
them (duration decoding, the composite's posteriors, temperature fitting) must give what the
dense computations they replaced gave.
"""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation import _hmmlearn, blockpasses, passes
from lsfcorpus.annotation.composite import composite_startprob, composite_transmat
from lsfcorpus.annotation.durations import (
    DurationModel,
    _label_chain,
    duration_decode,
    fit_temperature,
    min_duration_viterbi,
    tempered,
)
from lsfcorpus.annotation.emissions import MixtureChain, logsumexp_axis, viterbi_with_posteriors


def _random_sparse(rng, n, density):
    A = rng.random((n, n)) * (rng.random((n, n)) < density)
    A[np.arange(n), rng.integers(0, n, n)] += 0.1  # every row leaves somewhere
    A /= A.sum(axis=1, keepdims=True)
    pi = rng.random(n) * (rng.random(n) < 0.7)  # some states cannot start
    pi[0] += 0.1
    return pi / pi.sum(), A


def _frameprob(rng, n_frames, n, ties):
    lp = rng.normal(0.0, 3.0, (n_frames, n))
    return np.round(lp) if ties else lp  # integer scores make equal path scores common


@pytest.mark.parametrize("trial", range(40))
def test_sparse_passes_are_hmmlearns_to_the_bit(trial):
    rng = np.random.default_rng(trial)
    n = int(rng.integers(1, 30))
    pi, A = _random_sparse(rng, n, rng.uniform(0.05, 0.6))
    lp = _frameprob(rng, int(rng.integers(1, 150)), n, ties=trial % 3 == 0)
    ref = _hmmlearn.viterbi_forward_backward(pi, A, lp)
    got = passes.viterbi_forward_backward(passes.SparseTransitions.from_dense(pi, A), lp)
    assert got[0] == ref[0] and got[2] == ref[2]
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_array_equal(got[3], ref[3])
    np.testing.assert_array_equal(got[4], ref[4])


def test_sparse_viterbi_ties_and_impossible_frames_as_hmmlearn():
    """Equal path scores: the last state of the path is the first best, the backtrack keeps
    the last predecessor among equals; a frame no reachable state can emit gives hmmlearn's
    (arbitrary but fixed) path too."""
    pi = np.array([0.5, 0.5, 0.0])
    A = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
    trans = passes.SparseTransitions.from_dense(pi, A)
    impossible = np.zeros((4, 3))
    impossible[2, :2] = -np.inf  # frame 2: only state 2 could emit it, and it is unreachable
    for lp in (np.zeros((6, 3)), impossible):
        ref = _hmmlearn.viterbi(pi, A, lp)
        got = passes.viterbi(trans, lp)
        assert got[0] == ref[0]
        np.testing.assert_array_equal(got[1], ref[1])


def test_sparse_structure_and_shape_errors():
    pi, A = np.array([1.0, 0.0]), np.array([[0.9, 0.1], [0.0, 1.0]])
    trans = passes.SparseTransitions.from_dense(pi, A)
    assert trans.nnz == 3 and trans.n_states == 2
    assert trans.pred_state[trans.pred_ptr[1]:trans.pred_ptr[2]].tolist() == [0, 1]
    with pytest.raises(ValueError, match="shape"):
        passes.SparseTransitions.from_dense(pi, np.eye(3))
    with pytest.raises(ValueError, match="log_frameprob"):
        passes.viterbi(trans, np.zeros((4, 3)))


def _dense_duration_decode(model, log_score, log_prior=None):
    """duration_decode as it was: hmmlearn's dense passes over the expanded chain."""
    pi, A, owner = _label_chain(model, log_prior)
    _, path, ll, fwd, bwd = _hmmlearn.viterbi_forward_backward(
        pi, A, np.ascontiguousarray(log_score[:, owner]))
    g = fwd + bwd
    g = g - logsumexp_axis(g, axis=1)[:, None]
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    return owner[np.asarray(path)], np.logaddexp.reduceat(g, starts, axis=1), float(ll)


@pytest.mark.parametrize("seed", range(6))
def test_duration_decode_equals_the_dense_chain(seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 8))
    model = DurationModel([f"l{i}" for i in range(k)], rng.integers(1, 25, k),
                          rng.uniform(0.8, 0.99, k), 50.0)
    truth = np.repeat(rng.integers(0, k, 12), rng.integers(5, 40, 12))
    score = np.where(truth[:, None] == np.arange(k), 0.0, -2.0) + rng.normal(0, 1.5,
                                                                           (truth.size, k))
    prior = np.log(rng.dirichlet(np.ones(k))) if seed % 2 else None
    path, post, ll = duration_decode(model, score, prior)
    ref_path, ref_post, ref_ll = _dense_duration_decode(model, score, prior)
    np.testing.assert_array_equal(path, ref_path)
    assert ll == ref_ll  # the forward lattice is hmmlearn's, bit for bit
    np.testing.assert_allclose(np.exp(post), np.exp(ref_post), rtol=0, atol=1e-12)
    finite = np.isfinite(ref_post)
    np.testing.assert_array_equal(np.isfinite(post), finite)
    np.testing.assert_allclose(post[finite], ref_post[finite], rtol=1e-12, atol=1e-9)
    again = duration_decode(model, score, prior)  # deterministic
    np.testing.assert_array_equal(again[1], post)


def test_min_duration_viterbi_equals_the_dense_chain(rng):
    lp = rng.normal(0, 2, (300, 3))
    A = np.array([[0.9, 0.05, 0.05], [0.1, 0.8, 0.1], [0.2, 0.2, 0.6]])
    start = np.array([0.2, 0.5, 0.3])
    from lsfcorpus.annotation.durations import _expanded_chain

    d = np.array([4, 1, 7])
    pi, big, owner = _expanded_chain(start, A, d)
    ref_lp, ref = _hmmlearn.viterbi(pi, big, np.ascontiguousarray(lp[:, owner]))
    got_lp, got = min_duration_viterbi(start, A, lp, d)
    assert got_lp == ref_lp
    np.testing.assert_array_equal(got, owner[np.asarray(ref)])


def test_group_log_posteriors_keep_far_groups_finite(rng):
    fwd = rng.normal(0, 300, (50, 9))
    bwd = rng.normal(0, 300, (50, 9))
    fwd[:, 3:5] -= 2000.0  # a group far below the rest: finite, not -inf
    starts = np.array([0, 3, 5])
    g = fwd + bwd
    ref = np.logaddexp.reduceat(g - logsumexp_axis(g, axis=1)[:, None], starts, axis=1)
    got = passes.group_log_posteriors(fwd, bwd, starts)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)


def _composite(rng, n_classes, sizes, left_right=False):
    tms, sps = [], []
    for s in sizes[:n_classes]:
        if left_right:  # a class entered at its first state and walked through
            A = np.diag(np.full(s, 0.8)) + np.diag(np.full(s - 1, 0.2), 1)
            A[-1, -1] = 1.0
            p = np.eye(s)[0]
        else:
            A = rng.random((s, s)) * (rng.random((s, s)) < 0.7) + 0.5 * np.eye(s)
            p = rng.random(s) * (rng.random(s) < 0.7)
            p[0] += 0.1
        tms.append(A / A.sum(axis=1, keepdims=True))
        sps.append(p / p.sum())
    lab = np.repeat(np.arange(n_classes), sizes[:n_classes])
    return composite_startprob(sps), composite_transmat(tms, sps, 0.01), lab


@pytest.mark.parametrize("trial", range(30))
def test_block_passes_match_hmmlearn(trial):
    rng = np.random.default_rng(100 + trial)
    n_classes = int(rng.integers(2, 8))
    pi, A, lab = _composite(rng, n_classes, rng.integers(1, 6, n_classes),
                            left_right=trial % 3 == 0)
    spread = 1000.0 if trial % 2 else 3.0  # class emissions thousands of nats apart, as on
    lp = _frameprob(rng, int(rng.integers(1, 200)), A.shape[0], ties=trial % 5 == 0) * spread
    trans = blockpasses.BlockTransitions.from_dense(pi, A, lab)
    assert trans is not None
    ref = _hmmlearn.viterbi_forward_backward(pi, A, lp)
    got = blockpasses.block_viterbi_forward_backward(trans, lp)
    assert got[0] == ref[0]  # the Viterbi lattice is hmmlearn's to the bit
    np.testing.assert_array_equal(got[1], ref[1])
    assert got[2] == pytest.approx(ref[2], rel=1e-13)
    for a, b in ((got[3], ref[3]), (got[4], ref[4])):
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b))  # nothing underflows
        f = np.isfinite(b)
        np.testing.assert_allclose(a[f], b[f], rtol=1e-13, atol=1e-9)


def test_block_structure_refused_when_exits_depend_on_the_source():
    tms = [np.array([[0.9, 0.1], [0.2, 0.8]]), np.array([[1.0]]), np.full((2, 2), 0.5)]
    sps = [np.array([0.5, 0.5]), np.array([1.0]), np.array([0.3, 0.7])]
    A, pi = composite_transmat(tms, sps, 0.01), composite_startprob(sps)
    lab = np.repeat([0, 1, 2], [2, 1, 2])
    assert blockpasses.BlockTransitions.from_dense(pi, A, lab) is not None
    B = A.copy()
    B[1, 3] += 0.001  # row 1 enters state 3 differently from row 2
    B[1, 4] -= 0.001
    assert blockpasses.BlockTransitions.from_dense(pi, B, lab) is None
    assert blockpasses.BlockTransitions.from_dense(pi, A, np.array([0, 0, 1, 0, 2])) is None
    assert blockpasses.BlockTransitions.from_dense(pi, A, np.zeros(5)) is None  # one block


def test_viterbi_with_posteriors_blocks_equal_dense(rng):
    pi, A, lab = _composite(rng, 4, [3, 2, 3, 1])
    n = A.shape[0]
    chain = MixtureChain(pi, A, np.full((n, 2), 0.5), rng.normal(0, 2, (n, 2, 3)),
                         rng.uniform(0.5, 2.0, (n, 2, 3)), "diag")
    X = rng.normal(0, 2, (120, 3))
    dense = viterbi_with_posteriors(chain, X)
    block = viterbi_with_posteriors(chain, X, blocks=lab)
    assert block[0] == dense[0]
    np.testing.assert_array_equal(block[1], dense[1])
    np.testing.assert_allclose(block[2], dense[2], rtol=0, atol=1e-12)
    assert block[3] == pytest.approx(dense[3], rel=1e-13)


def test_mixture_chain_prepares_its_emissions_once(rng):
    n = 3
    chain = MixtureChain(np.full(n, 1 / n), np.full((n, n), 1 / n), np.ones((n, 1)),
                         rng.normal(size=(n, 1, 2)), np.ones((n, 1, 2)), "diag")
    X = rng.normal(size=(10, 2))
    first = chain._compute_log_likelihood(X)
    assert chain._prepare_emissions() is chain._prepare_emissions()
    with pytest.raises(ValueError, match="read-only"):
        chain.means_[0, 0, 0] = 5.0  # held parameters cannot change under the cache
    chain.means_ = chain.means_ + 1.0  # a new array is prepared again
    assert not np.allclose(chain._compute_log_likelihood(X), first)


def test_full_covariance_emissions_equal_whitening(rng):
    """The full-covariance densities, now an expanded quadratic form about a common centre,
    equal the direct whitening ``|L^-1 (x - mu)|^2`` to rounding; a near-singular component
    (precision above 1 / exact_var_below) is whitened directly."""
    n, nm, nf = 4, 3, 6
    a = rng.normal(size=(n, nm, nf, nf))
    cov = a @ np.swapaxes(a, -1, -2) + 0.05 * np.eye(nf)
    cov[1, 2] = np.diag(np.full(nf, 1e-10))  # near-singular: direct formula
    means = rng.normal(0, 3, (n, nm, nf))
    chain = MixtureChain(np.full(n, 1 / n), np.full((n, n), 1 / n),
                         rng.dirichlet(np.ones(nm), n), means, cov, "full")
    X = rng.normal(0, 3, (200, nf))
    X[:5] = means[1, 2] + 1e-6  # right at the narrow component
    got = chain._log_component_densities(X)
    chol = np.linalg.cholesky(cov)
    d = X[:, None, None, :] - means[None]
    y = np.linalg.solve(chol[None], d[..., None])[..., 0]
    ref = (np.log(chain.weights_)[None] - 0.5 * (y * y).sum(-1)
           - 0.5 * (nf * np.log(2 * np.pi)
                    + 2 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1))[None])
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-8)
    assert chain._prepare_emissions()["exact"].tolist() == [2 * n + 1]  # mixture-major index


def test_fit_temperature_equals_the_tempered_posteriors(rng):
    lp = [np.log(rng.dirichlet(np.full(5, 0.3), size=400)) for _ in range(3)]
    lp[1][:20, 2] = -2000.0  # floored at -700 as tempered() floors it
    truth = [rng.integers(-1, 5, 400) for _ in range(3)]
    t, nll = fit_temperature(lp, truth)
    z = np.concatenate(lp)
    y = np.concatenate(truth)
    for temp, value in nll.items():
        p = tempered(z[y >= 0], temp)[np.arange(int((y >= 0).sum())), y[y >= 0]]
        assert value == pytest.approx(float(-np.mean(np.log(np.maximum(p, 1e-12)))),
                                      rel=1e-12)
    assert t == min(nll, key=nll.get)


def test_label_index_maps_reference_labels():
    from lsfcorpus.annotation.annotators import _label_index

    ref = np.array(["joy", None, "neutral", "other", "anger", None], dtype=object)
    assert _label_index(ref, ["anger", "joy", "neutral"]).tolist() == [1, -1, 2, -1, 0, -1]
