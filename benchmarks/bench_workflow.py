"""The judge of a whole build (issue 27 §1): a demo study from scratch, frames per CPU-second.

Usage: ``python benchmarks/bench_workflow.py [--cores 2] [--actors N] [--duration-scale S]
[--rate HZ] [--keep DIR] [--scaling A,B] [-- snakemake args]``

Writes a demo study (the repository's config.yaml with the demo's actors, take durations and
frame rate overridden) into a fresh temporary folder, runs the whole workflow there and
prints:

- the CPU seconds of compiling numba's solver kernels when the cache lacks them (before the
  build and not in its figures: ``make setup`` compiles them once per installation);
- frames, the wall time of the Snakemake run, and its CPU seconds: user + system time of
  Snakemake and of every job it ran (``getrusage(RUSAGE_CHILDREN)`` around the run), so
  nothing a job spawned is missed; **frames per CPU-second** of the whole build;
- per job kind (rule) and per stage (the stages a ``batch`` job ran), from the jobs' usage
  records (``lsfcorpus --usage-out``, ``logs/usage/``): jobs, CPU seconds, longest job;
- the start-up share: the CPU of one bare ``python -m lsfcorpus --help`` (median of 5) times
  the number of jobs, over the build's CPU seconds;
- the number of model sets trained (``results/models/*``; k-fold over actors, config
  ``evaluation.actor_folds``, keeps it at most 6 by default);
- PASS/FAIL against the targets: at least 1,000 frames per CPU-second, and a wall time of
  at most 90 s for the default demo (up to 110,000 frames) or 150 s for about 150,000
  frames (``--actors 3``), on 2 quiet cores (the wall figure depends on the machine's load,
  the CPU figure hardly does).

``--scaling A,B`` builds the demo with A and then B actors (same takes per actor) side by
side and prints the ratio of their CPU seconds: issue 27 asks that doubling the actors (3 to
6) at most doubles them. Exit code 1 when a target is missed, 2 when a build fails.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
FRAMES_PER_CPU_S = 1000.0


def wall_target_s(n_frames: int) -> float:
    """Wall-time target on 2 cores: 90 s for the default demo, 150 s for ~150,000 frames."""
    return 90.0 if n_frames <= 110_000 else 150.0 * max(1.0, n_frames / 150_000)


def children_cpu_s() -> float:
    """User + system seconds of every child process waited for so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def startup_cpu_s(python: Path, repeat: int = 5) -> float:
    """Median CPU seconds of one ``python -m lsfcorpus --help`` (a job's fixed start-up)."""
    costs = []
    for _ in range(repeat):
        c0 = children_cpu_s()
        subprocess.run([python, "-m", "lsfcorpus", "--help"], check=True, capture_output=True)
        costs.append(children_cpu_s() - c0)
    return statistics.median(costs)


def count_frames(demo_dir: Path) -> int:
    """Frames of every take, from the demo's manifest."""
    manifest = json.loads((demo_dir / "demo_manifest.json").read_text())
    return int(sum(t["n_frames"] for t in manifest["takes"]))


def usage_table(work: Path) -> tuple[dict[str, list[dict]], dict[str, list[float]]]:
    """The jobs' usage records by job kind (the first folder under logs/usage), and the CPU
    seconds of every stage the batch jobs ran, by stage."""
    jobs: dict[str, list[dict]] = defaultdict(list)
    stages: dict[str, list[float]] = defaultdict(list)
    root = work / "logs" / "usage"
    for path in sorted(root.rglob("*.json")):
        rec = json.loads(path.read_text())
        kind = path.relative_to(root).parts[0].removesuffix(".json")
        jobs[kind].append(rec)
        for st in rec.get("stages") or []:
            stages[st["stage"]].append(float(st["cpu_s"]))
    return jobs, stages


def job_env(bin_dir: Path, work: Path) -> dict[str, str]:
    """A clean environment for the build (no shell settings such as OPENBLAS_CORETYPE, which
    change BLAS kernels and hence bits), keeping PYTHONPATH so a worktree's code is the code
    the jobs run (the venv's editable install points at one checkout)."""
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(work)}
    if os.environ.get("PYTHONPATH"):
        env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    return env


def compile_kernels(bin_dir: Path, work: Path) -> float:
    """Fill numba's cache of the solver kernels, as ``make setup`` does, and return what it
    cost (CPU-s). Compiling is paid once per installation (35 CPU-s here), not per build: a
    build measured with a stale cache would count it in whichever job came first."""
    c0 = children_cpu_s()
    out = subprocess.run([bin_dir / "python", "-c", _COMPILE], cwd=work, check=True,
                         env=job_env(bin_dir, work), capture_output=True, text=True).stdout
    cost = children_cpu_s() - c0
    return cost if out.strip() == "compiled" else 0.0


#: Fills the cache; prints "compiled" when an index file was written (else it was fresh).
_COMPILE = """
from lsfcorpus.synthesis import jit
idx = [jit.index_file(k) for k in jit.KERNELS]
before = [p.stat().st_mtime_ns if p.exists() else None for p in idx]
jit.ensure_disk_cache()
after = [p.stat().st_mtime_ns if p.exists() else None for p in idx]
print("compiled" if before != after else "fresh")
"""


def build(args: argparse.Namespace, actors: int | None, keep: str | None) -> dict | None:
    """Generate and build one demo study; print its tables; return its figures (None when
    the build failed)."""
    bin_dir = Path(sys.executable).parent
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="lsfcorpus-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    config = yaml.safe_load((REPO / "config.yaml").read_text())
    demo = dict(config.get("demo") or {})
    for key, value in (("n_actors", actors), ("duration_scale", args.duration_scale),
                       ("rate_hz", args.rate)):
        if value is not None:
            demo[key] = value
    config["demo"] = demo
    (work / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    t0 = time.perf_counter()
    subprocess.run([bin_dir / "lsfcorpus", "demo", "--config", "config.yaml"], cwd=work,
                   check=True, capture_output=True)
    t_demo = time.perf_counter() - t0
    n_frames = count_frames(work / demo.get("out", "demo"))
    compiled = compile_kernels(bin_dir, work)
    cmd = [bin_dir / "snakemake", "--cores", str(args.cores), "--snakefile", REPO / "Snakefile",
           "--directory", work, "--quiet", *args.snakemake_args, "all"]
    c0, t0 = children_cpu_s(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True,
                          env=job_env(bin_dir, work))
    wall, cpu = time.perf_counter() - t0, children_cpu_s() - c0
    if proc.returncode:
        print(proc.stderr[-4000:], file=sys.stderr)
        return None
    jobs, stages = usage_table(work)
    n_jobs = sum(map(len, jobs.values()))
    job_cpu = sum(float(r["cpu_s"]) for recs in jobs.values() for r in recs)
    start = startup_cpu_s(bin_dir / "python")
    sets = sorted(p.name for p in (work / "results" / "models").glob("*") if p.is_dir())
    print(f"demo: {demo or 'config.yaml defaults'}: {n_frames:,} frames "
          f"({n_frames / float(demo.get('rate_hz', 200.0)) / 60:.1f} min of capture); "
          f"generation {t_demo:.1f} s (not counted)")
    print(f"numba kernels compiled before the build: {compiled:.1f} CPU-s (once per "
          "installation, as `make setup` does; not counted)" if compiled else
          "numba kernels: already in the cache")
    print(f"\n{'job kind':<16}{'jobs':>6}{'CPU s':>9}{'longest s':>11}")
    for kind, recs in sorted(jobs.items(), key=lambda kv: -sum(float(r['cpu_s']) for r in kv[1])):
        print(f"{kind:<16}{len(recs):>6}{sum(float(r['cpu_s']) for r in recs):>9.1f}"
              f"{max(float(r['wall_s']) for r in recs):>11.1f}")
    print(f"\n{'stage (in batch jobs)':<24}{'runs':>6}{'CPU s':>9}")
    for name, secs in sorted(stages.items(), key=lambda kv: -sum(kv[1])):
        print(f"{name:<24}{len(secs):>6}{sum(secs):>9.1f}")
    fps = n_frames / cpu if cpu > 0 else float("nan")
    print(f"\nbuild with --cores {args.cores}: {wall:.1f} s wall, {cpu:.1f} CPU-s "
          f"(jobs {job_cpu:.1f}, Snakemake and the rest {cpu - job_cpu:.1f}), {n_jobs} jobs, "
          f"{len(sets)} model sets ({', '.join(sets) or 'none'})")
    print(f"frames per CPU-second: {fps:,.0f}; capture seconds per wall second: "
          f"{n_frames / float(demo.get('rate_hz', 200.0)) / wall:.1f}")
    print(f"python start-up: {start:.2f} CPU-s x {n_jobs} jobs = {start * n_jobs:.1f} CPU-s "
          f"({100 * start * n_jobs / max(cpu, 1e-9):.0f} % of the build)")
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
    return {"frames": n_frames, "wall": wall, "cpu": cpu, "fps": fps, "jobs": n_jobs,
            "sets": len(sets)}


def main() -> int:
    """Run the benchmark and print its tables; exit 1 when a target is missed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--actors", type=int, default=None, help="demo actors (config: 2)")
    ap.add_argument("--duration-scale", type=float, default=None,
                    help="scale of every phase duration of the demo takes (config: 1)")
    ap.add_argument("--rate", type=float, default=None, help="capture frame rate, Hz (200)")
    ap.add_argument("--keep", default=None, help="run in this folder and keep it")
    ap.add_argument("--scaling", default=None, metavar="A,B",
                    help="build with A then B actors and compare their CPU seconds")
    ap.add_argument(
        "snakemake_args",
        nargs="*",
        help="extra Snakemake arguments (after --), e.g. -- --scheduler greedy",
    )
    args = ap.parse_args()
    if args.scaling:
        a, b = (int(x) for x in args.scaling.split(","))
        runs = []
        for n in (a, b):
            print(f"\n=== {n} actors ===")
            runs.append(build(args, n, f"{args.keep}-{n}" if args.keep else None))
        if None in runs:
            return 2
        ra, rb = runs
        ratio, frames = rb["cpu"] / ra["cpu"], rb["frames"] / ra["frames"]
        ok = ratio <= b / a
        print(f"\n{a} -> {b} actors: frames x{frames:.2f}, CPU-s {ra['cpu']:.0f} -> "
              f"{rb['cpu']:.0f} (x{ratio:.2f}), model sets {ra['sets']} -> {rb['sets']}")
        print(f"{'PASS' if ok else 'FAIL'}: x{b / a:.2g} the actors costs x{ratio:.2f} the CPU "
              f"seconds (target at most x{b / a:.2g})")
        return 0 if ok else 1
    r = build(args, args.actors, args.keep)
    if r is None:
        return 2
    limit = wall_target_s(r["frames"])
    ok_fps, ok_wall = r["fps"] >= FRAMES_PER_CPU_S, r["wall"] <= limit
    print(f"{'PASS' if ok_fps else 'FAIL'}: {r['fps']:,.0f} frames per CPU-second "
          f"(target >= {FRAMES_PER_CPU_S:,.0f})")
    print(f"{'PASS' if ok_wall else 'FAIL'}: {r['frames']:,} frames in {r['wall']:.1f} s wall "
          f"(target <= {limit:.0f} s on {args.cores} quiet cores)")
    return 0 if ok_fps and ok_wall else 1


if __name__ == "__main__":
    raise SystemExit(main())
