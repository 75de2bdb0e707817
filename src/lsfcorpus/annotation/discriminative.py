"""A second annotator, beyond the paper (issue 4, section 8): a discriminative frame
classifier smoothed by the composite model's transition structure.

1. A linear classifier of the standardised coefficients: linear discriminant analysis
   (``method="lda"``, least-squares solver with Ledoit-Wolf shrinkage, robust to the strong
   collinearity of blendshape coefficients) or multinomial logistic regression
   (``method="logistic"``). It gives per-frame class posteriors ``p(c | x_t)``.
2. Smoothing: a "sticky" HMM over the classes (``neutral`` and each emotion) with the same
   switching structure as eq. 8: stay in the class with probability ``1 - prob_out``, move
   to each other class with ``prob_out / (n_classes - 1)``; start probabilities are the
   training class frequencies. Emissions are the scaled likelihoods
   ``p(c | x_t) / p(c)`` (the hybrid HMM/classifier trick: proportional to ``p(x_t | c)``
   up to a per-frame factor that changes neither the Viterbi path nor the posteriors).
   The label is the Viterbi path; the confidence is the forward-backward posterior of the
   chosen class.

Training labels come from the IE segmentation: peak frames carry the emotion, neutral frames
``"neutral"``; transition frames (``"transition"``) and frames labelled None are left out.
Invalid frames are handled as in :mod:`lsfcorpus.annotation.decode`.

The model is stored as plain arrays (``coef``, ``intercept``, ``log_prior``), so it can be
saved without pickle (:mod:`lsfcorpus.annotation.persist`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lsfcorpus.annotation import _hmmlearn
from lsfcorpus.annotation.composite import PROB_OUT, check_decoding, check_prob_out
from lsfcorpus.annotation.decode import Annotation
from lsfcorpus.annotation.durations import (  # sticky_transmat: re-exported, its old home
    DurationModel,
    duration_decode,
    sticky_transmat,
    tempered,
)
from lsfcorpus.annotation.emissions import logsumexp_axis
from lsfcorpus.annotation.features import (
    ActorNorm,
    FeatureScaler,
    decimate,
    fit_feature_scaler,
    runs,
    undecimate,
    valid_frames,
)
from lsfcorpus.annotation.scoring import known

EXCLUDED_LABELS = ("transition",)


@dataclass
class DiscriminativeModel:
    """A linear frame classifier plus its sticky smoothing.

    Attributes
    ----------
    classes : list of str
        Class labels (``"neutral"`` and the emotions).
    coef : (n_classes, n_features) float
    intercept : (n_classes,) float
        ``log p(c | x) = log_softmax(x @ coef.T + intercept)`` on scaled features.
    log_prior : (n_classes,) float
        Log training frequencies of the classes.
    scaler : FeatureScaler
    prob_out : float
        Probability of switching class at each (decimated) frame.
    method : str
        ``"lda"`` or ``"logistic"``.
    frame_step : int
        Decimation used in training and for smoothing.
    n_train : dict of str to int
        Training frames per class.
    decoding : {"paper", "duration"}
        ``"paper"``: the sticky smoothing above; ``"duration"``: explicit label durations
        (:mod:`lsfcorpus.annotation.durations`).
    durations : DurationModel or None
    """

    classes: list[str]
    coef: np.ndarray
    intercept: np.ndarray
    log_prior: np.ndarray
    scaler: FeatureScaler
    prob_out: float = PROB_OUT
    method: str = "lda"
    frame_step: int = 1
    n_train: dict[str, int] = field(default_factory=dict)
    decoding: str = "paper"
    durations: DurationModel | None = None

    def __post_init__(self) -> None:
        check_decoding(self.decoding, self.durations)

    def log_proba(self, F: np.ndarray) -> np.ndarray:
        """Per-frame log posteriors ``log p(c | x)``.

        Parameters
        ----------
        F : (n_frames, n_features) float
            Scaled features, finite.

        Returns
        -------
        (n_frames, n_classes) float
        """
        z = F @ self.coef.T + self.intercept
        return z - logsumexp_axis(z, axis=1)[:, None]


def _collect(
    X_list: Sequence[np.ndarray], y_list: Sequence[Any], exclude: Sequence[str], frame_step: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if len(X_list) != len(y_list):
        raise ValueError(f"{len(X_list)} coefficient arrays but {len(y_list)} label arrays")
    xs, ys = [], []
    for i, (X, y) in enumerate(zip(X_list, y_list, strict=True)):
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=object)
        if y.shape != (X.shape[0],):
            raise ValueError(f"take {i}: {X.shape[0]} frames but {y.size} labels")
        keep = valid_frames(X) & known(y) & ~np.isin(y, list(exclude))
        idx = np.flatnonzero(keep)[:: int(frame_step)]
        xs.append(X[idx])
        ys.append(y[idx].astype(str))
    return xs, ys


def train_discriminative(
    X_list: Sequence[np.ndarray],
    y_list: Sequence[Any],
    *,
    method: str = "lda",
    prob_out: float = PROB_OUT,
    standardise: bool = True,
    scaler: FeatureScaler | None = None,
    shrinkage: str | float | None = "auto",
    C: float = 1.0,
    max_iter: int = 1000,
    frame_step: int = 1,
    exclude: Sequence[str] = EXCLUDED_LABELS,
    decoding: str = "paper",
    durations: DurationModel | None = None,
) -> DiscriminativeModel:
    """Train the discriminative annotator.

    Parameters
    ----------
    X_list : sequence of (n_frames_i, n_shapes) float
        Raw coefficients of the training takes (NaN rows are left out).
    y_list : sequence of (n_frames_i,) object
        Per-frame training labels: an emotion on peak frames, ``"neutral"`` on neutral
        frames; None and the ``exclude`` labels (transition) are left out.
    method : {"lda", "logistic"}
    prob_out : float
        Class-switch probability of the smoothing (as eq. 8's probOut).
    standardise : bool
        Standardise the coefficients (fitted on the training takes) when ``scaler`` is None.
    scaler : FeatureScaler, optional
        Use this scaler instead of fitting one.
    shrinkage : "auto", float or None
        LDA covariance shrinkage.
    C, max_iter : float, int
        Logistic regression regularisation and iterations.
    frame_step : int
        Use every ``frame_step``-th labelled frame.
    exclude : sequence of str
        Labels left out of training.
    decoding, durations
        See :class:`DiscriminativeModel`.

    Returns
    -------
    DiscriminativeModel

    Raises
    ------
    ValueError
        Fewer than 2 classes with training frames, or an unknown method.
    """
    check_prob_out(prob_out)
    xs, ys = _collect(X_list, y_list, exclude, frame_step)
    X = np.concatenate(xs) if xs else np.empty((0, 0))
    y = np.concatenate(ys) if ys else np.empty(0, dtype=str)
    classes, counts = np.unique(y, return_counts=True)
    if classes.size < 2:
        raise ValueError(f"the discriminative annotator needs training frames of at least 2 "
                         f"classes, got {dict(zip(classes.tolist(), counts.tolist(), strict=True))}"
                         ". Fix: check that the IE segmentation found peak and neutral frames")
    if scaler is None:
        scaler = fit_feature_scaler(list(X_list), standardise=standardise)
    F = scaler.transform(X)
    # scikit-learn is imported here, not at module level: annotating needs only the arrays
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression

    if method == "lda":
        clf: Any = LinearDiscriminantAnalysis(solver="lsqr", shrinkage=shrinkage)
    elif method == "logistic":
        clf = LogisticRegression(C=C, max_iter=max_iter)
    else:
        raise ValueError(f"method must be 'lda' or 'logistic', got {method!r}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        clf.fit(F, y)
    coef = np.asarray(clf.coef_, dtype=float)
    intercept = np.asarray(clf.intercept_, dtype=float).ravel()
    if coef.shape[0] == 1:  # binary: decision = log p1/p0  ->  logits [0, d]
        coef = np.vstack([np.zeros_like(coef), coef])
        intercept = np.array([0.0, intercept[0]])
    order = [list(clf.classes_).index(c) for c in classes]
    prior = counts / counts.sum()
    return DiscriminativeModel(
        classes=[str(c) for c in classes],
        coef=coef[order],
        intercept=intercept[order],
        log_prior=np.log(prior),
        scaler=scaler,
        prob_out=float(prob_out),
        method=method,
        frame_step=int(frame_step),
        n_train={str(c): int(k) for c, k in zip(classes, counts, strict=True)},
        decoding=decoding,
        durations=durations,
    )


def annotate_discriminative(
    model: DiscriminativeModel,
    X: np.ndarray,
    *,
    lengths: Sequence[int] | None = None,
    smooth: bool = True,
    frame_step: int | None = None,
    rate: float | None = None,
    actor: ActorNorm | None = None,
    decoding: str | None = None,
    temperature: float = 1.0,
) -> Annotation:
    """Label every frame of a take with the discriminative annotator.

    Parameters
    ----------
    model : DiscriminativeModel
    X : (n_frames, n_shapes) float
        Raw coefficients; NaN rows are invalid frames (label None, confidence NaN). The
        model's feature definition is applied (``model.scaler.features``).
    lengths : sequence of int, optional
        Lengths of concatenated takes.
    smooth : bool
        Sticky Viterbi smoothing (default); False gives the per-frame argmax and posterior.
    frame_step : int, optional
        Smooth on every ``frame_step``-th frame (default ``model.frame_step``); labels are
        held over skipped frames.
    rate : float, optional
        Frame rate (Hz); needed when the model's features are smoothed.
    actor : ActorNorm, optional
        The actor's normalisation, when the model's features use one.
    decoding : {"paper", "duration"}, optional
        Override ``model.decoding``.
    temperature : float
        Calibration of the confidence; the labels do not depend on it.

    Returns
    -------
    Annotation
        ``state`` is the class index in ``model.classes``; ``class_name`` equals ``label``.
    """
    X = model.scaler.prepare(np.asarray(X, dtype=float), rate, actor)
    valid = valid_frames(X)
    n = X.shape[0]
    step = int(model.frame_step if frame_step is None else frame_step)
    mode = model.decoding if decoding is None else decoding
    if mode == "duration" and model.durations is None:
        raise ValueError("this model has no durations: decode it with decoding='paper'")
    dur = model.durations.reorder(model.classes) if mode == "duration" else None
    k = len(model.classes)
    A = sticky_transmat(k, model.prob_out)
    start = np.exp(model.log_prior)
    state = np.full(n, -1, dtype=np.int64)
    conf = np.full(n, np.nan)
    log_post = np.full((n, k), np.nan)
    total = 0.0
    spans = runs(valid, lengths)
    for a, b in spans:  # loop over runs of valid frames, not frames
        F = model.scaler.transform(decimate(X[a:b], step))
        logp = model.log_proba(F)
        if smooth and dur is not None:
            st, log_lp, ll = duration_decode(dur, logp - model.log_prior, model.log_prior)
            post = tempered(log_lp, temperature)
            total += ll
        elif smooth:
            emis = logp - model.log_prior
            _, st, ll, fwd, bwd = _hmmlearn.viterbi_forward_backward(start, A, emis)
            lg = fwd + bwd
            log_lp = lg - logsumexp_axis(lg, axis=1)[:, None]
            post = tempered(log_lp, temperature)
            st = np.asarray(st, dtype=np.int64)
            total += float(ll)
        else:
            st = np.argmax(logp, axis=1)
            log_lp = logp
            post = tempered(logp, temperature)
        c = post[np.arange(st.size), st]
        log_post[a:b] = undecimate(log_lp, b - a, step)
        state[a:b] = undecimate(st, b - a, step)
        conf[a:b] = undecimate(c, b - a, step)
    label = np.full(n, None, dtype=object)
    ok = state >= 0
    label[ok] = np.asarray(model.classes, dtype=object)[state[ok]]
    return Annotation(label=label, state=state, confidence=conf, class_name=label.copy(),
                      log_likelihood=total if (spans and smooth) else float("nan"),
                      n_runs=len(spans), labels=list(model.classes), log_posterior=log_post)
