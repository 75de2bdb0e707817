"""Benchmark: stock hmmlearn ``GMMHMM`` versus :class:`lsfcorpus.annotation.gmmhmm.FastGMMHMM`.

Run: ``python benchmarks/bench_hmm.py`` (``make bench``). Standalone; seeded; prints frames/s,
ratios and PASS/FAIL lines, and exits 1 if a correctness check fails (speed targets are
reported as PASS/FAIL but only correctness sets the exit code unless ``--strict``).

1. Decode: a composite-sized model (12 classes x 5 states = 60 states, 20 diagonal Gaussian
   components each, 53 features) on 20,000 frames drawn from it. Both models hold identical
   parameters. Checks: identical Viterbi path; Viterbi log-probability and ``score`` equal
   within 1e-6 relative. Target: fast decode >= 10x stock.
2. Fit: a per-class-sized model (5 states x 20 components, 53 features) on 5,000 frames, a few
   EM iterations from the same initial parameters. Timed as the EM loop (E-step + M-step, what
   ``fit`` repeats; stock ``fit`` also runs k-means in ``_init`` even when ``init_params=""``,
   which is reported separately). Checks: same log-likelihood history and same parameters
   after fit (1e-6 relative). Target: fast EM >= 5x stock.

Parameters are random but shaped like blendshape coefficients: each state activates a handful
of the 53 shapes (means in [0.2, 0.9]), the rest sit near 0; variances log-uniform in
[1e-4, 1e-2].

Stage mode (``--study``): the annotation wing's library calls on a built study, as the
workflow makes them. ``--dry`` is a ``snakemake -n -p`` of that study (its ``Shell command:``
lines); every ``lsfcorpus`` command of the chosen ``--stages`` (and ``--sets``) is run
in-process, in the study (it writes its outputs there: run it in a copy), and the CPU seconds
of the wing function the command calls (:data:`STAGE_CALLS`; this process's and its
children's, for the model choice's process pool) are printed per stage and per call, best of
``--repeat``. ``model-set`` is every command of one model set's training (features, model
choice, train, composite, discriminative), summed per set. Set ``NUMBA_NUM_THREADS=1
OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1`` before starting it, so each call runs on one core::

    cp -r /tmp/base/demo /tmp/study
    OPENBLAS_NUM_THREADS=1 NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 python benchmarks/bench_hmm.py \
        --study /tmp/study --dry /tmp/base/dry.txt --stages annotate calibrate
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import resource
import shlex
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
from hmmlearn.hmm import GMMHMM

from lsfcorpus.annotation.gmmhmm import make_model, model_parameters

REL_TOL = 1e-6


def realistic_parameters(
    n_states: int, n_mix: int, n_features: int, rng: np.random.Generator, stay: float = 0.97
) -> dict[str, np.ndarray]:
    """Random GMM-HMM parameters shaped like blendshape coefficients (diag covariances)."""
    active = rng.random((n_states, 1, n_features)) < 0.15
    base = np.where(active, rng.uniform(0.2, 0.9, (n_states, 1, n_features)), 0.01)
    means = np.clip(base + rng.normal(0.0, 0.05, (n_states, n_mix, n_features)), -0.05, 1.05)
    covars = 10.0 ** rng.uniform(-4, -2, (n_states, n_mix, n_features))
    weights = rng.dirichlet(np.full(n_mix, 2.0), size=n_states)
    off = rng.dirichlet(np.ones(n_states), size=n_states) * (1 - stay)
    transmat = off + stay * np.eye(n_states)
    transmat /= transmat.sum(axis=1, keepdims=True)
    startprob = rng.dirichlet(np.ones(n_states))
    return {"startprob_": startprob, "transmat_": transmat, "weights_": weights,
            "means_": means, "covars_": covars}


def sample(params: dict[str, np.ndarray], n: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``n`` frames from the model (state path by inverse CDF; one loop over frames in
    this benchmark's set-up only)."""
    cum = np.cumsum(params["transmat_"], axis=1)
    u = rng.random(n)
    states = np.empty(n, dtype=np.int64)
    states[0] = np.searchsorted(np.cumsum(params["startprob_"]), u[0])
    for t in range(1, n):
        states[t] = min(np.searchsorted(cum[states[t - 1]], u[t]), cum.shape[0] - 1)
    wcum = np.cumsum(params["weights_"][states], axis=1)
    mix = np.minimum((wcum < rng.random(n)[:, None]).sum(axis=1), wcum.shape[1] - 1)
    mu = params["means_"][states, mix]
    sd = np.sqrt(params["covars_"][states, mix])
    return mu + sd * rng.standard_normal(mu.shape)


def stock_model(params: dict[str, np.ndarray], **kw) -> GMMHMM:
    nc, nm, nf = params["means_"].shape
    m = GMMHMM(n_components=nc, n_mix=nm, covariance_type="diag", init_params="", **kw)
    m.n_features = nf
    for k, v in params.items():
        setattr(m, k, v.copy())
    return m


def em_loop(model: GMMHMM, X: np.ndarray, n_iter: int) -> list[float]:
    """The EM iterations of ``fit`` (E-step, M-step), without ``_init``."""
    model._check()
    history = []
    for _ in range(n_iter):
        stats, lp = model._do_estep(X, [len(X)])
        model._do_mstep(stats)
        history.append(float(lp))
    return history


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def timed(fn, repeat: int = 1):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def line(ok: bool, what: str) -> bool:
    print(f"{'PASS' if ok else 'FAIL'}  {what}")
    return ok


#: The wing function each annotation command calls: what stage mode times.
STAGE_CALLS = {
    "segment": ("lsfcorpus.annotation.segment", "segment_ie_take"),
    "features": ("lsfcorpus.annotation.features", "fit_model_features"),
    "model-choice": ("lsfcorpus.annotation.trainset", "choose_class_size"),
    "train": ("lsfcorpus.annotation.trainset", "train_class"),
    "composite": ("lsfcorpus.annotation.composite", "build_composite"),
    "train-discriminative": ("lsfcorpus.annotation.discriminative", "train_discriminative"),
    "calibrate": ("lsfcorpus.annotation.annotators", "calibrate_annotators"),
    "annotate": ("lsfcorpus.annotation.annotators", "annotate_take"),
}
#: The commands of one model set's training, in workflow order.
MODEL_SET = ("features", "model-choice", "train", "composite", "train-discriminative")


def _cpu() -> float:
    """CPU seconds of this process and its reaped children (user + system)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def dry_run_commands(dry: Path) -> list[tuple[str, str | None, list[str]]]:
    """``(stage, model set or None, argv)`` of every ``lsfcorpus`` command of a dry run (the
    model set is the one its first ``results/models/<set>/`` or ``results/annotate/<set>/``
    path names); a ``batch`` job's stage commands one by one, each with the job's global
    options (``--threads``; not ``--usage-out``)."""
    out = []
    for line in dry.read_text().splitlines():
        if not line.startswith("Shell command:") or " -m lsfcorpus " not in line:
            continue
        argv = shlex.split(line.split(" -m lsfcorpus ", 1)[1].split(" 2> ")[0])
        glob: list[str] = []
        while argv and argv[0].startswith("-"):
            if argv[0] != "--usage-out":
                glob += argv[:2]
            argv = argv[2:]
        commands = [argv]
        if argv and argv[0] == "batch":
            commands, cur = [], []
            for w in [*argv[1:], "---"]:
                if w == "---":
                    commands += [cur] if cur else []
                    cur = []
                else:
                    cur.append(w)
        for cmd in commands:
            sets = [w.split("/")[2] for w in cmd
                    if w.startswith(("results/models/", "results/annotate/"))]
            out.append((cmd[0], sets[0] if sets else None, [*glob, *cmd]))
    return out


def stage_mode(args: argparse.Namespace) -> int:
    """Time the wing calls of the dry run's commands (see the module docstring)."""
    from lsfcorpus.cli import main as cli_main

    stages = [s for st in args.stages for s in (MODEL_SET if st == "model-set" else (st,))]
    cpu: Counter[str] = Counter()
    calls: Counter[str] = Counter()
    for stage, (module, name) in STAGE_CALLS.items():
        mod = importlib.import_module(module)
        fn = getattr(mod, name)

        def timed_call(*a, _fn=fn, _stage=stage, **kw):
            c0 = _cpu()
            try:
                return _fn(*a, **kw)
            finally:
                cpu[_stage] += _cpu() - c0
                calls[_stage] += 1

        setattr(mod, name, timed_call)
    os.chdir(args.study)
    jobs = [j for j in dry_run_commands(Path(args.dry)) if j[0] in stages
            and (not args.sets or j[0] == "segment" or j[1] in args.sets)]
    best: dict[tuple[str, str | None], tuple[float, int]] = {}
    for _ in range(args.repeat):
        per: dict[tuple[str, str | None], list[float]] = {}
        for stage in stages:  # in workflow order: later stages read earlier outputs
            for st, model_set, argv in jobs:
                if st != stage:
                    continue
                before, n_before = cpu[st], calls[st]
                with open(os.devnull, "w") as quiet, contextlib.redirect_stderr(quiet):
                    rc = cli_main(argv)  # the commands' progress lines go to stderr
                if rc:
                    print(f"FAIL  {' '.join(argv[:6])} ... exited {rc}")
                    return 1
                acc = per.setdefault((st, model_set), [0.0, 0])
                acc[0] += cpu[st] - before
                acc[1] += calls[st] - n_before
        for key, (sec, n) in per.items():
            if key not in best or sec < best[key][0]:
                best[key] = (sec, n)
    print(f"stage mode: {args.study}, CPU seconds of the wing calls, best of {args.repeat}")
    for stage in stages:
        rows = [(k[1], v) for k, v in best.items() if k[0] == stage]
        total, n = sum(v[0] for _, v in rows), sum(v[1] for _, v in rows)
        if n:
            print(f"  {stage:22s} {n:4d} calls {total:9.3f} s  {total / n:8.4f} s/call")
    if any(s in MODEL_SET for s in stages):
        for model_set in sorted({k[1] for k in best if k[0] in MODEL_SET and k[1]}):
            total = sum(v[0] for k, v in best.items() if k[0] in MODEL_SET and k[1] == model_set)
            print(f"  model set {model_set:16s} {total:9.3f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--fit-frames", type=int, default=5_000)
    ap.add_argument("--fit-iter", type=int, default=5)
    ap.add_argument("--seed", type=int, default=2016)
    ap.add_argument("--repeat", type=int, default=1,
                    help="time each side this many times and keep the best (same for both)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a speed target is missed")
    ap.add_argument("--study", help="stage mode: a built study (a copy: outputs are rewritten)")
    ap.add_argument("--dry", help="stage mode: a 'snakemake -n -p' of the study")
    ap.add_argument("--stages", nargs="+", default=["annotate", "calibrate"],
                    choices=[*STAGE_CALLS, "model-set"], help="stage mode: stages to time")
    ap.add_argument("--sets", nargs="*", default=[],
                    help="stage mode: only these model sets (default all)")
    args = ap.parse_args(argv)
    if args.study:
        if not args.dry:
            ap.error("--study needs --dry")
        return stage_mode(args)
    logging.getLogger("hmmlearn").setLevel(logging.ERROR)
    warnings.simplefilter("ignore", RuntimeWarning)  # stock: log(0) of zero weights, if any
    rng = np.random.default_rng(args.seed)
    correct, fast_enough = True, True

    # ---------------------------------------------------------------- decode
    nc, nm, nf = 60, 20, 53
    params = realistic_parameters(nc, nm, nf, rng)
    X = sample(params, args.frames, rng)
    stock = stock_model(params)
    fast = make_model(**{k[:-1]: v for k, v in params.items()}, covariance_type="diag")
    print(f"decode: {nc} states x {nm} components, {args.frames} frames x {nf} features "
          f"(best of {args.repeat})")
    r = args.repeat
    t_stock, (lp_s, path_s) = timed(lambda: stock.decode(X), repeat=r)
    t_fast, (lp_f, path_f) = timed(lambda: fast.decode(X), repeat=r)
    ts_score, sc_s = timed(lambda: stock.score(X), repeat=r)
    tf_score, sc_f = timed(lambda: fast.score(X), repeat=r)
    n_diff = int((path_s != path_f).sum())
    print(f"  stock decode {t_stock:8.3f} s  {args.frames / t_stock:12,.0f} frames/s")
    print(f"  fast  decode {t_fast:8.3f} s  {args.frames / t_fast:12,.0f} frames/s")
    print(f"  decode ratio {t_stock / t_fast:8.1f}x   (score: stock {ts_score:.3f} s, "
          f"fast {tf_score:.3f} s, ratio {ts_score / tf_score:.1f}x)")
    print(f"  viterbi log-prob stock {lp_s:.6f} fast {lp_f:.6f} (rel {rel(lp_s, lp_f):.2e}); "
          f"score stock {sc_s:.6f} fast {sc_f:.6f} (rel {rel(sc_s, sc_f):.2e})")
    correct &= line(n_diff == 0,
                    f"identical Viterbi path ({n_diff} of {args.frames} frames differ)")
    correct &= line(rel(lp_s, lp_f) <= REL_TOL and rel(sc_s, sc_f) <= REL_TOL,
                    f"log-likelihood within {REL_TOL:g} relative")
    fast_enough &= line(t_stock / t_fast >= 10, f"decode >= 10x ({t_stock / t_fast:.1f}x)")

    # ---------------------------------------------------------------- fit
    nc, nm = 5, 20
    params = realistic_parameters(nc, nm, nf, rng, stay=0.9)
    Xf = sample(params, args.fit_frames, rng)
    # start EM from perturbed parameters, identical for both
    init = {k: v.copy() for k, v in params.items()}
    init["means_"] = init["means_"] + rng.normal(0.0, 0.05, init["means_"].shape)
    init["covars_"] = init["covars_"] * 2.0
    print(f"fit: {nc} states x {nm} components, {args.fit_frames} frames x {nf} features, "
          f"{args.fit_iter} EM iterations from the same start")
    stock = stock_model(init, n_iter=args.fit_iter)
    fast = make_model(**{k[:-1]: v for k, v in init.items()}, covariance_type="diag",
                      n_iter=args.fit_iter)
    t_stock, h_s = timed(lambda: em_loop(stock, Xf, args.fit_iter))
    t_fast, h_f = timed(lambda: em_loop(fast, Xf, args.fit_iter))
    print(f"  stock EM {t_stock:8.3f} s  {args.fit_iter * args.fit_frames / t_stock:12,.0f} "
          f"frame-iterations/s")
    print(f"  fast  EM {t_fast:8.3f} s  {args.fit_iter * args.fit_frames / t_fast:12,.0f} "
          f"frame-iterations/s")
    print(f"  fit ratio {t_stock / t_fast:8.1f}x")
    worst = max(rel(a, b) for a, b in zip(h_s, h_f, strict=True))
    pdiff = {}
    ps, pf = model_parameters(stock), model_parameters(fast)
    for k in ps:
        pdiff[k] = float(np.max(np.abs(ps[k] - pf[k]) / np.maximum(np.abs(ps[k]), 1e-12)))
    print(f"  history stock {[f'{v:.3f}' for v in h_s]}")
    print(f"  history fast  {[f'{v:.3f}' for v in h_f]}")
    print("  max relative parameter difference: "
          + ", ".join(f"{k} {v:.1e}" for k, v in pdiff.items()))
    correct &= line(worst <= REL_TOL, f"same log-likelihood history (worst rel {worst:.1e})")
    correct &= line(max(pdiff.values()) <= REL_TOL, "same parameters after fit")
    fast_enough &= line(t_stock / t_fast >= 5, f"fit >= 5x ({t_stock / t_fast:.1f}x)")

    # full fit() for information: stock runs k-means in _init even with init_params=""
    stock = stock_model(init, n_iter=args.fit_iter, tol=-np.inf)
    fast = make_model(**{k[:-1]: v for k, v in init.items()}, covariance_type="diag",
                      n_iter=args.fit_iter, tol=-np.inf)
    t_sfit, _ = timed(lambda: stock.fit(Xf))
    t_ffit, _ = timed(lambda: fast.fit(Xf))
    print(f"  (info) .fit(): stock {t_sfit:.3f} s, fast {t_ffit:.3f} s, "
          f"ratio {t_sfit / t_ffit:.1f}x")

    print("RESULT", "PASS" if correct and fast_enough else "FAIL")
    if not correct:
        return 1
    return 1 if (args.strict and not fast_enough) else 0


if __name__ == "__main__":
    sys.exit(main())
