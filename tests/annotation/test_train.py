"""Class-model training: convergence check, seeds, repairs, fallbacks, BIC selection."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.annotation import classfit as classfit_mod
from lsfcorpus.annotation.train import (
    TrainingError,
    check_convergence,
    initial_parameters,
    n_free_parameters,
    size_ladder,
    train_class_model,
)


def three_clusters(rng, n=600, nf=3):
    """One sticky sequence visiting three well-separated clusters."""
    centres = np.array([[0.0] * nf, [4.0] * nf, [-4.0] * nf])
    labels = np.repeat(rng.integers(0, 3, n // 20), 20)
    return centres[labels] + rng.normal(0, 0.5, (labels.size, nf))


def test_convergence_check_catches_a_falling_likelihood():
    status, msg = check_convergence([-100.0, -50.0, -60.0, -59.999], tol=0.01, n_iter=100)
    assert status == "falling"
    assert "iteration 3" in msg
    assert check_convergence([-100.0, -50.0, -49.995], tol=0.01, n_iter=100)[0] == "converged"
    assert check_convergence([-100.0, -50.0, -40.0], tol=0.01, n_iter=3)[0] == "max_iter"
    assert check_convergence([-100.0, np.nan], tol=0.01, n_iter=3)[0] == "nonfinite"
    assert check_convergence([], tol=0.01, n_iter=3)[0] == "nonfinite"
    # rounding-level wiggle at convergence is not a fall
    assert check_convergence([-1e6, -5e5, -5e5 - 1e-6], tol=0.01, n_iter=100)[0] == "converged"


def test_size_ladder_and_parameter_count():
    assert size_ladder(3, 4) == [(3, 4), (3, 3), (3, 2), (3, 1), (2, 1), (1, 1)]
    assert size_ladder(1, 1) == [(1, 1)]
    # 2 states, 3 components, 4 features, diag: s 1 + t 2 + means 24 + covars 24 + weights 4
    assert n_free_parameters(2, 3, 4, "diag") == 1 + 2 + 24 + 24 + 4


def test_initial_parameters_are_valid_and_reproducible(rng):
    X = three_clusters(rng)
    lengths = np.array([300, 300])
    a = initial_parameters(X, lengths, 3, 2, "diag", 5, 1e-3)
    b = initial_parameters(X, lengths, 3, 2, "diag", 5, 1e-3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_allclose(a["transmat_"].sum(1), 1.0)
    assert np.isclose(a["startprob_"].sum(), 1.0)
    assert (a["covars_"] >= 1e-3).all()
    # the three clusters are found (one state each)
    found = np.sort(a["means_"].mean(axis=(1, 2)))
    np.testing.assert_allclose(found, [-4, 0, 4], atol=0.3)


def test_train_keeps_the_best_seed_and_reports_attempts(rng):
    X = three_clusters(rng)
    res = train_class_model([X[:300], X[300:]], n_states=3, n_mix=2, seeds=(0, 1, 2),
                            n_iter=50, class_name="joy")
    ok = [a for a in res.attempts if a["status"] in ("converged", "max_iter")]
    assert len(res.attempts) == 3
    assert res.log_likelihood == max(a["log_likelihood"] for a in ok)
    assert res.seed in (0, 1, 2) and res.fallback is None
    assert (res.n_states, res.n_mix) == (3, 2)
    assert res.converged == (res.status == "converged")
    h = np.array(res.history)
    assert (np.diff(h) >= -1e-8 * np.abs(h[1:])).all()
    np.testing.assert_allclose(res.model.transmat_.sum(1), 1.0)
    again = train_class_model([X[:300], X[300:]], n_states=3, n_mix=2, seeds=(res.seed,),
                              n_iter=50)
    np.testing.assert_allclose(again.model.means_, res.model.means_)


def test_too_few_frames_falls_back_with_a_warning(rng):
    X = rng.normal(size=(60, 3))
    res = train_class_model([X], n_states=5, n_mix=20, seeds=(0,), n_iter=20,
                            class_name="fear")
    # 60 frames < 5 x 5 x 20 and 5 x 5 x 10 and 5 x 5 x 5 -> 5 states x 3 components (75 > 60)
    # -> 5 x 1 (25 <= 60)
    assert (res.n_states, res.n_mix) == (5, 1)
    assert res.fallback is not None and "5 states x 20 components -> 5 x 1" in res.fallback
    assert any("fallback" in w and "'fear'" in w for w in res.warnings)


def test_hopeless_class_raises_training_error_naming_class_and_fix():
    with pytest.raises(TrainingError, match=r"class 'sadness'.*only 4 valid.*Fix:"):
        train_class_model([np.ones((4, 3))], class_name="sadness")
    assert issubclass(TrainingError, ValueError)
    with pytest.raises(TrainingError, match="enable the fallback"):
        train_class_model([np.random.default_rng(0).normal(size=(40, 2))], n_states=5,
                          n_mix=20, fallback=False, class_name="joy")


def test_failing_seeds_trigger_the_fallback(rng, monkeypatch):
    """Every seed 'falls' with more than one component: the ladder takes n_mix down."""
    real = classfit_mod._finished

    def fake(run):
        model, history, status, message, logs = real(run)
        if model.n_mix > 1:
            return model, history, "falling", "log-likelihood fell (simulated)", logs
        return model, history, status, message, logs

    monkeypatch.setattr(classfit_mod, "_finished", fake)
    res = train_class_model([three_clusters(rng)], n_states=3, n_mix=4, seeds=(0, 1),
                            n_iter=20, class_name="anger")
    assert res.n_mix == 1 and res.n_states == 3
    assert "every seed failed" in res.fallback
    assert sum("seed rejected" in w for w in res.warnings) == 6  # 3 sizes x 2 seeds


def test_constant_dimension_is_floored_and_reported(rng):
    X = np.zeros((400, 3))
    X[:, 0] = rng.normal(size=400)
    res = train_class_model([X], n_states=2, n_mix=2, seeds=(0,), n_iter=20,
                            covar_floor=1e-3)
    assert np.isclose(res.model.covars_[..., 1:].min(), 1e-3)
    assert res.repairs.get("covars_floored", 0) >= 8  # 2 states x 2 comps x 2 dims
    assert any("covariance floor" in w for w in res.warnings)


def test_bic_selects_the_number_of_components(rng):
    X = three_clusters(rng, n=900, nf=2)
    res = train_class_model([X], n_states=1, n_mix=20, seeds=(0,), n_iter=60,
                            select_n_mix=(1, 2, 3, 6))
    assert res.selection is not None
    assert res.selection["chosen_n_mix"] == 3
    assert res.n_mix == 3
    bics = [row["bic"] for row in res.selection["table"]]
    assert int(np.argmin(bics)) == 2


def test_tol_per_frame_scales_the_threshold(rng):
    X = three_clusters(rng)
    strict = train_class_model([X], n_states=3, n_mix=2, seeds=(0,), n_iter=200, tol=1e-12)
    loose = train_class_model([X], n_states=3, n_mix=2, seeds=(0,), n_iter=200,
                              tol_per_frame=1e-3)
    assert len(loose.history) < len(strict.history)
    assert loose.status == "converged"
    assert np.diff(loose.history)[-1] < 1e-3 * X.shape[0]
