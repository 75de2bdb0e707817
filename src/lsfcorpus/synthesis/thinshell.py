"""The thin-shell prior of the solve (eq. 5): cotangent Laplacian and the Gram matrix G.

``A = −k_s L + k_b L²`` applied to each blendshape's delta field gives, at every vertex,
the residual of the thin-shell Euler–Lagrange equation (stretching ``k_s``, bending
``k_b``). ``ABu`` keeps the rows of the vertices that carry no marker, and the energy of
a coefficient vector ``X`` is ``||ABu · X||² = Xᵀ G X`` with ``G = ABuᵀ ABu`` (b × b),
computed once per rig and marker map.

Laplacian convention: ``L x_i = Σ_j w_ij (x_j − x_i)`` with the cotangent weights
``w_ij = (cot α_ij + cot β_ij) / 2`` (the angles opposite edge ij), so L is symmetric and
negative semi-definite and ``−k_s L + k_b L²`` is positive semi-definite for k_s, k_b ≥ 0.
By default L is **not** mass-normalised (the cotangent weights are dimensionless, so
``L d`` and ``L² d`` are both in mm and k_s, k_b are plain weights). ``mass=True`` gives
``M⁻¹ L`` with the lumped barycentric vertex areas (then ``k_b / k_s`` is a squared
length in mm²). Triangles with (near) zero area contribute nothing.

The whole computation is exact (every vertex, as the equation says) and cheap: sparse
products with the (n, 3b) delta matrix. On the ICT rig (26,719 vertices, 53 shapes) it
takes well under a second (see tests/synthesis/test_thinshell.py).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from lsfcorpus.io.atomic import atomic_path
from lsfcorpus.io.mesh import check_mesh

__all__ = [
    "cotangent_laplacian",
    "gram_cache_key",
    "thinshell_gram",
    "thinshell_gram_cached",
    "thinshell_operator",
]

_CACHE_VERSION = "thinshell-gram-1"


def cotangent_laplacian(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    mass: bool = False,
) -> sp.csr_matrix:
    """Cotangent Laplacian of a triangle mesh (module docstring for the convention).

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Vertex positions, mm.
    faces : ndarray of int, shape (k, 3)
        Triangles, 0-based.
    mass : bool
        Return ``M⁻¹ L`` (lumped barycentric areas, mm²) instead of ``L``. Vertices in no
        face (zero area) get zero rows.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        Symmetric negative semi-definite with zero row sums (``mass=False``).

    Examples
    --------
    >>> import numpy as np
    >>> v = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> L = cotangent_laplacian(v, np.array([[0, 1, 2]]))
    >>> np.round(L.toarray(), 3).tolist()[0]
    [-1.0, 0.5, 0.5]
    """
    v, f = check_mesh(vertices, faces)
    n = v.shape[0]
    i, j, k = f[:, 0], f[:, 1], f[:, 2]
    rows, cols, vals = [], [], []
    cross = np.cross(v[j] - v[i], v[k] - v[i])
    dbl_area = np.linalg.norm(cross, axis=1)
    # Relative degeneracy test: |e1 x e2| against |e1| |e2|.
    for a, b, c in ((i, j, k), (j, k, i), (k, i, j)):
        # Angle at c, opposite edge (a, b).
        ea, eb = v[a] - v[c], v[b] - v[c]
        dot = np.einsum("ij,ij->i", ea, eb)
        scale = np.linalg.norm(ea, axis=1) * np.linalg.norm(eb, axis=1)
        ok = dbl_area > 1e-12 * np.maximum(scale, 1e-300)
        cot = np.where(ok, dot / np.where(ok, dbl_area, 1.0), 0.0)
        w = 0.5 * cot
        rows += [a, b]
        cols += [b, a]
        vals += [w, w]
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    w = np.concatenate(vals)
    W = sp.coo_matrix((w, (r, c)), shape=(n, n)).tocsr()
    W.sum_duplicates()
    L = W - sp.diags(np.asarray(W.sum(axis=1)).ravel())
    if mass:
        area = np.zeros(n)
        np.add.at(area, f.ravel(), np.repeat(dbl_area / 6.0, 3))
        inv = np.where(area > 0, 1.0 / np.where(area > 0, area, 1.0), 0.0)
        L = sp.diags(inv) @ L
    return sp.csr_matrix(L)


def thinshell_operator(L: sp.spmatrix, k_s: float, k_b: float) -> sp.csr_matrix:
    """``A = −k_s L + k_b L²`` (eq. 5), sparse (n, n)."""
    if k_s < 0 or k_b < 0 or (k_s == 0 and k_b == 0):
        raise ValueError(f"need k_s, k_b >= 0, not both 0; got k_s={k_s}, k_b={k_b}")
    L = sp.csr_matrix(L)
    return sp.csr_matrix(-k_s * L + k_b * (L @ L))


def thinshell_gram(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    marker_vertices: np.ndarray,
    k_s: float = 1.0,
    k_b: float = 1.0,
    *,
    mass: bool = False,
) -> np.ndarray:
    """Gram matrix of the thin-shell energy, ``G = ABuᵀ ABu`` (eq. 5).

    Parameters
    ----------
    neutral : ndarray, shape (n, 3)
        Neutral mesh ``B0``, mm.
    faces : ndarray of int, shape (k, 3)
        Triangles.
    deltas : ndarray, shape (b, n, 3)
        Blendshape deltas ``B1..Bb`` (shape − neutral), mm.
    marker_vertices : ndarray of int, shape (m,)
        Vertices carrying a marker (``V``); their rows are dropped.
    k_s, k_b : float
        Stretching and bending weights.
    mass : bool
        Use the mass-normalised Laplacian (see :func:`cotangent_laplacian`).

    Returns
    -------
    G : ndarray, shape (b, b)
        Symmetric positive semi-definite; ``Xᵀ G X`` is the thin-shell energy of the
        deformation ``Σ_j X_j B_j`` at the vertices without markers (mm² with
        ``mass=False``).
    """
    v, f = check_mesh(neutral, faces)
    d = np.asarray(deltas, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != v.shape:
        raise ValueError(f"deltas must be (b, {v.shape[0]}, 3), got {d.shape}")
    mv = np.asarray(marker_vertices, dtype=np.int64).ravel()
    if mv.size and (mv.min() < 0 or mv.max() >= v.shape[0]):
        raise ValueError(f"marker vertices must be in 0..{v.shape[0] - 1}")
    if k_s < 0 or k_b < 0 or (k_s == 0 and k_b == 0):
        raise ValueError(f"need k_s, k_b >= 0, not both 0; got k_s={k_s}, k_b={k_b}")
    b, n = d.shape[:2]
    L = cotangent_laplacian(v, f, mass=mass)
    Dmat = np.ascontiguousarray(d.transpose(1, 0, 2).reshape(n, 3 * b))  # (n, 3b)
    LD = L @ Dmat
    AD = -k_s * LD + k_b * (L @ LD)  # A·B without forming L² (same numbers, cheaper)
    free = np.ones(n, dtype=bool)
    free[mv] = False
    ADu = AD[free]  # ABu: (n_free, 3b), column 3j + c is coordinate c of shape j
    G = np.zeros((b, b))
    for c in range(3):
        Xc = np.ascontiguousarray(ADu[:, c::3])
        G += Xc.T @ Xc
    return 0.5 * (G + G.T)


def _hash_array(h: Any, a: np.ndarray, dtype: type) -> None:
    arr = np.ascontiguousarray(np.asarray(a, dtype=dtype))
    h.update(f"{arr.dtype.str}{arr.shape}".encode())
    h.update(arr.tobytes())


def gram_cache_key(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    marker_vertices: np.ndarray,
    k_s: float,
    k_b: float,
    mass: bool = False,
) -> str:
    """Content hash (hex) of everything G depends on."""
    h = hashlib.sha256()
    h.update(f"{_CACHE_VERSION}|{float(k_s)!r}|{float(k_b)!r}|{bool(mass)}".encode())
    _hash_array(h, neutral, np.float64)
    _hash_array(h, faces, np.int64)
    _hash_array(h, deltas, np.float64)
    _hash_array(h, np.asarray(marker_vertices).ravel(), np.int64)
    return h.hexdigest()


def thinshell_gram_cached(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    marker_vertices: np.ndarray,
    k_s: float = 1.0,
    k_b: float = 1.0,
    *,
    cache_dir: str | Path,
    mass: bool = False,
) -> np.ndarray:
    """:func:`thinshell_gram`, cached as ``cache_dir/thinshell-<hash>.npz``.

    The key is a content hash of (neutral, faces, deltas, marker vertices, k_s, k_b,
    mass); the file also stores the key and is only used when it matches. Written
    atomically (best effort); an unreadable cache file is rebuilt. The workflow's thinshell
    rule writes G as its output too: the cache is what lets actors, studies and the
    one-take ``synthesise`` command that share a rig and a marker map compute it once.
    """
    key = gram_cache_key(neutral, faces, deltas, marker_vertices, k_s, k_b, mass)
    path = Path(cache_dir) / f"thinshell-{key[:32]}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return np.array(z["G"], dtype=np.float64)
        except (OSError, ValueError, KeyError):
            pass
    G = thinshell_gram(neutral, faces, deltas, marker_vertices, k_s, k_b, mass=mass)
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, G=G, key=np.array(key))
    except OSError:
        pass  # the cache only saves time: a full or read-only cache folder is not an error
    return G
