"""Model size chosen from data: states, mixture components and covariance type by
cross-validation over the IE takes of a model set (issue 14, 3).

The paper fixes 5 states x 20 components per class model. Here each candidate of a small grid
(:func:`candidate_grid`) is trained on part of the training set's IE takes and scored on the
rest:

* **folds** (:func:`cv_folds`): when every emotion has at least two IE takes, whole takes are
  held out (the ``i``-th take of each emotion, in actor order, goes to fold ``i mod k``: with
  one take per actor this holds out actors, as the leave-one-actor-out protocol does); when
  some emotion has only one take (a leave-one-actor-out set of a two-actor study), each take
  is cut into ``k`` contiguous blocks and fold ``j`` holds out block ``j`` of every take;
* **training** per fold and candidate: the twelve class models (``HMM[emotion]`` on peak runs,
  ``HMM[neutral_emotion]`` on neutral runs, as the train stage does) with one seed, fewer EM
  iterations and a coarser frame step than the final training (``CVSettings``), assembled
  into the composite (eqs. 7-9) with the production decoding;
* **scores** on the held-out frames: frame accuracy of the composite's labels against the
  reference (the manual labels of the IE take where it has them, else its segmentation: peak
  = the emotion, neutral = neutral) and the held-out log-likelihood per frame of each class
  model on its own phase runs.

The candidate with the best score (``criterion``) is chosen; ties go to the smaller model.
Candidates x folds run side by side in ``threads`` processes (each with one BLAS thread).

Clearly losing candidates stop early (``CVSettings.prune_after``, ``prune_margin``; successive
halving): every candidate is scored after a few EM iterations, and only those within the
margin of the best early accuracy run on to ``n_iter``, continuing the same fits
(:mod:`lsfcorpus.annotation.cvfolds`), so a finished candidate's scores are those of an
unpruned run. The k-means starting points are computed once per fold, class, size and seed
and shared by the candidates.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.annotation.composite import PROB_OUT
from lsfcorpus.annotation.features import runs
from lsfcorpus.config import default

#: Covariance types a candidate may use (those of the class models).
COVARIANCES = ("diag", "full", "spherical")
CRITERIA = ("accuracy", "loglik")
#: EM iterations after which every candidate is scored once, and the accuracy margin below
#: the best early score beyond which a candidate stops there (CVSettings). Measured on the
#: demo's three model sets (12 candidates, 2 folds; accuracy after 3 and after 10 iterations):
#: the candidate chosen after 10 iterations was the best after 3 in every set; 5, 9 and 10
#: of the 12 candidates were more than 0.005 behind after 3, and after 10 they were still
#: 0.0051, 0.0058 and 0.0052 or more behind the chosen one.
PRUNE_AFTER = 3
PRUNE_MARGIN = 0.005


@dataclass
class CVTake:
    """One IE take as the cross-validation sees it (features already scaled).

    Attributes
    ----------
    F : (n_frames, n_features) float
        Model features (NaN rows invalid).
    phase : (n_frames,) object
        IE segmentation: ``"neutral"``, ``"transition"``, ``"peak"`` or None.
    emotion : str
    rate : float
        Frame rate of ``F`` (Hz).
    reference : (n_frames,) object, optional
        Label per frame to score against (None = not scored); default: the phases read as
        labels (peak = ``emotion``, neutral = ``"neutral"``).
    name : str
    """

    F: np.ndarray
    phase: np.ndarray
    emotion: str
    rate: float
    reference: np.ndarray | None = None
    name: str = ""

    def ref(self) -> np.ndarray:
        """The reference labels (manual where given, else from the phases)."""
        if self.reference is not None and any(r is not None for r in self.reference):
            return np.asarray(self.reference, dtype=object)
        ph = np.asarray(self.phase, dtype=object)
        out = np.full(ph.size, None, dtype=object)
        out[ph == "peak"] = self.emotion
        out[ph == "neutral"] = "neutral"
        return out


@dataclass
class CVSettings:
    """How candidates are trained and decoded inside the cross-validation.

    ``frame_step`` decimates the takes (coarser than the final training's 4: 200 Hz frames are
    redundant); ``n_iter`` EM iterations and one ``seed`` per class model; ``decoding``,
    ``prob_out`` and ``min_duration_fraction`` as the composite stage.

    ``prune_after``, ``prune_margin``: every candidate is first scored after ``prune_after``
    EM iterations; with the accuracy criterion, a candidate more than ``prune_margin`` below
    the best of these early scores stops there (it cannot be chosen), the others run to
    ``n_iter`` (:mod:`lsfcorpus.annotation.cvfolds`). None: every candidate to ``n_iter``.
    """

    folds: int = default("train.model_choice.folds")
    frame_step: int = default("train.model_choice.frame_step")
    n_iter: int = default("train.model_choice.n_iter")
    seed: int = default("seed")
    covar_floor: float = default("train.covar_floor")
    prob_out: float = PROB_OUT
    decoding: str = default("composite.decoding")
    min_duration_fraction: float = default("composite.min_duration_fraction")
    criterion: str = default("train.model_choice.criterion")
    prune_after: int | None = PRUNE_AFTER
    prune_margin: float = PRUNE_MARGIN


@dataclass
class ModelChoice:
    """The chosen size and every candidate's cross-validated scores.

    Attributes
    ----------
    mode : {"cv", "fixed"}
    n_states, n_mix : int
    covariance : str
        The chosen (or fixed) size of every class model.
    criterion : str
    scheme : str
        ``"takes"`` (whole takes held out), ``"blocks"`` (contiguous blocks of every take), or
        ``"none"`` (fixed).
    n_folds : int
    table : list of dict
        One row per candidate: ``n_states, n_mix, covariance, accuracy, loglik_per_frame,
        n_scored, n_loglik_frames, fallbacks, seconds, chosen``.
    settings : dict
        The :class:`CVSettings` used.
    """

    mode: str
    n_states: int
    n_mix: int
    covariance: str
    criterion: str = "accuracy"
    scheme: str = "none"
    n_folds: int = 0
    table: list[dict[str, Any]] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (what the model-choice stage writes)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelChoice:
        """Inverse of :meth:`to_dict`."""
        return cls(mode=str(d["mode"]), n_states=int(d["n_states"]), n_mix=int(d["n_mix"]),
                   covariance=str(d["covariance"]), criterion=str(d.get("criterion", "accuracy")),
                   scheme=str(d.get("scheme", "none")), n_folds=int(d.get("n_folds", 0)),
                   table=list(d.get("table", [])), settings=dict(d.get("settings", {})))

    def selection(self) -> dict[str, Any]:
        """The record stored with each trained class model (``TrainResult.selection``)."""
        return {"criterion": f"cv_{self.criterion}" if self.mode == "cv" else "fixed",
                "scheme": self.scheme, "n_folds": self.n_folds,
                "chosen": {"n_states": self.n_states, "n_mix": self.n_mix,
                           "covariance": self.covariance},
                "table": self.table}


def candidate_grid(
    states: Sequence[int], mixtures: Sequence[int], covariance: Sequence[str]
) -> list[tuple[int, int, str]]:
    """Every (n_states, n_mix, covariance) of the grid, smallest models first.

    Examples
    --------
    >>> candidate_grid([3], [1, 2], ["diag"])
    [(3, 1, 'diag'), (3, 2, 'diag')]
    """
    bad = [c for c in covariance if c not in COVARIANCES]
    if bad or not states or not mixtures or not covariance:
        raise ValueError(f"a model grid needs states, mixtures and covariance types in "
                         f"{COVARIANCES}; got {list(states)}, {list(mixtures)}, {list(covariance)}")
    order = {c: i for i, c in enumerate(("spherical", "diag", "full"))}
    grid = {(int(s), int(m), str(c)) for s in states for m in mixtures for c in covariance}
    return sorted(grid, key=lambda g: (order[g[2]], g[0], g[1]))


def cv_folds(takes: Sequence[CVTake], k: int) -> tuple[str, list[list[np.ndarray]]]:
    """Held-out frames of each fold: ``folds[j][i]`` is a boolean mask over take ``i``.

    Whole takes are held out when every emotion has at least two takes (``"takes"``; ``k``
    is then at most the smallest number of takes of an emotion), else contiguous blocks of
    every take (``"blocks"``).

    Examples
    --------
    >>> t = [CVTake(np.zeros((4, 1)), np.full(4, "peak", object), "joy", 1.0)]
    >>> scheme, folds = cv_folds(t, 2)
    >>> scheme, [f[0].tolist() for f in folds]
    ('blocks', [[True, True, False, False], [False, False, True, True]])
    """
    if k < 2:
        raise ValueError(f"cross-validation needs at least 2 folds, got {k}")
    per_emotion: dict[str, list[int]] = {}
    for i, t in enumerate(takes):
        per_emotion.setdefault(t.emotion, []).append(i)
    fewest = min((len(v) for v in per_emotion.values()), default=0)
    if fewest >= 2:
        k = min(k, fewest)
        fold_of = np.empty(len(takes), dtype=np.int64)
        for idx in per_emotion.values():
            fold_of[idx] = np.arange(len(idx)) % k
        return "takes", [[np.full(len(t.F), fold_of[i] == j) for i, t in enumerate(takes)]
                         for j in range(k)]
    folds = []
    for j in range(k):
        masks = []
        for t in takes:
            edges = np.linspace(0, len(t.F), k + 1).astype(np.int64)
            m = np.zeros(len(t.F), dtype=bool)
            m[edges[j]:edges[j + 1]] = True
            masks.append(m)
        folds.append(masks)
    return "blocks", folds


def class_sequences(
    takes: Sequence[CVTake], masks: Sequence[np.ndarray] | None = None
) -> dict[str, list[np.ndarray]]:
    """Training sub-sequences of every class: the valid peak runs of an emotion's takes train
    ``emotion``, their neutral runs ``neutral_<emotion>`` (inside ``masks`` when given)."""
    from lsfcorpus.annotation.composite import neutral_class

    out: dict[str, list[np.ndarray]] = {}
    for i, t in enumerate(takes):
        ok = np.isfinite(t.F).all(axis=1)
        if masks is not None:
            ok &= masks[i]
        for phase, cls in (("peak", t.emotion), ("neutral", neutral_class(t.emotion))):
            seqs = out.setdefault(cls, [])
            seqs += [t.F[a:b] for a, b in runs((t.phase == phase) & ok)]
    return out


def _decimated(takes: Sequence[CVTake], step: int) -> list[CVTake]:
    return [CVTake(np.asarray(t.F, dtype=float)[::step], np.asarray(t.phase, dtype=object)[::step],
                   t.emotion, t.rate / step, t.ref()[::step], t.name) for t in takes]


def n_parameters(n_states: int, n_mix: int, n_features: int, covariance: str) -> int:
    """Free parameters of one class model (tie-break: the smaller model wins)."""
    from lsfcorpus.annotation.train import n_free_parameters

    return n_free_parameters(n_states, n_mix, n_features, covariance)


def choose_model(
    takes: Sequence[CVTake],
    grid: Sequence[tuple[int, int, str]],
    settings: CVSettings | None = None,
    *,
    threads: int = 1,
) -> ModelChoice:
    """Cross-validate every candidate of ``grid`` over the IE takes and choose one.

    Parameters
    ----------
    takes : sequence of CVTake
        The model set's IE takes (every emotion at least once), features scaled.
    grid : sequence of (n_states, n_mix, covariance)
        From :func:`candidate_grid`.
    settings : CVSettings, optional
    threads : int
        Worker processes (candidates x folds run side by side).

    Returns
    -------
    ModelChoice
        ``mode="cv"``; ``table`` has one row per candidate (accuracy and log-likelihood pooled
        over folds; NaN and a ``failed`` note when a class could not be trained).

    Raises
    ------
    ValueError
        No takes, an empty grid, an unknown criterion, or no candidate could be trained.
    """
    from lsfcorpus.annotation.composite import neutral_class
    from lsfcorpus.annotation.durations import learn_durations, phase_runs_s

    st = settings or CVSettings()
    if st.criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {st.criterion!r}")
    if not takes or not grid:
        raise ValueError("model choice needs IE takes and at least one candidate")
    dec = _decimated(takes, max(1, int(st.frame_step)))
    scheme, folds = cv_folds(dec, int(st.folds))
    emotions = sorted({t.emotion for t in dec})
    classes = [*emotions, *(neutral_class(e) for e in emotions)]
    durations = None
    if st.decoding == "duration":  # from every take's phases (no labels), as the composite stage
        durations = learn_durations(
            phase_runs_s([t.phase for t in takes], [t.emotion for t in takes], takes[0].rate),
            takes[0].rate / max(1, int(st.frame_step)), min_fraction=st.min_duration_fraction)
    tasks = [(tuple(c), j) for c in grid for j in range(len(folds))]
    args = (dec, folds, st, classes, durations)
    workers = max(1, min(int(threads), len(tasks), os.cpu_count() or 1))
    out = _run_stages(tasks, args, workers, st)
    nf = dec[0].F.shape[1]
    table = []
    for c in grid:
        rows = [o for (cc, _), o in zip(tasks, out, strict=True) if cc == tuple(c)]
        failed = [o["failed"] for o in rows if "failed" in o]
        scored = sum(o.get("scored", 0) for o in rows)
        n_ll = sum(o.get("n_loglik", 0) for o in rows)
        table.append({
            "n_states": int(c[0]), "n_mix": int(c[1]), "covariance": str(c[2]),
            "accuracy": (sum(o["correct"] for o in rows) / scored
                         if scored and not failed else float("nan")),
            "loglik_per_frame": (sum(o["loglik"] for o in rows) / n_ll
                                 if n_ll and not failed else float("nan")),
            "n_scored": int(scored), "n_loglik_frames": int(n_ll),
            "n_parameters": n_parameters(int(c[0]), int(c[1]), nf, str(c[2])),
            "fallbacks": "; ".join(f for o in rows for f in o.get("fallbacks", [])),
            "failed": "; ".join(failed),
            "seconds": float(sum(o["seconds"] for o in rows)),
            "n_iter": int(max((o.get("n_iter", 0) for o in rows), default=0)),
            "pruned": next((o["pruned"] for o in rows if o.get("pruned")), ""),
        })
    key = "accuracy" if st.criterion == "accuracy" else "loglik_per_frame"
    ok = [r for r in table if np.isfinite(r[key]) and not r["pruned"]]
    if not ok:
        raise ValueError("no candidate of the model grid could be trained on every fold: "
                         + "; ".join(r["failed"] for r in table if r["failed"]))
    best = max(ok, key=lambda r: (round(r[key], 9), -r["n_parameters"]))
    for r in table:
        r["chosen"] = r is best
    return ModelChoice(mode="cv", n_states=best["n_states"], n_mix=best["n_mix"],
                       covariance=best["covariance"], criterion=st.criterion, scheme=scheme,
                       n_folds=len(folds), table=table, settings=asdict(st))


#: Columns of the model choice's candidate table (CSV).
TABLE_COLUMNS = ("n_states", "n_mix", "covariance", "accuracy", "loglik_per_frame", "n_scored",
                 "n_parameters", "chosen", "seconds", "fallbacks", "failed", "n_iter", "pruned")


def _run_stages(tasks: list[tuple[tuple, int]], args: tuple, workers: int, st: CVSettings
                ) -> list[dict[str, Any]]:
    """Every task's scores: all candidates after ``prune_after`` EM iterations, then the
    candidates within ``prune_margin`` of the best (accuracy) finished to ``n_iter``; a
    pruned candidate's rows keep their early scores and say so (``pruned``)."""
    from lsfcorpus.annotation import cvfolds

    if not (np.isfinite(st.prune_margin) and st.prune_margin >= 0):
        raise ValueError(f"prune_margin must be a finite number >= 0, not {st.prune_margin!r}")
    staged = (st.criterion == "accuracy" and st.prune_after is not None
              and 0 < st.prune_after < st.n_iter)
    if workers == 1:
        cvfolds.init_worker(*args)
        try:
            return _stages(tasks, st, staged, map)
        finally:
            cvfolds.close_worker()
    import multiprocessing

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                             initializer=cvfolds.init_worker, initargs=args) as pool:
        return _stages(tasks, st, staged, pool.map)


def _stages(tasks: list[tuple[tuple, int]], st: CVSettings, staged: bool, mapper: Any
            ) -> list[dict[str, Any]]:
    from lsfcorpus.annotation import cvfolds

    if not staged:
        return list(mapper(cvfolds.whole_fold, *zip(*tasks, strict=True)))
    early = list(mapper(cvfolds.early_fold, *zip(*tasks, strict=True)))
    acc: dict[tuple, list[int]] = {}
    for (c, _), (score, _) in zip(tasks, early, strict=True):
        a = acc.setdefault(c, [0, 0, 0])
        a[0] += score.get("correct", 0)
        a[1] += score.get("scored", 0)
        a[2] += int("failed" in score)
    rate = {c: (a[0] / a[1] if a[1] and not a[2] else -np.inf) for c, a in acc.items()}
    best = max(rate.values())
    keep = {c for c, r in rate.items() if r >= best - st.prune_margin}
    todo = [i for i, ((c, _), (_, fits)) in enumerate(zip(tasks, early, strict=True))
            if c in keep and fits is not None]
    out = [score for score, _ in early]
    fits = [f if tasks[i][0] in keep else None for i, (_, f) in enumerate(early)]
    del early  # the pruned candidates' fits are not needed again
    pruned = []
    for i, (c, _) in enumerate(tasks):
        if c not in keep and "failed" not in out[i]:
            pruned.append(i)
            out[i]["pruned"] = (f"after {st.prune_after} EM iterations: accuracy "
                                f"{rate[c]:.4f} < best {best:.4f} - {st.prune_margin:g}")
    done = mapper(cvfolds.finish_fold, *zip(*[(tasks[i][0], tasks[i][1], fits[i])
                                               for i in todo], strict=True)) if todo else []
    for i, res in zip(todo, done, strict=True):
        res["seconds"] += out[i]["seconds"]
        out[i] = res
    if pruned and not _any_complete(tasks, out, keep):
        # every survivor failed on some fold: the pruned candidates run to the end after
        # all (from scratch, as unpruned), so the choice is the unpruned run's
        again = mapper(cvfolds.whole_fold, *zip(*[tasks[i] for i in pruned], strict=True))
        for i, res in zip(pruned, again, strict=True):
            res["seconds"] += out[i]["seconds"]
            out[i] = res
    return out


def _any_complete(tasks: list[tuple[tuple, int]], out: list[dict[str, Any]], among: set
                  ) -> bool:
    """Some candidate of ``among`` was scored on every fold without a failure."""
    failed = {c for (c, _), o in zip(tasks, out, strict=True) if "failed" in o}
    return any(c not in failed for c in among)


def choice_table(choice: ModelChoice) -> pd.DataFrame:
    """The candidates' scores, one row each (the fixed size alone in mode ``fixed``)."""
    rows = choice.table or [{"n_states": choice.n_states, "n_mix": choice.n_mix,
                             "covariance": choice.covariance, "chosen": True}]
    return pd.DataFrame(rows).reindex(columns=list(TABLE_COLUMNS))
