"""Benchmark: the batched solve (eqs. 2–6) against a per-frame scipy baseline.

Run: ``python benchmarks/bench_solve.py [--frames N]`` (``make bench``). Standalone, seeded.

Problem: 53 blendshapes × 60 markers. With ``../shared`` present the basis is the ICT rig
(60 marker vertices by farthest-point sampling over the front of the face, G from the
cotangent thin-shell operator, k_s = k_b = 1); otherwise a rig-like random basis (each
shape moves a smooth patch of markers) and a random PSD G. Frames: sparse coefficients
in [0, 1] (each shape active with probability 0.25), markers generated from a basis
perturbed by 10 % per marker (actor/avatar mismatch) plus 0.3 mm noise, 3 % of the
markers missing in 30 % of the frames.

Side by side on the same frames, in one run:

(a) :func:`lsfcorpus.synthesis.solve.solve_frames` (``both`` mode, defaults), best of a
    few repeats over all frames;
(b) the baseline: per frame, ``scipy.optimize.minimize(method="L-BFGS-B", jac=True)`` on
    the same objective (the per-frame normal equations built first, then a lean numpy
    objective and analytic gradient), started from the same point as (a) (the clipped
    unconstrained solution), on a subset of frames;
(c) the reference: per frame, ``scipy.optimize.minimize(method="trust-exact")`` with the
    analytic Hessian and gtol 1e-12, on the baseline's subset.

Prints frames/s of (a) and (b), their ratio, max |ΔX| of (a) and (b) against (c), and
PASS/FAIL against the targets (ratio ≥ 100, ≥ 30,000 frames/s, max |ΔX| ≤ 1e-3). Exit
code 1 if the accuracy check fails (``--strict``: also if a speed target fails).

``--sweep`` instead measures coefficient RMSE against the truth, marker residual and the
fraction outside [l_inf, l_sup] over a grid of (s, α_bounds, α_thinShell): the measurement
behind the defaults of :class:`lsfcorpus.synthesis.solve.SolveParams`.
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
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from lsfcorpus.synthesis.solve import SolveParams, frame_objective, objective_scales, solve_frames

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
ICT = SHARED / "data" / "ict-facekit"
N_SHAPES, N_MARKERS = 53, 60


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
    return v[idx], rig.deltas[:, idx], G, f"ICT rig ({len(rig.shape_names)} shapes)"


def random_problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """A rig-like random basis: each shape moves a smooth patch of markers (mm)."""
    rest = rng.normal(size=(N_MARKERS, 3)) * np.array([60.0, 80.0, 30.0])
    centres = rest[rng.integers(0, N_MARKERS, N_SHAPES)]
    dist = np.linalg.norm(rest[None] - centres[:, None], axis=2)
    falloff = np.exp(-((dist / 40.0) ** 2))
    basis = falloff[..., None] * rng.normal(size=(N_SHAPES, 1, 3)) * 8.0
    basis += 0.3 * rng.normal(size=basis.shape) * falloff[..., None]
    A = rng.normal(size=(N_SHAPES, 2 * N_SHAPES))
    return rest, basis, A @ A.T, "random rig-like basis"


def make_frames(
    rest: np.ndarray, basis: np.ndarray, n_frames: int, rng: np.random.Generator,
    *, noise_mm: float = 0.3, mismatch: float = 0.1, missing: float = 0.03,
    rate: float = 100.0, iid: bool = False,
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
    """Per-frame normal equations, as the batched solver builds them (numpy)."""
    vis = ~np.isnan(target).any(axis=1)
    rows = np.repeat(vis, 3)
    dm = (target - rest).reshape(-1)[rows]
    Dv = D[rows]
    w = 1.0 / (dm.size * kappa)
    a_b, a_t = params.effective_alphas
    Q = w * (Dv.T @ Dv) + params.ridge * np.eye(D.shape[1])
    if a_t > 0:
        Q = Q + a_t * g_scale * G
    c = w * (Dv.T @ dm)
    return Q, c, dm, Dv, a_b


def baseline(targets, rest, basis, G, params, frames, *, warm: bool, **options):
    """Per-frame L-BFGS-B on the same objective; returns (X, seconds).

    Started like the batched solver: from the previous frame's solution when ``warm``
    (frames consecutive), else from the clipped unconstrained solution.
    """
    kappa, g_scale = objective_scales(basis, G)
    D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
    lo, hi, s = params.l_inf, params.l_sup, params.s
    out = np.full((len(frames), basis.shape[0]), np.nan)
    t0 = time.perf_counter()
    prev = None
    for n, i in enumerate(frames):
        Q, c, _, _, a_b = _frame_setup(targets[i], rest, D, kappa, g_scale, G, params)

        def fun(x, Q=Q, c=c, a_b=a_b):
            Qx = Q @ x
            e1 = np.exp((lo - x) / s)
            e2 = np.exp((x - hi) / s)
            return (x @ Qx - 2 * c @ x + a_b * (e1.sum() + e2.sum()),
                    2 * (Qx - c) + a_b * (e2 - e1) / s)

        if warm and prev is not None:
            x0 = prev
        else:
            x0 = np.linalg.solve(Q, c)
            x0 = np.clip(x0, lo, hi) if a_b > 0 else x0
        out[n] = prev = minimize(fun, x0, jac=True, method="L-BFGS-B", options=options).x
    return out, time.perf_counter() - t0


def reference(targets, rest, basis, G, params, frames):
    """Per-frame trust-exact with the analytic Hessian, gtol 1e-12 (numpy objective)."""
    kappa, g_scale = objective_scales(basis, G)
    D = basis.transpose(1, 2, 0).reshape(-1, basis.shape[0])
    out = np.full((len(frames), basis.shape[0]), np.nan)
    for n, i in enumerate(frames):
        Q, c, dm, Dv, _ = _frame_setup(targets[i], rest, D, kappa, g_scale, G, params)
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


def _time_batched(targets, rest, basis, G, params, repeats):
    best, res = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = solve_frames(targets, rest, basis, G, params)
        best = min(best, time.perf_counter() - t0)
    return targets.shape[0] / best, res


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


def run_bench(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    rest, basis, G, desc = ict_problem() if (ICT.is_dir() and not args.random) else \
        random_problem(rng)
    targets, _ = make_frames(rest, basis, args.frames, rng)
    params = SolveParams()
    n = args.frames
    print(f"problem: {desc}, {basis.shape[0]} shapes x {basis.shape[1]} markers, {n} frames "
          f"of a synthetic 100 Hz take; {np.isnan(targets[..., 0]).mean():.1%} of marker "
          f"samples missing, in {np.isnan(targets[..., 0]).any(axis=1).mean():.0%} of the "
          f"frames; numba threads: {nb_threads()}; load average {os.getloadavg()[0]:.2f}")
    print(f"params: {params}")
    solve_frames(targets[:64], rest, basis, G, params)  # JIT warm-up (cached after 1st run)
    shuffle = rng.permutation(n)
    runs = {
        "take order": (targets, params),
        "frames shuffled": (targets[shuffle], params),
        "no warm start": (targets, replace(params, warm_start=False)),
    }
    fps, res = {}, {}
    for name, (t, p) in runs.items():
        fps[name], res[name] = _time_batched(t, rest, basis, G, p, args.repeats)
    # Baseline and reference on k consecutive frames (of the take, or of the shuffled order).
    k = min(args.baseline_frames, n)
    block = np.arange((n - k) // 2, (n - k) // 2 + k)
    blocks = {"take order": block, "frames shuffled": shuffle[block], "no warm start": block}
    inv = np.argsort(shuffle)
    X_take = {"take order": res["take order"].X, "frames shuffled": res["frames shuffled"].X[inv],
              "no warm start": res["no warm start"].X}
    # The per-frame baseline is single-threaded numpy/scipy on tiny arrays: a threaded
    # BLAS would only slow it down (and flatter the ratio), so it gets one BLAS thread.
    with threadpool_limits(limits=1, user_api="blas"):
        Xref = reference(targets, rest, basis, G, params, block)
        Xref_shuffled = reference(targets, rest, basis, G, params, shuffle[block])
        base = {}
        for name, frames in blocks.items():
            ref_rows = Xref_shuffled if name == "frames shuffled" else Xref
            base[name] = _baseline_at_optimum(targets, rest, basis, G, params, frames,
                                              ref_rows, warm=(name != "no warm start"),
                                              repeats=args.baseline_repeats)
    print(f"\n{'':17s} {'batched f/s':>12s} {'Newton it.':>11s} {'max|dX|':>8s}   "
          f"{'baseline f/s':>12s} {'max|dX|':>8s}  {'ratio':>7s}  L-BFGS-B options")
    ok = {}
    for name in runs:
        err = float(np.max(np.abs(X_take[name][block] - Xref)))
        opts, bfps, berr = base[name][-1]
        ratio = fps[name] / bfps
        ok[name] = (err <= 1e-3, fps[name] >= 30_000, ratio >= 100, berr <= 1e-3)
        print(f"{name:17s} {fps[name]:12,.0f} {res[name].iterations.mean():11.2f} {err:8.1e}   "
              f"{bfps:12,.1f} {berr:8.1e}  {ratio:6,.0f}x  {opts or 'scipy defaults'}")
        for o, f_, e in base[name][:-1]:
            print(f"{'':17s} {'':12s} {'':11s} {'':8s}   {f_:12,.1f} {e:8.1e}  {'':7s}  "
                  f"{o or 'scipy defaults'} (misses the optimum)")
    print(f"\nbatched: all {n} frames, best of {args.repeats}; baseline: {k} consecutive "
          f"frames (of the same order), warm-started like the batch (except 'no warm "
          f"start'), one BLAS thread; reference: trust-exact, analytic Hessian, gtol 1e-12")
    _, fast, ratio_ok, _ = ok["take order"]
    checks = [
        ("accuracy: batched max|dX| <= 1e-3, every order", all(v[0] for v in ok.values()), True),
        ("accuracy: baseline reaches the same optimum", all(v[3] for v in ok.values()), True),
        ("speed ratio >= 100x (take order)", ratio_ok, False),
        ("speed >= 30,000 frames/s (take order)", fast, False),
        ("speed ratio >= 100x (frames shuffled)", ok["frames shuffled"][2], False),
        ("speed >= 30,000 frames/s (frames shuffled)", ok["frames shuffled"][1], False),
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
    rest, basis, G, desc = ict_problem() if (ICT.is_dir() and not args.random) else \
        random_problem(rng)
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

    for mode in ("none", "box"):
        report(SolveParams(mode=mode))
    for a_t in (1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0):
        report(SolveParams(mode="thinshell", alpha_thinshell=a_t))
    for s, a_b in itertools.product((0.02, 0.05, 0.1), (3e-3, 1e-2, 3e-2, 1e-1)):
        report(SolveParams(mode="bounds", s=s, alpha_bounds=a_b))
    for s, a_b, a_t in itertools.product((0.02, 0.05, 0.1), (3e-3, 1e-2, 3e-2),
                                         (1e-2, 3e-2, 1e-1, 3e-1)):
        report(SolveParams(mode="both", s=s, alpha_bounds=a_b, alpha_thinshell=a_t))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30_000, help="frames solved by the batch")
    ap.add_argument("--baseline-frames", type=int, default=300,
                    help="frames solved by the per-frame baseline and the reference")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the batched solve")
    ap.add_argument("--baseline-repeats", type=int, default=2, help="repeats of the baseline")
    ap.add_argument("--seed", type=int, default=2016)
    ap.add_argument("--random", action="store_true", help="random basis even if ICT is present")
    ap.add_argument("--strict", action="store_true", help="exit 1 if a speed target fails")
    ap.add_argument("--sweep", action="store_true", help="parameter sweep instead")
    args = ap.parse_args(argv)
    return run_sweep(args) if args.sweep else run_bench(args)


if __name__ == "__main__":
    sys.exit(main())
