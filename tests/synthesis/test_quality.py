"""Per-take, per-mode quality metrics and the mode comparison table."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lsfcorpus.synthesis.quality import (
    compare_modes,
    mark_default,
    marker_quality,
    marker_residual_mm,
    marker_residuals,
    peak_frame,
    solve_quality,
)
from lsfcorpus.synthesis.solve import MODES, SolveParams


@pytest.fixture
def take(toy, rng):
    v, _, deltas, markers = toy
    rest, basis = v[markers], deltas[:, markers]
    X = rng.uniform(0, 1, (30, basis.shape[0]))
    targets = rest + np.einsum("fb,bmc->fmc", X, basis)
    return rest, basis, X, targets


def test_metrics_on_known_answers(take, rng):
    rest, basis, X, targets = take
    G = np.diag(np.arange(1.0, basis.shape[0] + 1))
    p = SolveParams()
    q = solve_quality(X, X, targets, rest, basis, G, p)
    assert q["coef_rmse"] == 0.0 and q["marker_residual_mm"] < 1e-12
    assert q["fraction_outside"] == 0.0
    assert q["thinshell_energy"] == pytest.approx(np.mean(np.sum(X**2 * np.diag(G), axis=1)))
    Y = X.copy()
    Y[:, 0] += 0.5  # some outside [0, 1], a known error, a known marker offset
    Y[2] = np.nan  # an invalid frame is left out
    t = targets.copy()
    t[0, 1] = np.nan
    q = solve_quality(Y, X, t, rest, basis, None, p)
    assert q["n_valid"] == 29 and np.isnan(q["thinshell_energy"])
    assert q["coef_rmse"] == pytest.approx(0.5 / np.sqrt(basis.shape[0]))
    assert q["fraction_outside"] == pytest.approx(np.mean(np.delete(X[:, 0], 2) > 0.5)
                                                  / basis.shape[0])
    expected = np.linalg.norm(0.5 * basis[0], axis=1)  # (m,)
    res = marker_residual_mm(Y, t, rest, basis)
    assert res[1] == pytest.approx(np.sqrt(np.mean(expected**2)))
    assert res[0] == pytest.approx(np.sqrt(np.mean(np.delete(expected, 1) ** 2)))
    assert np.isnan(res[2])
    assert np.isnan(solve_quality(X, None, targets, rest, basis, G, p)["coef_rmse"])


def test_compare_modes_table(take, toy):
    rest, basis, X, targets = take
    v, f, deltas, markers = toy
    from lsfcorpus.synthesis.thinshell import thinshell_gram

    G = thinshell_gram(v, f, deltas, markers)
    df, results = compare_modes("t1", targets, rest, basis, G, SolveParams(), X_true=X,
                                return_results=True, rate=100.0)
    assert list(df["mode"]) == list(MODES) and set(results) == set(MODES)
    # Without a frame rate the temporal mode cannot run and is left out, not failed.
    no_rate = compare_modes("t1", targets, rest, basis, G, SolveParams())
    assert "temporal" not in set(no_rate["mode"])
    assert {"take", "coef_rmse", "marker_residual_mm", "fraction_outside",
            "thinshell_energy", "solve_s", "iterations_mean"} <= set(df.columns)
    none = df.set_index("mode").loc["none"]
    assert none["coef_rmse"] < 1e-6  # noiseless: plain least squares is exact
    no_g = compare_modes("t1", targets, rest, basis, None, SolveParams(), rate=100.0)
    assert list(no_g["mode"]) == ["sparse", "temporal", "bounds", "box", "none"]
    assert peak_frame(X) == int(np.argmax(X.sum(axis=1)))


def test_trust_metrics_on_a_step_with_known_answers(take):
    """Five frames at rest then a step to 0.5 in every shape: rest sum 0, cardinality
    25·b/30, roughness 2·(0.5·b) / (28·b) = 1/28 (only the two triples around the step)."""
    rest, basis, _, _ = take
    b = basis.shape[0]
    X = np.full((30, b), 0.5)
    X[:5] = 0.0
    targets = rest + np.einsum("fb,bmc->fmc", X, basis)
    neutral = np.arange(30) < 5
    q = solve_quality(X, X, targets, rest, basis, None, SolveParams(), neutral=neutral)
    assert q["rest_coef_sum"] == 0.0
    # The truth's own rest sum, on the same frames: 0 here; a face off rest by 0.1 in one
    # shape on the neutral frames reads 0.1 against the solve's 0.
    assert q["rest_coef_sum_true"] == 0.0
    off = X.copy()
    off[:5, 0] = 0.1
    q_off = solve_quality(X, off, targets, rest, basis, None, SolveParams(), neutral=neutral)
    assert q_off["rest_coef_sum_true"] == pytest.approx(0.1)
    assert q_off["rest_coef_sum"] == 0.0
    assert np.isnan(solve_quality(X, None, targets, rest, basis, None, SolveParams(),
                                  neutral=neutral)["rest_coef_sum_true"])
    assert q["cardinality"] == pytest.approx(25 * b / 30)
    assert q["roughness"] == pytest.approx(1 / 28)
    assert np.isnan(solve_quality(X, X, targets, rest, basis, None, SolveParams())[
        "rest_coef_sum"])  # no neutral frames known


def test_compare_modes_measures_rest_and_marks_the_default(take):
    rest, basis, X, _ = take
    X = X.copy()
    X[:6] = 0.0
    targets = rest + np.einsum("fb,bmc->fmc", X, basis)
    neutral = np.arange(len(X)) < 6
    df = compare_modes("t1", targets, rest, basis, None, SolveParams(), X_true=X,
                       neutral=neutral, modes=["box", "none"])
    by = df.set_index("mode")
    assert by.loc["none", "rest_coef_sum"] < 1e-6  # noiseless plain least squares: exact
    assert by.loc["box", "rest_coef_sum"] < 1e-3
    assert {"cardinality", "roughness"} <= set(df.columns)
    marked = mark_default(df, "box", {"cv_error_mm": 0.78, "chosen_by": "cv"})
    assert marked["default"].tolist() == [True, False]
    assert marked["cv_error_mm"].iloc[0] == 0.78 and np.isnan(marked["cv_error_mm"].iloc[1])
    assert mark_default(df, "box")["cv_error_mm"].isna().all()  # strengths fixed in config


def test_a_retarget_variant_is_one_more_row_measured_on_its_own_targets(take, rng):
    from lsfcorpus.synthesis.quality import take_quality

    rest, basis, X, targets = take
    p = SolveParams(mode="sparse", tikhonov=0.01, l1=0.0)
    shifted = targets + 0.3 * rng.normal(size=targets.shape)
    q = take_quality("alice", "T0", targets, rest, basis, None, p, "sparse", X_true=X,
                     variant=("cubic retarget", shifted))
    t = q.table.set_index("mode")
    assert "sparse, cubic retarget" in t.index and "sparse, cubic retarget" not in q.results
    assert not t.loc["sparse, cubic retarget", "default"] and t.loc["sparse", "default"]
    # Noisier targets: a larger residual and error than the exact ones (residual ~0 there).
    assert t.loc["sparse, cubic retarget", "marker_residual_mm"] > 0.1 > t.loc[
        "sparse", "marker_residual_mm"]
    assert t.loc["sparse, cubic retarget", "coef_rmse"] > t.loc["sparse", "coef_rmse"]
    # The same targets give the default row's numbers.
    same = take_quality("alice", "T0", targets, rest, basis, None, p, "sparse", X_true=X,
                        variant=("cubic retarget", targets)).table.set_index("mode")
    for col in ("marker_residual_mm", "coef_rmse", "cardinality"):
        assert same.loc["sparse, cubic retarget", col] == pytest.approx(same.loc["sparse", col])


def test_marker_quality_on_known_answers(take):
    rest, basis, X, targets = take
    m = rest.shape[0]
    t = targets.copy()
    offset = np.zeros((len(X), m, 3))
    offset[:, 0, 2] = np.arange(len(X))  # marker 0 off by 0, 1, ... mm along z
    offset[:, 1, 0] = 3.0  # marker 1 off by 3 mm in every frame
    t = t + offset
    t[:10, 2] = np.nan  # marker 2 missing in a third of the frames
    Y = X.copy()
    Y[-1] = np.nan  # an unsolved frame is not counted
    d = marker_residuals(Y, t, rest, basis)
    assert d.shape == (len(X), m) and np.isnan(d[-1]).all() and np.isnan(d[:10, 2]).all()
    np.testing.assert_allclose(d[:-1, 0], np.arange(len(X) - 1), atol=1e-9)
    # The per-frame RMS is the markers' distances pooled.
    rms = marker_residual_mm(Y, t, rest, basis)
    np.testing.assert_allclose(rms[:-1], np.sqrt(np.nanmean(d[:-1] ** 2, axis=1)))
    names = [f"m{k}" for k in range(m)]
    q = marker_quality(names, Y, t, rest, basis).set_index("marker")
    n = len(X) - 1
    assert q.loc["m0", "median_mm"] == pytest.approx(np.median(np.arange(n)))
    assert q.loc["m0", "p95_mm"] == pytest.approx(np.percentile(np.arange(n), 95))
    assert q.loc["m1", ["median_mm", "p95_mm"]].tolist() == pytest.approx([3.0, 3.0])
    assert q.loc["m2", "visible_fraction"] == pytest.approx((n - 10) / n)
    assert q.loc["m3", "median_mm"] < 1e-9 and q.loc["m3", "visible_fraction"] == 1.0
    np.testing.assert_allclose(q[["x_mm", "y_mm", "z_mm"]].to_numpy(), rest)
    # A marker never seen: NaN residuals, not an error.
    t[:, 3] = np.nan
    q = marker_quality(names, Y, t, rest, basis).set_index("marker")
    assert np.isnan(q.loc["m3", "median_mm"]) and q.loc["m3", "visible_fraction"] == 0.0


def test_quality_table_marker_options_go_together(tmp_path, capsys):
    from lsfcorpus.cli import main

    base = ["quality-table", str(tmp_path / "t.csv"), "--peaks", str(tmp_path / "p.json"),
            "--rig", str(tmp_path / "rig"), "--out", str(tmp_path / "q.csv"),
            "--figure", str(tmp_path / "f.png")]
    for extra, says, fix in (
            (["--markers-out", str(tmp_path / "m.csv")], "lists no per-take", "pass the tables"),
            (["--markers", str(tmp_path / "a.markers.csv")], "nowhere to write",
             "add --markers-out")):
        assert main(base + extra) == 2
        err = capsys.readouterr().err
        assert says in err and fix in err, err
    assert not any(tmp_path.iterdir())  # refused before anything was read or written


def test_sample_windows_around_the_peak_and_the_quietest_frame():
    from lsfcorpus.synthesis.sample import sample_windows

    X = np.full((2000, 3), 0.2)
    X[1500, 0], X[300, :] = 3.0, 0.0  # the peak at 1500, the quietest frame at 300
    starts, ends = sample_windows(X, 100.0, 2.0)
    assert starts.tolist() == [200, 1400] and ends.tolist() == [400, 1600]
    assert sample_windows(X, 100.0, None) == (np.array([0]), np.array([2000]))
    # Windows that would cover the take take all of it; overlapping ones merge; the ends
    # stay inside the take.
    assert sample_windows(X, 100.0, 10.0)[1].tolist() == [2000]
    X[1500, 0], X[300, :], X[1520, :] = 0.2, 0.2, 0.0
    X[1400, 0] = 3.0
    assert [a.tolist() for a in sample_windows(X, 100.0, 2.0)] == [[1300], [1620]]
    X[1999, 0] = 9.0
    assert sample_windows(X, 100.0, 2.0)[1].tolist()[-1] == 2000
    X[:] = np.nan  # nothing valid: every frame
    assert sample_windows(X, 100.0, 2.0)[1].tolist() == [2000]


@pytest.fixture
def long_take(toy, rng):
    """A 6 s take at 100 Hz of smooth coefficients in [0, 1], markers from them + noise, a few
    samples missing."""
    v, _, deltas, markers = toy
    rest, basis = v[markers], deltas[:, markers]
    t = np.arange(600) / 100.0
    X = 0.5 + 0.45 * np.sin(2 * np.pi * (0.3 + rng.uniform(0, 0.5, basis.shape[0])) * t[:, None]
                            + rng.uniform(0, 6, basis.shape[0]))
    targets = rest + np.einsum("fb,bmc->fmc", X, basis) + 0.05 * rng.normal(
        size=(600, *rest.shape))
    targets[100:105, 0] = np.nan
    return rest, basis, X, targets


def test_the_sampled_comparison_measures_the_corpus_solve_and_the_per_frame_modes_exactly(
        long_take):
    from lsfcorpus.synthesis.quality import take_quality
    from lsfcorpus.synthesis.sample import sample_windows
    from lsfcorpus.synthesis.solve import solve_frames

    rest, basis, X, targets = long_take
    p = SolveParams(mode="temporal", tikhonov=0.01, l1=0.001, temporal_s=0.02)
    corpus = solve_frames(targets, rest, basis, None, p, rate=100.0)
    q = take_quality("a", "T", targets, rest, basis, None, p, "temporal", X_true=X,
                     rate=100.0, solved={"temporal": corpus}, window_s=1.0,
                     variant=("other", targets))
    starts, ends = sample_windows(X, 100.0, 1.0)
    idx = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends, strict=True)])
    assert 100 <= len(idx) <= 200
    t = q.table.set_index("mode")
    assert (t["n_frames"] == len(idx)).all() and (t["take_frames"] == 600).all()
    # The corpus mode is the corpus solve at the sample's frames, not solved again.
    np.testing.assert_array_equal(q.results["temporal"].X, corpus.X[idx])
    assert q.default is corpus
    assert t.loc["temporal", "coef_rmse"] == pytest.approx(
        np.sqrt(np.mean((corpus.X[idx] - X[idx]) ** 2)))
    # A per-frame mode on the sample gives what it gives on the whole take at those frames.
    whole = solve_frames(targets, rest, basis, None, replace(p, mode="sparse"), rate=100.0)
    np.testing.assert_allclose(q.results["sparse"].X, whole.X[idx], atol=1e-9)
    # The temporal row on the same targets (the variant), solved in margined windows, is
    # within the solve's tolerance of the corpus solve: its window edges do not flatter it.
    assert t.loc["temporal, other", "coef_rmse"] == pytest.approx(
        t.loc["temporal", "coef_rmse"], abs=2e-3)
    # The variant given as a function of frames is asked only for the frames compared (the
    # windows and the temporal margins), and gives the same row as the whole array.
    asked = []
    lazy = take_quality("a", "T", targets, rest, basis, None, p, "temporal", X_true=X,
                        rate=100.0, solved={"temporal": corpus}, window_s=1.0,
                        variant=("other", lambda f: asked.append(f) or targets[f]))
    assert 200 < len(asked[0]) < 600 and np.isin(idx, asked[0]).all()
    assert lazy.table.equals(q.table)
    # The figure's frame is the truth's peak, inside the sample.
    assert q.peak["frame"] == int(np.argmax(np.abs(X).sum(axis=1)))
    np.testing.assert_array_equal(q.peak["coefficients"]["temporal"],
                                  corpus.X[q.peak["frame"]])


def test_roughness_differences_nothing_across_the_sample_s_windows():
    from lsfcorpus.synthesis.metrics import roughness

    X = np.concatenate([np.zeros((10, 1)), np.ones((10, 1))])  # a jump between windows
    start = np.zeros(20, dtype=bool)
    start[[0, 10]] = True
    assert roughness(X) > 0 and roughness(X, start) == 0.0
