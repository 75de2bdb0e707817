"""Discover actors and takes in a captures folder: ``<captures>/<actor>/<TYPE>_<emotion>.<ext>``.

Marker files are ``.c3d``, ``.trc`` or a ``.csv`` whose header starts with ``time_s``.
A take's manual annotation sits beside it with the same stem: ``<stem>.eaf``, else
``<stem>.labels.csv``, else (for non-CSV takes) ``<stem>.csv`` with ``start_s,end_s,label``.
TYPE is ``IE`` (isolated expressions) or ``SE`` (expression sequence); any other stem is an
"other" take, synthesised but not used for training or evaluation.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from lsfcorpus.errors import InputError

MARKER_SUFFIXES = (".c3d", ".trc", ".csv")
TAKE_TYPES = ("IE", "SE")
_TAKE_RE = re.compile(r"^(IE|SE)_(.+)$")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class Take:
    """One capture file: where it is, what kind of take it is, and its annotation if any."""

    actor: str
    take: str
    path: Path
    take_type: str  # "IE", "SE" or "other"
    emotion: str | None
    annotation: Path | None


def _csv_header(path: Path) -> list[str]:
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.strip() and not line.startswith("#"):
                return [c.strip().lower() for c in line.split(",")]
    return []


def _is_marker_csv(path: Path) -> bool:
    return (_csv_header(path) or [""])[0] == "time_s"


def _annotation_for(marker: Path) -> Path | None:
    stem = marker.with_suffix("")
    for cand in (stem.with_suffix(".eaf"), Path(f"{stem}.labels.csv")):
        if cand.is_file():
            return cand
    csv = stem.with_suffix(".csv")
    if marker.suffix.lower() != ".csv" and csv.is_file() and not _is_marker_csv(csv):
        return csv
    return None


def discover_takes(captures: str | Path, emotions: list[str] | tuple[str, ...]) -> list[Take]:
    """List every take under ``captures``, sorted by actor then take.

    Raises
    ------
    InputError
        If the folder does not exist, holds no actor folder with a marker file, or an actor
        has two marker files with the same stem (``IE_joy.c3d`` and ``IE_joy.trc``).
    """
    root = Path(captures)
    if not root.is_dir():
        raise InputError(
            root,
            "captures",
            "folder not found",
            "set 'captures' in the config to a folder holding one sub-folder per actor",
        )
    takes: list[Take] = []
    for actor_dir in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        seen: dict[str, Path] = {}
        for path in sorted(actor_dir.iterdir()):
            suffix = path.suffix.lower()
            if not path.is_file() or suffix not in MARKER_SUFFIXES or path.name.startswith("."):
                continue
            if suffix == ".csv" and not _is_marker_csv(path):
                continue  # an annotation, marker map or other table
            stem = path.stem
            if stem in seen:
                raise InputError(
                    path,
                    "take",
                    f"two marker files share the stem '{stem}' ({seen[stem].name} and {path.name})",
                    "keep one of them",
                )
            if not _NAME_RE.match(stem) or not _NAME_RE.match(actor_dir.name):
                raise InputError(
                    path,
                    "file name",
                    "actor and take names may hold only letters, digits, '_', '.', '-'",
                    "rename the file or folder",
                )
            seen[stem] = path
            m = _TAKE_RE.match(stem)
            if m and m.group(2) in emotions:
                take_type, emotion = m.group(1), m.group(2)
            else:
                take_type, emotion = "other", None
            takes.append(
                Take(actor_dir.name, stem, path, take_type, emotion, _annotation_for(path))
            )
    if not takes:
        raise InputError(
            root,
            "captures",
            "no actor folder with a .c3d, .trc or marker .csv file",
            "lay captures out as <captures>/<actor>/<IE|SE>_<emotion>.c3d",
        )
    return takes
