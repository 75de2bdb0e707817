"""Triangle-mesh geometry shared by every wing that holds a rig: vertex normals.

The rig readers (:mod:`lsfcorpus.io.rig`) give ``(n_vertices, 3)`` vertices and
``(n_faces, 3)`` int64 triangles; the marker-map proposal, the glTF writer and the
procedural demo avatar all need the same per-vertex normals of such a mesh, with two real
differences between them, which are keyword options here: whether the face winding is
trusted or the normals are turned to point out of the mesh, and what a vertex no triangle
uses gets.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

__all__ = ["check_mesh", "vertex_normals"]

#: What a vertex without a normal (in no triangle, or only in zero-area ones) gets.
Isolated = Literal["zero", "+z"]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, *, outward: bool = False,
                   isolated: Isolated = "zero") -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Each vertex sums the cross products of the triangles it belongs to (twice their area
    times their unit normal), one ``np.bincount`` per axis over the triangles in order,
    then the sum is scaled to unit length.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (k, 3) int
        Triangles; their winding gives the normals' side (counter-clockwise seen from
        the side the normal points to).
    outward : bool
        False: keep the faces' winding. True: if the normals point inwards overall (the
        mean of ``(v - centroid) . n`` over the vertices with a normal is negative), flip
        them all, for meshes whose winding is not known (a user's rig).
    isolated : {"zero", "+z"}
        A vertex in no triangle (or only in zero-area ones) gets a zero row (``"zero"``:
        it has no direction) or ``(0, 0, 1)`` (``"+z"``: where a unit normal is required,
        as in glTF).

    Returns
    -------
    (n, 3) float64
        Unit normals, and the ``isolated`` rows.

    Examples
    --------
    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    >>> vertex_normals(v, [[0, 1, 2]])
    array([[0., 0., 1.],
           [0., 0., 1.],
           [0., 0., 1.],
           [0., 0., 0.]])
    >>> vertex_normals(v, [[0, 2, 1]], isolated="+z")[[0, 3]]
    array([[ 0.,  0., -1.],
           [ 0.,  0.,  1.]])
    """
    if isolated not in ("zero", "+z"):
        raise ValueError(f"isolated must be 'zero' or '+z', got {isolated!r}")
    v, f = check_mesh(vertices, faces)
    n = v.shape[0]
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 * area * unit normal
    # Triangle by triangle (f.ravel()): the summation order is part of the result's last
    # bits, which the glTF's sparse normal deltas (exact zeros) depend on.
    idx = f.ravel()
    rep = np.repeat(fn, 3, axis=0)
    vn = np.column_stack([np.bincount(idx, weights=rep[:, c], minlength=n)
                          for c in range(3)]).astype(np.float64, copy=False)  # int if no faces
    length = np.linalg.norm(vn, axis=1)
    ok = length > 0
    vn[ok] /= length[ok, None]
    if outward and ok.any():
        used = v[ok]
        if np.mean(np.sum((used - used.mean(axis=0)) * vn[ok], axis=1)) < 0:
            vn = -vn
    vn[~ok] = (0.0, 0.0, 1.0) if isolated == "+z" else 0.0
    return vn


def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``vertices`` as (n, 3) float64 and ``faces`` as (k, 3) int64 triangles indexing them;
    a ValueError names what is wrong (the one check of a triangle mesh)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (k, 3) triangles, got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"face indices must be in 0..{v.shape[0] - 1}")
    return v, f
