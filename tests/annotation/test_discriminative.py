"""The discriminative annotator: classifier posteriors, sticky smoothing, invalid frames."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.linear_model import LogisticRegression
from synth_annotation import make_corpus

from lsfcorpus.annotation.discriminative import (
    annotate_discriminative,
    sticky_transmat,
    train_discriminative,
)
from lsfcorpus.annotation.evaluate import frame_scores


def blobs(rng, n=150):
    """Three classes in 4-D, one sequence per class."""
    centres = {"neutral": np.zeros(4), "joy": np.array([2.0, 0, 0, 0]),
               "fear": np.array([0, 2.0, 0, 0])}
    X = [c + rng.normal(0, 0.7, (n, 4)) for c in centres.values()]
    y = [np.full(n, k, dtype=object) for k in centres]
    return X, y


@pytest.mark.parametrize("method", ["lda", "logistic"])
def test_log_proba_matches_sklearn(rng, method):
    X, y = blobs(rng)
    m = train_discriminative(X, y, method=method)
    F = m.scaler.transform(np.concatenate(X))
    ycat = np.concatenate(y).astype(str)
    clf = (LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto") if method == "lda"
           else LogisticRegression(max_iter=1000)).fit(F, ycat)
    ref = clf.predict_log_proba(F)[:, [list(clf.classes_).index(c) for c in m.classes]]
    np.testing.assert_allclose(m.log_proba(F), ref, atol=1e-8)
    assert m.classes == ["fear", "joy", "neutral"]
    assert m.n_train == {"fear": 150, "joy": 150, "neutral": 150}


def test_binary_case(rng):
    X, y = blobs(rng)
    m = train_discriminative(X[:2], y[:2])
    F = m.scaler.transform(np.concatenate(X[:2]))
    clf = LinearDiscriminantAnalysis(solver="lsqr", shrinkage="auto").fit(
        F, np.concatenate(y[:2]).astype(str))
    np.testing.assert_allclose(np.exp(m.log_proba(F)), clf.predict_proba(F), atol=1e-10)


def test_smoothing_removes_isolated_flips_and_respects_invalid_frames(rng):
    X, y = blobs(rng)
    m = train_discriminative(X, y, prob_out=0.01)
    seq = np.concatenate([np.zeros((40, 4)), np.tile([2.0, 0, 0, 0], (40, 1))])
    seq += rng.normal(0, 0.2, seq.shape)
    seq[20] = [2.0, 0, 0, 0]  # one joy-looking frame inside neutral
    seq[60:62] = np.nan
    raw = annotate_discriminative(m, seq, smooth=False)
    smooth = annotate_discriminative(m, seq)
    assert raw.label[20] == "joy"
    truth = ["neutral"] * 40 + ["joy"] * 40
    keep = np.r_[0:60, 62:80]
    assert smooth.label[keep].tolist() == [truth[i] for i in keep]
    assert smooth.label[60:62].tolist() == [None, None]
    assert np.isnan(smooth.confidence[60:62]).all() and (smooth.state[60:62] == -1).all()
    assert ((smooth.confidence[keep] > 0) & (smooth.confidence[keep] <= 1 + 1e-12)).all()
    assert smooth.n_runs == 2


def test_sticky_transmat_rows():
    A = sticky_transmat(4, 0.03)
    np.testing.assert_allclose(A.sum(1), 1.0)
    assert A[0, 0] == pytest.approx(0.97) and A[0, 1] == pytest.approx(0.01)


def test_training_labels_exclude_transition_and_none(rng):
    X, y = blobs(rng)
    y[0] = y[0].copy()
    y[0][:50] = "transition"
    y[0][50:60] = None
    m = train_discriminative(X, y)
    assert m.n_train["neutral"] == 90
    with pytest.raises(ValueError, match="at least 2 classes"):
        train_discriminative(X[:1], y[:1])
    with pytest.raises(ValueError, match="method"):
        train_discriminative(X, y, method="svm")


def test_high_accuracy_on_synthetic_takes():
    takes = make_corpus(seed=5, actors=2, reps=3)
    ie = [t for t in takes if t.kind == "IE"]
    se = [t for t in takes if t.kind == "SE"]
    m = train_discriminative([t.X for t in ie], [t.manual for t in ie], frame_step=2)
    true = np.concatenate([t.manual for t in se])
    pred = np.concatenate([annotate_discriminative(m, t.X).label for t in se])
    assert frame_scores(true, pred)["accuracy"] > 0.9
