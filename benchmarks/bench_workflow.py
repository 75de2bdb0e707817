"""Time a full rebuild of the demo corpus with ``--cores 2``, stage by stage.

Usage: ``python benchmarks/bench_workflow.py [--cores 2] [--keep DIR]``

Writes the demo into a fresh temporary folder, runs the whole workflow there, and prints the
wall time of the run and, per rule, the number of jobs and the summed job seconds read from the
rules' ``benchmark:`` files. Target: the full demo rebuild in under 3 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 180.0


def main() -> int:
    """Run the benchmark and print its table; exit 1 when the target is missed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--keep", default=None, help="run in this folder and keep it")
    ap.add_argument(
        "snakemake_args",
        nargs="*",
        help="extra Snakemake arguments (after --), e.g. -- --scheduler greedy",
    )
    args = ap.parse_args()
    bin_dir = Path(sys.executable).parent
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lsfcorpus-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    shutil.copy(REPO / "config.yaml", work / "config.yaml")
    t0 = time.perf_counter()
    subprocess.run(
        [bin_dir / "lsfcorpus", "demo", "--config", "config.yaml"],
        cwd=work,
        check=True,
        capture_output=True,
    )
    t_demo = time.perf_counter() - t0
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            bin_dir / "snakemake",
            "--cores",
            str(args.cores),
            "--snakefile",
            REPO / "Snakefile",
            "--directory",
            work,
            "--quiet",
            *args.snakemake_args,
            "all",
        ],
        cwd=work,
        capture_output=True,
        text=True,
        env={"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(work)},
    )
    t_run = time.perf_counter() - t0
    if proc.returncode:
        print(proc.stderr[-4000:], file=sys.stderr)
        return 2
    jobs: dict[str, list[float]] = defaultdict(list)
    for tsv in (work / "logs" / "benchmarks").rglob("*.tsv"):
        rule = tsv.relative_to(work / "logs" / "benchmarks").parts[0].removesuffix(".tsv")
        with open(tsv) as fh:
            row = next(csv.DictReader(fh, delimiter="\t"))
        jobs[rule].append(float(row["s"]))
    print(f"demo generation: {t_demo:6.1f} s")
    print(f"{'rule':<16}{'jobs':>6}{'sum s':>9}{'max s':>8}")
    for rule, secs in sorted(jobs.items(), key=lambda kv: -sum(kv[1])):
        print(f"{rule:<16}{len(secs):>6}{sum(secs):>9.1f}{max(secs):>8.2f}")
    n_jobs = sum(map(len, jobs.values()))
    print(f"full rebuild with --cores {args.cores}: {t_run:.1f} s wall, {n_jobs} timed jobs")
    ok = t_run < TARGET_S
    print(
        f"{'PASS' if ok else 'FAIL'}: full demo rebuild {t_run:.1f} s (target < {TARGET_S:.0f} s)"
    )
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
