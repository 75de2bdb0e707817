"""IE segmentation by repetitions (issue 14, 5): weak repetitions are peaks; a take without
expression gets no peak frame and says so."""

from __future__ import annotations

import numpy as np

from lsfcorpus.annotation.segment import find_peaks, score_segmentation, segment_take

RATE = 100.0


def _take(rng, heights, n_shapes=6):
    """Neutral 1 s, then per repetition a 0.3 s ramp, 0.8 s hold, 0.3 s ramp, 1 s neutral."""
    direction = np.abs(rng.normal(size=n_shapes))
    direction /= np.linalg.norm(direction)
    level, manual = [np.zeros(100)], [np.full(100, "neutral", dtype=object)]
    ramp = np.sin(np.linspace(0, np.pi / 2, 30)) ** 2
    for h in heights:
        up = np.concatenate([ramp, np.ones(80), ramp[::-1]]) * h
        level += [up, np.zeros(100)]
        m = np.full(up.size, "joy", dtype=object)
        m[:15], m[-15:] = "neutral", "neutral"  # boundaries at mid-ramp
        manual += [m, np.full(100, "neutral", dtype=object)]
    lv = np.concatenate(level)
    X = np.clip(lv[:, None] * direction + rng.normal(0, 0.01, (lv.size, n_shapes)), 0, None)
    return X, np.concatenate(manual), lv


def test_weak_repetitions_are_peaks(rng):
    X, manual, lv = _take(rng, [1.0, 0.9, 0.3, 1.0, 0.25])
    phase, info = find_peaks(X, lv < 0.01, RATE)
    assert info["n_repetitions"] == 5
    for a in np.flatnonzero(np.diff((lv > 0).astype(int)) == 1):  # every repetition's hold
        assert (phase[a + 40:a + 100] == "peak").all()
    assert (phase[lv == 0] == "neutral").mean() > 0.95
    score = score_segmentation(phase, manual, RATE)
    assert score["accuracy"] > 0.95


def test_neutral_take_has_no_peak(rng):
    X = np.clip(rng.normal(0.02, 0.01, (1500, 6)), 0, None)
    phase, info = find_peaks(X, np.ones(1500, bool), RATE)
    assert info["n_repetitions"] == 0 and not (phase == "peak").any()
    seg = segment_take(X, n_mix=2, n_iter=10, seed=0, rate=RATE, peaks="repetitions")
    assert not (seg.phase == "peak").any()
    assert any("no peak found" in w for w in seg.warnings)
    old = segment_take(X, n_mix=2, n_iter=10, seed=0, rate=RATE, peaks="states")
    assert (old.phase == "peak").sum() > 50  # the paper reading invents peak frames


def test_segment_take_repetitions_mode(rng):
    X, manual, _ = _take(rng, [1.0, 0.3, 0.9, 0.35, 1.0])
    X[500:510] = np.nan
    seg = segment_take(X, n_mix=2, n_iter=15, seed=0, rate=RATE, peaks="repetitions")
    assert seg.settings["peaks"]["n_repetitions"] == 5
    assert seg.phase[505] is None
    assert score_segmentation(seg.phase, manual, RATE)["accuracy"] > 0.9
