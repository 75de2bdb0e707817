"""Quality gates through the workflow (issue 10 §5): a take over a limit stops the run before
the corpus with one line in the gate's log, or (``on_fail: flag``) reaches the corpus, the
manifest and the report flagged.

The demo solves to a median marker residual of about 1.2-1.4 mm, so a limit of 0.5 mm makes
every take fail: the same path a broken head frame or marker map takes, without having to
break one.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest
import yaml
from faultkit import changes, copy_study, error_lines, snakemake, snapshot

pytestmark = pytest.mark.slow


def _set_gates(work, **gates):
    cfg = yaml.safe_load((work / "my.yaml").read_text())
    cfg["quality_gates"] = gates
    (work / "my.yaml").write_text(yaml.safe_dump(cfg))


def test_gate_stops_the_run_before_the_corpus(study, tmp_path):
    work = copy_study(study, tmp_path / "stop")
    _set_gates(work, median_residual_mm=0.5)
    before = snapshot(work / "results")
    proc = snakemake(work, "--keep-going")
    assert proc.returncode != 0
    errors = error_lines(work)
    assert set(errors) == {"logs/quality/actor01.log", "logs/quality/actor02.log"}, errors
    for actor, line in ((a, errors[f"logs/quality/{a}.log"]) for a in ("actor01", "actor02")):
        assert len(line.splitlines()) == 1
        assert line.startswith("lsfcorpus gate: error: results/solve/") and "quality gate" in line
        assert f"{actor}/" in line and "median marker residual" in line
        assert "> 0.5 mm (quality_gates.median_residual_mm)" in line
        assert "likely cause: every take of this actor is off" in line
        assert "on_fail: flag" in line
        assert f"logs/quality/{actor}.log" in proc.stdout + proc.stderr  # snakemake names it
    changed, removed, added = changes(before, snapshot(work / "results"))
    # Only the gate job's outputs (out of date with the new limits: the gate tables, and the
    # mode comparison it also runs) are gone; no synthesis reran, the corpus is untouched.
    assert not changed and not added, (changed, added)
    assert {r.split("/")[0] for r in removed} == {"gates", "quality"}
    assert {"gates/actor01.csv", "gates/actor02.csv"} <= removed
    assert not any(r.startswith(("quality/synthesis", "quality/marker_res")) for r in removed)


def test_flag_mode_flags_the_takes_in_corpus_manifest_and_report(study, tmp_path):
    work = copy_study(study, tmp_path / "flag")
    _set_gates(work, median_residual_mm=0.5, on_fail="flag")
    snakemake(work, check=True)
    frames = pd.read_parquet(work / "results/corpus/frames", columns=["take", "quality_flag"])
    assert (frames["quality_flag"] == "median_residual_mm").all()
    man = json.loads((work / "results/corpus/MANIFEST.json").read_text())
    assert len(man["quality"]["flagged"]) == 8 and "actor01/IE_joy" in man["quality"]["flagged"]
    html = (work / "reports/evaluation.html").read_text()
    assert html.count('<tr class="fail">') == 8
    assert "8 of 8 takes failed the quality gates" in html
    assert "[gate] warning: flagged actor01/IE_joy" in (work / "logs/quality/actor01.log"
                                                         ).read_text()
    # The default limits pass the same study: no flag at all.
    frames = pd.read_parquet(study / "results/corpus/frames", columns=["quality_flag"])
    assert frames["quality_flag"].isna().all()
    assert json.loads((study / "results/corpus/MANIFEST.json").read_text())["quality"][
        "flagged"] == []
