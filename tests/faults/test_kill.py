"""A run killed mid-stage (issue 6): SIGKILL to the whole process group of ``snakemake``
during the solve, during the corpus writing, and just after the frame dataset was renamed
into place. Nothing half-written is left where a later run would trust it, the plain
``snakemake --cores 2`` then completes, and the corpus has the version of an uninterrupted
build.

The workflow profile ``profiles/default`` (``rerun-incomplete``, ``nolock``) is what lets the
plain command resume: without it Snakemake stops on the killed run's lock and on the
"incomplete" outputs (checked below with ``--workflow-profile none``).
"""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import pytest
from faultkit import (
    changes,
    copy_study,
    group_commands,
    kill_group,
    snakemake,
    snapshot,
    start_snakemake,
    visible,
    wait_for,
)

from lsfcorpus.corpus.manifest import corpus_files, verify

pytestmark = pytest.mark.slow

SOLVE = "results/solve/actor02/SE_anger.parquet"
#: Removing a final output makes Snakemake rebuild what it needs (a missing intermediate
#: file alone is not rebuilt while the final outputs are up to date).
SOLVE_AND_AFTER = [SOLVE, "results/animation/actor02/SE_anger.glb",
                   "results/animation/actor02/SE_anger.arkit.csv"]
CORPUS_AND_AFTER = ["results/corpus/frames", "results/corpus/segments.parquet",
                    "results/corpus/MANIFEST.json"]


def _remove(work: Path, rels: list[str]) -> None:
    for rel in rels:
        p = work / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)


def _running(proc, command: str) -> bool:
    """A job running ``command`` is alive (rules call 'python -m lsfcorpus --threads N
    --usage-out F <command> …'; an actor's synthesis stages run in one 'batch')."""
    pattern = re.compile(rf"lsfcorpus (--threads \d+ )?(--usage-out \S+ )?{re.escape(command)} ")
    return any(pattern.search(cmd) for cmd in group_commands(proc.pid))


def _temporaries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob(".*.part-*"))


def _resume_and_check(work: Path, study: Path, corpus_version: str) -> str:
    """The plain command completes; same corpus version; nothing hidden or stale is left."""
    proc = snakemake(work)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "Using workflow specific profile" in proc.stderr
    man = json.loads((work / "results/corpus/MANIFEST.json").read_text())
    assert man["corpus_version"] == corpus_version
    assert verify(work / "results/corpus", root=work) == []
    assert not any(e["path"].split("/")[-1].startswith(".") for e in man["outputs"])
    assert not _temporaries(work / "results"), _temporaries(work / "results")
    before = snapshot(study / "results")
    after = snapshot(work / "results")
    changed, removed, added = changes(before, after)
    # Re-run jobs rewrote byte-identical files (the manifest records the git commit, which
    # moves if the repository gets a commit during the session).
    assert not removed and not added, (removed, added)
    # A re-run ELAN file links its media by absolute file:// URL (what ELAN expects), so in
    # this copy it names the copy's folder: the same file once that folder is named back.
    moved = {rel for rel in changed if rel.endswith(".eaf") and (work / "results" / rel)
             .read_text().replace(work.as_uri(), study.as_uri())
             == (study / "results" / rel).read_text()}
    changed -= moved
    if "corpus/MANIFEST.json" in changed:
        old = json.loads((study / "results/corpus/MANIFEST.json").read_text())

        def same(m: dict) -> dict:
            others = [e for e in m["other_outputs"] if e["path"].removeprefix("results/")
                      not in moved]
            # What the build cost (times of the jobs) differs from run to run.
            return {**m, "git_commit": None, "other_outputs": others, "build": None}

        assert same(man) == same(old)
        changed.discard("corpus/MANIFEST.json")
    assert not changed, changed
    return proc.stderr


def test_sigkill_during_the_solve(study, corpus_version, tmp_path):
    """Killed while the actor's synthesis job solves its takes: the stages it finished left
    complete files, the one it was in none or a hidden temporary; the job's other outputs
    were deleted by Snakemake before it started (out of date), never half-written."""
    work = copy_study(study, tmp_path / "study")
    _remove(work, SOLVE_AND_AFTER)  # this take's solve and what follows are still to do
    log = work / "logs/synthesis/actor02.log"
    log.unlink()  # the copy's log is the first build's: wait for the new job's
    before = snapshot(work / "results")
    proc = start_snakemake(work)
    try:
        assert wait_for(lambda: log.is_file() and "[solve]" in log.read_text(), timeout=300,
                        interval=0.01), (work / "run.log").read_text()[-3000:]
        during = _running(proc, "batch")
    finally:
        kill_group(proc)
    assert during, "the synthesis job ended before the kill"
    assert not group_commands(proc.pid)
    changed, removed, added = changes(before, snapshot(work / "results"))
    assert not changed, changed
    assert all(r.split("/")[1] == "actor02" for r in removed), removed  # the job's own
    for rel in added:  # rewritten before the kill: complete, as in the uninterrupted build
        if not Path(rel).name.startswith("."):
            assert (work / "results" / rel).read_bytes() == (study / "results" / rel
                                                              ).read_bytes(), rel
    _resume_and_check(work, study, corpus_version)


def _kill_corpus_when(work: Path, condition, attempts: int = 4) -> bool:
    """Start the workflow with the corpus to rebuild; SIGKILL it when ``condition()`` holds
    while the corpus stage runs. The race is retried when the stage finished first."""
    for _ in range(attempts):
        _remove(work, CORPUS_AND_AFTER)
        proc = start_snakemake(work)
        try:
            assert wait_for(lambda p=proc: _running(p, "corpus"), timeout=120, interval=0.005), (
                (work / "run.log").read_text()[-3000:])
            hit = wait_for(lambda p=proc: condition(p) or not _running(p, "corpus"), timeout=60,
                           interval=0.0005) and condition(proc)
        finally:
            kill_group(proc)
        if hit:
            return True
        time.sleep(0.05)
    return False


def test_sigkill_while_the_corpus_is_written(study, corpus_version, tmp_path):
    work = copy_study(study, tmp_path / "study")
    corpus = work / "results/corpus"
    assert _kill_corpus_when(work, lambda p: bool(_temporaries(corpus))), "never caught it"
    # A hidden temporary is left; the corpus itself is absent or complete, never partial.
    assert _temporaries(corpus)
    for rel in ("frames", "segments.parquet"):
        if (corpus / rel).exists():
            assert visible(snapshot(corpus / rel)) == visible(snapshot(study / "results/corpus"
                                                                       / rel))
    hashed = [p.relative_to(corpus).as_posix() for p in corpus_files(corpus)]
    assert not any(".part-" in h for h in hashed), hashed  # a temporary is never hashed
    _resume_and_check(work, study, corpus_version)


def test_sigkill_after_the_frames_are_in_place(study, corpus_version, tmp_path):
    """Killed between the frame dataset's rename and the end of the job: the frames are
    complete, but Snakemake marks the job's outputs incomplete. (Snakemake creates the empty
    ``frames`` folder before the job starts; the rename replaces it whole.)"""
    work = copy_study(study, tmp_path / "study")
    corpus = work / "results/corpus"
    # Still running when killed: Snakemake has not yet cleared the job's "incomplete" mark.
    assert _kill_corpus_when(
        work, lambda p: any((corpus / "frames").glob("*.parquet")) and _running(p, "corpus")
    ), "never caught it"
    frames = visible(snapshot(corpus / "frames"))
    assert frames == visible(snapshot(study / "results/corpus/frames"))
    plain = snakemake(work, "--workflow-profile", "none", "-n")
    text = plain.stdout + plain.stderr
    assert plain.returncode != 0
    assert "IncompleteFilesException" in text and "results/corpus/frames" in text, text[-2000:]
    _resume_and_check(work, study, corpus_version)
