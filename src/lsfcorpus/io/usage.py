"""What a command cost: wall and CPU seconds and peak memory of its process (issue 27 §1).

``lsfcorpus --usage-out FILE <stage> ...`` writes one record per process (the workflow
passes ``logs/usage/<job>.json`` to every job); ``batch`` adds one entry per stage it ran.
The manifest sums the records of the jobs that built the corpus (:func:`build_cost`), so
a corpus says what it cost, and ``benchmarks/bench_workflow.py`` prints the same sums.

CPU seconds are user + system time of the process and of the children it waited for
(``resource.getrusage``), counted from the process start: the interpreter's start-up and
imports are part of a job's cost. Wall seconds run from the process start too.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import socket
import time
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

__all__ = ["Usage", "build_cost", "cpu_seconds", "read_usage"]

USAGE_FORMAT = 1


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its waited-for children so far."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _process_start() -> float:
    """The epoch time this process started (psutil, a Snakemake dependency; else now)."""
    try:
        import psutil

        return float(psutil.Process(os.getpid()).create_time())
    except Exception:  # no psutil, or no /proc: the time from here on
        return time.time()


def _iso(epoch: float) -> str:
    return datetime.fromtimestamp(epoch, UTC).isoformat(timespec="milliseconds")


class Usage:
    """The cost of one command's process, written by :meth:`write` when it ends.

    Parameters
    ----------
    command : str
        The command (``stabilise``, ``batch``, ...).
    """

    def __init__(self, command: str) -> None:
        self.command = command
        self.started = _process_start()
        self.stages: list[dict[str, Any]] = []

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time one stage of a batch: its wall and CPU seconds go into the record."""
        w0, c0 = time.time(), cpu_seconds()
        try:
            yield
        finally:
            self.stages.append({"stage": name, "wall_s": round(time.time() - w0, 4),
                                "cpu_s": round(cpu_seconds() - c0, 4)})

    def record(self, exit_code: int) -> dict[str, Any]:
        """The record as :meth:`write` stores it."""
        own = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        ended = time.time()
        # ru_maxrss is in kilobytes on Linux (bytes on macOS).
        scale = 1024.0 if os.uname().sysname != "Darwin" else 1.0
        return {
            "format": USAGE_FORMAT,
            "command": self.command,
            "started_utc": _iso(self.started),
            "ended_utc": _iso(ended),
            "started": self.started,
            "ended": ended,
            "wall_s": round(ended - self.started, 4),
            "cpu_s": round(own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime, 4),
            "user_s": round(own.ru_utime + kids.ru_utime, 4),
            "sys_s": round(own.ru_stime + kids.ru_stime, 4),
            "children_cpu_s": round(kids.ru_utime + kids.ru_stime, 4),
            "max_rss_mb": round(max(own.ru_maxrss, kids.ru_maxrss) * scale / 2**20, 1),
            "exit_code": int(exit_code),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "stages": self.stages,
        }

    def write(self, path: str | Path, exit_code: int) -> None:
        """Write the record to ``path`` (JSON, atomically; its folder is created). A record
        that cannot be written is a warning on stderr, never the command's failure."""
        from lsfcorpus.io.atomic import atomic_write_text

        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(self.record(exit_code), indent=1))
        except OSError as exc:
            import sys

            print(f"lsfcorpus: warning: usage record {path} not written ({exc})",
                  file=sys.stderr)


def read_usage(paths: Iterable[str | Path]) -> tuple[list[dict[str, Any]], list[str]]:
    """(records, missing): the usage records of ``paths`` that exist and parse, and the
    paths that do not (jobs built before records existed, or whose record was lost)."""
    records, missing = [], []
    for p in paths:
        try:
            doc = json.loads(Path(p).read_text())
            float(doc["cpu_s"]), float(doc["started"]), float(doc["ended"])
        except (OSError, ValueError, KeyError, TypeError):
            missing.append(str(p))
            continue
        doc["path"] = str(p)
        records.append(doc)
    return records, missing


def _busy_seconds(intervals: list[tuple[float, float]]) -> float:
    """Seconds during which at least one of the (start, end) intervals ran."""
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def build_cost(paths: Iterable[str | Path], n_frames: int | None = None) -> dict[str, Any]:
    """What the jobs of ``paths`` cost together: their number, CPU seconds, the wall seconds
    during which at least one of them ran (``busy_wall_s``: a rebuild that reused earlier
    jobs does not count the time between runs), the span from the first start to the last
    end, and frames per CPU-second when ``n_frames`` is given; per command, jobs and CPU.

    Examples
    --------
    >>> build_cost([])["n_jobs"]
    0
    """
    records, missing = read_usage(paths)
    cpu = sum(float(r["cpu_s"]) for r in records)
    spans = [(float(r["started"]), float(r["ended"])) for r in records]
    per: dict[str, dict[str, float]] = {}
    for r in records:
        names = [s["stage"] for s in r.get("stages") or []] or [r["command"]]
        costs = [float(s["cpu_s"]) for s in r.get("stages") or []] or [float(r["cpu_s"])]
        for name, c in zip(names, costs, strict=True):
            entry = per.setdefault(name, {"runs": 0, "cpu_s": 0.0})
            entry["runs"] += 1
            entry["cpu_s"] = round(entry["cpu_s"] + c, 3)
    out: dict[str, Any] = {
        "n_jobs": len(records),
        "n_unrecorded": len(missing),
        "cpu_s": round(cpu, 3),
        "busy_wall_s": round(_busy_seconds(spans), 3),
        "span_s": round(max(b for _, b in spans) - min(a for a, _ in spans), 3) if spans else 0.0,
        "max_rss_mb": max((float(r.get("max_rss_mb") or 0) for r in records), default=0.0),
        "first_start_utc": min((r["started_utc"] for r in records), default=None),
        "last_end_utc": max((r["ended_utc"] for r in records), default=None),
        "per_stage": dict(sorted(per.items(), key=lambda kv: -kv[1]["cpu_s"])),
    }
    if n_frames is not None:
        out["n_frames"] = int(n_frames)
        out["frames_per_cpu_s"] = round(n_frames / cpu, 1) if cpu > 0 else None
    return out
