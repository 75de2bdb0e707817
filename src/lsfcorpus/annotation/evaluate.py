"""Evaluation of the annotators and of the IE segmentation against the manual annotation
(issue 4, section 6): numbers and tables, no drawing.

The per-frame metrics live in :mod:`lsfcorpus.annotation.scoring` (re-exported here, with
their conventions); this module scores an IE segmentation (:func:`score_segmentation`), pools
the annotate tables of a study per protocol and annotator (:func:`evaluate`) and writes the
evaluation tables and the metrics JSON. The figures of the evaluation are drawn by
:mod:`lsfcorpus.report.evaluation` from the same result: evaluation returns numbers, the
report draws them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.annotation.features import runs
from lsfcorpus.annotation.scoring import (  # noqa: F401  (re-exported: evaluation's metrics)
    NONE_COLUMN,
    OTHER_COLUMN,
    _as_labels,
    _check_pair,
    _f1_from_counts,
    _segment_counts,
    boundary_errors_ms,
    calibration,
    confusion,
    default_labels,
    frame_scores,
    known,
    label_boundaries,
    match_boundaries,
    segmental_f1,
)
from lsfcorpus.arrays import label_runs
from lsfcorpus.io.atomic import atomic_path, atomic_write_text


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
    phase: np.ndarray,
    manual: np.ndarray,
    rate: float,
    *,
    neutral: str = "neutral",
    tolerance_s: float = 0.2,
    iou: float = 0.5,
) -> dict[str, Any]:
    """Score an IE segmentation against the manual annotation.

    Frames: ``accuracy`` is the frame accuracy of neutral versus peak, on the frames whose
    manual label is known (neutral or the emotion) and whose phase is neutral or peak
    (transition and invalid frames are left out; their numbers are reported).

    Boundaries and segments are compared on neutral / expressive sequences: the manual labels
    (:func:`manual_to_binary`) and the phases with each transition run split at its middle
    (:func:`phase_to_binary`); predicted labels where the manual one is unknown are ignored.
    Frame accuracy and "distance to the nearest predicted boundary" cannot see a flickering
    path (many predicted boundaries, some always close to each true one), so:

    * true and predicted boundaries are matched one to one within ``tolerance_s``
      (:func:`match_boundaries`): ``median_boundary_error_ms`` is the median distance over
      the matched pairs, ``boundary_precision`` / ``recall`` / ``f1`` count the pairs against
      the predicted / true boundaries, ``n_unmatched_pred_boundaries`` the spurious ones and
      ``n_missed_boundaries`` the true ones without a partner;
    * ``segment_count_ratio`` is predicted over true neutral / expressive segments (1 is
      right, flicker makes it large), ``segmental_f1`` the segmental F1 at IoU ``iou``
      (:func:`lsfcorpus.annotation.evaluate.segmental_f1`);
    * ``nearest_boundary_error_ms`` is the flicker-blind figure of earlier versions (median
      over true boundaries of the distance to the nearest predicted one), kept for
      comparison.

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
    tolerance_s : float
        Boundary matching tolerance in seconds.
    iou : float
        IoU threshold of the segmental F1.

    Returns
    -------
    dict with ``accuracy, n_scored, n_transition, n_invalid, n_unannotated,
    median_boundary_error_ms, n_boundaries, n_pred_boundaries, n_matched_boundaries,
    n_unmatched_pred_boundaries, n_missed_boundaries, boundary_precision, boundary_recall,
    boundary_f1, boundary_tolerance_ms, nearest_boundary_error_ms, n_true_segments,
    n_pred_segments, segment_count_ratio, segmental_f1``
    """
    phase = np.asarray(phase, dtype=object)
    manual = np.asarray(manual, dtype=object)
    if phase.shape != manual.shape:
        raise ValueError(f"phase and manual labels must have the same length, got "
                         f"{phase.size} and {manual.size}")
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate!r}")
    if not tolerance_s >= 0:
        raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s!r}")
    true_bin = manual_to_binary(manual, neutral)
    k = known(true_bin)
    p_valid = known(phase)
    p_trans = phase == "transition"
    scored = k & p_valid & ~p_trans
    pred_expr = phase == "peak"
    true_expr = true_bin == "expressive"
    n_scored = int(scored.sum())
    acc = float((pred_expr[scored] == true_expr[scored]).mean()) if n_scored else float("nan")
    pred_bin = phase_to_binary(phase)
    pred_bin[~k] = None
    nearest = boundary_errors_ms(true_bin, pred_bin, rate, return_all=True)
    tb, pb = label_boundaries(true_bin), label_boundaries(pred_bin)
    ti, pi = match_boundaries(tb, pb, tolerance_s * rate)
    err_ms = np.abs(tb[ti] - pb[pi]).astype(float) * 1000.0 / float(rate)
    n_match = int(ti.size)
    precision = n_match / pb.size if pb.size else float("nan")
    recall = n_match / tb.size if tb.size else float("nan")
    f1 = (2 * precision * recall / (precision + recall) if n_match
          else (0.0 if tb.size and pb.size else float("nan")))
    n_true_seg = int(label_runs(true_bin)[0].size)
    n_pred_seg = int(label_runs(pred_bin)[0].size)
    return {
        "accuracy": acc,
        "n_scored": n_scored,
        "n_transition": int((k & p_trans).sum()),
        "n_invalid": int((k & ~p_valid).sum()),
        "n_unannotated": int((~k).sum()),
        "median_boundary_error_ms": float(np.median(err_ms)) if n_match else float("nan"),
        "n_boundaries": int(tb.size),
        "n_pred_boundaries": int(pb.size),
        "n_matched_boundaries": n_match,
        "n_unmatched_pred_boundaries": int(pb.size - n_match),
        "n_missed_boundaries": int(tb.size - n_match),
        "boundary_precision": float(precision),
        "boundary_recall": float(recall),
        "boundary_f1": float(f1),
        "boundary_tolerance_ms": float(tolerance_s) * 1000.0,
        "nearest_boundary_error_ms": (float(np.nanmedian(nearest))
                                      if np.isfinite(nearest).any() else float("nan")),
        "n_true_segments": n_true_seg,
        "n_pred_segments": n_pred_seg,
        "segment_count_ratio": n_pred_seg / n_true_seg if n_true_seg else float("nan"),
        "segmental_f1": float(segmental_f1(true_bin, pred_bin, rate, iou=iou)["f1"]),
    }


RECORD_KEYS = ("protocol", "annotator", "actor", "take", "true", "pred", "rate")


def to_neutral(normalised: pd.DataFrame, neutral: str = "neutral") -> dict[str, float]:
    """Fraction of each emotion's frames labelled ``neutral`` (a row-normalised confusion)."""
    if neutral not in normalised.columns:
        return {}
    return {str(lab): float(normalised.loc[lab, neutral]) for lab in normalised.index
            if lab != neutral}


def scored_take(take: str) -> bool:
    """Whether a take is scored by the evaluation: the SE takes (sentences), not the IE
    takes the models were trained or calibrated on."""
    return take.startswith("SE_")


def take_records(
    table: pd.DataFrame, rate: float, *, model_set: str, actor: str, take: str
) -> list[dict[str, Any]]:
    """The evaluation records of one annotate table (:func:`evaluate`), one per annotator:
    the ``pooled`` model set scores the pooled protocol, every other one (``loao-<actor>``)
    the leave-one-actor-out protocol; the review tier the annotate stage chose rides along
    when the table has it."""
    protocol = "pooled" if model_set == "pooled" else "leave_one_actor_out"
    true = table["label_manual"].to_numpy(object)
    records = []
    for annotator, col, ccol in (("hmm", "label_hmm", "confidence_hmm"),
                                 ("discriminative", "label_disc", "confidence_disc")):
        rec = {
            "protocol": protocol,
            "annotator": annotator,
            "actor": actor,
            "take": take,
            "true": true,
            "pred": table[col].to_numpy(object),
            "conf": table[ccol].to_numpy(float),
            "rate": rate,
        }
        flag = col.replace("label_", "review_")
        if flag in table:  # the review tier the annotate stage chose (boundary-aware)
            rec["review"] = table[flag].to_numpy(bool)
        records.append(rec)
    return records


def evaluate(
    records: Iterable[Mapping[str, Any]] | pd.DataFrame,
    *,
    labels: Sequence[str] | None = None,
    iou: float = 0.5,
    review_below: float = 0.6,
) -> dict[str, Any]:
    """Every metric, per protocol x annotator, pooled over takes.

    Parameters
    ----------
    records : iterable of mappings, or DataFrame
        One row per take and (protocol, annotator): ``protocol`` (e.g. ``"pooled"``,
        ``"leave-one-actor-out"``), ``annotator`` (e.g. ``"hmm"``, ``"discriminative"``),
        ``actor``, ``take``, ``true`` and ``pred`` (per-frame labels), ``rate`` (Hz).
    labels : sequence of str, optional
        Classes (default: every true label, ``neutral`` first).
    iou : float
        Segmental F1 threshold.
    review_below : float
        Confidence below which a frame is in the review tier (:func:`calibration`; records
        with a ``conf`` entry, per-frame confidences).

    Returns
    -------
    dict
        ``labels`` and ``results[protocol][annotator]`` with ``frame`` (:func:`frame_scores`
        on all frames pooled), ``segmental`` (counts summed over takes), ``boundary``
        (``median_ms``, ``n_boundaries``, ``n_without_prediction``), ``per_actor``
        (accuracy, macro-F1, frames), ``n_takes``, ``confusion`` (``counts`` and
        ``normalised`` DataFrames), ``to_neutral`` (per emotion, fraction of its frames
        labelled neutral) and, when records carry ``conf``, ``calibration``.
    """
    rows = records.to_dict("records") if isinstance(records, pd.DataFrame) else list(records)
    for i, r in enumerate(rows):
        missing = [k for k in RECORD_KEYS if k not in r]
        if missing:
            raise ValueError(f"evaluation record {i} lacks {missing}; each record needs "
                             f"{list(RECORD_KEYS)}")
    if labels is None:
        found: set[str] = set()
        for r in rows:
            found.update(default_labels(r["true"]))
        labels = (["neutral"] if "neutral" in found else []) + sorted(found - {"neutral"})
    labels = list(labels)
    groups: dict[str, dict[str, list[Mapping[str, Any]]]] = {}
    for r in rows:
        groups.setdefault(str(r["protocol"]), {}).setdefault(str(r["annotator"]), []).append(r)
    results: dict[str, dict[str, Any]] = {}
    for protocol, by_ann in groups.items():
        results[protocol] = {}
        for annotator, recs in by_ann.items():
            true = np.concatenate([_as_labels(r["true"]) for r in recs])
            pred = np.concatenate([_as_labels(r["pred"]) for r in recs])
            seg = {"tp": 0, "fp": 0, "fn": 0, "n_true": 0, "n_pred": 0}
            errors = []
            per_actor: dict[str, dict[str, list[np.ndarray]]] = {}
            for r in recs:
                t, p = _check_pair(r["true"], r["pred"])
                for k, v in _segment_counts(t, p, iou).items():
                    seg[k] += v
                errors.append(boundary_errors_ms(t, p, float(r["rate"]), return_all=True))
                pa = per_actor.setdefault(str(r["actor"]), {"true": [], "pred": []})
                pa["true"].append(t)
                pa["pred"].append(p)
            err = np.concatenate(errors) if errors else np.empty(0)
            counts, normalised = confusion(true, pred, labels)
            actor_scores = {}
            for actor, d in sorted(per_actor.items()):
                s = frame_scores(np.concatenate(d["true"]), np.concatenate(d["pred"]), labels)
                actor_scores[actor] = {"accuracy": s["accuracy"], "macro_f1": s["macro_f1"],
                                       "n_frames": s["n_frames"]}
            finite = np.isfinite(err)
            extra: dict[str, Any] = {}
            if all("conf" in r for r in recs):
                conf = np.concatenate([np.asarray(r["conf"], dtype=float) for r in recs])
                flags = (np.concatenate([np.asarray(r["review"], dtype=bool) for r in recs])
                         if all("review" in r for r in recs) else None)
                extra["calibration"] = calibration(true, pred, conf, review_below=review_below,
                                                   review=flags)
            results[protocol][annotator] = {
                "frame": frame_scores(true, pred, labels),
                "segmental": {**_f1_from_counts(seg), "iou": iou},
                "boundary": {
                    "median_ms": float(np.median(err[finite])) if finite.any() else float("nan"),
                    "n_boundaries": int(err.size),
                    "n_without_prediction": int((~finite).sum()),
                },
                "per_actor": actor_scores,
                "n_takes": len(recs),
                "confusion": {"counts": counts, "normalised": normalised},
                "to_neutral": to_neutral(normalised),
                **extra,
            }
    return {"labels": labels, "results": results}


def _jsonable(x: Any) -> Any:
    if isinstance(x, pd.DataFrame):
        return {"index": [str(i) for i in x.index], "columns": [str(c) for c in x.columns],
                "data": _jsonable(x.to_numpy().tolist())}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return None if not math.isfinite(float(x)) else float(x)
    return x


def summary_table(result: Mapping[str, Any]) -> pd.DataFrame:
    """One row per protocol x annotator with the headline metrics."""
    rows = []
    for protocol, by_ann in result["results"].items():
        for annotator, r in by_ann.items():
            rows.append({
                "protocol": protocol,
                "annotator": annotator,
                "accuracy": r["frame"]["accuracy"],
                "macro_f1": r["frame"]["macro_f1"],
                "segmental_f1": r["segmental"]["f1"],
                "n_pred_segments": r["segmental"]["n_pred"],
                "n_true_segments": r["segmental"]["n_true"],
                "max_to_neutral": max(r.get("to_neutral", {}).values(), default=float("nan")),
                "ece": r.get("calibration", {}).get("ece", float("nan")),
                "review_fraction": r.get("calibration", {}).get("review_fraction", float("nan")),
                "review_error_share": r.get("calibration", {}).get("review_error_share",
                                                                    float("nan")),
                "median_boundary_error_ms": r["boundary"]["median_ms"],
                "n_frames": r["frame"]["n_frames"],
                "n_pred_none": r["frame"]["n_pred_none"],
                "n_takes": r["n_takes"],
            })
    return pd.DataFrame(rows)


def per_class_table(r: Mapping[str, Any]) -> pd.DataFrame:
    """Per-class precision / recall / F1 / support of one protocol x annotator result."""
    pc = r["frame"]["per_class"]
    df = pd.DataFrame.from_dict(pc, orient="index")
    df.index.name = "label"
    return df[["precision", "recall", "f1", "support", "n_pred"]]


def _write_csv(df: pd.DataFrame, path: Path, index: bool = True) -> Path:
    with atomic_path(path) as tmp:
        df.to_csv(tmp, index=index, float_format="%.6g")
    return path


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def cell_dir(out_dir: str | Path, protocol: str, annotator: str) -> Path:
    """The folder of one protocol x annotator's tables and figures."""
    return Path(out_dir) / _safe(protocol) / _safe(annotator)


def cells(result: Mapping[str, Any]) -> list[tuple[str, str, Mapping[str, Any]]]:
    """``(protocol, annotator, result)`` of every evaluated protocol x annotator."""
    return [(protocol, annotator, r) for protocol, by_ann in result["results"].items()
            for annotator, r in by_ann.items()]


def write_summary(result: Mapping[str, Any], out_dir: str | Path) -> Path:
    """``out_dir/summary.csv``: :func:`summary_table`."""
    return _write_csv(summary_table(result), Path(out_dir) / "summary.csv", index=False)


def write_cell_tables(r: Mapping[str, Any], d: Path) -> list[Path]:
    """One protocol x annotator's tables in its folder ``d`` (:func:`cell_dir`):
    ``confusion_counts.csv``, ``confusion_normalised.csv``, ``per_class.csv`` and
    ``per_actor.csv``."""
    written = [_write_csv(r["confusion"]["counts"], d / "confusion_counts.csv"),
               _write_csv(r["confusion"]["normalised"], d / "confusion_normalised.csv"),
               _write_csv(per_class_table(r), d / "per_class.csv")]
    pa = pd.DataFrame.from_dict(r["per_actor"], orient="index")
    pa.index.name = "actor"
    written.append(_write_csv(pa, d / "per_actor.csv"))
    return written


def write_metrics(result: Mapping[str, Any], metrics_json: str | Path) -> Path:
    """The metrics JSON: everything in ``result``, NaN written as null."""
    metrics_json = Path(metrics_json)
    atomic_write_text(metrics_json, json.dumps(_jsonable(result), indent=2, sort_keys=False)
                      + "\n")
    return metrics_json


def write_evaluation_tables(
    result: Mapping[str, Any], out_dir: str | Path, metrics_json: str | Path
) -> list[Path]:
    """Write the evaluation's numbers: the CSV tables and the metrics JSON (all atomic).

    Layout::

        out_dir/summary.csv
        out_dir/<protocol>/<annotator>/confusion_counts.csv
        out_dir/<protocol>/<annotator>/confusion_normalised.csv
        out_dir/<protocol>/<annotator>/per_class.csv
        out_dir/<protocol>/<annotator>/per_actor.csv
        metrics_json   (everything in ``result``; NaN written as null)

    The figures beside them are the report's (:func:`lsfcorpus.report.evaluation.
    write_evaluation` writes both).

    Returns
    -------
    list of Path
        Files written.
    """
    written = [write_summary(result, out_dir)]
    for protocol, annotator, r in cells(result):
        written += write_cell_tables(r, cell_dir(out_dir, protocol, annotator))
    written.append(write_metrics(result, metrics_json))
    return written
