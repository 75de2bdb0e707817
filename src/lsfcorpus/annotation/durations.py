"""Segment-level decoding: labels that hold for as long as expressions last (issue 14, 1).

The paper's composite (eqs. 7-9) and the sticky smoothing of the discriminative annotator
switch label with a constant probability per frame, so a run of a label has a geometric
length whose most likely value is one frame: noise makes short fragments. Here every label
``c`` gets an explicit duration model learned from the IE segmentation (:func:`learn_durations`):

* a **minimum duration** ``d_c`` (in decoded frames): ``min_fraction`` of the
  ``quantile``-th percentile of the lengths of that label's runs in the IE takes (peak runs
  for an emotion, neutral runs for ``neutral``);
* after it, a geometric tail whose mean matches the mean run length (``stay``).

Decoding (:func:`duration_decode`) runs Viterbi and forward-backward on the expanded chain
of :func:`min_duration_viterbi` over the *labels*, with per-frame label scores supplied by
the annotator (the composite's label posteriors, or the discriminative classifier's scaled
likelihoods). A label run inside a take is at least ``d_c`` frames long; the first and
last runs may be cut by the take's edges.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lsfcorpus.annotation import _hmmlearn, passes
from lsfcorpus.annotation.emissions import logsumexp_axis
from lsfcorpus.arrays import label_runs


def _expanded_chain(
    startprob: np.ndarray, transmat: np.ndarray, min_frames: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start vector, transition matrix and owner state of the minimum-duration chain."""
    d = np.asarray(min_frames, dtype=np.int64)
    n = d.size
    first = np.concatenate([[0], np.cumsum(d)[:-1]])
    last = first + d - 1
    owner = np.repeat(np.arange(n), d)
    size = int(d.sum())
    A = np.zeros((size, size))
    inner = np.flatnonzero(np.isin(np.arange(size), last, invert=True))
    A[inner, inner + 1] = 1.0  # forced steps through the chain
    A[np.ix_(last, first)] = transmat  # exits; the diagonal lands on ...
    A[last, first] = 0.0
    A[last, last] = np.diag(transmat)  # ... the last sub-state's self-loop
    pi = (np.asarray(startprob, dtype=float) / d)[owner]
    return pi, A, owner


def min_duration_viterbi(
    startprob: np.ndarray,
    transmat: np.ndarray,
    log_frameprob: np.ndarray,
    min_frames: int | Sequence[int],
) -> tuple[float, np.ndarray]:
    """Viterbi path of an HMM whose state runs last at least ``min_frames`` frames.

    Each state ``k`` becomes a chain of ``d_k`` sub-states sharing its emission: entering
    ``k`` leads through ``d_k - 1`` forced steps to the chain's last sub-state, which keeps
    ``transmat[k, k]`` as its self-loop and ``transmat[k, l]`` as its exits (a run of ``k``
    lasts ``d_k - 1`` frames plus a geometric number of mean ``1 / (1 - transmat[k, k])``).
    The first and last runs of the sequence may be shorter, since the sequence edges cut
    them: the path may start in any sub-state (probability ``startprob[k] / d_k`` each) and
    end in any. With every ``d_k = 1`` this is the plain Viterbi path.

    Parameters
    ----------
    startprob : (n_states,) float
    transmat : (n_states, n_states) float
    log_frameprob : (n_frames, n_states) float
        Emission log-likelihoods.
    min_frames : int or (n_states,) int
        Minimum run length per state, in frames (>= 1).

    Returns
    -------
    log_prob : float
        Log probability of the path in the expanded chain.
    states : (n_frames,) int
        State per frame.

    Notes
    -----
    Runs the sparse Viterbi of :mod:`lsfcorpus.annotation.passes` on the expanded chain (the
    same path as hmmlearn's dense pass): time ``O(n_frames * (sum d_k + n_states**2))``,
    memory ``O(n_frames * sum d_k)``.

    Examples
    --------
    >>> p = np.array([[.99, .01], [.01, .99], [.99, .01], [.99, .01], [.01, .99], [.01, .99]])
    >>> A = np.array([[.8, .2], [.2, .8]])
    >>> min_duration_viterbi(np.array([.5, .5]), A, np.log(p), 1)[1].tolist()
    [0, 1, 0, 0, 1, 1]

    With runs of at least 3 frames the one-frame excursion goes; the last run, cut by the end
    of the sequence, may be shorter:

    >>> min_duration_viterbi(np.array([.5, .5]), A, np.log(p), 3)[1].tolist()
    [0, 0, 0, 0, 1, 1]
    """
    lp = np.asarray(log_frameprob, dtype=float)
    n_states = lp.shape[1]
    d = np.broadcast_to(np.asarray(min_frames, dtype=np.int64), (n_states,))
    if (d < 1).any():
        raise ValueError(f"min_frames must be >= 1, got {d.tolist()}")
    if (d == 1).all():
        log_prob, states = _hmmlearn.viterbi(np.asarray(startprob, float),
                                             np.asarray(transmat, float), lp)
        return float(log_prob), np.asarray(states, dtype=np.int64)
    pi, A, owner = _expanded_chain(np.asarray(startprob, float), np.asarray(transmat, float), d)
    log_prob, path = passes.viterbi(passes.SparseTransitions.from_dense(pi, A), lp[:, owner])
    return float(log_prob), owner[path]


@dataclass
class DurationModel:
    """Explicit label durations for :func:`duration_decode`.

    Attributes
    ----------
    labels : list of str
        Labels, in the order of the score columns.
    min_frames : (n_labels,) int
        Minimum run length of each label, in decoded frames.
    stay : (n_labels,) float
        Self-loop probability of a label once its minimum is reached.
    frame_rate : float
        Decoded frame rate (Hz) the frame counts refer to.
    mean_s, min_s : dict of str to float
        Mean IE run length and minimum duration per label, in seconds (for reports).
    """

    labels: list[str]
    min_frames: np.ndarray
    stay: np.ndarray
    frame_rate: float
    mean_s: dict[str, float] = field(default_factory=dict)
    min_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable parameters."""
        return {"labels": list(self.labels), "min_frames": [int(v) for v in self.min_frames],
                "stay": [float(v) for v in self.stay], "frame_rate": float(self.frame_rate),
                "mean_s": dict(self.mean_s), "min_s": dict(self.min_s)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DurationModel:
        """Inverse of :meth:`to_dict`."""
        return cls(labels=list(d["labels"]), min_frames=np.asarray(d["min_frames"], np.int64),
                   stay=np.asarray(d["stay"], float), frame_rate=float(d["frame_rate"]),
                   mean_s={k: float(v) for k, v in d.get("mean_s", {}).items()},
                   min_s={k: float(v) for k, v in d.get("min_s", {}).items()})

    def reorder(self, labels: Sequence[str]) -> DurationModel:
        """The same model with its labels in ``labels`` order (every label must be known)."""
        missing = [lab for lab in labels if lab not in self.labels]
        if missing:
            raise ValueError(f"no duration learned for the labels {missing} (known: "
                             f"{self.labels}); learn durations from IE takes of every class")
        idx = [self.labels.index(lab) for lab in labels]
        return DurationModel(list(labels), self.min_frames[idx], self.stay[idx],
                             self.frame_rate, self.mean_s, self.min_s)


def phase_runs_s(
    phases: Sequence[np.ndarray], emotions: Sequence[str], rate: float
) -> dict[str, list[float]]:
    """Lengths (s) of the label runs in IE segmentations: peak runs read as the take's
    emotion, neutral runs as ``neutral``; runs touching a take's edge are left out (cut)."""
    out: dict[str, list[float]] = {}
    for ph, emotion in zip(phases, emotions, strict=True):
        ph = np.asarray(ph, dtype=object)
        starts, stops, values = label_runs(ph)
        inner = (starts > 0) & (stops < ph.size)
        for a, b, v in zip(starts[inner], stops[inner], values[inner], strict=True):
            if v in ("peak", "neutral"):
                out.setdefault(emotion if v == "peak" else "neutral", []).append((b - a) / rate)
    return out


def learn_durations(
    run_lengths_s: Mapping[str, Sequence[float]],
    frame_rate: float,
    *,
    min_fraction: float = 0.5,
    quantile: float = 10.0,
    default_s: float = 0.5,
) -> DurationModel:
    """A :class:`DurationModel` from run lengths in seconds per label.

    ``min_s = min_fraction * percentile(runs, quantile)``; a label without runs gets
    ``default_s`` as its mean and ``min_fraction * default_s`` as its minimum.
    """
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be positive, got {frame_rate!r}")
    if not 0 <= min_fraction <= 1:
        raise ValueError(f"min_fraction must be in [0, 1], got {min_fraction!r}")
    labels = sorted(run_lengths_s)
    mins, stays, mean_s, min_s = [], [], {}, {}
    for lab in labels:
        r = np.asarray(run_lengths_s[lab], dtype=float)
        r = r[np.isfinite(r) & (r > 0)]
        mean = float(r.mean()) if r.size else default_s
        low = float(np.percentile(r, quantile)) if r.size else default_s
        d = max(1, int(np.floor(min_fraction * low * frame_rate)))
        tail = max(mean * frame_rate - d + 1.0, 1.0 + 1e-6)  # mean frames after the minimum
        mins.append(d)
        stays.append(1.0 - 1.0 / tail)
        mean_s[lab], min_s[lab] = mean, d / frame_rate
    return DurationModel(labels, np.asarray(mins, np.int64), np.asarray(stays, float),
                         float(frame_rate), mean_s, min_s)


def sticky_transmat(
    n_classes: int, prob_out: float | np.ndarray, *, stay: float | np.ndarray | None = None
) -> np.ndarray:
    """The sticky transition matrix over classes: stay with ``1 - prob_out``, switch to each
    other class with ``prob_out / (n_classes - 1)`` (eq. 8's switching structure).

    The one builder of it: the discriminative annotator's smoothing (one ``prob_out``), the
    duration chain's label exits (one per label, each row its own) and the segmentation's
    Dirichlet prior mean (:func:`lsfcorpus.annotation.segment.dwell_prior`).

    Parameters
    ----------
    n_classes : int
    prob_out : float or (n_classes,) float
        Probability of leaving each class per frame (a row each when an array).
    stay : float or (n_classes,) float, optional
        The diagonal, when the caller holds it rather than ``1 - prob_out`` (it is written
        as given, not recomputed from ``prob_out``).

    Returns
    -------
    (n_classes, n_classes) float
        ``[[1.]]`` for a single class.

    Examples
    --------
    >>> sticky_transmat(3, 0.1)
    array([[0.9 , 0.05, 0.05],
           [0.05, 0.9 , 0.05],
           [0.05, 0.05, 0.9 ]])
    """
    if n_classes < 2:
        return np.ones((1, 1))
    leave = np.asarray(prob_out, dtype=float) / (n_classes - 1)
    if leave.ndim == 0:
        A = np.full((n_classes, n_classes), float(leave))
    else:
        A = leave[:, None] * np.ones((n_classes, n_classes))
    np.fill_diagonal(A, 1.0 - np.asarray(prob_out, dtype=float) if stay is None else stay)
    return A


def _label_chain(model: DurationModel, log_prior: np.ndarray | None):
    """Start vector, transition matrix and owner label of the duration chain."""
    k = len(model.labels)
    stay = np.clip(model.stay, 0.0, 1.0 - 1e-9)
    A = sticky_transmat(k, 1.0 - stay, stay=stay)
    start = np.full(k, 1.0 / k) if log_prior is None else np.exp(log_prior - log_prior.max())
    start = start / start.sum()
    return _expanded_chain(start, A, model.min_frames)


def duration_decode(
    model: DurationModel, log_score: np.ndarray, log_prior: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Label path and label posteriors under explicit durations.

    Parameters
    ----------
    model : DurationModel
        Labels in the order of the columns of ``log_score``.
    log_score : (n_frames, n_labels) float
        Per-frame log emission score of each label (up to a per-frame constant).
    log_prior : (n_labels,) float, optional
        Log start probabilities (default uniform).

    Returns
    -------
    path : (n_frames,) int
        Label index per frame.
    log_posterior : (n_frames, n_labels) float
        Forward-backward log posterior of each label.
    log_prob : float
        Log-likelihood of the scores under the chain.

    Notes
    -----
    The chain has ``sum(model.min_frames)`` sub-states (about 200 on the demo) but only about
    ``sum(min_frames) + n_labels**2`` non-zero transitions: its passes are the sparse ones of
    :mod:`lsfcorpus.annotation.passes` (hmmlearn's dense passes, term for term, over the
    non-zero transitions only; 0.5 s of the dense passes per 900-frame take became a few
    milliseconds).
    """
    lp = np.asarray(log_score, dtype=float)
    pi, A, owner = _label_chain(model, log_prior)
    _, path, ll, fwd, bwd = passes.viterbi_forward_backward(
        passes.SparseTransitions.from_dense(pi, A), lp[:, owner])
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])  # contiguous per label
    log_post = passes.group_log_posteriors(fwd, bwd, starts)
    return owner[path], log_post, float(ll)


def tempered(log_post: np.ndarray, temperature: float) -> np.ndarray:
    """Label posteriors sharpened or softened by a temperature: ``softmax(log_post / T)``.

    ``T > 1`` softens over-confident posteriors (the calibration of
    :func:`fit_temperature`); ``T = 1`` returns them unchanged. Log posteriors are floored
    at -700 (``exp`` underflow) before dividing.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature!r}")
    z = np.maximum(np.asarray(log_post, dtype=float), -700.0) / float(temperature)
    return np.exp(z - logsumexp_axis(z, axis=1)[:, None])


#: Temperatures tried by :func:`fit_temperature` (log-spaced, 1 to 100).
TEMPERATURES = tuple(float(t) for t in np.round(np.geomspace(1.0, 100.0, 25), 3))


def fit_temperature(
    log_posts: Sequence[np.ndarray], truth: Sequence[np.ndarray],
    grid: Sequence[float] = TEMPERATURES,
) -> tuple[float, dict[float, float]]:
    """The temperature minimising the negative log-likelihood of held-out labels.

    Parameters
    ----------
    log_posts : sequence of (n_frames_i, n_labels) float
        Label log posteriors of held-out takes (NaN rows are skipped).
    truth : sequence of (n_frames_i,) int
        Index of each frame's reference label; -1 where unknown (skipped).

    Returns
    -------
    temperature : float
    nll : dict of float to float
        Mean negative log-likelihood per temperature tried.
    """
    lp = np.concatenate([np.asarray(a, dtype=float) for a in log_posts])
    y = np.concatenate([np.asarray(t, dtype=np.int64) for t in truth])
    ok = (y >= 0) & np.isfinite(lp).all(axis=1)
    if not ok.any():
        return 1.0, {}
    z = np.maximum(lp[ok], -700.0)  # as tempered()
    top = z.max(axis=1)
    gap = np.ascontiguousarray((z - top[:, None]).T)  # labels first: sums run across rows
    gap_true = z[np.arange(top.size), y[ok]] - top
    nll = {}
    for t in grid:  # loop over a few temperatures, not frames
        # log of tempered(lp, t) at the reference label: (z_y - max) / t - log sum exp((z -
        # max) / t), the maximum shift shared by every temperature
        log_p = gap_true / t - np.log(np.exp(gap / t).sum(axis=0))
        nll[float(t)] = float(-np.mean(np.maximum(log_p, np.log(1e-12))))
    return min(nll, key=nll.get), nll
