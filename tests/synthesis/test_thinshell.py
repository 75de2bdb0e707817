"""Eq. 5: cotangent Laplacian, thin-shell Gram matrix and its cache; the ICT rig."""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.sparse as sp

from lsfcorpus.synthesis.thinshell import (
    cotangent_laplacian,
    thinshell_gram,
    thinshell_gram_cached,
    thinshell_operator,
)


def _grid(n=9, jitter=0.0, rng=None):
    """A planar triangulated grid (z = 0) with optionally jittered interior vertices."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1) * 10.0
    interior = ((x > 0) & (x < n - 1) & (y > 0) & (y < n - 1)).ravel()
    if jitter:
        v[interior, :2] += rng.uniform(-jitter, jitter, (interior.sum(), 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                        np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f, interior


def test_cotangent_weights_on_known_triangles():
    # Right isosceles triangle: angles 90, 45, 45 -> cot 0, 1, 1.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    L = cotangent_laplacian(v, np.array([[0, 1, 2]])).toarray()
    expected = np.array([[-1.0, 0.5, 0.5], [0.5, -0.5, 0.0], [0.5, 0.0, -0.5]])
    np.testing.assert_allclose(L, expected, atol=1e-12)


def test_laplacian_properties_and_linear_precision(rng, mesh):
    v, f = mesh(12, 16)
    L = cotangent_laplacian(v, f)
    assert sp.issparse(L) and L.shape == (len(v), len(v))
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-9)
    assert np.linalg.eigvalsh(L.toarray()).max() < 1e-9  # negative semi-definite
    # On a flat mesh the cotangent Laplacian of a linear field vanishes at interior vertices,
    # even on an irregular triangulation.
    g, gf, interior = _grid(jitter=3.0, rng=rng)
    field = g @ np.array([0.3, -1.2, 0.0]) + 4.0
    np.testing.assert_allclose((cotangent_laplacian(g, gf) @ field)[interior], 0.0, atol=1e-9)
    # Mass-normalised: M^-1 L, the same field, still zero inside.
    Lm = cotangent_laplacian(g, gf, mass=True)
    np.testing.assert_allclose((Lm @ field)[interior], 0.0, atol=1e-9)


def test_gram_matches_dense_definition(rng, toy):
    v, f, deltas, markers = toy
    k_s, k_b = 0.7, 1.9
    G = thinshell_gram(v, f, deltas, markers, k_s, k_b)
    L = cotangent_laplacian(v, f).toarray()
    A = -k_s * L + k_b * L @ L
    free = np.setdiff1d(np.arange(len(v)), markers)
    ABu = np.stack([(A @ d)[free].ravel() for d in deltas], axis=1)  # (3 n_free, b)
    np.testing.assert_allclose(G, ABu.T @ ABu, rtol=1e-10, atol=1e-8)
    assert np.linalg.eigvalsh(G).min() > -1e-9 * np.trace(G)
    np.testing.assert_allclose(thinshell_operator(sp.csr_matrix(L), k_s, k_b).toarray(), A,
                               atol=1e-12)
    # A rigid translation of the whole mesh costs nothing (L·const = 0).
    shift = np.broadcast_to([1.0, -2.0, 0.5], v.shape)[None]
    assert np.abs(thinshell_gram(v, f, shift, markers)).max() < 1e-18 * len(v)


def test_gram_cache_roundtrip(tmp_path, toy):
    v, f, deltas, markers = toy
    G = thinshell_gram_cached(v, f, deltas, markers, 1.0, 2.0, cache_dir=tmp_path)
    files = list(tmp_path.glob("thinshell-*.npz"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns
    again = thinshell_gram_cached(v, f, deltas, markers, 1.0, 2.0, cache_dir=tmp_path)
    np.testing.assert_array_equal(G, again)
    assert files[0].stat().st_mtime_ns == mtime  # read, not rewritten
    thinshell_gram_cached(v, f, deltas, markers[1:], 1.0, 2.0, cache_dir=tmp_path)
    thinshell_gram_cached(v, f, deltas, markers, 1.0, 3.0, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("thinshell-*.npz"))) == 3
    files[0].write_bytes(b"garbage")  # an unreadable cache file is rebuilt
    np.testing.assert_array_equal(
        thinshell_gram_cached(v, f, deltas, markers, 1.0, 2.0, cache_dir=tmp_path), G)


@pytest.mark.shared
def test_ict_laplacian_and_gram_in_seconds(shared_dir, tmp_path):
    from lsfcorpus.io.rig import load_rig

    rig = load_rig(shared_dir / "data" / "ict-facekit", neutral="generic_neutral_mesh.obj",
                   units="cm", cache_dir=tmp_path)
    assert rig.neutral.shape == (26719, 3) and rig.deltas.shape[0] == 53
    markers = np.arange(0, 9400, 157)  # 60 face vertices
    t0 = time.perf_counter()
    L = cotangent_laplacian(rig.neutral, rig.faces)
    t_l = time.perf_counter() - t0
    t0 = time.perf_counter()
    G = thinshell_gram(rig.neutral, rig.faces, rig.deltas, markers, 1.0, 1.0)
    t_g = time.perf_counter() - t0
    print(f"ICT: Laplacian {t_l:.3f} s, G {t_g:.3f} s")
    # Measured ~0.05 s and ~0.2-0.8 s on 2 cores; printed, not asserted (a busy machine).
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-9
    evals = np.linalg.eigvalsh(G)
    assert G.shape == (53, 53) and evals.min() > 0  # every ICT shape bends the free skin
