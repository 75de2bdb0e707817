"""Animation export: the avatar and a take's coefficients as glTF 2.0 binary, and ARKit CSV.

:func:`write_glb` writes one ``.glb`` (pygltflib) holding

- one mesh, one primitive: ``POSITION`` (the neutral, **metres**, glTF's unit) and
  ``NORMAL`` (area-weighted vertex normals of the neutral), ``uint16``/``uint32`` triangle
  indices;
- the ``b`` blendshapes as morph targets, named by ``mesh.extras.targetNames`` (the
  convention Blender's importer and three.js read): ``POSITION`` deltas (metres) and
  ``NORMAL`` deltas (the :func:`~lsfcorpus.io.mesh.vertex_normals` of neutral + delta minus
  the neutral's, so an engine shades the deformed face with its own normals; ``(0, 0, 1)``
  for a vertex no triangle uses, as glTF requires unit normals). A delta that changes few
  vertices is stored as a *sparse* accessor (indices of the changed vertices plus their
  deltas) whenever that is smaller than the dense array;
- one plain PBR material (``skin``: base colour :data:`SKIN_RGBA`, metallic 0,
  roughness 0.6);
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

:func:`write_arkit_csv` writes a take as the Live Link Face app writes its CSV: the 63
columns ``Timecode, BlendShapeCount``, the 52 ARKit shapes, head and eye yaw/pitch/roll, at
60 fps; see its docstring, :func:`arkit_columns` (how a rig's shapes map), :func:`head_angles`
(the head's rotation convention) and :func:`eye_rotations`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus import __version__
from lsfcorpus.io.atomic import atomic_write_bytes, atomic_write_text
from lsfcorpus.io.mesh import vertex_normals

__all__ = [
    "ARKIT_SHAPES",
    "LIVE_LINK_COUNT",
    "LIVE_LINK_FPS",
    "LIVE_LINK_ROTATIONS",
    "arkit_columns",
    "eye_rotations",
    "head_angles",
    "head_to_rig_rotation",
    "hold_last_valid",
    "live_link_name",
    "missing_arkit",
    "unmapped_shapes",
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
#: The plain material's base colour (linear RGBA): a light skin tone.
SKIN_RGBA = (0.80, 0.62, 0.53, 1.0)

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

class _Blob:
    """The binary chunk under construction: 4-byte aligned buffer views, and the accessors."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.views: list = []
        self.accessors: list = []
        self.size = 0

    def accessor(self, **kw) -> int:
        """Add a ``pygltflib.Accessor(**kw)``; its index."""
        import pygltflib

        self.accessors.append(pygltflib.Accessor(**kw))
        return len(self.accessors) - 1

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
    v, f, d, names, rate = _checked_mesh(neutral_mm, faces, deltas_mm, shape_names, rate)
    w, held = hold_last_valid(_check_weights(weights, d.shape[0], rate))
    if not (np.isfinite(v).all() and np.isfinite(d).all()):
        raise ValueError("neutral_mm and deltas_mm must be finite")
    blob = _Blob()
    a_pos, a_nrm, a_idx = _mesh_accessors(blob, v, f)
    targets, n_sparse = _morph_targets(blob, v, f, d)
    a_t, a_w = _animation_accessors(blob, w, rate)
    data = blob.bytes()
    gltf = _document(blob, data, name, animation_name or name, names, rate, held,
                     a_pos, a_nrm, a_idx, targets, a_t, a_w)
    gltf.set_binary_blob(data)
    out = b"".join(gltf.save_to_bytes())
    atomic_write_bytes(path, out)
    return {"bytes": len(out), "sparse_targets": n_sparse, "held_frames": held}


def _checked_mesh(neutral_mm: np.ndarray, faces: np.ndarray, deltas_mm: np.ndarray,
                  shape_names: Sequence[str], rate: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], float]:
    """The mesh as float64 / integer arrays, the names as str; ValueError on a bad shape."""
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
    if len(names) != d.shape[0]:
        raise ValueError(f"{len(names)} shape names for {d.shape[0]} blendshapes")
    return v, f, d, names, rate


def _mesh_accessors(blob: _Blob, v: np.ndarray, f: np.ndarray) -> tuple[int, int, int]:
    """Accessors of the neutral positions (m), normals and triangle indices."""
    n = v.shape[0]
    pos = (v / 1000.0).astype(np.float32)
    lo, hi = _minmax(pos)
    a_pos = blob.accessor(bufferView=blob.add(pos, _ARRAY_BUFFER), componentType=_FLOAT,
                          count=n, type="VEC3", min=lo, max=hi)
    nrm = vertex_normals(v, f, outward=False, isolated="+z").astype(np.float32)
    a_nrm = blob.accessor(bufferView=blob.add(nrm, _ARRAY_BUFFER), componentType=_FLOAT,
                          count=n, type="VEC3")
    idx_dtype, idx_type = (np.uint16, _USHORT) if n <= 65535 else (np.uint32, _UINT)
    a_idx = blob.accessor(
        bufferView=blob.add(f.astype(idx_dtype).ravel(), _ELEMENT_ARRAY_BUFFER),
        componentType=idx_type, count=int(f.size), type="SCALAR")
    return a_pos, a_nrm, a_idx


def _morph_targets(blob: _Blob, v: np.ndarray, f: np.ndarray, d: np.ndarray) -> tuple[list, int]:
    """One morph target (position and normal deltas) per shape; the number stored sparse.

    A target is sparse when the moved vertices are few enough to make it smaller.
    """
    import pygltflib

    n = v.shape[0]
    d32 = (d / 1000.0).astype(np.float32)
    sp_dtype, sp_type = (np.uint16, _USHORT) if n <= 65536 else (np.uint32, _UINT)
    sp_bytes = np.dtype(sp_dtype).itemsize

    def target_accessor(delta: np.ndarray, bounds: bool) -> tuple[int, bool]:
        """A VEC3 morph-target accessor, sparse when smaller; (accessor, is_sparse)."""
        vid = np.flatnonzero((delta != 0).any(axis=1))
        mm = dict(zip(("min", "max"), _minmax(delta), strict=True)) if bounds else {}
        if vid.size * (sp_bytes + 12) < n * 12:
            kw = {"bufferView": None, "byteOffset": None}
            if vid.size:
                kw["sparse"] = pygltflib.Sparse(
                    count=int(vid.size),
                    indices=pygltflib.AccessorSparseIndices(
                        bufferView=blob.add(vid.astype(sp_dtype)), componentType=sp_type),
                    values=pygltflib.AccessorSparseValues(bufferView=blob.add(delta[vid])))
        else:
            kw = {"bufferView": blob.add(delta, _ARRAY_BUFFER)}
        sparse = "bufferView" in kw and kw["bufferView"] is None
        return blob.accessor(componentType=_FLOAT, count=n, type="VEC3", **mm, **kw), sparse

    targets = []
    n_sparse = 0
    base = vertex_normals(v, f, outward=False, isolated="+z")
    for j in range(d.shape[0]):
        a_dp, sparse = target_accessor(d32[j], bounds=True)
        n_sparse += sparse
        dn = (vertex_normals(v + d[j], f, outward=False, isolated="+z") - base).astype(np.float32)
        a_dn, _ = target_accessor(dn, bounds=False)
        targets.append(pygltflib.Attributes(POSITION=a_dp, NORMAL=a_dn))
    return targets, n_sparse


def _animation_accessors(blob: _Blob, w: np.ndarray, rate: float) -> tuple[int, int]:
    """Accessors of the keyframe times (``i / rate`` s) and of the weights."""
    n_frames, b = w.shape
    t = (np.arange(n_frames, dtype=np.float64) / rate).astype(np.float32)
    a_t = blob.accessor(bufferView=blob.add(t), componentType=_FLOAT, count=n_frames,
                        type="SCALAR", min=[float(t[0])], max=[float(t[-1])])
    a_w = blob.accessor(bufferView=blob.add(w.astype(np.float32).ravel()), componentType=_FLOAT,
                        count=n_frames * b, type="SCALAR")
    return a_t, a_w


def _document(blob: _Blob, data: bytes, name: str, animation_name: str, names: list[str],
              rate: float, held: int, a_pos: int, a_nrm: int, a_idx: int, targets: list,
              a_t: int, a_w: int):
    """The glTF document: one node and mesh with its morph targets, the skin material and
    the weights animation."""
    import pygltflib

    return pygltflib.GLTF2(
        asset=pygltflib.Asset(generator=f"lsfcorpus {__version__}", version="2.0"),
        scene=0,
        scenes=[pygltflib.Scene(nodes=[0])],
        nodes=[pygltflib.Node(mesh=0, name=name)],
        meshes=[pygltflib.Mesh(
            name=name,
            primitives=[pygltflib.Primitive(
                attributes=pygltflib.Attributes(POSITION=a_pos, NORMAL=a_nrm),
                indices=a_idx, mode=_TRIANGLES, material=0, targets=targets)],
            weights=[0.0] * len(names),
            extras={"targetNames": names})],
        materials=[pygltflib.Material(
            name="skin", doubleSided=False,
            pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(
                baseColorFactor=list(SKIN_RGBA), metallicFactor=0.0, roughnessFactor=0.6))],
        animations=[pygltflib.Animation(
            name=animation_name,
            samplers=[pygltflib.AnimationSampler(input=a_t, output=a_w, interpolation="LINEAR")],
            channels=[pygltflib.AnimationChannel(
                sampler=0, target=pygltflib.AnimationChannelTarget(node=0, path="weights"))],
            extras={"frame_rate_hz": rate, "held_invalid_frames": held})],
        accessors=blob.accessors,
        bufferViews=blob.views,
        buffers=[pygltflib.Buffer(byteLength=len(data))],
    )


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


#: Live Link Face's frame rate: Unreal's importer reads the timecode's frames at 60 fps.
LIVE_LINK_FPS = 60
#: The nine rotation columns that follow the 52 shapes, radians.
LIVE_LINK_ROTATIONS: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
#: The app's ``BlendShapeCount``: the 52 shapes and the 9 rotations.
LIVE_LINK_COUNT = len(ARKIT_SHAPES) + len(LIVE_LINK_ROTATIONS)
#: Eye rotation per unit of an ``eyeLook*`` coefficient, radians (30°; ARKit defines none).
EYE_RAD_PER_UNIT = float(np.radians(30.0))
#: ARKit's bilateral shapes, which an ICT-style rig splits into ``_L``/``_R``.
_BILATERAL = ("browInnerUp", "cheekPuff")


def _pascal(name: str) -> str:
    return name[0].upper() + name[1:]


def arkit_columns(shape_names: Sequence[str]) -> list[tuple[str, list[int]]]:
    """The 52 Live Link Face shape columns and the rig shapes each takes the **max** of.

    Every ARKit shape is a column, in the app's order. Each is one rig shape mapped by
    :func:`live_link_name`, or, for ARKit's two bilateral shapes ``browInnerUp`` and
    ``cheekPuff``, an ICT ``_L``/``_R`` pair (the max of the two sides: ARKit's one weight
    fires when either inner brow rises or either cheek puffs, so a one-sided movement keeps
    its strength), or nothing (an empty list: the column is written as 0). Rig shapes with
    no ARKit counterpart are left out (:func:`unmapped_shapes`).

    Raises
    ------
    ValueError
        If two shapes map to the same column.

    Examples
    --------
    >>> cols = dict(arkit_columns(["mouthSmile_L", "jawOpen", "browInnerUp_L",
    ...                            "browInnerUp_R", "x"]))
    >>> len(cols), cols["JawOpen"], cols["MouthSmileLeft"], cols["BrowInnerUp"], cols["TongueOut"]
    (52, [1], [0], [2, 3], [])
    """
    names = [str(s) for s in shape_names]
    by_col: dict[str, list[int]] = {}
    for i, s in enumerate(names):
        col = live_link_name(s)
        if col is not None:
            if col in by_col:
                raise ValueError(f"shapes {names[by_col[col][0]]!r} and {s!r} both map to the "
                                 f"ARKit column {col!r}")
            by_col[col] = [i]
    for base in _BILATERAL:
        pair = [names.index(f"{base}_{side}") for side in ("L", "R") if f"{base}_{side}" in names]
        if _pascal(base) not in by_col and pair:
            by_col[_pascal(base)] = pair
    return [(_pascal(a), by_col.get(_pascal(a), [])) for a in ARKIT_SHAPES]


def unmapped_shapes(shape_names: Sequence[str]) -> list[str]:
    """The rig shapes that no Live Link Face column takes (left out of the CSV)."""
    used = {i for _, idx in arkit_columns(shape_names) for i in idx}
    return [str(s) for i, s in enumerate(shape_names) if i not in used]


def missing_arkit(shape_names: Sequence[str]) -> list[str]:
    """The Live Link Face shape columns a rig cannot drive (written as 0)."""
    return [c for c, idx in arkit_columns(shape_names) if not idx]


def eye_rotations(shapes: np.ndarray) -> np.ndarray:
    """The six eye rotation columns from the 52 shape columns (Live Link Face order).

    Each eye's yaw is ``(look towards the face's left − look towards its right)`` and its
    pitch ``(look down − look up)`` times :data:`EYE_RAD_PER_UNIT`: for the left eye
    ``EyeLookOutLeft − EyeLookInLeft``, for the right eye ``EyeLookInRight −
    EyeLookOutRight``; roll is 0 (ARKit has no eye roll). The signs are those of
    :func:`head_angles`. A rig without the eyeLook shapes gives 0.

    Parameters
    ----------
    shapes : (f, 52) float
        Shape columns in :data:`ARKIT_SHAPES` order, in [0, 1].

    Returns
    -------
    (f, 6) float64
        ``LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, RightEyePitch, RightEyeRoll``.
    """
    s = np.asarray(shapes, dtype=np.float64)
    col = {a: s[:, i] for i, a in enumerate(ARKIT_SHAPES)}
    zero = np.zeros(s.shape[0])
    out = [col["eyeLookOutLeft"] - col["eyeLookInLeft"],
           col["eyeLookDownLeft"] - col["eyeLookUpLeft"], zero,
           col["eyeLookInRight"] - col["eyeLookOutRight"],
           col["eyeLookDownRight"] - col["eyeLookUpRight"], zero]
    return np.column_stack(out) * EYE_RAD_PER_UNIT


def head_to_rig_rotation(head_mm: np.ndarray, rig_mm: np.ndarray) -> np.ndarray:
    """The rotation from the head-fixed (stabilised) frame to the rig's axes.

    A rigid least-squares fit (:func:`~lsfcorpus.synthesis.stabilise.kabsch`, rotation only:
    a uniform scale between actor and avatar does not change it) of marker positions in the
    head frame onto their rig vertices, so that ``rig ≈ R @ head + t``.

    Parameters
    ----------
    head_mm : (m, 3) float
        Markers in the head-fixed frame (e.g. their median over a take), NaN allowed.
    rig_mm : (m, 3) float
        The same markers' rig vertices.

    Returns
    -------
    (3, 3) float64
        A proper rotation.

    Raises
    ------
    ValueError
        Fewer than 3 usable, non-collinear markers.
    """
    from lsfcorpus.synthesis.stabilise import kabsch

    R, _ = kabsch(np.asarray(head_mm, dtype=np.float64)[None], np.asarray(rig_mm, float))
    if not np.isfinite(R).all():
        raise ValueError("need 3 or more non-collinear markers to align the head with the rig")
    return R[0]


def head_angles(quat_xyzw: np.ndarray, head_to_rig: np.ndarray) -> np.ndarray:
    """Live Link Face head yaw, pitch and roll (radians) from the stabilising rotations.

    ``quat_xyzw`` holds per frame the stabilisation's rotation ``R_i`` (raw lab coordinates
    to the head-fixed frame: stabilised = ``R_i @ raw + t_i``), so the head's orientation in
    the lab is ``H_i = R_iᵀ``. The app's zero is the head facing the phone; a marker capture
    has no camera, so the zero here is the take's **mean head orientation** ``H̄`` (chordal
    L2 mean). The rotation of frame ``i`` from it, ``H̄ᵀ H_i``, is expressed in the rig's
    axes (ARKit's face frame: ``+X`` the face's left, ``+Y`` up, ``+Z`` out of the face) and
    split as ``Ry(yaw) · Rx(pitch) · Rz(roll)`` (intrinsic Y-X-Z, right-handed):

    - ``HeadYaw > 0``: the head turns towards its left (about ``+Y``);
    - ``HeadPitch > 0``: the head nods down, chin towards the chest (about ``+X``);
    - ``HeadRoll > 0``: the head tilts towards its right shoulder (about ``+Z``).

    Parameters
    ----------
    quat_xyzw : (f, 4) float
        Rotations as unit quaternions, scalar last; a row with NaN is a failed fit.
    head_to_rig : (3, 3) float
        :func:`head_to_rig_rotation`.

    Returns
    -------
    (f, 3) float64
        ``HeadYaw, HeadPitch, HeadRoll``; NaN rows where the fit failed.
    """
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_xyzw, dtype=np.float64)
    out = np.full((q.shape[0], 3), np.nan)
    ok = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0)
    if not ok.any():
        return out
    head = Rotation.from_quat(q[ok]).inv()
    rel = head.mean().inv() * head
    C = Rotation.from_matrix(np.asarray(head_to_rig, dtype=np.float64))
    out[ok] = (C * rel * C.inv()).as_euler("YXZ")
    return out


def stabilised_head_angles(
    stabilised: pd.DataFrame, labels: Sequence[str], vertices: Sequence[int],
    rig_neutral_mm: np.ndarray,
) -> np.ndarray:
    """``HeadYaw, HeadPitch, HeadRoll`` per frame of a stabilised take (``lsfcorpus
    stabilise`` table: markers in the head frame and the rigid transform's quaternion).

    The head frame is turned into the rig's axes with :func:`head_to_rig_rotation` of the
    markers' median stabilised positions onto their rig vertices, then :func:`head_angles`.

    Parameters
    ----------
    stabilised : DataFrame
        The stabilised table (``<label>_x/_y/_z`` and ``head_qx … head_qw`` columns).
    labels, vertices : sequences of the same length
        Mapped markers and their rig vertices (marker map).
    rig_neutral_mm : (n, 3) float
        The rig's neutral vertices.

    Raises
    ------
    ValueError
        A table without the rigid transform (written before it was recorded).
    """
    from lsfcorpus.io.tables import frame_to_markers
    from lsfcorpus.synthesis.stabilise import TRANSFORM_COLUMNS

    quat = list(TRANSFORM_COLUMNS[:4])
    if not set(quat) <= set(stabilised.columns):
        raise ValueError("the stabilised table has no rigid transform columns (head_qx ...)")
    pos = frame_to_markers(stabilised, list(labels))
    with warnings.catch_warnings():  # a marker never seen: all-NaN median, weight 0
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(pos, axis=0)
    C = head_to_rig_rotation(median, np.asarray(rig_neutral_mm, float)[np.asarray(vertices)])
    return head_angles(stabilised[quat].to_numpy(np.float64), C)


def _timecodes(frames: np.ndarray, fps: int) -> np.ndarray:
    """``HH:MM:SS:FF.mmm`` of whole frame numbers at ``fps`` (``mmm`` the sub-frame, 000)."""
    k = np.asarray(frames, dtype=np.int64)
    sec = k // fps
    parts = [np.char.zfill((sec // 3600).astype(str), 2), ":",
             np.char.zfill((sec // 60 % 60).astype(str), 2), ":",
             np.char.zfill((sec % 60).astype(str), 2), ":",
             np.char.zfill((k % fps).astype(str), 2), ".000"]
    out = parts[0]
    for p in parts[1:]:
        out = np.char.add(out, p)
    return out


def _resample(time_s: np.ndarray, values: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Linear interpolation of every column of ``values`` (f, c) at ``t_out``, vectorised."""
    t = np.asarray(time_s, dtype=np.float64)
    if t.size == 1:
        return np.repeat(values[:1], t_out.size, axis=0)
    j = np.clip(np.searchsorted(t, t_out, side="right") - 1, 0, t.size - 2)
    a = np.clip((t_out - t[j]) / (t[j + 1] - t[j]), 0.0, 1.0)[:, None]
    return values[j] * (1.0 - a) + values[j + 1] * a


def write_arkit_csv(
    path: str | Path,
    time_s: np.ndarray,
    weights: np.ndarray,
    shape_names: Sequence[str],
    rate: float,
    *,
    head: np.ndarray | None = None,
    decimals: int = 6,
) -> dict:
    """Write a take as the Live Link Face app writes its CSV.

    Layout, as the app: ``Timecode, BlendShapeCount``, the 52 ARKit shapes
    (:data:`ARKIT_SHAPES` in PascalCase), then :data:`LIVE_LINK_ROTATIONS`; one row per
    frame at :data:`LIVE_LINK_FPS` (60) fps from ``time_s[0]`` to the take's last frame
    (the duration is the take's to within one 60 fps frame). ``Timecode`` is
    ``HH:MM:SS:FF.mmm``, ``FF`` the frame within the second at 60 fps (00–59) and ``mmm``
    ``000``; ``BlendShapeCount`` is :data:`LIVE_LINK_COUNT` (61).

    Shapes (:func:`arkit_columns`): rig shapes in Live Link spelling (``browDown_L`` →
    ``BrowDownLeft``), split ``_L``/``_R`` pairs of ARKit's bilateral shapes by their max,
    shapes the rig lacks written as 0 (:func:`missing_arkit`), rig shapes without an ARKit
    name left out. Weights are resampled from ``rate`` by linear interpolation and clipped
    to [0, 1]; invalid frames first hold the last valid frame (:func:`hold_last_valid`).
    Rotations are radians: the head's from ``head`` (:func:`head_angles`, resampled the
    same way; 0 without it), the eyes' from the eyeLook shapes (:func:`eye_rotations`).

    Parameters
    ----------
    path : str or Path
        Target ``.csv``, written atomically.
    time_s : (f,) float
        Capture frame times, s, non-negative and increasing.
    weights : (f, b) float
    shape_names : sequence of str, length b
    rate : float
        Capture frame rate, Hz.
    head : (f, 3) float, optional
        ``HeadYaw, HeadPitch, HeadRoll`` per capture frame, radians; NaN rows hold the last
        valid one.
    decimals : int
        Decimals written per value.

    Returns
    -------
    dict
        ``{"header": columns, "rows": frames written, "missing": ARKit shapes written as 0,
        "unmapped": rig shapes left out}``.

    Raises
    ------
    ValueError
        Shapes that disagree, times that are negative, non-finite or not increasing, or two
        shapes mapping to one column.
    """
    names = [str(s) for s in shape_names]
    rate = float(rate)
    w, _ = hold_last_valid(_check_weights(weights, len(names), rate))
    t = np.asarray(time_s, dtype=np.float64)
    if t.shape != (w.shape[0],):
        raise ValueError(f"time_s must be ({w.shape[0]},) like weights, got {t.shape}")
    if not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("time_s must be finite and non-negative")
    if (np.diff(t) <= 0).any():
        raise ValueError("time_s must increase")
    cols = arkit_columns(names)
    fps = LIVE_LINK_FPS
    k = np.arange(int(np.ceil(t[0] * fps - 1e-6)), int(np.floor(t[-1] * fps + 1e-6)) + 1)
    t_out = k / fps
    shapes = np.zeros((w.shape[0], len(cols)))
    for j, (_, idx) in enumerate(cols):
        if idx:
            shapes[:, j] = w[:, idx].max(axis=1)
    shapes = np.clip(_resample(t, shapes, t_out), 0.0, 1.0)
    if head is None:
        head_out = np.zeros((t_out.size, 3))
    else:
        h = np.asarray(head, dtype=np.float64)
        if h.shape != (w.shape[0], 3):
            raise ValueError(f"head must be ({w.shape[0]}, 3) like weights, got {h.shape}")
        h, _ = hold_last_valid(h)
        head_out = _resample(t, np.unwrap(h, axis=0), t_out)
    values = np.hstack([shapes, head_out, eye_rotations(shapes)])
    values = np.round(values, decimals) + 0.0  # + 0.0: no "-0.0"
    header = ["Timecode", "BlendShapeCount", *(c for c, _ in cols), *LIVE_LINK_ROTATIONS]
    df = pd.DataFrame(values, columns=header[2:])
    df.insert(0, "BlendShapeCount", np.full(t_out.size, LIVE_LINK_COUNT, dtype=np.int64))
    df.insert(0, "Timecode", _timecodes(k, fps))
    atomic_write_text(path, df.to_csv(index=False, float_format=f"%.{int(decimals)}f",
                                      lineterminator="\n"))
    return {"header": header, "rows": int(t_out.size), "missing": missing_arkit(names),
            "unmapped": unmapped_shapes(names)}
