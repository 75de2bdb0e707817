"""Compare two versions of the ``temporal`` solve on the same takes: coefficients, objective,
ADMM iterations and CPU seconds (issue 27 §5: a faster solve must answer the same problem).

Usage (each ``run`` with the code to measure on ``PYTHONPATH``, e.g. main's and a branch's)::

    PYTHONPATH=/work/main/src python benchmarks/compare_temporal.py run --bench \\
        --demo /tmp/demo --out old.npz
    PYTHONPATH=src python benchmarks/compare_temporal.py run --bench --demo /tmp/demo \\
        --out new.npz
    python benchmarks/compare_temporal.py compare old.npz new.npz

Takes: ``--bench``, the take of ``benchmarks/bench_solve.py`` (its rig, seed, strengths and
``--frames``, default 30,000 at 100 Hz); ``--demo DIR``, the takes of a built demo study
(``benchmarks/bench_workflow.py --keep DIR``): each ``results/retarget/<actor>/<take>``
(``--takes``, default ``IE_joy,SE_anger``) with its actor's strengths file and thin-shell
matrix, as the workflow's ``solve`` stage reads them (demo rig, 200 Hz, wr = 4096).

``run`` solves each take ``--repeats`` times (CPU seconds: the best of them, all threads,
``time.process_time``) and stores X, the ADMM iterations (those of the ``temporal`` solve
minus the per-frame ``sparse`` start's) and the objective: per chain of valid frames the
vectorised :func:`~lsfcorpus.synthesis.solve.take_objective` of bench_solve (``_Stretch``).
``compare`` prints, per take, max |ΔX|, J(new) − J(old) and both iteration counts and CPU
seconds, and exits 1 if a coefficient moved by more than ``--atol`` (1e-3) or an objective
rose by more than ``--jtol`` (relative, default 0: not at all).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def bench_take(frames: int):
    """(name, targets, rest, basis, G, params, rate) of bench_solve's take."""
    import bench_solve as bs

    args = argparse.Namespace(random=False, rig="auto", tikhonov=None, l1=None, temporal_s=None)
    rng = np.random.default_rng(2016)
    key, rest, basis, G, _ = bs.load_problem(args, rng)
    targets, _ = bs.make_frames(rest, basis, frames, rng)
    params = replace(bs.rig_params(args, key), mode="temporal")
    return f"bench-{key}-{frames}", targets, rest, basis, G, params, bs.RATE


def demo_takes(study: Path, takes: list[str]):
    """The demo study's takes as the workflow's ``solve`` stage reads them."""
    import os

    import yaml

    from lsfcorpus.cli.synthesis import _read_strengths, _solve_inputs, _solve_params

    cfg = yaml.safe_load((study / "config.yaml").read_text())
    here = Path.cwd()
    os.chdir(study)
    try:
        for actor_dir in sorted((study / "results" / "retarget").iterdir()):
            actor = actor_dir.name
            for take in takes:
                a = argparse.Namespace(
                    retargeted=f"results/retarget/{actor}/{take}.parquet", rig=cfg["rig"],
                    rig_neutral=cfg["rig_neutral"], rig_units=cfg["rig_units"], cache_dir=None,
                    marker_map=cfg["marker_map"], gram=f"results/rig/{actor}/thinshell.npz")
                _, meta, _, _, G, targets, rest, basis = _solve_inputs(a)
                strengths = _read_strengths(f"results/strengths/{actor}.json")
                solve = cfg.get("solve", {})
                cli = argparse.Namespace(**{k: solve.get(k) for k in (
                    "l_inf", "l_sup", "s", "alpha_bounds", "alpha_thinshell", "min_visible")},
                    tikhonov=None, l1=None, temporal_s=None)
                params = _solve_params(cli, "temporal", strengths)
                yield f"{actor}/{take}", targets, rest, basis, G, params, float(meta["rate"])
    finally:
        os.chdir(here)


def objective(X, targets, rest, basis, G, params, rate, valid) -> float:
    """The temporal objective summed over the chains of valid frames."""
    from bench_solve import _Stretch

    from lsfcorpus.synthesis.solve import temporal_chains

    total = 0.0
    for a, e in zip(*temporal_chains(valid, rate, params.temporal_gap_s), strict=True):
        # Invalid frames inside a chain (NaN in the output) count as 0 there, on both sides.
        fun = _Stretch(targets[a:e], rest, basis, G, params, rate)
        total += fun(np.nan_to_num(X[a:e]).reshape(-1))[0]
    return float(total)


def cmd_run(args: argparse.Namespace) -> int:
    from lsfcorpus.synthesis.solve import solve_frames

    takes = []
    if args.bench:
        takes.append(bench_take(args.frames))
    if args.demo:
        takes += list(demo_takes(Path(args.demo).resolve(), args.takes.split(",")))
    out = {}
    for name, targets, rest, basis, G, params, rate in takes:
        solve_frames(targets[:64], rest, basis, G, params, rate=rate)  # JIT / cache warm-up
        sparse = solve_frames(targets, rest, basis, G, replace(params, mode="sparse"), rate=rate)
        best, res = np.inf, None
        for _ in range(args.repeats):
            c0 = time.process_time()
            res = solve_frames(targets, rest, basis, G, params, rate=rate)
            best = min(best, time.process_time() - c0)
        v = res.valid
        admm = float((res.iterations[v] - sparse.iterations[v]).mean())
        J = objective(res.X, targets, rest, basis, G, params, rate, v)
        out[f"{name}|X"] = res.X
        out[f"{name}|stats"] = np.array([best, admm, J, len(targets)])
        print(f"{name}: {len(targets)} frames, {best:.3f} CPU-s ({len(targets) / best:,.0f} "
              f"f/CPU-s), ADMM iterations {admm:.0f}, J {J:.10g}", flush=True)
    np.savez(args.out, **out)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    old, new = np.load(args.old), np.load(args.new)
    bad = False
    for key in old.files:
        if not key.endswith("|X") or key not in new.files:
            continue
        name = key[:-2]
        Xo, Xn = old[key], new[key]
        so, sn = old[f"{name}|stats"], new[f"{name}|stats"]
        dx = float(np.nanmax(np.abs(Xo - Xn)))
        dj = float(sn[2] - so[2])
        ok = dx <= args.atol and dj <= args.jtol * abs(so[2])
        bad |= not ok
        print(f"{'ok  ' if ok else 'FAIL'} {name}: max|dX| {dx:.2e}, J new - old {dj:+.3e} "
              f"(J old {so[2]:.10g}); ADMM iterations {so[1]:.0f} -> {sn[1]:.0f}; CPU-s "
              f"{so[0]:.3f} -> {sn[0]:.3f} ({so[3] / so[0]:,.0f} -> {sn[3] / sn[0]:,.0f} f/CPU-s)")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="solve the takes with the code on PYTHONPATH")
    r.add_argument("--bench", action="store_true", help="bench_solve's take")
    r.add_argument("--frames", type=int, default=30_000, help="frames of the bench take")
    r.add_argument("--demo", default=None, help="a built demo study (bench_workflow --keep)")
    r.add_argument("--takes", default="IE_joy,SE_anger", help="demo takes, comma-separated")
    r.add_argument("--repeats", type=int, default=2, help="solves per take (best CPU time)")
    r.add_argument("--out", required=True, help="results .npz")
    c = sub.add_parser("compare", help="compare two run results")
    c.add_argument("old")
    c.add_argument("new")
    c.add_argument("--atol", type=float, default=1e-3, help="largest coefficient change")
    c.add_argument("--jtol", type=float, default=0.0, help="largest relative objective rise")
    args = ap.parse_args(argv)
    return cmd_run(args) if args.cmd == "run" else cmd_compare(args)


if __name__ == "__main__":
    sys.exit(main())
