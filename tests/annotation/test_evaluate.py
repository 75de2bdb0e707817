"""Metrics on hand-made cases, and the files write_evaluation produces."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.annotation.evaluate import (
    boundary_errors_ms,
    confusion,
    evaluate,
    frame_scores,
    label_runs,
    segmental_f1,
)
from lsfcorpus.report.evaluation import write_evaluation

TRUE = ["neutral", "neutral", "joy", "joy", "joy", "anger", "anger", None, "neutral"]
PRED = ["neutral", "joy", "joy", "joy", "anger", "anger", None, "joy", "neutral"]
LABELS = ["neutral", "joy", "anger"]


def test_frame_scores_hand_made():
    s = frame_scores(TRUE, PRED, [*LABELS, "fear"])
    # scored: 8 frames (one true None); correct: 0, 2, 3, 5, 8 -> 5/8
    assert s["n_frames"] == 8 and s["n_unannotated"] == 1 and s["n_pred_none"] == 1
    assert s["accuracy"] == pytest.approx(5 / 8)
    pc = s["per_class"]
    # neutral: support 3, predicted 2 (frames 0, 8), tp 2
    assert pc["neutral"]["precision"] == pytest.approx(1.0)
    assert pc["neutral"]["recall"] == pytest.approx(2 / 3)
    assert pc["neutral"]["f1"] == pytest.approx(0.8)
    # joy: support 3, predicted 3 (frames 1, 2, 3; frame 7 is not scored), tp 2
    assert pc["joy"]["precision"] == pytest.approx(2 / 3)
    assert pc["joy"]["recall"] == pytest.approx(2 / 3)
    # anger: support 2, predicted 2 (frames 4, 5), tp 1
    assert pc["anger"]["f1"] == pytest.approx(0.5)
    # fear: no support -> excluded from macro-F1, precision 0
    assert np.isnan(pc["fear"]["f1"]) and pc["fear"]["support"] == 0
    assert s["macro_f1"] == pytest.approx((0.8 + 2 / 3 + 0.5) / 3)


def test_frame_scores_rejects_unknown_true_labels():
    with pytest.raises(ValueError, match="not in labels"):
        frame_scores(["joy", "fear"], ["joy", "joy"], ["joy"])
    with pytest.raises(ValueError, match="length"):
        frame_scores(["joy"], ["joy", "joy"])


def test_confusion_hand_made():
    counts, norm = confusion(TRUE, PRED, LABELS)
    expect = pd.DataFrame([[2, 1, 0, 0], [0, 2, 1, 0], [0, 0, 1, 1]], index=LABELS,
                          columns=[*LABELS, "(none)"])
    np.testing.assert_array_equal(counts.to_numpy(), expect.to_numpy())
    assert list(counts.columns) == list(expect.columns)
    np.testing.assert_allclose(norm.to_numpy(), expect.to_numpy() / [[3], [3], [2]])
    counts, _ = confusion(["a", "b"], ["a", "b"])
    assert list(counts.columns) == ["a", "b"]  # no (none) column when nothing is None


def test_label_runs():
    s, e, v = label_runs(["a", "a", None, None, "a", "b"])
    assert (s.tolist(), e.tolist(), v.tolist()) == ([0, 4, 5], [2, 5, 6], ["a", "a", "b"])


def test_segmental_f1_hand_made():
    true = ["a"] * 10 + ["b"] * 10
    pred = ["a"] * 10 + ["b"] * 4 + ["a"] * 2 + ["b"] * 4
    s = segmental_f1(true, pred, rate=50.0)
    # a[0:10] matches (IoU 1); b[10:14] and b[16:20] have IoU 0.4 with b[10:20]; a[14:16] 0
    assert (s["tp"], s["fp"], s["fn"]) == (1, 3, 1)
    assert s["precision"] == pytest.approx(0.25) and s["recall"] == pytest.approx(0.5)
    assert s["f1"] == pytest.approx(1 / 3)
    pred2 = ["a"] * 10 + ["b"] * 6 + ["a"] * 4
    s2 = segmental_f1(true, pred2, rate=50.0)  # b[10:16]: IoU 0.6 -> match
    assert (s2["tp"], s2["fp"], s2["fn"]) == (2, 1, 0)
    # predictions where the truth is None are ignored
    assert segmental_f1(["a", None, None], ["a", "b", "b"], 50.0)["fp"] == 0


def test_boundary_errors_hand_made():
    true = ["n"] * 10 + ["j"] * 10 + ["n"] * 10
    pred = ["n"] * 13 + ["j"] * 8 + ["n"] * 9
    # true boundaries 10, 20; predicted 13, 21 -> 3 and 1 frames at 50 Hz = 60 and 20 ms
    np.testing.assert_allclose(boundary_errors_ms(true, pred, 50.0, return_all=True), [60, 20])
    assert boundary_errors_ms(true, pred, 50.0) == pytest.approx(40.0)
    assert np.isnan(boundary_errors_ms(true, ["n"] * 30, 50.0))
    assert np.isnan(boundary_errors_ms(["n"] * 5, ["n"] * 5, 50.0))


def records():
    recs = []
    for protocol in ("pooled", "leave-one-actor-out"):
        for annotator, pred in (("hmm", PRED), ("discriminative", TRUE)):
            for actor in ("A0", "A1"):
                recs.append({"protocol": protocol, "annotator": annotator, "actor": actor,
                             "take": f"{actor}_SE_joy", "true": TRUE, "pred": pred,
                             "rate": 50.0})
    return recs


def test_evaluate_groups_by_protocol_and_annotator():
    res = evaluate(records(), labels=LABELS)
    assert set(res["results"]) == {"pooled", "leave-one-actor-out"}
    hmm = res["results"]["pooled"]["hmm"]
    assert hmm["frame"]["accuracy"] == pytest.approx(5 / 8)
    assert hmm["frame"]["n_frames"] == 16 and hmm["n_takes"] == 2
    assert hmm["per_actor"]["A1"]["accuracy"] == pytest.approx(5 / 8)
    single = segmental_f1(TRUE, PRED, 50.0)
    assert hmm["segmental"]["tp"] == 2 * single["tp"]
    assert hmm["confusion"]["counts"].to_numpy().sum() == 16
    perfect = res["results"]["pooled"]["discriminative"]
    assert perfect["frame"]["accuracy"] == 1.0 and perfect["segmental"]["f1"] == 1.0
    assert perfect["boundary"]["median_ms"] == 0.0
    with pytest.raises(ValueError, match="lacks"):
        evaluate([{"protocol": "pooled"}])


def test_write_evaluation_writes_tables_figures_and_json(tmp_path):
    res = evaluate(records(), labels=LABELS)
    files = write_evaluation(res, tmp_path / "evaluation", tmp_path / "reports" / "metrics.json")
    assert all(p.exists() for p in files)
    d = tmp_path / "evaluation" / "leave-one-actor-out" / "hmm"
    counts = pd.read_csv(d / "confusion_counts.csv", index_col=0)
    assert counts.loc["joy", "anger"] == 2 and counts.loc["anger", "(none)"] == 2
    norm = pd.read_csv(d / "confusion_normalised.csv", index_col=0)
    assert norm.loc["neutral", "neutral"] == pytest.approx(2 / 3, rel=1e-5)
    pc = pd.read_csv(d / "per_class.csv", index_col=0)
    assert pc.loc["anger", "f1"] == pytest.approx(0.5)
    for png in ("confusion.png", "per_class_f1.png"):
        assert (d / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = pd.read_csv(tmp_path / "evaluation" / "summary.csv")
    assert len(summary) == 4
    metrics = json.loads((tmp_path / "reports" / "metrics.json").read_text())
    m = metrics["results"]["pooled"]["hmm"]
    assert m["frame"]["accuracy"] == pytest.approx(5 / 8)
    assert m["confusion"]["counts"]["columns"] == [*LABELS, "(none)"]
    assert not list(tmp_path.rglob("*.part-*"))  # no temporary left behind
