"""Viterbi labels and confidences from the composite model, on sequences with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation.composite import build_composite
from lsfcorpus.annotation.decode import annotate, label_posteriors
from lsfcorpus.annotation.features import FeatureScaler
from lsfcorpus.annotation.gmmhmm import make_model


def one_state(mean: float, var: float = 0.25):
    return make_model(np.ones(1), np.ones((1, 1)), np.ones((1, 1)),
                      np.array([[[mean]]]), np.array([[[var]]]))


@pytest.fixture
def composite():
    models = {"neutral_joy": one_state(0.0), "joy": one_state(3.0),
              "neutral_anger": one_state(0.0), "anger": one_state(-3.0)}
    return build_composite(models, prob_out=0.01)


def sequence(rng):
    x = np.concatenate([np.zeros(20), np.full(20, 3.0), np.full(20, -3.0)])
    x = x + rng.normal(0, 0.1, x.size)
    truth = np.array(["neutral"] * 20 + ["joy"] * 20 + ["anger"] * 20, dtype=object)
    return x[:, None], truth


def test_viterbi_labels_known_answer(rng, composite):
    X, truth = sequence(rng)
    X[10, 0] = 1.7  # closer to joy than to neutral, but a one-frame switch costs more
    ann = annotate(composite, X)
    assert ann.label.tolist() == truth.tolist()
    per_frame = composite.state_label[np.argmax(composite.model._compute_log_likelihood(X), 1)]
    assert per_frame[10] == "joy"  # the frame alone says joy; the path says neutral
    assert ann.confidence[10] < ann.confidence[5]
    ok = np.r_[0:9, 12:19, 22:39, 42:60]
    assert (ann.confidence[ok] > 0.99).all()
    assert set(ann.class_name[:20]) <= {"neutral_joy", "neutral_anger"}
    assert ann.n_runs == 1 and np.isfinite(ann.log_likelihood)


def test_confidence_sums_over_all_neutral_classes(rng, composite):
    """neutral_joy and neutral_anger emit identically: each class gets about half the
    posterior, the label 'neutral' all of it."""
    X, _ = sequence(rng)
    from lsfcorpus.annotation.gmmhmm import viterbi_with_posteriors

    _, _, post, _ = viterbi_with_posteriors(composite.model, X)
    assert 0.2 < post[5, 0] < 0.8  # neutral_joy alone
    ann = annotate(composite, X)
    assert ann.confidence[5] > 0.99
    lp = label_posteriors(post, np.array([0, 1, 0, 2]), 3)
    np.testing.assert_allclose(lp.sum(axis=1), 1.0)


def test_invalid_frames_are_not_labelled_and_split_the_take(rng, composite):
    X, truth = sequence(rng)
    X[28:31] = np.nan
    ann = annotate(composite, X)
    assert ann.label[28:31].tolist() == [None] * 3
    assert (ann.state[28:31] == -1).all() and np.isnan(ann.confidence[28:31]).all()
    keep = np.r_[0:28, 31:60]
    assert ann.label[keep].tolist() == truth[keep].tolist()
    assert ann.n_runs == 2


def test_frame_step_and_lengths(rng, composite):
    X, truth = sequence(rng)
    ann = annotate(composite, X, frame_step=2)
    assert ann.label.tolist() == truth.tolist()
    ann = annotate(composite, X, lengths=[30, 30])
    assert ann.n_runs == 2 and ann.label.tolist() == truth.tolist()


def test_scaler_is_applied_to_raw_coefficients(rng, composite):
    X, truth = sequence(rng)
    scaler = FeatureScaler(mean=np.array([10.0]), scale=np.array([2.0]),
                           keep=np.array([True]))
    composite.scaler = scaler
    raw = X * 2.0 + 10.0
    a = annotate(composite, raw)
    b = annotate(composite, X, scaled=True)
    assert a.label.tolist() == b.label.tolist() == truth.tolist()
    np.testing.assert_allclose(a.confidence, b.confidence)
    with pytest.raises(ValueError, match="columns"):
        annotate(composite, np.zeros((5, 2)), scaled=True)
