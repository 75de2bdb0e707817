"""Model sets named by ``models_from`` (lsfcorpus.io.modelset) and the plan and check of a
study labelled with them: found from a set, corpus or study folder; refused in one line when
missing, incomplete or for other emotions or another frame rate; no annotated take needed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

import studykit
from lsfcorpus.config import load_config
from lsfcorpus.errors import InputError
from lsfcorpus.io.modelset import (
    MODEL_FILES,
    check_model_source,
    model_set_dir,
    read_model_source,
)
from lsfcorpus.io.study import check_study, plan_study

CAPS = "demo/captures"
DEFINITION = {"normalise": "range", "range_quantile": 90.0, "range_floor": 0.07, "smooth_s": 0.02}


def _model_set(study: Path, classes=("joy", "neutral_joy", "anger", "neutral_anger"),
               rate: float | None = 200.0, skip: str | None = None) -> Path:
    """``study/results/models/pooled`` holding files whose metadata is a real set's (no
    arrays: the source is read from metadata alone)."""
    folder = study / "results/models/pooled"
    folder.mkdir(parents=True)
    meta = {"kind": "composite", "format": "lsfcorpus-model", "classes": list(classes),
            "scaler": {**DEFINITION, "standardise": True}}
    for name in MODEL_FILES:
        if name == skip:
            continue
        if name.endswith(".npz"):
            np.savez(folder / name, __meta__=np.array(json.dumps(meta)))
        else:
            (folder / name).write_text('{"temperature": {"hmm": 1, "discriminative": 1}}')
    if rate is not None:
        (folder / "model_set.json").write_text(json.dumps({"rate_hz": rate}))
    (study / "results/corpus").mkdir(parents=True)
    return folder


@pytest.fixture(scope="module")
def demo_study(tmp_path_factory) -> Path:
    """The tiny demo study (2 actors, joy and anger, all annotated), not built."""
    return studykit.make_study(tmp_path_factory.mktemp("mf") / "base")


@pytest.fixture
def new_study(demo_study, tmp_path) -> Path:
    """A copy of the demo with no annotation at all, and a trained study beside it."""
    work = Path(shutil.copytree(demo_study, tmp_path / "new"))
    for p in (work / CAPS).glob("*/*.eaf"):
        p.unlink()
    _model_set(tmp_path / "trained")
    return work


def _config(study: Path, **changes) -> dict:
    cfg = yaml.safe_load((study / "my.yaml").read_text())
    (study / "my.yaml").write_text(yaml.safe_dump({**cfg, **changes}))
    return load_config(study / "my.yaml")


def test_a_set_corpus_or_study_folder_names_the_set(tmp_path):
    folder = _model_set(tmp_path / "a")
    for value in ("a/results/models/pooled", "a/results/corpus", "a"):
        assert model_set_dir(value, tmp_path) == folder, value
    assert model_set_dir("a/results", tmp_path) is None
    src = read_model_source("a/results/corpus", tmp_path)
    assert src.emotions == ("joy", "anger") and src.rate_hz == 200.0
    assert src.definition == DEFINITION
    assert src.normalisation_args() == "--normalise range --range-quantile 90.0 --range-floor 0.07"


@pytest.mark.parametrize(("value", "skip", "problem"), [
    ("b/results/models/pooled", None, "b/results/models/pooled does not exist"),
    ("a/results", None, "a/results holds no model set (no composite.npz in it"),
    ("a", "calibration.json", "the model set "),
])
def test_a_bad_models_from_is_one_error_on_the_key(tmp_path, value, skip, problem):
    _model_set(tmp_path / "a", skip=skip)
    with pytest.raises(InputError) as err:
        read_model_source(value, tmp_path, "my.yaml")
    line = str(err.value)
    assert line.startswith(f"my.yaml: models_from: {problem}"), line
    assert "\n" not in line and ". Fix: " in line
    if skip:
        assert "lacks ['calibration.json']" in line


def test_other_emotions_or_rate_than_the_models_are_refused(tmp_path):
    _model_set(tmp_path / "a")
    src = read_model_source("a", tmp_path)
    check_model_source(src, ["anger", "joy"], [200.0, 200.0])
    with pytest.raises(InputError, match=r"^my.yaml: emotions: .* label \['joy', 'anger'\]"):
        check_model_source(src, ["joy", "fear"], [200.0], "my.yaml")
    with pytest.raises(InputError, match=r"^my.yaml: models_from: .* at 200 Hz .* 100 Hz"):
        check_model_source(src, ["joy", "anger"], [200.0, 100.0], "my.yaml")


def test_a_study_without_annotations_is_labelled_and_unscored(new_study):
    config = _config(new_study, models_from="../trained/results/models/pooled")
    plan = plan_study(config, new_study)
    assert plan.annotate and not plan.scored and plan.model_sets == ("pooled",)
    assert Path(plan.models_from).resolve() == (new_study.parent / "trained/results/models/"
                                                "pooled").resolve()
    assert "no annotated SE take: the labels are unscored" in plan.reason
    lines = check_study(config, new_study / "my.yaml", new_study).summary()
    assert any(ln.startswith("annotation: on (labelled with the models of models_from")
               for ln in lines)
    # Without models_from the same study is synthesis only; with it annotation is on.
    assert not plan_study(_config(new_study, models_from=None), new_study).annotate


def test_an_annotated_se_take_is_scored_and_an_actor_without_ie_take_noted(new_study,
                                                                           demo_study):
    shutil.copy(demo_study / CAPS / "actor01/SE_joy.eaf", new_study / CAPS / "actor01")
    for p in (new_study / CAPS / "actor02").glob("IE_*"):
        p.unlink()
    plan = plan_study(_config(new_study, models_from="../trained"), new_study)
    assert plan.scored and "1 annotated SE takes to score" in plan.reason
    (note,) = plan.notes
    assert note.startswith("actor02 has no IE take: its coefficients reach the models without")


def test_check_study_refuses_a_missing_models_from(new_study):
    config = _config(new_study, models_from="../elsewhere")
    with pytest.raises(InputError, match=r"my.yaml: models_from: \.\./elsewhere does not exist"):
        check_study(config, "my.yaml", new_study)
    with pytest.raises(InputError, match=r"my.yaml: emotions: the models of models_from"):
        check_study(_config(new_study, models_from="../trained", emotions=["joy", "fear"]),
                    "my.yaml", new_study)
