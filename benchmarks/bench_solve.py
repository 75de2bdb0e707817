"""Benchmark: the batched solve against per-frame scipy baselines, side by side in one run.

Run: ``python benchmarks/bench_solve.py [--frames N] [--rig auto|ict|demo|random]``
(``make bench``). Standalone, seeded.

Rig (``--rig``, printed first). ``auto`` (default): the ICT rig if ``../shared`` holds it
(53 shapes, 60 marker vertices by farthest-point sampling over the front of the face, G
from the cotangent thin-shell operator, k_s = k_b = 1), otherwise the built-in demo rig of
:mod:`lsfcorpus.demo.rig` (45 shapes, built in memory, mm; its 55 face markers from
:func:`lsfcorpus.demo.captures.demo_marker_map`; G as for ICT), so a fresh clone measures a
realistic, ill-conditioned basis. ``random`` (or ``--random``), only on request: a rig-like
random basis (each shape moves a smooth patch of markers) and a random PSD G; on it
L-BFGS-B converges unrealistically fast and the 100× lines fail.

Frames: a synthetic 100 Hz take (:func:`make_frames`): coefficients in [0, 1] from
expression events (about a quarter active at a time), markers from a basis perturbed by
10 % per marker (actor/avatar mismatch) plus 0.3 mm noise, 3 % of the marker samples
missing in occlusion runs.

Strengths: ``tikhonov`` and ``l1`` (and τ = ``temporal_s``) are normally chosen per actor
by cross-validation (:mod:`lsfcorpus.synthesis.strengths`); here fixed per rig and printed
(demo: the :class:`~lsfcorpus.synthesis.solve.SolveParams` defaults, chosen that way on
the demo rig; ICT and random: tikhonov 0.003, l1 0.001); ``--tikhonov``, ``--l1``,
``--temporal-s`` override them.

Measured, all in one run on the same frames:

1. The per-frame default mode, ``sparse`` (hard bounds + ℓ1 + Tikhonov, active-set
   kernel): :func:`lsfcorpus.synthesis.solve.solve_frames`, best of ``--repeats`` over
   all frames, in take order, with the frames shuffled, and without warm start; against
   the baseline, per frame ``scipy.optimize.minimize(method="L-BFGS-B", jac=True,
   bounds=[(l_inf, l_sup)] * b)`` on the same objective (the per-frame normal equations
   built first, then a lean numpy objective and gradient), started like the batch (the
   previous frame's solution, or the clipped unconstrained solution), on
   ``--baseline-frames`` consecutive frames of the same order, one BLAS thread; with the
   loosest L-BFGS-B options that reach the optimum (max |ΔX| ≤ 1e-3, the options tried
   are printed). Reference: the exact bounded QP per frame
   (``scipy.optimize.lsq_linear(method="bvls")`` on the Cholesky factor of the normal
   equations, tol 1e-12).
2. The ``paper`` mode (eq. 6; formerly ``both``), take order, for comparison: damped
   Newton against per-frame L-BFGS-B (no bounds: eq. 4 is smooth), reference
   ``trust-exact`` with the analytic Hessian, gtol 1e-12.
3. The ``temporal`` mode (``sparse`` plus the second-difference roughness, ADMM over the
   take): ``solve_frames(..., rate=100.0)`` over the whole take in take order, frames/s and
   ADMM iterations (its iterations minus those of the per-frame ``sparse`` start).
   Accuracy on the ``--baseline-frames`` stretch solved as a take of its own, against
   scipy L-BFGS-B with bounds on the whole-stretch objective (a vectorised
   :func:`~lsfcorpus.synthesis.solve.take_objective`, checked against it), tight
   tolerances, started from the per-frame solution.

Prints frames/s (wall clock, and frames per CPU-second: on a shared machine the first falls
with the load, the second hardly does), iterations, max |ΔX| against the references, the
ratios, and PASS/FAIL against the targets: sparse ≥ 30,000 frames/s and ≥ 100× the
baseline (take order and shuffled), temporal ≥ 10,000 frames/s (wall clock) and ≥ 20,000
frames per CPU-second (issue 27 §3; the CPU figure is the one a loaded machine hardly
moves), accuracy max |ΔX| ≤ 1e-3 per frame and ≤ 1e-2 for the temporal ADMM (its
tolerance ``admm_tol`` is on the iterates, not on the optimum). Exit code 1 if an accuracy
check fails (``--strict``: also if a take-order speed target fails).

``--sweep`` instead measures coefficient RMSE against the truth, marker residual and the
fraction outside [l_inf, l_sup] over a grid of (s, α_bounds, α_thinShell) for the
``paper`` family (and the ``sparse`` mode at the rig's strengths), on shuffled frames: the
measurement behind the ``paper`` defaults of :class:`lsfcorpus.synthesis.solve.SolveParams`.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import lsq_linear, minimize
from threadpoolctl import threadpool_limits

from lsfcorpus.synthesis.solve import (
    SolveParams,
    frame_objective,
    objective_scales,
    solve_frames,
    take_objective,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
ICT = SHARED / "data" / "ict-facekit"
N_SHAPES, N_MARKERS = 53, 60
RATE = 100.0
#: (tikhonov, l1) per rig when not given on the command line (module docstring).
STRENGTHS = {"ict": (0.003, 0.001), "demo": (SolveParams().tikhonov, SolveParams().l1),
             "random": (0.003, 0.001)}
HARD_BOUNDS = ("box", "sparse", "temporal")


def farthest_points(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Indices of ``k`` points by farthest-point sampling from ``start``."""
    chosen = [start]
    dist = np.linalg.norm(points - points[start], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen, dtype=np.int64)


def ict_problem() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(rest (m,3), basis (b,m,3), G (b,b), description) from the ICT rig."""
    from lsfcorpus.io.rig import load_rig
    from lsfcorpus.synthesis.thinshell import thinshell_gram

    rig = load_rig(ICT, neutral="generic_neutral_mesh.obj", units="cm")
    v = rig.neutral
    face = np.arange(9409)
    front = face[(v[face, 2] > 20.0) & (v[face, 1] > -110.0) & (v[face, 1] < 100.0)]
    idx = front[farthest_points(v[front], N_MARKERS, int(np.argmax(v[front, 2])))]
    G = thinshell_gram(v, rig.faces, rig.deltas, idx, 1.0, 1.0)
    return v[idx], rig.deltas[:, idx], G, (f"ICT rig ({ICT.resolve()}, "
                                           f"{len(rig.shape_names)} shapes, {N_MARKERS} "
                                           "face markers by farthest-point sampling)")


def demo_problem() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(rest, basis, G, description) from the built-in demo rig (in memory, mm)."""
    from lsfcorpus.demo.captures import demo_marker_map
    from lsfcorpus.demo.rig import build_demo_rig
    from lsfcorpus.io.rig import RIG_UNITS
    from lsfcorpus.synthesis.thinshell import thinshell_gram

    neutral, faces, deltas = build_demo_rig()  # cm, like `lsfcorpus demo` writes it
    mm = RIG_UNITS["cm"]
    v = neutral * mm
    B = np.stack(list(deltas.values())) * mm
    idx = demo_marker_map().face().vertices
    G = thinshell_gram(v, faces, B, idx, 1.0, 1.0)
    return v[idx], B[:, idx], G, (f"built-in demo rig (lsfcorpus.demo.rig, {len(B)} shapes, "
                                  f"{len(idx)} face markers of its marker map)")


def random_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """A rig-like random basis: each shape moves a smooth patch of markers (mm)."""
    rest = rng.normal(size=(N_MARKERS, 3)) * np.array([60.0, 80.0, 30.0])
    centres = rest[rng.integers(0, N_MARKERS, N_SHAPES)]
    dist = np.linalg.norm(rest[None] - centres[:, None], axis=2)
    falloff = np.exp(-((dist / 40.0) ** 2))
    basis = falloff[..., None] * rng.normal(size=(N_SHAPES, 1, 3)) * 8.0
    basis += 0.3 * rng.normal(size=basis.shape) * falloff[..., None]
    A = rng.normal(size=(N_SHAPES, 2 * N_SHAPES))
    return rest, basis, A @ A.T, ("random rig-like basis (--random; L-BFGS-B converges "
                                  "unrealistically fast on it)")


def load_problem(args: argparse.Namespace, rng: np.random.Generator):
    """(rig key, rest, basis, G, description) for ``--rig`` / ``--random``."""
    rig = "random" if args.random else args.rig
    if rig == "auto":
        rig = "ict" if ICT.is_dir() else "demo"
    if rig == "ict":
        if not ICT.is_dir():
            raise SystemExit(f"--rig ict: no ICT rig at {ICT}")
        return ("ict", *ict_problem())
    if rig == "demo":
        return ("demo", *demo_problem())
    return ("random", *random_problem(rng))


def rig_params(args: argparse.Namespace, key: str) -> SolveParams:
    """The ``sparse`` parameters of the run (strengths per rig, or from the command line)."""
    tik, l1 = STRENGTHS[key]
    tik = tik if args.tikhonov is None else args.tikhonov
    l1 = l1 if args.l1 is None else args.l1
    tau = SolveParams().temporal_s if args.temporal_s is None else args.temporal_s
    return SolveParams(mode="sparse", tikhonov=tik, l1=l1, temporal_s=tau)


def make_frames(
    rest: np.ndarray, basis: np.ndarray, n_frames: int, rng: np.random.Generator,
    *, noise_mm: float = 0.3, mismatch: float = 0.1, missing: float = 0.03,
    rate: float = RATE, iid: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(targets (f,m,3) with NaN, X_true (f,b)): a synthetic take (module docstring).

    Coefficients: per shape, expression events (raised-cosine bumps of 0.3–2 s, peak
    U(0.2, 1), about one event per shape per 8 s, overlapping events add, clipped to
    [0, 1]), so about a quarter of the coefficients are active at any time. ``iid``
    shuffles the frames (no temporal coherence). Markers: a basis perturbed by
    ``mismatch`` per marker, plus ``noise_mm`` noise; occlusions are runs of 2–30 frames
    covering a ``missing`` fraction of marker samples.
    """
    b, m = basis.shape[:2]
    X = np.zeros((n_frames, b))
    t = np.arange(n_frames)
    n_events = rng.poisson(n_frames / rate / 8.0 * b)
    shape = rng.integers(0, b, n_events)
    centre = rng.uniform(0, n_frames, n_events)
    half = rng.uniform(0.15, 1.0, n_events) * rate
    peak = rng.uniform(0.2, 1.0, n_events)
    for j, c0, h, a in zip(shape, centre, half, peak, strict=True):
        lo, hi = int(max(0, c0 - h)), int(min(n_frames, c0 + h + 1))
        u = (t[lo:hi] - c0) / h
        X[lo:hi, j] += a * 0.5 * (1 + np.cos(np.pi * np.clip(u, -1, 1)))
    X = np.clip(X, 0.0, 1.0)
    actor = basis * (1.0 + mismatch * rng.normal(size=(1, m, 1)))
    targets = rest + np.einsum("fb,bmc->fmc", X, actor)
    targets += noise_mm * rng.normal(size=targets.shape)
    n_runs = int(missing * n_frames * m / 16.0)
    for k, s0, ln in zip(rng.integers(0, m, n_runs), rng.integers(0, n_frames, n_runs),
                         rng.integers(2, 31, n_runs), strict=True):
        targets[s0:s0 + ln, k] = np.nan
    if iid:
        order = rng.permutation(n_frames)
        targets, X = targets[order], X[order]
    return targets, X


def _frame_setup(target, rest, D, kappa, g_scale, G, params):
    """Per-frame normal equations, as the batched solver builds them (numpy).

    ``J(x) = xᵀQx − 2cᵀx + α_b·E_bounds(x) + const`` is :func:`frame_objective` (the ℓ1
    term folded into c, valid under ``x >= l_inf >= 0``).
    """
    vis = ~np.isnan(target).any(axis=1)
    rows = np.repeat(vis, 3)
    dm = (target - rest).reshape(-1)[rows]
    Dv = D[rows]
    w = 1.0 / (dm.size * kappa)
    a_b, a_t = params.effective_alphas
    tik, l1, _ = params.effective_priors
    Q = w * (Dv.T @ Dv) + (params.ridge + tik) * np.eye(D.shape[1])
    if a_t > 0:
        Q = Q + a_t * g_scale * G
    c = w * (Dv.T @ dm) - 0.5 * l1
    return Q, c, dm, Dv, a_b


def baseline(targets, rest, basis, G, params, frames, *, warm: bool, **options):
    """Per-frame L-BFGS-B on the same objective; returns (X, seconds).

    With ``bounds=[(l_inf, l_sup)] * b`` in the hard-bounded modes. Started like the
    batched solver: from the previous frame's solution when ``warm`` (frames consecutive),
    else from the clipped unconstrained solution.
    """
    kappa, g_scale = objective_scales(basis, G)
    D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
    b = basis.shape[0]
    lo, hi, s = params.l_inf, params.l_sup, params.s
    hard = params.mode in HARD_BOUNDS
    bounds = [(lo, hi)] * b if hard else None
    out = np.full((len(frames), b), np.nan)
    t0 = time.perf_counter()
    prev = None
    for n, i in enumerate(frames):
        Q, c, _, _, a_b = _frame_setup(targets[i], rest, D, kappa, g_scale, G, params)
        if a_b > 0:
            def fun(x, Q=Q, c=c, a_b=a_b):
                Qx = Q @ x
                e1 = np.exp((lo - x) / s)
                e2 = np.exp((x - hi) / s)
                return (x @ Qx - 2 * c @ x + a_b * (e1.sum() + e2.sum()),
                        2 * (Qx - c) + a_b * (e2 - e1) / s)
        else:
            def fun(x, Q=Q, c=c):
                Qx = Q @ x
                return x @ Qx - 2 * c @ x, 2 * (Qx - c)

        if warm and prev is not None:
            x0 = prev
        else:
            x0 = np.linalg.solve(Q, c)
            x0 = np.clip(x0, lo, hi) if (a_b > 0 or hard) else x0
        out[n] = prev = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                                 options=options).x
    return out, time.perf_counter() - t0


def reference(targets, rest, basis, G, params, frames):
    """Per-frame optimum: the exact bounded QP (``lsq_linear`` bvls, tol 1e-12) in the
    hard-bounded modes, else trust-exact with the analytic Hessian, gtol 1e-12."""
    kappa, g_scale = objective_scales(basis, G)
    D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
    out = np.full((len(frames), basis.shape[0]), np.nan)
    for n, i in enumerate(frames):
        Q, c, dm, Dv, _ = _frame_setup(targets[i], rest, D, kappa, g_scale, G, params)
        if params.mode in HARD_BOUNDS:
            # xᵀQx − 2cᵀx = ||Lᵀx − L⁻¹c||² + const, Q = LLᵀ.
            L = cho_factor(Q, lower=True)[0]
            L = np.tril(L)
            y = solve_triangular(L, c, lower=True)
            out[n] = lsq_linear(L.T, y, bounds=(params.l_inf, params.l_sup), method="bvls",
                                tol=1e-12).x
            continue
        x0 = np.clip(np.linalg.solve(Q, c), params.l_inf, params.l_sup)

        def fg(x, dm=dm, Dv=Dv):
            return frame_objective(x, dm, Dv, G, params, kappa, g_scale)[:2]

        def hess(x, dm=dm, Dv=Dv):
            return frame_objective(x, dm, Dv, G, params, kappa, g_scale)[2]

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(fg, x0, jac=True, hess=hess, method="trust-exact",
                           options={"gtol": 1e-12, "maxiter": 1000})
        out[n] = res.x
    return out


def _time_batched(targets, rest, basis, G, params, repeats, rate=None, budget_s=np.inf):
    """(frames/s, result): best of ``repeats`` solves, fewer once ``budget_s`` is spent.

    Also records, in ``CPU_FPS[id(result)]``, the frames per CPU-second of the best run (all
    threads' CPU time): on a shared machine the wall-clock figure falls with the load, this
    one hardly does; times the cores it is what idle cores would give.
    """
    best, res, spent, cpu = np.inf, None, 0.0, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = solve_frames(targets, rest, basis, G, params, rate=rate)
        wall = time.perf_counter() - t0
        if wall < best:
            best, cpu = wall, time.process_time() - c0
        spent += wall
        if spent > budget_s:
            break
    CPU_FPS[id(res)] = targets.shape[0] / max(cpu, 1e-9)
    return targets.shape[0] / best, res


#: Frames per CPU-second of the results timed by :func:`_time_batched`, by ``id(result)``.
CPU_FPS: dict[int, float] = {}


#: L-BFGS-B options, loosest first; the baseline uses the first that reaches the optimum.
LBFGSB_LADDER = (
    {},
    {"ftol": 1e-12},
    {"ftol": 1e-12, "gtol": 1e-8},
    {"ftol": 1e-14, "gtol": 1e-9, "maxiter": 30000},
    {"ftol": 1e-15, "gtol": 1e-10, "maxiter": 30000, "maxfun": 60000},
)


def _baseline_at_optimum(targets, rest, basis, G, params, frames, Xref, *, warm, repeats):
    """Time the baseline with the loosest L-BFGS-B options that reach max|dX| <= 1e-3."""
    tried = []
    for opts in LBFGSB_LADDER:
        best, X = np.inf, None
        for _ in range(max(1, repeats)):
            X, t = baseline(targets, rest, basis, G, params, frames, warm=warm, **opts)
            best = min(best, t)
        err = float(np.max(np.abs(X - Xref)))
        tried.append((opts, len(frames) / best, err))
        if err <= 1e-3:
            break
    return tried


class _Stretch:
    """The temporal objective of a stretch of frames (one chain), vectorised.

    Equal to :func:`take_objective` (checked in :func:`temporal_reference`), without its
    per-frame Python loop, so that L-BFGS-B can afford tight tolerances.
    """

    def __init__(self, targets, rest, basis, G, params, rate):
        kappa, _ = objective_scales(basis, G)
        f, m = targets.shape[:2]
        self.shape = (f, basis.shape[0])
        self.D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
        Dm = (targets - rest[None]).reshape(f, 3 * m)
        self.mask = ~np.isnan(Dm)
        self.Dm = np.where(self.mask, Dm, 0.0)
        n_c = self.mask.sum(axis=1)
        self.w = np.where(n_c > 0, 1.0 / (np.maximum(n_c, 1) * kappa), 0.0)
        tik, self.l1, tau = params.effective_priors
        self.p = np.where(n_c > 0, params.ridge + tik, 0.0)
        self.l1w = np.where(n_c > 0, self.l1, 0.0)
        self.wr = (tau * rate) ** 4 if tau > 0 else 0.0

    def __call__(self, x):
        X = x.reshape(self.shape)
        R = (X @ self.D.T - self.Dm) * self.mask
        J = float(self.w @ np.einsum("ij,ij->i", R, R))
        J += float(self.p @ np.einsum("ij,ij->i", X, X)) + float(self.l1w @ X.sum(axis=1))
        g = 2 * self.w[:, None] * (R @ self.D) + 2 * self.p[:, None] * X + self.l1w[:, None]
        if self.wr > 0 and len(X) >= 3:
            d2 = X[:-2] - 2 * X[1:-1] + X[2:]
            J += self.wr * float(np.sum(d2**2))
            gd = 2 * self.wr * d2
            g[:-2] += gd
            g[1:-1] -= 2 * gd
            g[2:] += gd
        return J, g.reshape(-1)


def temporal_reference(targets, rest, basis, G, params, rate, X0):
    """The temporal optimum of a stretch: L-BFGS-B with bounds, tight tolerances.

    Returns (X, info): info has the iterations, the projected-gradient max norm at the
    result, and the relative disagreement of the vectorised objective with
    :func:`take_objective` at the start and at the result.
    """
    fun = _Stretch(targets, rest, basis, G, params, rate)
    x0 = np.clip(np.nan_to_num(X0), params.l_inf, params.l_sup).reshape(-1)
    res = minimize(fun, x0, jac=True, method="L-BFGS-B",
                   bounds=[(params.l_inf, params.l_sup)] * x0.size,
                   options={"ftol": 1e-16, "gtol": 1e-11, "maxiter": 100_000,
                            "maxfun": 200_000, "maxcor": 30})
    X = res.x.reshape(fun.shape)
    agree = 0.0
    for Y in (x0.reshape(fun.shape), X):
        J0, g0 = take_objective(Y, targets, rest, basis, G, params, rate)
        J1, g1 = fun(Y.reshape(-1))
        agree = max(agree, abs(J1 - J0) / abs(J0), float(np.max(np.abs(g1 - g0.reshape(-1))))
                    / max(1e-300, float(np.max(np.abs(g0)))))
    g = fun(res.x)[1]
    pg = np.where(((res.x <= params.l_inf) & (g > 0)) | ((res.x >= params.l_sup) & (g < 0)),
                  0.0, g)
    return X, {"nit": int(res.nit), "pgrad": float(np.max(np.abs(pg))), "agree": agree,
               "J": float(res.fun), "fun": fun}


def run_bench(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    key, rest, basis, G, desc = load_problem(args, rng)
    print(f"rig: {desc}")
    targets, _ = make_frames(rest, basis, args.frames, rng)
    params = rig_params(args, key)
    p_paper = SolveParams(mode="paper")
    p_temp = replace(params, mode="temporal")
    n = args.frames
    print(f"problem: {basis.shape[0]} shapes x {basis.shape[1]} markers, {n} frames of a "
          f"synthetic {RATE:.0f} Hz take; {np.isnan(targets[..., 0]).mean():.1%} of marker "
          f"samples missing, in {np.isnan(targets[..., 0]).any(axis=1).mean():.0%} of the "
          f"frames; numba threads: {nb_threads()}; load average {os.getloadavg()[0]:.2f}")
    print(f"strengths ({'rig default' if args.tikhonov is None and args.l1 is None else 'given'}"
          f"; normally chosen by cross-validation): tikhonov {params.tikhonov:g}, "
          f"l1 {params.l1:g}, temporal_s {params.temporal_s:g} s")
    print(f"params (per-frame default): {params}")
    # JIT warm-up (cached on disk after the first run).
    for p in (params, p_paper, p_temp):
        solve_frames(targets[:64], rest, basis, G, p, rate=RATE)
    shuffle = rng.permutation(n)
    runs = {
        "take order": (targets, params),
        "frames shuffled": (targets[shuffle], params),
        "no warm start": (targets, replace(params, warm_start=False)),
        "paper, take order": (targets, p_paper),
    }
    fps, res = {}, {}
    for name, (t, p) in runs.items():
        fps[name], res[name] = _time_batched(t, rest, basis, G, p, args.repeats)
    # The temporal solve is slower: its repeats stop once 30 s are spent.
    fps_t, res_t = _time_batched(targets, rest, basis, G, p_temp, args.repeats, rate=RATE,
                                 budget_s=30.0)
    admm_it = res_t.iterations[res_t.valid] - res["take order"].iterations[res_t.valid]
    # Baseline and reference on k consecutive frames (of the take, or of the shuffled order).
    k = min(args.baseline_frames, n)
    block = np.arange((n - k) // 2, (n - k) // 2 + k)
    blocks = {"take order": block, "frames shuffled": shuffle[block], "no warm start": block,
              "paper, take order": block}
    # The per-frame baseline is single-threaded numpy/scipy on tiny arrays: a threaded
    # BLAS would only slow it down (and flatter the ratio), so it gets one BLAS thread.
    with threadpool_limits(limits=1, user_api="blas"):
        Xref = {"take order": reference(targets, rest, basis, G, params, block),
                "frames shuffled": reference(targets, rest, basis, G, params, shuffle[block]),
                "paper, take order": reference(targets, rest, basis, G, p_paper, block)}
        Xref["no warm start"] = Xref["take order"]
        base = {}
        for name, frames in blocks.items():
            base[name] = _baseline_at_optimum(targets, rest, basis, G, runs[name][1], frames,
                                              Xref[name], warm=(name != "no warm start"),
                                              repeats=args.baseline_repeats)
        # Temporal accuracy: the stretch as a take of its own, against L-BFGS-B on it.
        stretch = targets[block]
        X_st = solve_frames(stretch, rest, basis, G, p_temp, rate=RATE).X
        X_start = solve_frames(stretch, rest, basis, G, params).X
        t0 = time.perf_counter()
        X_tref, info = temporal_reference(stretch, rest, basis, G, p_temp, RATE, X_start)
        t_tref = time.perf_counter() - t0
    print(f"\n{'':17s} {'batched f/s':>12s} {'f/CPU-s':>8s} {'iters':>6s} {'max|dX|':>8s}   "
          f"{'baseline f/s':>12s} {'max|dX|':>8s}  {'ratio':>7s}  L-BFGS-B options")
    ok = {}
    for name in runs:
        # Row j of the block is frame blocks[name][j] in both the batch and the reference.
        err = float(np.max(np.abs(res[name].X[block] - Xref[name])))
        opts, bfps, berr = base[name][-1]
        ratio = fps[name] / bfps
        ok[name] = (err <= 1e-3, fps[name] >= 30_000, ratio >= 100, berr <= 1e-3)
        label = f"sparse, {name}" if not name.startswith("paper") else name
        print(f"{label:25s} {fps[name]:12,.0f} {CPU_FPS[id(res[name])]:8,.0f} "
              f"{res[name].iterations.mean():6.2f} {err:8.1e}"
              f"   {bfps:12,.1f} {berr:8.1e}  {ratio:6,.0f}x  {opts or 'scipy defaults'}")
        for o, f_, e in base[name][:-1]:
            print(f"{'':25s} {'':12s} {'':8s} {'':6s} {'':8s}   {f_:12,.1f} {e:8.1e}  {'':7s}  "
                  f"{o or 'scipy defaults'} (misses the optimum)")
    err_t = float(np.max(np.abs(X_st - X_tref)))
    fun = info["fun"]
    J_admm = fun(np.clip(X_st, p_temp.l_inf, p_temp.l_sup).reshape(-1))[0]
    print(f"{'temporal, take order':25s} {fps_t:12,.0f} {CPU_FPS[id(res_t)]:8,.0f} "
          f"{admm_it.mean():6.1f} {err_t:8.1e}"
          f"   (ADMM iterations over the whole take; max|dX| on the {k}-frame stretch)")
    print(f"\nbatched: all {n} frames, best of {args.repeats} (temporal: of as many as fit "
          f"in 30 s; iters: active-set / Newton "
          f"per frame; temporal: ADMM, max {admm_it.max() if admm_it.size else 0}); "
          f"baseline: {k} consecutive frames (of the same order), per frame L-BFGS-B "
          f"(bounds [{params.l_inf:g}, {params.l_sup:g}] for sparse, none for paper), "
          "warm-started like the batch (except 'no warm start'), one BLAS thread")
    print(f"f/CPU-s: frames per CPU-second of the best batched run (all threads); times "
          f"{nb_threads()} threads it is the rate on idle cores (load average now "
          f"{os.getloadavg()[0]:.2f}; the f/s targets are wall clock)")
    print("reference: sparse, per frame the exact bounded QP (lsq_linear bvls, tol 1e-12); "
          "paper, trust-exact, analytic Hessian, gtol 1e-12")
    print(f"temporal reference: L-BFGS-B with bounds on the {k}-frame stretch "
          f"({k * basis.shape[0]} unknowns), ftol 1e-16, gtol 1e-11: {info['nit']} "
          f"iterations, {t_tref:.1f} s, projected gradient {info['pgrad']:.1e}; objective "
          f"checked against take_objective to {info['agree']:.0e}; "
          f"J(ADMM) - J(ref) = {J_admm - info['J']:.1e} (J(ref) = {info['J']:.4g})")
    temporal_ok = err_t <= 1e-2
    checks = [
        ("accuracy: sparse batched max|dX| <= 1e-3, every order",
         all(ok[nm][0] for nm in ("take order", "frames shuffled", "no warm start")), True),
        ("accuracy: paper batched max|dX| <= 1e-3", ok["paper, take order"][0], True),
        ("accuracy: baselines reach the same optimum", all(v[3] for v in ok.values()), True),
        (f"accuracy: temporal max|dX| = {err_t:.1e} <= 1e-2 (ADMM tolerance)", temporal_ok,
         True),
        ("speed ratio >= 100x (sparse, take order)", ok["take order"][2], False),
        ("speed >= 30,000 frames/s (sparse, take order)", ok["take order"][1], False),
        ("speed ratio >= 100x (sparse, frames shuffled)", ok["frames shuffled"][2], False),
        ("speed >= 30,000 frames/s (sparse, frames shuffled)", ok["frames shuffled"][1], False),
        (f"speed >= 10,000 frames/s (temporal, take order: {fps_t:,.0f})", fps_t >= 10_000,
         False),
        (f"speed >= 20,000 frames per CPU-second (temporal, take order: "
         f"{CPU_FPS[id(res_t)]:,.0f})", CPU_FPS[id(res_t)] >= 20_000, False),
    ]
    failed = False
    for name, good, hard in checks:
        print(f"{'PASS' if good else 'FAIL'}  {name}")
        if not good and (hard or (args.strict and "take order" in name)):
            failed = True
    return 1 if failed else 0


def nb_threads() -> int:
    import numba

    return int(numba.get_num_threads())


def run_sweep(args: argparse.Namespace) -> int:
    """Coefficient RMSE, marker residual and out-of-bounds fraction over a parameter grid."""
    rng = np.random.default_rng(args.seed)
    key, rest, basis, G, desc = load_problem(args, rng)
    targets, X_true = make_frames(rest, basis, args.frames, rng, iid=True)
    seen = np.linalg.norm(basis, axis=(1, 2)) > 1e-6 * np.linalg.norm(basis)
    print(f"sweep on {desc}, {args.frames} frames; {seen.sum()} of {len(seen)} shapes move "
          "some marker (RMSE over those)")
    print(f"{'mode':9s} {'s':>6s} {'a_bnd':>7s} {'a_ts':>7s} {'rmse':>8s} {'resid_mm':>9s} "
          f"{'outside':>8s} {'iters':>6s}")

    def report(p: SolveParams) -> None:
        r = solve_frames(targets, rest, basis, G, p)
        rmse = np.sqrt(np.nanmean((r.X[:, seen] - X_true[:, seen]) ** 2))
        out = np.nanmean((r.X < p.l_inf - 1e-9) | (r.X > p.l_sup + 1e-9))
        print(f"{p.mode:9s} {p.s:6.3f} {p.alpha_bounds:7.3f} {p.alpha_thinshell:7.4f} "
              f"{rmse:8.4f} {np.nanmean(r.residual_mm):9.3f} {out:8.3f} "
              f"{r.iterations.mean():6.2f}")

    sp = rig_params(args, key)
    print(f"(sparse at tikhonov {sp.tikhonov:g}, l1 {sp.l1:g})")
    for mode in ("none", "box"):
        report(SolveParams(mode=mode))
    report(sp)
    for a_t in (1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0):
        report(SolveParams(mode="thinshell", alpha_thinshell=a_t))
    for s, a_b in itertools.product((0.02, 0.05, 0.1), (3e-3, 1e-2, 3e-2, 1e-1)):
        report(SolveParams(mode="bounds", s=s, alpha_bounds=a_b))
    for s, a_b, a_t in itertools.product((0.02, 0.05, 0.1), (3e-3, 1e-2, 3e-2),
                                         (1e-2, 3e-2, 1e-1, 3e-1)):
        report(SolveParams(mode="paper", s=s, alpha_bounds=a_b, alpha_thinshell=a_t))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30_000, help="frames solved by the batch")
    ap.add_argument("--baseline-frames", type=int, default=300,
                    help="frames solved by the per-frame baseline and the references")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the batched solve")
    ap.add_argument("--baseline-repeats", type=int, default=2, help="repeats of the baseline")
    ap.add_argument("--seed", type=int, default=2016)
    ap.add_argument("--rig", choices=("auto", "ict", "demo", "random"), default="auto",
                    help="auto: ICT if ../shared has it, else the built-in demo rig")
    ap.add_argument("--random", action="store_true", help="same as --rig random")
    ap.add_argument("--tikhonov", type=float, default=None, help="override the rig's tikhonov")
    ap.add_argument("--l1", type=float, default=None, help="override the rig's l1")
    ap.add_argument("--temporal-s", type=float, default=None, help="override temporal_s (s)")
    ap.add_argument("--strict", action="store_true", help="exit 1 if a speed target fails")
    ap.add_argument("--sweep", action="store_true", help="parameter sweep instead")
    args = ap.parse_args(argv)
    return run_sweep(args) if args.sweep else run_bench(args)


if __name__ == "__main__":
    sys.exit(main())
