"""Synthesis-only studies through the workflow, and the study check as its first step.

A demo study with its .eaf files removed and a take named like no protocol take
(``singing_01``) builds to exit 0: coefficients, glTF/CSV, the frames Parquet with empty label
columns, the quality table, the gates and a report saying why annotation was skipped. Dry runs
show the check stopping on what cannot work, ``annotate.enabled: false``, and ``--keep-going``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

import studykit
from studykit import CAPTURES

pytestmark = pytest.mark.slow

LABEL_COLUMNS = ("label_auto", "label_confidence", "label_discriminative",
                 "confidence_discriminative", "label_manual")
REASON = "no IE take has a manual annotation (annotate.enabled: auto)"


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """The tiny demo study, not built (read only)."""
    return studykit.make_study(tmp_path_factory.mktemp("synth") / "demo")


def _copy(demo: Path, to: Path, **config) -> Path:
    work = Path(shutil.copytree(demo, to))
    if config:
        cfg = yaml.safe_load((work / "my.yaml").read_text())
        cfg.update(config)
        (work / "my.yaml").write_text(yaml.safe_dump(cfg))
    return work


@pytest.fixture(scope="module")
def built(demo, tmp_path_factory):
    """No annotations, and an 'any other take': built by the plain command. One actor (the
    synthesis-only path has nothing per pair of actors; a second one doubled the build)."""
    work = _copy(demo, tmp_path_factory.mktemp("synth") / "study")
    shutil.rmtree(work / CAPTURES / "actor02")
    for eaf in (work / CAPTURES).glob("*/*.eaf"):
        eaf.unlink()
    shutil.copy(work / CAPTURES / "actor01/IE_joy.c3d", work / CAPTURES / "actor01/singing_01.c3d")
    proc = studykit.snakemake(work, check=True)
    return work, proc


def test_synthesis_only_study_builds_the_corpus_without_labels(built):
    work, _ = built
    frames = pd.read_parquet(work / "results/corpus/frames")
    for col in LABEL_COLUMNS:
        assert col in frames.columns and frames[col].isna().all(), col
    takes = frames.groupby("take", observed=True)["take_type"].first().to_dict()
    assert takes == {"IE_anger": "IE", "IE_joy": "IE", "SE_anger": "SE", "SE_joy": "SE",
                     "singing_01": "other"}
    bs = [c for c in frames.columns if c.startswith("bs_")]
    assert np.isfinite(frames.loc[frames["valid"], bs].to_numpy()).all()
    for actor, take in frames[["actor", "take"]].drop_duplicates().itertuples(index=False):
        assert (work / f"results/animation/{actor}/{take}.glb").stat().st_size > 0
        assert (work / f"results/animation/{actor}/{take}.arkit.csv").is_file()
    quality = pd.read_csv(work / "results/quality/synthesis_quality.csv")
    assert "singing_01" in set(quality["take"])
    gates = pd.concat(pd.read_csv(p) for p in (work / "results/gates").glob("*.csv"))
    assert gates["passed"].all() and len(gates) == 5
    assert set(gates["actor"]) == {"actor01"}
    assert (gates["n_neutral_frames"] == 0).all()  # no neutral labels: that gate has no frames
    for stage in ("segment", "models", "annotate", "evaluation", "elan"):
        assert not (work / "results" / stage).exists(), stage
    man = json.loads((work / "results/corpus/MANIFEST.json").read_text())
    assert not any("metrics.json" in e["path"] for e in man["outputs"])


def test_synthesis_only_says_why_once(built):
    work, proc = built
    line = f"[check-study] annotation: skipped: {REASON}"
    assert proc.stderr.count(line) == 1, proc.stderr[-3000:]
    assert proc.stderr.count("[check-study] study ") == 1
    assert f"not labelled: annotation skipped: {REASON}" in (work / "logs/corpus.log").read_text()
    html = (work / "reports/evaluation.html").read_text()
    assert f"<b>Synthesis only</b>: annotation was skipped: {REASON}" in html
    evaluation = html.split('<section id="evaluation">')[1].split("</section>")[0]
    assert "Not annotated: annotation was skipped" in evaluation
    assert "Nothing to be done" in studykit.snakemake(work, "-n", check=True).stdout


def test_check_stops_a_dry_run_on_an_emotion_without_annotated_ie_take(demo, tmp_path):
    work = _copy(demo, tmp_path / "study")
    for eaf in (work / CAPTURES).glob("*/IE_anger.eaf"):
        eaf.unlink()
    proc = studykit.snakemake(work, "-n")
    assert proc.returncode == 2
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("lsfcorpus ")]
    assert line.startswith(f"lsfcorpus check-study: error: {CAPTURES}: emotion 'anger': no "
                           "annotated IE take to train its class models")
    assert "Fix: " in line and "Traceback" not in proc.stderr and "usage:" not in proc.stderr


def test_annotate_false_plans_no_annotation_job(demo, tmp_path):
    work = _copy(demo, tmp_path / "study", annotate={"enabled": False})
    proc = studykit.snakemake(work, "-n", "--quiet", "rules", check=True)
    plan = proc.stdout
    assert "synthesis_actor01" in plan and "corpus" in plan and "report" in plan
    for rule in ("segment_", "train_", "label_", "calibrate", "evaluate"):
        assert f"\n{rule}" not in plan, rule
    assert "[check-study] annotation: skipped: annotate.enabled is false" in proc.stderr


def test_keep_going_lists_a_bad_file_and_plans_the_rest(demo, tmp_path):
    work = _copy(demo, tmp_path / "study")
    eaf = work / CAPTURES / "actor02/SE_joy.eaf"
    eaf.write_text(eaf.read_text().replace('TIER_ID="emotion"', 'TIER_ID="emotions"'))
    stopped = studykit.snakemake(work, "-n")
    assert stopped.returncode == 2
    assert f"error: {CAPTURES}/actor02/SE_joy.eaf: tier 'emotion': no such tier" in stopped.stderr
    planned = studykit.snakemake(work, "-n", "--keep-going", check=True)
    assert f"[check-study] error: {CAPTURES}/actor02/SE_joy.eaf: tier 'emotion'" in \
        planned.stderr
    assert "results/annotate/pooled/actor02/SE_joy.parquet" in planned.stdout


def test_any_other_take_is_labelled_in_an_annotated_study(study, tmp_path):
    """The annotated path for a take of no protocol name: synthesised, labelled by the pooled
    models, given an ELAN file; not scored (no leave-one-actor-out set or evaluation built).
    It comes as a new session (actor folder) of the built study: only its own chain runs."""
    work = Path(shutil.copytree(study, tmp_path / "study", symlinks=True))  # mtimes kept
    (work / CAPTURES / "actor03").mkdir()
    shutil.copy(work / CAPTURES / "actor01/IE_joy.c3d", work / CAPTURES / "actor03/singing_01.c3d")
    models = sorted(p for p in (work / "results/models").rglob("*") if p.is_file())
    stamps = [p.stat().st_mtime_ns for p in models]
    proc = studykit.snakemake(work, "results/corpus/frames", "results/elan/actor03/singing_01.eaf",
                              check=True)
    assert [p.stat().st_mtime_ns for p in models] == stamps  # no model retrained
    assert "[check-study] annotation: on (annotate.enabled: auto;" in proc.stderr
    frames = pd.read_parquet(work / "results/corpus/frames", filters=[("take", "=", "singing_01")])
    assert len(frames) and set(frames["take_type"]) == {"other"}
    assert frames.loc[frames["valid"], "label_auto"].notna().mean() > 0.9
    assert set(frames["label_auto"].dropna()) <= {"joy", "anger", "neutral"}
    assert frames["label_manual"].isna().all()
    assert (work / "results/elan/actor03/singing_01.eaf").stat().st_size > 0
