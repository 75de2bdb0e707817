"""``make fuzz``: run the fuzz suite and print the table of outcomes by kind of file.

Usage: ``python tests/fuzz/run_fuzz.py [--cases 5000] [--seed 1] [--jobs 1]``. Exit code 1
when any case crashed, hung, hard-crashed or was accepted though implausible; the first
cases of each such outcome are listed with the command that writes their file.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fuzzkit import OUTCOMES, run, table


def main() -> int:
    """Parse the options, run the cases, print the table and the failing cases."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1, help="child processes at once")
    ap.add_argument("--batch", type=int, default=200, help="cases per child process")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per case")
    ap.add_argument("--mem-mb", type=int, default=4096, help="RLIMIT_AS of a child, MiB")
    args = ap.parse_args()
    t0 = time.monotonic()
    results = run(args.cases, args.seed, batch=args.batch, timeout_s=args.timeout,
                  mem_mb=args.mem_mb, jobs=args.jobs, progress=sys.stderr.isatty())
    print(f"fuzz: {len(results):,} cases, seed {args.seed}, "
          f"{args.mem_mb} MiB and {args.timeout:g} s per case, {time.monotonic() - t0:.0f} s")
    print(table(results))
    bad = [r for r in results if r.outcome not in OUTCOMES[:2]]
    for outcome in OUTCOMES[2:]:
        for r in [r for r in bad if r.outcome == outcome][:10]:
            print(f"{outcome}: case {r.i} ({r.kind}, {r.mutation}): {r.detail}")
    if bad:
        print("reproduce a case: python -c 'import sys; sys.path.insert(0, \"tests/fuzz\"); "
              "import fuzzkit, pathlib; print(fuzzkit.reproduce(SEED, CASE, "
              "pathlib.Path(\"fuzz-case\")))'")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
