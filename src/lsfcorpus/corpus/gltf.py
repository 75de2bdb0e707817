"""glTF export: the avatar and a take's coefficients as one glTF 2.0 binary (``.glb``).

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
:func:`lsfcorpus.corpus.weights.hold_last_valid`, the rule the Live Link Face CSV of
:mod:`lsfcorpus.corpus.livelink` follows too.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lsfcorpus import __version__
from lsfcorpus.corpus.weights import check_weights, hold_last_valid
from lsfcorpus.io.atomic import atomic_write_bytes
from lsfcorpus.io.mesh import vertex_normals

__all__ = ["SKIN_RGBA", "write_glb"]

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
        (:func:`lsfcorpus.corpus.weights.hold_last_valid`).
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
    w, held = hold_last_valid(check_weights(weights, d.shape[0], rate))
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
    for j, dn in enumerate(_normal_deltas(v, f, d)):
        a_dp, sparse = target_accessor(d32[j], bounds=True)
        n_sparse += sparse
        a_dn, _ = target_accessor(dn, bounds=False)
        targets.append(pygltflib.Attributes(POSITION=a_dp, NORMAL=a_dn))
    return targets, n_sparse


#: The normal deltas of the last mesh exported, with the arrays they came from: a batch of
#: exports (lsfcorpus batch) writes every take of an actor with one rig.
_NORMALS: list = []


def _normal_deltas(v: np.ndarray, f: np.ndarray, d: np.ndarray) -> list[np.ndarray]:
    """Per shape, its mesh's vertex normals minus the neutral's (float32); computed once for
    the same (read-only) rig arrays."""
    if _NORMALS and _NORMALS[0] is v and _NORMALS[1] is f and _NORMALS[2] is d \
            and not (v.flags.writeable or f.flags.writeable or d.flags.writeable):
        return _NORMALS[3]
    base = vertex_normals(v, f, outward=False, isolated="+z")
    out = [(vertex_normals(v + d[j], f, outward=False, isolated="+z") - base).astype(np.float32)
           for j in range(d.shape[0])]
    _NORMALS[:] = [v, f, d, out]
    return out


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
