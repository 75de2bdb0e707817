"""Class model size chosen by cross-validation over IE takes (issue 14, 3)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from synth_annotation import EMOTIONS, make_corpus

from lsfcorpus.annotation.features import fit_feature_scaler
from lsfcorpus.annotation.modelchoice import (
    CVSettings,
    CVTake,
    ModelChoice,
    candidate_grid,
    choose_model,
    class_sequences,
    cv_folds,
)
from lsfcorpus.annotation.persist import load_model, save_model
from lsfcorpus.io.tables import write_table

RUN = [sys.executable, "-m", "lsfcorpus"]


def _phases(t) -> np.ndarray:
    """The IE segmentation a take's manual labels imply (peak / neutral, None elsewhere)."""
    return np.where(t.manual == "neutral", "neutral",
                    np.where(t.manual == t.emotion, "peak", None)).astype(object)


def _cv_takes(actors: int, seed: int = 3) -> list[CVTake]:
    ie = [t for t in make_corpus(seed=seed, actors=actors, reps=2, nan_runs=False)
          if t.kind == "IE"]
    sc = fit_feature_scaler([t.X for t in ie])
    return [CVTake(sc.transform(t.X), _phases(t), t.emotion, t.rate, t.manual,
                   f"{t.actor}/{t.emotion}") for t in ie]


def test_grid_orders_smallest_first_and_refuses_unknown_covariances():
    assert candidate_grid([5, 3], [2, 1], ["full", "diag"]) == [
        (3, 1, "diag"), (3, 2, "diag"), (5, 1, "diag"), (5, 2, "diag"),
        (3, 1, "full"), (3, 2, "full"), (5, 1, "full"), (5, 2, "full")]
    with pytest.raises(ValueError, match="covariance"):
        candidate_grid([3], [1], ["tied"])


def test_folds_hold_out_whole_takes_when_every_emotion_has_two():
    takes = _cv_takes(actors=2)
    scheme, folds = cv_folds(takes, 5)
    assert scheme == "takes" and len(folds) == 2  # at most the takes of the rarest emotion
    for i in range(len(takes)):
        held = [f[i] for f in folds]
        assert all(h.all() or not h.any() for h in held)  # a take is held out whole ...
        assert np.sum([h.all() for h in held]) == 1  # ... in exactly one fold
    for j in range(2):  # each fold holds out one actor's take of every emotion
        out = [t for i, t in enumerate(takes) if folds[j][i].all()]
        assert sorted(t.emotion for t in out) == sorted(EMOTIONS)
        assert len({t.name.split("/")[0] for t in out}) == 1


def test_folds_cut_blocks_when_an_emotion_has_one_take():
    takes = _cv_takes(actors=1)
    scheme, folds = cv_folds(takes, 3)
    assert scheme == "blocks" and len(folds) == 3
    for i in range(len(takes)):
        counts = np.sum([f[i] for f in folds], axis=0)
        assert (counts == 1).all()  # every frame held out exactly once
        for f in folds:  # one contiguous block
            assert np.count_nonzero(np.diff(f[i].astype(int))) <= 2
    seqs = class_sequences(takes, [~m for m in folds[0]])
    assert set(seqs) == {*EMOTIONS, *(f"neutral_{e}" for e in EMOTIONS)}
    assert all(len(s) for s in seqs[takes[0].emotion])


def test_cross_validation_scores_every_candidate_and_keeps_the_best():
    takes = _cv_takes(actors=2)
    grid = candidate_grid([1, 2], [1], ["diag"])
    mc = choose_model(takes, grid, CVSettings(frame_step=2, n_iter=4), threads=2)
    assert mc.mode == "cv" and mc.scheme == "takes" and mc.n_folds == 2
    assert [(r["n_states"], r["n_mix"], r["covariance"]) for r in mc.table] == grid
    acc = [r["accuracy"] for r in mc.table]
    assert all(0.5 < a <= 1.0 for a in acc)  # both sizes label most held-out frames right
    best = mc.table[int(np.argmax(acc))]
    assert best["chosen"] and sum(r["chosen"] for r in mc.table) == 1
    assert (mc.n_states, mc.n_mix, mc.covariance) == (best["n_states"], 1, "diag")
    n_ref = sum(int(np.sum(t.ref()[::2] != None)) for t in takes)  # noqa: E711
    assert best["n_scored"] == n_ref  # every held-out reference frame is scored once
    assert all(np.isfinite(r["loglik_per_frame"]) for r in mc.table)
    # the log-likelihood criterion ranks the same table by its own column
    ll = choose_model(takes, grid, CVSettings(frame_step=2, n_iter=4, criterion="loglik"))
    lls = [r["loglik_per_frame"] for r in ll.table]
    assert ll.table[int(np.argmax(lls))]["chosen"]
    assert np.allclose(acc, [r["accuracy"] for r in ll.table])  # same seeds, same models


def _solve_table(path, X, rate):
    shapes = [f"s{i}" for i in range(X.shape[1])]
    write_table(path, pd.DataFrame({f"bs_{s}": X[:, i] for i, s in enumerate(shapes)}),
                {"rate": rate, "shapes": shapes})


def test_model_choice_cli_then_train_records_the_choice(tmp_path):
    ie = [t for t in make_corpus(seed=4, actors=1, reps=2, nan_runs=False) if t.kind == "IE"]
    save_model(tmp_path / "scaler.npz", fit_feature_scaler([t.X for t in ie]))
    coefs, segs = [], []
    for t in ie:
        c, s = tmp_path / f"IE_{t.emotion}.parquet", tmp_path / f"seg_{t.emotion}.parquet"
        _solve_table(c, t.X, t.rate)
        write_table(s, pd.DataFrame({"phase": _phases(t), "label_manual": t.manual}),
                    {"rate": t.rate, "emotion": t.emotion})
        coefs.append(c)
        segs.append(s)
    common = ["--scaler", tmp_path / "scaler.npz", "--coefficients", *coefs, "--segments", *segs]
    p = subprocess.run([*RUN, "--threads", "2", "model-choice", *common, "--states", "1", "2",
                        "--mixtures", "1", "--covariances", "diag", "--cv-frame-step", "2",
                        "--cv-n-iter", "3", "--folds", "2", "--decoding", "paper",
                        "--out", tmp_path / "choice.json", "--table", tmp_path / "choice.csv"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "[model-choice] cv:" in p.stderr and "2 folds of blocks" in p.stderr
    choice = ModelChoice.from_dict(json.loads((tmp_path / "choice.json").read_text()))
    table = pd.read_csv(tmp_path / "choice.csv")
    assert list(table["n_states"]) == [1, 2] and table["chosen"].sum() == 1
    chosen = table[table["chosen"]].iloc[0]
    assert chosen["accuracy"] == table["accuracy"].max()
    assert choice.n_states == chosen["n_states"] and choice.scheme == "blocks"
    # the report shows the table of every model set that has one
    from lsfcorpus.report.html import _model_choice

    (tmp_path / "results/models/loao-b").mkdir(parents=True)
    table.to_csv(tmp_path / "results/models/loao-b/model_choice.csv", index=False)
    html = "".join(_model_choice(tmp_path / "results"))
    assert "<h3>Model choice</h3>" in html and html.count("<td>loao-b</td>") == 2
    assert _model_choice(tmp_path / "nothing") == []
    # train takes its size from the choice (not from --n-states / --n-mix) and records it
    p = subprocess.run([*RUN, "train", "--class", "joy", *common, "--n-states", "4",
                        "--n-mix", "3", "--n-seeds", "1", "--n-iter", "3",
                        "--model-choice", tmp_path / "choice.json", "--out", tmp_path / "joy.npz"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    res = load_model(tmp_path / "joy.npz")
    assert (res.n_states, res.n_mix) == (choice.n_states, 1)
    assert res.model.covariance_type == "diag"
    assert res.selection["criterion"] == "cv_accuracy"
    assert res.selection["chosen"]["n_states"] == choice.n_states
    assert len(res.selection["table"]) == 2
    # a file that is not a model choice: one line naming it, exit 2
    p = subprocess.run([*RUN, "train", "--class", "joy", *common, "--model-choice",
                        tmp_path / "choice.csv", "--out", tmp_path / "bad.npz"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not a model-choice file" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "bad.npz").exists()


def test_takes_too_short_for_every_candidate_fall_back_to_the_fixed_size(tmp_path):
    ie = [t for t in make_corpus(seed=4, actors=1, reps=2, nan_runs=False) if t.kind == "IE"]
    save_model(tmp_path / "scaler.npz", fit_feature_scaler([t.X for t in ie]))
    coefs, segs = [], []
    for t in ie:
        c, s = tmp_path / f"IE_{t.emotion}.parquet", tmp_path / f"seg_{t.emotion}.parquet"
        _solve_table(c, t.X, t.rate)
        write_table(s, pd.DataFrame({"phase": _phases(t), "label_manual": t.manual}),
                    {"rate": t.rate, "emotion": t.emotion})
        coefs.append(c)
        segs.append(s)
    p = subprocess.run([*RUN, "model-choice", "--scaler", tmp_path / "scaler.npz",
                        "--coefficients", *coefs, "--segments", *segs, "--states", "2",
                        "--mixtures", "1", "--covariances", "diag", "--cv-frame-step", "40",
                        "--n-states", "3", "--n-mix", "2", "--out", tmp_path / "c.json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "warning: no candidate of the model grid could be trained" in p.stderr
    d = json.loads((tmp_path / "c.json").read_text())
    assert (d["mode"], d["n_states"], d["n_mix"]) == ("fixed", 3, 2)
    assert "valid training frames" in d["settings"]["cv_failed"]


def test_fixed_mode_records_the_size_without_training(tmp_path):
    p = subprocess.run([*RUN, "model-choice", "--mode", "fixed", "--scaler", "unused.npz",
                        "--coefficients", "unused.parquet", "--n-states", "5", "--n-mix", "20",
                        "--out", tmp_path / "fixed.json", "--table", tmp_path / "fixed.csv"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    d = json.loads((tmp_path / "fixed.json").read_text())
    assert (d["mode"], d["n_states"], d["n_mix"], d["covariance"]) == ("fixed", 5, 20, "diag")
    assert pd.read_csv(tmp_path / "fixed.csv")["chosen"].tolist() == [True]
