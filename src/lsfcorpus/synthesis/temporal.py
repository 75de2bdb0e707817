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
_BALANCE = (5, 5.0)  # residual balancing: every 5 iterations, when the residuals differ > 5×
_RESTART = 0.999  # the momentum restarts when the combined residual falls by less than 0.1 %
_F32_FLOOR = 1e-5  # the float32 phase stops at admm_tol, but not below 1e-5 (float32
# rounding of the iterates is ~1e-7; the float64 phase goes on from there)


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
    ``diag(diag[:, p]) + 2·wr·D2ᵀD2``: bands 1/L0 (the reciprocal diagonal), L1 (L[i, i−1]),
    L2 (L[i, i−2]), stored in float32 (half the memory traffic of a solve).

    The recurrence reads back the stored (rounded) entries, so the solves apply exactly
    ``(L̃L̃ᵀ)⁻¹`` of the stored factor L̃: a majoriser within ~1e-7 of the exact one, far
    inside its margin ρ over the Hessian, so the ADMM and its optimum are unchanged."""
    b = diag.shape[1]
    for p in nb.prange(b):
        for s_ in range(starts.shape[0]):
            a, e = starts[s_], ends[s_]
            n = e - a
            for j in range(n):
                i = a + j
                d0, d1, d2 = _d2_bands(j, n)
                l2 = 0.0
                if j >= 2:
                    L2[i, p] = 2.0 * wr * d2 * L0[i - 2, p]
                    l2 = float(L2[i, p])
                else:
                    L2[i, p] = 0.0
                l1 = 0.0
                if j >= 1:
                    t = 2.0 * wr * d1
                    if j >= 2:
                        t -= l2 * L1[i - 1, p]
                    L1[i, p] = t * L0[i - 1, p]
                    l1 = float(L1[i, p])
                else:
                    L1[i, p] = 0.0
                L0[i, p] = 1.0 / np.sqrt(diag[i, p] + 2.0 * wr * d0 - l1 * l1 - l2 * l2)


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _band_solve(starts, ends, L0, L1, L2, n_blocks, R, Y):  # pragma: no cover
    """The X-step in the eigenbasis: solve the factored banded systems of
    :func:`_band_factor` for R (n, b) in place and take the step, ``Y −= R``; the columns
    in ``n_blocks`` blocks so that each thread reads contiguous rows.

    The two previous rows of the substitution are carried in small buffers of their own,
    not read back from R: the compiler cannot tell that a write to row i leaves row i − 1
    alone, and would not vectorise the loop over columns (measured: 1.5–2× slower)."""
    b = R.shape[1]
    for blk in nb.prange(n_blocks):
        p0 = blk * b // n_blocks
        p1 = (blk + 1) * b // n_blocks
        nw = p1 - p0
        m1 = np.empty(nw, R.dtype)  # the solution at rows i − 1 and i − 2 (i + 1, i + 2)
        m2 = np.empty(nw, R.dtype)
        cur = np.empty(nw, R.dtype)
        for s_ in range(starts.shape[0]):
            a, e = starts[s_], ends[s_]
            m1[:] = 0.0
            m2[:] = 0.0
            for i in range(a, e):
                r, l0, l1, l2 = R[i, p0:p1], L0[i, p0:p1], L1[i, p0:p1], L2[i, p0:p1]
                for q in range(nw):  # L1, L2 at a chain's first rows are 0 (_band_factor)
                    cur[q] = (r[q] - l1[q] * m1[q] - l2[q] * m2[q]) * l0[q]
                for q in range(nw):
                    m2[q] = m1[q]
                    m1[q] = cur[q]
                    r[q] = cur[q]
            m1[:] = 0.0
            m2[:] = 0.0
            for i in range(e - 1, a - 1, -1):
                r, y, l0 = R[i, p0:p1], Y[i, p0:p1], L0[i, p0:p1]
                # L[i+1, i] and L[i+2, i] (any row of the chain where they do not exist:
                # m1, m2 are 0 there)
                l1 = L1[min(i + 1, e - 1), p0:p1]
                l2 = L2[min(i + 2, e - 1), p0:p1]
                for q in range(nw):
                    cur[q] = (r[q] - l1[q] * m1[q] - l2[q] * m2[q]) * l0[q]
                for q in range(nw):
                    m2[q] = m1[q]
                    m1[q] = cur[q]
                    r[q] = cur[q]
                    y[q] -= cur[q]


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _frame_grad(Y, Zh, Ch, lam_q, miss_ptr, miss_rows, has_data, DV, w, p_reg, wr, rho, same,
                n_chunks, out):  # pragma: no cover
    """The gradient of the X-step's objective in the eigenbasis (``Y = X V``, ``Zh = (W −
    U) V``, ``Ch = C V``): per frame ``2(w_i Λ y_i − c_i) + 2p y_i`` downdated by the
    frame's missing markers' rows of ``DV = D V`` (rows ``miss_rows[miss_ptr[i]:miss_ptr[i +
    1]]``, none for frames without data; :func:`_missing_rows`), plus
    the roughness ``2wr (D2ᵀD2 Y)_i`` over the triples inside a chain (``same``) and
    ``ρ (y_i − ẑ_i)``."""
    f, b = Y.shape
    n3 = f - 2
    c2 = 2.0 * wr
    for ch in nb.prange(n_chunks):
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            # Branch-free rows (so the loop over q vectorises): the triples (i, i+1, i+2),
            # (i−1, i, i+1), (i−2, i−1, i) inside a chain weigh 1, the others 0 (their
            # rows clamped into the array).
            a0 = c2 if i <= n3 - 1 and same[i] else 0.0
            a1 = -2.0 * c2 if 1 <= i <= n3 and same[i - 1] else 0.0
            a2 = c2 if 2 <= i and i - 2 < n3 and same[i - 2] else 0.0
            ym2, ym1 = Y[max(i - 2, 0)], Y[max(i - 1, 0)]
            y0, yp1, yp2 = Y[i], Y[min(i + 1, f - 1)], Y[min(i + 2, f - 1)]
            hd = 1.0 if has_data[i] else 0.0
            wi = 2.0 * w[i]
            pr = 2.0 * p_reg * hd
            zr, cr, o = Zh[i], Ch[i], out[i]
            for q in range(b):
                y = y0[q]
                r = (a0 * (y - 2.0 * yp1[q] + yp2[q]) + a1 * (ym1[q] - 2.0 * y + yp1[q])
                     + a2 * (ym2[q] - 2.0 * ym1[q] + y))
                o[q] = rho * (y - zr[q]) + (wi * lam_q[q] + pr) * y - 2.0 * hd * cr[q] + r
            for j in range(miss_ptr[i], miss_ptr[i + 1]):
                dv = DV[miss_rows[j]]
                t = 0.0
                for q in range(b):
                    t += dv[q] * y0[q]
                t *= wi
                for q in range(b):
                    o[q] -= dv[q] * t


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _box_step(Y, V, VT, T, S, Zh, lo, hi, relax, beta, n_chunks, prim, dual,
              sq):  # pragma: no cover
    """ADMM W- and U-steps (the bounds: a clip), over-relaxed and extrapolated, from the
    X-step's ``Y = X V``.

    The state is ``T = W + U`` (``W = Π(T)``, ``U = T − Π(T)``): ``S ← relax·X + T −
    relax·Π(T)`` is the new state, and the next iteration starts from ``T ← S + β(S −
    S_old)`` (momentum; β = 0 is plain ADMM); writes ``Zh = (W − U) V`` of that start. Rows
    go in blocks of 64 through X = Y Vᵀ and back, so each array is read or written once.
    ``prim[ch]``, ``dual[ch]`` get the chunk's largest |X − W| and |ΔW|, ``sq[ch]`` the sum
    of their squares."""
    f, b = Y.shape
    blk = 64
    for ch in nb.prange(n_chunks):
        big = 0.0
        mv = 0.0
        s2 = 0.0
        i0 = ch * f // n_chunks
        i1 = (ch + 1) * f // n_chunks
        X = np.empty((blk, b), dtype=Y.dtype)
        Z = np.empty((blk, b), dtype=Y.dtype)
        for r0 in range(i0, i1, blk):
            r1 = min(r0 + blk, i1)
            k = r1 - r0
            Xb = X[:k]
            Zb = Z[:k]
            np.dot(Y[r0:r1], VT, Xb)
            for j in range(k):
                i = r0 + j
                for p in range(b):
                    t = T[i, p]
                    wo = min(max(t, lo), hi)
                    x = Xb[j, p]
                    tn = relax * x + t - relax * wo
                    wn = min(max(tn, lo), hi)
                    th = tn + beta * (tn - S[i, p])
                    S[i, p] = tn
                    T[i, p] = th
                    Zb[j, p] = 2.0 * min(max(th, lo), hi) - th
                    big = max(big, abs(x - wn))
                    mv = max(mv, abs(wn - wo))
                    s2 += (x - wn) ** 2 + (wn - wo) ** 2
            np.dot(Zb, V, Zh[r0:r1])
        prim[ch] = big
        dual[ch] = mv
        sq[ch] = s2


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


def _missing_rows(vis: np.ndarray, has: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ptr, rows): the rows of D (3 per marker) of each frame's missing markers, frame i's
    in ``rows[ptr[i]:ptr[i + 1]]``; none for frames without data. A list, not a scan of
    every marker of every frame in each ADMM iteration."""
    miss = ~vis & has[:, None]
    ptr = np.concatenate([[0], np.cumsum(3 * miss.sum(axis=1))]).astype(np.int64)
    k = np.nonzero(miss)[1]
    return ptr, (3 * k[:, None] + np.arange(3)).ravel().astype(np.int64)


def _admm_phase(state, V, eig, C, data, w, p_reg, wr, same, base, chains, bands, n_blocks,
                nch, tol, its, lo, hi):
    """ADMM iterations ``its = (first, last)`` in the dtype of ``state = (Y, T, Zh, rho)``
    (updated in place) until the residuals are within ``tol``; returns the last iteration
    done and whether ``tol`` was met.

    Each iteration's start is extrapolated along the last step (Nesterov momentum with
    adaptive restart, Goldstein, O'Donoghue, Setzer, Baraniuk 2014, "Fast alternating
    direction optimization methods"): the momentum is dropped, and the iteration restarts
    from the plain ADMM point, whenever the combined residual (Σ |X − W|² + |ΔW|²) fails to
    fall, and whenever ρ changes. Measured on bench_solve's 30,000-frame takes: 25 % fewer
    iterations on ICT (413 → 309) and 22 % on the demo rig (502 → 392), each ending as close
    to or closer to a tight reference (max |ΔX| 4.5e-4 → 2.4e-4 and 1.5e-4 → 1.5e-4)."""
    Y, T, Zh, rho = state
    c0, c1 = chains
    L0, L1, L2 = bands
    lam_q, DV = eig
    miss_ptr, miss_rows, has = data
    dt = Y.dtype
    V = V.astype(dt)
    VT = np.ascontiguousarray(V.T)
    lam_q, DV, C = lam_q.astype(dt), DV.astype(dt), C.astype(dt)
    G = np.empty_like(Y)
    S = T.copy()  # the plain (not extrapolated) ADMM state
    prim, dual, sq = np.zeros(nch), np.zeros(nch), np.zeros(nch)
    alpha, beta, last = 1.0, 0.0, np.inf

    def restart() -> None:
        T[:] = S
        Zh[:] = (2 * np.clip(T, lo, hi) - T) @ V

    for it in range(its[0], its[1] + 1):
        _frame_grad(Y, Zh, C, lam_q, miss_ptr, miss_rows, has, DV, w, float(p_reg), float(wr),
                    float(rho), same, nch, G)
        _band_solve(c0, c1, L0, L1, L2, n_blocks, G, Y)
        _box_step(Y, V, VT, T, S, Zh, lo, hi, _ADMM_RELAX, beta, nch, prim, dual, sq)
        r_p, r_d = prim.max(), dual.max()
        if max(r_p, r_d) <= tol:
            T[:] = S
            state[3] = rho
            return it, True
        combined = float(sq.sum())
        if combined > _RESTART * last:
            alpha, beta = 1.0, 0.0
            restart()
        else:
            a_new = (1.0 + np.sqrt(1.0 + 4.0 * alpha * alpha)) / 2.0
            alpha, beta = a_new, (alpha - 1.0) / a_new
        last = combined
        # Residual balancing (Boyd et al. 2011, §3.4.1): refactoring costs O(f·b) here.
        if it % _BALANCE[0] == 0 and (r_p > _BALANCE[1] * r_d or r_d > _BALANCE[1] * r_p):
            new = float(np.clip(rho * np.sqrt(r_p / max(r_d, 1e-300)), rho / 10, rho * 10))
            W = np.clip(S, lo, hi)
            S[:] = W + (S - W) * (rho / new)
            restart()
            rho = new
            alpha, beta, last = 1.0, 0.0, np.inf
            _band_factor(c0, c1, base + rho, wr, L0, L1, L2)
    T[:] = S
    state[3] = rho
    return its[1], False


def _admm_loop(Xs, V, eig, C, data, w, p_reg, wr, same, rho, base, chains, bands, n_blocks,
               nch, params) -> tuple[np.ndarray, int]:
    """The ADMM iterations of :func:`_temporal` from the start ``Xs``; returns W and the
    iterations used, ``admm_iter + 1`` if the tolerance was not met.

    The X-step runs in the eigenbasis (``Y = X V``), where the full-visibility data term is
    diagonal; the clip needs X, so each iteration goes to X and back once, inside
    :func:`_box_step`: three passes over the (f, b) arrays an iteration. The iterations
    run in float32 (half the memory traffic; rounding ~1e-7) until the residuals are
    within ``admm_tol`` (floored at ``_F32_FLOOR``; at most half the iterations), then in
    float64 until they are within ``admm_tol`` there too, usually one iteration that
    certifies the float32 point: the same iteration, ρ schedule and stopping test, so the
    same optimum. Measured on the bench's 30,000-frame takes (ICT and demo rigs): float32
    needs as many iterations as float64 did (378 and 477) and ends as close to a tight
    reference (max |ΔX| 1.9e-4 and 1.5e-4), and the solve does 25–35 % more frames a
    second than when float32 stopped at 10 × admm_tol."""
    lo, hi = float(params.l_inf), float(params.l_sup)
    args = (V, eig, C, data, w, p_reg, wr, same, base, chains, bands, n_blocks, nch)
    f32 = [np.ascontiguousarray(Xs @ V, np.float32), Xs.astype(np.float32), None, rho]
    f32[2] = f32[0].copy()  # W = Xs, U = 0: Zh = (W − U) V = Y
    n_it = params.admm_iter
    tol32 = max(params.admm_tol, _F32_FLOOR)
    used, _ = _admm_phase(f32, *args, tol32, (1, max(1, n_it // 2)), lo, hi)
    Y, T, _, rho = f32
    T = T.astype(np.float64)
    W = np.clip(T, lo, hi)
    f64 = [Y.astype(np.float64), T, (2 * W - T) @ V, rho]
    # The float64 phase goes on with the same iteration count (the ρ-balancing schedule).
    used, ok = _admm_phase(f64, *args, params.admm_tol, (used + 1, max(used + 1, n_it)), lo, hi)
    return np.clip(f64[1], lo, hi), used if ok and used <= n_it else n_it + 1


def _temporal(Dm, Cm, vis, valid, D, QD, kappa, p_reg, l1, wr, rate, params: SolveParams,
              n_chunks, X, resid, iters, conv) -> None:
    """Refine the per-frame ``sparse`` solution X in place into the ``temporal`` optimum.

    ``wr`` is the roughness weight (:func:`lsfcorpus.synthesis.solve.roughness_weight`).

    Proximal ADMM with one split, X = W (W carries the bounds): the X-step minimises the
    data, Tikhonov, ℓ1 and roughness terms exactly for frames that see every marker, by
    one step with the majoriser ``M = blockdiag(2 a_i S + 2p) + 2wr·D2ᵀD2 + ρ``, S the
    full-visibility data Hessian and ``a_i = n_full / n_c,i`` (a frame with missing
    markers has a data Hessian below ``a_i S``). All frames share S's eigenvectors, so in
    that basis M is one pentadiagonal system per coefficient and chain; the X-step runs in
    that basis (the missing markers' rows downdated there), and an iteration costs two
    (f, b) × (b, b) products, done in row blocks inside the clip (:func:`_box_step`). The
    semi-proximal ADMM converges for any such M ⪰ the Hessian (Fazel, Pong, Sun, Tseng
    2013); the float32 band factor is such an M (:func:`_band_factor`).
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
    eig = (lam * (3 * m * kappa), np.ascontiguousarray(D @ V))
    scale = np.where(has, 3.0 * m / np.maximum(n_c, 1), 0.0)
    diag = 2.0 * scale[:, None] * lam[None] + 2.0 * p_reg * has[:, None] + rho
    L0, L1, L2 = (np.empty(diag.shape, np.float32) for _ in range(3))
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
    n = Xs.shape[0]
    nch = int(min(n, n_chunks))
    n_blocks = int(min(b, nb.get_num_threads()))
    same = chain[:-2] == chain[2:] if n >= 3 else np.zeros(0, bool)  # triples inside a chain
    # (f, b) × (b, b) products are small: a threaded BLAS beside numba's threads only spins
    # and contends (measured: 23 ms per iteration on 1,000 frames, against 4 ms without).
    data = (*_missing_rows(vis_s, has), has)
    with threadpool_limits(limits=1, user_api="blas"):
        W, used = _admm_loop(Xs, V, eig, np.ascontiguousarray(C @ V), data, w, p_reg,
                             wr, same, rho, base, (c0, c1), (L0, L1, L2), n_blocks, nch, params)
    keep = np.ones_like(has) if params.bridge_invalid else has
    X[sel[keep]] = W[keep]
    _residuals(Dm, vis, valid, D, X, resid)
    iters[valid] += min(used, params.admm_iter)
    conv[valid] &= used <= params.admm_iter
