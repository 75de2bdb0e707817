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
asked), smoothed in time (below); :func:`segmentation_features` applies that definition with
:meth:`FeatureScaler.features <lsfcorpus.annotation.features.FeatureScaler.features>`, as
every class model and annotator applies its own, so a library caller and the workflow get the
same features. A per-feature variance floor of 1e-3 of the take's
variance (:func:`~lsfcorpus.annotation.train.default_covar_floor`).

Invalid frames (NaN rows): never labelled. The take is split at runs of invalid frames; the
runs of valid frames are the model's sequences (hmmlearn ``lengths``), each decoded on its
own, so no state is carried across a gap; invalid frames get phase None.

Frame noise, and what is done about it (measured on the demo's 200 Hz coefficients solved
from noisy markers): the per-frame noise of the coefficients is white (lag-1 autocorrelation
about 0.1) and as large as the expression signal on most shapes (noise std about 0.04, take
std about 0.05). An HMM treats every frame as independent evidence given its state; with 20
mixture components per state in 45 dimensions, maximum likelihood then prefers to spend two
states on the same region (e.g. neutral), split by noise, over a temporal segmentation, and
the learned ``transmat_`` is not sticky: the Viterbi path changed state about 1,000 times per
take for about 11 manual boundaries. k-means on the raw frames already makes that split, and a
sticky Dirichlet prior on ``transmat_`` does not undo it (the emission log-likelihood
differences, about 15 nats per frame, dwarf any transition cost). Hence, by default:

* **temporal smoothing of the features** (``smooth_s``, default 0.02 s: a Gaussian kernel of
  that standard deviation, half power at about 9 Hz, far above the rate at which facial
  expressions change; :func:`smooth_features`), applied to the features the model is fitted
  and decoded on, per run of valid frames. The model itself is unchanged (the paper's 3 states
  x 20 components on the coefficients); its initialisation (k-means) sees the smoothed frames
  too, so it starts from temporally coherent groups;
* **decoding with a minimum segment duration** (``min_duration_s``, default 0.1 s;
  :func:`min_duration_viterbi`): no state run shorter than that, except where the sequence
  edges cut one;
* optionally a **sticky Dirichlet prior on the transition matrix** (``dwell_prior_s``, off by
  default; :func:`dwell_prior`) with prior mean dwell time ``dwell_s``; EM then maximises the
  posterior, and convergence is checked on it.

Every option is given in seconds and converted to frames with the frame rate (``rate``), so
it means the same time span at any capture rate. ``smooth_s=0, min_duration_s=0,
dwell_prior_s=0`` is the plain per-frame model of earlier versions (same path, bit for bit).
What was used is recorded in :attr:`Segmentation.settings`.

Known limitation of the 3-state reading (measured, not fixed here): the middle state is a
*cluster* of poses, not a phase of motion. When the repetitions of a take differ in intensity
more than a ramp spans, the three clusters become neutral / weaker repetitions / stronger
repetitions, and whole weaker repetitions read "transition" (on the demo: 3 of 12 takes kept
only 2 of their 5-6 repetitions as "peak"). That is not flicker; :func:`score_segmentation`
shows it as missed boundaries.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.annotation.durations import min_duration_viterbi, sticky_transmat
from lsfcorpus.annotation.evaluate import (  # noqa: F401  (re-exported: segmentation scores)
    manual_to_binary,
    match_boundaries,
    phase_to_binary,
    score_segmentation,
)
from lsfcorpus.annotation.features import (  # smooth_features: re-exported for its tests
    decimate,
    fit_feature_scaler,
    runs,
    smooth_features,  # noqa: F401
    undecimate,
    valid_frames,
)
from lsfcorpus.annotation.gmmhmm import FastGMMHMM
from lsfcorpus.annotation.phases import (  # noqa: F401  (re-exported: their old home)
    activation,
    find_peaks,
    half_sample_mode,
    map_states,
)
from lsfcorpus.annotation.train import (
    TrainingError,
    check_convergence,
    default_covar_floor,
    fit_gmmhmm,
)

PHASES = ("neutral", "transition", "peak")
#: Frame rate (Hz) assumed by :func:`segment_take` when it is not given one: the paper's.
DEFAULT_RATE = 200.0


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
    settings : dict
        What was used, for the log: ``rate`` (Hz) and ``rate_assumed`` (True when
        :data:`DEFAULT_RATE` stood in for a missing rate), ``smooth_s`` and
        ``smooth_sigma_frames``, ``min_duration_s`` and ``min_duration_frames``, ``dwell_s``,
        ``dwell_prior_s`` and ``dwell_prior_frames``, ``frame_step``, ``n_states``, ``n_mix``,
        ``covariance_type``, ``standardise``.
    n_state_changes : int
        State changes along the Viterbi path (within runs of valid frames).
    transmat : list of list of float
        The fitted transition matrix (rows sum to 1).

    Notes
    -----
    ``history`` is the monitored EM objective: the log-likelihood, plus the log prior density
    when ``dwell_prior_s > 0``; ``log_likelihood`` is always the plain log-likelihood.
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
    settings: dict[str, Any] = field(default_factory=dict)
    n_state_changes: int = 0
    transmat: list[list[float]] = field(default_factory=list)


def dwell_prior(n_states: int, dwell_frames: float, weight_frames: float) -> np.ndarray:
    """Dirichlet concentration of a sticky transition matrix (hmmlearn's ``transmat_prior``).

    Row ``i`` is ``1 + weight_frames * m_i`` with prior mean ``m_ii = 1 - 1 / dwell_frames``
    (a geometric dwell time of mean ``dwell_frames``) and ``m_ij = (1 / dwell_frames) /
    (n_states - 1)``. The MAP M-step is then ``A_ij ∝ n_ij + weight_frames * m_ij``: the
    prior weighs as much as ``weight_frames`` observed transitions out of each state.

    Parameters
    ----------
    n_states : int
    dwell_frames : float
        Prior mean dwell time in frames (> 1).
    weight_frames : float
        Pseudo-transitions per row (>= 0; 0 gives all ones, i.e. no prior).

    Returns
    -------
    (n_states, n_states) float

    Examples
    --------
    >>> dwell_prior(2, 10.0, 100.0)
    array([[91., 11.],
           [11., 91.]])
    """
    if not dwell_frames > 1:
        raise ValueError(f"the dwell time must be more than one frame, got {dwell_frames!r} "
                         "frames (dwell_s * rate / frame_step)")
    if weight_frames < 0:
        raise ValueError(f"the prior weight must be >= 0, got {weight_frames!r}")
    stay = 1.0 - 1.0 / float(dwell_frames)
    mean = (sticky_transmat(n_states, 1.0 - stay, stay=stay) if n_states > 1
            else np.full((1, 1), stay))
    return 1.0 + float(weight_frames) * mean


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
    rate: float | None = None,
    smooth_s: float = 0.02,
    min_duration_s: float = 0.1,
    dwell_s: float = 1.0,
    dwell_prior_s: float = 0.0,
    peaks: str = "states",
    peak_options: dict[str, float] | None = None,
) -> Segmentation:
    """Segment one IE take with a GMM-HMM (paper section 2.3; 3 states, 20 components).

    Parameters
    ----------
    X : (n_frames, n_shapes) float
        Blendshape coefficients of the take; NaN rows are invalid frames.
    n_states, n_mix : int
        Model size (paper: 3 and 20).
    seed : int or sequence of int
        EM seed(s); with several, the best final objective among acceptable runs is kept.
    n_iter, tol : int, float
        EM iterations and convergence threshold on the gain (hmmlearn's meaning).
    tol_per_frame : float, optional
        If given, the threshold is ``tol_per_frame * n_frames`` (see
        :func:`~lsfcorpus.annotation.train.train_class_model`).
    covariance_type : {"diag", "spherical", "full", "tied"}
    standardise : bool
        Standardise the take's coefficients before fitting (the paper uses them raw).
    covar_floor_rel : float
        Variance floor as a fraction of each feature's variance on the take (after
        smoothing).
    frame_step : int
        Fit and decode every ``frame_step``-th frame (after smoothing, which then also acts
        as the anti-aliasing filter); phases are held over the skipped frames (boundary
        resolution ``frame_step / rate``).
    min_std : float
        Coefficients with a standard deviation below this on the take are left out.
    rate : float, optional
        Frame rate of ``X`` in Hz, to convert the options in seconds to frames. If None,
        :data:`DEFAULT_RATE` (200 Hz, the paper's) is assumed and a warning is recorded:
        pass the take's rate.
    smooth_s : float
        Standard deviation, in seconds, of the Gaussian temporal smoothing applied to the
        features before fitting and decoding (:func:`smooth_features`); 0 disables it.
        Default 0.02 s (half power at about 9 Hz).
    min_duration_s : float
        Minimum duration, in seconds, of a run of one state in the decoded path
        (:func:`min_duration_viterbi`); 0 (or anything below one decoded frame) is the plain
        Viterbi path. Default 0.1 s.
    dwell_s : float
        Prior mean dwell time of a state in seconds (only used when ``dwell_prior_s > 0``).
    dwell_prior_s : float
        Weight of a sticky Dirichlet prior on the transition matrix (:func:`dwell_prior`), in
        seconds of pseudo-observations per state: ``dwell_prior_s * rate / frame_step``
        pseudo-transitions per row. Default 0: no prior (maximum likelihood, as the paper).
    peaks : {"states", "repetitions"}
        ``"states"``: phases are the HMM states mapped by activation (:func:`map_states`).
        ``"repetitions"``: the HMM's neutral state gives the take's neutral pose, and the
        phases come from its repetitions (:func:`find_peaks`): weak repetitions are peaks,
        and a take without one gets no peak frame (a warning says so).
    peak_options : dict, optional
        Keyword options of :func:`find_peaks`.

    Returns
    -------
    Segmentation

    Raises
    ------
    TrainingError
        Too few valid frames, or no seed gave an acceptable model.
    ValueError
        A negative time option or a non-positive rate.
    """
    X = np.asarray(X, dtype=float)
    rate_hz, settings, min_frames, transmat_prior = _segment_settings(
        rate, n_states=n_states, n_mix=n_mix, covariance_type=covariance_type,
        standardise=standardise, frame_step=frame_step, smooth_s=smooth_s,
        min_duration_s=min_duration_s, dwell_s=dwell_s, dwell_prior_s=dwell_prior_s)
    valid = valid_frames(X)
    n_frames = X.shape[0]
    if valid.sum() < max(10, 2 * n_states):
        raise TrainingError(f"IE take: only {int(valid.sum())} valid frames, too few to segment "
                            f"into {n_states} states. Fix: check the take's solve (NaN rows) "
                            "or leave this take out")
    spans, parts = segmentation_features(X, rate_hz, smooth_s=smooth_s, standardise=standardise,
                                         min_std=min_std, frame_step=frame_step)
    Xc = np.concatenate(parts)
    lengths = np.array([len(p) for p in parts])
    if tol_per_frame is not None:
        tol = float(tol_per_frame) * Xc.shape[0]
    notes: list[str] = []
    if settings["rate_assumed"] and (smooth_s > 0 or min_duration_s > 0 or dwell_prior_s > 0):
        notes.append(f"IE segmentation: no frame rate given; {DEFAULT_RATE:g} Hz assumed to "
                     "convert smooth_s / min_duration_s / dwell_s to frames (pass rate=)")
    best = _fit_best_seed(Xc, lengths, [seed] if np.isscalar(seed) else list(seed),  # type: ignore[list-item]
                          notes, n_states=n_states, n_mix=n_mix, n_iter=n_iter, tol=tol,
                          covariance_type=covariance_type,
                          covar_floor=default_covar_floor(Xc, rel=covar_floor_rel),
                          transmat_prior=transmat_prior)
    model = best["model"]
    state = np.full(n_frames, -1, dtype=np.int64)
    n_changes = 0
    for (a, b), part in zip(spans, parts, strict=True):
        _, st = min_duration_viterbi(model.startprob_, model.transmat_,
                                     model._compute_log_likelihood(part), min_frames)
        n_changes += int(np.count_nonzero(st[1:] != st[:-1]))
        state[a:b] = undecimate(st, b - a, frame_step)
    if peaks not in ("states", "repetitions"):
        raise ValueError(f"peaks must be 'states' or 'repetitions', got {peaks!r}")
    phase, mapping, mean_act, warn = _phases(X, valid, state, n_states, rate_hz, peaks,
                                             peak_options, settings)
    warn = notes + warn
    if best["status"] == "max_iter":
        warn.append(f"IE segmentation: {best['message']}")
    if peaks == "states" and sum(v == "peak" for v in mapping.values()) == 0:
        warn.append("IE segmentation: the Viterbi path visits a single state; no peak found")
    warn += [f"IE segmentation: hmmlearn: {m}" for m in best["logs"]]
    ll_hist = getattr(model, "log_likelihood_history_", None) or best["history"]
    return Segmentation(
        phase=phase,
        state=state,
        state_map=mapping,
        activation=mean_act,
        log_likelihood=float(ll_hist[-1]),
        converged=check_convergence(best["history"], tol=tol, n_iter=n_iter)[0] == "converged",
        history=list(best["history"]),
        status=best["status"],
        seed=best["seed"],
        warnings=warn,
        model=model,
        settings=settings,
        n_state_changes=n_changes,
        transmat=np.asarray(model.transmat_, dtype=float).tolist(),
    )


def _segment_settings(
    rate: float | None, *, n_states: int, n_mix: int, covariance_type: str, standardise: bool,
    frame_step: int, smooth_s: float, min_duration_s: float, dwell_s: float,
    dwell_prior_s: float,
) -> tuple[float, dict[str, Any], int, np.ndarray | float]:
    """Checked options of :func:`segment_take` in frames: the rate, the recorded settings,
    the minimum state run and the transition prior."""
    rate_assumed = rate is None
    rate_hz = DEFAULT_RATE if rate is None else float(rate)
    if not rate_hz > 0:
        raise ValueError(f"rate must be a positive frame rate in Hz, got {rate!r}")
    for name, value in (("smooth_s", smooth_s), ("min_duration_s", min_duration_s),
                        ("dwell_s", dwell_s), ("dwell_prior_s", dwell_prior_s)):
        if not value >= 0:
            raise ValueError(f"{name} must be >= 0 seconds, got {value!r}")
    if int(frame_step) < 1:
        raise ValueError(f"frame_step must be a positive integer, got {frame_step!r}")
    step_rate = rate_hz / int(frame_step)
    min_frames = max(1, round(min_duration_s * step_rate))
    prior_weight = float(dwell_prior_s) * step_rate
    transmat_prior: np.ndarray | float = 1.0
    if prior_weight > 0:
        transmat_prior = dwell_prior(n_states, dwell_s * step_rate, prior_weight)
    settings: dict[str, Any] = {
        "rate": rate_hz, "rate_assumed": rate_assumed,
        "smooth_s": float(smooth_s), "smooth_sigma_frames": float(smooth_s) * rate_hz,
        "min_duration_s": float(min_duration_s), "min_duration_frames": min_frames,
        "dwell_s": float(dwell_s), "dwell_prior_s": float(dwell_prior_s),
        "dwell_prior_frames": prior_weight, "frame_step": int(frame_step),
        "n_states": int(n_states), "n_mix": int(n_mix),
        "covariance_type": covariance_type, "standardise": bool(standardise),
    }
    return rate_hz, settings, min_frames, transmat_prior


def segmentation_features(
    X: np.ndarray, rate: float, *, smooth_s: float = 0.02, standardise: bool = False,
    min_std: float = 1e-3, frame_step: int = 1,
) -> tuple[list[tuple[int, int]], list[np.ndarray]]:
    """The features the segmentation model of one IE take sees, per run of valid frames.

    The take's own feature definition (:func:`~lsfcorpus.annotation.features.
    fit_feature_scaler` on the take, with the smoothing ``smooth_s``) applied by the one
    function every annotation model applies its own with
    (:meth:`~lsfcorpus.annotation.features.FeatureScaler.features`: smoothing, then
    selection and optional standardisation), then every ``frame_step``-th frame of each run.

    Returns
    -------
    spans : list of (start, stop)
        The runs of valid frames.
    parts : list of (n_i, n_features) float
        Their decimated features.

    Raises
    ------
    TrainingError
        No coefficient moves on the take.
    """
    try:
        scaler = fit_feature_scaler([X], standardise=standardise, min_std=min_std,
                                    smooth_s=smooth_s)
    except ValueError as exc:
        raise TrainingError(f"IE take: {exc}. Fix: check the take's coefficients (a take "
                            "where no shape moves cannot be segmented)") from exc
    F = scaler.features(X, rate)
    spans = runs(valid_frames(X))
    return spans, [decimate(F[a:b], frame_step) for a, b in spans]


def _fit_best_seed(
    Xc: np.ndarray, lengths: np.ndarray, seeds: Sequence[int], notes: list[str], *,
    n_states: int, n_mix: int, n_iter: int, tol: float, covariance_type: str,
    covar_floor: np.ndarray, transmat_prior: np.ndarray | float,
) -> dict[str, Any]:
    """The segmentation model of the seed with the best final objective among the
    acceptable runs (rejected seeds noted in ``notes``)."""
    best: dict[str, Any] | None = None
    for sd in seeds:
        model, history, status, message, logs = fit_gmmhmm(
            Xc, lengths, n_states=n_states, n_mix=n_mix, seed=int(sd), n_iter=n_iter, tol=tol,
            covariance_type=covariance_type, covar_floor=covar_floor,
            transmat_prior=transmat_prior)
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
    return best


def _phases(
    X: np.ndarray, valid: np.ndarray, state: np.ndarray, n_states: int, rate: float,
    peaks: str, peak_options: dict[str, float] | None, settings: dict[str, Any],
) -> tuple[np.ndarray, dict[int, str], dict[int, float], list[str]]:
    """Phases of the decoded states (:func:`map_states`), or of the repetitions
    (:func:`find_peaks`, recorded in ``settings["peaks"]``), and what to warn about."""
    mapping, mean_act = map_states(state, activation(np.where(valid[:, None], X, 0.0)),
                                   n_states)
    phase = np.full(X.shape[0], None, dtype=object)
    lut = np.array([mapping[s] for s in range(n_states)], dtype=object)
    phase[valid] = lut[state[valid]]
    warn: list[str] = []
    if peaks == "repetitions":
        phase, info = find_peaks(X, phase == "neutral", rate, **(peak_options or {}))
        settings["peaks"] = {"mode": peaks, **info}
        if info["n_repetitions"] == 0:
            warn.append("IE segmentation: no repetition rises above the take's neutral "
                        f"level by {info['threshold'] - info['neutral_level']:.3g}: no peak "
                        "found (every valid frame is neutral)")
    return phase, mapping, mean_act, warn


def segment_ie_take(
    X: np.ndarray,
    rate: float,
    manual: np.ndarray,
    *,
    emotion: str,
    shapes: Sequence[str],
    seed: int,
    boundary_tolerance_s: float = 0.2,
    **options: Any,
) -> tuple[Segmentation, pd.DataFrame, dict[str, Any]]:
    """The segment stage on one IE take: :func:`segment_take` (``options`` are its keyword
    options), scored against the manual labels when the take has any
    (:func:`score_segmentation`).

    Returns
    -------
    seg : Segmentation
    table : DataFrame
        ``frame, time_s, phase, label_manual`` per frame.
    meta : dict
        What the segmentation table records beside it (``score`` None without manual
        labels).
    """
    seg = segment_take(X, seed=seed, rate=rate, **options)
    score = (score_segmentation(seg.phase, manual, rate, tolerance_s=boundary_tolerance_s)
             if any(m is not None for m in manual) else None)
    n = len(X)
    table = pd.DataFrame({"frame": np.arange(n), "time_s": np.arange(n) / rate,
                          "phase": seg.phase, "label_manual": manual})
    meta = {
        "stage": "segment",
        "rate": rate,
        "emotion": emotion,
        "shapes": shapes,
        "state_map": {str(k): v for k, v in seg.state_map.items()},
        "log_likelihood": seg.log_likelihood,
        "converged": seg.converged,
        "history": list(seg.history),
        "score": score,
        "seed": seed,
        "settings": seg.settings,
        "n_state_changes": int(seg.n_state_changes),
        "transmat": np.asarray(seg.transmat).tolist(),
        "warnings": list(seg.warnings),
    }
    return seg, table, meta
