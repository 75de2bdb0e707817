"""Segment-level decoding with label durations learned from IE runs (issue 14, 1)."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation.composite import build_composite
from lsfcorpus.annotation.decode import annotate
from lsfcorpus.annotation.discriminative import annotate_discriminative, train_discriminative
from lsfcorpus.annotation.durations import (
    DurationModel,
    duration_decode,
    learn_durations,
    phase_runs_s,
)
from lsfcorpus.annotation.evaluate import label_runs
from lsfcorpus.annotation.gmmhmm import make_model
from lsfcorpus.annotation.persist import load_model, save_model


def test_learn_durations_minimum_and_tail():
    d = learn_durations({"joy": [1.0, 2.0, 3.0] * 4, "neutral": [0.4] * 5}, 50.0,
                        min_fraction=0.5, quantile=10.0)
    assert d.labels == ["joy", "neutral"]
    # joy: p10 of the runs is 1.0 s -> 0.5 s = 25 frames; neutral 0.2 s = 10 frames
    assert d.min_frames.tolist() == [25, 10]
    # after the minimum the geometric tail has the mean IE length: 1 / (1 - stay) frames
    assert 25 - 1 + 1 / (1 - d.stay[0]) == pytest.approx(2.0 * 50)
    assert d.min_s == {"joy": 0.5, "neutral": 0.2}
    again = DurationModel.from_dict(d.to_dict())
    assert again.min_frames.tolist() == [25, 10] and again.stay == pytest.approx(d.stay)


def test_phase_runs_leave_out_runs_cut_by_the_take_edges():
    ph = np.array(["neutral"] * 3 + ["peak"] * 4 + ["transition"] * 2 + ["neutral"] * 5
                  + ["peak"] * 6 + [None] + ["peak"] * 2, dtype=object)
    runs = phase_runs_s([ph], ["joy"], rate=10.0)
    assert runs == {"joy": [0.4, 0.6], "neutral": [0.5]}


def _flicker_scores(rng):
    """Two labels, 60 frames each, with two 3-frame excursions that favour the other."""
    truth = np.repeat([0, 1], 60)
    s = np.where(truth[:, None] == np.arange(2)[None, :], 0.0, -2.0)
    s = s + rng.normal(0, 0.2, s.shape)
    s[20:23] = [[-6.0, 0.0]] * 3
    s[90:93] = [[0.0, -6.0]] * 3
    return truth, s


def test_duration_decode_removes_fragments_shorter_than_the_minimum(rng):
    truth, s = _flicker_scores(rng)
    short = DurationModel(["a", "b"], np.array([1, 1]), np.array([0.99, 0.99]), 50.0)
    path, post, ll = duration_decode(short, s)
    assert (path[20:23] == 1).all()  # one-frame minimum: the excursion is a segment
    long = DurationModel(["a", "b"], np.array([10, 10]), np.array([0.99, 0.99]), 50.0)
    path, log_post, ll = duration_decode(long, s)
    post = np.exp(log_post)
    assert path.tolist() == truth.tolist()
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert post[21, 0] < post[5, 0] and np.isfinite(ll)
    assert (np.diff(label_runs(path)[0]) >= 10).all()


def one_state(mean: float, var: float = 0.25):
    return make_model(np.ones(1), np.ones((1, 1)), np.ones((1, 1)),
                      np.array([[[mean]]]), np.array([[[var]]]))


@pytest.fixture
def models():
    return {"neutral_joy": one_state(0.0), "joy": one_state(3.0),
            "neutral_anger": one_state(0.0), "anger": one_state(-3.0)}


def _take(rng):
    x = np.concatenate([np.zeros(40), np.full(40, 3.0), np.zeros(40), np.full(40, -3.0)])
    x = x + rng.normal(0, 0.1, x.size)
    x[[15, 16, 17, 18]] = 3.0  # a 4-frame joy excursion inside neutral: the paper keeps it
    truth = np.array(["neutral"] * 40 + ["joy"] * 40 + ["neutral"] * 40 + ["anger"] * 40,
                     dtype=object)
    return x[:, None], truth


def test_composite_duration_mode_and_paper_mode(rng, models, tmp_path):
    X, truth = _take(rng)
    durations = learn_durations({"joy": [2.0], "anger": [2.0], "neutral": [2.0]}, 10.0,
                                min_fraction=0.5)  # 1 s at 10 Hz: 10 frames
    paper = build_composite(models, prob_out=0.01)
    comp = build_composite(models, prob_out=0.01, decoding="duration", durations=durations)
    p = annotate(paper, X)
    assert (p.label[15:19] == "joy").all()  # the paper composite keeps the fragment
    d = annotate(comp, X)
    assert d.label.tolist() == truth.tolist()
    assert annotate(comp, X, decoding="paper").label.tolist() == p.label.tolist()
    assert set(d.class_name[:40]) <= {"neutral_joy", "neutral_anger"}
    np.testing.assert_array_equal(
        np.asarray(comp.state_label, dtype=object)[d.state], d.label)
    assert d.confidence[16] < d.confidence[5]
    save_model(tmp_path / "c.npz", comp)
    back = load_model(tmp_path / "c.npz", inference=True)
    assert back.decoding == "duration" and back.durations.min_frames.tolist() == [10, 10, 10]
    assert annotate(back, X).label.tolist() == truth.tolist()


def test_duration_mode_needs_durations(models):
    with pytest.raises(ValueError, match="needs durations"):
        build_composite(models, decoding="duration")
    with pytest.raises(ValueError, match="no durations"):
        annotate(build_composite(models), np.zeros((5, 1)), decoding="duration")


def test_discriminative_duration_mode(rng, models, tmp_path):
    X, truth = _take(rng)
    y = truth.copy()
    y[15:19] = None
    durations = learn_durations({"joy": [2.0], "anger": [2.0], "neutral": [2.0]}, 10.0)
    m = train_discriminative([X], [y], decoding="duration", durations=durations)
    assert m.decoding == "duration"
    ann = annotate_discriminative(m, X)
    assert ann.label.tolist() == truth.tolist()
    assert (annotate_discriminative(m, X, decoding="paper").label[15:19] == "joy").all()
    save_model(tmp_path / "d.npz", m)
    assert annotate_discriminative(load_model(tmp_path / "d.npz"), X).label.tolist() == (
        truth.tolist())
