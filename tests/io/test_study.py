"""The study check (lsfcorpus.io.study, 'lsfcorpus check-study', 'check-config' paths) on
demo studies: what it lists, what it decides, and the one-line errors on what cannot work."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

import studykit
from lsfcorpus.config import check_config_paths, load_config
from lsfcorpus.errors import InputError
from lsfcorpus.io.markers import (
    Markers,
    read_c3d,
    read_marker_header,
    read_markers,
    write_c3d,
    write_marker_csv,
    write_trc,
)
from lsfcorpus.io.study import check_study, plan_study

CAPS = "demo/captures"


@pytest.fixture(scope="module")
def demo_study(tmp_path_factory) -> Path:
    """The tiny demo study (2 actors, IE and SE takes of joy and anger, all annotated)."""
    return studykit.make_study(tmp_path_factory.mktemp("study") / "base")


@pytest.fixture
def study(demo_study, tmp_path) -> Path:
    """A fresh copy of the demo study, to change."""
    return Path(shutil.copytree(demo_study, tmp_path / "study"))


def _config(study: Path, **changes) -> dict:
    cfg = yaml.safe_load((study / "my.yaml").read_text())
    cfg.update(changes)
    (study / "my.yaml").write_text(yaml.safe_dump(cfg))
    return load_config(study / "my.yaml")


def _check(study: Path, **changes):
    return check_study(_config(study, **changes), study / "my.yaml", study)


def _cli(study: Path, *args: str) -> subprocess.CompletedProcess:
    """``lsfcorpus <args>`` run from the study's parent, as a user types it."""
    return subprocess.run([str(studykit.BIN / "lsfcorpus"), *args], cwd=study.parent,
                          capture_output=True, text=True, env=studykit.env(study), timeout=120)


def _drop_annotations(study: Path, pattern: str = "*.eaf") -> None:
    for p in (study / CAPS).glob(f"*/{pattern}"):
        p.unlink()


def _one_error_line(proc: subprocess.CompletedProcess, stage: str) -> str:
    """The command failed with exit 2 and one error line, never usage or a traceback."""
    assert proc.returncode == 2, (proc.stdout[-2000:], proc.stderr[-2000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"lsfcorpus {stage}: error: ") and ". Fix: " in lines[0]
    assert "usage:" not in proc.stderr and "Traceback" not in proc.stderr
    return lines[0]


# ---- headers ---------------------------------------------------------------------------------

def test_marker_header_agrees_with_the_full_readers(demo_study, tmp_path):
    take = read_c3d(demo_study / CAPS / "actor01/IE_joy.c3d")
    half = Markers(take.positions[::2], take.labels, take.rate / 2)
    paths = {"c3d": demo_study / CAPS / "actor01/IE_joy.c3d", "trc": tmp_path / "t.trc",
             "csv": tmp_path / "t.csv"}
    write_trc(paths["trc"], half)
    write_marker_csv(paths["csv"], half)
    for kind, path in paths.items():
        full = read_markers(path)
        head = read_marker_header(path)
        assert head.labels == full.labels, kind
        assert head.n_frames == full.n_frames, kind
        assert head.rate == pytest.approx(full.rate, rel=1e-9), kind
        assert head.duration_s == pytest.approx(full.n_frames / full.rate)


def test_marker_header_refuses_a_truncated_c3d(demo_study, tmp_path):
    data = (demo_study / CAPS / "actor01/IE_joy.c3d").read_bytes()
    bad = tmp_path / "cut.c3d"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        read_marker_header(bad)


# ---- the summary and the plan ------------------------------------------------------------------

def test_summary_lists_actors_takes_annotations_rates_and_mapped_labels(study):
    result = _check(study)
    assert not result.problems
    text = "\n".join(result.summary())
    assert "2 actors, 8 takes (IE 4, SE 4, other 0), 8 annotated (tier 'emotion')" in text
    assert "frame rates 200 Hz" in text
    for actor in ("actor01", "actor02"):
        assert f"{actor}: 4 takes; marker map demo/marker_map.csv" in text.replace(
            str(study) + "/", "")
    rows = [ln.split() for ln in result.summary() if ln.startswith("  IE_") or
            ln.startswith("  SE_")]
    assert len(rows) == 8
    for row in rows:  # take, type, emotion, rate, Hz, frames, duration, s, annotation, ...
        assert row[1] == row[0][:2] and row[2] == row[0][3:] and row[3:5] == ["200", "Hz"]
        assert row[8] == f"{row[0]}.eaf" and row[-3:] == ["59", "of", "59"]
    assert result.plan.annotate
    assert result.plan.model_sets == ("pooled", "loao-actor01", "loao-actor02")
    assert "annotation: on (annotate.enabled: auto; annotated IE takes per emotion: joy 2, " \
           "anger 2; 4 annotated SE takes to score)" in text


def test_no_annotations_plan_a_synthesis_only_study_with_any_other_take(study):
    _drop_annotations(study)
    shutil.copy(study / CAPS / "actor01/IE_joy.c3d", study / CAPS / "actor01/singing_01.c3d")
    result = _check(study)
    plan = result.plan
    assert not plan.annotate and plan.model_sets == ()
    assert plan.reason == "no IE take has a manual annotation (annotate.enabled: auto)"
    text = "\n".join(result.summary())
    assert "(IE 4, SE 4, other 1), 0 annotated" in text
    assert [ln.split()[:3] for ln in result.summary() if "singing_01" in ln] == [
        ["singing_01", "other", "-"]]
    assert "annotation: skipped: no IE take has a manual annotation" in text


def test_annotate_false_skips_annotation_of_an_annotated_study(study):
    plan = plan_study(_config(study, annotate={"enabled": False}), study)
    assert not plan.annotate and plan.reason == "annotate.enabled is false"


@pytest.mark.parametrize("enabled", ["auto", True])
def test_emotion_without_an_annotated_ie_take_stops(study, enabled):
    _drop_annotations(study, "IE_anger.eaf")
    with pytest.raises(InputError) as err:
        _check(study, annotate={"enabled": enabled})
    msg = str(err.value)
    assert "emotion 'anger': no annotated IE take to train its class models" in msg
    assert "['actor01/IE_anger', 'actor02/IE_anger'] have no annotation" in msg
    assert "annotate: {enabled: false}" in msg


def test_annotate_true_without_any_annotation_stops(study):
    _drop_annotations(study)
    with pytest.raises(InputError, match="emotion 'joy': no annotated IE take"):
        _check(study, annotate={"enabled": True})


def test_no_annotated_se_take_stops(study):
    _drop_annotations(study, "SE_*.eaf")
    with pytest.raises(InputError, match="no annotated SE take to score the annotators on"):
        _check(study)


def test_leave_one_actor_out_set_needs_a_scored_take(study):
    for p in (study / CAPS / "actor02").glob("SE_*.eaf"):
        p.unlink()
    result = _check(study)
    assert result.plan.model_sets == ("pooled", "loao-actor01")
    assert "note: actor02 is never held out: it has no annotated SE take to score the " \
           "held-out models on" in result.summary()
    assert result.plan.held_out == {"loao-actor01": ("actor01",)}


def _takes(actors, emotions=("joy", "anger"), se_annotated=True):
    """IE and SE takes of each actor, IE annotated; SE annotated unless told otherwise."""
    from lsfcorpus.io.captures import Take

    return [Take(a, f"{k}_{e}", Path(f"{a}/{k}_{e}.c3d"), k, e,
                 Path(f"{a}/{k}_{e}.eaf") if k == "IE" or se_annotated else None)
            for a in actors for e in emotions for k in ("IE", "SE")]


def test_up_to_actor_folds_actors_each_get_a_leave_one_actor_out_set():
    from lsfcorpus.io.study import held_out_sets, model_sets

    actors = [f"a{i}" for i in range(5)]
    sets, notes = held_out_sets(_takes(actors), ["joy", "anger"], folds=5)
    assert sets == {f"loao-{a}": (a,) for a in actors} and notes == []
    assert model_sets(_takes(actors), ["joy", "anger"])[0] == ["pooled", *sets]


def test_more_actors_than_folds_are_dealt_into_k_folds_each_held_out_once():
    from lsfcorpus.io.study import held_out_sets

    actors = [f"a{i:02d}" for i in range(20)]
    sets, notes = held_out_sets(_takes(actors), ["joy", "anger"], folds=5)
    assert list(sets) == [f"fold{k}" for k in range(1, 6)]  # 6 model sets with pooled, not 21
    held = [a for v in sets.values() for a in v]
    assert sorted(held) == actors and len(held) == len(set(held))  # each exactly once
    assert sets["fold1"] == ("a00", "a05", "a10", "a15") and notes == []
    # Actors without an annotated SE take train every set and are never held out.
    takes = _takes(actors) + _takes(["zz"], se_annotated=False)
    sets2, notes2 = held_out_sets(takes, ["joy", "anger"], folds=5)
    assert sets2 == sets and notes2 == ["zz is never held out: it has no annotated SE take "
                                        "to score the held-out models on"]


def test_a_fold_whose_training_actors_miss_an_emotion_is_left_out_with_a_note():
    from lsfcorpus.io.study import held_out_sets

    takes = _takes(["a", "b", "c"]) + _takes(["d"], emotions=("joy", "anger", "fear"))
    sets, notes = held_out_sets(takes, ["joy", "anger", "fear"], folds=2)
    # Only d has fear: the fold holding d out cannot train a fear model.
    assert sets == {"fold1": ("a", "c")}
    assert notes == ["no held-out models without b, d (fold2): the other actors have no IE "
                     "takes of ['fear']"]


def test_two_frame_rates_stop_an_annotated_study_only(study):
    path = study / CAPS / "actor02/SE_joy.c3d"
    take = read_c3d(path)
    write_c3d(path, Markers(take.positions[::2], take.labels, take.rate / 2))
    (study / CAPS / "actor02/SE_joy.eaf").unlink()  # its annotation is for 200 Hz times
    with pytest.raises(InputError) as err:
        _check(study)
    msg = str(err.value)
    assert "frame rate: takes at 2 frame rates (100 Hz: ['actor02/SE_joy']; 200 Hz:" in msg
    result = _check(study, annotate={"enabled": False})
    assert not result.problems
    assert "frame rates 100 Hz, 200 Hz" in result.summary()[0]


# ---- single-file problems: collected, and the CLI's one line -----------------------------------

def test_missing_tier_is_a_problem_and_the_cli_stops_on_it(study):
    eaf = study / CAPS / "actor01/SE_joy.eaf"
    eaf.write_text(eaf.read_text().replace('TIER_ID="emotion"', 'TIER_ID="emotions"'))
    result = _check(study)
    assert [str(p).split(": ")[1] for p in result.problems] == ["tier 'emotion'"]
    proc = _cli(study, "check-study", "study/my.yaml", "--directory", "study")
    line = _one_error_line(proc, "check-study")
    assert "study/demo/captures/actor01/SE_joy.eaf: tier 'emotion': no such tier" in line
    assert "error: " in proc.stdout and "SE_joy.eaf (unreadable)" in proc.stdout


def test_map_markers_missing_from_a_capture(study):
    path = study / CAPS / "actor02/IE_joy.c3d"
    take = read_c3d(path)
    labels = tuple("chin_x" if lab == take.labels[0] else lab for lab in take.labels)
    write_c3d(path, Markers(take.positions, labels, take.rate))
    result = _check(study)
    (problem,) = result.problems
    msg = str(problem)
    assert msg.startswith(f"{study}/demo/marker_map.csv: marker: markers ['{take.labels[0]}'] "
                          f"are not in the capture {path}")
    row = next(ln for ln in result.summary() if "IE_joy" in ln and ln.startswith("  ")
               and "chin_x" in ln)
    assert "58 of 59 (not in the map, ignored: ['chin_x'])" in row


def test_unreadable_capture_is_a_problem(study):
    path = study / CAPS / "actor01/IE_joy.c3d"
    path.write_bytes(path.read_bytes()[:3000])
    result = _check(study)
    assert any("truncated" in str(p) or "too short" in str(p) for p in result.problems)
    assert any("IE_joy" in ln and "? (unreadable)" in ln for ln in result.summary())


def test_check_study_cli_on_a_good_study(study):
    proc = _cli(study, "check-study", "study/my.yaml", "--directory", "study")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("study study/my.yaml: 2 actors, 8 takes")
    assert "usage:" not in proc.stderr


# ---- check-config: every path exists -----------------------------------------------------------

@pytest.mark.parametrize(("key", "value", "problem"), [
    ("captures", "nowhere", "folder nowhere (in study) not found"),
    ("rig", "no/rig", "folder no/rig (in study) not found"),
    ("rig_neutral", "generic_neutral_mesh.obj",
     "'generic_neutral_mesh.obj' is not in the rig folder demo/rig"),
    ("marker_map", "missing.csv", "file missing.csv (in study) not found"),
])
def test_check_config_names_the_missing_path(study, key, value, problem):
    _config(study, **{key: value})
    proc = _cli(study, "check-config", "study/my.yaml", "--directory", "study")
    line = _one_error_line(proc, "check-config")
    assert line.startswith(f"lsfcorpus check-config: error: study/my.yaml: {key}: {problem}")
    proc = _cli(study, "check-study", "study/my.yaml", "--directory", "study")
    assert _one_error_line(proc, "check-study") == line.replace("check-config", "check-study")


def test_marker_map_may_be_per_actor_only(study):
    cfg = _config(study, marker_map="missing.csv")
    for actor in ("actor01", "actor02"):
        shutil.copy(study / "demo/marker_map.csv", study / CAPS / actor / "marker_map.csv")
    check_config_paths(cfg, study / "my.yaml", study)  # no error
    result = check_study(cfg, study / "my.yaml", study)
    assert not result.problems
    assert np.all([t.marker_map.endswith(f"{t.take.actor}/marker_map.csv")
                   for t in result.takes])
