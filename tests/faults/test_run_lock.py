"""Two runs on one study folder (issue 13 §7): the second refuses at once and names the
first (pid, host, start time); a SIGKILLed run leaves nothing blocking."""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest
from faultkit import kill_group, snakemake, start_snakemake, wait_for
from test_kill import _running

from lsfcorpus.errors import InputError
from lsfcorpus.io import runlock
from lsfcorpus.io.runlock import LOCK_NAME, acquire_run_lock, release_run_lock, run_lock_holder

HOLD = ("import sys, time\n"
        "from lsfcorpus.io.runlock import acquire_run_lock\n"
        "acquire_run_lock(sys.argv[1], ['snakemake', '--cores', '2'])\n"
        "print('held', flush=True)\n"
        "time.sleep(600)\n")


def _holder(folder):
    """A child process that holds the run lock of ``folder`` (started, lock taken)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_second_run_is_refused_and_names_the_first(tmp_path):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(InputError) as exc:
            acquire_run_lock(tmp_path)
        text = str(exc.value)
        holder = run_lock_holder(tmp_path)
        assert f"pid {proc.pid} on {socket.gethostname()}, started {holder['started']}" in text
        assert "snakemake --cores 2" in text and str(tmp_path) in text and "\n" not in text
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


def test_a_sigkilled_run_does_not_block(tmp_path):
    proc = _holder(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    assert run_lock_holder(tmp_path)["pid"] == proc.pid  # the file still names it
    path = acquire_run_lock(tmp_path)
    try:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    finally:
        release_run_lock(tmp_path)
    assert path.read_text() == "" and run_lock_holder(tmp_path) is None
    acquire_run_lock(tmp_path)  # released: taken again
    release_run_lock(tmp_path)


def test_without_flock_a_dead_holder_is_stale_and_a_live_one_refuses(tmp_path, monkeypatch):
    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "no locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    lock = tmp_path / LOCK_NAME
    lock.parent.mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    lock.write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname(),
                                "started": "earlier", "command": "snakemake"}))
    acquire_run_lock(tmp_path)
    assert run_lock_holder(tmp_path)["pid"] == os.getpid()
    release_run_lock(tmp_path)
    assert not lock.exists()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        lock.write_text(json.dumps({"pid": live.pid, "host": socket.gethostname(),
                                    "started": "now", "command": "snakemake",
                                    "start_ticks": runlock._start_ticks(live.pid)}))
        with pytest.raises(InputError, match=f"pid {live.pid} on "):
            acquire_run_lock(tmp_path)
    finally:
        live.kill()
        live.wait()


@pytest.mark.slow
def test_a_clean_build_gives_the_same_corpus_and_a_second_run_beside_it_stops_at_once(
        study, tmp_path):
    """Two checks share one clean build of the study's inputs (a build is the largest cost of
    a test run): the same inputs and config give the same corpus, every output byte for
    byte; and a second run on the same folder, started while the first solves, stops at
    once naming the first, which completes undisturbed (issue 13 §7). The first run holds
    the lock from the moment it reads the Snakefile, so the second stops before it builds
    its job graph: it never sees the first run's half-written, write-protected outputs
    (which once made it stop with Snakemake's ProtectedOutputException instead)."""
    work = tmp_path / "again"
    shutil.copytree(study / "demo", work / "demo")
    shutil.copy(study / "my.yaml", work / "my.yaml")
    first = start_snakemake(work)
    try:
        # A hang guard only: the synthesis jobs start once the study is checked (a few
        # seconds on a quiet machine, 5-10x that on a busy one).
        assert wait_for(lambda: _running(first, "batch"), timeout=900, interval=0.01), (
            (work / "run.log").read_text()[-3000:])
        t0 = time.monotonic()
        second = snakemake(work)
        took = time.monotonic() - t0
        assert first.poll() is None, "the first run ended before the second started"
        assert second.returncode != 0
        lines = [ln for ln in second.stderr.splitlines() if "lsfcorpus workflow: error:" in ln]
        assert len(lines) == 1, second.stderr[-3000:]
        assert f"another workflow run is using it (pid {first.pid} on " in lines[0]
        assert "Traceback" not in second.stderr and "Exception" not in second.stderr
        assert "Building DAG" not in second.stderr  # refused before the job graph
        assert first.wait(timeout=1800) == 0, (work / "run.log").read_text()[-3000:]
    finally:
        if first.poll() is None:
            kill_group(first)
    print(f"second run refused after {took:.1f} s")
    a = json.loads((study / "results/corpus/MANIFEST.json").read_text())
    b = json.loads((work / "results/corpus/MANIFEST.json").read_text())
    assert a["corpus_version"] == b["corpus_version"]
    assert [e["sha256"] for e in a["outputs"]] == [e["sha256"] for e in b["outputs"]]
    assert not list((work / "results").rglob(".*.part-*"))
    assert run_lock_holder(work) is None  # released by onsuccess
