"""The ``temporal`` mode: ADMM over a take with a roughness prior (solve docstring).

:func:`_temporal` refines the per-frame ``sparse`` solution into the optimum of
:func:`lsfcorpus.synthesis.solve.take_objective`; the compiled band kernels factor and
solve the pentadiagonal roughness systems, :func:`temporal_chains` says which frames the
roughness couples.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba as nb
import numpy as np
from threadpoolctl import threadpool_limits

from lsfcorpus.synthesis.kernels import _FM, _residuals

if TYPE_CHECKING:
    from lsfcorpus.synthesis.solve import SolveParams

__all__ = ["temporal_chains"]

_ADMM_RELAX = 1.6  # over-relaxation of the temporal ADMM (1.5–1.8 is the usual range)


@nb.njit(cache=True)
def _d2_bands(j, n):  # pragma: no cover
    """Row j of D2ᵀD2 for a chain of n frames: (A[j, j], A[j, j−1], A[j, j−2]); D2's row k
    puts (1, −2, 1) at frames k, k+1, k+2 (k = 0 … n−3)."""
    d0 = 0.0
    if j <= n - 3:
        d0 += 1.0
    if 1 <= j <= n - 2:
        d0 += 4.0
    if 2 <= j <= n - 1:
        d0 += 1.0
    d1 = 0.0
    if 1 <= j <= n - 2:
        d1 -= 2.0  # row k = j − 1: frames j − 1 (1) and j (−2)
    if 2 <= j <= n - 1:
        d1 -= 2.0  # row k = j − 2: frames j − 1 (−2) and j (1)
    d2 = 1.0 if 2 <= j <= n - 1 else 0.0
    return d0, d1, d2


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _band_factor(starts, ends, diag, wr, L0, L1, L2):  # pragma: no cover
    """Banded Cholesky, per chain [start, end) and per column p, of
    ``diag(diag[:, p]) + 2·wr·D2ᵀD2``: bands L0 (diagonal), L1 (L[i, i−1]), L2 (L[i, i−2])."""
    b = diag.shape[1]
    for p in nb.prange(b):
        for s_ in range(starts.shape[0]):
            a, e = starts[s_], ends[s_]
            n = e - a
            for j in range(n):
                i = a + j
                d0, d1, d2 = _d2_bands(j, n)
                l2 = 2.0 * wr * d2 / L0[i - 2, p] if j >= 2 else 0.0
                l1 = 0.0
                if j >= 1:
                    t = 2.0 * wr * d1
                    if j >= 2:
                        t -= l2 * L1[i - 1, p]
                    l1 = t / L0[i - 1, p]
                L2[i, p] = l2
                L1[i, p] = l1
                L0[i, p] = np.sqrt(diag[i, p] + 2.0 * wr * d0 - l1 * l1 - l2 * l2)


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _band_solve(starts, ends, L0, L1, L2, n_blocks, R):  # pragma: no cover
    """Solve the factored banded systems of :func:`_band_factor` in place, R (n, b); the
    columns in ``n_blocks`` blocks so that each thread reads contiguous rows."""
    b = R.shape[1]
    for blk in nb.prange(n_blocks):
        p0 = blk * b // n_blocks
        p1 = (blk + 1) * b // n_blocks
        for s_ in range(starts.shape[0]):
            a, e = starts[s_], ends[s_]
            for i in range(a, e):
                for p in range(p0, p1):
                    t = R[i, p]
                    if i - 1 >= a:
                        t -= L1[i, p] * R[i - 1, p]
                    if i - 2 >= a:
                        t -= L2[i, p] * R[i - 2, p]
                    R[i, p] = t / L0[i, p]
            for i in range(e - 1, a - 1, -1):
                for p in range(p0, p1):
                    t = R[i, p]
                    if i + 1 < e:
                        t -= L1[i + 1, p] * R[i + 1, p]
                    if i + 2 < e:
                        t -= L2[i + 2, p] * R[i + 2, p]
                    R[i, p] = t / L0[i, p]


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _frame_grad(X, QDX, C, vis, has_data, D, w, p_reg, n_chunks, out):  # pragma: no cover
    """out[i] = 2(Q_i x_i − c_i): ``QDX[i] = DᵀD x_i`` (one BLAS product for all frames)
    downdated by the frame's missing markers' rows, times ``w[i] = 1/(n_c κ)``, plus the
    Tikhonov term; 0 for frames without data."""
    f, b = X.shape
    m = vis.shape[1]
    for ch in nb.prange(n_chunks):
        g = np.empty(b)
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            if not has_data[i]:
                for q in range(b):
                    out[i, q] = 0.0
                continue
            for q in range(b):
                g[q] = QDX[i, q]
            for k in range(m):
                if not vis[i, k]:
                    for r in range(3 * k, 3 * k + 3):
                        t = 0.0
                        for q in range(b):
                            t += D[r, q] * X[i, q]
                        for q in range(b):
                            g[q] -= D[r, q] * t
            for q in range(b):
                out[i, q] = 2.0 * (g[q] * w[i] + p_reg * X[i, q] - C[i, q])


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _box_step(X, W, U, lo, hi, relax, n_chunks, prim, dual):  # pragma: no cover
    """ADMM W- and U-steps (the bounds: a clip), over-relaxed; ``prim[ch]`` and ``dual[ch]``
    get the chunk's largest |X − W| and |ΔW|."""
    f, b = X.shape
    for ch in nb.prange(n_chunks):
        big = 0.0
        mv = 0.0
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            for p in range(b):
                wo = W[i, p]
                xh = relax * X[i, p] + (1.0 - relax) * wo
                wn = min(max(xh + U[i, p], lo), hi)
                U[i, p] += xh - wn
                W[i, p] = wn
                big = max(big, abs(X[i, p] - wn))
                mv = max(mv, abs(wn - wo))
        prim[ch] = big
        dual[ch] = mv


def temporal_chains(valid: np.ndarray, rate: float, gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of the chains the roughness couples: runs of frames from a valid frame
    to a valid frame, cut where more than ``gap_s · rate`` consecutive frames are invalid."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cut = np.flatnonzero(np.diff(idx) - 1 > gap_s * rate)
    starts = np.concatenate([idx[:1], idx[cut + 1]]).astype(np.int64)
    ends = np.concatenate([idx[cut], idx[-1:]]).astype(np.int64) + 1
    return starts, ends


def _admm_loop(Xs, W, U, QD, V, C, vis_s, has, D, w, p_reg, wr, same, rho, base, chains, bands,
               n_blocks, nch, params) -> int:
    """The ADMM iterations of :func:`_temporal` (arrays updated in place); returns the
    iterations used, ``admm_iter + 1`` if the tolerance was not met."""
    c0, c1 = chains
    L0, L1, L2 = bands
    n = Xs.shape[0]
    grad = np.empty_like(Xs)
    prim, dual = np.zeros(nch), np.zeros(nch)
    lo, hi = float(params.l_inf), float(params.l_sup)
    for it in range(1, params.admm_iter + 1):
        _frame_grad(Xs, Xs @ QD, C, vis_s, has, D, w, float(p_reg), nch, grad)
        if n >= 3:
            d2 = (Xs[:-2] - 2.0 * Xs[1:-1] + Xs[2:]) * (2.0 * wr * same[:, None])
            grad[:-2] += d2
            grad[1:-1] -= 2.0 * d2
            grad[2:] += d2
        grad += rho * (Xs - W + U)
        R = np.ascontiguousarray(grad @ V)
        _band_solve(c0, c1, L0, L1, L2, n_blocks, R)
        Xs -= R @ V.T
        _box_step(Xs, W, U, lo, hi, _ADMM_RELAX, nch, prim, dual)
        r_p, r_d = prim.max(), dual.max()
        if max(r_p, r_d) <= params.admm_tol:
            return it
        # Residual balancing (Boyd et al. 2011, §3.4.1): refactoring costs O(f·b) here.
        if it % 5 == 0 and (r_p > 5 * r_d or r_d > 5 * r_p):
            new = float(np.clip(rho * np.sqrt(r_p / max(r_d, 1e-300)), rho / 10, rho * 10))
            U *= rho / new
            rho = new
            _band_factor(c0, c1, base + rho, wr, L0, L1, L2)
    return params.admm_iter + 1


def _temporal(Dm, Cm, vis, valid, D, QD, kappa, p_reg, l1, wr, rate, params: SolveParams,
              n_chunks, X, resid, iters, conv) -> None:
    """Refine the per-frame ``sparse`` solution X in place into the ``temporal`` optimum.

    ``wr`` is the roughness weight (:func:`lsfcorpus.synthesis.solve.roughness_weight`).

    Proximal ADMM with one split, X = W (W carries the bounds): the X-step minimises the
    data, Tikhonov, ℓ1 and roughness terms exactly for frames that see every marker, by
    one step with the majoriser ``M = blockdiag(2 a_i S + 2p) + 2wr·D2ᵀD2 + ρ``, S the
    full-visibility data Hessian and ``a_i = n_full / n_c,i`` (a frame with missing
    markers has a data Hessian below ``a_i S``). All frames share S's eigenvectors, so in
    that basis M is one pentadiagonal system per coefficient and chain: an X-step costs
    three (f, b) × (b, b) products and banded solves. The semi-proximal ADMM converges for
    any such M ⪰ the Hessian (Fazel, Pong, Sun, Tseng 2013).
    """
    b = X.shape[1]
    m = vis.shape[1]
    rho = float(params.admm_rho)
    starts, ends = temporal_chains(valid, rate, params.temporal_gap_s)
    sel = np.concatenate([np.arange(a, e) for a, e in zip(starts, ends, strict=True)])
    lens = ends - starts
    cs = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    c0, c1 = cs[:-1].copy(), cs[1:].copy()
    chain = np.repeat(np.arange(lens.size), lens)
    has = valid[sel]
    vis_s = np.ascontiguousarray(vis[sel])
    n_c = 3 * vis_s.sum(axis=1)
    w = np.where(has, 1.0 / (np.maximum(n_c, 1) * kappa), 0.0)
    C = np.where(has[:, None], Cm[sel] * w[:, None] - 0.5 * l1, 0.0)
    lam, V = np.linalg.eigh(QD / (3 * m * kappa))
    lam = np.clip(lam, 0.0, None)
    scale = np.where(has, 3.0 * m / np.maximum(n_c, 1), 0.0)
    diag = 2.0 * scale[:, None] * lam[None] + 2.0 * p_reg * has[:, None] + rho
    L0, L1, L2 = (np.empty_like(diag) for _ in range(3))
    _band_factor(c0, c1, diag, wr, L0, L1, L2)
    base = diag - rho
    # Start: the per-frame solution; invalid frames inside a chain from their neighbours.
    Xs = X[sel]
    ok = np.flatnonzero(has)
    if ok.size < has.size:
        gaps = np.flatnonzero(~has)
        for p in range(b):  # columns, not frames
            Xs[gaps, p] = np.interp(gaps, ok, Xs[ok, p])
    Xs = np.ascontiguousarray(Xs)
    W = Xs.copy()
    U = np.zeros_like(Xs)
    n = Xs.shape[0]
    nch = int(min(n, n_chunks))
    n_blocks = int(min(b, nb.get_num_threads()))
    same = chain[:-2] == chain[2:] if n >= 3 else np.zeros(0, bool)  # triples inside a chain
    # (f, b) × (b, b) products are small: a threaded BLAS beside numba's threads only spins
    # and contends (measured: 23 ms per iteration on 1,000 frames, against 4 ms without).
    with threadpool_limits(limits=1, user_api="blas"):
        used = _admm_loop(Xs, W, U, QD, V, C, vis_s, has, D, w, p_reg, wr, same, rho, base,
                          (c0, c1), (L0, L1, L2), n_blocks, nch, params)
    keep = np.ones_like(has) if params.bridge_invalid else has
    X[sel[keep]] = W[keep]
    _residuals(Dm, vis, valid, D, X, resid)
    iters[valid] += min(used, params.admm_iter)
    conv[valid] &= used <= params.admm_iter
