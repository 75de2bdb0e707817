"""The model choice's work on one candidate and one fold, in two stages.

:func:`lsfcorpus.annotation.modelchoice.choose_model` trains every class model of every
candidate on every fold's training frames and scores the composite on the held-out frames.
Here that work is split so that clearly losing candidates stop early
(``CVSettings.prune_after``): :func:`early_fold` starts the class models' EM
(:class:`~lsfcorpus.annotation.classfit.ClassFit`), advances it ``prune_after`` iterations
and scores the current models; :func:`finish_fold` finishes the same fits (the iterations of
one uninterrupted run) and scores them again. The k-means starting points are shared by the
candidates of a fold and class (:func:`~lsfcorpus.annotation.emfit.initial_parameters`'
cache), which gives the same starting points as computing them per candidate.

The functions run in the parent or in worker processes; :func:`init_worker` sets what every
task of a process shares (the decimated takes, the folds, the settings).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from lsfcorpus.annotation.features import runs

#: Worker state: the decimated takes and folds, set once per process (not pickled per task).
STATE: dict[str, Any] = {}


def init_worker(takes: list, folds: list[list[np.ndarray]], settings: Any, classes: list[str],
                durations: Any) -> None:
    """Set the state every task of this process reads, and one BLAS thread."""
    from lsfcorpus.annotation.gmmhmm import blas_threads_limit

    STATE.update(takes=takes, folds=folds, settings=settings, classes=classes,
                 durations=durations, init_cache={})
    STATE["limit"] = blas_threads_limit(1)
    STATE["limit"].__enter__()


def close_worker() -> None:
    """Undo :func:`init_worker` (in-process runs)."""
    if "limit" in STATE:
        STATE["limit"].__exit__(None, None, None)
    STATE.clear()


def _sequences(j: int) -> tuple[dict[str, list[np.ndarray]], dict[str, list[np.ndarray]]]:
    from lsfcorpus.annotation.modelchoice import class_sequences

    takes, held = STATE["takes"], STATE["folds"][j]
    return class_sequences(takes, [~m for m in held]), class_sequences(takes, held)


def _start_fits(candidate: tuple[int, int, str], j: int) -> dict[str, Any] | str:
    """Every class's fits of ``candidate`` on fold ``j``, started; or why one cannot be."""
    from lsfcorpus.annotation.train import start_class_fit
    from lsfcorpus.errors import TrainingError

    st = STATE["settings"]
    n_states, n_mix, cov = candidate
    train_seqs, _ = _sequences(j)
    fits: dict[str, Any] = {}
    for cls in STATE["classes"]:
        try:
            fits[cls] = fit = start_class_fit(
                train_seqs.get(cls, []), n_states=n_states, n_mix=n_mix, seeds=(st.seed,),
                n_iter=st.n_iter, covariance_type=cov, covar_floor=st.covar_floor,
                class_name=cls, init_cache=STATE["init_cache"].setdefault((j, cls), {}))
        except TrainingError as exc:
            return f"{cls}: {exc}"
        if fit.size is None:  # no feasible size: finishing would raise the same
            reasons = "; ".join(fit.reasons)
            return f"{cls}: {fit.label}: no size of the ladder is feasible ({reasons})"
    return fits


def early_fold(candidate: tuple[int, int, str], j: int
               ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Start the class models of ``candidate`` on fold ``j``, advance them
    ``settings.prune_after`` EM iterations and score the current models.

    Returns
    -------
    score : dict
        As :func:`score_fold`'s, or ``failed`` (a class that cannot be trained).
    fits : dict of str to ClassFit, or None
        The started fits, for :func:`finish_fold` (None when failed).
    """
    t0 = time.process_time()
    fits = _start_fits(candidate, j)
    if isinstance(fits, str):
        return {"failed": fits, "seconds": time.process_time() - t0}, None
    models = {}
    for cls, fit in fits.items():  # one class's frame products alive at a time
        fit.advance(STATE["settings"].prune_after)
        models[cls] = fit.current_model()
        fit.release()
    fallbacks = [f"{cls}: {fit.label}: {fit.ladder[0]} -> {fit.size} (infeasible)"
                 for cls, fit in fits.items() if fit.size != fit.ladder[0]]
    out = score_fold(models, j, fallbacks)
    out["n_iter"] = max(len(r.history) for fit in fits.values() for _, r in fit.runs)
    out["seconds"] = time.process_time() - t0
    return out, fits


def whole_fold(candidate: tuple[int, int, str], j: int) -> dict[str, Any]:
    """:func:`finish_fold` of freshly started fits: one candidate and fold, unstaged."""
    t0 = time.process_time()
    fits = _start_fits(candidate, j)
    if isinstance(fits, str):
        return {"failed": fits, "seconds": time.process_time() - t0}
    out = finish_fold(candidate, j, fits)
    out["seconds"] = time.process_time() - t0
    return out


def finish_fold(candidate: tuple[int, int, str], j: int, fits: Mapping[str, Any]
                ) -> dict[str, Any]:
    """Finish the fits :func:`early_fold` started (to ``settings.n_iter`` or convergence,
    the ladder walked on failure) and score the final models."""
    from lsfcorpus.annotation.train import finish_class_fit
    from lsfcorpus.errors import TrainingError

    t0 = time.process_time()
    models, fallbacks, n_iter = {}, [], 0
    for cls in STATE["classes"]:
        try:
            res = finish_class_fit(fits[cls], class_name=cls)
        except TrainingError as exc:
            return {"failed": f"{cls}: {exc}", "seconds": time.process_time() - t0}
        if res.fallback:
            fallbacks.append(f"{cls}: {res.fallback}")
        models[cls] = res.model
        n_iter = max(n_iter, len(res.history))
    out = score_fold(models, j, fallbacks)
    out["n_iter"] = n_iter
    out["seconds"] = time.process_time() - t0
    return out


def score_fold(models: Mapping[str, Any], j: int, fallbacks: list[str]) -> dict[str, Any]:
    """Frame accuracy of the composite of ``models`` on fold ``j``'s held-out frames and
    each class model's log-likelihood of its own held-out phase runs."""
    from dataclasses import replace

    from lsfcorpus.annotation.composite import build_composite
    from lsfcorpus.annotation.decode import annotate
    from lsfcorpus.annotation.emissions import MixtureChain

    st = STATE["settings"]
    takes, held = STATE["takes"], STATE["folds"][j]
    _, held_seqs = _sequences(j)
    ll, n_ll = 0.0, 0
    for cls, model in models.items():
        seqs = [s for s in held_seqs.get(cls, []) if len(s)]
        if seqs:
            ll += sequences_log_likelihood(model, seqs)
            n_ll += sum(len(s) for s in seqs)
    comp = build_composite({c: models[c] for c in STATE["classes"]}, st.prob_out,
                           decoding=st.decoding, durations=STATE["durations"])
    m = comp.model  # decoded only: a chain prepares its emissions once for every run
    comp = replace(comp, model=MixtureChain(m.startprob_, m.transmat_, m.weights_, m.means_,
                                            m.covars_, m.covariance_type))
    correct = scored = 0
    for t, mask in zip(takes, held, strict=True):
        ref = t.ref()
        for a, b in runs(mask):
            ann = annotate(comp, t.F[a:b], scaled=True, frame_step=1)
            r = ref[a:b]
            k = np.array([x is not None for x in r])
            correct += int(np.sum(ann.label[k] == r[k]))
            scored += int(k.sum())
    return {"correct": correct, "scored": scored, "loglik": ll, "n_loglik": n_ll,
            "fallbacks": fallbacks}


def sequences_log_likelihood(model: Any, sequences: list[np.ndarray]) -> float:
    """``sum_i log p(sequence_i)`` under a GMM-HMM (hmmlearn's ``score`` per sequence, summed,
    to rounding): the emissions of every sequence at once, forward over each in one call."""
    from lsfcorpus.annotation.emissions import MixtureChain
    from lsfcorpus.annotation.estep import _forward_backward

    X = np.concatenate(sequences)
    ends = np.cumsum([len(s) for s in sequences]).astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    chain = MixtureChain(model.startprob_, model.transmat_, model.weights_, model.means_,
                         model.covars_, model.covariance_type)
    lse = np.ascontiguousarray(chain._compute_log_likelihood(X))
    total, *_ = _forward_backward(np.asarray(model.startprob_, dtype=float),
                                  np.asarray(model.transmat_, dtype=float), lse, starts, ends)
    return float(total)
