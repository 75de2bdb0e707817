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
  them, and accumulates ``sum gamma x``, ``sum gamma x^2`` (or ``x x^T``) as products;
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

import contextlib
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np
from hmmlearn import _hmmc
from hmmlearn.base import BaseHMM
from hmmlearn.hmm import GMMHMM
from threadpoolctl import ThreadpoolController

_LOG_2PI = float(np.log(2.0 * np.pi))
_TINY = float(np.finfo(float).tiny)
_EXP_CLIP = -700.0
_THREADPOOLS: ThreadpoolController | None = None
#: Responsibility (in frames) below which a state or a mixture component counts as dead.
DEAD_RESPONSIBILITY = 1e-8


@contextlib.contextmanager
def blas_threads_limit(n: int | None, user_api: str | None = "blas") -> Iterator[None]:
    """Limit native threads to ``n`` inside the block (``None``: leave the process setting).

    Parameters
    ----------
    n : int or None
    user_api : {"blas", "openmp"} or None
        Which thread pools (None: all, e.g. for scikit-learn's OpenMP k-means).
    """
    global _THREADPOOLS
    if n is None:
        yield
        return
    if _THREADPOOLS is None:
        _THREADPOOLS = ThreadpoolController()
    with _THREADPOOLS.limit(limits=int(n), user_api=user_api):
        yield


def logsumexp_axis(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """``log(sum(exp(a), axis))``, stable; ``-inf`` where every entry is ``-inf``.

    Terms more than 700 below the maximum are clipped to ``exp(-700)`` (1e-304) before
    exponentiation: their true contribution is below 1e-304 relative to the maximum term, and
    NumPy's vectorised ``exp`` is about 20x slower on arguments whose result underflows.

    Parameters
    ----------
    a : (..., n, ...) float
    axis : int

    Returns
    -------
    ndarray, ``a.shape`` without ``axis``
    """
    m_raw = a.max(axis=axis, keepdims=True)
    finite = np.isfinite(m_raw)
    m = np.where(finite, m_raw, 0.0)
    d = a - m
    np.maximum(d, _EXP_CLIP, out=d)
    np.exp(d, out=d)
    out = np.log(d.sum(axis=axis)) + np.squeeze(m, axis=axis)
    bad = ~np.squeeze(finite, axis=axis)
    out[bad] = np.squeeze(m_raw, axis=axis)[bad]  # all -inf -> -inf; NaN stays NaN
    return out


def normalised_exp(a: np.ndarray, lse: np.ndarray, axis: int = -1) -> np.ndarray:
    """``exp(a - lse)`` broadcast along ``axis``, with exact zeros below ``exp(-700)``."""
    d = a - np.expand_dims(lse, axis)
    keep = d > _EXP_CLIP
    np.maximum(d, _EXP_CLIP, out=d)
    np.exp(d, out=d)
    d *= keep
    return d


class FastGMMHMM(GMMHMM):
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

    # ------------------------------------------------------------------ emissions
    # Internally components are ordered mixture-major, j = m * n_components + s, so that the
    # reduction over mixtures runs over a middle axis of (n, n_mix, n_components) blocks:
    # NumPy reduces that elementwise, much faster than over a short last axis.
    def _prepare_emissions(self) -> dict[str, Any]:
        """Precompute what every chunk of frames needs (depends on parameters only)."""
        nc, nm = self.n_components, self.n_mix
        nf = self.means_.shape[-1]
        k = nc * nm
        means = np.asarray(self.means_, dtype=float).transpose(1, 0, 2).reshape(k, nf)
        with np.errstate(divide="ignore"):
            log_w = np.log(np.asarray(self.weights_, dtype=float)).T.reshape(k)
        ct = self.covariance_type
        prep: dict[str, Any] = {"type": ct, "k": k, "nf": nf}
        if ct in ("diag", "spherical"):
            cov = np.asarray(self.covars_, dtype=float)
            var = np.broadcast_to(cov[..., None], (nc, nm, nf)) if ct == "spherical" else cov
            var = np.maximum(var.transpose(1, 0, 2).reshape(k, nf), _TINY)  # as hmmlearn
            exact = var.min(axis=1) < self.exact_var_below
            centre = means[~exact].mean(axis=0) if (~exact).any() else np.zeros(nf)
            mu = means - centre
            prec = 1.0 / var
            with np.errstate(over="ignore"):
                const = -0.5 * (nf * _LOG_2PI + np.log(var).sum(axis=1) + (mu * mu * prec).sum(1))
            prep.update(
                centre=centre,
                w=np.ascontiguousarray(np.vstack([-0.5 * prec.T, (mu * prec).T])),
                const=const + log_w,
                exact=np.flatnonzero(exact),
                means=means,
                var=var,
                log_w=log_w,
            )
        elif ct == "full":
            cov = np.asarray(self.covars_, dtype=float).transpose(1, 0, 2, 3).reshape(k, nf, nf)
            chol = _cholesky_lower(cov)
            inv = _inverse_lower(chol)  # (k, nf, nf): L^-1
            log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
            prep.update(
                w=np.ascontiguousarray(inv.transpose(2, 0, 1).reshape(nf, k * nf)),
                b=np.einsum("kij,kj->ki", inv, means),
                const=-0.5 * (nf * _LOG_2PI + log_det) + log_w,
            )
        elif ct == "tied":
            cov = np.asarray(self.covars_, dtype=float)  # (nc, nf, nf)
            chol = _cholesky_lower(cov)
            inv = _inverse_lower(chol)  # (nc, nf, nf)
            log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
            bm = np.einsum("sij,msj->msi", inv, means.reshape(nm, nc, nf))  # (nm, nc, nf)
            prep.update(
                w=np.ascontiguousarray(inv.transpose(2, 0, 1).reshape(nf, nc * nf)),
                bm=np.ascontiguousarray(bm.transpose(1, 2, 0)),  # (nc, nf, nm)
                bsq=(bm * bm).sum(axis=2),  # (nm, nc)
                const=(-0.5 * (nf * _LOG_2PI + np.tile(log_det, nm))) + log_w,
            )
        else:
            raise ValueError("covariance_type must be one of 'spherical', 'diag', 'full', "
                             f"'tied'; got {ct!r}")
        return prep

    def _chunk_log_densities(self, x: np.ndarray, prep: dict[str, Any]) -> np.ndarray:
        """Weighted component log-densities of a chunk, mixture-major: (n, n_mix, n_comp)."""
        nc, nm = self.n_components, self.n_mix
        n = x.shape[0]
        ct = prep["type"]
        if ct in ("diag", "spherical"):
            xc = x - prep["centre"]
            out = np.hstack([xc * xc, xc]) @ prep["w"]
            out += prep["const"]
            for j in prep["exact"]:  # loop over (rare) degenerate components, not frames
                d = x - prep["means"][j]
                with np.errstate(over="ignore", divide="ignore"):
                    out[:, j] = -0.5 * (prep["nf"] * _LOG_2PI + np.log(prep["var"][j]).sum()
                                        + (d * d / prep["var"][j]).sum(axis=1)) + prep["log_w"][j]
        elif ct == "full":
            nf, k = prep["nf"], prep["k"]
            y = (x @ prep["w"]).reshape(n, k, nf)
            y -= prep["b"]
            out = -0.5 * np.einsum("tki,tki->tk", y, y) + prep["const"]
        else:  # tied
            nf = prep["nf"]
            y = (x @ prep["w"]).reshape(n, nc, nf)  # whitened per state
            ysq = np.einsum("tsi,tsi->ts", y, y)
            cross = np.matmul(y.transpose(1, 0, 2), prep["bm"])  # (nc, n, nm)
            maha = ysq[:, None, :] - 2.0 * cross.transpose(1, 2, 0) + prep["bsq"][None]
            out = (-0.5 * maha).reshape(n, nm * nc) + prep["const"]
        return out.reshape(n, nm, nc)

    def _mixture_major_densities(self, X: np.ndarray) -> np.ndarray:
        """All frames' weighted component log-densities, mixture-major (n, n_mix, n_comp)."""
        X = np.asarray(X, dtype=float)
        prep = self._prepare_emissions()
        out = np.empty((X.shape[0], self.n_mix, self.n_components))
        step = max(1, int(self.chunk_size))
        for s in range(0, X.shape[0], step):
            blk = X[s:s + step]
            out[s:s + len(blk)] = self._chunk_log_densities(blk, prep)
        return out

    def _log_component_densities(self, X: np.ndarray) -> np.ndarray:
        """Weighted log-densities ``log w_sm + log N(x_t; mu_sm, C_sm)``.

        Parameters
        ----------
        X : (n_frames, n_features) float

        Returns
        -------
        (n_frames, n_components, n_mix) float
        """
        return self._mixture_major_densities(X).transpose(0, 2, 1)

    def _compute_log_likelihood(self, X: np.ndarray) -> np.ndarray:
        """Per-state emission log-likelihood ``log p(x_t | state)``, shape (n_frames, n_states).

        Computed chunk by chunk; during an E-step the per-component densities are kept for
        :meth:`_accumulate_sufficient_statistics` so that they are not computed twice.
        """
        if getattr(self, "_cache_estep", False):
            dens = self._mixture_major_densities(X)
            lse = logsumexp_axis(dens, axis=1)
            self._dens_cache = (X, dens, lse)
            return lse
        X = np.asarray(X, dtype=float)
        out = np.empty((X.shape[0], self.n_components))
        with blas_threads_limit(self.blas_threads):
            prep = self._prepare_emissions()
            step = max(1, int(self.chunk_size))
            for s in range(0, X.shape[0], step):
                blk = X[s:s + step]
                out[s:s + len(blk)] = logsumexp_axis(self._chunk_log_densities(blk, prep), 1)
        return out

    def _compute_posteriors_log(self, fwdlattice: np.ndarray, bwdlattice: np.ndarray
                                ) -> np.ndarray:
        """State posteriors from log forward/backward lattices (as hmmlearn, faster)."""
        log_gamma = fwdlattice + bwdlattice
        return normalised_exp(log_gamma, logsumexp_axis(log_gamma, axis=1), axis=1)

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
        """Estimate parameters by EM (hmmlearn's ``fit``); ``repairs_`` counts repairs."""
        self.repairs_ = Counter()
        self.log_likelihood_history_ = []
        return super().fit(X, lengths)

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
        self._cache_estep = True
        try:
            with blas_threads_limit(self.blas_threads):
                return super()._do_estep(X, lengths)
        finally:
            self._cache_estep = False
            self._dens_cache = None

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
            fixed = np.einsum("...ij,...j,...kj->...ik", vec, lam, vec)
            self.covars_ = 0.5 * (fixed + np.swapaxes(fixed, -1, -2))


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
    s1 = g.T @ xc
    s2 = g.T @ (xc * xc)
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


def _cholesky_lower(cov: np.ndarray) -> np.ndarray:
    """Batched lower Cholesky factors; as hmmlearn, retry with ``1e-7 I`` added, then fail."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        pass
    nf = cov.shape[-1]
    out = np.empty_like(cov)
    for i, c in enumerate(cov):  # loop over components (fallback path only)
        try:
            out[i] = np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            try:
                out[i] = np.linalg.cholesky(c + 1e-7 * np.eye(nf))
            except np.linalg.LinAlgError as exc:
                raise ValueError("'covars' must be symmetric, positive-definite") from exc
    return out


def _inverse_lower(chol: np.ndarray) -> np.ndarray:
    """Batched inverse of lower-triangular matrices, shape preserved."""
    nf = chol.shape[-1]
    eye = np.broadcast_to(np.eye(nf), chol.shape)
    return np.linalg.solve(chol, eye)


def viterbi_with_posteriors(
    model: GMMHMM, X: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Viterbi path and forward-backward posteriors of one sequence, emissions computed once.

    Parameters
    ----------
    model : GMMHMM (or FastGMMHMM)
        A fitted model.
    X : (n_frames, n_features) float
        One sequence, no NaN.

    Returns
    -------
    path_log_prob : float
        Log probability of the Viterbi path.
    states : (n_frames,) int
        Viterbi state sequence.
    posteriors : (n_frames, n_components) float
        State posteriors ``P(state_t = i | X)``.
    log_likelihood : float
        ``log p(X)`` (forward algorithm).
    """
    model._check()
    X = np.asarray(X, dtype=float)
    logp = model._compute_log_likelihood(X)
    path_lp, states = _hmmc.viterbi(model.startprob_, model.transmat_, logp)
    ll, fwd = _hmmc.forward_log(model.startprob_, model.transmat_, logp)
    bwd = _hmmc.backward_log(model.startprob_, model.transmat_, logp)
    post = model._compute_posteriors_log(fwd, bwd)
    return float(path_lp), np.asarray(states, dtype=np.int64), post, float(ll)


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
