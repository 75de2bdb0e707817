"""The one vertex-normals function: area weighting, winding, isolated vertices, outward."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lsfcorpus.io.mesh import vertex_normals


def _loop_reference(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted normals the slow, obvious way: per vertex, sum area x unit normal."""
    out = np.zeros_like(v)
    for tri in f:
        a, b, c = v[tri]
        cross = np.cross(b - a, c - a)
        area = 0.5 * np.linalg.norm(cross)
        if area > 0:
            out[tri] += area * cross / np.linalg.norm(cross)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.zeros_like(out), where=length > 0)


def test_area_weighting():
    """A corner shared by a big triangle in the xy plane (normal +z, area 8) and a small
    one in the yz plane (normal +x, area 0.5): the normal leans 16:1 towards +z."""
    v = np.array([[0.0, 0, 0], [4, 0, 0], [0, 4, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 1, 2], [0, 3, 4]])
    n = vertex_normals(v, f)
    np.testing.assert_allclose(n[0], np.array([0.5, 0, 8]) / np.hypot(0.5, 8))
    np.testing.assert_allclose(n[1], [0, 0, 1])
    np.testing.assert_allclose(n[4], [1, 0, 0])


def test_equals_the_loop_on_a_random_mesh():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3))
    f = np.array([rng.choice(40, 3, replace=False) for _ in range(120)])
    np.testing.assert_allclose(vertex_normals(v, f), _loop_reference(v, f), atol=1e-12)


def test_winding_gives_the_side():
    """Without ``outward`` the faces' winding is kept: reversing it negates every normal."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(vertex_normals(v, f[:, ::-1]), -n, atol=1e-12)
    # an open patch: half the sphere, wound inwards, stays inwards
    cap = f[(v[f].mean(axis=1)[:, 2] > 0)][:, ::-1]
    used = np.unique(cap)
    assert (np.sum(vertex_normals(v, cap)[used] * v[used], axis=1) < 0).all()


def test_outward_flips_an_inward_closed_mesh():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    for faces in (f, f[:, ::-1]):
        n = vertex_normals(v, faces, outward=True)
        assert (np.sum(n * radial, axis=1) > 0.99).all()
    # shifted off the origin: "outward" is away from the mesh's own centroid
    n = vertex_normals(v + np.array([300.0, -200, 10]), f[:, ::-1], outward=True)
    assert (np.sum(n * radial, axis=1) > 0.99).all()
    # a mesh wound outwards already is left as it is
    np.testing.assert_array_equal(vertex_normals(v, f, outward=True), vertex_normals(v, f))


@pytest.mark.parametrize("outward", [False, True])
def test_isolated_vertices(outward):
    """A vertex in no triangle, and one only in a zero-area triangle, have no normal: a zero
    row, or +z where a unit normal is required (glTF); the others are unit length."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [7, 7, 7], [2, 2, 2], [3, 3, 3]])
    f = np.array([[0, 1, 2], [4, 4, 5]])  # vertex 3 unused; 4, 5 only in a degenerate face
    zero = vertex_normals(v, f, outward=outward, isolated="zero")
    up = vertex_normals(v, f, outward=outward, isolated="+z")
    np.testing.assert_array_equal(zero[3:], 0.0)
    np.testing.assert_array_equal(up[3:], [[0.0, 0, 1]] * 3)
    np.testing.assert_array_equal(zero[:3], up[:3])
    np.testing.assert_allclose(np.linalg.norm(up, axis=1), 1.0)


def test_no_faces_and_inputs_untouched():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1]])
    f = np.array([[0, 1, 3]])
    v0, f0 = v.copy(), f.copy()
    vertex_normals(v, f, outward=True, isolated="+z")
    np.testing.assert_array_equal(v, v0)
    np.testing.assert_array_equal(f, f0)
    assert (vertex_normals(v, np.zeros((0, 3), dtype=np.int64)) == 0).all()


def test_checks_say_what_they_got():
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"isolated must be 'zero' or '\+z', got 'nan'"):
        vertex_normals(v, [[0, 1, 2]], isolated="nan")
    with pytest.raises(ValueError, match=r"vertices must be \(n, 3\), got \(3, 2\)"):
        vertex_normals(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match=r"faces must be \(k, 3\) triangles, got \(1, 4\)"):
        vertex_normals(v, [[0, 1, 2, 0]])
    with pytest.raises(ValueError, match=r"face indices must be in 0\.\.2"):
        vertex_normals(v, [[0, 1, 3]])
