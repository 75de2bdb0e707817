"""A fixed-seed slice of the fuzz suite (``make fuzz`` runs 5,000 cases): every kind of
user file, mutated, gives either a plausible result or a clean one-line error; and the
classification itself tells a hang, a hard crash, a memory blow-up and a traceback apart."""

from __future__ import annotations

import os
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fuzzkit

from lsfcorpus.io.markers import Markers

SLICE = 320  # 40 of each of the 8 kinds; about 30 s on 2 busy cores


def test_fixed_seed_slice_has_only_ok_and_clean_errors(tmp_path):
    results = fuzzkit.run(SLICE, seed=2016, batch=160, timeout_s=60, work=tmp_path)
    print(fuzzkit.table(results))
    assert [r.i for r in results] == list(range(SLICE))
    bad = [f"case {r.i} ({r.kind}, {r.mutation}): {r.outcome}: {r.detail}" for r in results
           if r.outcome not in ("ok", "clean error")]
    assert not bad, "\n".join(bad)
    counts = Counter((r.kind, r.outcome) for r in results)
    kinds = {r.kind for r in results}
    assert kinds >= set(fuzzkit.KINDS) - {"c3d-facial"}
    for kind in kinds:  # the mutations really break files, and not all of them
        assert counts[(kind, "ok")] > 0 and counts[(kind, "clean error")] > 0, kind


def test_cases_are_reproducible(tmp_path):
    kinds = fuzzkit.write_seeds(tmp_path / "seeds")
    a = fuzzkit.reproduce(5, 17, tmp_path, kinds).read_bytes()
    b = fuzzkit.reproduce(5, 17, tmp_path, kinds).read_bytes()
    assert a == b and a != (tmp_path / "seeds" / f"{kinds[17 % len(kinds)]}"
                                                  f"{fuzzkit.SUFFIX[kinds[17 % len(kinds)]]}"
                            ).read_bytes()


def _sleep(*_):
    time.sleep(30)


def _segfault(*_):
    os.kill(os.getpid(), signal.SIGSEGV)


@pytest.mark.parametrize(("case", "outcome"), [(_sleep, "hang"), (_segfault, "hard crash")])
def test_child_outcomes_hang_and_hard_crash(tmp_path, monkeypatch, case, outcome):
    monkeypatch.setattr(fuzzkit, "run_case", case)
    got, detail = fuzzkit._in_child("trc", tmp_path / "x.trc", None, 4096, timeout_s=1.0)
    assert got == outcome, detail


@pytest.mark.parametrize(("reader", "outcome", "detail"), [
    (lambda p: bytearray(8 << 30), "crash", "MemoryError"),
    (lambda p: {}["x"], "crash", "KeyError"),
    (lambda p: Markers(1e9 + __import__("numpy").zeros((3, 1, 3)), ("a",), 100.0),
     "implausible", "coordinate"),
    (lambda p: Markers(__import__("numpy").zeros((3, 1, 3)), ("a",), 2e9), "implausible",
     "rate"),
])
def test_case_outcomes_under_the_memory_limit(tmp_path, monkeypatch, reader, outcome, detail):
    monkeypatch.setattr(fuzzkit, "_reader", lambda kind: reader)
    got, why = fuzzkit._in_child("marker-csv", tmp_path / "x.csv", None, 2048, timeout_s=30)
    assert got == outcome and detail in why, why
