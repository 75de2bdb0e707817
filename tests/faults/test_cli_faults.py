"""Bad input through ``lsfcorpus <stage>`` (issue 6): exit code, one line naming the file, the
field and the fix, and the results folder left exactly as it was.

Each command runs in-process (``lsfcorpus.cli.main``, what the console script calls) from a
fresh folder whose ``results/`` already holds a good output at the path the command is told
to write; the inputs are the study's files, read only.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from faultkit import (
    EAF_CASES,
    MARKER_FILE_CASES,
    assert_names,
    break_rig,
    snapshot,
    write_bad_eaf,
    write_bad_marker_file,
    write_bad_marker_map,
    write_scaled_take,
)

from lsfcorpus.io.markermap import read_marker_map
from lsfcorpus.io.markers import Markers, read_c3d, write_c3d
from lsfcorpus.io.tables import read_table

pytestmark = pytest.mark.slow  # needs the workflow-built study

LABELS = ["joy", "anger", "neutral"]


@pytest.fixture
def refuse(cli, tmp_path, study):
    """Run a command that must refuse its input; check the message and results/.

    ``out`` is the output path relative to ``results/``; the study's good file there is
    copied in first. Returns the error line.
    """

    def run(argv, out, path, field, text, code=2):
        results = tmp_path / "results"
        target = results / out
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(study / "results" / out, target)
        before = snapshot(results)
        rc, err = cli(*argv, "--out", target, cwd=tmp_path)
        lines = [ln for ln in err.splitlines() if ln.startswith("lsfcorpus ")]
        assert rc == code, err
        assert len(lines) == 1, err
        assert_names(lines[0], path, field, text)
        assert snapshot(results) == before, "results/ changed"
        return lines[0]

    return run


def _rig(study: Path, tmp_path: Path) -> list[str]:
    return ["--rig", study / "demo/rig", "--rig-units", "cm", "--cache-dir", tmp_path / "cache"]


# ---- marker files -------------------------------------------------------------------------

@pytest.mark.parametrize("kind", sorted(MARKER_FILE_CASES))
def test_bad_marker_file(refuse, study, tmp_path, kind):
    bad = write_bad_marker_file(kind, study / "demo/captures/actor01/SE_joy.c3d", tmp_path / "in")
    field, text = MARKER_FILE_CASES[kind]
    refuse(["stabilise", bad, "--marker-map", study / "demo/marker_map.csv"],
           "stabilise/actor01/SE_joy.parquet", bad, field, text)


# ---- marker map ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["absent", "duplicate"])
def test_bad_marker_map_at_stabilise(refuse, study, tmp_path, kind):
    bad = tmp_path / "in/marker_map.csv"
    field, text = write_bad_marker_map(kind, study / "demo/marker_map.csv", bad)
    refuse(["stabilise", study / "demo/captures/actor01/SE_joy.c3d", "--marker-map", bad],
           "stabilise/actor01/SE_joy.parquet", bad, field, text)


def test_negative_vertex_at_stabilise(refuse, study, tmp_path):
    bad = tmp_path / "in/marker_map.csv"
    text = (study / "demo/marker_map.csv").read_text().replace(",6681,", ",-6681,", 1)
    assert text != (study / "demo/marker_map.csv").read_text()
    bad.parent.mkdir()
    bad.write_text(text)
    refuse(["stabilise", study / "demo/captures/actor01/SE_joy.c3d", "--marker-map", bad],
           "stabilise/actor01/SE_joy.parquet", bad, "vertex", "negative vertex indices")


@pytest.mark.parametrize("stage", ["thinshell", "retarget", "solve"])
def test_vertices_outside_the_rig(refuse, study, tmp_path, stage):
    bad = tmp_path / "in/marker_map.csv"
    field, text = write_bad_marker_map("vertex_range", study / "demo/marker_map.csv", bad)
    r = study / "results"
    argv = {
        "thinshell": ["thinshell"],
        "retarget": ["retarget", r / "stabilise/actor01/SE_joy.parquet",
                     "--neutral", r / "neutral/actor01.json"],
        "solve": ["solve", r / "retarget/actor01/SE_joy.parquet",
                  "--gram", r / "rig/actor01/thinshell.npz"],
    }[stage]
    out = {"thinshell": "rig/actor01/thinshell.npz"}.get(stage, f"{stage}/actor01/SE_joy.parquet")
    line = refuse([*argv, *_rig(study, tmp_path), "--marker-map", bad], out, bad, field, text)
    assert "outside [0, " in line


# ---- rig ----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["vertex_count", "no_vertices", "name_clash"])
def test_bad_rig(refuse, study, tmp_path, kind):
    rig = tmp_path / "rig"
    shutil.copytree(study / "demo/rig", rig)
    path, field, text = break_rig(kind, rig)
    refuse(["thinshell", "--rig", rig, "--rig-units", "cm", "--cache-dir", tmp_path / "cache",
            "--marker-map", study / "demo/marker_map.csv"],
           "rig/actor01/thinshell.npz", path, field, text)


# ---- units --------------------------------------------------------------------------------

@pytest.mark.parametrize(("factor", "text"), [(10.0, "about 10x too large"),
                                              (0.1, "about 10x too small")])
def test_face_ten_times_off_the_rig(cli, refuse, study, tmp_path, factor, text):
    """A take exported in the wrong units: stabilise and neutral accept it, retarget explains.
    (Scaled about the take's centre, so the lab stays within the readers' ±10 m.)"""
    take = tmp_path / "in/SE_joy.c3d"
    write_scaled_take(study / "demo/captures/actor01/SE_joy.c3d", take, factor, centred=True)
    st, neutral = tmp_path / "work/st.parquet", tmp_path / "work/neutral.json"
    assert cli("stabilise", take, "--marker-map", study / "demo/marker_map.csv",
               "--out", st)[0] == 0
    eaf = study / "demo/captures/actor01/SE_joy.eaf"
    assert cli("neutral", st, "--specs", f"SE_joy:SE:{eaf}", "--out", neutral)[0] == 0
    line = refuse(["retarget", st, "--neutral", neutral, *_rig(study, tmp_path),
                   "--marker-map", study / "demo/marker_map.csv"],
                  "retarget/actor01/SE_joy.parquet", take, "units", text)
    assert "POINT:UNITS" in line and "rig_units" in line


def test_lab_ten_times_too_large_is_refused_by_the_reader(refuse, study, tmp_path):
    """mm written as cm about the lab's origin puts the face ~16 m up: beyond the readers'
    ±10 m plausibility limit, refused at once with the units as the likely cause."""
    take = tmp_path / "in/SE_joy.c3d"
    write_scaled_take(study / "demo/captures/actor01/SE_joy.c3d", take, 10.0)
    line = refuse(["stabilise", take, "--marker-map", study / "demo/marker_map.csv"],
                  "stabilise/actor01/SE_joy.parquet", take, "data", "beyond ±10 m")
    assert "POINT:UNITS" in line


def test_rig_units_wrong(refuse, study, tmp_path):
    r = study / "results"
    line = refuse(["retarget", r / "stabilise/actor01/SE_joy.parquet", "--neutral",
                   r / "neutral/actor01.json", "--rig", study / "demo/rig", "--rig-units", "mm",
                   "--cache-dir", tmp_path / "cache",
                   "--marker-map", study / "demo/marker_map.csv"],
                  "retarget/actor01/SE_joy.parquet", "demo/captures/actor01/SE_joy.c3d", "units",
                  "about 10x too large")
    assert "set rig_units: cm" in line


# ---- EAF ----------------------------------------------------------------------------------

def _stage_argv(stage: str, study: Path, eaf: Path) -> tuple[list, str]:
    r = study / "results"
    if stage == "neutral":
        return (["neutral", r / "stabilise/actor01/SE_joy.parquet", "--specs",
                 f"SE_joy:SE:{eaf}", "--labels", *LABELS], "neutral/actor01.json")
    if stage == "segment":
        return (["segment", r / "solve/actor01/IE_joy.parquet", "--emotion", "joy",
                 "--annotation", eaf, "--labels", *LABELS, "--n-mix", "2", "--n-iter", "3"],
                "segment/actor01/IE_joy.parquet")
    return (["annotate", r / "solve/actor01/SE_joy.parquet",
             "--composite", r / "models/pooled/composite.npz",
             "--discriminative", r / "models/pooled/discriminative.npz",
             "--actor-norm", r / "features/actor01.npz",
             "--annotation", eaf, "--labels", *LABELS], "annotate/pooled/actor01/SE_joy.parquet")


@pytest.mark.parametrize("stage", ["neutral", "segment", "annotate"])
@pytest.mark.parametrize("kind", EAF_CASES)
def test_bad_eaf(refuse, study, tmp_path, kind, stage):
    eaf = tmp_path / "in/SE_joy.eaf"
    field, text = write_bad_eaf(kind, study / "demo/captures/actor01/SE_joy.eaf", eaf)
    argv, out = _stage_argv(stage, study, eaf)
    line = refuse(argv, out, eaf, field, text)
    if kind == "unknown_label":
        assert str(LABELS) in line  # the allowed labels are listed
    if kind in ("entity_bomb", "external_entity"):
        assert "root:" not in line and "lol" * 20 not in line  # nothing was expanded


# ---- a take whose markers are mostly missing -----------------------------------------------

def _holes(study: Path, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """SE_joy with 80% of the face markers gone for 0.6 s, the head too for 0.3 s of it, and
    30% gone for 0.15 s; returns (raw positions, face marker columns)."""
    take = read_c3d(study / "demo/captures/actor01/SE_joy.c3d")
    mm = read_marker_map(study / "demo/marker_map.csv")
    face = np.array([take.labels.index(m) for m in mm.face().markers])
    head = np.array([take.labels.index(m) for m in mm.head().markers])
    rng = np.random.default_rng(6)
    pos = take.positions.copy()
    gone = rng.choice(face, int(0.8 * face.size), replace=False)
    pos[40:160, gone] = np.nan
    pos[60:120, head] = np.nan
    pos[170:200, rng.choice(face, int(0.3 * face.size), replace=False)] = np.nan
    write_c3d(path, Markers(pos, take.labels, take.rate))
    return pos, face


def test_mostly_missing_markers_solve_what_can_be_solved(cli, study, tmp_path):
    s, r = study / "demo", study / "results"
    take = tmp_path / "in/SE_joy.c3d"
    take.parent.mkdir()
    raw, face = _holes(study, take)
    w = tmp_path / "results"
    rig = _rig(study, tmp_path)
    mmap = ["--marker-map", s / "marker_map.csv"]
    assert cli("stabilise", take, *mmap, "--out", w / "st.parquet")[0] == 0
    assert cli("retarget", w / "st.parquet", "--neutral", r / "neutral/actor01.json", *rig, *mmap,
               "--out", w / "rt.parquet")[0] == 0
    rc, err = cli("solve", w / "rt.parquet", "--gram", r / "rig/actor01/thinshell.npz", *rig,
                  *mmap, "--out", w / "solve.parquet")
    assert rc == 0 and "frames flagged invalid" in err, err

    st, _ = read_table(w / "st.parquet")
    rt, _ = read_table(w / "rt.parquet")
    sol, meta = read_table(w / "solve.parquet")
    bs = [f"bs_{n}" for n in meta["shapes"]]
    n_face = face.size
    xyz = rt[[c for c in rt.columns if c[-2:] in ("_x", "_y", "_z")]].to_numpy()
    visible = np.isfinite(xyz.reshape(len(rt), -1, 3)).all(axis=2).sum(axis=1)
    expect_valid = visible >= np.ceil(0.5 * n_face)
    valid = sol["valid"].to_numpy(bool)
    np.testing.assert_array_equal(valid, expect_valid)
    np.testing.assert_array_equal(sol["n_visible"].to_numpy(), visible)
    assert 40 <= (~valid).sum() <= 130 and valid.sum() >= 90  # solved what could be solved
    assert not valid[45:155].any()  # the long gap: not solved, not invented
    assert valid[170:200].all()  # 30% missing: solved from the visible markers
    X = sol[bs].to_numpy(float)
    assert np.isnan(X[~valid]).all() and np.isfinite(X[valid]).all()
    rmse = sol["marker_rmse_mm"].to_numpy(float)
    assert np.isnan(rmse[~valid]).all() and (rmse[valid] < 5.0).all()
    # In the file the invalid frames are nulls, not zeros or stale values.
    import pyarrow.parquet as pq

    t = pq.read_table(w / "solve.parquet")
    assert t.column("marker_rmse_mm").null_count == (~valid).sum()
    assert t.column(bs[0]).null_count == (~valid).sum()
    # Gaps longer than max_gap_s stay missing after stabilisation: nothing invented there.
    xyz_st = st[[c for c in st.columns if c[-2:] in ("_x", "_y", "_z")]].to_numpy()
    gone = np.isnan(raw[40:160, :, 0]).all(axis=0)
    labels, take_labels = read_table(w / "st.parquet")[1]["labels"], read_c3d(take).labels
    cols = [labels.index(take_labels[i]) for i in np.flatnonzero(gone)]
    assert len(cols) >= 0.8 * face.size - 1
    assert np.isnan(xyz_st.reshape(len(st), -1, 3)[60:140][:, cols]).all()

    # Annotation and corpus tolerate it: no label on an invalid frame.
    a_out = w / "annotate.parquet"
    rc, err = cli("annotate", w / "solve.parquet", "--composite", r / "models/pooled/composite.npz",
                  "--discriminative", r / "models/pooled/discriminative.npz", "--annotation",
                  s / "captures/actor01/SE_joy.eaf", "--labels", *LABELS, "--out", a_out,
                  "--actor-norm", r / "features/actor01.npz")
    assert rc == 0, err
    ann, _ = read_table(a_out)
    assert ann["label_hmm"][~valid].isna().all() and ann["label_disc"][~valid].isna().all()
    assert ann["label_hmm"][valid].notna().all()
    assert np.isnan(ann["confidence_hmm"].to_numpy(float)[~valid]).all()
    rc, err = cli("corpus", "--coefficients", w / "solve.parquet",
                  r / "solve/actor02/SE_joy.parquet",
                  "--annotations", a_out, r / "annotate/pooled/actor02/SE_joy.parquet",
                  "--specs", "holes:SE_joy:SE:joy", "actor02:SE_joy:SE:joy",
                  "--rig", s / "rig", "--frames", w / "corpus/frames",
                  "--segments", w / "corpus/segments.parquet")
    assert rc == 0, err
    from lsfcorpus.corpus.dataset import read_frames

    frames = read_frames(w / "corpus/frames")
    mine = frames[frames["actor"] == "holes"]
    np.testing.assert_array_equal(mine["valid"].to_numpy(bool), valid)
    bad = ~mine["valid"].to_numpy(bool)
    assert mine["label_auto"][bad].isna().all() and mine["label_discriminative"][bad].isna().all()
    assert mine["marker_rmse_mm"][bad].isna().all() and mine[bs][bad].isna().all().all()
    assert mine["label_manual"].notna().any()  # the manual labels stay, validity aside


def test_head_markers_missing_names_the_capture_and_markers(refuse, study, tmp_path):
    take = read_c3d(study / "demo/captures/actor01/SE_joy.c3d")
    mm = read_marker_map(study / "demo/marker_map.csv")
    head = [take.labels.index(m) for m in mm.head().markers]
    pos = take.positions.copy()
    pos[:, head[:-2]] = np.nan  # only two head markers left: no rigid fit anywhere
    bad = tmp_path / "in/SE_joy.c3d"
    bad.parent.mkdir()
    write_c3d(bad, Markers(pos, take.labels, take.rate))
    line = refuse(["stabilise", bad, "--marker-map", study / "demo/marker_map.csv"],
                  "stabilise/actor01/SE_joy.parquet", bad, "rigid markers",
                  "no frame shows 3 or more rigid markers")
    assert all(f"{mm.head().markers[i]} 0%" in line for i in range(len(head) - 2))


# ---- training data ------------------------------------------------------------------------

def _train_argv(study: Path, takes: list[tuple[str, Path]], cls: str = "joy", **kw) -> list:
    r = study / "results"
    opts = {"n-mix": 3, "n-seeds": 1, "n-iter": 15, "frame-step": 1, "seed": 11, **kw}
    return (["train", "--class", cls, "--scaler", r / "models/pooled/scaler.npz",
             "--coefficients", *[r / f"solve/{a}/IE_joy.parquet" for a, _ in takes],
             "--segments", *[s for _, s in takes],
             "--actor-norm", *[r / f"features/{a}.npz" for a, _ in takes]]
            + [x for k, v in opts.items() for x in (f"--{k}", v)])


def _segmentation(study: Path, actor: str, path: Path, keep_peak: int) -> int:
    """A copy of an IE_joy segmentation keeping only its first ``keep_peak`` valid peak frames;
    returns how many it keeps."""
    from lsfcorpus.io.tables import write_table

    df, meta = read_table(study / f"results/segment/{actor}/IE_joy.parquet")
    peak = np.flatnonzero(_valid_peak(study, actor))
    df.loc[df["phase"] == "peak", "phase"] = "transition"
    df.loc[peak[:keep_peak], "phase"] = "peak"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_table(path, df, meta)
    return min(keep_peak, peak.size)


def _valid_peak(study: Path, actor: str) -> np.ndarray:
    """Frames of actor's IE_joy that its segmentation calls peak and the solve made valid."""
    seg, _ = read_table(study / f"results/segment/{actor}/IE_joy.parquet")
    sol, meta = read_table(study / f"results/solve/{actor}/IE_joy.parquet")
    finite = np.isfinite(sol[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(float)).all(axis=1)
    return (seg["phase"].to_numpy(object) == "peak") & finite


def test_ie_take_with_no_peak_warns_and_trains_on_the_others(cli, study, tmp_path):
    from lsfcorpus.annotation.persist import load_model

    none = tmp_path / "in/actor01_IE_joy.parquet"
    _segmentation(study, "actor01", none, keep_peak=0)
    other = study / "results/segment/actor02/IE_joy.parquet"
    n_peak = int(_valid_peak(study, "actor02").sum())
    out = tmp_path / "results/models/pooled/joy.npz"
    rc, err = cli(*_train_argv(study, [("actor01", none), ("actor02", other)]), "--out", out)
    assert rc == 0, err
    assert f"warning: {none}: no expressive peak was found" in err
    assert "this take does not train 'joy'" in err
    res = load_model(out)
    assert res.n_frames == n_peak  # actor02's peak frames only (frame_step 1)


def test_no_ie_take_with_a_peak_is_an_error(refuse, study, tmp_path):
    none = tmp_path / "in/actor01_IE_joy.parquet"
    _segmentation(study, "actor01", none, keep_peak=0)
    refuse(_train_argv(study, [("actor01", none)]), "models/pooled/joy.npz", none, "phase",
           "no expressive peak was found in any IE take of 'joy'")


def test_ie_take_where_nothing_moves_cannot_be_segmented(refuse, study, tmp_path):
    from lsfcorpus.io.tables import write_table

    df, meta = read_table(study / "results/solve/actor01/IE_joy.parquet")
    bs = [f"bs_{s}" for s in meta["shapes"]]
    df[bs] = df[bs].median().to_numpy(np.float32)  # the actor never moved
    flat = tmp_path / "in/IE_joy.parquet"
    flat.parent.mkdir()
    write_table(flat, df, meta)
    refuse(["segment", flat, "--emotion", "joy", "--n-mix", "3"], "segment/actor01/IE_joy.parquet",
           flat, "IE take", "coefficients is constant", code=3)


def test_emotion_with_too_few_frames(refuse, study, tmp_path):
    few = tmp_path / "in/IE_joy.parquet"
    _segmentation(study, "actor01", few, keep_peak=6)
    line = refuse(_train_argv(study, [("actor01", few)]), "models/pooled/joy.npz", few,
                  "class 'joy'", "only 6 valid training frames (need at least 10)", code=3)
    assert "training failed" in line


def test_few_frames_fall_back_to_a_smaller_model(cli, study, tmp_path):
    from lsfcorpus.annotation.persist import load_model

    few = tmp_path / "in/IE_joy.parquet"
    _segmentation(study, "actor01", few, keep_peak=40)
    out = tmp_path / "results/joy.npz"
    rc, err = cli(*_train_argv(study, [("actor01", few)]), "--out", out)
    assert rc == 0, err
    assert "warning: class 'joy': fallback 5 states x 3 components -> 5 x 1" in err
    assert "40 frames < 5 x 5 x 3" in err
    res = load_model(out)
    assert (res.n_states, res.n_mix) == (5, 1) and res.fallback.startswith("5 states x 3")


def _both(study: Path) -> list[tuple[str, Path]]:
    return [(a, study / f"results/segment/{a}/IE_joy.parquet") for a in ("actor01", "actor02")]


def test_one_train_call_trains_an_emotion_and_its_neutral_as_separate_calls_would(
    cli, study, tmp_path
):
    """The workflow trains HMM[joy] and HMM[neutral_joy] in one job (same IE takes): each
    model equals the one a call for that class alone gives."""
    from lsfcorpus.annotation.gmmhmm import model_parameters
    from lsfcorpus.annotation.persist import load_model

    argv = _train_argv(study, _both(study))
    argv.insert(argv.index("joy") + 1, "neutral_joy")
    pair = [tmp_path / "pair/joy.npz", tmp_path / "pair/neutral_joy.npz"]
    rc, err = cli(*argv, "--out", *pair)
    assert rc == 0, err
    for cls, path in zip(("joy", "neutral_joy"), pair, strict=True):
        alone = tmp_path / f"alone/{cls}.npz"
        rc, err = cli(*_train_argv(study, _both(study), cls=cls), "--out", alone)
        assert rc == 0, err
        a, b = load_model(path), load_model(alone)
        assert a.class_name == b.class_name == cls and a.n_frames == b.n_frames > 0
        for k, v in model_parameters(b.model).items():
            np.testing.assert_array_equal(getattr(a.model, k), v, err_msg=f"{cls} {k}")


def test_train_writes_no_class_when_one_fails_or_outputs_do_not_match(cli, study, tmp_path):
    argv = _train_argv(study, _both(study))
    argv.insert(argv.index("joy") + 1, "sadness")  # no IE_sadness take among the inputs
    outs = [tmp_path / "joy.npz", tmp_path / "sadness.npz"]
    rc, err = cli(*argv, "--out", *outs)
    assert rc == 2 and "nothing trains 'sadness'" in err, err
    assert not any(p.exists() for p in outs)  # joy trained fine but was not written
    rc, err = cli(*_train_argv(study, _both(study)), "--out", *outs)
    assert rc == 2 and "--out: 2 output files for the classes joy" in err, err
    assert not any(p.exists() for p in outs)


def test_class_model_not_converged_warns(cli, study, tmp_path):
    from lsfcorpus.annotation.persist import load_model

    out = tmp_path / "results/joy.npz"
    rc, err = cli(*_train_argv(study, _both(study), **{"n-iter": 2}), "--out", out)
    assert rc == 0, err
    assert "warning: class 'joy': not converged after 2 iterations" in err
    res = load_model(out)
    assert res.status == "max_iter" and not res.converged and res.fallback is None


def test_class_model_whose_em_falls_uses_the_documented_fallback(cli, study, tmp_path,
                                                                   monkeypatch):
    """EM whose likelihood falls at the requested size (injected into every EM run with more
    than one component, where the run's result is read): every seed is rejected and the next
    size of the ladder is trained."""
    from lsfcorpus.annotation.emfit import EMRun
    from lsfcorpus.annotation.persist import load_model

    real_result = EMRun.result

    def falling_result(self):
        hist = self.model.monitor_.history
        if self.model.n_mix > 1 and hist and not getattr(self, "_fell", False):
            hist.append(hist[-1] - 5.0)
            self._fell = True
        return real_result(self)

    monkeypatch.setattr(EMRun, "result", falling_result)
    out = tmp_path / "results/joy.npz"
    assert sum(_valid_peak(study, a).sum() for a, _ in _both(study)) >= 5 * 5 * 3  # 5x3 feasible
    rc, err = cli(*_train_argv(study, _both(study), **{"n-seeds": 2}), "--out", out)
    assert rc == 0, err
    assert err.count("log-likelihood fell") >= 2 and "seed rejected" in err, err
    assert "fallback 5 states x 3 components -> 5 x 1 (5x3: every seed failed" in err
    res = load_model(out)
    assert (res.n_states, res.n_mix) == (5, 1) and "every seed failed" in res.fallback


# ---- config -------------------------------------------------------------------------------

@pytest.mark.parametrize(("edit", "field", "text"), [
    ({"seeed": 3}, "<top level>", "('seeed' was unexpected)"),
    ({"segment": {"n_itr": 15}}, "segment", "('n_itr' was unexpected)"),
    ({"seed": "eleven"}, "seed", "'eleven' is not of type 'integer'"),
    ({"solve": {"alpha_bounds": -1}}, "solve.alpha_bounds", "-1 is less than the minimum of 0"),
])
def test_bad_config(cli, study, tmp_path, edit, field, text):
    import yaml

    cfg = yaml.safe_load((study / "my.yaml").read_text())
    cfg.update(edit)
    path = tmp_path / "my.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, err = cli("check-config", path)
    assert rc == 2
    (line,) = [ln for ln in err.splitlines() if ln.startswith("lsfcorpus ")]
    assert_names(line, path, field, text)
    if "unexpected" in text:
        assert "check the spelling; allowed keys here:" in line
