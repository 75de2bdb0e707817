"""Both annotators of a model set on one take, and their calibration on held-out takes.

The stage functions of ``lsfcorpus annotate`` and ``lsfcorpus calibrate``: they take arrays
and loaded models and return tables and plain dicts, so a notebook labels a take or
calibrates a model set exactly as the workflow does; the commands only read and write files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.annotation.composite import Composite
from lsfcorpus.annotation.decode import Annotation, annotate
from lsfcorpus.annotation.discriminative import DiscriminativeModel, annotate_discriminative
from lsfcorpus.annotation.features import ActorNorm

#: The annotators, their column suffix in the annotate table.
ANNOTATORS = (("hmm", "hmm"), ("discriminative", "disc"))
#: Temperatures of uncalibrated confidences.
UNCALIBRATED = {"hmm": 1.0, "discriminative": 1.0}


def both_annotations(
    composite: Composite, discriminative: DiscriminativeModel, X: np.ndarray, rate: float,
    actor: ActorNorm | None = None, temperatures: Mapping[str, float] = UNCALIBRATED,
) -> dict[str, Annotation]:
    """The composite's (``"hmm"``) and the discriminative annotator's labels of one take."""
    return {
        "hmm": annotate(composite, X, rate=rate, actor=actor,
                        temperature=temperatures["hmm"]),
        "discriminative": annotate_discriminative(discriminative, X, rate=rate, actor=actor,
                                                  temperature=temperatures["discriminative"]),
    }


def annotate_take(
    composite: Composite,
    discriminative: DiscriminativeModel,
    X: np.ndarray,
    rate: float,
    manual: np.ndarray,
    *,
    actor: ActorNorm | None = None,
    temperatures: Mapping[str, float] = UNCALIBRATED,
    reviews: Mapping[str, Any] | None = None,
) -> tuple[pd.DataFrame, dict[str, float]]:
    """The annotate table of one take: both annotators' label and confidence per frame,
    beside the manual label, and each annotator's review tier when ``reviews`` has its
    :class:`~lsfcorpus.annotation.review.ReviewModel`.

    Returns
    -------
    table : DataFrame
        ``frame, time_s, label_hmm, confidence_hmm, label_disc, confidence_disc,
        label_manual`` and, per reviewed annotator, ``review_confidence_<col>`` and
        ``review_<col>``.
    review_below : dict of str to float
        The review threshold of each reviewed annotator.
    """
    anns = both_annotations(composite, discriminative, X, rate, actor, temperatures)
    hmm, dis = anns["hmm"], anns["discriminative"]
    n = len(X)
    df = pd.DataFrame(
        {
            "frame": np.arange(n),
            "time_s": np.arange(n) / rate,
            "label_hmm": hmm.label,
            "confidence_hmm": hmm.confidence,
            "label_disc": dis.label,
            "confidence_disc": dis.confidence,
            "label_manual": manual,
        }
    )
    review_below: dict[str, float] = {}
    reviews = reviews or {}
    for name, col in ANNOTATORS:
        model = reviews.get(name)
        if model is not None:  # confidence that also weighs the distance to a boundary
            from lsfcorpus.annotation.review import review_confidence, review_flags

            rc = review_confidence(model, anns[name].confidence, anns[name].label, rate)
            df[f"review_confidence_{col}"] = rc
            df[f"review_{col}"] = review_flags(model, rc)
            review_below[name] = model.threshold
    return df, review_below


def agreement(pred: np.ndarray, manual: np.ndarray) -> float | None:
    """Fraction of the manually labelled frames whose predicted label is the manual one."""
    known = np.array([m is not None for m in manual])
    if not known.any():
        return None
    return float(np.mean(pred[known] == manual[known]))


def label_confidence(ann: Annotation, temperature: float) -> np.ndarray:
    """Tempered posterior of each frame's label, from an annotation's log posteriors."""
    from lsfcorpus.annotation.durations import tempered

    lp = ann.log_posterior
    conf = np.full(len(ann.label), np.nan)
    ok = np.isfinite(lp).all(axis=1) & (ann.state >= 0)
    if ok.any():
        idx = {lab: i for i, lab in enumerate(ann.labels)}
        col = np.array([idx[lab] for lab in ann.label[ok]])
        conf[ok] = tempered(lp[ok], temperature)[np.arange(col.size), col]
    return conf


def calibration_reference(
    phase: np.ndarray, emotion: str, manual: np.ndarray | None
) -> np.ndarray:
    """What a held-out IE take's labels are scored against: its manual labels where it has
    them, else its segmentation (peak = the emotion, neutral = ``"neutral"``)."""
    if manual is not None and not all(r is None for r in manual):
        return manual
    ph = np.asarray(phase, dtype=object)
    return np.where(ph == "peak", emotion,
                    np.where(ph == "neutral", "neutral", None)).astype(object)


def _label_index(ref: np.ndarray, labels: Sequence[str]) -> np.ndarray:
    """Index of each frame's reference label in ``labels``; -1 where it is None or another
    label."""
    idx = np.asarray(pd.Index(list(labels), dtype=object).get_indexer(
        pd.Index(np.asarray(ref, dtype=object), dtype=object)), dtype=np.int64)
    return np.where(idx >= 0, idx, -1)


def calibrate_annotators(
    composite: Composite,
    discriminative: DiscriminativeModel,
    takes: Sequence[tuple[np.ndarray, float, ActorNorm | None, np.ndarray]],
    *,
    review_fraction: float = 0.15,
) -> dict[str, Any]:
    """A confidence temperature and a review model per annotator, fitted on held-out takes.

    Parameters
    ----------
    takes : sequence of (X, rate, actor normalisation, reference labels)
        Held-out IE takes (:func:`calibration_reference` gives the references).
    review_fraction : float
        Largest fraction of the held-out frames the review tier may flag.

    Returns
    -------
    dict
        The calibration document's ``temperature``, ``nll``, ``review`` and ``n_frames``.
    """
    from lsfcorpus.annotation.durations import fit_temperature
    from lsfcorpus.annotation.review import fit_review

    doc: dict[str, Any] = {"temperature": {}, "nll": {}, "review": {}}
    out: dict[str, tuple[list, list]] = {"hmm": ([], []), "discriminative": ([], [])}
    anns: dict[str, list] = {"hmm": [], "discriminative": []}
    refs, rates = [], []
    for X, rate, norm, ref in takes:
        refs.append(ref)
        rates.append(float(rate))
        for name, ann in both_annotations(composite, discriminative, X, rate, norm).items():
            anns[name].append(ann)
            out[name][0].append(ann.log_posterior)
            out[name][1].append(_label_index(ref, ann.labels))
    for name, (lps, ys) in out.items():
        t, nll = fit_temperature(lps, ys)
        doc["temperature"][name] = t
        doc["nll"][name] = nll
        review = fit_review([label_confidence(a, t) for a in anns[name]],
                            [a.label for a in anns[name]], refs, rates,
                            max_fraction=review_fraction)
        doc["review"][name] = review.to_dict()
    doc["n_frames"] = int(sum((y >= 0).sum() for y in out["hmm"][1]))
    return doc


def average_calibrations(docs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Other model sets' calibrations averaged: the geometric mean of the temperatures (1
    without any) and the average review model (:func:`~lsfcorpus.annotation.review.
    average_review`)."""
    from lsfcorpus.annotation.review import ReviewModel, average_review

    temps = [d["temperature"] for d in docs]
    reviews = [d.get("review") or {} for d in docs]
    out: dict[str, Any] = {"temperature": {}, "review": {}}
    for name in ("hmm", "discriminative"):
        vals = [float(t[name]) for t in temps]
        out["temperature"][name] = float(np.exp(np.mean(np.log(vals)))) if vals else 1.0
        avg = average_review([ReviewModel.from_dict(r[name]) for r in reviews if r.get(name)])
        if avg is not None:
            out["review"][name] = avg.to_dict()
    return out
