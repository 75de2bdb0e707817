"""Marker-map proposal: Umeyama from correspondences, automatic coarse alignment."""

from __future__ import annotations

import numpy as np
import pytest

from lsfcorpus.errors import InputError
from lsfcorpus.io.mesh import vertex_normals
from lsfcorpus.synthesis.mapping import (
    _axis_angle,
    _icp_rigid,
    _Surface,
    capture_axes,
    largest_component,
    propose_marker_map,
)
from lsfcorpus.synthesis.stabilise import kabsch


def test_umeyama_recovers_a_similarity(rng, rotations):
    p = rng.normal(size=(10, 3))
    R = rotations(rng)
    Rk, t, s = kabsch(p[None], 1.7 * p @ R.T + [1.0, 2.0, 3.0], with_scale=True)
    assert s[0] == pytest.approx(1.7) and np.allclose(Rk[0], R) and np.allclose(t[0], [1, 2, 3])
    Rm, _, _ = kabsch(p[None], p * [-1, 1, 1], with_scale=True)  # a mirror: still a rotation
    assert np.linalg.det(Rm[0]) == pytest.approx(1.0)


def _markers_on_mesh(rng, rotations, mesh, n=20):
    v, f = mesh(60, 80)
    front = np.nonzero((v[:, 2] > 40) & (np.abs(v[:, 1]) < 80))[0]
    idx = np.sort(rng.choice(front, n, replace=False))
    normals = vertex_normals(v, f, outward=True)
    R = rotations(rng)
    # Markers 3 mm off the skin (marker radius), the capture in its own frame.
    pts = (v[idx] + 3.0 * normals[idx]) @ R.T + rng.uniform(-500, 500, 3)
    return v, f, idx, pts


def test_with_correspondences_recovers_the_vertices(rng, rotations, mesh):
    v, f, idx, pts = _markers_on_mesh(rng, rotations, mesh)
    labels = [f"m{k}" for k in range(len(idx))]
    corr = {labels[k]: int(idx[k]) for k in (0, 7, 13, 19)}
    rows, rep = propose_marker_map(pts * 1.1, labels, v, f, correspondences=corr)
    assert rep["method"] == "correspondences"
    # The 3 mm marker offset makes the face look a little larger than its skin.
    assert rep["scale"] == pytest.approx(1 / 1.1, rel=0.05)
    assert (rows["vertex"].to_numpy() == idx).mean() >= 0.9
    assert list(rows.columns) == ["marker", "vertex", "role", "distance_mm"]


def test_automatic_alignment_recovers_the_vertices(rng, rotations, mesh):
    v, f, idx, pts = _markers_on_mesh(rng, rotations, mesh)
    labels = [f"m{k}" for k in range(len(idx))]
    rows, rep = propose_marker_map(pts, labels, v, f, marker_offset_mm=3.0)
    assert rep["method"] == "automatic"
    assert (rows["vertex"].to_numpy() == idx).mean() >= 0.9
    assert rep["median_mm"] < 4.0  # markers sit 3 mm off the skin
    assert rep["inside_mm"] < 0.5
    assert rep["runner_up_cost"] is None or rep["runner_up_cost"] > rep["cost"]


def test_rigid_icp_of_many_starts_fits_each_as_if_alone(rng, rotations, mesh):
    """The coarse search runs its ~1,500 starts as one batch: each start converges (or not)
    as it would alone, and a start near the true pose lands on it (3 mm off the skin)."""
    v, f, idx, _ = _markers_on_mesh(rng, rotations, mesh)
    normals = vertex_normals(v, f, outward=True)
    surf = _Surface(v, normals, np.arange(len(v)))
    p = v[idx] + 3.0 * normals[idx]  # the true pose is the identity
    starts = [(_axis_angle(rng.normal(size=3), a), rng.normal(scale=s, size=3))
              for a, s in ((0.05, 2.0), (0.1, 4.0), (2.5, 30.0), (0.0, 0.0), (1.0, 10.0))]
    R0, t0 = np.array([r for r, _ in starts]), np.array([t for _, t in starts])
    R, t, cost = _icp_rigid(p, surf, 1.0, R0, t0, n_iter=40, trim=0.9, offset=3.0)
    for k in range(len(starts)):
        Rk, tk, ck = _icp_rigid(p, surf, 1.0, R0[k:k + 1], t0[k:k + 1], n_iter=40, trim=0.9,
                                offset=3.0)
        assert np.allclose(Rk[0], R[k], atol=1e-9) and np.allclose(tk[0], t[k], atol=1e-7)
        assert ck[0] == pytest.approx(cost[k], abs=1e-9)
    for k in (0, 1, 3):  # near the truth: back on it
        assert np.abs(R[k] - np.eye(3)).max() < 1e-3 and np.abs(t[k]).max() < 0.1, k
        assert cost[k] < 0.05
    assert cost[2] > 1.0  # turned by 143°: a wrong local fit, and it costs more


def test_roles_and_errors(rng, rotations, mesh):
    v, f, idx, pts = _markers_on_mesh(rng, rotations, mesh, n=6)
    labels = ["root-1", "head_L", "forehead_C", "a", "b", "c"]
    corr = {lab: int(i) for lab, i in zip(labels[2:], idx[2:], strict=True)}
    rows, _ = propose_marker_map(pts, labels, v, f, correspondences=corr)
    assert list(rows["role"]) == ["head", "head", "face", "face", "face", "face"]
    rows, _ = propose_marker_map(pts, labels, v, f, correspondences=corr, head_labels=["a"])
    assert list(rows["role"]).count("head") == 1
    with pytest.raises(InputError, match="at least 3"):
        propose_marker_map(pts, labels, v, f, correspondences={"a": 1, "b": 2})
    with pytest.raises(InputError, match="unknown markers"):
        propose_marker_map(pts, labels, v, f, correspondences={"zz": 1, "a": 2, "b": 3})
    bad = pts.copy()
    bad[4] = np.nan
    with pytest.raises(InputError, match="no neutral position"):
        propose_marker_map(bad, labels, v, f)


def test_largest_component_drops_separate_parts(mesh):
    v, f = mesh()
    v2 = np.vstack([v, v[:3] + 500.0])
    f2 = np.vstack([f, [[len(v), len(v) + 1, len(v) + 2]]])
    np.testing.assert_array_equal(largest_component(f2, len(v2)), np.unique(f))



def test_capture_axes_are_read_off_the_markers(rng, rotations, mesh):
    """Front: the way the face patch bulges; up: towards the head markers (above the face),
    whatever the lab's axes."""
    v, f = mesh(60, 80)  # front +z, up +y
    front_v = np.nonzero((v[:, 2] > 40) & (np.abs(v[:, 1]) < 80))[0]
    idx = rng.choice(front_v, 20, replace=False)
    face0 = v[idx] + 3.0 * vertex_normals(v, f, outward=True)[idx]
    head0 = face0.mean(axis=0) + np.array([[-40.0, 110, -30], [40, 110, -30], [0, 130, -60]])
    for _ in range(3):
        R, t = rotations(rng), rng.uniform(-500, 500, 3)
        front, up = capture_axes(face0 @ R.T + t, head0 @ R.T + t)
        assert front @ (R @ [0, 0, 1.0]) > np.cos(np.radians(15))
        assert up @ (R @ [0, 1.0, 0]) > np.cos(np.radians(15)) and abs(front @ up) < 1e-9
        front2, up2 = capture_axes(face0 @ R.T + t, None)
        assert np.allclose(front2, front) and up2 is None


def test_a_fit_against_the_prior_is_flagged(rng, rotations, mesh):
    """Told the rig faces -z (it faces +z): the true fit is against the prior, the kept one
    costs more, and the report says so (no head markers: the prior is the front alone)."""
    v, f, idx, pts = _markers_on_mesh(rng, rotations, mesh)
    labels = [f"m{k}" for k in range(len(idx))]
    _, rep = propose_marker_map(pts, labels, v, f, marker_offset_mm=3.0)
    assert rep["prior_ok"] and rep["up_angle_deg"] is None and rep["warnings"] == []
    assert rep["front_angle_deg"] < 30
    rows2, rep2 = propose_marker_map(pts, labels, v, f, marker_offset_mm=3.0,
                                     rig_front=(0.0, 0.0, -1.0))
    assert rep2["cost"] > rep["cost"] and rep2["cost_against_prior"] == pytest.approx(rep["cost"])
    assert rep2["warnings"][0].startswith(f"the lowest-cost fit (cost {rep['cost']:.2f}) is "
                                          "turned against the up/front prior (face ")
    assert (rows2["vertex"].to_numpy() == idx).mean() < 0.5
    with pytest.raises(InputError, match="rig_up/rig_front"):
        propose_marker_map(pts, labels, v, f, rig_up=(0.0, 0.0, 2.0))
