"""Bad input through the Snakemake workflow (issue 6): marker files, marker maps, rig, units,
EAF and config, planted in a copy of a built study.

The study check (the workflow's first step) names a bad capture, marker map or EAF before any
job runs and stops a plain run; with ``--keep-going`` it only lists them, and each bad file
fails in the first rule that reads it, as below.

Most cases come in as new actors (what a user does when a new messy capture arrives): one
``snakemake --keep-going`` run over all of them, each failing at the first stage that reads
its bad file. There nothing already in ``results/`` may change at all. A replaced capture and
a broken rig are run as the plain ``snakemake --cores 2`` a user types: Snakemake deletes the
outputs of a job it re-runs before the job starts (they are out of date), so there exactly the
outputs of the failed jobs may be gone, and nothing else may change.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from faultkit import (
    CAPTURES,
    EAF_CASES,
    MARKER_FILE_CASES,
    assert_names,
    break_rig,
    changes,
    copy_study,
    error_lines,
    failed_jobs,
    failed_outputs,
    snakemake,
    snapshot,
    write_bad_eaf,
    write_bad_marker_file,
    write_bad_marker_map,
    write_scaled_take,
)

pytestmark = pytest.mark.slow


def _plant(work: Path) -> dict[str, dict]:
    """Plant every case as a new actor (or a take of one); return case -> expectations."""
    caps = work / CAPTURES
    good = caps / "actor01" / "SE_joy.c3d"
    good_eaf = caps / "actor01" / "SE_joy.eaf"
    cases: dict[str, dict] = {}
    for kind, (field, text) in MARKER_FILE_CASES.items():
        # One actor per bad file: the head-frame stage of the actor's synthesis job reads
        # all its captures and stops at the first bad one, naming it.
        actor = f"badfile_{kind}"
        bad = write_bad_marker_file(kind, good, caps / actor)
        rel = bad.relative_to(work).as_posix()
        cases[f"marker_file-{kind}"] = {
            "actor": actor, "log": f"logs/synthesis/{actor}.log",
            "target": f"results/stabilise/{actor}/{bad.stem}.parquet",
            "path": rel, "field": field, "text": text,
        }
    for kind in ("absent", "duplicate", "vertex_range"):
        actor = f"mm_{kind}"
        (caps / actor).mkdir()
        shutil.copy2(good, caps / actor / "SE_joy.c3d")
        mmap = caps / actor / "marker_map.csv"
        field, text = write_bad_marker_map(kind, work / "demo/marker_map.csv", mmap)
        target = (f"results/rig/{actor}/thinshell.npz" if kind == "vertex_range"
                  else f"results/stabilise/{actor}/SE_joy.parquet")
        cases[f"marker_map-{kind}"] = {
            "actor": actor, "target": target, "path": mmap.relative_to(work).as_posix(),
            "field": field, "text": text,
        }
    for name, factor in (("big", 10.0), ("small", 0.1)):
        actor = f"units_{name}"
        write_scaled_take(good, caps / actor / "SE_joy.c3d", factor, centred=True)
        shutil.copy2(good_eaf, caps / actor / "SE_joy.eaf")
        cases[f"units-{name}"] = {
            "actor": actor, "target": f"results/retarget/{actor}/SE_joy.parquet",
            "path": f"{CAPTURES}/{actor}/SE_joy.c3d", "field": "units",
            "text": f"about 10x too {'large' if factor > 1 else 'small'}",
        }
    for kind in EAF_CASES:
        actor = f"eaf_{kind}"
        (caps / actor).mkdir()
        shutil.copy2(good, caps / actor / "SE_joy.c3d")
        field, text = write_bad_eaf(kind, good_eaf, caps / actor / "SE_joy.eaf")
        # The quality stage is the first to read a take's annotation (its neutral frames);
        # a target past it (annotate) would also train one leave-one-actor-out model set per
        # new actor (ten sets for this batch, 2/3 of its jobs) that never read the bad file.
        cases[f"eaf-{kind}"] = {
            "actor": actor, "target": f"results/quality/{actor}/SE_joy.csv",
            "path": f"{CAPTURES}/{actor}/SE_joy.eaf", "field": field, "text": text,
        }
    return cases


@pytest.fixture(scope="module")
def batch(study, tmp_path_factory):
    """Every new-actor case in one copy of the study and one ``--keep-going`` run."""
    work = copy_study(study, tmp_path_factory.mktemp("batch") / "study")
    before = snapshot(work / "results")
    cases = _plant(work)
    proc = snakemake(work, "--keep-going", *sorted({c["target"] for c in cases.values()}))
    return {"work": work, "cases": cases, "proc": proc, "before": before,
            "after": snapshot(work / "results"), "errors": error_lines(work)}


def test_batch_fails_and_changes_nothing_in_results(batch):
    proc = batch["proc"]
    assert proc.returncode != 0
    assert "Error in rule" in proc.stderr + proc.stdout
    changed, removed, added = changes(batch["before"], batch["after"])
    # The pooled set's temperature is the geometric mean of every leave-one-actor-out set's:
    # the new actors' sets (complete, their SE takes annotated) legitimately move it.
    changed.discard("models/pooled/calibration.json")
    assert not changed and not removed, (changed, removed)
    new_actors = {c["actor"] for c in batch["cases"].values()}
    for rel in added:  # only complete outputs of the new actors' stages that succeeded
        assert not any(part.startswith(".") for part in rel.split("/")), rel
        assert any(f"/{a}/" in f"/{rel}" or f"/loao-{a}/" in f"/{rel}"  # its model set
                   or rel.endswith((f"/{a}.json", f"/{a}.npz")) for a in new_actors), rel
    for case in batch["cases"].values():
        assert case["target"].removeprefix("results/") not in added, case


CASES = [
    *(f"marker_file-{k}" for k in sorted(MARKER_FILE_CASES)),
    *(f"marker_map-{k}" for k in ("absent", "duplicate", "vertex_range")),
    "units-big",
    "units-small",
    *(f"eaf-{k}" for k in EAF_CASES),
]


@pytest.mark.parametrize("case", CASES)
def test_case_message_in_its_rule_log(batch, case):
    c = batch["cases"][case]
    logs = {log: text for log, text in batch["errors"].items() if f"/{c['actor']}" in log}
    if "log" in c:
        logs = {k: v for k, v in logs.items() if k == c["log"]}
    assert len(logs) == 1, (case, logs)
    ((log, line),) = logs.items()
    assert_names(line, c["path"], c["field"], c["text"])
    assert log in batch["proc"].stdout + batch["proc"].stderr  # snakemake points at the log


def test_replaced_capture_plain_run(study, tmp_path):
    """A take's capture overwritten by a truncated copy, then the plain command: the study
    check stops the run before any job, with one line naming the file; nothing in results/
    changes (not even the outputs a re-run job would have had deleted)."""
    work = copy_study(study, tmp_path / "study")
    cap = work / CAPTURES / "actor01" / "IE_joy.c3d"
    bad = write_bad_marker_file("truncated", cap, tmp_path / "in")
    shutil.copy(bad, cap)  # a new mtime: the take must be re-read
    before = snapshot(work / "results")
    proc = snakemake(work)
    assert proc.returncode == 2
    assert snapshot(work / "results") == before
    assert not failed_outputs(proc.stderr + proc.stdout)  # no job ran
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("lsfcorpus ")]
    assert line.startswith("lsfcorpus check-study: error: ")
    assert_names(line, f"{CAPTURES}/actor01/IE_joy.c3d", "data", "truncated")
    assert f"[check-study] error: {CAPTURES}/actor01/IE_joy.c3d: data: truncated" in proc.stderr
    assert "Traceback" not in proc.stderr and "usage:" not in proc.stderr


@pytest.mark.parametrize("kind", ["vertex_count", "no_vertices", "name_clash"])
def test_broken_rig_plain_run(study, tmp_path, kind):
    work = copy_study(study, tmp_path / "study")
    path, field, text = break_rig(kind, work / "demo/rig")
    before = snapshot(work / "results")
    proc = snakemake(work)
    assert proc.returncode != 0
    changed, removed, added = changes(before, snapshot(work / "results"))
    failed = {p.removeprefix("results/") for p in failed_outputs(proc.stderr + proc.stdout)}
    assert failed and not changed and not added
    assert removed <= failed, (removed, failed)
    errors = error_lines(work)
    jobs = failed_jobs(proc.stderr + proc.stdout)
    assert len(errors) == len(jobs) and jobs, (errors, jobs)  # every failed job says why
    for line in errors.values():
        assert_names(line, path.relative_to(work).as_posix(), field, text)


@pytest.mark.parametrize(("edit", "expect"), [
    ({"segment": {"n_itr": 15}}, ["('n_itr' was unexpected)", "schema['properties']['segment']"]),
    ({"seed": "eleven"}, ["'eleven' is not of type 'integer'", "On instance['seed']"]),
])
def test_bad_config_through_snakemake(study, tmp_path, edit, expect):
    work = copy_study(study, tmp_path / "study")
    cfg = yaml.safe_load((work / "my.yaml").read_text())
    cfg.update(edit)
    (work / "my.yaml").write_text(yaml.safe_dump(cfg))
    before = snapshot(work / "results")
    proc = snakemake(work)
    assert proc.returncode != 0
    assert "Error validating config file" in proc.stderr
    for text in expect:
        assert text in proc.stderr, proc.stderr[-3000:]
    assert snapshot(work / "results") == before
