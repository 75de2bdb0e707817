"""Blendshape rigs from folders of OBJ files.

The OBJ reader keeps the file's own ``v`` order and count: blendshape deltas and
marker-to-vertex maps index those vertices. (Loaders that honour texture
coordinates split vertices at UV seams and break both.)
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import atomic_path, atomic_write_text

__all__ = ["RIG_UNITS", "Rig", "default_cache_dir", "load_rig", "read_obj", "write_obj"]

#: Rig length units and their factor to millimetres.
RIG_UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

_CACHE_VERSION = "rig-cache-1"
_SLASH = re.compile(rb"/[^ \t\r\n]*")


@dataclass(frozen=True, eq=False)
class Rig:
    """A blendshape rig in millimetres.

    Attributes
    ----------
    neutral : ndarray, shape (n_vertices, 3)
        Neutral mesh vertices, mm (read-only).
    deltas : ndarray, shape (n_shapes, n_vertices, 3)
        Blendshape deltas, shape − neutral, mm (read-only).
    shape_names : tuple of str, length n_shapes
        Blendshape names (file stems), sorted.
    faces : ndarray of int64, shape (n_faces, 3)
        Triangles (polygons fan-triangulated), 0-based vertex indices.
    units : str
        The source files' units (``"mm"``, ``"cm"`` or ``"m"``).
    path : str
        The rig folder.
    """

    neutral: np.ndarray
    deltas: np.ndarray
    shape_names: tuple[str, ...]
    faces: np.ndarray
    units: str
    path: str

    def __post_init__(self) -> None:
        neutral = np.asarray(self.neutral, dtype=np.float64)
        deltas = np.asarray(self.deltas, dtype=np.float64)
        faces = np.asarray(self.faces, dtype=np.int64)
        names = tuple(str(n) for n in self.shape_names)
        if neutral.ndim != 2 or neutral.shape[1] != 3:
            raise InputError(self.path, "neutral",
                             f"neutral must be (n_vertices, 3), got {neutral.shape}",
                             "give one x, y, z row per vertex")
        if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
            raise InputError(self.path, "deltas",
                             f"deltas must be (n_shapes, {neutral.shape[0]}, 3), "
                             f"got {deltas.shape}",
                             "give every blendshape the neutral's vertex count")
        if len(names) != deltas.shape[0]:
            raise InputError(self.path, "shape_names",
                             f"{len(names)} names for {deltas.shape[0]} shapes",
                             "give one name per blendshape")
        if faces.ndim != 2 or (faces.size and faces.shape[1] != 3):
            raise InputError(self.path, "faces", f"faces must be (n_faces, 3), got {faces.shape}",
                             "triangulate the mesh")
        for name, arr in (("neutral", neutral), ("deltas", deltas), ("faces", faces)):
            view = arr.view()
            view.flags.writeable = False
            object.__setattr__(self, name, view)
        object.__setattr__(self, "shape_names", names)
        object.__setattr__(self, "path", str(self.path))

    @property
    def n_vertices(self) -> int:
        """Number of vertices."""
        return int(self.neutral.shape[0])

    @property
    def n_shapes(self) -> int:
        """Number of blendshapes."""
        return int(self.deltas.shape[0])


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None


def _parse_vertices(vlines: list[bytes], path: Path) -> np.ndarray:
    """The first three numbers of every ``v`` line, in file order -> (n, 3) float64."""
    if not vlines:
        raise InputError(path, "v", "no vertices ('v' lines)",
                         "give a Wavefront OBJ mesh with 'v x y z' lines")
    try:
        vertices = np.loadtxt(vlines, usecols=(1, 2, 3), comments=None, encoding="latin-1",
                              dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(path, "v", f"bad 'v' line, 'v x y z' expected ({exc})",
                         "write three numbers on every 'v' line") from None
    if not np.isfinite(vertices).all():
        raise InputError(path, "v", "non-finite vertex coordinates",
                         "export the mesh with finite coordinates")
    return vertices


def _parse_faces(lines: list[bytes], is_v: np.ndarray, is_f: np.ndarray, path: Path,
                 n_v: int) -> np.ndarray:
    """Fan-triangulated 0-based faces of the ``f`` lines -> (n_faces, 3) int64."""
    if not is_f.any():
        return np.zeros((0, 3), dtype=np.int64)
    seen = np.cumsum(is_v)[is_f]  # vertices defined before each face line
    f_lines = [lines[i] for i in np.nonzero(is_f)[0]]
    text = _SLASH.sub(b"", b"\n".join(f_lines))  # keep the v of v/vt/vn
    toks = [ln.split()[1:] for ln in text.split(b"\n")]
    counts = np.fromiter(map(len, toks), dtype=np.int64, count=len(toks))
    line_of = np.nonzero(is_f)[0] + 1
    bad = np.nonzero(counts < 3)[0]
    if bad.size:
        raise InputError(path, f"line {int(line_of[bad[0]])}", "a face needs at least 3 vertices",
                         "remove degenerate 'f' lines")
    try:
        idx = np.array([t for tt in toks for t in tt], dtype=np.int64)
    except ValueError:
        raise InputError(path, "f", "non-integer vertex index in an 'f' line",
                         "write faces as 'f v', 'f v/vt', 'f v//vn' or 'f v/vt/vn'") from None
    poly = np.repeat(np.arange(len(toks)), counts)
    if (idx == 0).any():
        raise InputError(path, "f", "vertex index 0 (OBJ indices start at 1)",
                         "use 1-based (or negative relative) indices")
    idx = np.where(idx > 0, idx - 1, seen[poly] + idx)
    out = (idx < 0) | (idx >= n_v)
    if out.any():
        k = int(np.nonzero(out)[0][0])
        raise InputError(path, f"line {int(line_of[poly[k]])}",
                         f"face references a vertex outside 1..{n_v}", "fix the face indices")
    # Fan triangulation: polygon (p0, p1, ..., pk) -> (p0, pi, pi+1), i = 1..k-1.
    starts = np.cumsum(counts) - counts
    n_tri = counts - 2
    tri_poly = np.repeat(np.arange(len(toks)), n_tri)
    local = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    base = starts[tri_poly]
    return np.stack([idx[base], idx[base + local], idx[base + local + 1]], axis=1)


def _parse_obj(path: Path, want_faces: bool) -> tuple[np.ndarray, np.ndarray]:
    lines = _read_bytes(path).split(b"\n")
    heads = [ln[:2] for ln in lines]
    is_v = np.fromiter((h in (b"v ", b"v\t") for h in heads), dtype=bool, count=len(lines))
    vertices = _parse_vertices([lines[i] for i in np.nonzero(is_v)[0]], path)
    if not want_faces:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    is_f = np.fromiter((h in (b"f ", b"f\t") for h in heads), dtype=bool, count=len(lines))
    return vertices, _parse_faces(lines, is_v, is_f, path, vertices.shape[0])


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a Wavefront OBJ mesh, keeping the file's own vertex order and count.

    Parameters
    ----------
    path : str or Path
        The ``.obj`` file.

    Returns
    -------
    vertices : ndarray, shape (n_vertices, 3), float64
        The ``v`` lines in file order, in the file's units (extra columns such as
        ``w`` or vertex colours are ignored).
    faces : ndarray, shape (n_faces, 3), int64
        0-based triangles from the ``f`` lines (``v``, ``v/vt``, ``v//vn``,
        ``v/vt/vn``; negative indices are relative), polygons fan-triangulated.

    Raises
    ------
    InputError
        No vertices, non-numeric coordinates, or faces with bad indices.
    """
    return _parse_obj(Path(path), want_faces=True)


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write ``vertices`` (n, 3) and 0-based triangle ``faces`` (k, 3) as an OBJ, atomically."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (n, 3), got {v.shape}")
    if f.size and (f.ndim != 2 or f.shape[1] < 3):
        raise ValueError(f"faces must be (k, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
    # One %-format over a repeated row template: the same text as formatting each number,
    # 5x faster than np.char.mod (measured; the demo writes 46 OBJ files per generation).
    text = "# written by lsfcorpus\n" + ("v %.9g %.9g %.9g\n" * len(v)) % tuple(v.ravel().tolist())
    if f.size:
        row = "f" + " %d" * f.shape[1] + "\n"
        text += (row * len(f)) % tuple((f + 1).ravel().tolist())
    atomic_write_text(path, text)


def default_cache_dir() -> Path:
    """The user's cache of parsed rigs and thin-shell Gram matrices: ``$LSFCORPUS_CACHE``,
    else ``$XDG_CACHE_HOME/lsfcorpus``, else ``~/.cache/lsfcorpus``.

    It lives outside every study's results/ (which holds only the workflow's declared
    outputs). Entries are keyed by content and written atomically, so studies and jobs
    running side by side share it safely, and deleting it only costs time.
    """
    if os.environ.get("LSFCORPUS_CACHE"):
        return Path(os.environ["LSFCORPUS_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lsfcorpus"


def _cache_key(files: list[Path], units: str, neutral: str) -> str:
    h = hashlib.sha256()
    h.update(f"{_CACHE_VERSION}|{units}|{neutral}".encode())
    for p in files:
        st = p.stat()
        h.update(json.dumps([p.name, st.st_size, st.st_mtime_ns]).encode())
    return h.hexdigest()[:32]


def load_rig(
    folder: str | Path,
    neutral: str = "neutral.obj",
    units: str = "cm",
    cache_dir: str | Path | None = None,
) -> Rig:
    """Load a blendshape rig from a folder of OBJ files.

    Parameters
    ----------
    folder : str or Path
        The rig folder. It is only read (never written).
    neutral : str
        File name of the neutral mesh inside ``folder``.
    units : str
        Units of the OBJ coordinates: ``"mm"``, ``"cm"`` or ``"m"``.
    cache_dir : str or Path or None
        If given, the parsed rig is stored there as ``rig-<hash>.npz``, keyed by the
        files' (name, size, mtime_ns), ``units`` and ``neutral``, and reused.

    Returns
    -------
    Rig
        Every other top-level ``*.obj`` is a blendshape named by its stem, sorted by
        name; deltas = shape − neutral; all in mm.

    Raises
    ------
    InputError
        Missing folder or neutral, unknown units, no blendshapes, clashing shape names
        (names equal ignoring case, or a shape named like the neutral), a shape with a
        different vertex count, or an OBJ without vertices.
    """
    folder = Path(folder)
    if units not in RIG_UNITS:
        raise InputError(folder, "units", f"unknown rig units {units!r}",
                         "use one of 'mm', 'cm' or 'm'")
    if not folder.is_dir():
        raise InputError(folder, None, "rig folder not found", "check the rig path")
    objs = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".obj")
    npath = folder / neutral
    if npath not in objs:
        raise InputError(folder, "neutral",
                         f"neutral mesh {neutral!r} not found (OBJ files: "
                         f"{[p.name for p in objs][:10]})",
                         "name the neutral mesh file in the rig configuration")
    shapes = [p for p in objs if p != npath]
    if not shapes:
        raise InputError(folder, None, "no blendshape OBJ files beside the neutral",
                         "put one OBJ per blendshape in the rig folder")
    by_key: dict[str, list[str]] = {npath.stem.lower(): [npath.name]}
    for p in shapes:
        by_key.setdefault(p.stem.lower(), []).append(p.name)
    clashes = [names for names in by_key.values() if len(names) > 1]
    if clashes:
        raise InputError(folder, "shape names",
                         f"file names clash (equal ignoring case or suffix): {clashes}",
                         "rename the files so every blendshape (and the neutral) has its own name")
    shapes.sort(key=lambda p: p.stem)
    names = tuple(p.stem for p in shapes)
    factor = RIG_UNITS[units]
    key = _cache_key([npath, *shapes], units, neutral)
    memo = _MEMO.get((str(folder), key))
    if memo is not None:  # read earlier by this process (a batch of stages): unchanged files
        return memo
    rig = _load_rig_files(folder, npath, shapes, names, neutral, units, factor, key, cache_dir)
    if len(_MEMO) >= 4:
        _MEMO.pop(next(iter(_MEMO)))
    _MEMO[(str(folder), key)] = rig
    return rig


#: Rigs this process has read, by folder and file key (:func:`load_rig`): a batch of stages
#: (``lsfcorpus batch``) reads its rig once. A Rig's arrays are read-only, so sharing is safe.
_MEMO: dict[tuple[str, str], Rig] = {}


def _load_rig_files(folder: Path, npath: Path, shapes: list[Path], names: tuple[str, ...],
                    neutral: str, units: str, factor: float, key: str,
                    cache_dir: str | Path | None) -> Rig:
    """The rig from the disk cache (``cache_dir``), else parsed from its OBJ files."""
    cache_file = None
    if cache_dir is not None:
        cache_file = Path(cache_dir) / f"rig-{key}.npz"
        if cache_file.is_file():
            try:
                with np.load(cache_file, allow_pickle=False) as z:
                    cached = (z["neutral"], z["deltas"], tuple(z["shape_names"].tolist()),
                              z["faces"])
                if cached[2] == names:
                    return Rig(cached[0], cached[1], names, cached[3], units, str(folder))
            except (OSError, ValueError, KeyError):
                pass  # unreadable cache: rebuild it below

    base, faces = _parse_obj(npath, want_faces=True)
    deltas = np.empty((len(shapes), base.shape[0], 3), dtype=np.float64)
    for k, p in enumerate(shapes):
        v, _ = _parse_obj(p, want_faces=False)
        if v.shape != base.shape:
            raise InputError(p, "v",
                             f"{v.shape[0]} vertices where the neutral {neutral!r} has "
                             f"{base.shape[0]}",
                             "export every blendshape with the neutral's topology and vertex order")
        np.subtract(v, base, out=deltas[k])
    rig = Rig(base * factor, deltas * factor, names, faces, units, str(folder))
    if cache_file is not None:
        try:
            with atomic_path(cache_file) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, neutral=rig.neutral, deltas=rig.deltas,
                             shape_names=np.array(names, dtype=str), faces=rig.faces)
        except OSError:
            pass  # the cache only saves time: a full or read-only cache folder is not an error
    return rig
