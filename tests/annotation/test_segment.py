"""IE segmentation: state mapping, phases, invalid frames, scoring."""

from __future__ import annotations

import numpy as np
import pytest
from synth_annotation import make_corpus

from lsfcorpus.annotation.segment import (
    activation,
    manual_to_binary,
    map_states,
    phase_to_binary,
    score_segmentation,
    segment_take,
)
from lsfcorpus.annotation.train import TrainingError


def test_map_states_orders_by_activation():
    state = np.array([2, 2, 1, 1, 0, 0, -1])
    act = np.array([0.0, 0.1, 0.9, 0.7, 0.4, 0.5, 99.0])  # -1 (invalid) is ignored
    mapping, mean = map_states(state, act, 3)
    assert mapping == {0: "transition", 1: "peak", 2: "neutral"}
    assert mean[1] == pytest.approx(0.8) and mean[2] == pytest.approx(0.05)
    # an unvisited state is transition; with 4 states two are transition
    mapping, mean = map_states(np.array([0, 0, 3, 3, 1]), np.array([.2, .2, .9, .9, .5]), 4)
    assert mapping == {0: "neutral", 1: "transition", 2: "transition", 3: "peak"}
    assert np.isnan(mean[2])


def test_activation_is_mean_absolute_coefficient():
    X = np.array([[0.0, 0.2, -0.2, 0.4], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_allclose(activation(X), [0.2, 1.0])


def test_phase_to_binary_splits_transitions_in_the_middle():
    phase = np.array(["neutral", "transition", "transition", "transition", "transition", "peak",
                      "transition", "peak", None, "transition", "neutral"], dtype=object)
    out = phase_to_binary(phase)
    assert out.tolist() == ["neutral", "neutral", "neutral", "expressive", "expressive",
                            "expressive", "expressive", "expressive", None, "neutral",
                            "neutral"]


def test_score_segmentation_on_a_hand_made_case():
    manual = np.array([None] + ["neutral"] * 5 + ["joy"] * 6 + ["neutral"] * 4, dtype=object)
    phase = np.array(["neutral"] * 5 + ["transition", "transition"] + ["peak"] * 4
                     + ["neutral"] * 2 + ["peak"] + [None, "neutral"], dtype=object)
    s = score_segmentation(phase, manual, rate=100.0)
    # scored: frames 1-4 (neutral/neutral ok), 7-10 (peak/joy ok), 11 (neutral vs joy: wrong),
    # 12 (neutral ok), 13 (peak vs neutral: wrong), 15 (neutral ok); 14 invalid
    assert s["n_scored"] == 12 and s["n_transition"] == 2 and s["n_invalid"] == 1
    assert s["accuracy"] == pytest.approx(10 / 12)
    assert s["n_unannotated"] == 1
    # true boundaries at 6 and 12; predicted (transition 5-6 split at 6): 6, 11, 13, 14
    assert s["n_boundaries"] == 2
    assert s["median_boundary_error_ms"] == pytest.approx(5.0)  # errors 0 and 10 ms
    assert manual_to_binary(manual)[[0, 1, 6]].tolist() == [None, "neutral", "expressive"]


def test_segment_take_finds_neutral_and_peak(rng):
    take = next(t for t in make_corpus(seed=3, actors=1) if t.kind == "IE")
    X = take.X.copy()
    X[100:104] = np.nan
    seg = segment_take(X, n_states=3, n_mix=3, seed=0, n_iter=40)
    assert seg.phase[100:104].tolist() == [None] * 4
    assert (seg.state[100:104] == -1).all()
    assert set(seg.state_map.values()) == {"neutral", "transition", "peak"}
    acts = seg.activation
    neutral = next(s for s, p in seg.state_map.items() if p == "neutral")
    peak = next(s for s, p in seg.state_map.items() if p == "peak")
    assert acts[neutral] == min(acts.values()) and acts[peak] == max(acts.values())
    score = score_segmentation(seg.phase, take.manual, take.rate)
    assert score["accuracy"] > 0.95
    assert score["median_boundary_error_ms"] <= 100.0
    assert seg.status in ("converged", "max_iter")
    # the same with decimation: phases held over skipped frames
    seg2 = segment_take(X, n_states=3, n_mix=3, seed=0, n_iter=40, frame_step=2)
    assert score_segmentation(seg2.phase, take.manual, take.rate)["accuracy"] > 0.95


def test_segment_take_refuses_a_take_without_valid_frames():
    X = np.full((50, 4), np.nan)
    with pytest.raises(TrainingError, match="valid frames"):
        segment_take(X)
    with pytest.raises(TrainingError, match="constant"):
        segment_take(np.zeros((50, 4)))
