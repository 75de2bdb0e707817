"""The neutral reference rule: neutral take, else annotated frames, else quietest IE frames."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.synthesis.neutral import (
    NeutralTake,
    is_neutral_take,
    neutral_reference,
    quietest_frames,
)

M = 12


def _ie_take(rng, neutral, emotion, n_reps=5, rate=100):
    """Neutral holds alternating with ramps to an emotion and its holds, plus noise."""
    seg = []
    truth = []
    for _ in range(n_reps):
        hold_n = int(rng.integers(80, 120))
        seg.append(np.zeros(hold_n))
        truth.append(np.ones(hold_n, bool))
        ramp = 0.5 * (1 - np.cos(np.linspace(0, np.pi, 30)))
        hold_e = int(rng.integers(60, 100))
        w = np.concatenate([ramp, np.ones(hold_e), ramp[::-1]])
        seg.append(w)
        truth.append(np.zeros(w.size, bool))
    w = np.concatenate(seg)
    pos = neutral + w[:, None, None] * (emotion - neutral)
    return pos + 0.05 * rng.normal(size=pos.shape), np.concatenate(truth)


def test_quietest_ie_frames_find_the_neutral(rng):
    neutral = rng.normal(size=(M, 3)) * 40
    takes = []
    for k in range(6):
        emo = neutral + rng.normal(size=(M, 3)) * 6
        pos, _ = _ie_take(rng, neutral, emo)
        if k == 0:
            pos[:, 3] = np.nan  # a marker lost in one take only
        takes.append(NeutralTake(f"emo{k}_IE", "IE", pos))
    takes.append(NeutralTake("joy_SE", "SE", neutral + 9.0 + np.zeros((50, M, 3))))
    ref = neutral_reference(takes)
    assert ref.method == "quietest-ie-frames"
    assert "joy_SE" not in dict(ref.sources)
    assert np.abs(ref.pose - neutral).max() < 0.1  # noise is 0.05 mm
    assert ref.missing.size == 0 and ref.n_frames > 100


def test_quietest_frames_are_the_still_neutral_ones(rng):
    neutral = rng.normal(size=(M, 3)) * 40
    pos, truth = _ie_take(rng, neutral, neutral + rng.normal(size=(M, 3)) * 6, n_reps=6)
    (chosen,) = quietest_frames([pos])
    assert chosen.sum() > 50
    assert truth[chosen].mean() > 0.97


def test_precedence_neutral_take_then_annotation(rng):
    neutral = rng.normal(size=(M, 3)) * 40
    ie, truth = _ie_take(rng, neutral, neutral + 5.0)
    annotated = NeutralTake("joy_IE", "IE", ie, neutral_mask=truth)
    ref = neutral_reference([annotated])
    assert ref.method == "annotated-frames" and ref.n_frames == truth.sum()
    assert np.abs(ref.pose - neutral).max() < 0.05
    other = neutral + 1.0
    take = NeutralTake("actor1_neutral", "other", np.repeat(other[None], 40, axis=0))
    ref = neutral_reference([annotated, take])
    assert ref.method == "neutral-take" and ref.sources == (("actor1_neutral", 40),)
    np.testing.assert_allclose(ref.pose, other)
    assert is_neutral_take("rest", "NEUTRAL") and not is_neutral_take("neutralise", "IE")
    rest = NeutralTake("rest_pose", "other", np.repeat(other[None], 10, axis=0))
    assert neutral_reference([annotated, rest]).method == "annotated-frames"
    ref = neutral_reference([annotated, rest], neutral_take="rest_pose")
    assert ref.method == "neutral-take" and ref.sources == (("rest_pose", 10),)


def test_missing_markers_are_reported_and_bad_input_raises(rng):
    pos = rng.normal(size=(30, M, 3))
    pos[:, 5] = np.nan
    ref = neutral_reference([NeutralTake("n", "neutral", pos)])
    assert ref.missing.tolist() == [5] and np.isnan(ref.pose[5]).all()
    with pytest.raises(InputError, match="no neutral take"):
        neutral_reference([NeutralTake("a", "SE", pos)], fallback_all_takes=False)
    with pytest.raises(InputError, match="same markers"):
        neutral_reference([NeutralTake("a", "IE", pos), NeutralTake("b", "IE", pos[:, :3])])
    with pytest.raises(InputError, match="neutral flag"):
        neutral_reference([NeutralTake("a", "IE", pos, neutral_mask=np.ones(3, bool))])
