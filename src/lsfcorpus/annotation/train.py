"""Training of GMM-HMMs: several seeds, a real convergence check, repairs and fallbacks.

The paper trains one GMM-HMM per class (5 states, 20 components; section 2.3). Trained
directly with hmmlearn 0.3.3 on blendshape coefficients that model is fragile (see
method-notes, "What a straightforward implementation runs into"): states that lose all
responsibility come back with NaN mixture weights, states never left come back with all-zero
``transmat_`` rows, dimensions that sit at 0 give degenerate covariances, and
``monitor_.converged`` says True while the likelihood falls. Here:

* **initialisation** is our own and reproducible (k-means over states, then over mixture
  components inside each state; start and transition probabilities counted from the k-means
  labels): hmmlearn's own initialisation draws from the global NumPy RNG for small clusters;
* **M-step repairs** (:class:`~lsfcorpus.annotation.gmmhmm.FastGMMHMM` with ``repair=True``):
  dead states and components keep their previous parameters, empty ``transmat_`` rows keep
  their previous row; each repair is counted and reported in :attr:`TrainResult.warnings`;
* **covariance floor**: after every M-step each variance is raised to at least
  ``covar_floor`` (default 1e-3 in feature units: with standardised features, 1e-3 of the
  pooled training variance of each feature; a shape that never moves inside one class would
  otherwise get a variance of 0 there and make any later movement infinitely unlikely).
  Per-feature floors from the pooled training frames: :func:`default_covar_floor`. It is an
  explicit floor, not a prior, because hmmlearn ignores ``min_covar`` during fit (its issue
  #365) and an inverse-gamma prior's effect vanishes for well-populated components; clamping
  is the exact constrained maximiser, so EM stays monotone;
* **convergence is checked for real** by :func:`check_convergence` on the likelihood history;
* **seeds**: each seed is trained, the best likelihood among the acceptable ones is kept;
* **fallback**: when a size cannot be trained (too few frames for its components) or every
  seed fails (falling or non-finite likelihood), the next size of the ladder is tried: fewer
  mixture components (n_mix, n_mix/2, n_mix/4, 3, 1), then fewer states with one component.
  The result names the fallback in :attr:`TrainResult.fallback`. If nothing can be trained,
  :class:`TrainingError` names the class and the fix;
* **model size by data** (option, off by default so the paper's parameters are the
  defaults): ``select_n_mix=(1, 2, 3, 5, 10, 20)`` trains each size and keeps the lowest BIC.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lsfcorpus.annotation.classfit import ClassFit
from lsfcorpus.annotation.emfit import (  # noqa: F401  (re-exported: their old home)
    ABS_DROP_TOL,
    REL_DROP_TOL,
    check_convergence,
    default_covar_floor,
    fit_gmmhmm,
    initial_parameters,
)
from lsfcorpus.annotation.features import decimate, runs, valid_frames
from lsfcorpus.annotation.gmmhmm import FastGMMHMM
from lsfcorpus.errors import TrainingError


@dataclass
class TrainResult:
    """A trained GMM-HMM and how it was obtained.

    Attributes
    ----------
    model : FastGMMHMM
        The kept model (best log-likelihood among the acceptable seeds of the kept size).
    log_likelihood : float
        Final training log-likelihood of the kept model (natural log, summed over frames).
    converged : bool
        True when the history is monotone (within rounding) and the last gain is below
        ``tol``: checked by :func:`check_convergence`, not hmmlearn's flag.
    history : list of float
        Log-likelihood after each EM iteration.
    seed : int
        Seed of the kept model.
    warnings : list of str
        Everything a user should know: repairs, fallbacks, seeds that failed, hmmlearn's own
        log messages.
    fallback : str or None
        Description of the fallback taken, None if the requested size was trained.
    status : str
        ``"converged"``, ``"max_iter"`` (monotone, still improving at ``n_iter``),
        ``"falling"`` or ``"nonfinite"``.
    class_name : str or None
    n_frames : int
        Training frames used (after decimation).
    n_states, n_mix : int
        Size of the kept model.
    repairs : dict of str to int
        Repairs made while training the kept model (see ``FastGMMHMM.repairs_``).
    attempts : list of dict
        One entry per (size, seed) tried: ``n_states, n_mix, seed, log_likelihood, status,
        n_iter``.
    selection : dict or None
        With ``select_n_mix``: the grid, the BIC per size and the chosen size.
    bic : float
        BIC of the kept model on its training frames.
    """

    model: FastGMMHMM
    log_likelihood: float
    converged: bool
    history: list[float]
    seed: int
    warnings: list[str] = field(default_factory=list)
    fallback: str | None = None
    status: str = "converged"
    class_name: str | None = None
    n_frames: int = 0
    n_states: int = 0
    n_mix: int = 0
    repairs: dict[str, int] = field(default_factory=dict)
    attempts: list[dict[str, Any]] = field(default_factory=list)
    selection: dict[str, Any] | None = None
    bic: float = float("nan")


def n_free_parameters(n_states: int, n_mix: int, n_features: int, covariance_type: str) -> int:
    """Free scalars of a GMM-HMM (as hmmlearn's ``_get_n_fit_scalars_per_param``, summed)."""
    per_cov = {
        "spherical": n_states * n_mix,
        "diag": n_states * n_mix * n_features,
        "full": n_states * n_mix * n_features * (n_features + 1) // 2,
        "tied": n_states * n_features * (n_features + 1) // 2,
    }[covariance_type]
    return ((n_states - 1) + n_states * (n_states - 1) + n_states * n_mix * n_features
            + per_cov + n_states * (n_mix - 1))


def size_ladder(n_states: int, n_mix: int) -> list[tuple[int, int]]:
    """Sizes tried in order: the requested one, fewer components, then fewer states.

    Examples
    --------
    >>> size_ladder(5, 20)
    [(5, 20), (5, 10), (5, 5), (5, 3), (5, 1), (4, 1), (3, 1), (2, 1), (1, 1)]
    """
    mixes = sorted({m for m in (n_mix, n_mix // 2, n_mix // 4, 3, 1) if 1 <= m <= n_mix},
                   reverse=True)
    ladder = [(n_states, m) for m in mixes]
    ladder += [(s, 1) for s in range(n_states - 1, 0, -1)]
    return ladder


def _prepare_sequences(
    sequences: Sequence[np.ndarray], frame_step: int
) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate the valid runs of every sequence (NaN rows split a sequence)."""
    parts: list[np.ndarray] = []
    width: int | None = None
    for seq in sequences:
        seq = np.asarray(seq, dtype=float)
        if seq.ndim != 2:
            raise ValueError(f"each training sequence must be (n_frames, n_features), got "
                             f"shape {seq.shape}")
        if width is None:
            width = seq.shape[1]
        elif seq.shape[1] != width:
            raise ValueError(f"training sequences have different widths ({width} and "
                             f"{seq.shape[1]})")
        for a, b in runs(valid_frames(seq)):
            part = decimate(seq[a:b], frame_step)
            if len(part):
                parts.append(part)
    if not parts:
        return np.empty((0, width or 0)), np.empty(0, dtype=np.int64)
    return np.concatenate(parts), np.array([len(p) for p in parts], dtype=np.int64)


def _bic(model: FastGMMHMM, log_likelihood: float, n_frames: int) -> float:
    p = n_free_parameters(model.n_components, model.n_mix, model.means_.shape[-1],
                          model.covariance_type)
    return float(-2.0 * log_likelihood + p * np.log(max(n_frames, 1)))


def _train_size(
    *, X: np.ndarray, lengths: np.ndarray, n_states: int, n_mix: int, seeds: Sequence[int],
    n_iter: int, tol: float, covariance_type: str, covar_floor: Any,
    attempts: list[dict[str, Any]], notes: list[str], label: str,
) -> dict[str, Any] | None:
    """Train every seed at one size; return the best acceptable run, or None."""
    fit = ClassFit(X, lengths, ladder=[(n_states, n_mix)], seeds=seeds, n_iter=n_iter, tol=tol,
                   covariance_type=covariance_type, covar_floor=covar_floor,
                   min_frames_per_component=0.0, label=label)
    best, _ = fit.finish()
    attempts += fit.attempts
    notes += fit.notes
    return best


def train_class_model(
    sequences: Sequence[np.ndarray],
    *,
    n_states: int = 5,
    n_mix: int = 20,
    seeds: Sequence[int] = (0, 1, 2),
    n_iter: int = 100,
    tol: float = 1e-2,
    tol_per_frame: float | None = None,
    covariance_type: str = "diag",
    covar_floor: float | np.ndarray = 1e-3,
    frame_step: int = 1,
    min_frames_per_component: float = 5.0,
    min_frames: int = 10,
    select_n_mix: Sequence[int] | None = None,
    fallback: bool = True,
    class_name: str | None = None,
    prune_after: int | None = None,
    init_cache: dict | None = None,
) -> TrainResult:
    """Train one class GMM-HMM (paper section 2.3: ``HMM[expr]`` or ``HMM[neutral_expr]``).

    Parameters
    ----------
    sequences : sequence of (n_frames_i, n_features) float
        Training sub-sequences (features already scaled); NaN rows split a sequence.
    n_states, n_mix : int
        Requested size (paper: 5 states, 20 components).
    seeds : sequence of int
        One EM run per seed; the best final log-likelihood among acceptable runs is kept.
    n_iter, tol : int, float
        EM iterations and convergence threshold on the gain of the total log-likelihood
        (hmmlearn's meaning, natural-log units).
    tol_per_frame : float, optional
        If given, the threshold is ``tol_per_frame * n_frames`` instead of ``tol`` (a
        scale-free criterion: hmmlearn's absolute 1e-2 is rarely reached within 100
        iterations on thousands of frames; measured here: gain ~7 nats/iteration after 100
        iterations on a 3,300-frame take, 5.6e5 total).
    covariance_type : {"diag", "spherical", "full", "tied"}
    covar_floor : float or (n_features,) float
        Variance floor in feature units (default 1e-3: meant for standardised features;
        for raw coefficients pass :func:`default_covar_floor` of the pooled training frames).
    frame_step : int
        Train on every ``frame_step``-th frame of each sequence (decode at the same step).
    min_frames_per_component : float
        A size needs at least ``min_frames_per_component * n_states * n_mix`` frames.
    min_frames : int
        Below this many frames nothing is trained: :class:`TrainingError`.
    select_n_mix : sequence of int, optional
        If given, train each of these ``n_mix`` (feasible ones) and keep the lowest BIC.
    fallback : bool
        Walk :func:`size_ladder` when a size is infeasible or fails; if False, raise instead.
    class_name : str, optional
        For messages.
    prune_after : int, optional
        With several seeds: advance every seed this many EM iterations, then finish only the
        one with the best objective (its iterations are the same as unpruned; a seed that
        would have overtaken it later is lost). None (default): every seed to the end. Off in
        the workflow: on the demo (3 seeds, 30 iterations, 36 class models) the leader after
        3 iterations was the final winner for 20 classes only, after 10 for 26, after 15
        for 30, so pruning would change the trained models.
    init_cache : dict, optional
        k-means results shared with other calls on the same sequences, frame step and
        ``covar_floor`` (:func:`~lsfcorpus.annotation.emfit.initial_parameters`).

    Returns
    -------
    TrainResult

    Raises
    ------
    TrainingError
        Too few frames for even one state and one component, or every size failed.
    """
    fit = start_class_fit(
        sequences, n_states=n_states, n_mix=n_mix, seeds=seeds, n_iter=n_iter, tol=tol,
        tol_per_frame=tol_per_frame, covariance_type=covariance_type, covar_floor=covar_floor,
        frame_step=frame_step, min_frames_per_component=min_frames_per_component,
        min_frames=min_frames, fallback=fallback, class_name=class_name,
        init_cache=init_cache, start=not select_n_mix)
    selection: dict[str, Any] | None = None
    if select_n_mix:
        opts = {"X": fit.X, "lengths": fit.lengths, "seeds": seeds, "n_iter": n_iter,
                "tol": fit.fit_args["tol"], "covariance_type": covariance_type,
                "covar_floor": covar_floor, "attempts": fit.attempts, "notes": fit.notes,
                "label": fit.label}
        run, selection = _select_n_mix(select_n_mix, n_states, min_frames_per_component, opts)
        if run is not None:
            return _result(run, fit.X.shape[0], fit.notes, fit.attempts, None, class_name,
                           selection)
        fit.start()
    if prune_after is not None and len(seeds) > 1:
        fit.advance(int(prune_after))
        fit.prune(1)
    return finish_class_fit(fit, class_name=class_name, fallback=fallback,
                            selection=selection)


def start_class_fit(
    sequences: Sequence[np.ndarray],
    *,
    n_states: int,
    n_mix: int,
    seeds: Sequence[int],
    n_iter: int,
    tol: float = 1e-2,
    tol_per_frame: float | None = None,
    covariance_type: str = "diag",
    covar_floor: float | np.ndarray = 1e-3,
    frame_step: int = 1,
    min_frames_per_component: float = 5.0,
    min_frames: int = 10,
    fallback: bool = True,
    class_name: str | None = None,
    init_cache: dict | None = None,
    start: bool = True,
) -> ClassFit:
    """The fits of :func:`train_class_model` started, not run (a
    :class:`~lsfcorpus.annotation.classfit.ClassFit`; :func:`finish_class_fit` ends them).

    Raises
    ------
    TrainingError
        Too few frames for even one state and one component.
    """
    label = f"class {class_name!r}" if class_name else "model"
    X, lengths = _prepare_sequences(sequences, frame_step)
    n = X.shape[0]
    if tol_per_frame is not None:
        tol = float(tol_per_frame) * n
    if n < max(min_frames, 2):
        raise TrainingError(
            f"{label}: only {n} valid training frames (need at least {max(min_frames, 2)}). "
            "Fix: annotate or capture more of this class, check that its IE segmentation "
            "found peak/neutral frames, or lower frame_step")
    return ClassFit(X, lengths, ladder=size_ladder(n_states, n_mix) if fallback
                    else [(n_states, n_mix)], seeds=seeds, n_iter=n_iter, tol=tol,
                    covariance_type=covariance_type, covar_floor=covar_floor,
                    min_frames_per_component=min_frames_per_component, label=label,
                    init_cache=init_cache, start=start)


def finish_class_fit(
    fit: ClassFit, *, class_name: str | None = None, fallback: bool = True,
    selection: dict[str, Any] | None = None,
) -> TrainResult:
    """The :class:`TrainResult` of a started :class:`~lsfcorpus.annotation.classfit.ClassFit`
    (its runs finished, the ladder walked as :func:`train_class_model` walks it).

    Raises
    ------
    TrainingError
        No size of the ladder could be trained.
    """
    run, fb = fit.finish()
    if run is not None:
        return _result(run, fit.X.shape[0], fit.notes, fit.attempts, fb, class_name, selection)
    raise TrainingError(
        f"{fit.label}: no model could be trained from {fit.X.shape[0]} frames "
        f"({'; '.join(fit.reasons)}). Fix: provide more training frames for this class, lower "
        "n_states/n_mix, or raise covar_floor" + ("" if fallback else ", or enable the "
                                                 "fallback"))


def _select_n_mix(
    select_n_mix: Sequence[int], n_states: int, min_frames_per_component: float,
    fit: dict[str, Any],
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """The run of the lowest-BIC ``n_mix`` of the grid and the selection record, or
    ``(None, None)`` when no size of the grid trains (noted: the ladder follows)."""
    n, label, notes = fit["X"].shape[0], fit["label"], fit["notes"]
    grid = sorted({int(m) for m in select_n_mix if int(m) >= 1})
    table = []
    best_sel: tuple[float, int, dict[str, Any]] | None = None
    for m in grid:
        if n < min_frames_per_component * n_states * m:
            table.append({"n_mix": m, "bic": None, "reason": "too few frames"})
            continue
        run = _train_size(n_states=n_states, n_mix=m, **fit)
        if run is None:
            table.append({"n_mix": m, "bic": None, "reason": "every seed failed"})
            continue
        bic = _bic(run["model"], run["ll"], n)
        table.append({"n_mix": m, "bic": bic, "log_likelihood": run["ll"]})
        if best_sel is None or bic < best_sel[0]:
            best_sel = (bic, m, run)
    if best_sel is None:
        notes.append(f"{label}: no size of the BIC grid {grid} could be trained; "
                     "falling back to the size ladder")
        return None, None
    notes.append(f"{label}: n_mix chosen by BIC from {grid}: {best_sel[1]}")
    return best_sel[2], {"criterion": "bic", "grid": grid, "table": table,
                         "chosen_n_mix": best_sel[1]}


def _result(
    run: dict[str, Any], n: int, notes: list[str], attempts: list[dict[str, Any]],
    fallback: str | None, class_name: str | None, selection: dict[str, Any] | None,
) -> TrainResult:
    model: FastGMMHMM = run["model"]
    label = f"class {class_name!r}" if class_name else "model"
    repairs = {k: int(v) for k, v in sorted(getattr(model, "repairs_", {}).items()) if v}
    warn = list(notes)
    if run["status"] == "max_iter":
        warn.append(f"{label}: {run['message']}")
    explain = {
        "dead_states": "state(s) lost all responsibility and kept their previous parameters "
                       "(hmmlearn would give NaN mixture weights)",
        "dead_components": "mixture component(s) lost all responsibility and kept their "
                           "previous mean/covariance",
        "zero_transmat_rows": "all-zero transmat_ row(s) kept their previous row",
        "nonfinite_restored": "non-finite parameter value(s) restored",
        "covars_floored": "variance(s) (or eigenvalues) held at the covariance floor in the "
                          "final model",
    }
    if "covars_floored" in repairs:
        floor = np.asarray(model.covar_floor, dtype=float)
        if model.covariance_type == "diag":
            at_floor = int((model.covars_ <= floor * (1 + 1e-9)).sum())
        elif model.covariance_type == "spherical":
            at_floor = int((model.covars_ <= floor.min() * (1 + 1e-9)).sum())
        else:
            at_floor = int((np.linalg.eigvalsh(model.covars_) <= floor.min() * (1 + 1e-6)).sum())
        repairs["covars_floored"] = at_floor
        if not at_floor:
            del repairs["covars_floored"]
    for k, v in repairs.items():
        warn.append(f"{label}: repaired over EM: {v} {explain.get(k, k)}")
    for m in run["logs"]:
        warn.append(f"{label}: hmmlearn: {m}")
    return TrainResult(
        model=model,
        log_likelihood=float(run["ll"]),
        converged=run["status"] == "converged",
        history=list(run["history"]),
        seed=int(run["seed"]),
        warnings=warn,
        fallback=fallback,
        status=run["status"],
        class_name=class_name,
        n_frames=n,
        n_states=int(model.n_components),
        n_mix=int(model.n_mix),
        repairs=repairs,
        attempts=attempts,
        selection=selection,
        bic=_bic(model, float(run["ll"]), n),
    )
