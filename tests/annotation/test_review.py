"""The review tier: calibrated posterior and distance to the nearest predicted boundary
(issue 14, 4)."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation.evaluate import calibration
from lsfcorpus.annotation.review import (
    ReviewModel,
    average_review,
    boundary_distance,
    fit_review,
    review_confidence,
    review_flags,
)


def test_boundary_distance_counts_frames_to_the_nearest_label_change():
    d = boundary_distance(["a", "a", "a", "b", "b", None, "b", "c"])
    assert d.tolist() == [2.5, 1.5, 0.5, 0.5, 1.5, 1.5, 0.5, 0.5]  # None is no boundary
    assert np.isinf(boundary_distance(["a"] * 4)).all()


def _offset_takes(rng, n_takes=6, rate=100.0, seg=(150, 300), max_offset=12):
    """Predicted labels whose boundaries sit up to ``max_offset`` frames from the true ones,
    with a confident posterior everywhere (as a duration decoding gives), and a few wrong
    frames that are low-confidence errors of the posterior alone."""
    takes = []
    for _ in range(n_takes):
        labs, truth = [], []
        cur = "neutral"
        for _ in range(12):
            n = int(rng.integers(*seg))
            labs += [cur] * n
            cur = rng.choice(["joy", "fear"]) if cur == "neutral" else "neutral"
        pred = np.array(labs, dtype=object)
        truth = pred.copy()
        b = np.flatnonzero(pred[1:] != pred[:-1]) + 1
        for i in b:  # shift each true boundary by a random offset
            off = int(rng.integers(-max_offset, max_offset + 1))
            if off > 0:
                truth[i:i + off] = pred[i - 1]
            elif off < 0:
                truth[i + off:i] = pred[i]
        conf = np.clip(rng.normal(0.97, 0.02, pred.size), 0.5, 1.0)
        noisy = rng.random(pred.size) < 0.004  # isolated errors the posterior does see
        conf[noisy] = rng.uniform(0.3, 0.5, noisy.sum())
        truth[noisy] = np.where(pred[noisy] == "neutral", "joy", "neutral")
        takes.append((conf, pred, truth, rate))
    return takes


def test_review_holds_the_boundary_errors_the_posterior_misses(rng):
    train = _offset_takes(rng)
    model = fit_review(*map(list, zip(*train, strict=True)), max_fraction=0.15)
    assert model.fitted["fraction"] <= 0.15
    assert model.fitted["error_share"] > 0.8
    assert model.fitted["posterior_error_share"] < 0.5  # the posterior alone does not
    # on other takes, the threshold chosen on these keeps its promise
    test = _offset_takes(rng)
    flagged, wrong = [], []
    for conf, pred, truth, rate in test:
        rc = review_confidence(model, conf, pred, rate)
        flagged.append(rc < model.threshold)
        wrong.append(pred != truth)
    flagged, wrong = np.concatenate(flagged), np.concatenate(wrong)
    assert flagged.mean() <= 0.17
    assert (flagged & wrong).sum() / wrong.sum() > 0.75
    # the review tier scored by evaluate's calibration with these flags
    cal = calibration(np.concatenate([t[2] for t in test]), np.concatenate([t[1] for t in test]),
                      np.concatenate([t[0] for t in test]), review=flagged)
    assert cal["review_rule"] == "boundary"
    assert cal["review_fraction"] == pytest.approx(flagged.mean())
    assert cal["review_error_share"] == pytest.approx((flagged & wrong).sum() / wrong.sum())
    assert cal["posterior_error_share"] < cal["review_error_share"]


def test_review_model_round_trips_and_averages(rng):
    conf, pred, truth, rate = _offset_takes(rng, n_takes=2)[0]
    m = fit_review([conf], [pred], [truth], [rate], max_fraction=0.1)
    back = ReviewModel.from_dict(m.to_dict())
    assert np.allclose(review_confidence(back, conf, pred, rate),
                       review_confidence(m, conf, pred, rate))
    conf_nan = conf.copy()
    conf_nan[:3] = np.nan
    assert np.isnan(review_confidence(m, conf_nan, pred, rate)[:3]).all()
    avg = average_review([m, back])
    assert avg.threshold == pytest.approx(m.threshold) and np.allclose(avg.weights, m.weights)
    assert average_review([]) is None
    with pytest.raises(ValueError, match="max_fraction"):
        fit_review([conf], [pred], [truth], [rate], max_fraction=0.0)


def test_a_take_without_errors_falls_back_to_the_posterior():
    pred = np.array(["joy"] * 50 + ["neutral"] * 50, dtype=object)
    conf = np.linspace(0.6, 1.0, 100)
    m = fit_review([conf], [pred], [pred.copy()], [50.0], max_fraction=0.1)
    rc = review_confidence(m, conf, pred, 50.0)
    assert np.all(np.diff(rc[:50]) > 0)  # ordered by the posterior alone
    assert (rc < m.threshold).sum() <= 10


def test_flags_keep_at_most_max_fraction_of_a_take_with_dense_boundaries(rng):
    model = fit_review(*map(list, zip(*_offset_takes(rng), strict=True)), max_fraction=0.15)
    # a take switching label four times as often as the ones the threshold was chosen on
    conf, pred, _, rate = _offset_takes(rng, n_takes=1, seg=(40, 75))[0]
    rc = review_confidence(model, conf, pred, rate)
    assert (rc < model.threshold).mean() > 0.2  # the threshold alone would flag too many
    flags = review_flags(model, rc)
    assert flags.sum() == int(np.floor(0.15 * rc.size))
    assert rc[flags].max() <= rc[~flags].min()  # the lowest review confidences
    rc[:10] = np.nan
    assert not review_flags(model, rc)[:10].any()
