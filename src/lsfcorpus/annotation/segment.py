"""Segmentation of an isolated-expression (IE) take into neutral / transition / peak.

Paper section 2.3: one GMM-HMM per IE take, 3 hidden states, 20 mixture components, on the
per-frame blendshape coefficients. The paper does not say which state is which; here it is
decided from the data (:func:`map_states`): each state's *activation* is the mean, over the
frames the Viterbi path assigns to it, of the mean absolute coefficient
``mean_d |x_d|`` (raw coefficients, before any scaling). The least active state is
``"neutral"``, the most active ``"peak"``, every other state ``"transition"`` (with more than
3 states, several states are transition). States the path never visits are
``"transition"``.

Features: the take's raw coefficients, minus the dimensions that are constant on the take
(:class:`~lsfcorpus.annotation.features.FeatureScaler` with ``standardise=False`` unless
asked), with a per-feature variance floor of 1e-3 of the take's variance
(:func:`~lsfcorpus.annotation.train.default_covar_floor`).

Invalid frames (NaN rows): never labelled. The take is split at runs of invalid frames; the
runs of valid frames are the model's sequences (hmmlearn ``lengths``), each decoded on its
own, so no state is carried across a gap; invalid frames get phase None.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lsfcorpus.annotation.evaluate import boundary_errors_ms, known
from lsfcorpus.annotation.features import (
    decimate,
    fit_feature_scaler,
    runs,
    undecimate,
    valid_frames,
)
from lsfcorpus.annotation.gmmhmm import FastGMMHMM
from lsfcorpus.annotation.train import (
    TrainingError,
    check_convergence,
    default_covar_floor,
    fit_gmmhmm,
)

PHASES = ("neutral", "transition", "peak")


@dataclass
class Segmentation:
    """Result of :func:`segment_take`.

    Attributes
    ----------
    phase : (n_frames,) object
        ``"neutral"``, ``"transition"`` or ``"peak"``; None on invalid frames.
    state : (n_frames,) int
        Viterbi state, -1 on invalid frames.
    state_map : dict of int to str
        Phase of each state.
    activation : dict of int to float
        Mean activation of each state's frames (NaN for unvisited states).
    log_likelihood : float
        Final training log-likelihood.
    converged : bool
        From :func:`~lsfcorpus.annotation.train.check_convergence`.
    history : list of float
        EM log-likelihood history.
    status : str
        Convergence status.
    seed : int
        Seed of the kept run.
    warnings : list of str
    model : FastGMMHMM
        The fitted per-take model (not persisted by default).
    """

    phase: np.ndarray
    state: np.ndarray
    state_map: dict[int, str]
    activation: dict[int, float]
    log_likelihood: float
    converged: bool
    history: list[float]
    status: str = "converged"
    seed: int = 0
    warnings: list[str] = field(default_factory=list)
    model: FastGMMHMM | None = None


def activation(X: np.ndarray) -> np.ndarray:
    """Per-frame activation ``mean_d |x_d|`` of raw coefficients.

    Parameters
    ----------
    X : (n_frames, n_shapes) float

    Returns
    -------
    (n_frames,) float (NaN where the frame has NaN)
    """
    return np.abs(np.asarray(X, dtype=float)).mean(axis=1)


def map_states(state: np.ndarray, act: np.ndarray, n_states: int) -> tuple[dict[int, str],
                                                                             dict[int, float]]:
    """Map HMM states to phases by mean activation (lowest neutral, highest peak).

    Parameters
    ----------
    state : (n_frames,) int
        State per frame, -1 where invalid.
    act : (n_frames,) float
        Activation per frame (:func:`activation`).
    n_states : int

    Returns
    -------
    state_map : dict of int to str
    mean_activation : dict of int to float
        NaN for states never visited.

    Examples
    --------
    >>> m, _ = map_states(np.array([0, 0, 1, 2, 2]), np.array([.9, .8, .5, .0, .1]), 3)
    >>> m
    {0: 'peak', 1: 'transition', 2: 'neutral'}
    """
    ok = state >= 0
    counts = np.bincount(state[ok], minlength=n_states).astype(float)
    sums = np.bincount(state[ok], weights=act[ok], minlength=n_states)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(counts > 0, sums / np.where(counts > 0, counts, 1.0), np.nan)
    mapping = {s: "transition" for s in range(n_states)}
    visited = np.flatnonzero(counts > 0)
    if visited.size:
        order = visited[np.argsort(mean[visited], kind="stable")]
        mapping[int(order[0])] = "neutral"
        if order.size > 1:
            mapping[int(order[-1])] = "peak"
    return mapping, {s: float(mean[s]) for s in range(n_states)}


def segment_take(
    X: np.ndarray,
    *,
    n_states: int = 3,
    n_mix: int = 20,
    seed: int | Sequence[int] = 0,
    n_iter: int = 100,
    tol: float = 1e-2,
    tol_per_frame: float | None = None,
    covariance_type: str = "diag",
    standardise: bool = False,
    covar_floor_rel: float = 1e-3,
    frame_step: int = 1,
    min_std: float = 1e-3,
) -> Segmentation:
    """Segment one IE take with a GMM-HMM (paper section 2.3; 3 states, 20 components).

    Parameters
    ----------
    X : (n_frames, n_shapes) float
        Blendshape coefficients of the take; NaN rows are invalid frames.
    n_states, n_mix : int
        Model size (paper: 3 and 20).
    seed : int or sequence of int
        EM seed(s); with several, the best final likelihood among acceptable runs is kept.
    n_iter, tol : int, float
        EM iterations and convergence threshold on the gain (hmmlearn's meaning).
    tol_per_frame : float, optional
        If given, the threshold is ``tol_per_frame * n_frames`` (see
        :func:`~lsfcorpus.annotation.train.train_class_model`).
    covariance_type : {"diag", "spherical", "full", "tied"}
    standardise : bool
        Standardise the take's coefficients before fitting (the paper uses them raw).
    covar_floor_rel : float
        Variance floor as a fraction of each feature's variance on the take.
    frame_step : int
        Fit and decode every ``frame_step``-th frame; phases are held over the skipped
        frames (boundary resolution ``frame_step / rate``).
    min_std : float
        Coefficients with a standard deviation below this on the take are left out.

    Returns
    -------
    Segmentation

    Raises
    ------
    TrainingError
        Too few valid frames, or no seed gave an acceptable model.
    """
    X = np.asarray(X, dtype=float)
    valid = valid_frames(X)
    n_frames = X.shape[0]
    spans = runs(valid)
    if valid.sum() < max(10, 2 * n_states):
        raise TrainingError(f"IE take: only {int(valid.sum())} valid frames, too few to segment "
                            f"into {n_states} states. Fix: check the take's solve (NaN rows) "
                            "or leave this take out")
    try:
        scaler = fit_feature_scaler([X], standardise=standardise, min_std=min_std)
    except ValueError as exc:
        raise TrainingError(f"IE take: {exc}. Fix: check the take's coefficients (a take "
                            "where no shape moves cannot be segmented)") from exc
    F = scaler.transform(X)
    parts = [decimate(F[a:b], frame_step) for a, b in spans]
    Xc = np.concatenate(parts)
    lengths = np.array([len(p) for p in parts])
    floor = default_covar_floor(Xc, rel=covar_floor_rel)
    if tol_per_frame is not None:
        tol = float(tol_per_frame) * Xc.shape[0]
    seeds = [seed] if np.isscalar(seed) else list(seed)  # type: ignore[list-item]
    best: dict[str, Any] | None = None
    notes: list[str] = []
    for sd in seeds:
        model, history, status, message, logs = fit_gmmhmm(
            Xc, lengths, n_states=n_states, n_mix=n_mix, seed=int(sd), n_iter=n_iter, tol=tol,
            covariance_type=covariance_type, covar_floor=floor)
        if status not in ("converged", "max_iter"):
            notes.append(f"IE segmentation seed {sd}: {message}; seed rejected")
            continue
        if best is None or history[-1] > best["history"][-1]:
            best = {"model": model, "history": history, "status": status, "seed": int(sd),
                    "message": message, "logs": logs}
    if best is None:
        raise TrainingError("IE take: the segmentation model failed for every seed ("
                            + "; ".join(notes) + "). Fix: try other seeds, fewer mixture "
                            "components (segment.n_mix) or a larger covariance floor")
    model = best["model"]
    state = np.full(n_frames, -1, dtype=np.int64)
    for (a, b), part in zip(spans, parts, strict=True):
        _, st = model.decode(part)
        state[a:b] = undecimate(st, b - a, frame_step)
    mapping, mean_act = map_states(state, activation(np.where(valid[:, None], X, 0.0)),
                                   n_states)
    phase = np.full(n_frames, None, dtype=object)
    lut = np.array([mapping[s] for s in range(n_states)], dtype=object)
    phase[valid] = lut[state[valid]]
    warn = list(notes)
    if best["status"] == "max_iter":
        warn.append(f"IE segmentation: {best['message']}")
    if sum(v == "peak" for v in mapping.values()) == 0:
        warn.append("IE segmentation: the Viterbi path visits a single state; no peak found")
    warn += [f"IE segmentation: hmmlearn: {m}" for m in best["logs"]]
    return Segmentation(
        phase=phase,
        state=state,
        state_map=mapping,
        activation=mean_act,
        log_likelihood=float(best["history"][-1]),
        converged=check_convergence(best["history"], tol=tol, n_iter=n_iter)[0] == "converged",
        history=list(best["history"]),
        status=best["status"],
        seed=best["seed"],
        warnings=warn,
        model=model,
    )


def phase_to_binary(phase: np.ndarray) -> np.ndarray:
    """Neutral / expressive labels from phases, splitting each transition run at its middle.

    A transition run between a neutral run and a peak run gives its first half to the
    preceding side and its second half to the following one; a transition run at the start
    or end of the take (or next to invalid frames) takes the label of its only neighbour;
    one between two runs of the same kind takes that kind. None stays None.

    Parameters
    ----------
    phase : (n_frames,) object

    Returns
    -------
    (n_frames,) object: ``"neutral"``, ``"expressive"`` or None
    """
    phase = np.asarray(phase, dtype=object)
    n = phase.size
    out = np.full(n, None, dtype=object)
    out[phase == "neutral"] = "neutral"
    out[phase == "peak"] = "expressive"
    trans = phase == "transition"
    for a, b in runs(trans):  # loop over transition runs, not frames
        before = out[a - 1] if a > 0 else None
        after = out[b] if b < n and not trans[b] else None
        if before is None and after is None:
            continue
        if before is None or after is None:
            out[a:b] = before if after is None else after
            continue
        mid = a + (b - a + 1) // 2
        out[a:mid] = before
        out[mid:b] = after
    return out


def manual_to_binary(manual: np.ndarray, neutral: str = "neutral") -> np.ndarray:
    """Neutral / expressive labels from manual labels (None stays None)."""
    manual = np.asarray(manual, dtype=object)
    out = np.full(manual.size, None, dtype=object)
    k = known(manual)
    is_neutral = manual == neutral
    out[k & is_neutral] = "neutral"
    out[k & ~is_neutral] = "expressive"
    return out


def score_segmentation(
    phase: np.ndarray, manual: np.ndarray, rate: float, *, neutral: str = "neutral"
) -> dict[str, Any]:
    """Score an IE segmentation against the manual annotation.

    * ``accuracy``: frame accuracy of neutral versus peak, on the frames whose manual label
      is known (neutral or the emotion) and whose phase is neutral or peak (transition and
      invalid frames are left out; their numbers are reported);
    * ``median_boundary_error_ms``: for every manual neutral/expressive boundary, the
      distance to the nearest predicted boundary, where the predicted neutral/expressive
      sequence splits each transition run at its middle (:func:`phase_to_binary`); median
      over boundaries, in ms (see :func:`lsfcorpus.annotation.evaluate.boundary_errors_ms`).

    Parameters
    ----------
    phase : (n_frames,) object
        From :attr:`Segmentation.phase`.
    manual : (n_frames,) object
        Manual label per frame (emotion name, ``neutral`` or None).
    rate : float
        Frame rate in Hz.
    neutral : str
        The neutral label.

    Returns
    -------
    dict with ``accuracy, n_scored, n_transition, n_invalid, n_unannotated,
    median_boundary_error_ms, n_boundaries``
    """
    phase = np.asarray(phase, dtype=object)
    manual = np.asarray(manual, dtype=object)
    if phase.shape != manual.shape:
        raise ValueError(f"phase and manual labels must have the same length, got "
                         f"{phase.size} and {manual.size}")
    true_bin = manual_to_binary(manual, neutral)
    k = known(true_bin)
    p_valid = known(phase)
    p_trans = phase == "transition"
    scored = k & p_valid & ~p_trans
    pred_expr = phase == "peak"
    true_expr = true_bin == "expressive"
    n_scored = int(scored.sum())
    acc = float((pred_expr[scored] == true_expr[scored]).mean()) if n_scored else float("nan")
    errors = boundary_errors_ms(true_bin, phase_to_binary(phase), rate, return_all=True)
    return {
        "accuracy": acc,
        "n_scored": n_scored,
        "n_transition": int((k & p_trans).sum()),
        "n_invalid": int((k & ~p_valid).sum()),
        "n_unannotated": int((~k).sum()),
        "median_boundary_error_ms": float(np.median(errors)) if errors.size else float("nan"),
        "n_boundaries": int(errors.size),
    }
