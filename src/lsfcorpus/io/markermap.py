"""Marker maps: which capture marker sits on which avatar vertex, and its role.

File format: CSV with header ``marker,vertex,role``; ``vertex`` is a 0-based
index into the rig's vertices (the OBJ's own ``v`` order); ``role`` is ``face``
(drives the blendshape solve) or ``head`` (rigid, used to cancel head motion).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_write_text

__all__ = ["ROLES", "MarkerMap", "check_marker_map", "read_marker_map", "write_marker_map"]

#: Allowed marker roles.
ROLES = ("face", "head")


@dataclass(frozen=True, eq=False)
class MarkerMap:
    """Marker-to-vertex map.

    Attributes
    ----------
    markers : tuple of str, length n
        Marker labels as in the capture.
    vertices : ndarray of int64, shape (n,)
        0-based rig vertex index of each marker (read-only).
    roles : tuple of str, length n
        ``"face"`` or ``"head"`` per marker.
    path : str or None
        The file it was read from, for error messages.

    Examples
    --------
    >>> mm = MarkerMap(("a", "h"), [10, 20], ("face", "head"))
    >>> mm.face().markers, mm.head().vertices.tolist()
    (('a',), [20])
    >>> mm.indices_in(["h", "x", "a"]).tolist()
    [2, 0]
    """

    markers: tuple[str, ...]
    vertices: np.ndarray
    roles: tuple[str, ...]
    path: str | None = None

    def __post_init__(self) -> None:
        markers = tuple(str(m) for m in self.markers)
        roles = tuple(str(r) for r in self.roles)
        vertices = np.asarray(self.vertices)
        if vertices.ndim != 1 or len(vertices) != len(markers) or len(roles) != len(markers):
            raise InputError(self.path, "marker map",
                             f"{len(markers)} markers, {vertices.shape} vertices and "
                             f"{len(roles)} roles",
                             "give every marker exactly one vertex and one role")
        if vertices.size and not np.issubdtype(vertices.dtype, np.integer):
            as_int = vertices.astype(np.int64)
            if not np.array_equal(as_int, vertices):
                raise InputError(self.path, "vertex", "vertex indices must be integers",
                                 "write 0-based integer vertex indices")
            vertices = as_int
        view = vertices.astype(np.int64).view()
        view.flags.writeable = False
        object.__setattr__(self, "markers", markers)
        object.__setattr__(self, "roles", roles)
        object.__setattr__(self, "vertices", view)
        object.__setattr__(self, "path", None if self.path is None else str(self.path))

    def __len__(self) -> int:
        return len(self.markers)

    def _subset(self, role: str) -> MarkerMap:
        keep = np.array([r == role for r in self.roles], dtype=bool)
        idx = np.nonzero(keep)[0]
        return MarkerMap(tuple(self.markers[i] for i in idx), self.vertices[idx],
                         tuple(self.roles[i] for i in idx), self.path)

    def face(self) -> MarkerMap:
        """The markers whose role is ``face``."""
        return self._subset("face")

    def head(self) -> MarkerMap:
        """The markers whose role is ``head``."""
        return self._subset("head")

    def indices_in(self, labels: Sequence[str]) -> np.ndarray:
        """Column of each map marker in a capture's ``labels``, shape (n,) int64.

        Raises
        ------
        InputError
            Listing every map marker absent from ``labels``.
        """
        index = {str(lab): i for i, lab in enumerate(labels)}
        missing = [m for m in self.markers if m not in index]
        if missing:
            raise InputError(self.path, "marker",
                             f"markers {missing} are not in the capture (it has "
                             f"{list(labels)[:40]})",
                             "rename them in the marker map to the capture's labels, "
                             "or remove them")
        return np.array([index[m] for m in self.markers], dtype=np.int64)


def _check_structure(mm: MarkerMap, path: str | Path | None) -> None:
    seen: set[str] = set()
    dupes = sorted({m for m in mm.markers if m in seen or seen.add(m)})
    if dupes:
        raise InputError(path, "marker", f"duplicate markers {dupes}",
                         "list every marker once")
    bad = sorted({r for r in mm.roles if r not in ROLES})
    if bad:
        rows = [m for m, r in zip(mm.markers, mm.roles, strict=True) if r not in ROLES]
        raise InputError(path, "role", f"unknown roles {bad} (markers {rows[:10]})",
                         f"use one of {list(ROLES)}")
    if "face" not in mm.roles:
        raise InputError(path, "role", "no marker has role 'face'",
                         "mark the markers that follow facial expression as 'face'")


def check_marker_map(
    mm: MarkerMap,
    labels: Iterable[str],
    n_vertices: int,
    path: str | Path | None = None,
) -> None:
    """Check a marker map against a capture's labels and a rig's vertex count.

    Parameters
    ----------
    mm : MarkerMap
    labels : iterable of str
        The capture's marker labels.
    n_vertices : int
        Number of rig vertices.
    path : str or Path or None
        The marker map file, for messages (defaults to ``mm.path``).

    Raises
    ------
    InputError
        Duplicate markers, unknown roles, no face markers, markers absent from
        the capture (all listed), vertices outside ``[0, n_vertices)``.
    """
    path = mm.path if path is None else path
    _check_structure(mm, path)
    labels = [str(lab) for lab in labels]
    have = set(labels)
    missing = [m for m in mm.markers if m not in have]
    if missing:
        raise InputError(path, "marker",
                         f"markers {missing} are not in the capture (it has {labels[:40]})",
                         "rename them in the marker map to the capture's labels, or remove them")
    out = (mm.vertices < 0) | (mm.vertices >= int(n_vertices))
    if out.any():
        bad = [f"{m}->{v}" for m, v, o in zip(mm.markers, mm.vertices.tolist(), out, strict=True)
               if o]
        raise InputError(path, "vertex",
                         f"vertices outside [0, {int(n_vertices)}): {bad}",
                         "use 0-based vertex indices of the rig's neutral OBJ")


#: Largest vertex index a marker map may hold (no rig mesh has 2^31 vertices).
_MAX_VERTEX = 2**31 - 1


def read_marker_map(path: str | Path) -> MarkerMap:
    """Read a ``marker,vertex,role`` CSV.

    Raises
    ------
    InputError
        Unreadable file, missing columns, empty cells, non-integer vertices,
        duplicate markers, unknown roles, or no face markers.
    """
    path = Path(path)
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except FileNotFoundError:
        raise InputError(path, None, "no such file", "check the marker map path") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as exc:
        raise InputError(path, None, f"not a readable CSV ({exc})",
                         "write a CSV with header marker,vertex,role") from None
    df.columns = [str(c).strip().lower() for c in df.columns]
    missing = [c for c in ("marker", "vertex", "role") if c not in df.columns]
    if missing:
        raise InputError(path, "columns", f"missing columns {missing} (has {list(df.columns)})",
                         "write a CSV with header marker,vertex,role")
    df = df.apply(lambda s: s.str.strip())
    for col in ("marker", "vertex", "role"):
        empty = np.nonzero((df[col] == "").to_numpy())[0]
        if empty.size:
            raise InputError(path, col, f"empty value on line {int(empty[0]) + 2}",
                             f"fill the {col} column on every line")
    # As float64: a huge or infinite value stays what it is (a cast would wrap to INT64_MIN).
    vert = pd.to_numeric(df["vertex"], errors="coerce").astype(np.float64).to_numpy()
    with np.errstate(invalid="ignore"):
        huge = np.abs(vert) > _MAX_VERTEX  # inf included
        not_int = ~huge & (np.isnan(vert) | (vert != np.round(vert)))
    for bad, what in ((not_int, "is not an integer"),
                      (huge, "is not a valid vertex index (beyond 2^31 - 1)")):
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(path, "vertex", f"line {i + 2}: {df['vertex'].iloc[i]!r} {what}",
                             "write 0-based integer vertex indices of the rig's neutral OBJ")
    negative = np.flatnonzero(vert < 0)
    if negative.size:
        rows = [f"{df['marker'].iloc[i]}->{int(vert[i])}" for i in negative[:10]]
        raise InputError(path, "vertex", f"negative vertex indices: {rows}",
                         "write 0-based integer vertex indices of the rig's neutral OBJ")
    mm = MarkerMap(tuple(df["marker"]), vert.astype(np.int64),
                   tuple(df["role"].str.lower()), str(path))
    _check_structure(mm, path)
    return mm


def write_marker_map(path: str | Path, mm: MarkerMap) -> None:
    """Write ``mm`` as a ``marker,vertex,role`` CSV, atomically."""
    df = pd.DataFrame({"marker": list(mm.markers), "vertex": mm.vertices,
                       "role": list(mm.roles)})
    atomic_write_text(path, df.to_csv(index=False))
