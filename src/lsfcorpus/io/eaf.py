"""ELAN 3.0 document pieces every lsfcorpus EAF writer uses: one home for each.

Both writers (:func:`lsfcorpus.io.annotations.write_eaf`, a user's tiers, and
:func:`lsfcorpus.corpus.elan.write_take_eaf`, a take's review file) start from
:func:`new_document`, convert times with :func:`to_ms` / :func:`segments_ms`, describe media
with :func:`media_descriptor` / :func:`linked_file`, add vocabularies with
:func:`add_vocabulary` and save with :func:`save_eaf`.

Date policy: the document ``DATE`` is never the clock (pympi's default) but a fixed stamp,
:data:`EAF_DATE` unless the writer is given another (the demo writes its recording date), so
the same input in the same place gives the same bytes.
"""

from __future__ import annotations

import mimetypes
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path

if TYPE_CHECKING:
    import pympi

__all__ = [
    "EAF_DATE",
    "EAF_VERSION",
    "EAF_XSD",
    "UND_LANG",
    "add_vocabulary",
    "linked_file",
    "media_descriptor",
    "new_document",
    "save_eaf",
    "segments_ms",
    "to_ms",
]

#: Document date written by default in every EAF (pympi would write the current time).
EAF_DATE = "1970-01-01T00:00:00+00:00"
EAF_VERSION = "3.0"
EAF_XSD = "http://www.mpi.nl/tools/elan/EAFv3.0.xsd"
#: The "undetermined" language the controlled vocabularies are described in.
UND_LANG = ("und", "http://cdb.iso.org/lg/CDB-00130975-001", "undetermined (und)")


def new_document(date: str = EAF_DATE) -> pympi.Elan.Eaf:
    """An empty ELAN 3.0 document by lsfcorpus dated ``date``, times in milliseconds.

    It holds pympi's ``default`` tier and ``default-lt`` type, which a writer removes or uses.
    """
    import pympi

    eaf = pympi.Elan.Eaf(author="lsfcorpus")
    eaf.adocument = {
        "AUTHOR": "lsfcorpus", "DATE": date, "VERSION": EAF_VERSION,
        "FORMAT": EAF_VERSION, "xmlns:xsi": "http://www.w3.org/2001/XMLSchema-instance",
        "xsi:noNamespaceSchemaLocation": EAF_XSD}
    eaf.header = {"MEDIA_FILE": "", "TIME_UNITS": "milliseconds"}
    return eaf


def save_eaf(path: Path, eaf: pympi.Elan.Eaf) -> None:
    """Write ``eaf`` to ``path`` atomically (nothing half-written on failure)."""
    import pympi

    with atomic_path(path) as tmp:
        pympi.Elan.to_eaf(str(tmp), eaf)


def to_ms(seconds: Any) -> np.ndarray:
    """Times in s to ELAN's whole milliseconds (int64, rounded half to even)."""
    return np.rint(np.asarray(seconds, dtype=np.float64) * 1000.0).astype(np.int64)


def segments_ms(segments: pd.DataFrame, path: Path, tier: str, fix: str,
                time_format: str = "") -> tuple[np.ndarray, np.ndarray]:
    """``(start, end)`` of checked segments in ms; InputError naming the first that collapses.

    ``time_format`` is the format spec of the start time (s) in the message, ``fix`` the
    message's fix.
    """
    start, end = to_ms(segments["start_s"]), to_ms(segments["end_s"])
    bad = np.flatnonzero(end <= start)
    if bad.size:
        i = int(bad[0])
        raise InputError(path, f"tier {tier!r}",
                         f"annotation {segments['label'].iloc[i]!r} at "
                         f"{segments['start_s'].iloc[i]:{time_format}} s is shorter than 1 ms",
                         fix)
    return start, end


def media_descriptor(media: str | Path, eaf_path: Path, absolute: bool = True,
                     base: Path | None = None) -> dict[str, str | None]:
    """MEDIA_DESCRIPTOR attributes of ``media`` linked from ``eaf_path``.

    A relative ``media`` path is read from ``base`` (default: the working directory).
    ``MEDIA_URL`` is the absolute ``file://`` URI (ELAN's habit), or with ``absolute=False``
    the path relative to the ``.eaf`` as ``RELATIVE_MEDIA_URL`` is; a URL (``…://…``,
    ``file:…``) is written as given, without a relative URL. ``MIME_TYPE`` is the file's
    audio or video type, otherwise ``application/octet-stream`` (e.g. a ``.c3d``, which
    ELAN cannot play).
    """
    text = str(media)
    mime = mimetypes.guess_type(text)[0] or ""
    if not mime.startswith(("video/", "audio/")):  # e.g. .c3d, which mimetypes calls chem3d
        mime = "application/octet-stream"
    if "://" in text or text.startswith("file:"):
        return {"MEDIA_URL": text, "RELATIVE_MEDIA_URL": None, "MIME_TYPE": mime}
    target = Path(media)
    if base is not None and not target.is_absolute():
        target = base / target
    target = Path(os.path.abspath(target))
    rel = Path(os.path.relpath(target, os.path.abspath(eaf_path.parent))).as_posix()
    rel = rel if rel.startswith("../") else f"./{rel}"
    return {"MEDIA_URL": target.as_uri() if absolute else rel,
            "RELATIVE_MEDIA_URL": rel, "MIME_TYPE": mime}


def linked_file(media: str | Path, eaf_path: Path, absolute: bool,
                associated_with: str | None) -> dict[str, str | None]:
    """LINKED_FILE_DESCRIPTOR attributes of a secondary file (EAF 3.0: LINK_URL and
    MIME_TYPE required; RELATIVE_LINK_URL, ASSOCIATED_WITH, the media URL, optional)."""
    md = media_descriptor(media, eaf_path, absolute)
    return {"LINK_URL": md["MEDIA_URL"], "RELATIVE_LINK_URL": md["RELATIVE_MEDIA_URL"],
            "MIME_TYPE": md["MIME_TYPE"], "ASSOCIATED_WITH": associated_with}


def add_vocabulary(eaf: pympi.Elan.Eaf, cv_id: str, values: Sequence[str], description: str,
                   ling: str | None = None) -> str:
    """Add a controlled vocabulary and the linguistic type using it; return the type id.

    The type is ``ling``, by default ``cv_id`` with ``-cv`` replaced by ``-lt``; the
    vocabulary is described in :data:`UND_LANG`, which the document must hold.
    """
    eaf.add_controlled_vocabulary(cv_id)
    eaf.add_cv_description(cv_id, UND_LANG[0], description)
    for k, value in enumerate(dict.fromkeys(str(v) for v in values)):
        eaf.add_cv_entry(cv_id, f"{cv_id}-{k}", [(value, UND_LANG[0], None)])
    ling = ling or cv_id.removesuffix("-cv") + "-lt"
    eaf.add_linguistic_type(ling, param_dict={
        "LINGUISTIC_TYPE_ID": ling, "TIME_ALIGNABLE": "true", "GRAPHIC_REFERENCES": "false",
        "CONTROLLED_VOCABULARY_REF": cv_id})
    return ling
