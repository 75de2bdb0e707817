"""The compiled per-frame kernels of :func:`lsfcorpus.synthesis.solve.solve_frames`.

Numba kernels (``cache=True``: compiled once per install, see :mod:`lsfcorpus.synthesis.jit`)
for the smooth modes (damped Newton, :func:`_solve_smooth`) and the bounded ones (primal
active set, :func:`_solve_box`), their Cholesky and normal-equation helpers, the marker
residuals, and the numpy least squares of the ``none`` mode. The algorithms and the scale
conventions are those of the :mod:`lsfcorpus.synthesis.solve` docstring; the energies they
minimise are stated in numpy there (``frame_objective``).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from threadpoolctl import threadpool_limits

_FM = {"nsz", "arcp", "contract", "reassoc"}  # fastmath without nnan/ninf: NaN checks stay
_EXP_CAP = 100.0  # exponent cap in E_bounds: never reached near any optimum (see _energy)
_CHORD = 0.05  # reuse the Hessian factor after steps below _CHORD * s (E'' changes < ~5 %)


@nb.njit(cache=True, fastmath=_FM)
def _chol(H: np.ndarray, n: int) -> bool:  # pragma: no cover - compiled
    """In-place lower Cholesky of H[:n, :n] (row-major, lower triangle read and written).

    Left-looking; four rows share each pass over row j (register blocking: at b ≈ 50 the
    loop overheads, not the flops, dominate). False if H is not positive definite.
    """
    for j in range(n):
        rj = H[j]
        s = rj[j]
        for k in range(j):
            s -= rj[k] * rj[k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        rj[j] = d
        inv = 1.0 / d
        i = j + 1
        while i + 4 <= n:
            r0 = H[i]
            r1 = H[i + 1]
            r2 = H[i + 2]
            r3 = H[i + 3]
            t0 = r0[j]
            t1 = r1[j]
            t2 = r2[j]
            t3 = r3[j]
            for k in range(j):
                v = rj[k]
                t0 -= r0[k] * v
                t1 -= r1[k] * v
                t2 -= r2[k] * v
                t3 -= r3[k] * v
            r0[j] = t0 * inv
            r1[j] = t1 * inv
            r2[j] = t2 * inv
            r3[j] = t3 * inv
            i += 4
        while i < n:
            ri = H[i]
            t = ri[j]
            for k in range(j):
                t -= ri[k] * rj[k]
            ri[j] = t * inv
            i += 1
    return True


@nb.njit(cache=True, fastmath=_FM)
def _chol_solve(L: np.ndarray, n: int, r: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """Solve (L Lᵀ) out = r using the factor in L[:n, :n]."""
    for i in range(n):
        t = r[i]
        for k in range(i):
            t -= L[i, k] * out[k]
        out[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        out[i] = out[i] / L[i, i]
        xi = out[i]
        for k in range(i):
            out[k] -= L[i, k] * xi


@nb.njit(cache=True, fastmath=_FM)
def _normal_eq(i, Cm, vis, D, QD, P, kappa, Q, c):  # pragma: no cover
    """Q = D_visᵀD_vis/(n_c κ) + P and c = D_visᵀ Dm_vis/(n_c κ) for frame i; returns n_c.

    ``Cm[i]`` is ``D_visᵀ Dm_vis`` (computed for all frames at once by BLAS). D_visᵀD_vis
    is the full-visibility ``QD`` downdated by the missing rows (or built from the
    visible rows when most are missing); only the lower triangle is computed.
    """
    m = vis.shape[1]
    b = D.shape[1]
    n_vis = 0
    for k in range(m):
        if vis[i, k]:
            n_vis += 1
    if 2 * n_vis >= m:  # downdate the full-visibility normal matrix
        for p in range(b):
            for q in range(p + 1):
                Q[p, q] = QD[p, q]
        for k in range(m):
            if not vis[i, k]:
                for r in range(3 * k, 3 * k + 3):
                    for p in range(b):
                        drp = D[r, p]
                        for q in range(p + 1):
                            Q[p, q] -= drp * D[r, q]
    else:  # build from the visible rows
        for p in range(b):
            for q in range(p + 1):
                Q[p, q] = 0.0
        for k in range(m):
            if vis[i, k]:
                for r in range(3 * k, 3 * k + 3):
                    for p in range(b):
                        drp = D[r, p]
                        for q in range(p + 1):
                            Q[p, q] += drp * D[r, q]
    n_c = 3 * n_vis
    w = 1.0 / (n_c * kappa)
    for p in range(b):
        c[p] = Cm[i, p] * w
        for q in range(p + 1):
            v = Q[p, q] * w + P[p, q]
            Q[p, q] = v
            Q[q, p] = v
    return n_c


@nb.njit(cache=True, fastmath=_FM)
def _energy(x, Q, c, Qx, E1, E2, alpha_b, lo, hi, s):  # pragma: no cover
    """J = xᵀQx − 2cᵀx + α_b Σ (E1 + E2); fills Qx and the exponentials E1, E2 at x.

    The exponents are capped at _EXP_CAP: that only lowers J where it is astronomically
    larger than at the start of the frame, so no such point is ever accepted.
    """
    b = x.shape[0]
    val = 0.0
    for p in range(b):
        t = 0.0
        for q in range(b):
            t += Q[p, q] * x[q]
        Qx[p] = t
        val += x[p] * (t - 2.0 * c[p])
    if alpha_b > 0.0:
        inv_s = 1.0 / s
        e = 0.0
        for p in range(b):
            e1 = np.exp(min((lo - x[p]) * inv_s, _EXP_CAP))
            e2 = np.exp(min((x[p] - hi) * inv_s, _EXP_CAP))
            E1[p] = e1
            E2[p] = e2
            e += e1 + e2
        val += alpha_b * e
    return val


@nb.njit(cache=True, fastmath=_FM)
def _residual(i, Dm, vis, D, x):  # pragma: no cover
    """RMS over visible markers of the 3-D residual, mm."""
    m = vis.shape[1]
    b = D.shape[1]
    acc = 0.0
    n = 0
    for k in range(m):
        if vis[i, k]:
            n += 1
            for r in range(3 * k, 3 * k + 3):
                t = -Dm[i, r]
                for p in range(b):
                    t += D[r, p] * x[p]
                acc += t * t
    return np.sqrt(acc / n)


@nb.njit(cache=True, fastmath=_FM)
def _start_ls(Q, c, H, x, b, lo, hi, clip):  # pragma: no cover
    """x = Q⁻¹c (the unconstrained quadratic minimiser), clipped into [lo, hi] if asked."""
    for p in range(b):
        for q in range(p + 1):
            H[p, q] = Q[p, q]
    if _chol(H, b):
        _chol_solve(H, b, c, x)
    else:
        for p in range(b):
            x[p] = 0.5 * (lo + hi)
    if clip:
        for p in range(b):
            x[p] = min(max(x[p], lo), hi)


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _solve_smooth(Dm, Cm, vis, valid, D, QD, P, kappa, alpha_b, lo, hi, s, max_iter, tol,
                  n_chunks, warm, X, resid, iters, conv):  # pragma: no cover
    """Damped Newton per frame (module docstring of solve) for the smooth modes.

    One parallel kernel on purpose, though long: its helpers (normal equations, energy,
    Cholesky) are factored out already; the Newton loop shares its scratch arrays between
    steps, which calls would have to pass and numba might not inline.
    """
    f = Dm.shape[0]
    b = D.shape[1]
    for ch in nb.prange(n_chunks):
        Q = np.empty((b, b))
        H = np.empty((b, b))
        c = np.empty(b)
        x = np.empty(b)
        xt = np.empty(b)
        g = np.empty(b)
        d = np.empty(b)
        Qx = np.empty(b)
        E1 = np.empty(b)
        E2 = np.empty(b)
        Qxt = np.empty(b)
        E1t = np.empty(b)
        E2t = np.empty(b)
        prev = np.empty(b)
        have_prev = False
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            if not valid[i]:
                for p in range(b):
                    X[i, p] = np.nan
                resid[i] = np.nan
                iters[i] = 0
                conv[i] = False
                continue
            _normal_eq(i, Cm, vis, D, QD, P, kappa, Q, c)
            # Start at the previous frame's solution (consecutive frames of a take are
            # alike, and any frame's solution beats the clipped least-squares guess when
            # the basis is ill-conditioned), else at the clipped unconstrained minimiser.
            if warm and have_prev and alpha_b > 0.0:
                for p in range(b):
                    x[p] = prev[p]
            else:
                _start_ls(Q, c, H, x, b, lo, hi, alpha_b > 0.0)
            f0 = _energy(x, Q, c, Qx, E1, E2, alpha_b, lo, hi, s)
            done = False
            it = 0
            inv_s = 1.0 / s
            last = np.inf  # largest coefficient change of the previous step
            while it < max_iter:
                it += 1
                for p in range(b):
                    g[p] = 2.0 * (Qx[p] - c[p])
                if alpha_b > 0.0:
                    for p in range(b):
                        g[p] += alpha_b * (E2[p] - E1[p]) * inv_s
                # Near the optimum the Hessian hardly changes (E'' moves by a factor
                # exp(|Δx|/s)): reuse its factor when the last step was below _CHORD·s.
                if last > _CHORD * s:
                    for p in range(b):
                        for q in range(p + 1):
                            H[p, q] = 2.0 * Q[p, q]
                    if alpha_b > 0.0:
                        for p in range(b):
                            H[p, p] += alpha_b * (E1[p] + E2[p]) * inv_s * inv_s
                    if not _chol(H, b):
                        break
                _chol_solve(H, b, g, d)
                step = 0.0
                dec = 0.0
                for p in range(b):
                    d[p] = -d[p]
                    step = max(step, abs(d[p]))
                    dec += g[p] * d[p]
                if step <= tol or alpha_b == 0.0:
                    # Quadratic regime (or a quadratic objective): take the full step.
                    for p in range(b):
                        x[p] += d[p]
                    done = True
                    break
                t = 1.0
                ft = f0
                for _ in range(60):
                    for p in range(b):
                        xt[p] = x[p] + t * d[p]
                    ft = _energy(xt, Q, c, Qxt, E1t, E2t, alpha_b, lo, hi, s)
                    if ft <= f0 + 1e-4 * t * dec:
                        break
                    t *= 0.5
                for p in range(b):
                    x[p] = xt[p]
                    Qx[p] = Qxt[p]
                    E1[p] = E1t[p]
                    E2[p] = E2t[p]
                f0 = ft
                # A damped step means the model is off: refactor next time.
                last = t * step if t == 1.0 else np.inf
                if t * step <= tol:
                    done = t >= 0.25  # not converged if the line search collapsed
                    break
            for p in range(b):
                X[i, p] = x[p]
                prev[p] = x[p]
            have_prev = done
            resid[i] = _residual(i, Dm, vis, D, x)
            iters[i] = it
            conv[i] = done


@nb.njit(cache=True, fastmath=_FM)
def _active_set(Q, c, x, lo, hi, max_iter, H, r, y, state, free, fac):  # pragma: no cover
    """Primal active-set method for min xᵀQx − 2cᵀx, lo <= x <= hi (Q positive definite),
    from the feasible start x (overwritten by the minimiser); returns (iterations, converged).

    Each iteration solves the subproblem on the free coefficients (Cholesky of their block of
    Q into H), steps towards its minimiser up to the first bound met (that coefficient is
    then bound), or, when the minimiser is feasible, frees the bound coefficient whose
    multiplier has the wrong sign by most. ``r``, ``y`` (b,) and ``state`` (b,) int8 are
    scratch. ``fac[0]`` says whether H holds the factor of Q's block on the free
    coefficients listed in ``free[:fac[1]]`` (set by a previous call with the same Q): the
    first subproblem with that free set then reuses it; this call leaves ``fac`` describing
    the factor in H. Within one call consecutive free sets always differ, so with
    ``fac[0] = 0`` on entry the arithmetic is that of a fresh solve."""
    b = x.shape[0]
    cmax = 0.0
    for p in range(b):
        cmax = max(cmax, abs(c[p]))
        if x[p] <= lo:
            x[p] = lo
            state[p] = -1
        elif x[p] >= hi:
            x[p] = hi
            state[p] = 1
        else:
            state[p] = 0
    eps = 1e-13 * (1.0 + cmax)
    it = 0
    while it < max_iter:
        it += 1
        nf = 0
        same = fac[0] != 0
        for p in range(b):
            if state[p] == 0:
                if nf >= fac[1] or free[nf] != p:
                    same = False
                free[nf] = p
                nf += 1
        same = same and nf == fac[1]
        if nf > 0:
            for a in range(nf):
                pa = free[a]
                t = c[pa]
                for q in range(b):
                    if state[q] != 0:
                        t -= Q[pa, q] * x[q]
                r[a] = t
            if not same:
                for a in range(nf):
                    for a2 in range(nf):
                        H[a, a2] = Q[free[a], free[a2]]
                fac[0] = 0
                if not _chol(H, nf):
                    return it, False
                fac[0] = 1
                fac[1] = nf
            _chol_solve(H, nf, r, y)
            # Step towards the subproblem minimiser, stopping at the first bound.
            alpha = 1.0
            block = -1
            side = 0
            for a in range(nf):
                pa = free[a]
                dx = y[a] - x[pa]
                if y[a] < lo and dx < 0.0:
                    ta = (lo - x[pa]) / dx
                    if ta < alpha:
                        alpha, block, side = ta, pa, -1
                elif y[a] > hi and dx > 0.0:
                    ta = (hi - x[pa]) / dx
                    if ta < alpha:
                        alpha, block, side = ta, pa, 1
            for a in range(nf):
                pa = free[a]
                x[pa] = x[pa] + alpha * (y[a] - x[pa])
            if block >= 0:
                x[block] = lo if side < 0 else hi
                state[block] = side
                continue
        # Subproblem optimal: check the multipliers of the bound coefficients.
        worst = -1
        worst_v = eps
        for p in range(b):
            if state[p] != 0:
                gp = 0.0
                for q in range(b):
                    gp += Q[p, q] * x[q]
                gp -= c[p]  # half the gradient
                v = -gp if state[p] < 0 else gp
                if v > worst_v:
                    worst_v, worst = v, p
        if worst < 0:
            return it, True
        state[worst] = 0
    return it, False


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _solve_box(Dm, Cm, vis, valid, D, QD, P, kappa, lo, hi, shift, max_iter, n_chunks, warm, X,
               resid, iters, conv):  # pragma: no cover
    """Primal active-set method (:func:`_active_set`) for min xᵀQx − 2(c − shift)ᵀx,
    lo <= x <= hi per frame; ``shift = l1 / 2`` carries the ℓ1 term of ``sparse`` (linear
    under x >= 0). Started at the clipped unconstrained minimiser, or (``warm``) at the
    previous frame's solution when that is lower."""
    f = Dm.shape[0]
    b = D.shape[1]
    for ch in nb.prange(n_chunks):
        Q = np.empty((b, b))
        H = np.empty((b, b))
        c = np.empty(b)
        x = np.empty(b)
        r = np.empty(b)
        y = np.empty(b)
        state = np.empty(b, dtype=np.int8)  # 0 free, -1 at lo, +1 at hi
        free = np.empty(b, dtype=np.int64)
        prev = np.empty(b)
        fac = np.zeros(2, dtype=np.int64)
        have_prev = False
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            if not valid[i]:
                for p in range(b):
                    X[i, p] = np.nan
                resid[i] = np.nan
                iters[i] = 0
                conv[i] = False
                continue
            _normal_eq(i, Cm, vis, D, QD, P, kappa, Q, c)
            for p in range(b):
                c[p] -= shift
            _start_ls(Q, c, H, x, b, lo, hi, True)
            if warm and have_prev:
                # The previous frame's solution, if it is the lower (feasible) start.
                if _energy(prev, Q, c, y, r, r, 0.0, lo, hi, 1.0) < _energy(
                        x, Q, c, y, r, r, 0.0, lo, hi, 1.0):
                    for p in range(b):
                        x[p] = prev[p]
            fac[0] = 0
            it, done = _active_set(Q, c, x, lo, hi, max_iter, H, r, y, state, free, fac)
            for p in range(b):
                X[i, p] = x[p]
                prev[p] = x[p]
            have_prev = done
            resid[i] = _residual(i, Dm, vis, D, x)
            iters[i] = it
            conv[i] = done


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _box_grid(Cm, vis, valid, D, QD, kappa, lo, hi, ridge, shift, start, max_iter, n_chunks,
              Dm_held, held, sq, iters):  # pragma: no cover
    """The ``sparse`` solve of every frame for each candidate k of a grid of strengths
    (``ridge[k]`` on the diagonal, ``shift[k] = l1 / 2``), scored on held-out markers: the
    per-frame search of :mod:`lsfcorpus.synthesis.strengths` in one kernel.

    Per frame the normal equations are built once (:func:`_normal_eq`, without the
    ridge) and shared by the candidates, and candidate k starts from the solution of
    candidate ``start[k]`` (a neighbour on the grid; −1: the clipped unconstrained
    minimiser, as :func:`_solve_box`). The optimum of each strictly convex QP is unique, so
    the start changes only the active-set iterations (the cold kernel's ~15 per frame
    become a few), and the candidates that share a ridge reuse the Cholesky factor of a
    free set they share (:func:`_active_set`). ``sq[k, i]`` gets frame i's sum over its
    ``held`` markers of the squared distance (mm²) between ``Dm_held`` (the markers before
    they were held out) and the solved face, ``iters[k, i]`` the active-set iterations (0
    for invalid frames; −1 where the method did not converge)."""
    f = Cm.shape[0]
    b = D.shape[1]
    m = vis.shape[1]
    n_k = ridge.shape[0]
    P0 = np.zeros((b, b))
    for ch in nb.prange(n_chunks):
        Q0 = np.empty((b, b))
        Q = np.empty((b, b))
        H = np.empty((b, b))
        c0 = np.empty(b)
        c = np.empty(b)
        r = np.empty(b)
        y = np.empty(b)
        state = np.empty(b, dtype=np.int8)
        free = np.empty(b, dtype=np.int64)
        fac = np.zeros(2, dtype=np.int64)
        xs = np.empty((n_k, b))
        for i in range(ch * f // n_chunks, (ch + 1) * f // n_chunks):
            if not valid[i]:
                for k in range(n_k):
                    sq[k, i] = 0.0
                    iters[k, i] = 0
                continue
            _normal_eq(i, Cm, vis, D, QD, P0, kappa, Q0, c0)
            for k in range(n_k):
                if k == 0 or ridge[k] != ridge[k - 1]:  # a new Q: no factor of it yet
                    for p in range(b):
                        for q in range(b):
                            Q[p, q] = Q0[p, q]
                        Q[p, p] = Q0[p, p] + ridge[k]
                    fac[0] = 0
                for p in range(b):
                    c[p] = c0[p] - shift[k]
                x = xs[k]
                if start[k] < 0:
                    _start_ls(Q, c, H, x, b, lo, hi, True)
                    fac[0] = 0
                else:
                    for p in range(b):
                        x[p] = xs[start[k], p]
                it, done = _active_set(Q, c, x, lo, hi, max_iter, H, r, y, state, free, fac)
                iters[k, i] = it if done else -1
                acc = 0.0
                for mk in range(m):
                    if held[i, mk]:
                        for row in range(3 * mk, 3 * mk + 3):
                            t = -Dm_held[i, row]
                            for p in range(b):
                                t += D[row, p] * x[p]
                            acc += t * t
                sq[k, i] = acc


@nb.njit(parallel=True, cache=True, fastmath=_FM)
def _residuals(Dm, vis, valid, D, X, resid):  # pragma: no cover
    """Marker residual of every valid frame (NaN elsewhere)."""
    for i in nb.prange(Dm.shape[0]):
        resid[i] = _residual(i, Dm, vis, D, X[i]) if valid[i] else np.nan


def _solve_none(Dm, vis, valid, D, X, resid):
    """Plain least squares, one lstsq per visibility pattern."""
    rows_vis = np.repeat(vis, 3, axis=1)  # (f, 3m)
    idx = np.nonzero(valid)[0]
    if idx.size == 0:
        return
    packed = np.packbits(vis[idx], axis=1)
    _, inv = np.unique(packed, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    splits = np.flatnonzero(np.diff(inv[order])) + 1
    # Many tiny lstsq calls: a multi-threaded BLAS only adds contention (20x slower when
    # the machine is busy), so run them single-threaded.
    with threadpool_limits(limits=1, user_api="blas"):
        for grp in np.split(order, splits):  # one lstsq per visibility pattern
            frames = idx[grp]
            rows = rows_vis[frames[0]]
            cols = np.nonzero(rows)[0]
            rhs = Dm[np.ix_(frames, cols)]
            sol, *_ = np.linalg.lstsq(D[rows], rhs.T, rcond=None)
            X[frames] = sol.T
            r = (D[rows] @ sol).T - rhs
            resid[frames] = np.sqrt((r**2).sum(axis=1) / (cols.size // 3))
