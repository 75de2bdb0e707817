"""A review tier that holds the wrong frames: confidence from the posterior *and* the timing
(issue 14, 4).

With label durations, the frames an annotator gets wrong are mostly the ones between its
boundary and the manual one: the label is right, its timing is off by a few frames, and the
posterior of those frames is high (the decoding is sure about the segment, not about the
frame where it starts). A threshold on the posterior alone then flags few frames and misses
most wrong ones. Here the confidence a reviewer sees combines

* the calibrated label posterior (``logit`` of the tempered confidence), and
* the distance of the frame to the nearest *predicted* boundary (:func:`boundary_distance`;
  a change between two labels), expanded on a few time scales (``exp(-d / s)``), also
  split by whether the frame reads ``neutral`` (onsets and offsets need not be off by the
  same amount),

in a logistic model of *P(the label is right)* fitted on held-out takes
(:func:`fit_review`; the calibrate stage: a leave-one-actor-out set's held-out actor's IE
takes). The threshold is chosen on the same frames so that at most ``max_fraction`` of them
are flagged (:attr:`ReviewModel.threshold`); :func:`review_confidence` applies the model to
a take and :func:`review_flags` the threshold, with at most ``max_fraction`` of the take's
frames flagged (SE takes, with more boundaries than the IE takes the threshold was chosen on,
would otherwise get more).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

#: Time scales (s) of the boundary-distance features.
SCALES_S = (0.05, 0.1, 0.2, 0.4)
#: Confidences are clipped to [EPS, 1 - EPS] before the logit.
EPS = 1e-6


def boundary_distance(labels: Any) -> np.ndarray:
    """Frames from each frame to the nearest label boundary (a change between two labelled
    consecutive frames), shape (n_frames,): 0.5 for the frames either side of a boundary,
    1.5 for the next ones, ...; ``inf`` in a take without a boundary.

    Examples
    --------
    >>> boundary_distance(["a", "a", "a", "b", "b"]).tolist()
    [2.5, 1.5, 0.5, 0.5, 1.5]
    """
    from lsfcorpus.annotation.scoring import _as_labels, label_boundaries

    a = _as_labels(labels)
    b = label_boundaries(a).astype(float)  # boundary i lies between frames i - 1 and i
    if b.size == 0:
        return np.full(a.size, np.inf)
    centre = np.arange(a.size) + 0.5  # frame i spans [i, i + 1)
    idx = np.searchsorted(b, centre)
    left = b[np.clip(idx - 1, 0, b.size - 1)]
    right = b[np.clip(idx, 0, b.size - 1)]
    return np.minimum(np.abs(centre - left), np.abs(right - centre))


def review_features(
    confidence: np.ndarray, labels: Any, rate: float, scales_s: Sequence[float] = SCALES_S,
    neutral: str = "neutral",
) -> np.ndarray:
    """Design matrix of the review model, shape (n_frames, 2 + 2 * len(scales_s)):
    intercept, logit(confidence), ``exp(-d / s)`` per scale, and the same for the frames
    labelled ``neutral`` only (NaN rows where the confidence is not finite)."""
    c = np.clip(np.asarray(confidence, dtype=float), EPS, 1.0 - EPS)
    d_s = boundary_distance(labels) / float(rate)
    lab = np.asarray(labels, dtype=object)
    is_neutral = (lab == neutral).astype(float)
    near = np.exp(-d_s[:, None] / np.asarray(scales_s, dtype=float)[None, :])
    return np.column_stack([np.ones(c.size), np.log(c) - np.log1p(-c), near,
                            near * is_neutral[:, None]])


def _fit_logistic(X: np.ndarray, y: np.ndarray, ridge: float, n_iter: int = 50) -> np.ndarray:
    """Weights of ``P(y = 1 | x) = sigmoid(x @ w)`` by Newton's method with an L2 ridge
    (the intercept, column 0, is not penalised)."""
    w = np.zeros(X.shape[1])
    pen = np.full(X.shape[1], float(ridge))
    pen[0] = 0.0
    for _ in range(n_iter):  # Newton steps (few), each on every frame at once
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -30, 30)))
        grad = X.T @ (p - y) + pen * w
        hess = (X * (p * (1 - p))[:, None]).T @ X + np.diag(pen + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w


@dataclass
class ReviewModel:
    """P(label right | calibrated posterior, distance to the predicted boundary) and the
    review threshold.

    Attributes
    ----------
    weights : list of float
        Logistic weights over :func:`review_features`.
    threshold : float
        A frame whose review confidence is below it is flagged.
    scales_s : list of float
    max_fraction : float
        Largest fraction of held-out frames the threshold may flag.
    fitted : dict
        On the held-out frames: ``n_frames``, ``n_wrong``, ``fraction`` flagged,
        ``error_share`` (wrong frames flagged / wrong frames), and the same two for the
        posterior alone at the same flagged fraction (``posterior_error_share``).
    """

    weights: list[float]
    threshold: float
    scales_s: list[float] = field(default_factory=lambda: list(SCALES_S))
    max_fraction: float = 0.15
    fitted: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (stored in the calibration file)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ReviewModel:
        """Inverse of :meth:`to_dict`."""
        return cls(weights=[float(v) for v in d["weights"]], threshold=float(d["threshold"]),
                   scales_s=[float(v) for v in d.get("scales_s", SCALES_S)],
                   max_fraction=float(d.get("max_fraction", 0.15)),
                   fitted=dict(d.get("fitted", {})))


def review_confidence(model: ReviewModel, confidence: np.ndarray, labels: Any,
                      rate: float) -> np.ndarray:
    """P(the frame's label is right) from its calibrated confidence and its distance to the
    nearest predicted boundary, shape (n_frames,); NaN where the confidence is NaN."""
    X = review_features(confidence, labels, rate, model.scales_s)
    if X.shape[1] != len(model.weights):
        raise ValueError(f"the review model has {len(model.weights)} weights for "
                         f"{X.shape[1]} features: recalibrate")
    z = np.clip(X @ np.asarray(model.weights, dtype=float), -30, 30)
    out = 1.0 / (1.0 + np.exp(-z))
    out[~np.isfinite(np.asarray(confidence, dtype=float))] = np.nan
    return out


def review_flags(model: ReviewModel, review_conf: np.ndarray) -> np.ndarray:
    """The frames of one take to review: review confidence below the model's threshold, and
    at most ``max_fraction`` of the take's frames (the lowest ones) when more fall below it.

    The threshold is chosen on held-out IE takes; a take with denser boundaries (an SE take
    switching between expressions) would otherwise get more of its frames flagged than the
    held-out takes did, so the cap keeps the reviewer's share of every take."""
    rc = np.asarray(review_conf, dtype=float)
    finite = np.isfinite(rc)
    flags = finite & (rc < model.threshold)
    k = int(np.floor(model.max_fraction * finite.sum()))
    if flags.sum() > k:
        keep = np.argsort(np.where(flags, rc, np.inf), kind="stable")[:k]
        flags = np.zeros_like(flags)
        flags[keep] = True
    return flags


def _flag_threshold(score: np.ndarray, max_fraction: float) -> float:
    """The largest threshold that flags (``score < threshold``) at most ``max_fraction`` of
    the scores: the ``k + 1``-th smallest score, ``k = floor(max_fraction * n)``."""
    s = np.sort(np.asarray(score, dtype=float))
    k = int(np.floor(max_fraction * s.size))
    return float(s[k]) if k < s.size else float("inf")


def fit_review(
    confidences: Sequence[np.ndarray],
    labels: Sequence[Any],
    truth: Sequence[Any],
    rates: Sequence[float],
    *,
    max_fraction: float = 0.15,
    scales_s: Sequence[float] = SCALES_S,
    ridge: float = 1.0,
) -> ReviewModel:
    """Fit the review model and its threshold on held-out takes.

    Parameters
    ----------
    confidences : sequence of (n_frames_i,) float
        Calibrated confidence of each frame's predicted label.
    labels, truth : sequence of (n_frames_i,) object
        Predicted and reference labels (frames with either None, or a NaN confidence, are
        not used).
    rates : sequence of float
        Frame rate of each take (Hz).
    max_fraction : float
        Largest fraction of these frames the threshold may flag.
    scales_s : sequence of float
    ridge : float
        L2 penalty of the logistic weights.

    Returns
    -------
    ReviewModel
    """
    from lsfcorpus.annotation.scoring import known

    if not 0 < max_fraction < 1:
        raise ValueError(f"max_fraction must be in (0, 1), got {max_fraction!r}")
    Xs, ys, cs = [], [], []
    for c, lab, ref, rate in zip(confidences, labels, truth, rates, strict=True):
        c = np.asarray(c, dtype=float)
        lab, ref = np.asarray(lab, dtype=object), np.asarray(ref, dtype=object)
        ok = known(lab) & known(ref) & np.isfinite(c)
        Xs.append(review_features(c, lab, rate, scales_s)[ok])
        ys.append((lab[ok].astype(str) == ref[ok].astype(str)).astype(float))
        cs.append(c[ok])
    X, y, c = np.concatenate(Xs), np.concatenate(ys), np.concatenate(cs)
    n_feat = 2 + 2 * len(scales_s)
    if y.size == 0:
        return ReviewModel([0.0] * n_feat, 0.0, list(scales_s), max_fraction,
                           {"n_frames": 0, "n_wrong": 0})
    if y.min() == y.max():  # all right (or all wrong): no contrast to learn from
        w = np.zeros(n_feat)
        w[1] = 1.0  # the posterior alone
    else:
        w = _fit_logistic(X, y, ridge)
    model = ReviewModel([float(v) for v in w], 0.0, list(scales_s), float(max_fraction))
    score = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -30, 30)))
    model.threshold = _flag_threshold(score, max_fraction)
    flagged = score < model.threshold
    wrong = y == 0
    by_post = c < _flag_threshold(c, max_fraction)
    model.fitted = {
        "n_frames": int(y.size), "n_wrong": int(wrong.sum()),
        "fraction": float(flagged.mean()),
        "error_share": float((flagged & wrong).sum() / wrong.sum()) if wrong.any() else None,
        "posterior_fraction": float(by_post.mean()),
        "posterior_error_share": (float((by_post & wrong).sum() / wrong.sum())
                                  if wrong.any() else None),
    }
    return model


def average_review(models: Sequence[ReviewModel]) -> ReviewModel | None:
    """One review model from several (weights and thresholds averaged): the pooled model set
    has no held-out take of its own."""
    if not models:
        return None
    w = np.mean([m.weights for m in models], axis=0)
    return ReviewModel([float(v) for v in w], float(np.mean([m.threshold for m in models])),
                       list(models[0].scales_s), float(models[0].max_fraction),
                       {"averaged_from": len(models)})
