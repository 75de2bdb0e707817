"""Labelling a new study with models trained in another (config ``models_from``), end to end.

Study A is the session's tiny demo (tests/conftest.py), trained on its annotated IE takes.
Study B is a second demo drawn with another seed, cut to one actor (renamed) with one IE and
one SE take and no annotation at all: built with ``models_from`` naming A's pooled model set,
it trains nothing, labels its frames with A's models, and its report names A's model set and
A's corpus version and says the labels are unscored.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import yaml

import studykit
from studykit import BIN, CAPTURES, TINY

pytestmark = pytest.mark.slow

ACTOR = "actor09"  # B's one actor: not one of A's
KEEP = ("IE_joy", "SE_anger")


@pytest.fixture(scope="module")
def study_b(study, tmp_path_factory) -> Path:
    """Study B, not built: another seed, the smallest demo (one actor, two short takes, no
    annotation), models_from naming A's pooled models."""
    config = {**TINY, "seed": 23, "models_from": str(study / "results/models/pooled"),
              # A's chosen strengths and the smallest check of them: the strengths search
              # took 169 of B's 250 s (the takes' 0.15 x scale is kept: at 0.1 x the IE
              # take's holds are too short to segment a peak, measured).
              "solve": {"tikhonov": 0.1, "l1": 0.0, "temporal_s": 0.02, "cv_folds": 2,
                        "cv_frames": 50, "cv_temporal_frames": 50}}
    work = studykit.make_study(tmp_path_factory.mktemp("models_from") / "b", config)
    captures = work / CAPTURES
    shutil.rmtree(captures / "actor02")
    (captures / "actor01").rename(captures / ACTOR)
    (captures / ACTOR / "SE_anger.eaf").rename(work / "SE_anger.eaf")  # kept aside, unused
    for f in (captures / ACTOR).iterdir():
        if f.name.split(".")[0] not in KEEP or f.suffix == ".eaf":
            f.unlink()
    return work


def _copy(study_b: Path, to: Path, **config) -> Path:
    work = Path(shutil.copytree(study_b, to))
    cfg = yaml.safe_load((work / "my.yaml").read_text())
    (work / "my.yaml").write_text(yaml.safe_dump({**cfg, **config}))
    return work


@pytest.fixture(scope="module")
def labelled(study_b, tmp_path_factory):
    """Study B built with the plain workflow command."""
    work = _copy(study_b, tmp_path_factory.mktemp("models_from") / "built")
    return work, studykit.snakemake(work, check=True)


def test_new_study_is_labelled_with_the_other_studys_models(study, labelled):
    work, proc = labelled
    log = proc.stdout + proc.stderr
    assert not (work / "results/models").exists()
    for rule in ("train_pooled", "calibrate", "evaluate"):
        assert f"rule {rule}:" not in log and f"localrule {rule}:" not in log, rule
    assert f"rule label_{ACTOR}:" in log and f"rule segment_{ACTOR}:" in log
    frames = pd.read_parquet(work / "results/corpus/frames")
    assert set(frames["actor"].astype(str)) == {ACTOR}
    assert set(frames["take"].astype(str)) == set(KEEP)
    valid = frames["valid"].to_numpy()
    labels = frames.loc[valid, "label_auto"]
    assert labels.notna().all() and set(labels) <= {"joy", "anger", "neutral"}
    assert len(set(labels)) >= 2, set(labels)
    assert frames["label_manual"].isna().all()
    # A's models label B's new actor well above its majority class (the demo's ground truth;
    # measured 0.66 on both takes, neutral, the majority, is 0.50).
    truth = pd.concat([pd.read_parquet(work / CAPTURES / ACTOR / f"{t}.truth.parquet")
                       .assign(take=t) for t in KEEP])
    both = frames.astype({"take": str}).merge(truth[["take", "frame", "label"]],
                                              on=["take", "frame"])
    both = both[both["valid"]]
    assert len(both) == valid.sum()
    assert (both["label_auto"].astype(str) == both["label"].astype(str)).mean() > 0.6
    assert not (work / "reports/metrics.json").exists()
    # Where the labels came from: A's model set, tied to A's corpus version by A's manifest.
    a_version = json.loads((study / "results/corpus/MANIFEST.json").read_text())["corpus_version"]
    prov = json.loads((work / "results/annotate/models_from.json").read_text())
    assert prov["folder"] == str((study / "results/models/pooled").resolve())
    assert prov["trained_in"] == {**prov["trained_in"], "corpus_version": a_version,
                                  "verified": True}
    assert prov["model_set"]["actors"] == ["actor01", "actor02"]
    assert prov["model_set"]["rate_hz"] == 200.0
    html = (work / "reports/evaluation.html").read_text()
    assert "Labelled with models trained elsewhere" in html
    assert str((study / "results/models/pooled").resolve()) in html
    assert f"corpus version <b>{a_version}</b>" in html
    assert "<b>Labels unscored</b>" in html
    # B's manifest hashes the borrowed models among its inputs.
    man = json.loads((work / "results/corpus/MANIFEST.json").read_text())
    composite = next(f for f in prov["files"] if f["file"] == "composite.npz")
    assert composite["sha256"] in {e["sha256"] for e in man["inputs"]}
    # The actor normalisation came from B's own IE take, with the models' definition.
    norm = [ln for ln in (work / "logs/segment" / f"{ACTOR}.log").read_text().splitlines()
            if ln.startswith("[actor-norm]")]
    assert norm and not any("warning" in ln for ln in norm) and "neutral" in norm[0]
    assert "Nothing to be done" in studykit.snakemake(work, "-n", check=True).stdout


def _check_study(work: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "lsfcorpus"), "check-study", "my.yaml"], cwd=work,
                          capture_output=True, text=True, env=studykit.env(work), timeout=120)


@pytest.mark.parametrize(
    ("models_from", "problem"),
    [
        ("nowhere/results/models/pooled", "nowhere/results/models/pooled does not exist"),
        (CAPTURES, f"{CAPTURES} holds no model set (no composite.npz in it"),
    ],
)
def test_check_study_refuses_a_bad_models_from_in_one_line(study_b, tmp_path, models_from,
                                                           problem):
    work = _copy(study_b, tmp_path / "b", models_from=models_from)
    proc = _check_study(work)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith(f"lsfcorpus check-study: error: my.yaml: models_from: "
                                  f"{problem}"), proc.stderr
    assert "Fix: set models_from to a model set folder" in proc.stderr


def test_check_study_refuses_other_emotions_than_the_models(study_b, tmp_path):
    work = _copy(study_b, tmp_path / "b", emotions=["joy", "fear"])
    proc = _check_study(work)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("lsfcorpus check-study: error: my.yaml: emotions: the "
                                  "models of models_from"), proc.stderr
    assert "Fix: set emotions: [joy, anger]" in proc.stderr


def test_an_annotated_se_take_is_scored_and_nothing_trained(study, study_b, tmp_path):
    work = _copy(study_b, tmp_path / "b", models_from=str(study / "results/corpus"))
    ok = _check_study(work)
    assert ok.returncode == 0, ok.stderr
    assert "labelled with the models of models_from" in ok.stdout
    assert "no annotated SE take: the labels are unscored" in ok.stdout
    shutil.copy(work / "SE_anger.eaf", work / CAPTURES / ACTOR / "SE_anger.eaf")
    proc = studykit.snakemake(work, "-n", "--quiet", "rules", check=True)
    plan = proc.stdout
    assert "evaluate" in plan and f"label_{ACTOR}" in plan and "models_from" in plan
    for rule in ("train_", "calibrate"):
        assert f"\n{rule}" not in plan, rule
    assert "1 annotated SE takes to score" in proc.stderr
