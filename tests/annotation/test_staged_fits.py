"""The resumable EM run, the class fits, the shared k-means starts and the staged model
choice: same numbers as the computations they replace, and deterministic."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from synth_annotation import make_corpus

from lsfcorpus.annotation.classfit import ClassFit
from lsfcorpus.annotation.cvfolds import sequences_log_likelihood
from lsfcorpus.annotation.emfit import EMRun, fit_gmmhmm, initial_parameters
from lsfcorpus.annotation.features import fit_feature_scaler
from lsfcorpus.annotation.modelchoice import CVSettings, CVTake, candidate_grid, choose_model
from lsfcorpus.annotation.train import train_class_model


def _sequences(rng, nf=4):
    return [rng.normal(size=(int(rng.integers(20, 60)), nf)) + rng.normal(0, 2, nf)
            for _ in range(5)]


@pytest.mark.parametrize("ct", ["diag", "full"])
def test_an_em_run_advanced_in_steps_is_the_uninterrupted_run(rng, ct):
    seqs = _sequences(rng)
    X, lengths = np.concatenate(seqs), np.array([len(s) for s in seqs])
    kw = {"n_states": 3, "n_mix": 2, "seed": 1, "n_iter": 12, "tol": -np.inf,
          "covariance_type": ct, "covar_floor": 0.05}
    whole = fit_gmmhmm(X, lengths, **kw)
    run = EMRun(X, lengths, **kw)
    run.advance(3)
    run.release()  # the frame products are made again ...
    run = pickle.loads(pickle.dumps(run))  # ... and as between the model choice's processes
    run.advance(4)
    run.advance()
    stepped = run.result()
    assert stepped[1] == whole[1]  # the same iterations, bit for bit
    np.testing.assert_array_equal(stepped[0].covars_, whole[0].covars_)
    assert stepped[2:4] == whole[2:4]


def test_cached_initial_parameters_equal_fresh_ones(rng):
    seqs = _sequences(rng)
    X, lengths = np.concatenate(seqs), np.array([len(s) for s in seqs])
    cache: dict = {}
    for s, m, ct in [(3, 2, "diag"), (3, 2, "full"), (3, 1, "diag"), (2, 2, "full")]:
        a = initial_parameters(X, lengths, s, m, ct, 7, 0.05, cache=cache)
        b = initial_parameters(X, lengths, s, m, ct, 7, 0.05)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{s}x{m} {ct} {k}")
    assert ("states", 3, 7, 20_000) in cache  # the state groups, shared by every n_mix


def test_pruned_restarts_finish_the_leader(rng):
    seqs = _sequences(rng)
    kw = {"n_states": 3, "n_mix": 2, "seeds": (0, 1, 2), "n_iter": 15, "covar_floor": 0.05}
    full = train_class_model(seqs, **kw)
    pruned = train_class_model(seqs, prune_after=4, **kw)
    leader = [a for a in pruned.attempts if a["status"] != "pruned"]
    assert len(leader) == 1 and sum(a["status"] == "pruned" for a in pruned.attempts) == 2
    assert all(a["n_iter"] == 4 for a in pruned.attempts if a["status"] == "pruned")
    same = train_class_model(seqs, **{**kw, "seeds": (pruned.seed,)})
    assert pruned.history == same.history  # the leader's run is the unpruned run
    assert full.log_likelihood >= pruned.log_likelihood


def test_class_fit_scores_the_current_model_and_walks_the_ladder(rng):
    X = rng.normal(size=(60, 3))
    fit = ClassFit(X, np.array([60]), ladder=[(5, 20), (5, 1)], seeds=(0,), n_iter=5,
                   tol=1e-2, covariance_type="diag", covar_floor=0.05,
                   min_frames_per_component=5.0, label="class 'x'")
    assert fit.size == (5, 1) and "5x20: 60 frames" in fit.reasons[0]
    assert fit.current_model() is not None
    best, fb = fit.finish()
    assert best["model"].n_mix == 1 and "5 states x 20 components -> 5 x 1" in fb


def test_sequences_log_likelihood_is_the_sum_of_scores(rng):
    seqs = _sequences(rng)
    m, *_ = fit_gmmhmm(np.concatenate(seqs), np.array([len(s) for s in seqs]), n_states=2,
                       n_mix=2, seed=0, n_iter=5, tol=1e-2, covariance_type="full",
                       covar_floor=0.05)
    ref = sum(m.score(s) for s in seqs)
    assert sequences_log_likelihood(m, seqs) == pytest.approx(ref, rel=1e-11)


def _cv_takes(seed=3):
    ie = [t for t in make_corpus(seed=seed, actors=2, reps=2, nan_runs=False) if t.kind == "IE"]
    sc = fit_feature_scaler([t.X for t in ie])
    phase = [np.where(t.manual == "neutral", "neutral",
                      np.where(t.manual == t.emotion, "peak", None)).astype(object) for t in ie]
    return [CVTake(sc.transform(t.X), ph, t.emotion, t.rate, t.manual, t.emotion)
            for t, ph in zip(ie, phase, strict=True)]


def test_staged_model_choice_finishes_survivors_as_an_unstaged_run():
    """Pruned candidates stop after prune_after iterations and cannot be chosen; the others
    have exactly the scores of the unpruned cross-validation; twice the same."""
    takes = _cv_takes()
    grid = candidate_grid([1, 2], [1, 2], ["diag"])
    base = {"frame_step": 2, "n_iter": 6, "decoding": "paper"}
    whole = choose_model(takes, grid, CVSettings(**base, prune_after=None))
    staged = choose_model(takes, grid, CVSettings(**base, prune_after=2, prune_margin=0.0))
    again = choose_model(takes, grid, CVSettings(**base, prune_after=2, prune_margin=0.0),
                         threads=2)
    kept = [r for r in staged.table if not r["pruned"]]
    assert kept and len(kept) < len(grid)  # only the early leaders survive a zero margin
    for r in kept:
        w = next(x for x in whole.table if (x["n_states"], x["n_mix"]) == (r["n_states"],
                                                                          r["n_mix"]))
        assert (r["accuracy"], r["loglik_per_frame"], r["n_iter"]) == (
            w["accuracy"], w["loglik_per_frame"], 6)
    assert all(r["n_iter"] == 2 and "after 2 EM iterations" in r["pruned"]
               for r in staged.table if r["pruned"])
    assert [r["accuracy"] for r in again.table] == [r["accuracy"] for r in staged.table]
    chosen = next(r for r in staged.table if r["chosen"])
    assert not chosen["pruned"] and chosen["accuracy"] == max(r["accuracy"] for r in kept)


def test_when_every_survivor_fails_the_pruned_candidates_are_finished(monkeypatch):
    """A survivor that fails on a fold cannot be chosen; when all of them fail, the pruned
    candidates run to the end (as unpruned) rather than the choice giving up."""
    from lsfcorpus.annotation import cvfolds

    takes = _cv_takes()
    grid = candidate_grid([1, 2], [1, 2], ["diag"])
    base = {"frame_step": 2, "n_iter": 6, "decoding": "paper"}
    whole = choose_model(takes, grid, CVSettings(**base, prune_after=None))
    finish = cvfolds.finish_fold
    monkeypatch.setattr(cvfolds, "finish_fold",
                        lambda c, j, fits: {"failed": "joy: every size failed", "seconds": 0.0})
    monkeypatch.setattr(cvfolds, "whole_fold",  # a fresh, unstaged run still succeeds
                        lambda c, j: {**finish(c, j, cvfolds._start_fits(c, j)), "seconds": 0})
    staged = choose_model(takes, grid, CVSettings(**base, prune_after=2, prune_margin=0.0))
    rows = {(r["n_states"], r["n_mix"]): r for r in staged.table}
    ref = {(r["n_states"], r["n_mix"]): r for r in whole.table}
    survivors = [k for k, r in rows.items() if r["failed"]]
    assert survivors and len(survivors) < len(grid)
    finished = [k for k, r in rows.items() if not r["failed"]]
    for k in finished:  # brought back: the unpruned run's scores, not pruned any more
        assert not rows[k]["pruned"] and rows[k]["accuracy"] == ref[k]["accuracy"]
    chosen = next(r for r in staged.table if r["chosen"])
    assert (chosen["n_states"], chosen["n_mix"]) in finished
    with pytest.raises(ValueError, match="prune_margin"):
        choose_model(takes, grid, CVSettings(**base, prune_after=2, prune_margin=float("nan")))


@pytest.mark.parametrize("ct", ["diag", "full"])
def test_an_empty_sequence_changes_nothing(rng, ct, monkeypatch):
    """An empty sequence has no frames and no start: the fit is the fit without it (it read
    the next sequence's first frame as its start, and past the array at the end)."""
    from lsfcorpus.annotation import estep

    monkeypatch.setattr(estep, "_Z_CHUNK", 64)  # full covariances: z built in many blocks
    from lsfcorpus.annotation.gmmhmm import FastGMMHMM

    seqs = _sequences(rng)
    X, lengths = np.concatenate(seqs), [len(s) for s in seqs]

    def fit(lens):
        m = FastGMMHMM(n_components=2, n_mix=2, covariance_type=ct, n_iter=5, tol=-np.inf,
                       random_state=0)
        return m.fit(X, lens)

    ref, gaps = fit(lengths), fit([0, lengths[0], 0, *lengths[1:], 0])
    np.testing.assert_array_equal(gaps.startprob_, ref.startprob_)
    np.testing.assert_array_equal(gaps.means_, ref.means_)
    with pytest.raises(ValueError, match="negative"):
        estep.frame_terms(X, [-1, len(X) + 1], ct)
