"""The composite HMM of the paper (section 2.3, eqs. 7-9).

From one GMM-HMM per class (``HMM[expr]`` for each emotion, ``HMM[neutral_expr]`` for the
neutral sub-sequences of each emotion's IE takes; ``nbClass`` = 12 for 6 emotions), one
model over all their states:

* eq. 7: ``Pi = Pi_concat / nbClass``, ``Pi_concat`` the concatenated start vectors;
* eq. 8: ``A[i, j] = probOut / (nbClass - 1) * Pi_concat[j]`` if ``class(i) != class(j)``,
  else ``(1 - probOut) * A_class(i)[i, j]`` (every row then sums to 1, since each class's
  start vector and transition rows sum to 1);
* eq. 9: emissions unchanged, ``B_i = B_class(i), i``.

Classes are taken in the order of the ``models`` mapping. All class models must share the
number of features. Mixture sizes may differ (after a training fallback): smaller mixtures
are padded with zero-weight components (mean and covariance copied from the state's first
component), which changes no density: ``log(0) = -inf`` drops out of the log-sum-exp.
Covariance types may differ: spherical is widened to diag, and diag/spherical/tied to full
when any model is full or tied (exact conversions).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from lsfcorpus.annotation.features import FeatureScaler
from lsfcorpus.config import default

if TYPE_CHECKING:  # hmmlearn's model classes import scikit-learn: only building needs them
    from hmmlearn.hmm import GMMHMM

    from lsfcorpus.annotation.durations import DurationModel
    from lsfcorpus.annotation.emissions import MixtureChain
    from lsfcorpus.annotation.gmmhmm import FastGMMHMM

NEUTRAL = "neutral"
NEUTRAL_PREFIX = "neutral_"
#: probOut of eq. 8, the default of every function and model that switches class with it: the
#: probability per frame of leaving a class (the composite's eq. 8, the discriminative
#: annotator's sticky smoothing, the model choice's held-out composite). The schema's
#: ``composite.prob_out`` is its one written value.
PROB_OUT = float(default("composite.prob_out"))


def check_prob_out(prob_out: float) -> float:
    """``prob_out`` as a float, checked to be a probability in (0, 1), the bounds of the
    schema's ``composite.prob_out`` (the one check of it): at 0 a class is never left, at 1
    it is left every frame, neither of which labels a take."""
    if not 0.0 < prob_out < 1.0:
        raise ValueError(f"prob_out must be in (0, 1) (composite.prob_out), got {prob_out!r}")
    return float(prob_out)


#: Decoding modes of both annotators: the paper's (sticky, per frame) or explicit durations.
DECODINGS = ("paper", "duration")


def check_decoding(decoding: str, durations: object) -> None:
    """A known decoding mode, with durations when it needs them."""
    if decoding not in DECODINGS:
        raise ValueError(f"decoding must be one of {DECODINGS}, got {decoding!r}")
    if decoding == "duration" and durations is None:
        raise ValueError("decoding='duration' needs durations (learn_durations of the IE "
                         "segmentation)")


def class_label(name: str) -> str:
    """The label a class reads as: ``neutral_<emotion>`` (and ``neutral``) read ``neutral``.

    Examples
    --------
    >>> class_label("neutral_joy"), class_label("joy")
    ('neutral', 'joy')
    """
    return NEUTRAL if name == NEUTRAL or name.startswith(NEUTRAL_PREFIX) else name


def neutral_class(emotion: str) -> str:
    """Name of the neutral class of an emotion: ``neutral_<emotion>``."""
    return f"{NEUTRAL_PREFIX}{emotion}"


@dataclass
class Composite:
    """The composite model and the class of each of its states.

    Attributes
    ----------
    model : FastGMMHMM or MixtureChain
        ``n_components = sum of the class models' states``; a ``MixtureChain`` (decoding
        only) when loaded with ``load_model(..., inference=True)``.
    state_class : (n_states_total,) str
        Class of each state (e.g. ``"joy"``, ``"neutral_joy"``).
    classes : list of str
        Class names in model order.
    prob_out : float
        probOut of eq. 8.
    scaler : FeatureScaler or None
        Applied to raw coefficients by :func:`lsfcorpus.annotation.decode.annotate`.
    frame_step : int
        Frame decimation the class models were trained with (decode uses the same).
    padded : dict of str to int
        Zero-weight mixture components added per class (0 when none).
    decoding : {"paper", "duration"}
        ``"paper"``: the Viterbi path of this model (eqs. 7-9). ``"duration"``: its label
        posteriors decoded again under explicit label durations (``durations``;
        :mod:`lsfcorpus.annotation.durations`).
    durations : DurationModel or None
        Needed for ``decoding="duration"``.
    """

    model: FastGMMHMM | MixtureChain
    state_class: np.ndarray
    classes: list[str]
    prob_out: float = PROB_OUT
    scaler: FeatureScaler | None = None
    frame_step: int = 1
    padded: dict[str, int] = field(default_factory=dict)
    decoding: str = "paper"
    durations: DurationModel | None = None

    def __post_init__(self) -> None:
        check_decoding(self.decoding, self.durations)

    @property
    def state_label(self) -> np.ndarray:
        """Label each state reads as (:func:`class_label`), shape (n_states_total,)."""
        return np.array([class_label(c) for c in self.state_class], dtype=object)


def _check_rows(name: str, what: str, values: np.ndarray) -> None:
    s = values.sum(axis=-1)
    if not np.allclose(s, 1.0) or not np.isfinite(values).all() or (values < 0).any():
        shown = np.array2string(np.atleast_1d(s), precision=4)
        raise ValueError(f"class {name!r}: {what} {'rows ' if values.ndim > 1 else ''}must sum "
                         f"to 1 (got {'row sums of ' if values.ndim > 1 else ''}{shown}); "
                         "train it with lsfcorpus.annotation.train.train_class_model, which "
                         "repairs empty rows")


def composite_startprob(startprobs: Sequence[np.ndarray]) -> np.ndarray:
    """Eq. 7: ``Pi = Pi_concat / nbClass``.

    Parameters
    ----------
    startprobs : sequence of (n_states_c,) float
        One start vector per class, each summing to 1.

    Returns
    -------
    (sum n_states_c,) float
    """
    concat = np.concatenate([np.asarray(p, dtype=float) for p in startprobs])
    return concat / len(startprobs)


def composite_transmat(
    transmats: Sequence[np.ndarray], startprobs: Sequence[np.ndarray], prob_out: float
) -> np.ndarray:
    """Eq. 8: the composite transition matrix.

    ``A[i, j] = prob_out / (nbClass - 1) * Pi_concat[j]`` if ``class(i) != class(j)``,
    else ``(1 - prob_out) * A_class(i)[i, j]``.

    Parameters
    ----------
    transmats : sequence of (n_states_c, n_states_c) float
        One transition matrix per class (rows sum to 1).
    startprobs : sequence of (n_states_c,) float
        The classes' start vectors (rows of ``Pi_concat``).
    prob_out : float
        Probability of leaving the current class at each frame, in [0, 1].

    Returns
    -------
    (N, N) float, ``N = sum n_states_c``
    """
    n_class = len(transmats)
    if n_class < 2:
        raise ValueError(f"eq. 8 needs at least 2 classes (divides by nbClass - 1), got "
                         f"{n_class}")
    sizes = [np.asarray(t).shape[0] for t in transmats]
    concat = np.concatenate([np.asarray(p, dtype=float) for p in startprobs])
    owner = np.repeat(np.arange(n_class), sizes)
    A = np.broadcast_to(prob_out / (n_class - 1) * concat, (concat.size, concat.size)).copy()
    A[owner[:, None] == owner[None, :]] = 0.0
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    for c, t in enumerate(transmats):  # loop over classes (blocks), not frames
        a, b = offsets[c], offsets[c + 1]
        A[a:b, a:b] = (1.0 - prob_out) * np.asarray(t, dtype=float)
    return A


def _covars_as(model: GMMHMM, target: str, n_mix: int) -> np.ndarray:
    """A class model's covariances converted to ``target`` (exact widening only)."""
    ct = model.covariance_type
    cov = np.asarray(model.covars_, dtype=float)
    _nc, nm, nf = model.means_.shape
    if ct == target:
        return cov
    if target == "diag" and ct == "spherical":
        return np.repeat(cov[:, :, None], nf, axis=2)
    if target == "full":
        eye = np.eye(nf)
        if ct == "diag":
            return cov[..., None] * eye
        if ct == "spherical":
            return cov[..., None, None] * eye
        if ct == "tied":
            return np.repeat(cov[:, None], nm, axis=1)
    raise ValueError(f"cannot convert {ct!r} covariances to {target!r}")


def composite_emissions(
    models: Sequence[GMMHMM], names: Sequence[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, dict[str, int]]:
    """Eq. 9: emissions unchanged, ``B_i = B_class(i), i``; stacked state by state.

    Parameters
    ----------
    models : sequence of GMMHMM
    names : sequence of str
        Class names, for messages.

    Returns
    -------
    weights : (N, n_mix) float
    means : (N, n_mix, n_features) float
    covars : array
        ``(N, n_mix, n_features)`` for diag, ``(N, n_mix)`` spherical,
        ``(N, n_mix, n_features, n_features)`` full.
    covariance_type : str
    padded : dict of str to int
        Zero-weight components added per class.
    """
    types = {m.covariance_type for m in models}
    if types == {"tied"}:
        target = "tied"
    elif types & {"full", "tied"}:
        target = "full"
    elif "diag" in types:
        target = "diag"
    else:
        target = "spherical"
    feats = {m.means_.shape[-1] for m in models}
    if len(feats) != 1:
        raise ValueError(f"class models have different numbers of features: "
                         f"{dict(zip(names, [m.means_.shape[-1] for m in models], strict=True))}")
    n_mix = max(m.n_mix for m in models)
    if target == "tied" and len({m.n_mix for m in models}) > 1:
        target = "full"  # tied shares one matrix per state, independent of n_mix: widen
    weights, means, covars, padded = [], [], [], {}
    for name, m in zip(names, models, strict=True):
        w = np.asarray(m.weights_, dtype=float)
        mu = np.asarray(m.means_, dtype=float)
        cv = _covars_as(m, target, n_mix)
        pad = n_mix - m.n_mix
        padded[name] = int(pad)
        if pad:
            w = np.concatenate([w, np.zeros((w.shape[0], pad))], axis=1)
            mu = np.concatenate([mu, np.repeat(mu[:, :1], pad, axis=1)], axis=1)
            if target != "tied":
                cv = np.concatenate([cv, np.repeat(cv[:, :1], pad, axis=1)], axis=1)
        weights.append(w)
        means.append(mu)
        covars.append(cv)
    return (np.concatenate(weights), np.concatenate(means), np.concatenate(covars), target,
            padded)


def build_composite(
    models: Mapping[str, GMMHMM],
    prob_out: float = PROB_OUT,
    *,
    scaler: FeatureScaler | None = None,
    frame_step: int = 1,
    decoding: str = "paper",
    durations: DurationModel | None = None,
) -> Composite:
    """Assemble the composite model of eqs. 7-9 from per-class models.

    Parameters
    ----------
    models : mapping of class name to fitted GMMHMM (or FastGMMHMM)
        e.g. ``{"joy": ..., "neutral_joy": ..., ...}``; order kept.
    prob_out : float
        probOut (paper: 0.01).
    scaler : FeatureScaler, optional
        The scaler the class models' features were made with.
    frame_step : int
        The decimation the class models were trained with.
    decoding, durations
        See :class:`Composite`.

    Returns
    -------
    Composite

    Raises
    ------
    ValueError
        Fewer than 2 classes, ``prob_out`` outside [0, 1], a class model whose
        probabilities do not sum to 1, mismatched features, or composite rows that do not
        sum to 1.
    """
    check_prob_out(prob_out)
    names = list(models)
    if len(names) < 2:
        raise ValueError(f"the composite model needs at least 2 classes, got {names}")
    ms = [models[n] for n in names]
    for n, m in zip(names, ms, strict=True):
        _check_rows(n, "startprob_", np.asarray(m.startprob_, dtype=float))
        _check_rows(n, "transmat_", np.asarray(m.transmat_, dtype=float))
        _check_rows(n, "weights_", np.asarray(m.weights_, dtype=float))
    startprob = composite_startprob([m.startprob_ for m in ms])
    transmat = composite_transmat([m.transmat_ for m in ms], [m.startprob_ for m in ms],
                                  prob_out)
    weights, means, covars, ctype, padded = composite_emissions(ms, names)
    s = transmat.sum(axis=1)
    if not np.allclose(s, 1.0):
        raise ValueError(f"transmat_ rows must sum to 1 (got row sums of {s})")
    if not np.isclose(startprob.sum(), 1.0):
        raise ValueError(f"startprob_ must sum to 1 (got {startprob.sum():.4f})")
    from lsfcorpus.annotation.gmmhmm import make_model

    model = make_model(startprob, transmat, weights, means, covars, ctype)
    state_class = np.concatenate([np.full(m.n_components, n, dtype=object)
                                  for n, m in zip(names, ms, strict=True)])
    return Composite(model=model, state_class=state_class.astype(str), classes=names,
                     prob_out=float(prob_out), scaler=scaler, frame_step=int(frame_step),
                     padded=padded, decoding=decoding, durations=durations)
