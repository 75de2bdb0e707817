"""Animation export: the avatar and a take's coefficients as glTF 2.0 binary, and ARKit CSV.

:func:`write_glb` writes one ``.glb`` (pygltflib) holding

- one mesh, one primitive: ``POSITION`` (the neutral, **metres**, glTF's unit) and
  ``NORMAL`` (area-weighted vertex normals of the neutral), ``uint16``/``uint32`` triangle
  indices;
- the ``b`` blendshapes as morph targets (``POSITION`` deltas, metres), named by
  ``mesh.extras.targetNames`` (the convention Blender's importer and three.js read). A
  target that moves few vertices is stored as a *sparse* accessor (indices of the moved
  vertices plus their deltas) whenever that is smaller than the dense array. Morph targets
  carry no ``NORMAL`` deltas: viewers keep the neutral's normals (Blender recomputes them);
- one animation with a single ``weights`` channel, ``LINEAR`` interpolation, input the frame
  times ``i / rate`` (s) and output the ``f * b`` weights in frame-major order, as the glTF
  spec requires.

Everything is ``float32``, every buffer view starts on a 4-byte boundary, ``POSITION``
accessors (base and targets) and the animation input carry ``min``/``max``.

Coordinates are written as they are: the rigs here use ``Y`` up, ``Z`` forward and ``+X``
the avatar's left, which is glTF's own frame (``+Y`` up, ``+Z`` front, ``-X`` right), so no
axis is changed.

Invalid frames (any non-finite weight) must not put NaN in the file: such a frame **holds
the last valid frame** (all-zero weights, the neutral, before the first valid frame), see
:func:`hold_last_valid`. The same rule applies to :func:`write_arkit_csv`.

:func:`write_arkit_csv` writes the Live Link Face CSV layout (``Timecode``,
``BlendShapeCount``, then one column per shape, ARKit names in PascalCase).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus import __version__
from lsfcorpus.io.atomic import atomic_write_bytes, atomic_write_text

__all__ = [
    "ARKIT_SHAPES",
    "arkit_columns",
    "hold_last_valid",
    "live_link_name",
    "vertex_normals",
    "write_arkit_csv",
    "write_glb",
]

# glTF constants
_FLOAT = 5126
_UINT = 5125
_USHORT = 5123
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_TRIANGLES = 4
_ALIGN = 4

#: The 52 ARKit blendshapes, in the column order of Live Link Face CSV files.
ARKIT_SHAPES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawRight", "jawLeft", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthRight",
    "mouthLeft", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip
_ARKIT_SET = frozenset(ARKIT_SHAPES)


# --------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------

def hold_last_valid(weights: np.ndarray) -> tuple[np.ndarray, int]:
    """Replace invalid frames by the last valid one.

    Parameters
    ----------
    weights : (n_frames, n_shapes) float
        Blendshape weights; a frame with any non-finite value is invalid.

    Returns
    -------
    filled : (n_frames, n_shapes) float64
        ``weights`` with every invalid frame replaced by the last valid frame before it, or
        by zeros (the neutral) when no valid frame precedes it.
    n_invalid : int
        Number of invalid frames.

    Examples
    --------
    >>> w = np.array([[np.nan], [0.5], [np.nan], [0.7]])
    >>> hold_last_valid(w)[0].ravel().tolist()
    [0.0, 0.5, 0.5, 0.7]
    """
    w = np.asarray(weights, dtype=np.float64)
    valid = np.isfinite(w).all(axis=1)
    src = np.where(valid, np.arange(w.shape[0]), -1)
    np.maximum.accumulate(src, out=src)
    filled = np.zeros_like(w)
    ok = src >= 0
    filled[ok] = w[src[ok]]
    return filled, int((~valid).sum())


def _check_weights(weights: np.ndarray, n_shapes: int, rate: float) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != n_shapes:
        raise ValueError(f"weights must be (n_frames, {n_shapes}), got {w.shape}")
    if w.shape[0] < 1:
        raise ValueError("weights must hold at least one frame")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive frame rate in Hz, got {rate}")
    return w


# --------------------------------------------------------------------------------------
# glTF
# --------------------------------------------------------------------------------------

def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (k, 3) int
        Triangles, counter-clockwise seen from outside.

    Returns
    -------
    (n, 3) float64
        Unit normals; ``(0, 0, 1)`` for a vertex no triangle uses (glTF requires unit
        normals).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 * area * normal
    n = v.shape[0]
    idx = f.ravel()
    rep = np.repeat(fn, 3, axis=0)
    vn = np.column_stack([np.bincount(idx, weights=rep[:, c], minlength=n) for c in range(3)])
    length = np.linalg.norm(vn, axis=1)
    ok = length > 0
    vn[ok] /= length[ok, None]
    vn[~ok] = (0.0, 0.0, 1.0)
    return vn


class _Blob:
    """The binary chunk under construction: 4-byte aligned buffer views."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.views: list = []
        self.size = 0

    def add(self, arr: np.ndarray, target: int | None = None) -> int:
        import pygltflib

        data = np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<"), copy=False)
        raw = data.tobytes()
        self.views.append(pygltflib.BufferView(buffer=0, byteOffset=self.size,
                                               byteLength=len(raw), target=target))
        pad = -len(raw) % _ALIGN
        self.parts.append(raw + b"\0" * pad)
        self.size += len(raw) + pad
        return len(self.views) - 1

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _minmax(a: np.ndarray) -> tuple[list[float], list[float]]:
    a = np.asarray(a, dtype=np.float32)
    return [float(x) for x in a.min(axis=0).ravel()], [float(x) for x in a.max(axis=0).ravel()]


def write_glb(
    path: str | Path,
    neutral_mm: np.ndarray,
    faces: np.ndarray,
    deltas_mm: np.ndarray,
    shape_names: Sequence[str],
    weights: np.ndarray,
    rate: float,
    *,
    name: str = "avatar",
    animation_name: str | None = None,
) -> dict[str, int]:
    """Write the avatar and one take's weights animation as a glTF 2.0 binary (``.glb``).

    Parameters
    ----------
    path : str or Path
        Target ``.glb``, written atomically.
    neutral_mm : (n, 3) float
        Neutral mesh, mm (written in metres).
    faces : (k, 3) int
        Triangles, 0-based vertex indices.
    deltas_mm : (b, n, 3) float
        Blendshape deltas (shape − neutral), mm (written in metres).
    shape_names : sequence of str, length b
        Morph target names (``mesh.extras.targetNames``).
    weights : (f, b) float
        Weights per frame; frames with a non-finite weight hold the last valid frame
        (:func:`hold_last_valid`).
    rate : float
        Frame rate, Hz: keyframe ``i`` is at ``i / rate`` s.
    name : str
        Name of the mesh and of its node.
    animation_name : str, optional
        Name of the animation (Blender names the action after it); default ``name``.

    Returns
    -------
    dict
        ``{"bytes": file size, "sparse_targets": targets stored sparse,
        "held_frames": invalid frames replaced}``.

    Raises
    ------
    ValueError
        Shapes that do not agree (expected and received shapes named), face indices out of
        range, no faces, no blendshapes, or a non-positive rate.
    """
    import pygltflib

    v = np.asarray(neutral_mm, dtype=np.float64)
    f = np.asarray(faces)
    d = np.asarray(deltas_mm, dtype=np.float64)
    names = [str(s) for s in shape_names]
    rate = float(rate)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise ValueError(f"neutral_mm must be (n_vertices, 3), got {v.shape}")
    n = v.shape[0]
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be a non-empty (n_faces, 3) integer array, got "
                         f"{f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= n:
        raise ValueError(f"faces index vertices {f.min()}..{f.max()}, outside 0..{n - 1}")
    if d.ndim != 3 or d.shape[1:] != (n, 3) or d.shape[0] < 1:
        raise ValueError(f"deltas_mm must be (n_shapes >= 1, {n}, 3), got {d.shape}")
    b = d.shape[0]
    if len(names) != b:
        raise ValueError(f"{len(names)} shape names for {b} blendshapes")
    w, held = hold_last_valid(_check_weights(weights, b, rate))
    if not (np.isfinite(v).all() and np.isfinite(d).all()):
        raise ValueError("neutral_mm and deltas_mm must be finite")

    blob = _Blob()
    accessors: list = []

    def accessor(**kw) -> int:
        accessors.append(pygltflib.Accessor(**kw))
        return len(accessors) - 1

    pos = (v / 1000.0).astype(np.float32)
    lo, hi = _minmax(pos)
    a_pos = accessor(bufferView=blob.add(pos, _ARRAY_BUFFER), componentType=_FLOAT, count=n,
                     type="VEC3", min=lo, max=hi)
    nrm = vertex_normals(v, f).astype(np.float32)
    a_nrm = accessor(bufferView=blob.add(nrm, _ARRAY_BUFFER), componentType=_FLOAT, count=n,
                     type="VEC3")
    idx_dtype, idx_type = (np.uint16, _USHORT) if n <= 65535 else (np.uint32, _UINT)
    a_idx = accessor(bufferView=blob.add(f.astype(idx_dtype).ravel(), _ELEMENT_ARRAY_BUFFER),
                     componentType=idx_type, count=int(f.size), type="SCALAR")

    # Morph targets: sparse when the moved vertices are few enough to make it smaller.
    d32 = (d / 1000.0).astype(np.float32)
    moved = (d32 != 0).any(axis=2)  # (b, n)
    sp_dtype, sp_type = (np.uint16, _USHORT) if n <= 65536 else (np.uint32, _UINT)
    sp_bytes = np.dtype(sp_dtype).itemsize
    targets = []
    n_sparse = 0
    for j in range(b):
        lo, hi = _minmax(d32[j])
        vid = np.flatnonzero(moved[j])
        if vid.size * (sp_bytes + 12) < n * 12:
            kw = {"bufferView": None, "byteOffset": None}
            if vid.size:
                kw["sparse"] = pygltflib.Sparse(
                    count=int(vid.size),
                    indices=pygltflib.AccessorSparseIndices(
                        bufferView=blob.add(vid.astype(sp_dtype)), componentType=sp_type),
                    values=pygltflib.AccessorSparseValues(bufferView=blob.add(d32[j, vid])))
            n_sparse += 1
        else:
            kw = {"bufferView": blob.add(d32[j], _ARRAY_BUFFER)}
        targets.append(pygltflib.Attributes(POSITION=accessor(
            componentType=_FLOAT, count=n, type="VEC3", min=lo, max=hi, **kw)))

    n_frames = w.shape[0]
    t = (np.arange(n_frames, dtype=np.float64) / rate).astype(np.float32)
    a_t = accessor(bufferView=blob.add(t), componentType=_FLOAT, count=n_frames, type="SCALAR",
                   min=[float(t[0])], max=[float(t[-1])])
    a_w = accessor(bufferView=blob.add(w.astype(np.float32).ravel()), componentType=_FLOAT,
                   count=n_frames * b, type="SCALAR")

    data = blob.bytes()
    gltf = pygltflib.GLTF2(
        asset=pygltflib.Asset(generator=f"lsfcorpus {__version__}", version="2.0"),
        scene=0,
        scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(mesh=0, name=name)],
        meshes=[pygltflib.Mesh(
            name=name,
            primitives=[pygltflib.Primitive(
                attributes=pygltflib.Attributes(POSITION=a_pos, NORMAL=a_nrm),
                indices=a_idx, mode=_TRIANGLES, targets=targets)],
            weights=[0.0] * b,
            extras={"targetNames": names})],
        animations=[pygltflib.Animation(
            name=animation_name or name,
            samplers=[pygltflib.AnimationSampler(input=a_t, output=a_w, interpolation="LINEAR")],
            channels=[pygltflib.AnimationChannel(
                sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights"))],
            extras={"frame_rate_hz": rate, "held_invalid_frames": held})],
        accessors=accessors,
        bufferViews=blob.views,
        buffers=[pygltflib.Buffer(byteLength=len(data))],
    )
    gltf.set_binary_blob(data)
    out = b"".join(gltf.save_to_bytes())
    atomic_write_bytes(path, out)
    return {"bytes": len(out), "sparse_targets": n_sparse, "held_frames": held}


# --------------------------------------------------------------------------------------
# ARKit / Live Link Face CSV
# --------------------------------------------------------------------------------------

def live_link_name(name: str) -> str | None:
    """The Live Link Face column of an ARKit shape name, or None when it is not one.

    ICT-style side suffixes are understood (``browDown_L`` -> ``BrowDownLeft``); names
    already in ARKit (``eyeBlinkLeft``) or Live Link (``EyeBlinkLeft``) spelling map to
    themselves in Live Link spelling.

    Examples
    --------
    >>> live_link_name("browDown_L"), live_link_name("jawOpen"), live_link_name("foo")
    ('BrowDownLeft', 'JawOpen', None)
    """
    s = str(name)
    if s.endswith("_L"):
        s = s[:-2] + "Left"
    elif s.endswith("_R"):
        s = s[:-2] + "Right"
    if not s:
        return None
    key = s[0].lower() + s[1:]
    return key[0].upper() + key[1:] if key in _ARKIT_SET else None


def arkit_columns(shape_names: Sequence[str]) -> list[tuple[str, list[int]]]:
    """The CSV columns for a rig's shapes and the shape indices each averages.

    ARKit shapes come first, in Live Link Face order; each is either one rig shape mapped
    by :func:`live_link_name`, or, for ARKit's two bilateral shapes ``browInnerUp`` and
    ``cheekPuff``, the mean of an ICT ``_L``/``_R`` pair when the rig has both sides (ARKit
    drives both sides with one weight). The remaining shapes follow in rig order under their
    own name.

    Raises
    ------
    ValueError
        If two shapes map to the same column.

    Examples
    --------
    >>> arkit_columns(["mouthSmile_L", "jawOpen", "browInnerUp_L", "browInnerUp_R", "x"])
    [('JawOpen', [1]), ('MouthSmileLeft', [0]), ('BrowInnerUp', [2, 3]), ('x', [4])]
    """
    names = [str(s) for s in shape_names]
    by_col: dict[str, list[int]] = {}
    used: set[int] = set()
    for i, s in enumerate(names):
        col = live_link_name(s)
        if col is not None:
            if col in by_col:
                raise ValueError(f"shapes {names[by_col[col][0]]!r} and {s!r} both map to the "
                                 f"ARKit column {col!r}")
            by_col[col] = [i]
            used.add(i)
    for base in ("browInnerUp", "cheekPuff"):
        col = base[0].upper() + base[1:]
        pair = [names.index(f"{base}_{side}") if f"{base}_{side}" in names else -1
                for side in ("L", "R")]
        if col not in by_col and min(pair) >= 0:
            by_col[col] = pair
            used.update(pair)
    cols = [(a[0].upper() + a[1:], by_col[a[0].upper() + a[1:]]) for a in ARKIT_SHAPES
            if a[0].upper() + a[1:] in by_col]
    taken = {c for c, _ in cols}
    for i, s in enumerate(names):
        if i not in used:
            if s in taken:
                raise ValueError(f"shape {s!r} clashes with an ARKit column of the same name")
            cols.append((s, [i]))
            taken.add(s)
    return cols


def _timecodes(time_s: np.ndarray, rate: float) -> np.ndarray:
    """``HH:MM:SS:FF.mmm`` per time: ``FF`` the frame within the second at ``rate``,
    ``mmm`` the sub-frame fraction in thousandths."""
    t = np.asarray(time_s, dtype=np.float64)
    sec = np.floor(t + 1e-9)
    ff = np.clip(np.round((t - sec) * rate, 3), 0.0, None)  # frame within the second, 1e-3
    over = ff >= rate  # rounded up to the next second
    sec[over] += 1
    ff[over] = 0.0
    frame = np.floor(ff)
    sub = np.rint((ff - frame) * 1000.0).astype(np.int64)
    sec_i = sec.astype(np.int64)
    width = max(2, len(str(int(np.ceil(rate)) - 1)))
    parts = [np.char.zfill((sec_i // 3600).astype(str), 2), ":",
             np.char.zfill((sec_i // 60 % 60).astype(str), 2), ":",
             np.char.zfill((sec_i % 60).astype(str), 2), ":",
             np.char.zfill(frame.astype(np.int64).astype(str), width), ".",
             np.char.zfill(sub.astype(str), 3)]
    out = parts[0]
    for p in parts[1:]:
        out = np.char.add(out, p)
    return out


def write_arkit_csv(
    path: str | Path,
    time_s: np.ndarray,
    weights: np.ndarray,
    shape_names: Sequence[str],
    rate: float,
    *,
    decimals: int = 6,
) -> list[str]:
    """Write weights as a Live Link Face style CSV.

    Layout: ``Timecode,BlendShapeCount,<shape columns>``, one row per frame.
    ``Timecode`` is ``HH:MM:SS:FF.mmm`` from ``time_s``: ``FF`` the frame number within the
    second at ``rate`` (zero-padded to two digits, three above 100 Hz), ``mmm`` the
    sub-frame fraction in thousandths (``000`` for times on the frame grid).
    ``BlendShapeCount`` is the number of shape columns. Shape columns follow
    :func:`arkit_columns`: ARKit shapes in Live Link spelling and order
    (``browDown_L`` -> ``BrowDownLeft``), then shapes with no ARKit counterpart under their
    own names. Invalid frames hold the last valid frame (:func:`hold_last_valid`).

    Parameters
    ----------
    path : str or Path
        Target ``.csv``, written atomically.
    time_s : (f,) float
        Frame times, s, non-negative.
    weights : (f, b) float
    shape_names : sequence of str, length b
    rate : float
        Frame rate, Hz.
    decimals : int
        Decimals written per weight.

    Returns
    -------
    list of str
        The header.

    Raises
    ------
    ValueError
        Shapes that disagree, negative or non-finite times, or colliding column names.
    """
    names = [str(s) for s in shape_names]
    rate = float(rate)
    w, _ = hold_last_valid(_check_weights(weights, len(names), rate))
    t = np.asarray(time_s, dtype=np.float64)
    if t.shape != (w.shape[0],):
        raise ValueError(f"time_s must be ({w.shape[0]},) like weights, got {t.shape}")
    if not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("time_s must be finite and non-negative")
    cols = arkit_columns(names)
    table = {"Timecode": _timecodes(t, rate),
             "BlendShapeCount": np.full(t.size, len(cols), dtype=np.int64)}
    for col, idx in cols:
        table[col] = np.round(w[:, idx].mean(axis=1), decimals) + 0.0  # + 0.0: no "-0.0"
    df = pd.DataFrame(table)
    atomic_write_text(path, df.to_csv(index=False, float_format=f"%.{int(decimals)}f",
                                      lineterminator="\n"))
    return list(df.columns)
