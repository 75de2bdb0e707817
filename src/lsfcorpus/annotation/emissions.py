"""Gaussian-mixture HMM emissions as matrix products, and decoding, in NumPy alone.

The arithmetic of :class:`~lsfcorpus.annotation.gmmhmm.FastGMMHMM` (see that module for the
method and its measured speed) lives here, in :class:`MixtureEmissions`, so that decoding
needs neither hmmlearn's model classes nor scikit-learn: importing them costs about a second,
more than annotating a take. :class:`MixtureChain` holds a fitted model's parameters for
decoding only; the annotate stage loads composites as chains
(:func:`lsfcorpus.annotation.persist.load_model` with ``inference=True``) and gets the same
log-likelihoods, paths and posteriors as from the ``FastGMMHMM`` they were saved from.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from lsfcorpus.annotation import _hmmlearn  # hmmlearn's compiled passes; no scikit-learn

__all__ = [
    "MixtureChain",
    "MixtureEmissions",
    "blas_threads_limit",
    "logsumexp_axis",
    "normalised_exp",
    "viterbi_with_posteriors",
]

_LOG_2PI = float(np.log(2.0 * np.pi))
_TINY = float(np.finfo(float).tiny)
_EXP_CLIP = -700.0
_THREADPOOLS: ThreadpoolController | None = None
COVARIANCE_TYPES = ("spherical", "diag", "full", "tied")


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


class MixtureEmissions:
    """Emission log-likelihoods of a GMM-HMM, computed chunk by chunk as matrix products.

    A mixin: the host provides hmmlearn's ``GMMHMM`` attributes ``n_components``, ``n_mix``,
    ``covariance_type``, ``weights_``, ``means_``, ``covars_``, and ``chunk_size``,
    ``exact_var_below``, ``blas_threads`` (see :class:`~lsfcorpus.annotation.gmmhmm.FastGMMHMM`).
    """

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
            const = -0.5 * (nf * _LOG_2PI + log_det) + log_w
            # ||L^-1||_F^2 bounds the largest precision: above 1 / exact_var_below the
            # expanded quadratic form below would cancel badly, so whiten those directly
            exact = (inv * inv).sum(axis=(1, 2)) * self.exact_var_below > 1.0
            centre = means[~exact].mean(axis=0) if (~exact).any() else np.zeros(nf)
            mu = means - centre
            prec = np.matmul(inv.transpose(0, 2, 1), inv)  # C^-1 = L^-T L^-1
            p_mu = np.einsum("kij,kj->ki", prec, mu)
            ia, ib = _upper_pairs(nf)
            quad = prec[:, ia, ib] * np.where(ia == ib, 1.0, 2.0)  # x^T C^-1 x as pairs
            prep.update(
                centre=centre, pairs=(ia, ib),
                w=np.ascontiguousarray(-0.5 * np.vstack([quad.T, -2.0 * p_mu.T])),
                const=const - 0.5 * np.einsum("ki,ki->k", mu, p_mu),
                exact=np.flatnonzero(exact), exact_inv=inv[exact],
                exact_b=np.einsum("kij,kj->ki", inv[exact], means[exact]),
                exact_const=const[exact],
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
            # -0.5 (x - mu)^T C^-1 (x - mu) expanded about a common centre: one product of
            # the pairwise products x_a x_b (a <= b) and x with every component's weights,
            # half the multiplications of whitening x with every L^-1 (which are triangular)
            ia, ib = prep["pairs"]
            xc = x - prep["centre"]
            z = np.empty((n, ia.size + xc.shape[1]))
            np.multiply(xc[:, ia], xc[:, ib], out=z[:, :ia.size])
            z[:, ia.size:] = xc
            out = z @ prep["w"]
            out += prep["const"]
            for i, j in enumerate(prep["exact"]):  # (rare) near-singular components only
                y = x @ prep["exact_inv"][i].T - prep["exact_b"][i]
                out[:, j] = -0.5 * np.einsum("ti,ti->t", y, y) + prep["exact_const"][i]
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



class MixtureChain(MixtureEmissions):
    """A fitted GMM-HMM held for decoding only (no fitting; NumPy and hmmlearn's C core).

    Attribute names and shapes are hmmlearn's ``GMMHMM`` (``startprob_``, ``transmat_``,
    ``weights_``, ``means_`` ``(n_components, n_mix, n_features)``, ``covars_`` per
    ``covariance_type``), and the emission arithmetic is ``FastGMMHMM``'s, shared through
    :class:`MixtureEmissions`: decoding a chain and the ``FastGMMHMM`` it was made from gives
    the same numbers.
    """

    def __init__(
        self,
        startprob: np.ndarray,
        transmat: np.ndarray,
        weights: np.ndarray,
        means: np.ndarray,
        covars: np.ndarray,
        covariance_type: str = "diag",
        chunk_size: int = 512,
        exact_var_below: float = 1e-8,
        blas_threads: int | None = 1,
    ) -> None:
        self.means_ = np.array(means, dtype=float)
        if self.means_.ndim != 3:
            raise ValueError(f"means must be (n_components, n_mix, n_features), got shape "
                             f"{self.means_.shape}")
        self.n_components, self.n_mix, self.n_features = self.means_.shape
        self.startprob_ = np.array(startprob, dtype=float)
        self.transmat_ = np.array(transmat, dtype=float)
        self.weights_ = np.array(weights, dtype=float)
        self.covars_ = np.array(covars, dtype=float)
        self.covariance_type = covariance_type
        self.chunk_size = chunk_size
        self.exact_var_below = exact_var_below
        self.blas_threads = blas_threads
        self._check()
        for name in ("startprob_", "transmat_", "weights_", "means_", "covars_"):
            getattr(self, name).flags.writeable = False  # held, so emissions can be prepared once
        self._prep_cache: tuple[tuple, dict[str, Any]] | None = None

    def _prepare_emissions(self) -> dict[str, Any]:
        """The emission constants (Cholesky factors, weights), computed once per set of
        parameters: a chain decodes many sequences (every take of a calibration, every run of
        a take) with the same, read-only, parameter arrays; assigning a new array to one of
        them prepares again."""
        key = (self.covariance_type, self.exact_var_below,
               *(id(getattr(self, n)) for n in ("means_", "covars_", "weights_")))
        if self._prep_cache is None or self._prep_cache[0] != key:
            self._prep_cache = (key, MixtureEmissions._prepare_emissions(self))
        return self._prep_cache[1]

    def _check(self) -> None:
        """Shapes and stochastic rows, as hmmlearn checks them before decoding."""
        nc, nm, nf = self.n_components, self.n_mix, self.n_features
        if self.covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type must be one of {', '.join(COVARIANCE_TYPES)}; "
                             f"got {self.covariance_type!r}")
        covars_shape = {"spherical": (nc, nm), "diag": (nc, nm, nf),
                        "full": (nc, nm, nf, nf), "tied": (nc, nf, nf)}[self.covariance_type]
        for name, value, shape in (("startprob_", self.startprob_, (nc,)),
                                   ("transmat_", self.transmat_, (nc, nc)),
                                   ("weights_", self.weights_, (nc, nm)),
                                   ("covars_", self.covars_, covars_shape)):
            if value.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
        for name, value in (("startprob_", self.startprob_), ("transmat_", self.transmat_),
                            ("weights_", self.weights_)):
            if not np.allclose(value.sum(axis=-1), 1.0):
                raise ValueError(f"{name} rows must sum to 1")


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


def _upper_pairs(nf: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the upper triangle (diagonal included) of an nf x nf matrix."""
    return np.triu_indices(nf)


def _inverse_lower(chol: np.ndarray) -> np.ndarray:
    """Batched inverse of lower-triangular matrices, shape preserved."""
    nf = chol.shape[-1]
    eye = np.broadcast_to(np.eye(nf), chol.shape)
    return np.linalg.solve(chol, eye)


def viterbi_with_posteriors(
    model: Any, X: np.ndarray, *, blocks: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Viterbi path and forward-backward posteriors of one sequence, emissions computed once.

    Parameters
    ----------
    model : MixtureChain, FastGMMHMM or GMMHMM
        A fitted model.
    X : (n_frames, n_features) float
        One sequence, no NaN.
    blocks : (n_components,) array, optional
        A block label per state (equal labels adjacent), e.g. the composite's
        ``state_class``: when ``transmat_`` is dense inside the blocks and shares its exits
        (eq. 8), the passes run block by block
        (:func:`lsfcorpus.annotation.blockpasses.block_viterbi_forward_backward`: the same Viterbi
        path, posteriors equal to rounding) instead of over every pair of states.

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
    trans = None
    if blocks is not None:
        from lsfcorpus.annotation.blockpasses import BlockTransitions

        trans = BlockTransitions.from_dense(model.startprob_, model.transmat_, blocks)
    if trans is not None:
        from lsfcorpus.annotation.blockpasses import block_viterbi_forward_backward

        path_lp, states, ll, fwd, bwd = block_viterbi_forward_backward(trans, logp)
    else:
        path_lp, states, ll, fwd, bwd = _hmmlearn.viterbi_forward_backward(
            model.startprob_, model.transmat_, logp)
    post = model._compute_posteriors_log(fwd, bwd)
    return float(path_lp), np.asarray(states, dtype=np.int64), post, float(ll)
