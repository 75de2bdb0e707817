"""``lsfcorpus batch`` runs stage commands in one process and writes exactly what the separate
commands write; ``--usage-out`` records what a command cost (issue 27 §1, §2)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from lsfcorpus.cli.batch import SEPARATOR, split_commands
from lsfcorpus.io.usage import build_cost

LSF = [sys.executable, "-m", "lsfcorpus"]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> tuple[Path, Path]:
    """A short demo take and its marker map (the demo writer, 0.1 x durations)."""
    from lsfcorpus.demo.captures import generate_demo

    root = tmp_path_factory.mktemp("batch")
    generate_demo(root / "demo", seed=3, n_actors=2, duration_scale=0.1,
                  emotions=("joy", "anger"))
    return root / "demo/captures/actor01/IE_joy.c3d", root / "demo/marker_map.csv"


def _stabilise(capture: Path, mm: Path, out: Path) -> list[str]:
    return ["stabilise", str(capture), "--marker-map", str(mm), "--out", str(out)]


def _neutral(table: Path, out: Path) -> list[str]:
    return ["neutral", str(table), "--specs", "IE_joy:IE:", "--out", str(out)]


def test_split_commands_on_the_separator() -> None:
    assert split_commands(["a", "1", SEPARATOR, "b", SEPARATOR, SEPARATOR]) == [["a", "1"], ["b"]]
    assert split_commands([]) == []


def test_a_batch_writes_what_the_separate_commands_write(capture, tmp_path) -> None:
    take, mm = capture
    one, two = tmp_path / "one", tmp_path / "two"
    for d in (one, two):
        d.mkdir()
    for argv in (_stabilise(take, mm, one / "s.parquet"), _neutral(one / "s.parquet",
                                                                   one / "n.json")):
        subprocess.run([*LSF, *argv], check=True, capture_output=True)
    usage = tmp_path / "usage.json"
    run = subprocess.run([*LSF, "--usage-out", str(usage), "batch",
                          *_stabilise(take, mm, two / "s.parquet"), SEPARATOR,
                          *_neutral(two / "s.parquet", two / "n.json")],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert _digest(one / "s.parquet") == _digest(two / "s.parquet")
    assert (one / "n.json").read_text() == (two / "n.json").read_text()
    assert "[stabilise]" in run.stderr and "[neutral]" in run.stderr
    assert "[batch] 2 commands" in run.stderr
    rec = json.loads(usage.read_text())
    assert rec["command"] == "batch" and rec["exit_code"] == 0
    assert [s["stage"] for s in rec["stages"]] == ["stabilise", "neutral"]
    # The process's CPU includes its start-up and imports, so more than its stages'.
    assert rec["cpu_s"] > sum(s["cpu_s"] for s in rec["stages"]) > 0
    assert 0 < rec["wall_s"] < 600 and rec["ended"] > rec["started"]
    assert rec["max_rss_mb"] > 10


def test_a_failing_stage_stops_the_batch_with_its_own_error_and_exit_code(capture,
                                                                        tmp_path) -> None:
    take, mm = capture
    usage = tmp_path / "usage.json"
    run = subprocess.run([*LSF, "--usage-out", str(usage), "batch",
                          *_neutral(tmp_path / "missing.parquet", tmp_path / "n.json"),
                          SEPARATOR, *_stabilise(take, mm, tmp_path / "s.parquet")],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert "lsfcorpus neutral: error:" in run.stderr and "missing.parquet" in run.stderr
    assert "stopped at command 1 of 2 (neutral), exit 2" in run.stderr
    assert not (tmp_path / "s.parquet").exists()  # nothing after the failure ran
    assert json.loads(usage.read_text())["exit_code"] == 2


def test_every_command_is_parsed_before_the_first_runs(capture, tmp_path) -> None:
    take, mm = capture
    run = subprocess.run([*LSF, "batch", *_stabilise(take, mm, tmp_path / "s.parquet"),
                          SEPARATOR, *_neutral(tmp_path / "s.parquet", tmp_path / "n.json"),
                          "--no-such-option"],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "--no-such-option" in run.stderr
    assert not (tmp_path / "s.parquet").exists()
    run = subprocess.run([*LSF, "batch", "batch", "x"], capture_output=True, text=True)
    assert run.returncode != 0 and "'batch' is not a stage command" in run.stderr
    run = subprocess.run([*LSF, "batch", "--threads", "2", "stabilise"], capture_output=True,
                         text=True)  # a global option after 'batch'
    assert run.returncode == 2 and "--threads" in run.stderr


def test_build_cost_sums_the_records_and_counts_the_busy_time(tmp_path) -> None:
    def record(name: str, start: float, end: float, cpu: float, stages=()) -> Path:
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps({"command": "batch" if stages else name, "started": start,
                                 "ended": end, "cpu_s": cpu, "wall_s": end - start,
                                 "started_utc": str(start), "ended_utc": str(end),
                                 "max_rss_mb": 100.0, "stages": list(stages)}))
        return p

    paths = [record("a", 0.0, 10.0, 9.0, [{"stage": "solve", "cpu_s": 6.0},
                                          {"stage": "export", "cpu_s": 2.0}]),
             record("b", 5.0, 12.0, 7.0),  # overlaps a: busy 0-12
             record("c", 100.0, 101.0, 1.0)]  # a later run: busy +1 s, not the 88 s gap
    cost = build_cost([*paths, tmp_path / "lost.json"], n_frames=17_000)
    assert (cost["n_jobs"], cost["n_unrecorded"]) == (3, 1)
    assert cost["cpu_s"] == 17.0 and cost["frames_per_cpu_s"] == 1000.0
    assert cost["busy_wall_s"] == 13.0 and cost["span_s"] == 101.0
    assert cost["per_stage"]["solve"] == {"runs": 1, "cpu_s": 6.0}
    assert cost["per_stage"]["b"] == {"runs": 1, "cpu_s": 7.0}
    assert next(iter(cost["per_stage"])) == "b"  # the largest first
