"""hmmlearn's ``GMMHMM`` with emissions and training statistics computed as matrix products.

Stock hmmlearn 0.3.3 evaluates the Gaussian log-densities of a ``GMMHMM`` by broadcasting
``X[:, None, :] - means`` state by state, and in the E-step it computes them a second time and
builds an ``(n_frames, n_states, n_mix, n_features)`` array of centred frames. For the paper's
composite model (60 states x 20 components, 53 blendshape coefficients) that dominates the cost.

:class:`FastGMMHMM` keeps hmmlearn's model, parameter layout (``startprob_``, ``transmat_``,
``weights_``, ``means_``, ``covars_``) and EM, and replaces only the arithmetic:

* diagonal / spherical: ``sum_d (x_d - mu_d)^2 / v_d`` is expanded into
  ``x^2 @ (1/v)^T - 2 x @ (mu/v)^T + const``, one BLAS product per chunk of frames, after
  centring frames and means on a common reference (which keeps cancellation small);
  components with a variance below ``exact_var_below`` (where the expansion would lose
  precision, e.g. hmmlearn's zero-variance dimensions) are computed by the direct formula;
* full / tied: frames are whitened with every component's inverse Cholesky factor in one
  product ``X @ [L_1^-T ... L_K^-T]``;
* the E-step reuses the per-component densities of the forward pass instead of recomputing
  them, and accumulates ``sum gamma x``, ``sum gamma x^2`` (or ``x x^T``) as products; for
  "diag" and "full" it is :mod:`lsfcorpus.annotation.estep`'s: the frames' products made
  once per fit, scaled forward-backward in numba, full precisions from the M-step's floor;
* components are held mixture-major internally (``j = m * n_components + s``), so that the
  log-sum-exp over mixture components reduces a middle axis (fast in NumPy); arguments of
  ``exp`` more than 700 below the maximum are clipped (their terms are below 1e-304 of the
  sum, and underflowing ``exp`` is about 20x slower);
* BLAS runs on one thread inside emissions and E-steps by default (``blas_threads``): the
  products are on blocks of a few hundred frames, and the workflow runs jobs side by side.

Measured (``benchmarks/bench_hmm.py``): identical Viterbi paths and log-likelihoods equal to
about 1e-15 relative versus stock; see the benchmark for the speed ratios.

Two opt-in additions for training (off by default, so that with defaults the model is stock
``GMMHMM`` arithmetic): an explicit covariance floor applied in the M-step (``covar_floor``;
hmmlearn ignores ``min_covar`` during fit, its issue #365) and repairs of degenerate
M-step results (``repair=True``: states or components that lost all responsibility keep their
previous parameters instead of becoming NaN, all-zero ``transmat_`` rows keep their previous
row). What was repaired is counted in ``repairs_``.

With Dirichlet priors (``startprob_prior``, ``transmat_prior``, ``weights_prior`` other than
1), EM maximises the log *posterior*, not the log-likelihood, and only the former is monotone:
the quantity monitored (``monitor_.history``) is then ``log p(X) + log_prior()`` (the
Dirichlet terms; with every prior at 1 it is exactly stock hmmlearn's log-likelihood), and the
plain log-likelihoods are kept in ``log_likelihood_history_``.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from hmmlearn.base import BaseHMM
from hmmlearn.hmm import GMMHMM

from lsfcorpus.annotation import _hmmlearn
from lsfcorpus.annotation.emissions import (  # noqa: F401  (re-exported: the public home)
    _TINY,
    MixtureChain,
    MixtureEmissions,
    blas_threads_limit,
    logsumexp_axis,
    normalised_exp,
    viterbi_with_posteriors,
)

#: Responsibility (in frames) below which a state or a mixture component counts as dead.
DEAD_RESPONSIBILITY = 1e-8


class FastGMMHMM(MixtureEmissions, GMMHMM):
    """Hidden Markov model with Gaussian-mixture emissions; hmmlearn's ``GMMHMM``, faster.

    Same constructor arguments, attributes and shapes as :class:`hmmlearn.hmm.GMMHMM`
    (``means_`` ``(n_components, n_mix, n_features)``; ``covars_`` ``(n_components, n_mix)``
    if "spherical", ``(n_components, n_mix, n_features)`` if "diag",
    ``(n_components, n_mix, n_features, n_features)`` if "full",
    ``(n_components, n_features, n_features)`` if "tied"), plus:

    Parameters
    ----------
    chunk_size : int
        Frames per block when computing emissions (bounds memory to about
        ``chunk_size * n_components * n_mix`` floats; times ``n_features`` for full/tied).
    covar_floor : float, (n_features,) float or None
        If set, after every M-step diagonal variances (or the eigenvalues of full/tied
        covariances) are raised to at least this value (per feature for "diag"). ``None``
        (default) is stock behaviour. The clamp is the exact constrained maximiser, so EM
        stays monotone.
    repair : bool
        If True, degenerate M-step results are repaired (see module docstring) and counted in
        ``repairs_``. False (default) is stock behaviour.
    exact_var_below : float
        Diagonal components with a variance below this are computed by the direct formula.
    blas_threads : int or None
        BLAS threads used for emissions and E-steps (default 1: the products are on blocks of
        a few hundred frames, where extra BLAS threads cost more than they give, and the
        workflow runs several jobs side by side). ``None`` leaves the process setting.

    Attributes
    ----------
    repairs_ : collections.Counter
        Counts of repairs made during the last ``fit``: ``dead_states``, ``dead_components``,
        ``zero_transmat_rows``, ``nonfinite_restored``, ``covars_floored``.
    log_likelihood_history_ : list of float
        ``log p(X)`` at each EM iteration of the last ``fit`` (``monitor_.history`` holds the
        monitored objective, which adds :meth:`log_prior`).
    """

    def __init__(
        self,
        n_components: int = 1,
        n_mix: int = 1,
        min_covar: float = 1e-3,
        startprob_prior: Any = 1.0,
        transmat_prior: Any = 1.0,
        weights_prior: Any = 1.0,
        means_prior: Any = 0.0,
        means_weight: Any = 0.0,
        covars_prior: Any = None,
        covars_weight: Any = None,
        algorithm: str = "viterbi",
        covariance_type: str = "diag",
        random_state: Any = None,
        n_iter: int = 10,
        tol: float = 1e-2,
        verbose: bool = False,
        params: str = "stmcw",
        init_params: str = "stmcw",
        implementation: str = "log",
        chunk_size: int = 512,
        covar_floor: float | None = None,
        repair: bool = False,
        exact_var_below: float = 1e-8,
        blas_threads: int | None = 1,
    ) -> None:
        super().__init__(
            n_components=n_components,
            n_mix=n_mix,
            min_covar=min_covar,
            startprob_prior=startprob_prior,
            transmat_prior=transmat_prior,
            weights_prior=weights_prior,
            means_prior=means_prior,
            means_weight=means_weight,
            covars_prior=covars_prior,
            covars_weight=covars_weight,
            algorithm=algorithm,
            covariance_type=covariance_type,
            random_state=random_state,
            n_iter=n_iter,
            tol=tol,
            verbose=verbose,
            params=params,
            init_params=init_params,
            implementation=implementation,
        )
        self.chunk_size = chunk_size
        self.covar_floor = covar_floor
        self.repair = repair
        self.exact_var_below = exact_var_below
        self.blas_threads = blas_threads

    # ------------------------------------------------------------------ training
    def _init(self, X: np.ndarray, lengths: Any = None) -> None:
        # Stock GMMHMM._init runs k-means (with the global NumPy RNG for small clusters) even
        # when no emission parameter is to be initialised; skip it in that case.
        if any(c in self.init_params for c in "mcw") or not all(
            hasattr(self, a) for a in ("weights_", "means_", "covars_")
        ):
            super()._init(X, lengths)
            return
        BaseHMM._init(self, X, lengths)
        self._init_covar_priors()
        self._fix_priors_shape()

    def fit(self, X: np.ndarray, lengths: Any = None) -> FastGMMHMM:
        """Estimate parameters by EM (hmmlearn's ``fit``); ``repairs_`` counts repairs.

        The frames' products that every E-step reuses (:mod:`lsfcorpus.annotation.estep`)
        are made at the first E-step and dropped at the end, and BLAS is limited to
        ``blas_threads`` once for the whole fit."""
        self.repairs_ = Counter()
        self.log_likelihood_history_ = []
        self.keep_frame_terms(True)
        try:
            with blas_threads_limit(self.blas_threads):
                return super().fit(X, lengths)
        finally:
            self.keep_frame_terms(False)

    def keep_frame_terms(self, keep: bool) -> None:
        """Whether E-steps keep the frame products of their ``X`` for the next E-step on the
        same array object (a fit's iterations). Either way the products kept so far are
        dropped (they are made again, the same numbers, when needed); False also drops the
        eigendecomposition the last M-step left for the next E-step."""
        self._keep_terms = bool(keep)
        self._terms = None
        if not keep:
            self._eig_cache = None

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state.pop("_terms", None)  # the frames' products: made again from X when needed
        return state

    def log_prior(self) -> float:
        """Log density, up to its constant, of the Dirichlet priors at the current parameters.

        ``sum (alpha - 1) * log(p)`` over ``startprob_``, ``transmat_`` and ``weights_`` (for
        the parameters being fitted, ``params``); entries whose prior is exactly 1 contribute
        nothing, so with hmmlearn's default priors this is 0. The normal / inverse-gamma
        priors on means and covariances are not included (flat by default here).

        Returns
        -------
        float
        """
        total = 0.0
        for letter, prior, value in (("s", self.startprob_prior, getattr(self, "startprob_", None)),
                                     ("t", self.transmat_prior, getattr(self, "transmat_", None)),
                                     ("w", self.weights_prior, getattr(self, "weights_", None))):
            if letter not in self.params or value is None:
                continue
            value = np.asarray(value, dtype=float)
            a = np.broadcast_to(np.asarray(prior, dtype=float) - 1.0, value.shape)
            nz = a != 0
            if nz.any():
                with np.errstate(divide="ignore"):
                    total += float((a[nz] * np.log(value[nz])).sum())
        return total

    def _compute_lower_bound(self, curr_logprob: float) -> float:
        # Called by hmmlearn's fit after each E-step, with the E-step's parameters in place.
        if hasattr(self, "log_likelihood_history_"):
            self.log_likelihood_history_.append(float(curr_logprob))
        return float(curr_logprob) + self.log_prior()

    def _do_estep(self, X: np.ndarray, lengths: Any) -> tuple[dict, float]:
        """hmmlearn's E-step, with the emissions and the mixture statistics computed once over
        all sequences (as products on every frame) instead of sequence by sequence: training
        sets are many short runs, where per-sequence overhead dominated. Forward-backward and
        the start / transition statistics stay per sequence, as in hmmlearn."""
        if self.implementation == "log" and self.covariance_type in ("diag", "full"):
            return self._fast_estep(X, lengths)
        if self.implementation != "log":
            self._cache_estep = True
            try:
                with blas_threads_limit(self.blas_threads):
                    return super()._do_estep(X, lengths)
            finally:
                self._cache_estep = False
                self._dens_cache = None
        X = np.asarray(X, dtype=float)
        ends = np.cumsum([len(X)] if lengths is None else np.asarray(lengths, dtype=int))
        if ends[-1] != len(X):
            raise ValueError(f"lengths array {lengths} doesn't sum to {len(X)} samples")
        with blas_threads_limit(self.blas_threads):
            dens = self._mixture_major_densities(X)
            lse = logsumexp_axis(dens, axis=1)  # per-state emission log-likelihoods
            stats = self._initialize_sufficient_statistics()
            self._estep_begin()
            post = np.empty_like(lse)
            total = 0.0
            for a, b in zip(np.concatenate([[0], ends[:-1]]), ends, strict=True):  # sequences
                lattice = lse[a:b]
                logprob, fwd = _hmmlearn.forward_log(self.startprob_, self.transmat_, lattice)
                bwd = _hmmlearn.backward_log(self.startprob_, self.transmat_, lattice)
                post[a:b] = self._compute_posteriors_log(fwd, bwd)
                BaseHMM._accumulate_sufficient_statistics(
                    self, stats, X[a:b], lattice, post[a:b], fwd, bwd)
                total += logprob
            self._accumulate_mixture_statistics(stats, X, dens, lse, post)
        return stats, total

    def _fast_estep(self, X: np.ndarray, lengths: Any) -> tuple[dict, float]:
        """The E-step of :func:`lsfcorpus.annotation.estep.fast_estep`; inside a fit
        (:meth:`keep_frame_terms`) its frame products are kept for the next E-step on the
        same ``X`` object and ``lengths`` (held with them, so never mistaken for another)."""
        from lsfcorpus.annotation.estep import fast_estep, frame_terms

        X = np.asarray(X, dtype=float)
        key = None if lengths is None else tuple(np.asarray(lengths, dtype=np.int64).tolist())
        kept = getattr(self, "_terms", None)
        if kept is not None and kept[0] is X and kept[1] == key:
            return fast_estep(self, kept[2])
        terms = frame_terms(X, lengths, self.covariance_type)
        if getattr(self, "_keep_terms", False):
            self._terms = (X, key, terms)
        return fast_estep(self, terms)

    def _accumulate_sufficient_statistics(
        self, stats: dict, X: np.ndarray, lattice: np.ndarray, post_comp: np.ndarray,
        fwdlattice: np.ndarray, bwdlattice: np.ndarray,
    ) -> None:
        BaseHMM._accumulate_sufficient_statistics(
            self, stats, X, lattice, post_comp, fwdlattice, bwdlattice)
        cache = getattr(self, "_dens_cache", None)
        if cache is not None and cache[0] is X:
            _, dens, lse = cache
        else:
            dens = self._mixture_major_densities(X)
            lse = logsumexp_axis(dens, axis=1)  # (n, nc)
        self._dens_cache = None
        self._accumulate_mixture_statistics(stats, X, dens, lse, post_comp)

    def _accumulate_mixture_statistics(
        self, stats: dict, X: np.ndarray, dens: np.ndarray, lse: np.ndarray,
        post_comp: np.ndarray,
    ) -> None:
        """Responsibility-weighted counts, sums and squared deviations of the components."""
        nc, nm = self.n_components, self.n_mix
        n, nf = X.shape
        finite = np.isfinite(lse)
        post_mix = normalised_exp(dens, np.where(finite, lse, 0.0), axis=1)
        if not finite.all():
            post_mix.transpose(0, 2, 1)[~finite] = 0.0 if nm > 1 else 1.0
        post_mix *= post_comp[:, None, :]
        g = post_mix.reshape(n, nm * nc)  # responsibilities, mixture-major columns
        nk = g.sum(axis=0)
        stats["post_mix_sum"] += nk.reshape(nm, nc).T
        stats["post_sum"] += post_comp.sum(axis=0)
        if "m" not in self.params and "c" not in self.params:
            return
        sx = g.T @ X  # (k, nf)
        if "m" in self.params:
            stats["m_n"] += sx.reshape(nm, nc, nf).transpose(1, 0, 2)
        if "c" in self.params:
            means = np.asarray(self.means_, dtype=float).transpose(1, 0, 2).reshape(nm * nc, nf)
            ct = self.covariance_type
            if ct in ("diag", "spherical"):
                floor = None if self.covar_floor is None else np.asarray(self.covar_floor, float)
                if floor is not None and ct == "spherical":
                    floor = floor.min()  # one variance per component
                c_n = _weighted_sq_dev_diag(g, X, means, nk, floor=floor).reshape(nm, nc, nf)
                c_n = c_n.transpose(1, 0, 2)
                stats["c_n"] += c_n.sum(axis=2) if ct == "spherical" else c_n
            else:
                c_n = _weighted_sq_dev_full(g, X, means, nk, self.chunk_size)
                c_n = c_n.reshape(nm, nc, nf, nf).transpose(1, 0, 2, 3)
                stats["c_n"] += c_n if ct == "full" else c_n.sum(axis=1)

    def _do_mstep(self, stats: dict) -> None:
        if not self.repair and self.covar_floor is None:
            super()._do_mstep(stats)
            return
        prev = {
            "weights_": np.array(self.weights_, dtype=float),
            "means_": np.array(self.means_, dtype=float),
            "covars_": np.array(self.covars_, dtype=float),
            "transmat_": np.array(self.transmat_, dtype=float),
            "startprob_": np.array(self.startprob_, dtype=float),
        }
        with np.errstate(divide="ignore", invalid="ignore"):
            super()._do_mstep(stats)
        if not hasattr(self, "repairs_"):
            self.repairs_ = Counter()
        if self.repair:
            self._repair_mstep(prev, stats)
        if self.covar_floor is not None:
            self._floor_covars(self.covar_floor)

    def _repair_mstep(self, prev: dict[str, np.ndarray], stats: dict) -> None:
        """Undo the degenerate results of an M-step (dead states / components, empty rows)."""
        dead = stats["post_sum"] < DEAD_RESPONSIBILITY
        dead_mix = (stats["post_mix_sum"] < DEAD_RESPONSIBILITY) & ~dead[:, None]
        if dead.any():
            self.repairs_["dead_states"] += int(dead.sum())
            self.weights_[dead] = prev["weights_"][dead]
            self.means_[dead] = prev["means_"][dead]
            self.covars_[dead] = prev["covars_"][dead]
        if dead_mix.any():
            self.repairs_["dead_components"] += int(dead_mix.sum())
            self.means_[dead_mix] = prev["means_"][dead_mix]
            if self.covariance_type != "tied":
                self.covars_[dead_mix] = prev["covars_"][dead_mix]
        # any remaining non-finite entry (e.g. 0/0 weights) -> previous value, renormalise
        for name in ("weights_", "means_", "covars_"):
            arr = getattr(self, name)
            bad = ~np.isfinite(arr)
            if bad.any():
                self.repairs_["nonfinite_restored"] += int(bad.sum())
                arr[bad] = prev[name][bad]
        w = self.weights_
        w_sum = w.sum(axis=1, keepdims=True)
        self.weights_ = np.where(w_sum > 0, w / np.where(w_sum > 0, w_sum, 1.0), prev["weights_"])
        rows = self.transmat_.sum(axis=1)
        empty = ~(np.isfinite(rows) & (rows > 0))
        if empty.any():
            self.repairs_["zero_transmat_rows"] += int(empty.sum())
            self.transmat_[empty] = prev["transmat_"][empty]
        if not (np.isfinite(self.startprob_).all() and self.startprob_.sum() > 0):
            self.repairs_["nonfinite_restored"] += 1
            self.startprob_ = prev["startprob_"]

    def _floor_covars(self, floor: float | np.ndarray) -> None:
        """Raise variances (diag/spherical) or eigenvalues (full/tied) to at least ``floor``.

        ``floor`` is a scalar, or for "diag" a ``(n_features,)`` array (one floor per
        feature); for "spherical", "full" and "tied" an array floor uses its minimum.
        """
        ct = self.covariance_type
        floor = np.asarray(floor, dtype=float)
        if ct != "diag":
            floor = floor.min()
        if ct in ("diag", "spherical"):
            low = self.covars_ < floor
            if low.any():
                self.repairs_["covars_floored"] += int(low.sum())
                self.covars_ = np.maximum(self.covars_, floor)
            return
        cov = self.covars_
        lam, vec = np.linalg.eigh(cov)
        low = lam < floor
        if low.any():
            self.repairs_["covars_floored"] += int(low.sum())
            lam = np.maximum(lam, floor)
            fixed = np.matmul(vec * lam[..., None, :], np.swapaxes(vec, -1, -2))
            self.covars_ = 0.5 * (fixed + np.swapaxes(fixed, -1, -2))
        if ct == "full":  # the next E-step's precisions without another factorisation
            self._eig_cache = (self.covars_, lam, vec)


def _weighted_sq_dev_diag(
    g: np.ndarray, X: np.ndarray, means: np.ndarray, nk: np.ndarray, rel_tol: float = 1e-6,
    floor: np.ndarray | float | None = None,
) -> np.ndarray:
    """``sum_t g[t,k] (X[t] - means[k])**2`` per component and feature, by products.

    Parameters
    ----------
    g : (n, k) float
        Responsibilities.
    X : (n, nf) float
    means : (k, nf) float
    nk : (k,) float
        ``g.sum(0)``.
    rel_tol : float
        Where the expanded result is below ``rel_tol`` times the magnitude of its terms
        (cancellation), that component's entries are recomputed by the direct formula ...
    floor : float or (nf,) float, optional
        ... unless a variance floor makes the rounding error irrelevant: entries whose
        possible rounding error (``4 eps`` times the terms) is below ``1e-9`` of
        ``floor * nk`` are not recomputed, since the M-step raises them to the floor anyway.

    Returns
    -------
    (k, nf) float, non-negative
    """
    centre = X.mean(axis=0)
    xc = X - centre
    mu = means - centre
    return _finish_sq_dev_diag(g.T @ (xc * xc), g.T @ xc, mu, nk, g, X, means, rel_tol, floor)


def _finish_sq_dev_diag(
    s2: np.ndarray, s1: np.ndarray, mu: np.ndarray, nk: np.ndarray, g: np.ndarray,
    X: np.ndarray, means: np.ndarray, rel_tol: float = 1e-6,
    floor: np.ndarray | float | None = None,
) -> np.ndarray:
    """:func:`_weighted_sq_dev_diag` from ``s2 = g^T (X - c)**2``, ``s1 = g^T (X - c)`` and
    ``mu = means - c`` about the frames' mean ``c`` (the E-step of
    :mod:`lsfcorpus.annotation.estep` has them from one product)."""
    scale = s2 + 2.0 * np.abs(mu * s1) + mu * mu * nk[:, None]
    c_n = s2 - 2.0 * mu * s1 + mu * mu * nk[:, None]
    bad = c_n < rel_tol * scale
    if floor is not None:
        err = 4.0 * np.finfo(float).eps * scale
        bad &= err >= 1e-9 * np.asarray(floor, dtype=float) * nk[:, None]
    for j in np.flatnonzero(bad.any(axis=1)):  # loop over ill-conditioned components only
        cols = np.flatnonzero(bad[j])
        d = X[:, cols] - means[j, cols]
        c_n[j, cols] = g[:, j] @ (d * d)
    return np.maximum(c_n, 0.0)


def _weighted_sq_dev_full(
    g: np.ndarray, X: np.ndarray, means: np.ndarray, nk: np.ndarray, chunk: int
) -> np.ndarray:
    """``sum_t g[t,k] (X[t]-means[k]) (X[t]-means[k])^T``, shape (k, nf, nf)."""
    n, nf = X.shape
    k = means.shape[0]
    centre = X.mean(axis=0)
    xc = X - centre
    mu = means - centre
    s1 = g.T @ xc
    s2 = np.zeros((k, nf * nf))
    step = max(1, chunk // max(1, nf // 8))
    for s in range(0, n, step):
        blk = xc[s:s + step]
        s2 += g[s:s + step].T @ (blk[:, :, None] * blk[:, None, :]).reshape(len(blk), nf * nf)
    s2 = s2.reshape(k, nf, nf)
    cross = mu[:, :, None] * s1[:, None, :]
    out = s2 - cross - np.swapaxes(cross, 1, 2) + nk[:, None, None] * (mu[:, :, None] * mu[:, None])
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def model_parameters(model: GMMHMM) -> dict[str, np.ndarray]:
    """The fitted parameter arrays of a ``GMMHMM`` (copies), keyed by attribute name."""
    return {name: np.array(getattr(model, name), dtype=float)
            for name in ("startprob_", "transmat_", "weights_", "means_", "covars_")}


def make_model(
    startprob: np.ndarray, transmat: np.ndarray, weights: np.ndarray, means: np.ndarray,
    covars: np.ndarray, covariance_type: str = "diag", **kwargs: Any,
) -> FastGMMHMM:
    """A :class:`FastGMMHMM` with the given parameters set (no fitting).

    Parameters
    ----------
    startprob : (n_states,) float
    transmat : (n_states, n_states) float
    weights : (n_states, n_mix) float
    means : (n_states, n_mix, n_features) float
    covars : array, shape per ``covariance_type`` (see :class:`FastGMMHMM`)
    covariance_type : str
    **kwargs
        Further constructor arguments.
    """
    means = np.asarray(means, dtype=float)
    nc, nm, nf = means.shape
    kwargs.setdefault("init_params", "")
    model = FastGMMHMM(n_components=nc, n_mix=nm, covariance_type=covariance_type, **kwargs)
    model.n_features = nf
    model.startprob_ = np.asarray(startprob, dtype=float).copy()
    model.transmat_ = np.asarray(transmat, dtype=float).copy()
    model.weights_ = np.asarray(weights, dtype=float).copy()
    model.means_ = means.copy()
    model.covars_ = np.asarray(covars, dtype=float).copy()
    return model
