"""Reliability of label confidences, the review tier, and emotion -> neutral (issue 14, 4, 6)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lsfcorpus.annotation.evaluate import calibration, evaluate
from lsfcorpus.report.evaluation import write_evaluation


def test_ece_of_calibrated_and_overconfident_frames(rng):
    n = 20000
    conf = rng.uniform(0.3, 1.0, n)
    right = rng.uniform(size=n) < conf
    true = np.full(n, "joy", dtype=object)
    pred = np.where(right, "joy", "neutral").astype(object)
    assert calibration(true, pred, conf)["ece"] < 0.02
    over = calibration(true, pred, np.ones(n))
    assert over["ece"] == pytest.approx(1 - right.mean())
    assert over["bins"][-1]["n"] == n and over["review_fraction"] == 0.0


def test_review_tier_counts_flagged_frames_and_wrong_frames_inside():
    true = np.array(["a"] * 8 + [None, "b"], dtype=object)
    pred = np.array(["a"] * 6 + ["b", "b", "a", None], dtype=object)
    conf = np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.5, 0.4, 0.95, 0.1, np.nan])
    c = calibration(true, pred, conf, review_below=0.6)
    assert c["n_frames"] == 8  # the unannotated and the unlabelled frame are not scored
    assert c["review_fraction"] == pytest.approx(2 / 8)
    assert c["review_error_share"] == pytest.approx(1 / 2)  # frames 6 (flagged) and 7 (not)
    assert c["review_accuracy"] == pytest.approx(0.5)


def test_evaluate_reports_calibration_and_to_neutral(tmp_path):
    true = np.array(["joy"] * 10 + ["neutral"] * 10, dtype=object)
    pred = np.array(["joy"] * 7 + ["neutral"] * 3 + ["neutral"] * 10, dtype=object)
    rec = {"protocol": "pooled", "annotator": "hmm", "actor": "a", "take": "SE_joy",
           "true": true, "pred": pred, "rate": 100.0, "conf": np.full(20, 0.9)}
    res = evaluate([rec], labels=["joy", "neutral"])
    r = res["results"]["pooled"]["hmm"]
    assert r["to_neutral"] == {"joy": pytest.approx(0.3)}
    assert r["calibration"]["ece"] == pytest.approx(0.9 - 17 / 20)
    write_evaluation(res, tmp_path / "ev", tmp_path / "metrics.json")
    assert (tmp_path / "ev/pooled/hmm/reliability.png").stat().st_size > 1000
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["results"]["pooled"]["hmm"]["calibration"]["review_fraction"] == 0.0
    summary = (tmp_path / "ev/summary.csv").read_text().splitlines()
    assert "ece" in summary[0] and "n_pred_segments" in summary[0]


def test_fit_temperature_softens_overconfident_posteriors(rng):
    from lsfcorpus.annotation.durations import fit_temperature, tempered

    n = 4000
    y = rng.integers(0, 3, n)
    right = rng.uniform(size=n) < 0.8  # 80 % right, but every posterior says 0.9999
    guess = np.where(right, y, (y + 1) % 3)
    lp = np.full((n, 3), np.log(5e-5))
    lp[np.arange(n), guess] = np.log(0.9999)
    t, nll = fit_temperature([lp], [y])
    assert t > 2 and nll[t] < nll[1.0]
    conf = tempered(lp, t)[np.arange(n), guess]
    truth = np.where(y == 0, "a", np.where(y == 1, "b", "c")).astype(object)
    pred = np.where(guess == 0, "a", np.where(guess == 1, "b", "c")).astype(object)
    assert calibration(truth, pred, conf)["ece"] < 0.03
    assert calibration(truth, pred, np.exp(lp[np.arange(n), guess]))["ece"] > 0.15
    np.testing.assert_allclose(tempered(lp, 1.0), np.exp(lp) / np.exp(lp).sum(1)[:, None])
