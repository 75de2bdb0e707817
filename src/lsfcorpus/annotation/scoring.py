"""Scores of per-frame labels against reference labels, one take or pooled frames.

Conventions, the same in every metric:

* frames whose **true** label is None (unannotated) are excluded from scoring; their number
  is reported;
* frames whose **predicted** label is None (invalid frames, not labelled) are scored as
  wrong; their number is reported;
* labels are compared as strings; neutral classes of the composite model already read
  ``"neutral"`` (:func:`lsfcorpus.annotation.composite.class_label`).

Metrics: frame accuracy, macro-F1 (mean F1 over the labels that occur in the truth),
per-class precision / recall / F1 / support, confusion matrices (counts and row-normalised),
segmental F1 at IoU >= 0.5 (Lea et al. 2017: a predicted segment is a true positive when its
IoU with a not-yet-matched true segment of the same label reaches the threshold), boundary
errors (for every true boundary, the distance to the nearest predicted boundary of the same
take; and a one-to-one matching of boundaries within a tolerance) and the calibration of
per-frame confidences. :mod:`lsfcorpus.annotation.evaluate` builds the evaluation of the
annotators and of the IE segmentation from them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.arrays import label_runs

NONE_COLUMN = "(none)"
OTHER_COLUMN = "(other)"


def _as_labels(a: Any) -> np.ndarray:
    arr = np.asarray(a, dtype=object)
    if arr.ndim != 1:
        raise ValueError(f"labels must be a 1-D sequence per frame, got shape {arr.shape}")
    return arr


def known(labels: Any) -> np.ndarray:
    """True where a per-frame label is set (not None / NaN), shape (n_frames,)."""
    return ~pd.isna(pd.Series(_as_labels(labels), dtype=object)).to_numpy()


def _codes(a: np.ndarray, labels: Sequence[str]) -> np.ndarray:
    """Index of each frame's label in ``labels``; -1 for None, -2 for any other value."""
    index = pd.Index(list(labels), dtype=object)
    if not index.is_unique:
        raise ValueError(f"labels must be unique, got {list(labels)}")
    codes = np.asarray(index.get_indexer(pd.Index(a, dtype=object)), dtype=np.int64)
    codes[(codes < 0) & known(a)] = -2
    return codes


def default_labels(true: Iterable[Any], neutral: str = "neutral") -> list[str]:
    """Labels found in ``true``: ``neutral`` first, then the others sorted."""
    a = _as_labels(list(true) if not isinstance(true, np.ndarray) else true)
    found = {str(t) for t in pd.unique(a[known(a)])}
    rest = sorted(t for t in found if t != neutral)
    return ([neutral] if neutral in found else []) + rest


def _check_pair(true: Any, pred: Any) -> tuple[np.ndarray, np.ndarray]:
    t, p = _as_labels(true), _as_labels(pred)
    if t.shape != p.shape:
        raise ValueError(f"true and predicted labels differ in length ({t.size} and {p.size})")
    return t, p


def _check_labels(t_codes: np.ndarray, t: np.ndarray, labels: Sequence[str]) -> None:
    if (t_codes == -2).any():
        unknown = sorted({str(x) for x in t[t_codes == -2]})
        raise ValueError(f"true labels {unknown} are not in labels {list(labels)}; "
                         "pass every label that occurs in the manual annotation")


def frame_scores(true: Any, pred: Any, labels: Sequence[str] | None = None) -> dict[str, Any]:
    """Frame accuracy, macro-F1 and per-class precision / recall / F1 / support.

    Parameters
    ----------
    true, pred : (n_frames,) sequence of str or None
    labels : sequence of str, optional
        Classes to report (default :func:`default_labels` of ``true``). Every true label must
        be among them.

    Returns
    -------
    dict
        ``accuracy``, ``macro_f1`` (mean over labels with support > 0), ``n_frames``
        (scored), ``n_unannotated`` (true None, excluded), ``n_pred_none`` (scored as wrong),
        ``per_class``: ``{label: {precision, recall, f1, support, n_pred}}`` (precision 0
        when a label is never predicted, recall and F1 NaN when it has no support).

    Examples
    --------
    >>> s = frame_scores(["a", "a", "b", None], ["a", "b", "b", "a"])
    >>> s["accuracy"], s["n_frames"], s["per_class"]["b"]["precision"]
    (0.6666666666666666, 3, 0.5)
    """
    t, p = _check_pair(true, pred)
    labels = default_labels(t) if labels is None else list(labels)
    tc, pc = _codes(t, labels), _codes(p, labels)
    _check_labels(tc, t, labels)
    scored = tc >= 0
    n = int(scored.sum())
    k = len(labels)
    ts, ps = tc[scored], pc[scored]
    correct = ts == ps
    support = np.bincount(ts, minlength=k).astype(float)
    n_pred = np.bincount(ps[ps >= 0], minlength=k).astype(float)
    tp = np.bincount(ts[correct], minlength=k).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(n_pred > 0, tp / np.where(n_pred > 0, n_pred, 1), 0.0)
        recall = np.where(support > 0, tp / np.where(support > 0, support, 1), np.nan)
        denom = precision + recall
        f1 = np.where(denom > 0, 2 * precision * recall / np.where(denom > 0, denom, 1), 0.0)
    f1 = np.where(support > 0, f1, np.nan)
    present = support > 0
    return {
        "accuracy": float(correct.mean()) if n else float("nan"),
        "macro_f1": float(np.mean(f1[present])) if present.any() else float("nan"),
        "n_frames": n,
        "n_unannotated": int((tc == -1).sum()),
        "n_pred_none": int((ps == -1).sum()),
        "per_class": {
            lab: {"precision": float(precision[i]), "recall": float(recall[i]),
                  "f1": float(f1[i]), "support": int(support[i]), "n_pred": int(n_pred[i])}
            for i, lab in enumerate(labels)
        },
    }


def confusion(
    true: Any, pred: Any, labels: Sequence[str] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Confusion matrices on the scored frames (true label not None).

    Rows are true labels, columns predicted labels; a ``"(none)"`` column counts frames
    predicted None and an ``"(other)"`` column frames predicted with a label outside
    ``labels``, each only when non-zero.

    Parameters
    ----------
    true, pred : (n_frames,) sequence of str or None
    labels : sequence of str, optional

    Returns
    -------
    counts : DataFrame of int
    normalised : DataFrame of float
        Each row divided by its sum (NaN for a row without frames).
    """
    t, p = _check_pair(true, pred)
    labels = default_labels(t) if labels is None else list(labels)
    tc, pc = _codes(t, labels), _codes(p, labels)
    _check_labels(tc, t, labels)
    scored = tc >= 0
    k = len(labels)
    col = np.where(pc[scored] >= 0, pc[scored], np.where(pc[scored] == -1, k, k + 1))
    mat = np.bincount(tc[scored] * (k + 2) + col, minlength=k * (k + 2)).reshape(k, k + 2)
    cols = [*labels, NONE_COLUMN, OTHER_COLUMN]
    keep = list(range(k)) + [j for j in (k, k + 1) if mat[:, j].any()]
    counts = pd.DataFrame(mat[:, keep], index=pd.Index(labels, name="true"),
                          columns=pd.Index([cols[j] for j in keep], name="predicted"))
    rows = counts.sum(axis=1).to_numpy(dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = counts.to_numpy(dtype=float) / np.where(rows > 0, rows, np.nan)[:, None]
    normalised = pd.DataFrame(norm, index=counts.index, columns=counts.columns)
    return counts, normalised


def _segment_counts(t: np.ndarray, p: np.ndarray, iou: float) -> dict[str, int]:
    """TP / FP / FN segment counts of one take (prediction masked where truth is None)."""
    p = p.copy()
    p[~known(t)] = None
    ts, te, tv = label_runs(t)
    ps, pe, pv = label_runs(p)
    matched = np.zeros(ts.size, dtype=bool)
    tp = 0
    for j in range(ps.size):  # loop over predicted segments, not frames
        same = np.flatnonzero(tv == pv[j])
        if same.size == 0:
            continue
        inter = np.maximum(0, np.minimum(te[same], pe[j]) - np.maximum(ts[same], ps[j]))
        union = (te[same] - ts[same]) + (pe[j] - ps[j]) - inter
        ious = inter / union
        best = int(np.argmax(ious))
        if ious[best] >= iou and not matched[same[best]]:
            matched[same[best]] = True
            tp += 1
    return {"tp": tp, "fp": int(ps.size - tp), "fn": int(ts.size - matched.sum()),
            "n_true": int(ts.size), "n_pred": int(ps.size)}


def _f1_from_counts(c: Mapping[str, int]) -> dict[str, Any]:
    tp, fp, fn = c["tp"], c["fp"], c["fn"]
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else float("nan")
    if math.isnan(recall):
        f1 = float("nan")
    else:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"f1": f1, "precision": precision, "recall": recall, **dict(c)}


def segmental_f1(true: Any, pred: Any, rate: float, iou: float = 0.5) -> dict[str, Any]:
    """Segmental F1 at an IoU threshold (one take).

    Segments are runs of identical labels; predicted labels on frames whose true label is
    None are ignored. A predicted segment is a true positive if its best IoU with a true
    segment of the same label is at least ``iou`` and that true segment is not yet matched
    (predicted segments taken in time order).

    Parameters
    ----------
    true, pred : (n_frames,) sequence of str or None
    rate : float
        Frame rate in Hz (IoU is rate-free; kept for a uniform signature and checked > 0).
    iou : float
        Threshold in (0, 1].

    Returns
    -------
    dict with ``f1, precision, recall, tp, fp, fn, n_true, n_pred``
    """
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate!r}")
    if not 0 < iou <= 1:
        raise ValueError(f"iou must be in (0, 1], got {iou!r}")
    t, p = _check_pair(true, pred)
    return _f1_from_counts(_segment_counts(t, p, iou))


def label_boundaries(a: Any) -> np.ndarray:
    """Boundary positions ``i`` (between frames i-1 and i) where two known labels differ."""
    k = known(a)
    codes = pd.factorize(pd.Series(a, dtype=object))[0]
    change = (codes[1:] != codes[:-1]) & k[1:] & k[:-1]
    return np.flatnonzero(change) + 1


def boundary_errors_ms(
    true: Any, pred: Any, rate: float, *, return_all: bool = False
) -> float | np.ndarray:
    """Distance from each true boundary to the nearest predicted boundary, in ms.

    A boundary is a change between two known (not None) labels at consecutive frames.
    Predicted labels on frames whose true label is None are ignored.

    Parameters
    ----------
    true, pred : (n_frames,) sequence of str or None
        One take.
    rate : float
        Frame rate in Hz.
    return_all : bool
        Return every error (one per true boundary; NaN when the take has no predicted
        boundary) instead of the median.

    Returns
    -------
    float
        Median over true boundaries (NaN without any), or the array of errors.
    """
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate!r}")
    t, p = _check_pair(true, pred)
    p = p.copy()
    p[~known(t)] = None
    tb, pb = label_boundaries(t), label_boundaries(p)
    if pb.size == 0:
        errors = np.full(tb.size, np.nan)
    else:
        idx = np.searchsorted(pb, tb)
        left = pb[np.clip(idx - 1, 0, pb.size - 1)]
        right = pb[np.clip(idx, 0, pb.size - 1)]
        d = np.minimum(np.abs(tb - left), np.abs(right - tb))
        errors = d.astype(float) * 1000.0 / float(rate)
    if return_all:
        return errors
    return float(np.nanmedian(errors)) if np.isfinite(errors).any() else float("nan")


def match_boundaries(
    true_b: np.ndarray, pred_b: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching of boundary positions within a tolerance.

    Each true boundary is matched to at most one predicted boundary and each predicted
    boundary to at most one true boundary, only where they are at most ``tolerance`` apart;
    among such matchings, the one with the most pairs and then the least total distance
    (an assignment problem, solved exactly).

    Parameters
    ----------
    true_b, pred_b : (n_true,), (n_pred,) int or float
        Boundary positions (frames or seconds, the same unit as ``tolerance``).
    tolerance : float

    Returns
    -------
    true_idx, pred_idx : (n_matched,) int
        Indices of the matched pairs into ``true_b`` and ``pred_b``.

    Examples
    --------
    >>> t, p = match_boundaries(np.array([10, 50]), np.array([9, 11, 12, 90]), 5)
    >>> t.tolist(), p.tolist()
    ([0], [0])
    """
    from scipy.optimize import linear_sum_assignment  # here: annotating needs no scipy

    true_b = np.asarray(true_b, dtype=float)
    pred_b = np.asarray(pred_b, dtype=float)
    empty = np.empty(0, dtype=np.int64)
    if true_b.size == 0 or pred_b.size == 0:
        return empty, empty
    d = np.abs(true_b[:, None] - pred_b[None, :])
    near = d <= tolerance
    rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
    if rows.size == 0:
        return empty, empty
    sub = d[np.ix_(rows, cols)]
    # an out-of-tolerance pair costs more than every in-tolerance pair together, so the
    # assignment maximises the number of matches first, then minimises their total distance
    big = (float(tolerance) + 1.0) * (min(sub.shape) + 1)
    r, c = linear_sum_assignment(np.where(sub <= tolerance, sub, big))
    keep = sub[r, c] <= tolerance
    return rows[r[keep]].astype(np.int64), cols[c[keep]].astype(np.int64)


def calibration(
    true: Any, pred: Any, conf: Any, *, n_bins: int = 10, review_below: float = 0.6,
    review: Any = None,
) -> dict[str, Any]:
    """Reliability of per-frame confidences, and what the review tier catches.

    On the scored frames (true label set, predicted label set, finite confidence):
    ``ece`` (expected calibration error: the frame-weighted mean of ``|accuracy - mean
    confidence|`` over ``n_bins`` equal-width confidence bins), ``bins`` (per bin:
    ``lo``, ``hi``, ``n``, ``confidence``, ``accuracy``), and the review tier (frames with
    confidence below ``review_below``, or the frames of ``review`` when given: the annotate
    stage's boundary-aware tier, :mod:`lsfcorpus.annotation.review`): ``review_fraction``
    of the frames flagged and ``review_error_share`` of the wrong frames inside it;
    ``posterior_error_share`` is the share the posterior alone would hold when flagging as
    many frames (its lowest confidences), ``review_rule`` which rule made the tier.

    Examples
    --------
    >>> c = calibration(["a", "a", "b", "b"], ["a", "b", "b", "b"], [0.9, 0.5, 0.9, 0.9])
    >>> round(c["review_fraction"], 2), c["review_error_share"]
    (0.25, 1.0)
    """
    t, p = _check_pair(true, pred)
    c = np.asarray(conf, dtype=float)
    if c.shape != t.shape:
        raise ValueError(f"{c.size} confidences for {t.size} frames")
    ok = known(t) & known(p) & np.isfinite(c)
    right = (t[ok].astype(str) == p[ok].astype(str))
    c = np.clip(c[ok], 0.0, 1.0)
    n = int(ok.sum())
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_c = np.bincount(idx, weights=c, minlength=n_bins) / count
        acc = np.bincount(idx, weights=right.astype(float), minlength=n_bins) / count
    filled = count > 0
    ece = float(np.sum(count[filled] * np.abs(acc[filled] - mean_c[filled])) / n) if n else (
        float("nan"))
    if review is None:
        low = c < float(review_below)
    else:
        flags = np.asarray(review, dtype=bool)
        if flags.shape != t.shape:
            raise ValueError(f"{flags.size} review flags for {t.size} frames")
        low = flags[ok]
    wrong = ~right
    by_post = np.zeros(n, dtype=bool)
    by_post[np.argsort(c, kind="stable")[: int(low.sum())]] = True
    return {
        "ece": ece,
        "n_frames": n,
        "mean_confidence": float(c.mean()) if n else float("nan"),
        "accuracy": float(right.mean()) if n else float("nan"),
        "bins": [{"lo": float(edges[i]), "hi": float(edges[i + 1]), "n": int(count[i]),
                  "confidence": float(mean_c[i]), "accuracy": float(acc[i])}
                 for i in range(n_bins)],
        "review_below": float(review_below),
        "review_fraction": float(low.mean()) if n else float("nan"),
        "review_error_share": float((low & wrong).sum() / wrong.sum()) if wrong.any() else (
            float("nan")),
        "review_accuracy": float(right[low].mean()) if low.any() else float("nan"),
        "review_rule": "confidence" if review is None else "boundary",
        "posterior_error_share": float((by_post & wrong).sum() / wrong.sum()) if wrong.any()
        else float("nan"),
    }
