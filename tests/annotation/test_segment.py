"""IE segmentation: state mapping, phases, invalid frames, scoring."""

from __future__ import annotations

import numpy as np
import pytest
from synth_annotation import make_corpus

from lsfcorpus.annotation.segment import (
    activation,
    dwell_prior,
    manual_to_binary,
    map_states,
    match_boundaries,
    min_duration_viterbi,
    phase_to_binary,
    score_segmentation,
    segment_take,
    smooth_features,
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


# --------------------------------------------------------------------------- frame noise
def noisy_ie_take(seed, rate=200.0, n_shapes=12, n_markers=10, reps=4, noise=0.2):
    """An IE-like take whose coefficient noise is white in time and correlated across shapes.

    The noise is white marker noise passed through a least-squares solve (as the real
    pipeline's), scaled to ``noise`` per coefficient; 4 shapes carry the expression, the
    others only noise. Manual boundaries sit at the middle of each 0.4 s ramp.
    """
    rng = np.random.default_rng(seed)
    proto = np.zeros(n_shapes)
    proto[:4] = rng.uniform(0.5, 0.9, 4)
    plan = []
    for _ in range(reps):
        plan += [("neutral", rng.uniform(1.0, 1.4)), ("joy", rng.uniform(1.0, 1.4))]
    plan.append(("neutral", 1.0))
    parts, labels = [], []
    prev, prev_label = np.zeros(n_shapes), None
    for label, hold in plan:
        target = proto * rng.uniform(0.8, 1.0) if label == "joy" else np.zeros(n_shapes)
        if prev_label is not None:
            n = int(0.4 * rate)
            t = np.linspace(0.0, 1.0, n)[:, None]
            parts.append(prev + (target - prev) * t * t * (3 - 2 * t))
            labels += [prev_label] * (n // 2) + [label] * (n - n // 2)
        n = int(hold * rate)
        parts.append(np.repeat(target[None], n, axis=0))
        labels += [label] * n
        prev, prev_label = target, label
    X = np.concatenate(parts)
    solve = np.linalg.pinv(rng.normal(size=(3 * n_markers, n_shapes)))
    E = rng.normal(size=(len(X), 3 * n_markers)) @ solve.T
    return X + E * (noise / E.std(axis=0)), np.array(labels, dtype=object)


def phase_changes(phase):
    p = np.asarray(phase, dtype=object)
    return int(np.count_nonzero(p[1:] != p[:-1]))


def test_noisy_take_flickers_frame_by_frame_and_not_with_smoothing_and_min_duration():
    X, manual = noisy_ie_take(seed=1)
    reps = 4  # neutral -> transition -> peak -> transition -> neutral, per repetition
    old = segment_take(X, n_mix=4, seed=0, n_iter=20, rate=200.0, smooth_s=0.0,
                       min_duration_s=0.0)
    new = segment_take(X, n_mix=4, seed=0, n_iter=20, rate=200.0)
    # the per-frame model: hundreds of state changes for 16 true phase changes
    assert old.n_state_changes > 20 * 4 * reps
    assert phase_changes(old.phase) > 20 * 4 * reps
    # with the defaults: about the true number of phase changes, and a sticky transmat
    assert 4 * reps <= new.n_state_changes <= 6 * reps
    assert phase_changes(new.phase) == new.n_state_changes
    assert np.diag(np.array(new.transmat)).min() > 0.95
    score = score_segmentation(new.phase, manual, 200.0)
    assert score["n_pred_segments"] == score["n_true_segments"] == 2 * reps + 1
    assert score["boundary_f1"] == 1.0
    assert score["median_boundary_error_ms"] < 100.0
    assert score["accuracy"] > 0.97
    # what was used is recorded
    s = new.settings
    assert s["rate"] == 200.0 and not s["rate_assumed"]
    assert (s["smooth_s"], s["smooth_sigma_frames"]) == (0.02, pytest.approx(4.0))
    assert (s["min_duration_s"], s["min_duration_frames"]) == (0.1, 20)
    assert s["dwell_prior_s"] == 0.0 and s["n_mix"] == 4
    assert old.settings["min_duration_frames"] == 1


def test_min_duration_is_rate_independent_and_no_run_is_shorter():
    X, _ = noisy_ie_take(seed=2)
    seg = segment_take(X[::2], n_mix=3, seed=0, n_iter=15, rate=100.0, min_duration_s=0.3)
    assert seg.settings["min_duration_frames"] == 30
    assert seg.settings["smooth_sigma_frames"] == pytest.approx(2.0)
    run_lengths = np.diff(np.flatnonzero(np.diff(np.concatenate([[-2], seg.state, [-2]]))))
    assert run_lengths[1:-1].min() >= 30  # the first and last runs may be cut by the edges
    # with decimation the minimum is counted in decoded frames
    seg2 = segment_take(X, n_mix=3, seed=0, n_iter=15, rate=200.0, min_duration_s=0.3,
                        frame_step=3)
    assert seg2.settings["min_duration_frames"] == 20


def test_missing_rate_is_assumed_and_reported():
    X, _ = noisy_ie_take(seed=3, reps=2)
    seg = segment_take(X, n_mix=2, seed=0, n_iter=5)
    assert seg.settings["rate_assumed"] and seg.settings["rate"] == 200.0
    assert any("no frame rate given" in w for w in seg.warnings)
    with pytest.raises(ValueError, match="min_duration_s"):
        segment_take(X, n_mix=2, rate=200.0, min_duration_s=-1.0)
    with pytest.raises(ValueError, match="rate"):
        segment_take(X, n_mix=2, rate=0.0)


def test_dwell_prior_fit_is_monotone_in_the_posterior_and_sticky():
    X, _ = noisy_ie_take(seed=4, reps=3)
    seg = segment_take(X, n_mix=2, seed=0, n_iter=25, rate=200.0, smooth_s=0.0,
                       min_duration_s=0.0, dwell_s=2.0, dwell_prior_s=50.0)
    assert seg.status in ("converged", "max_iter")  # not "falling": the posterior is monitored
    h = np.array(seg.history)
    assert (np.diff(h) >= -1e-8 * np.abs(h[1:])).all()
    ll = np.array(seg.model.log_likelihood_history_)
    # the monitored objective is log-likelihood + sum (alpha - 1) log A (negative here)
    alpha = dwell_prior(3, 2.0 * 200.0, 50.0 * 200.0)
    prior_now = float(((alpha - 1) * np.log(seg.model.transmat_)).sum())
    assert seg.model.log_prior() == pytest.approx(prior_now)
    assert (h - ll < 0).all()
    assert h[-1] - ll[-1] == pytest.approx(prior_now, rel=1e-3)  # parameters have settled
    assert seg.log_likelihood == ll[-1] != h[-1]
    assert seg.settings["dwell_prior_frames"] == pytest.approx(50.0 * 200.0)
    # a prior of 10,000 pseudo-transitions of mean dwell 400 frames: self-transitions near it
    assert np.diag(np.array(seg.transmat)).min() > 0.99


def test_dwell_prior_rows():
    a = dwell_prior(3, 100.0, 1000.0)
    assert a.shape == (3, 3)
    np.testing.assert_allclose(np.diag(a), 1 + 1000 * 0.99)
    np.testing.assert_allclose(a[0, 1:], 1 + 1000 * 0.005)
    np.testing.assert_allclose(dwell_prior(3, 100.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="more than one frame"):
        dwell_prior(3, 1.0, 10.0)


# --------------------------------------------------------------------------- smoothing
def test_smooth_features_keeps_gaps_and_does_not_leak_across_them():
    F = np.zeros((40, 2))
    F[10, 0] = 1.0
    F[20:23] = np.nan
    F[30:, 1] = 5.0  # a step after the gap
    S = smooth_features(F, rate=100.0, sigma_s=0.02)
    assert np.isnan(S[20:23]).all() and np.isfinite(np.delete(S, range(20, 23), 0)).all()
    np.testing.assert_allclose(S[:20, 1], 0.0)  # the step does not reach across the gap
    assert S[10, 0] == pytest.approx(1 / (np.sqrt(2 * np.pi) * 2), rel=0.02)  # sigma 2 frames
    assert S[:20, 0].sum() == pytest.approx(1.0)  # kernel mass preserved away from edges
    np.testing.assert_array_equal(smooth_features(F, 100.0, 0.0), F)
    # the kernel is in seconds: a 5 Hz sine is damped by exp(-2 pi^2 sigma^2 f^2) at any rate
    gain = np.exp(-2 * np.pi ** 2 * 0.03 ** 2 * 5.0 ** 2)
    for rate in (100.0, 200.0, 1000.0):
        t = np.arange(int(2 * rate)) / rate
        out = smooth_features(np.sin(2 * np.pi * 5 * t)[:, None], rate, 0.03)[:, 0]
        inner = slice(int(0.3 * rate), int(1.7 * rate))
        np.testing.assert_allclose(out[inner], gain * np.sin(2 * np.pi * 5 * t[inner]),
                                   atol=0.01)
    assert F[10, 0] == 1.0  # input unchanged


@pytest.mark.parametrize("sigma_s", [0.004, 0.02, 0.25, 3.0])
def test_smooth_features_is_scipy_gaussian_filter_run_by_run(rng, sigma_s):
    """The NumPy filter equals scipy's gaussian_filter1d (mode 'nearest') on each valid run,
    including runs shorter than the kernel."""
    from scipy.ndimage import gaussian_filter1d

    F = rng.normal(size=(3000, 7))
    F[[0, 400, 401, 2995]] = np.nan
    F[1000:1003, 2] = np.nan  # one missing feature invalidates the frame
    S = smooth_features(F, rate=200.0, sigma_s=sigma_s)
    invalid = ~np.isfinite(F).all(axis=1)
    np.testing.assert_array_equal(S[invalid], F[invalid])  # invalid frames left as they are
    assert np.isfinite(S[~invalid]).all()
    edges = np.flatnonzero(np.diff(np.concatenate([[1], invalid.astype(int), [1]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ref = gaussian_filter1d(F[a:b], sigma_s * 200.0, axis=0, mode="nearest")
        np.testing.assert_allclose(S[a:b], ref, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- decoding
def brute_force_min_duration(startprob, transmat, lp, d):
    """Best path by enumeration, scored as the expanded chain scores it."""
    n, k = lp.shape
    best, best_path = -np.inf, None
    for code in range(k ** n):
        path = [(code // k ** i) % k for i in range(n)]
        change = [i for i in range(1, n) if path[i] != path[i - 1]]
        starts, stops = [0, *change], [*change, n]
        lengths = [b - a for a, b in zip(starts, stops, strict=True)]
        if any(L < d for L in lengths[1:-1]):
            continue
        score = np.log(startprob[path[0]] / d) + lp[np.arange(n), path].sum()
        for r, (a, L) in enumerate(zip(starts, lengths, strict=True)):
            s = path[a]
            # a run of L frames takes d - 1 forced steps, then L - d self-loops (the first
            # run may start inside the chain, the last end inside it: no self-loop if L < d)
            score += max(L - d, 0) * np.log(transmat[s, s])
            if r < len(lengths) - 1:
                score += np.log(transmat[s, path[stops[r]]])
        if score > best:
            best, best_path = score, path
    return best, best_path


@pytest.mark.parametrize("d", [1, 2, 3])
def test_min_duration_viterbi_against_enumeration(d):
    rng = np.random.default_rng(d)
    n, k = 7, 2
    startprob = np.array([0.6, 0.4])
    transmat = np.array([[0.7, 0.3], [0.4, 0.6]])
    for _ in range(5):
        lp = np.log(rng.dirichlet(np.ones(k), size=n))
        lp_best, path = min_duration_viterbi(startprob, transmat, lp, d)
        ref, ref_path = brute_force_min_duration(startprob, transmat, lp, d)
        assert lp_best == pytest.approx(ref)
        assert path.tolist() == ref_path


def test_min_duration_one_is_plain_viterbi():
    X, _ = noisy_ie_take(seed=5, reps=2)
    seg = segment_take(X, n_mix=2, seed=0, n_iter=10, rate=200.0, min_duration_s=0.0)
    from lsfcorpus.annotation.features import fit_feature_scaler

    F = smooth_features(fit_feature_scaler([X], standardise=False).transform(X), 200.0, 0.02)
    _, ref = seg.model.decode(F)
    np.testing.assert_array_equal(seg.state, ref)
    lp = seg.model._compute_log_likelihood(F)
    _, via_chain = min_duration_viterbi(seg.model.startprob_, seg.model.transmat_, lp,
                                        [1, 1, 1])
    np.testing.assert_array_equal(via_chain, ref)


# --------------------------------------------------------------------------- the metric
def test_boundary_matching_is_one_to_one_and_maximal():
    t, p = match_boundaries(np.array([10, 14]), np.array([12, 16]), 3)
    # nearest-first would pair 14 with 12 and leave 10 alone; the optimum pairs both
    assert sorted(zip(t.tolist(), p.tolist(), strict=True)) == [(0, 0), (1, 1)]
    t, p = match_boundaries(np.array([10, 12]), np.array([11]), 5)  # one prediction, two truths
    assert t.size == p.size == 1
    t, p = match_boundaries(np.array([10]), np.array([30]), 5)
    assert t.size == 0
    assert match_boundaries(np.array([]), np.array([1, 2]), 5)[0].size == 0


def test_score_segmentation_penalises_flicker():
    rate = 100.0
    manual = np.array(["neutral"] * 50 + ["joy"] * 50 + ["neutral"] * 50, dtype=object)
    clean = np.array(["neutral"] * 52 + ["peak"] * 50 + ["neutral"] * 48, dtype=object)
    flicker = clean.copy()
    for b in (52, 102):  # 3 one-frame excursions beside each true boundary
        for off in (-6, -4, 3):
            flicker[b + off] = "peak" if flicker[b + off] == "neutral" else "neutral"
    c = score_segmentation(clean, manual, rate)
    f = score_segmentation(flicker, manual, rate)
    # frame accuracy and nearest-boundary distance barely see the flicker ...
    assert c["accuracy"] == pytest.approx(146 / 150) and f["accuracy"] > 0.9
    assert f["nearest_boundary_error_ms"] <= c["nearest_boundary_error_ms"] == 20.0
    # ... the one-to-one figures do
    assert (c["n_boundaries"], c["n_pred_boundaries"], c["n_matched_boundaries"]) == (2, 2, 2)
    assert c["boundary_f1"] == 1.0 and c["segment_count_ratio"] == 1.0
    assert c["segmental_f1"] == 1.0 and c["median_boundary_error_ms"] == 20.0
    assert f["n_pred_boundaries"] == 2 + 2 * 6
    assert f["n_matched_boundaries"] == 2 and f["n_unmatched_pred_boundaries"] == 12
    assert f["boundary_precision"] == pytest.approx(2 / 14)
    assert f["boundary_recall"] == 1.0
    assert f["boundary_f1"] == pytest.approx(2 * (2 / 14) / (2 / 14 + 1))
    assert f["segment_count_ratio"] == pytest.approx(15 / 3)
    assert f["segmental_f1"] < 0.5
    # a boundary far off is a miss plus a spurious one, not a 400 ms "error"
    late = np.array(["neutral"] * 90 + ["peak"] * 10 + ["neutral"] * 50, dtype=object)
    s = score_segmentation(late, manual, rate, tolerance_s=0.2)
    assert (s["n_matched_boundaries"], s["n_missed_boundaries"],
            s["n_unmatched_pred_boundaries"]) == (1, 1, 1)
    assert s["median_boundary_error_ms"] == 0.0 and s["nearest_boundary_error_ms"] == 200.0
