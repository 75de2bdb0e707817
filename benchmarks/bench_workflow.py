"""Time a full rebuild of a demo study with ``--cores 2``, stage by stage.

Usage: ``python benchmarks/bench_workflow.py [--cores 2] [--actors N] [--duration-scale S]
[--rate HZ] [--keep DIR] [-- snakemake args]``

Writes a demo study (the repository's config.yaml with the demo's actors, take durations and
frame rate overridden) into a fresh temporary folder, runs the whole workflow there, and
prints the number of frames, the wall time of the run and, per rule, the number of jobs and
the summed job seconds read from the rules' ``benchmark:`` files, and the Python start-up
cost of one job (``python -m lsfcorpus --help``, median of 5) times the number of jobs.
Targets on 2 cores: the default demo (2 actors) under 3 minutes; 3 actors (about 150,000
frames at 200 Hz, issue 11 §8: ``--actors 3``) under 6 minutes.
"""

from __future__ import annotations

import argparse
import csv
import json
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


def target_s(n_frames: int) -> float:
    """Wall-time target: 3 min for the default demo (~100,000 frames), 6 min for 150,000."""
    return 180.0 if n_frames <= 110_000 else 360.0 * n_frames / 150_000


def startup_s(python: Path, repeat: int = 5) -> float:
    """Median wall time of one ``python -m lsfcorpus --help`` (a job's fixed start-up)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([python, "-m", "lsfcorpus", "--help"], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def count_frames(demo_dir: Path) -> int:
    """Frames of every take, from the demo's manifest."""
    manifest = json.loads((demo_dir / "demo_manifest.json").read_text())
    return int(sum(t["n_frames"] for t in manifest["takes"]))


def main() -> int:
    """Run the benchmark and print its table; exit 1 when the target is missed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--actors", type=int, default=None, help="demo actors (config: 2)")
    ap.add_argument("--duration-scale", type=float, default=None,
                    help="scale of every phase duration of the demo takes (config: 1)")
    ap.add_argument("--rate", type=float, default=None, help="capture frame rate, Hz (200)")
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
    config = yaml.safe_load((REPO / "config.yaml").read_text())
    demo = dict(config.get("demo") or {})
    for key, value in (("n_actors", args.actors), ("duration_scale", args.duration_scale),
                       ("rate_hz", args.rate)):
        if value is not None:
            demo[key] = value
    config["demo"] = demo
    (work / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    t0 = time.perf_counter()
    subprocess.run(
        [bin_dir / "lsfcorpus", "demo", "--config", "config.yaml"],
        cwd=work,
        check=True,
        capture_output=True,
    )
    t_demo = time.perf_counter() - t0
    n_frames = count_frames(work / demo.get("out", "demo"))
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
    start = startup_s(bin_dir / "python")
    print(f"demo: {demo or 'config.yaml defaults'}, {n_frames:,} frames; "
          f"generation {t_demo:.1f} s")
    print(f"{'rule':<16}{'jobs':>6}{'sum s':>9}{'max s':>8}")
    for rule, secs in sorted(jobs.items(), key=lambda kv: -sum(kv[1])):
        print(f"{rule:<16}{len(secs):>6}{sum(secs):>9.1f}{max(secs):>8.2f}")
    n_jobs = sum(map(len, jobs.values()))
    busy = sum(map(sum, jobs.values()))
    print(f"full rebuild with --cores {args.cores}: {t_run:.1f} s wall, {n_jobs} timed jobs, "
          f"{busy:.0f} job-seconds")
    print(f"python start-up per job: {start:.2f} s x {n_jobs} jobs = {start * n_jobs:.0f} "
          f"job-seconds ({100 * start * n_jobs / max(busy, 1e-9):.0f} % of the job-seconds)")
    limit = target_s(n_frames)
    ok = t_run < limit
    print(f"{'PASS' if ok else 'FAIL'}: rebuild of {n_frames:,} frames {t_run:.1f} s "
          f"(target < {limit:.0f} s)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
