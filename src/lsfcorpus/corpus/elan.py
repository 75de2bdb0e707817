"""ELAN files of the annotated takes: automatic labels to review, the manual tier to correct.

Every take gets one ELAN 3.0 ``.eaf`` with these tiers (all time-aligned, top level, in this
order):

``<manual_tier>`` (default ``emotion``)
    The manual labels, under the *same* tier name users annotate in. When the take has a
    manual annotation it is written here unchanged. When it has none, the tier is
    **pre-filled from the automatic labels** so the annotator corrects instead of starting
    from nothing; its ``ANNOTATOR`` attribute and the header property
    ``lsfcorpus:manual_tier_source`` then say ``prefilled from auto_emotion``. A corrected
    file placed back beside the capture is read by the pipeline as the manual annotation
    (:func:`lsfcorpus.io.annotations.read_annotations` on that tier): the semi-automatic
    loop of the paper. A file put back *without* correction would be read as manual labels
    equal to the automatic ones; :func:`manual_tier_status` detects that case (the manual
    tier identical to ``auto_emotion``) so the pipeline can refuse or flag it.
``auto_emotion``
    The automatic label of every frame, run-length encoded.
``auto_confidence``
    One annotation per ``auto_emotion`` segment, same times, holding the segment's mean
    per-frame confidence formatted with two decimals (``"0.87"``; ``"n/a"`` when no frame of
    the segment has a finite confidence).
``review``
    Spans to review, value ``"review"``: runs of frames carrying an automatic label whose
    confidence is below ``review_below`` (frames with no automatic label or a NaN confidence
    are not marked: there is nothing to review). Runs separated by a gap shorter than
    ``merge_gap_s`` (0.2 s) are merged into one span, then spans shorter than
    ``min_review_frames`` (3 frames) are dropped, so the tier lists a few readable spans
    rather than flickering frames.
``ie_segmentation``
    The IE segmentation (``neutral`` / ``transition`` / ``peak``) when given.

The label tiers carry controlled vocabularies (``emotion-cv``: the labels, emotions plus
``neutral``, shared by ``<manual_tier>`` and ``auto_emotion``; ``phase-cv``; ``review-cv``).
The take's preview video (``lsfcorpus preview``: the avatar posed by the coefficients,
frame ``i`` at ``i / fps`` from the take's start, the origin of every annotation here) is
the ``MEDIA_DESCRIPTOR`` (``video/mp4``), and the capture, which ELAN cannot play, a
``LINKED_FILE_DESCRIPTOR`` associated with it; without a preview the capture is the media.
``MEDIA_URL`` / ``LINK_URL`` are absolute ``file://`` URIs, as ELAN writes them, and
``RELATIVE_MEDIA_URL`` / ``RELATIVE_LINK_URL`` the path from the ``.eaf`` (``../../../demo/
captures/…``), which ELAN follows when the study has moved. Times are whole milliseconds;
every annotation has its own two time slots (no slot is shared across tiers, so moving a
boundary of the manual tier in ELAN moves nothing else) and the slots are numbered in time
order. The document ``DATE`` is fixed to :data:`EAF_DATE`, so the same input in the same
place gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from lsfcorpus import __version__
from lsfcorpus.arrays import true_runs
from lsfcorpus.io.annotations import (
    AUTO_TIER,
    empty_segments,
    frames_to_segments,
    manual_tier_status,
    validate_segments,
)
from lsfcorpus.io.eaf import (
    EAF_DATE,
    UND_LANG,
    add_vocabulary,
    linked_file,
    media_descriptor,
    new_document,
    save_eaf,
    segments_ms,
)

if TYPE_CHECKING:
    import pympi

__all__ = [
    "AUTO_TIER",
    "CONFIDENCE_TIER",
    "EAF_DATE",
    "EMOTIONS",
    "LABELS",
    "PHASES",
    "PHASE_TIER",
    "REVIEW_TIER",
    "manual_tier_status",
    "review_spans",
    "take_eaf_tiers",
    "write_take_eaf",
]

#: The paper's six emotions.
EMOTIONS: tuple[str, ...] = ("joy", "surprise", "anger", "fear", "sadness", "disgust")
#: Default label vocabulary of the emotion tiers: ``neutral`` plus the emotions.
LABELS: tuple[str, ...] = ("neutral", *EMOTIONS)
#: Vocabulary of the IE segmentation tier.
PHASES: tuple[str, ...] = ("neutral", "transition", "peak")

CONFIDENCE_TIER = "auto_confidence"
REVIEW_TIER = "review"
PHASE_TIER = "ie_segmentation"
_REVIEW_VALUE = "review"
_NO_CONFIDENCE = "n/a"

_AUTO_ANNOTATOR = f"lsfcorpus {__version__} (automatic)"
_PREFILL_SOURCE = f"prefilled from {AUTO_TIER}"
_PREFILL_ANNOTATOR = (f"lsfcorpus {__version__}: {_PREFILL_SOURCE}, uncorrected "
                      "(set your name here once corrected)")


# --------------------------------------------------------------------------------------
# Frame labels -> tiers
# --------------------------------------------------------------------------------------

def _frame_labels(labels: Sequence[object] | np.ndarray, name: str) -> np.ndarray:
    """Labels as a 1-D object array with None where unlabelled (None, NaN or empty string)."""
    lab = np.asarray(list(labels) if not isinstance(labels, np.ndarray) else labels,
                     dtype=object)
    if lab.ndim != 1:
        raise ValueError(f"{name} must be 1-D (n_frames,), got shape {lab.shape}")
    out = lab.copy()
    out[pd.isna(lab)] = None
    out[out == ""] = None
    return out


def _has_labels(labels: np.ndarray | None) -> bool:
    return labels is not None and bool(pd.notna(labels).any())


def _check_vocabulary(labels: np.ndarray, allowed: Sequence[str], name: str) -> None:
    """Raise ValueError naming the labels of ``labels`` outside ``allowed``."""
    present = {str(x) for x in pd.unique(labels[pd.notna(labels)])}
    unknown = sorted(present - {str(a) for a in allowed})
    if unknown:
        raise ValueError(f"{name} has labels {unknown} outside the vocabulary {list(allowed)}")


def review_spans(
    confidence: np.ndarray,
    labelled: np.ndarray,
    rate: float,
    review_below: float = 0.6,
    merge_gap_s: float = 0.2,
    min_frames: int = 3,
) -> pd.DataFrame:
    """Low-confidence spans to review.

    Parameters
    ----------
    confidence : (n_frames,) float
        Per-frame confidence of the automatic label, in [0, 1]; NaN where unknown.
    labelled : (n_frames,) bool
        Frames that carry an automatic label.
    rate : float
        Frame rate, Hz.
    review_below : float
        A labelled frame with ``confidence < review_below`` is low-confidence.
    merge_gap_s : float
        Low-confidence runs separated by fewer than ``merge_gap_s * rate`` frames are merged.
    min_frames : int
        Spans (after merging) shorter than this many frames are dropped.

    Returns
    -------
    DataFrame
        Segments ``start_s, end_s, label`` (s) with label ``"review"``; frame ``i`` spans
        ``[i / rate, (i + 1) / rate)``.

    Examples
    --------
    >>> c = np.array([0.9, 0.2, 0.9, 0.2, 0.2, 0.9, 0.9, 0.9, 0.9, 0.1])
    >>> review_spans(c, np.ones(10, bool), 10.0, merge_gap_s=0.15, min_frames=2)
       start_s  end_s   label
    0      0.1    0.5  review
    """
    conf = np.asarray(confidence, dtype=np.float64)
    low = np.asarray(labelled, dtype=bool) & np.isfinite(conf) & (conf < float(review_below))
    start, stop = true_runs(low)
    if start.size:
        gap = start[1:] - stop[:-1]  # frames between consecutive runs
        merge = gap < float(merge_gap_s) * float(rate)
        start = start[np.concatenate(([True], ~merge))]
        stop = stop[np.concatenate((~merge, [True]))]
        keep = (stop - start) >= int(min_frames)
        start, stop = start[keep], stop[keep]
    if not start.size:
        return empty_segments()
    return pd.DataFrame({
        "start_s": start / float(rate),
        "end_s": stop / float(rate),
        "label": pd.Series([_REVIEW_VALUE] * start.size, dtype=object),
    })


def _segment_confidence(segments: pd.DataFrame, confidence: np.ndarray,
                        rate: float) -> pd.DataFrame:
    """Segments with their label replaced by the mean finite confidence, two decimals."""
    out = segments.copy()
    if not len(out):
        return out
    conf = np.asarray(confidence, dtype=np.float64)
    finite = np.isfinite(conf)
    csum = np.concatenate(([0.0], np.cumsum(np.where(finite, conf, 0.0))))
    ccount = np.concatenate(([0], np.cumsum(finite)))
    start = np.rint(out["start_s"].to_numpy() * rate).astype(np.int64)
    stop = np.rint(out["end_s"].to_numpy() * rate).astype(np.int64)
    n = ccount[stop] - ccount[start]
    mean = (csum[stop] - csum[start]) / np.maximum(n, 1)
    out["label"] = pd.Series([f"{m:.2f}" if k else _NO_CONFIDENCE
                              for m, k in zip(mean.tolist(), n.tolist(), strict=True)],
                             dtype=object)
    return out


def take_eaf_tiers(
    rate: float,
    label_auto: Sequence[object] | np.ndarray,
    label_confidence: Sequence[float] | np.ndarray,
    phase: Sequence[object] | np.ndarray | None = None,
    label_manual: Sequence[object] | np.ndarray | None = None,
    review_below: float = 0.6,
    labels: Sequence[str] = LABELS,
    *,
    manual_tier: str = "emotion",
    merge_gap_s: float = 0.2,
    min_review_frames: int = 3,
    review_confidence: Sequence[float] | np.ndarray | None = None,
) -> dict[str, pd.DataFrame]:
    """The tiers of one take's ELAN file, as segments.

    Parameters
    ----------
    rate : float
        Frame rate, Hz; frame ``i`` spans ``[i / rate, (i + 1) / rate)`` s.
    label_auto : (n_frames,) str or None
        Automatic label per frame; None where the frame has none (invalid frame).
    label_confidence : (n_frames,) float
        Confidence of the automatic label, in [0, 1]; NaN where unknown.
    phase : (n_frames,) str or None, optional
        IE segmentation per frame (``neutral`` / ``transition`` / ``peak``).
    label_manual : (n_frames,) str or None, optional
        Manual label per frame. When absent or entirely None, the manual tier is pre-filled
        from ``label_auto`` (see the module docstring).
    review_below : float
        Confidence under which a labelled frame is marked for review.
    labels : sequence of str
        Allowed labels of ``label_auto`` and ``label_manual``; ``phase`` must lie in
        :data:`PHASES`.
    manual_tier : str
        Name of the manual tier, the one the pipeline reads manual annotations from.
    merge_gap_s, min_review_frames : float, int
        Review spans closer than ``merge_gap_s`` s are merged; shorter than
        ``min_review_frames`` frames dropped (see :func:`review_spans`).
    review_confidence : (n_frames,) float, optional
        The confidence the review tier thresholds at ``review_below`` (default
        ``label_confidence``): the annotate stage's review confidence, which also weighs the
        distance to the nearest predicted boundary (:mod:`lsfcorpus.annotation.review`).

    Returns
    -------
    dict of str -> DataFrame
        Tier name -> segments ``start_s, end_s, label`` (s), in file order:
        ``manual_tier``, ``auto_emotion``, ``auto_confidence``, ``review`` and, when
        ``phase`` is given, ``ie_segmentation``.

    Raises
    ------
    ValueError
        Arrays not 1-D or not of one length, ``rate`` not positive, labels outside the
        vocabularies (listed), or ``manual_tier`` equal to an automatic tier name.

    Examples
    --------
    >>> t = take_eaf_tiers(10.0, ["joy"] * 3 + ["fear"] * 2, [0.9, 0.8, 0.7, 0.5, 0.5])
    >>> list(t)
    ['emotion', 'auto_emotion', 'auto_confidence', 'review']
    >>> t["auto_confidence"]["label"].tolist()
    ['0.80', '0.50']
    """
    rate = float(rate)
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive frame rate in Hz, got {rate}")
    if manual_tier in (AUTO_TIER, CONFIDENCE_TIER, REVIEW_TIER, PHASE_TIER):
        raise ValueError(f"manual_tier {manual_tier!r} clashes with an automatic tier name")
    auto = _frame_labels(label_auto, "label_auto")
    n = auto.size
    conf = np.asarray(label_confidence, dtype=np.float64)
    if conf.shape != (n,):
        raise ValueError(f"label_confidence must be ({n},) like label_auto, got {conf.shape}")
    arrays = {"phase": phase, "label_manual": label_manual}
    parsed: dict[str, np.ndarray | None] = {}
    for key, arr in arrays.items():
        parsed[key] = None if arr is None else _frame_labels(arr, key)
        if parsed[key] is not None and parsed[key].shape != (n,):
            raise ValueError(f"{key} must be ({n},) like label_auto, got {parsed[key].shape}")
    _check_vocabulary(auto, labels, "label_auto")
    if parsed["label_manual"] is not None:
        _check_vocabulary(parsed["label_manual"], labels, "label_manual")
    if parsed["phase"] is not None:
        _check_vocabulary(parsed["phase"], PHASES, "phase")

    auto_seg = frames_to_segments(auto, rate)
    manual = parsed["label_manual"]
    tiers: dict[str, pd.DataFrame] = {}
    if _has_labels(manual):
        tiers[manual_tier] = frames_to_segments(manual, rate)
    else:
        tiers[manual_tier] = auto_seg.copy()
    tiers[AUTO_TIER] = auto_seg
    tiers[CONFIDENCE_TIER] = _segment_confidence(auto_seg, conf, rate)
    rconf = conf if review_confidence is None else np.asarray(review_confidence, np.float64)
    if rconf.shape != (n,):
        raise ValueError(f"review_confidence must be ({n},) like label_auto, got {rconf.shape}")
    tiers[REVIEW_TIER] = review_spans(rconf, pd.notna(auto), rate, review_below,
                                      merge_gap_s, min_review_frames)
    if parsed["phase"] is not None:
        tiers[PHASE_TIER] = frames_to_segments(parsed["phase"], rate)
    return tiers


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------

def write_take_eaf(
    path: str | Path,
    rate: float,
    n_frames: int,
    label_auto: Sequence[object] | np.ndarray,
    label_confidence: Sequence[float] | np.ndarray,
    *,
    phase: Sequence[object] | np.ndarray | None = None,
    label_manual: Sequence[object] | np.ndarray | None = None,
    manual_tier: str = "emotion",
    media: str | Path | None = None,
    review_below: float = 0.6,
    labels: Sequence[str] = LABELS,
    participant: str | None = None,
    preview: str | Path | None = None,
    absolute_media_url: bool = True,
    review_confidence: Sequence[float] | np.ndarray | None = None,
) -> dict[str, pd.DataFrame]:
    """Write one take's ELAN 3.0 file (tiers described in the module docstring).

    Parameters
    ----------
    path : str or Path
        Target ``.eaf``, written atomically.
    rate : float
        Frame rate, Hz.
    n_frames : int
        Number of frames of the take; every per-frame array must have this length.
    label_auto, label_confidence, phase, label_manual
        Per-frame arrays, see :func:`take_eaf_tiers`.
    manual_tier : str
        Name of the manual tier (the pipeline's annotation tier, default ``emotion``).
    media : str or Path, optional
        The capture (or a video of the take) to link, a path like ``path`` (absolute, or
        relative to the working directory). ELAN cannot play a C3D: it reports the media as
        unplayable and still opens the annotations; give ``preview`` when there is one.
    review_below : float
        Confidence under which a labelled frame is marked for review.
    labels : sequence of str
        Vocabulary of the emotion tiers; labels outside it raise.
    participant : str, optional
        Written as every tier's ``PARTICIPANT`` (e.g. the actor).
    preview : str or Path, optional
        The take's preview video (``lsfcorpus preview``), linked as the media; ``media``
        is then linked as a secondary file associated with it.
    absolute_media_url : bool
        Write ``MEDIA_URL`` / ``LINK_URL`` as absolute ``file://`` URIs (ELAN's own habit;
        the default); False writes the relative path there too, so that the bytes do not
        depend on where the study is.
    review_confidence : (n_frames,) float, optional
        What the review tier thresholds (see :func:`take_eaf_tiers`).

    Returns
    -------
    dict of str -> DataFrame
        The tiers written (see :func:`take_eaf_tiers`), times in s before rounding to ms.

    Raises
    ------
    ValueError
        Arrays of the wrong length, labels outside the vocabularies (see
        :func:`take_eaf_tiers`).
    InputError
        A segment shorter than 1 ms (frame rates above 1 kHz).
    """
    path = Path(path)
    n_frames = int(n_frames)
    checked, prefilled, labels = _checked_tiers(
        path, rate, n_frames, label_auto, label_confidence, phase, label_manual, manual_tier,
        review_below, labels, review_confidence)
    eaf, ling = _document(labels, manual_tier)
    n_annotations = _add_tiers(eaf, path, checked, ling, manual_tier, prefilled, participant)
    eaf.properties = [
        ("lastUsedAnnotation", n_annotations),
        ("lsfcorpus:version", __version__),
        ("lsfcorpus:manual_tier", manual_tier),
        ("lsfcorpus:manual_tier_source", _PREFILL_SOURCE if prefilled else "manual"),
        ("lsfcorpus:frame_rate_hz", repr(float(rate))),
        ("lsfcorpus:n_frames", n_frames),
        ("lsfcorpus:review_below", repr(float(review_below))),
    ]
    _link_media(eaf, path, media, preview, absolute_media_url)
    save_eaf(path, eaf)
    return checked


def _checked_tiers(
    path: Path,
    rate: float,
    n_frames: int,
    label_auto: Sequence[object] | np.ndarray,
    label_confidence: Sequence[float] | np.ndarray,
    phase: Sequence[object] | np.ndarray | None,
    label_manual: Sequence[object] | np.ndarray | None,
    manual_tier: str,
    review_below: float,
    labels: Sequence[str],
    review_confidence: Sequence[float] | np.ndarray | None,
) -> tuple[dict[str, pd.DataFrame], bool, list[str]]:
    """The take's tiers checked against their vocabularies, whether the manual tier is
    pre-filled, and the emotion vocabulary as str."""
    auto = _frame_labels(label_auto, "label_auto")
    if auto.size != n_frames:
        raise ValueError(f"label_auto must be ({n_frames},) for n_frames={n_frames}, "
                         f"got ({auto.size},)")
    manual = None if label_manual is None else _frame_labels(label_manual, "label_manual")
    tiers = take_eaf_tiers(rate, auto, label_confidence, phase, manual, review_below, labels,
                           manual_tier=manual_tier, review_confidence=review_confidence)
    labels = [str(x) for x in labels]
    vocab = {manual_tier: labels, AUTO_TIER: labels, PHASE_TIER: list(PHASES),
             REVIEW_TIER: [_REVIEW_VALUE]}
    checked = {name: validate_segments(seg, path, name, vocab.get(name))
               for name, seg in tiers.items()}
    return checked, not _has_labels(manual), labels


def _document(labels: Sequence[str], manual_tier: str) -> tuple[pympi.Elan.Eaf, dict[str, str]]:
    """An empty take document with its vocabularies, and the linguistic type of each tier."""
    eaf = new_document(EAF_DATE)
    eaf.tiers.clear()
    eaf.timeslots.clear()
    eaf.annotations.clear()
    eaf.add_language(*UND_LANG)
    ling = {
        manual_tier: add_vocabulary(eaf, "emotion-cv", labels,
                                    "emotion labels (neutral + emotions)"),
        PHASE_TIER: add_vocabulary(eaf, "phase-cv", PHASES, "IE segmentation phases"),
        REVIEW_TIER: add_vocabulary(eaf, "review-cv", [_REVIEW_VALUE], "low-confidence spans"),
    }
    ling[AUTO_TIER] = ling[manual_tier]
    eaf.add_linguistic_type("confidence-lt", timealignable=True, graphicreferences=False)
    del eaf.linguistic_types["default-lt"]
    ling[CONFIDENCE_TIER] = "confidence-lt"
    return eaf, ling


def _add_tiers(eaf: pympi.Elan.Eaf, path: Path, checked: dict[str, pd.DataFrame],
               ling: dict[str, str], manual_tier: str, prefilled: bool,
               participant: str | None) -> int:
    """Add the tiers and their annotations, each with its own two time slots, the slots
    numbered in time order across all tiers; return the number of annotations."""
    ms = {name: segments_ms(seg, path, name,
                            "use a frame rate of at most 1000 Hz for ELAN export", ".4f")
          for name, seg in checked.items()}
    bounds = np.concatenate([np.column_stack(v).ravel() for v in ms.values()] or
                            [np.zeros(0, np.int64)])
    order = np.argsort(bounds, kind="stable")
    slot_of = np.empty(bounds.size, dtype=np.int64)
    slot_of[order] = np.arange(1, bounds.size + 1)
    eaf.timeslots.update({f"ts{k + 1}": t for k, t in enumerate(bounds[order].tolist())})

    aid = 0
    pos = 0
    for idx, (name, seg) in enumerate(checked.items()):
        annotator = (_PREFILL_ANNOTATOR if (name == manual_tier and prefilled)
                     else None if name == manual_tier else _AUTO_ANNOTATOR)
        eaf.tiers[name] = ({}, {}, {"TIER_ID": name, "LINGUISTIC_TYPE_REF": ling[name],
                                    "PARTICIPANT": participant, "ANNOTATOR": annotator}, idx)
        for value in seg["label"].tolist():
            aid += 1
            a = f"a{aid}"
            eaf.tiers[name][0][a] = (f"ts{slot_of[pos]}", f"ts{slot_of[pos + 1]}",
                                     str(value), None)
            eaf.annotations[a] = name
            pos += 2
    eaf.maxaid, eaf.maxts = aid, bounds.size
    return aid


def _link_media(eaf: pympi.Elan.Eaf, path: Path, media: str | Path | None,
                preview: str | Path | None, absolute: bool) -> None:
    """The preview video as the media and the capture as a file linked to it; without a
    preview, the capture as the media."""
    if preview is not None:
        video = media_descriptor(preview, path, absolute)
        eaf.media_descriptors.append(video)
        if media is not None:
            eaf.linked_file_descriptors.append(
                linked_file(media, path, absolute, video["MEDIA_URL"]))
    elif media is not None:
        eaf.media_descriptors.append(media_descriptor(media, path, absolute))
