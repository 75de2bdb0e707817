"""benchmarks/bench_solve.py runs end to end in a tiny configuration (the demo rig)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_solve.py"


def test_bench_solve_tiny():
    out = subprocess.run(
        [sys.executable, str(BENCH), "--rig", "demo", "--frames", "300", "--baseline-frames",
         "20", "--repeats", "1", "--baseline-repeats", "1"],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    assert "rig: built-in demo rig" in text
    verdicts = [ln for ln in text.splitlines() if ln.startswith(("PASS  ", "FAIL  "))]
    assert len(verdicts) == 10, text
    for line in verdicts:
        if "accuracy" in line:
            assert line.startswith("PASS"), text
    assert any("frames per CPU-second (temporal" in line for line in verdicts), text
    for row in ("sparse, take order", "sparse, frames shuffled", "paper, take order",
                "temporal, take order"):
        assert row in text
