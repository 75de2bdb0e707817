"""FastGMMHMM's E-step with the frames' products computed once per fit.

Every E-step of EM multiplies the same frames by new parameters. Expanded about a fixed
centre ``c`` (the frames' mean), a diagonal Gaussian's log-density is linear in
``[(x - c)**2, x - c]`` and a full one's in ``[(x_a - c_a)(x_b - c_b) for a <= b, x - c]``;
so are the sufficient statistics of the M-step (``sum g (x - c)``, ``sum g (x - c)**2`` or
``sum g (x - c)(x - c)^T``). :class:`FrameTerms` holds those products for one fit, and
:func:`fast_estep` needs two matrix products per iteration (densities ``z @ W``, statistics
``g^T @ z``) plus the log-sum-exp over mixture components (NumPy) and forward-backward over
every sequence in one numba call (:func:`_forward_backward`: scaled recursions, equal to
hmmlearn's log-space ones to rounding, with their posteriors and transition counts).

This is the same E-step as hmmlearn's (and FastGMMHMM's chunked one): same densities and
statistics to rounding (``tests/annotation/test_gmmhmm.py`` compares EM with stock
hmmlearn), components whose variance is below ``exact_var_below`` (or whose precision bound
is above its inverse) computed by the direct formula, and the diagonal statistics'
cancellation guard of :func:`~lsfcorpus.annotation.gmmhmm._finish_sq_dev_diag`. Full
covariances reuse the eigendecomposition the M-step's eigenvalue floor made (it has one of
every covariance, every iteration) instead of a second factorisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from lsfcorpus.annotation.emissions import _LOG_2PI, _TINY

__all__ = ["FrameTerms", "fast_estep", "frame_terms"]

#: Smallest forward normaliser the scaled recursions accept (far above the subnormals, where
#: relative precision is lost); below it a sequence is redone in log space.
_MIN_SCALE = 1e-280


@dataclass
class FrameTerms:
    """The products of one fit's frames that every E-step reuses.

    Attributes
    ----------
    X : (n_frames, n_features) float
    centre : (n_features,) float
        The frames' mean.
    z : (n_frames, n_terms) float
        ``[(x - c)**2, x - c]`` (diag) or ``[(x - c)_a (x - c)_b for a <= b, x - c]`` (full).
    covariance_type : str
    starts, ends : (n_sequences,) int
        Sequence boundaries in ``X``.
    pairs : tuple of (n_pairs,) int arrays or None
        Row and column of each pair term (full).
    """

    X: np.ndarray
    centre: np.ndarray
    z: np.ndarray
    covariance_type: str
    starts: np.ndarray
    ends: np.ndarray
    pairs: tuple[np.ndarray, np.ndarray] | None = None


#: Elements of the pair products formed at a time (full covariances): z itself is
#: n x (nf(nf+1)/2 + nf), 28x the frames for 53 features; its pieces are built in blocks.
_Z_CHUNK = 1 << 20


def frame_terms(X: np.ndarray, lengths: Any, covariance_type: str) -> FrameTerms:
    """:class:`FrameTerms` of ``X`` (sequences of ``lengths``) for ``covariance_type``
    ("diag" or "full").

    Raises
    ------
    ValueError
        ``lengths`` that do not sum to the number of frames, or another covariance type.
    """
    X = np.ascontiguousarray(X, dtype=float)
    n, nf = X.shape
    lens = np.asarray([n] if lengths is None else lengths, dtype=np.int64).reshape(-1)
    if (lens < 0).any():
        raise ValueError(f"lengths array {lengths} has a negative length")
    ends = np.cumsum(lens[lens > 0])  # an empty sequence has no frames and no start
    if ends.size == 0 or ends[-1] != n:
        raise ValueError(f"lengths array {lengths} doesn't sum to {n} samples")
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    centre = X.mean(axis=0)
    xc = X - centre
    if covariance_type == "diag":
        z = np.hstack([xc * xc, xc])
        pairs = None
    elif covariance_type == "full":
        ia, ib = np.triu_indices(nf)
        z = np.empty((n, ia.size + nf))
        step = max(1, _Z_CHUNK // max(ia.size, 1))  # rows at a time: no full-size temporaries
        for a in range(0, n, step):
            np.multiply(xc[a:a + step, ia], xc[a:a + step, ib], out=z[a:a + step, :ia.size])
        z[:, ia.size:] = xc
        pairs = (ia, ib)
    else:
        raise ValueError(f"frame terms for 'diag' or 'full' covariances, not {covariance_type!r}")
    return FrameTerms(X, centre, z, covariance_type, starts, ends.astype(np.int64), pairs)


def _component_weights(model: Any, terms: FrameTerms) -> dict[str, Any]:
    """``W``, ``const`` (densities ``z @ W + const``, mixture-major columns) and the
    components computed by the direct formula, from the model's current parameters."""
    nc, nm = model.n_components, model.n_mix
    nf = terms.X.shape[1]
    k = nc * nm
    means = np.asarray(model.means_, dtype=float).transpose(1, 0, 2).reshape(k, nf)
    with np.errstate(divide="ignore"):
        log_w = np.log(np.asarray(model.weights_, dtype=float)).T.reshape(k)
    mu = means - terms.centre
    if terms.covariance_type == "diag":
        var = np.maximum(np.asarray(model.covars_, dtype=float).transpose(1, 0, 2)
                         .reshape(k, nf), _TINY)
        prec = 1.0 / var
        with np.errstate(over="ignore"):
            const = -0.5 * (nf * _LOG_2PI + np.log(var).sum(axis=1) + (mu * mu * prec).sum(1))
        exact = np.flatnonzero(var.min(axis=1) < model.exact_var_below)
        return {"w": np.vstack([-0.5 * prec.T, (mu * prec).T]), "const": const + log_w,
                "exact": exact, "means": means, "var": var, "log_w": log_w}
    prec, log_det, whiten = _precisions(model, k, nf)
    p_mu = np.einsum("kij,kj->ki", prec, mu)
    ia, ib = terms.pairs
    quad = prec[:, ia, ib] * np.where(ia == ib, 1.0, 2.0)
    base = -0.5 * (nf * _LOG_2PI + log_det) + log_w
    # trace(C^-1) bounds the largest precision: above 1 / exact_var_below the expanded form
    # would cancel badly, so those components are whitened directly
    exact = np.flatnonzero(np.einsum("kii->k", prec) * model.exact_var_below > 1.0)
    return {"w": -0.5 * np.vstack([quad.T, -2.0 * p_mu.T]),
            "const": base - 0.5 * np.einsum("ki,ki->k", mu, p_mu), "exact": exact,
            "means": means, "whiten": whiten, "base": base}


def _precisions(model: Any, k: int, nf: int) -> tuple[np.ndarray, np.ndarray, Any]:
    """Per component (mixture-major) ``C^-1``, ``log det C`` and a function giving ``M``
    with ``M^T M = C^-1`` for one component: from the eigendecomposition the M-step's
    eigenvalue floor made of these very covariances when there is one
    (``FastGMMHMM._eig_cache``, which holds the ``covars_`` array it belongs to), else from
    Cholesky factors (as hmmlearn)."""
    from lsfcorpus.annotation.emissions import _cholesky_lower, _inverse_lower

    cache = getattr(model, "_eig_cache", None)
    if cache is not None and cache[0] is model.covars_:
        lam = cache[1].transpose(1, 0, 2).reshape(k, nf)
        vec = cache[2].transpose(1, 0, 2, 3).reshape(k, nf, nf)
        prec = np.matmul(vec / lam[:, None, :], vec.transpose(0, 2, 1))
        return (prec, np.log(lam).sum(axis=1),
                lambda j: vec[j].T / np.sqrt(lam[j])[:, None])
    cov = np.asarray(model.covars_, dtype=float).transpose(1, 0, 2, 3).reshape(k, nf, nf)
    chol = _cholesky_lower(cov)
    inv = _inverse_lower(chol)
    return (np.matmul(inv.transpose(0, 2, 1), inv),
            2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1), lambda j: inv[j])


def log_densities(model: Any, terms: FrameTerms, weights: dict[str, Any]) -> np.ndarray:
    """Weighted component log-densities of every frame, components first:
    ``(n_mix * n_components, n_frames)``, component ``j = m * n_components + s`` (so the
    reductions over mixture components run across contiguous rows)."""
    out = np.dot(weights["w"].T, terms.z.T)
    out += weights["const"][:, None]
    X = terms.X
    nf = X.shape[1]
    for j in weights["exact"]:  # (rare) degenerate components only
        d = X - weights["means"][j]
        if terms.covariance_type == "diag":
            var = weights["var"][j]
            with np.errstate(over="ignore", divide="ignore"):
                out[j] = -0.5 * (nf * _LOG_2PI + np.log(var).sum()
                                 + (d * d / var).sum(axis=1)) + weights["log_w"][j]
        else:
            y = d @ weights["whiten"](j).T
            out[j] = -0.5 * np.einsum("ti,ti->t", y, y) + weights["base"][j]
    return out


def _mixture_posteriors(dens: np.ndarray, nm: int) -> tuple[np.ndarray, np.ndarray]:
    """Per state and frame the log-sum-exp over its mixture components, ``(n, n_comp)``, and
    each component's share of it, ``(n_mix, n_comp, n)`` (one ``exp`` per component and
    frame, shared by both; a state no component can emit gets shares 0, or 1 with a single
    component, as FastGMMHMM's chunked E-step)."""
    k, n = dens.shape
    d = dens.reshape(nm, k // nm, n)
    top = d.max(axis=0)
    finite = np.isfinite(top)
    shift = np.where(finite, top, 0.0)
    share = d - shift
    np.maximum(share, -700.0, out=share)  # exp underflow is slow; e^-700 is nothing here
    np.exp(share, out=share)
    total = share.sum(axis=0)
    with np.errstate(divide="ignore"):
        lse = np.log(total) + shift
    lse[~finite] = top[~finite]
    share /= np.where(finite, total, 1.0)
    if not finite.all():
        share[:, ~finite] = 0.0 if nm > 1 else 1.0
    return np.ascontiguousarray(lse.T), share


@nb.njit(cache=True)
def _forward_backward(startprob, transmat, lse, starts, ends):
    """Forward-backward of every sequence: total log-likelihood, state posteriors, the
    summed first-frame posteriors and the expected transition counts.

    Rabiner's scaled recursions: per frame, the emissions relative to the frame's best state
    (``exp(lse - max)``, one ``exp`` per state) and the forward variables normalised to sum
    to 1; the log-likelihood is the sum of the logs of the normalisers and of the maxima.
    That is hmmlearn's log-space result to rounding with ``n_states`` exponentials per frame
    instead of ``3 n_states**2``. A sequence where a normaliser falls below ``_MIN_SCALE``
    (a frame that no state reachable from the previous ones can emit within about exp(-644)
    of the best: the scaled numbers would lose precision in subnormals), or where a
    posterior or transition count is not finite, is redone in log space
    (:func:`_forward_backward_log`).
    """
    n, nc = lse.shape
    post = np.empty((n, nc))
    start_sum = np.zeros(nc)
    trans_sum = np.zeros((nc, nc))
    emis = np.empty((n, nc))
    alpha = np.empty((n, nc))
    beta = np.empty((n, nc))
    scale = np.empty(n)
    trans_seq = np.empty((nc, nc))
    total = 0.0
    for s in range(starts.size):
        a, b = starts[s], ends[s]
        log_prob = 0.0
        ok = True
        for t in range(a, b):
            m = -np.inf
            for j in range(nc):
                if lse[t, j] > m:
                    m = lse[t, j]
            if not np.isfinite(m):
                ok = False
                break
            log_prob += m
            for j in range(nc):
                emis[t, j] = np.exp(lse[t, j] - m)
        if ok:
            for t in range(a, b):
                c = 0.0
                for j in range(nc):
                    if t == a:
                        v = startprob[j]
                    else:
                        v = 0.0
                        for i in range(nc):
                            v += alpha[t - 1, i] * transmat[i, j]
                    v *= emis[t, j]
                    alpha[t, j] = v
                    c += v
                if not (c > _MIN_SCALE and np.isfinite(c)):
                    ok = False
                    break
                scale[t] = c
                log_prob += np.log(c)
                for j in range(nc):
                    alpha[t, j] /= c
        if ok:
            for j in range(nc):
                beta[b - 1, j] = 1.0
            for t in range(b - 2, a - 1, -1):
                for i in range(nc):
                    v = 0.0
                    for j in range(nc):
                        v += transmat[i, j] * emis[t + 1, j] * beta[t + 1, j]
                    beta[t, i] = v / scale[t + 1]
            for t in range(a, b):
                norm = 0.0
                for i in range(nc):
                    post[t, i] = alpha[t, i] * beta[t, i]
                    norm += post[t, i]
                if not (norm > 0.0 and np.isfinite(norm)):
                    ok = False
                    break
                for i in range(nc):
                    post[t, i] /= norm
        if ok:
            trans_seq[:, :] = 0.0
            for t in range(a, b - 1):
                for j in range(nc):
                    w = emis[t + 1, j] * beta[t + 1, j] / scale[t + 1]
                    for i in range(nc):
                        trans_seq[i, j] += alpha[t, i] * transmat[i, j] * w
            for i in range(nc):
                for j in range(nc):
                    if not np.isfinite(trans_seq[i, j]):
                        ok = False
        if not ok:  # scaled passes out of range: this sequence in log space
            total += _forward_backward_log(startprob, transmat, lse, a, b, post, start_sum,
                                           trans_sum)
            continue
        for i in range(nc):
            start_sum[i] += post[a, i]
            for j in range(nc):
                trans_sum[i, j] += trans_seq[i, j]
        total += log_prob
    return total, post, start_sum, trans_sum


@nb.njit(cache=True)
def _forward_backward_log(startprob, transmat, lse, a, b, post, start_sum, trans_sum):
    """:func:`_forward_backward` of the sequence ``a:b`` in log space, hmmlearn's recursions
    (maximum-shifted sums, posteriors zero below exp(-700)); returns its log-likelihood."""
    nc = lse.shape[1]
    log_start = np.empty(nc)
    log_a = np.empty((nc, nc))
    for i in range(nc):
        log_start[i] = np.log(startprob[i]) if startprob[i] > 0 else -np.inf
        for j in range(nc):
            log_a[i, j] = np.log(transmat[i, j]) if transmat[i, j] > 0 else -np.inf
    m = b - a
    fwd = np.empty((m, nc))
    bwd = np.empty((m, nc))
    buf = np.empty(nc)
    for i in range(nc):
        fwd[0, i] = log_start[i] + lse[a, i]
    for t in range(1, m):
        for j in range(nc):
            for i in range(nc):
                buf[i] = fwd[t - 1, i] + log_a[i, j]
            fwd[t, j] = _lse(buf) + lse[a + t, j]
    log_prob = _lse(fwd[m - 1])
    for i in range(nc):
        bwd[m - 1, i] = 0.0
    for t in range(m - 2, -1, -1):
        for i in range(nc):
            for j in range(nc):
                buf[j] = log_a[i, j] + lse[a + t + 1, j] + bwd[t + 1, j]
            bwd[t, i] = _lse(buf)
    for t in range(m):
        for i in range(nc):
            buf[i] = fwd[t, i] + bwd[t, i]
        norm = _lse(buf)
        for i in range(nc):
            d = buf[i] - norm
            post[a + t, i] = np.exp(d) if d > -700.0 else 0.0
    for i in range(nc):
        start_sum[i] += post[a, i]
    for t in range(m - 1):
        for i in range(nc):
            for j in range(nc):
                trans_sum[i, j] += np.exp(fwd[t, i] + log_a[i, j] + lse[a + t + 1, j]
                                          + bwd[t + 1, j] - log_prob)
    return log_prob


@nb.njit(cache=True)
def _lse(v):
    """hmmlearn's log-sum-exp of a short vector."""
    m = -np.inf
    for i in range(v.size):
        if v[i] > m:
            m = v[i]
    if np.isinf(m):
        return m
    acc = 0.0
    for i in range(v.size):
        acc += np.exp(v[i] - m)
    return np.log(acc) + m


def fast_estep(model: Any, terms: FrameTerms) -> tuple[dict[str, Any], float]:
    """One E-step of ``model`` (a FastGMMHMM, "diag" or "full", log implementation) over the
    frames of ``terms``: hmmlearn's statistics dictionary and the total log-likelihood."""
    from lsfcorpus.annotation.gmmhmm import _finish_sq_dev_diag

    nc, nm = model.n_components, model.n_mix
    X = terms.X
    n, nf = X.shape
    weights = _component_weights(model, terms)
    lse, g = _mixture_posteriors(log_densities(model, terms, weights), nm)
    total, post, start_sum, trans_sum = _forward_backward(
        np.asarray(model.startprob_, dtype=float), np.asarray(model.transmat_, dtype=float),
        lse, terms.starts, terms.ends)
    stats = model._initialize_sufficient_statistics()
    stats["nobs"] = int(terms.starts.size)
    if "s" in model.params:
        stats["start"] += start_sum
    if "t" in model.params:
        stats["trans"] += trans_sum
    g *= post.T[None]
    g = g.reshape(nm * nc, n)  # responsibilities, components first (mixture-major)
    nk = g.sum(axis=1)
    stats["post_mix_sum"] += nk.reshape(nm, nc).T
    stats["post_sum"] += post.sum(axis=0)
    if "m" not in model.params and "c" not in model.params:
        return stats, float(total)
    sums = g @ terms.z
    s1 = sums[:, -nf:]  # sum g (x - c)
    if "m" in model.params:
        stats["m_n"] += (s1 + nk[:, None] * terms.centre).reshape(nm, nc, nf).transpose(1, 0, 2)
    if "c" in model.params:
        mu = weights["means"] - terms.centre  # the E-step's (old) means, as hmmlearn
        if terms.covariance_type == "diag":
            floor = None if model.covar_floor is None else np.asarray(model.covar_floor, float)
            c_n = _finish_sq_dev_diag(sums[:, :nf], s1, mu, nk, g.T, X, weights["means"],
                                      floor=floor)
            stats["c_n"] += c_n.reshape(nm, nc, nf).transpose(1, 0, 2)
        else:
            ia, ib = terms.pairs
            s2 = np.empty((nm * nc, nf, nf))
            s2[:, ia, ib] = sums[:, :ia.size]
            s2[:, ib, ia] = sums[:, :ia.size]
            cross = mu[:, :, None] * s1[:, None, :]
            c_n = (s2 - cross - np.swapaxes(cross, 1, 2)
                   + nk[:, None, None] * (mu[:, :, None] * mu[:, None]))
            c_n = 0.5 * (c_n + np.swapaxes(c_n, 1, 2))
            stats["c_n"] += c_n.reshape(nm, nc, nf, nf).transpose(1, 0, 2, 3)
    return stats, float(total)
