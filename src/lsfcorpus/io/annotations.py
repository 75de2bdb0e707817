"""Annotations: ELAN (.eaf) and CSV segments, and frame <-> segment conversion.

Segments are a DataFrame with columns ``start_s`` (float64, s), ``end_s``
(float64, s) and ``label`` (str), sorted by start and non-overlapping. ELAN
stores milliseconds; the conversion happens here, on entry and exit.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from lsfcorpus.arrays import label_runs
from lsfcorpus.errors import InputError, cap
from lsfcorpus.io.atomic import atomic_write_text
from lsfcorpus.io.eaf import (
    EAF_DATE,
    UND_LANG,
    add_vocabulary,
    media_descriptor,
    new_document,
    save_eaf,
    segments_ms,
)
from lsfcorpus.io.xmlsafe import parse_xml_safely

__all__ = [
    "AUTO_TIER",
    "SEGMENT_COLUMNS",
    "check_annotations",
    "empty_segments",
    "frames_to_segments",
    "manual_annotation",
    "manual_labels",
    "manual_neutral_frames",
    "manual_tier_status",
    "read_annotations",
    "segments_to_frames",
    "validate_segments",
    "write_annotation_csv",
    "write_eaf",
]

SEGMENT_COLUMNS = ("start_s", "end_s", "label")
AUTO_TIER = "auto_emotion"  # the tier of lsfcorpus's automatic labels in the ELAN files it writes



def empty_segments() -> pd.DataFrame:
    """An empty segments DataFrame with the right columns and dtypes."""
    return pd.DataFrame({
        "start_s": pd.Series([], dtype=np.float64),
        "end_s": pd.Series([], dtype=np.float64),
        "label": pd.Series([], dtype=object),
    })


def _make_segments(start: np.ndarray, end: np.ndarray, labels: Sequence[str]) -> pd.DataFrame:
    df = pd.DataFrame({
        "start_s": np.asarray(start, dtype=np.float64),
        "end_s": np.asarray(end, dtype=np.float64),
        "label": pd.Series([str(x) for x in labels], dtype=object),
    })
    return df.sort_values(["start_s", "end_s"], kind="stable").reset_index(drop=True)


def _fmt(t: float) -> str:
    return f"{t:.3f} s"


def validate_segments(
    segments: pd.DataFrame,
    path: str | Path | None,
    tier: str | None = None,
    labels: Iterable[str] | None = None,
) -> pd.DataFrame:
    """Check segments and return them sorted, with canonical dtypes.

    Parameters
    ----------
    segments : DataFrame
        Columns ``start_s``, ``end_s`` (s) and ``label``.
    path, tier : for messages.
    labels : iterable of str, optional
        Allowed labels.

    Raises
    ------
    InputError
        Missing columns, non-finite or negative times, ``end_s <= start_s``, empty
        labels, labels outside ``labels``, overlapping annotations.
    """
    field = f"tier {tier!r}" if tier else "annotations"
    missing = [c for c in SEGMENT_COLUMNS if c not in segments.columns]
    if missing:
        raise InputError(path, field, f"missing columns {missing}",
                         "give start_s, end_s and label columns")
    try:
        start = pd.to_numeric(segments["start_s"], errors="raise").to_numpy(dtype=np.float64)
        end = pd.to_numeric(segments["end_s"], errors="raise").to_numpy(dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise InputError(path, field, f"non-numeric time ({exc})",
                         "write times in seconds") from None
    raw_labels = segments["label"].tolist()
    lab = ["" if (x is None or (isinstance(x, float) and np.isnan(x))) else str(x).strip()
           for x in raw_labels]

    def where(i: int) -> str:
        return f"annotation {lab[i]!r} at {_fmt(start[i])}–{_fmt(end[i])}"

    bad = np.nonzero(~(np.isfinite(start) & np.isfinite(end)))[0]
    if bad.size:
        raise InputError(path, field, f"{where(int(bad[0]))} has a missing or non-finite time",
                         "give every annotation a start and an end time")
    bad = np.nonzero(start < 0)[0]
    if bad.size:
        raise InputError(path, field, f"{where(int(bad[0]))} starts before 0 s",
                         "move the annotation to start at or after 0 s")
    bad = np.nonzero(end <= start)[0]
    if bad.size:
        raise InputError(path, field,
                         f"{where(int(bad[0]))} ends at or before its start",
                         "make every annotation end after it starts")
    bad = [i for i, x in enumerate(lab) if not x]
    if bad:
        raise InputError(path, field, f"{where(bad[0])} has no label",
                         "give every annotation a label, or delete it")
    if labels is not None:
        allowed = [str(x) for x in labels]
        aset = set(allowed)
        bad = [i for i, x in enumerate(lab) if x not in aset]
        if bad:
            unknown = sorted({lab[i] for i in bad})
            raise InputError(path, field,
                             f"{where(bad[0])}: unknown labels {unknown}",
                             f"use one of {allowed}")
    df = _make_segments(start, end, lab)
    s = df["start_s"].to_numpy()
    e = df["end_s"].to_numpy()
    over = np.nonzero(s[1:] < e[:-1])[0]
    if over.size:
        i = int(over[0])
        a, b = df.iloc[i], df.iloc[i + 1]
        raise InputError(
            path, field,
            f"annotations overlap: {a['label']!r} {_fmt(a['start_s'])}–{_fmt(a['end_s'])} and "
            f"{b['label']!r} {_fmt(b['start_s'])}–{_fmt(b['end_s'])}",
            "move the boundary so one annotation ends where the next starts")
    return df


def check_annotations(segments: pd.DataFrame, duration_s: float,
                      path: str | Path | None = None, *, tol_s: float = 1e-6,
                      rate: float | None = None) -> pd.DataFrame:
    """Flag annotations that run past the end of the take; clip those within a frame of it.

    ELAN ends the last annotation at the media's end (``n / fps``, rounded to its whole
    milliseconds), and tools that count frames from 1 put it one frame later. So with
    ``rate`` given, an end within one frame period (``1 / rate``) after ``duration_s`` is
    accepted and clipped to ``duration_s``; further out is still an error.

    Parameters
    ----------
    segments : DataFrame
        Segments (``start_s``, ``end_s``, ``label``), in s.
    duration_s : float
        Duration of the take in s (``n_frames / rate``).
    path : str or Path or None
        The annotation file, for the message.
    tol_s : float
        Tolerance in s.
    rate : float, optional
        Frame rate of the take, Hz: allows the one-frame grace described above.

    Returns
    -------
    DataFrame
        The segments, with ends in the grace interval clipped to ``duration_s`` (and a
        segment that would then be empty dropped).

    Raises
    ------
    InputError
        Listing every annotation whose end lies after ``duration_s + tol_s`` (plus one
        frame period with ``rate``).
    """
    duration_s = float(duration_s)
    grace = tol_s + (1.0 / float(rate) if rate else 0.0)
    end = segments["end_s"].to_numpy(dtype=np.float64)
    bad = np.nonzero(end > duration_s + grace)[0]
    if bad.size:
        items = [f"{segments['label'].iloc[i]!r} {_fmt(segments['start_s'].iloc[i])}–"
                 f"{_fmt(end[i])}" for i in bad[:10]]
        more = f" and {bad.size - 10} more" if bad.size > 10 else ""
        within = f" + one frame ({_fmt(1.0 / float(rate))})" if rate else ""
        raise InputError(path, "annotations",
                         f"{bad.size} annotation(s) run past the end of the take "
                         f"({_fmt(duration_s)}{within}): {', '.join(items)}{more}",
                         "trim them to the take's duration, or check the annotation file "
                         "belongs to this take")
    if not (end > duration_s).any():
        return segments
    out = segments.copy()
    out["end_s"] = np.minimum(end, duration_s)
    keep = out["end_s"].to_numpy() > out["start_s"].to_numpy(dtype=np.float64)
    return out[keep].reset_index(drop=True)


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------

def _read_eaf(path: Path, tier: str) -> pd.DataFrame:
    import pympi

    parse_xml_safely(path)  # refuses DTDs/entities; malformed XML -> InputError with line
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            eaf = pympi.Elan.Eaf(str(path))
    except InputError:
        raise
    except KeyError as exc:
        raise InputError(path, "EAF", f"not a readable ELAN file: attribute or element {exc} "
                         "missing", "open and save the file in ELAN, or re-export it") from None
    except Exception as exc:  # pympi raises IndexError, ValueError, bare Exception
        raise InputError(path, "EAF", f"not a readable ELAN file ({type(exc).__name__}: {exc})",
                         "open and save the file in ELAN, or re-export it") from None
    tiers = list(eaf.get_tier_names())
    if tier not in tiers:
        raise InputError(path, f"tier {tier!r}", f"no such tier (tiers present: {tiers})",
                         f"name the annotation tier {tier!r} or choose one of {tiers}")
    align, refs = eaf.tiers[tier][0], eaf.tiers[tier][1]
    rows = []
    if refs and not align:
        raise InputError(path, f"tier {tier!r}", "a reference tier without its own times",
                         "annotate on a time-aligned (top-level) tier")
    for aid, (ts1, ts2, value, _svg) in align.items():
        t1 = eaf.timeslots.get(ts1)
        t2 = eaf.timeslots.get(ts2)
        if t1 is None or t2 is None:
            raise InputError(path, f"tier {tier!r}",
                             f"annotation {aid} ({value!r}) has an unaligned time slot",
                             "align the annotation's boundaries in ELAN")
        try:
            rows.append((t1 / 1000.0, t2 / 1000.0, value))
        except (OverflowError, TypeError):  # a 400-digit TIME_VALUE is a valid int
            raise InputError(path, f"tier {tier!r}",
                             f"annotation {aid} ({value!r}) has a time slot beyond any take "
                             f"({cap(str(t1), 40)} / {cap(str(t2), 40)} ms)",
                             "fix the annotation's TIME_VALUE in ELAN (milliseconds)") from None
    if not rows:
        return empty_segments()
    start, end, values = zip(*rows, strict=True)
    return pd.DataFrame({"start_s": start, "end_s": end, "label": values})


def _read_csv(path: Path, tier: str) -> pd.DataFrame:
    try:
        df = pd.read_csv(path, dtype={"label": str, "tier": str}, keep_default_na=False)
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the annotation path") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as exc:
        raise InputError(path, None, f"not a readable CSV ({exc})",
                         "write a CSV with header start_s,end_s,label") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in SEGMENT_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(path, "columns", f"missing columns {missing} (has {list(df.columns)})",
                         "write a CSV with header start_s,end_s,label")
    if "tier" in df.columns:
        tiers = sorted(set(df["tier"]))
        if tier not in tiers:
            raise InputError(path, f"tier {tier!r}", f"no such tier (tiers present: {tiers})",
                             f"use tier {tier!r} in the tier column or choose one of {tiers}")
        df = df[df["tier"] == tier]
    return df[list(SEGMENT_COLUMNS)]  # empty times become NaN in validate_segments


def read_annotations(
    path: str | Path,
    tier: str = "emotion",
    labels: Iterable[str] | None = None,
) -> pd.DataFrame:
    """Read one tier of annotations from an ELAN ``.eaf`` or a ``.csv`` file.

    Parameters
    ----------
    path : str or Path
        ``.eaf`` (times in ms) or ``.csv`` with ``start_s,end_s,label`` (s) and an
        optional ``tier`` column.
    tier : str
        Tier to read.
    labels : iterable of str, optional
        Allowed labels; others raise.

    Returns
    -------
    DataFrame
        ``start_s`` float64, ``end_s`` float64 (s), ``label`` str, sorted.

    Raises
    ------
    InputError
        Unsafe or malformed XML, missing tier (tiers present listed), unknown
        labels (allowed listed), overlapping annotations, ``end <= start``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".eaf":
        df = _read_eaf(path, tier)
    elif suffix == ".csv":
        df = _read_csv(path, tier)
    else:
        raise InputError(path, None, f"unknown annotation file type {path.suffix!r}",
                         "give an ELAN .eaf or a .csv file")
    return validate_segments(df, path, tier, labels)


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------

def write_eaf(
    path: str | Path,
    tiers: Mapping[str, pd.DataFrame],
    media: str | None = None,
    vocabularies: Mapping[str, Sequence[str]] | None = None,
    *,
    date: str = EAF_DATE,
) -> None:
    """Write an ELAN 3.0 annotation file, one tier per entry of ``tiers``.

    Parameters
    ----------
    path : str or Path
        Target ``.eaf`` (written atomically).
    tiers : mapping str -> DataFrame
        Tier name -> segments (``start_s``, ``end_s``, ``label``, s); times are
        rounded to whole milliseconds.
    media : str, optional
        Media file to link (MEDIA_DESCRIPTOR), a path relative to the ``.eaf``'s folder or
        a URL; a relative URL is written too (:func:`lsfcorpus.io.eaf.media_descriptor`).
    vocabularies : mapping str -> list of str, optional
        Tier name -> allowed labels; each becomes a controlled vocabulary linked
        to the tier through its own linguistic type. Labels outside the
        vocabulary raise.
    date : str
        The document's DATE (default :data:`lsfcorpus.io.eaf.EAF_DATE`, never the clock).

    Raises
    ------
    InputError
        Invalid segments (see :func:`validate_segments`), or segments that
        collapse to zero length at millisecond resolution.
    """
    path = Path(path)
    vocabularies = dict(vocabularies or {})
    unknown = [t for t in vocabularies if t not in tiers]
    if unknown:
        raise InputError(path, "vocabularies", f"vocabularies for tiers {unknown} not written",
                         f"give vocabularies only for the tiers {list(tiers)}")
    eaf = new_document(date)
    if "default" not in tiers:
        eaf.remove_tier("default")
    if vocabularies:
        eaf.add_language(*UND_LANG)
    n_annotations = 0
    for name, segs in tiers.items():
        allowed = vocabularies.get(name)
        df = validate_segments(segs, path, name, allowed)
        start, end = segments_ms(df, path, name, "drop or lengthen the annotation")
        ling = "default-lt"
        if allowed is not None:
            ling = add_vocabulary(eaf, f"{name}-cv", allowed, f"labels of tier {name}",
                                  ling=None if name != "default" else "default-cv-lt")
        if name not in eaf.tiers:
            eaf.add_tier(name, ling=ling)
        else:
            eaf.tiers[name][2]["LINGUISTIC_TYPE_REF"] = ling
        for s, e, lab in zip(start.tolist(), end.tolist(), df["label"].tolist(), strict=True):
            eaf.add_annotation(name, int(s), int(e), str(lab))
            n_annotations += 1
    if all(t[2].get("LINGUISTIC_TYPE_REF") != "default-lt" for t in eaf.tiers.values()):
        del eaf.linguistic_types["default-lt"]
    eaf.properties = [("lastUsedAnnotation", n_annotations)]
    if media is not None:
        eaf.media_descriptors.append(media_descriptor(str(media), path, base=path.parent))
    save_eaf(path, eaf)


def write_annotation_csv(path: str | Path, segments: pd.DataFrame) -> None:
    """Write segments as a ``start_s,end_s,label`` CSV (s), atomically."""
    df = validate_segments(segments, path)
    atomic_write_text(path, df.to_csv(index=False, float_format="%.17g"))


# --------------------------------------------------------------------------------------
# Frames <-> segments
# --------------------------------------------------------------------------------------

def segments_to_frames(segments: pd.DataFrame, n_frames: int, rate: float) -> np.ndarray:
    """Label of every frame: frame i (time ``t = i / rate``) lies in a segment when
    ``start_s <= t < end_s``.

    Parameters
    ----------
    segments : DataFrame
        Sorted, non-overlapping segments (``start_s``, ``end_s`` in s, ``label``).
    n_frames : int
    rate : float
        Frame rate in Hz.

    Returns
    -------
    ndarray of object, shape (n_frames,)
        Label per frame, None where no segment covers the frame.

    Examples
    --------
    >>> seg = pd.DataFrame({"start_s": [0.1], "end_s": [0.3], "label": ["joy"]})
    >>> segments_to_frames(seg, 4, 10.0).tolist()
    [None, 'joy', 'joy', None]
    """
    t = np.arange(int(n_frames)) / float(rate)
    out = np.full(t.shape, None, dtype=object)
    if len(segments) == 0 or t.size == 0:
        return out
    order = np.argsort(segments["start_s"].to_numpy(dtype=np.float64), kind="stable")
    start = segments["start_s"].to_numpy(dtype=np.float64)[order]
    end = segments["end_s"].to_numpy(dtype=np.float64)[order]
    labels = np.asarray(segments["label"].to_numpy(dtype=object)[order], dtype=object)
    k = np.searchsorted(start, t, side="right") - 1
    ok = k >= 0
    ok[ok] = t[ok] < end[k[ok]]
    out[ok] = labels[k[ok]]
    return out


def frames_to_segments(labels: Sequence[object] | np.ndarray, rate: float) -> pd.DataFrame:
    """Run-length encode per-frame labels into segments.

    Parameters
    ----------
    labels : sequence, shape (n_frames,)
        Label per frame; None (or NaN) where unlabelled.
    rate : float
        Frame rate in Hz.

    Returns
    -------
    DataFrame
        One row per run of equal non-None labels: ``start_s`` = first frame's
        time, ``end_s`` = last frame's time + 1/rate (computed as
        ``(last + 1) / rate`` so it equals the next frame's time exactly).

    Examples
    --------
    >>> frames_to_segments([None, "a", "a", "b"], 10.0)
       start_s  end_s label
    0      0.1    0.3     a
    1      0.3    0.4     b
    """
    lab = np.asarray(list(labels) if not isinstance(labels, np.ndarray) else labels,
                     dtype=object)
    if lab.ndim != 1:
        raise ValueError(f"labels must be 1-D (n_frames,), got {lab.shape}")
    if lab.size == 0:
        return empty_segments()
    starts, ends, values = label_runs(lab)  # ends exclusive
    rate = float(rate)
    return pd.DataFrame({
        "start_s": starts / rate,
        "end_s": ends / rate,
        "label": pd.Series([str(x) for x in values], dtype=object),
    })


# --------------------------------------------------------------------------------------
# Reading back: was the manual tier corrected?
# --------------------------------------------------------------------------------------

def _read_tier(path: Path, tier: str) -> pd.DataFrame | None:
    """A tier's segments, or None when the file has no such tier."""
    try:
        return read_annotations(path, tier=tier)
    except InputError as exc:
        if exc.field == f"tier {tier!r}" and exc.problem.startswith("no such tier"):
            return None
        raise


def manual_tier_status(
    path: str | Path,
    manual_tier: str = "emotion",
    auto_tier: str = AUTO_TIER,
    tol_s: float = 0.0005,
) -> Literal["absent", "prefilled", "manual"]:
    """Whether an ELAN file's manual tier holds a human annotation.

    The file is parsed only through :func:`lsfcorpus.io.annotations.read_annotations`.

    Parameters
    ----------
    path : str or Path
        An ``.eaf`` file (e.g. one written by :func:`write_take_eaf`, corrected or not).
    manual_tier, auto_tier : str
        Names of the manual tier and of the automatic-label tier.
    tol_s : float
        Boundaries closer than this (s) count as equal (ELAN stores whole ms).

    Returns
    -------
    {"absent", "prefilled", "manual"}
        ``absent``: no manual tier, or an empty one. ``prefilled``: the manual tier is
        identical (same labels, boundaries within ``tol_s``) to ``auto_tier``, i.e. the
        automatic pre-fill put back uncorrected (or a correction that changed nothing).
        ``manual``: anything else.

    Raises
    ------
    InputError
        Unsafe, malformed or invalid annotation files (see ``read_annotations``).
    """
    path = Path(path)
    manual = _read_tier(path, manual_tier)
    if manual is None or not len(manual):
        return "absent"
    auto = _read_tier(path, auto_tier)
    if auto is None or len(auto) != len(manual):
        return "manual"
    same = (manual["label"].tolist() == auto["label"].tolist()
            and np.allclose(manual[["start_s", "end_s"]].to_numpy(),
                            auto[["start_s", "end_s"]].to_numpy(), rtol=0.0, atol=tol_s))
    return "prefilled" if same else "manual"


def manual_annotation(
    path: str | None, tier: str, warn: Callable[[str], None] | None = None
) -> str | None:
    """The annotation file to use as manual labels, or None.

    An ELAN file lsfcorpus wrote and pre-filled from its own automatic labels, put back in
    the captures folder without correction, is not a manual annotation: it is ignored (with
    a message to ``warn``, default :func:`warnings.warn`) instead of being scored as truth.
    """
    if path and str(path).endswith(".eaf") and manual_tier_status(path, manual_tier=tier) == \
            "prefilled":
        message = (f"warning: {path} holds uncorrected automatic labels on tier '{tier}'; "
                   "ignored as manual annotation (correct it in ELAN first)")
        if warn is None:
            warnings.warn(message, stacklevel=2)
        else:
            warn(message)
        return None
    return path


def manual_labels(
    path: str | None,
    tier: str,
    n_frames: int,
    rate: float,
    labels: Sequence[str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> np.ndarray:
    """Manual label of every frame, shape (n_frames,) object, None where unannotated.

    The annotation is checked: tier present, labels in ``labels`` (when given), no overlap,
    nothing past the end of the take (``n_frames / rate`` s) by more than one frame (such an
    end, where ELAN puts the media's end, is clipped to the take). A pre-filled, uncorrected
    lsfcorpus ELAN file counts as no annotation (:func:`manual_annotation`).
    """
    path = manual_annotation(path, tier, warn)
    if not path:
        return np.full(n_frames, None, dtype=object)
    seg = read_annotations(path, tier=tier, labels=labels)
    seg = check_annotations(seg, n_frames / rate, path, rate=rate)
    return segments_to_frames(seg, n_frames, rate)


def manual_neutral_frames(
    path: str | None,
    tier: str,
    n_frames: int,
    rate: float,
    labels: Sequence[str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> np.ndarray | None:
    """The frames of a take manually labelled ``neutral`` (bool, shape (n_frames,)), or None
    when it has no manual label (no file, an empty tier, or a pre-filled, uncorrected
    lsfcorpus ELAN file): the one reading of neutral frames, for the neutral pose and for
    the quality gates' rest-pose numbers."""
    frames = manual_labels(path, tier, n_frames, rate, labels=labels, warn=warn)
    if all(lab is None for lab in frames):
        return None
    return np.array([lab == "neutral" for lab in frames], dtype=bool)
