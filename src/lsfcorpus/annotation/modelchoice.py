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
"""

from __future__ import annotations

import os
import time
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


# Worker state: the decimated takes and folds, set once per process (not pickled per task).
_STATE: dict[str, Any] = {}


def _init_worker(takes: list[CVTake], folds: list[list[np.ndarray]], settings: CVSettings,
                 classes: list[str], durations: Any) -> None:
    from lsfcorpus.annotation.gmmhmm import blas_threads_limit

    _STATE.update(takes=takes, folds=folds, settings=settings, classes=classes,
                  durations=durations)
    _STATE["limit"] = blas_threads_limit(1)
    _STATE["limit"].__enter__()


def _score_fold(candidate: tuple[int, int, str], j: int) -> dict[str, Any]:
    """Train every class model of one candidate on fold ``j``'s training frames, decode the
    held-out frames; accuracy counts, held-out log-likelihood and fallbacks."""
    from lsfcorpus.annotation.composite import build_composite
    from lsfcorpus.annotation.decode import annotate
    from lsfcorpus.annotation.train import train_class_model
    from lsfcorpus.errors import TrainingError

    t0 = time.perf_counter()
    takes: list[CVTake] = _STATE["takes"]
    held: list[np.ndarray] = _STATE["folds"][j]
    st: CVSettings = _STATE["settings"]
    n_states, n_mix, cov = candidate
    train_seqs = class_sequences(takes, [~m for m in held])
    held_seqs = class_sequences(takes, held)
    models, fallbacks, ll, n_ll = {}, [], 0.0, 0
    for cls in _STATE["classes"]:
        try:
            res = train_class_model(train_seqs.get(cls, []), n_states=n_states, n_mix=n_mix,
                                    seeds=(st.seed,), n_iter=st.n_iter, covariance_type=cov,
                                    covar_floor=st.covar_floor, class_name=cls)
        except TrainingError as exc:
            return {"failed": f"{cls}: {exc}", "seconds": time.perf_counter() - t0}
        if res.fallback:
            fallbacks.append(f"{cls}: {res.fallback}")
        models[cls] = res.model
        for seq in held_seqs.get(cls, []):
            if len(seq):
                ll += float(res.model.score(seq))
                n_ll += len(seq)
    ordered = {c: models[c] for c in _STATE["classes"]}
    comp = build_composite(ordered, st.prob_out, decoding=st.decoding,
                           durations=_STATE["durations"])
    correct = scored = 0
    for t, m in zip(takes, held, strict=True):
        ref = t.ref()
        for a, b in runs(m):
            ann = annotate(comp, t.F[a:b], scaled=True, frame_step=1)
            r = ref[a:b]
            k = np.array([x is not None for x in r])
            correct += int(np.sum(ann.label[k] == r[k]))
            scored += int(k.sum())
    return {"correct": correct, "scored": scored, "loglik": ll, "n_loglik": n_ll,
            "fallbacks": fallbacks, "seconds": time.perf_counter() - t0}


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
    if workers == 1:
        _init_worker(*args)
        try:
            out = [_score_fold(c, j) for c, j in tasks]
        finally:
            _STATE["limit"].__exit__(None, None, None)
            _STATE.clear()
    else:
        import multiprocessing

        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                                 initializer=_init_worker, initargs=args) as pool:
            out = list(pool.map(_score_fold, *zip(*tasks, strict=True)))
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
        })
    key = "accuracy" if st.criterion == "accuracy" else "loglik_per_frame"
    ok = [r for r in table if np.isfinite(r[key])]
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
                 "n_parameters", "chosen", "seconds", "fallbacks", "failed")


def choice_table(choice: ModelChoice) -> pd.DataFrame:
    """The candidates' scores, one row each (the fixed size alone in mode ``fixed``)."""
    rows = choice.table or [{"n_states": choice.n_states, "n_mix": choice.n_mix,
                             "covariance": choice.covariance, "chosen": True}]
    return pd.DataFrame(rows).reindex(columns=list(TABLE_COLUMNS))
