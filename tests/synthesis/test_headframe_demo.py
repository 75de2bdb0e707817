"""Issue 10 target: the demo with its head markers removed, written as TRC, gives a median
marker residual within 1.5x of the same study with its head markers (library level, one
actor; ``benchmarks/bench_headframe.py`` prints the same numbers)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from lsfcorpus.demo.captures import generate_demo

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_headframe.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_headframe", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_demo_without_head_markers_as_trc_matches_the_study_with_them(tmp_path):
    generate_demo(tmp_path / "demo", seed=11, n_actors=1, emotions=("joy", "anger"),
                  duration_scale=0.15, progress=False)
    (row,) = _bench().measure(tmp_path / "demo", tmp_path)
    head, shared, per_take = (row[k]["median_mm"] for k in ("head", "no_head",
                                                            "no_head_per_take"))
    print(f"median marker residual: head markers {head:.3f} mm, no head markers (one head "
          f"frame per actor) {shared:.3f} mm, one per take {per_take:.3f} mm")
    assert not any(lab.startswith("head") for lab in row["no_head"]["rigid"])
    assert shared <= 1.5 * head  # measured 0.93 vs 1.23 mm (solve mode 'both')
    # Before: each take its own rigid set and reference, the takes in different frames.
    assert per_take > 3 * shared  # measured 10.7 mm
