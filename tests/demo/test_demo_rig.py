"""The procedural demo avatar: counts, names, mesh validity, localised mirrored shapes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lsfcorpus.demo import rig as demo_rig
from lsfcorpus.demo.captures import DEMO_MARKERS, demo_marker_map
from lsfcorpus.demo.rig import MIRROR, SHAPE_NAMES, build_demo_rig, demo_skull_mask
from lsfcorpus.io.rig import load_rig

# Apple ARKit's 52 blendshape names (ARFaceAnchor.BlendShapeLocation).
ARKIT = {
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft",
    "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft", "eyeSquintRight",
    "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft", "mouthFrownRight", "mouthFunnel",
    "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft",
    "mouthPressRight", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper",
    "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight",
    "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight", "tongueOut",
}  # fmt: skip

REQUIRED = [
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
    "browOuterUp_R", "eyeBlink_L", "eyeBlink_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L",
    "eyeWide_R", "cheekSquint_L", "cheekSquint_R", "cheekPuff_L", "cheekPuff_R",
    "noseSneer_L", "noseSneer_R", "mouthSmile_L", "mouthSmile_R", "mouthFrown_L",
    "mouthFrown_R", "mouthStretch_L", "mouthStretch_R", "mouthDimple_L", "mouthDimple_R",
    "mouthPress_L", "mouthPress_R", "mouthUpperUp_L", "mouthUpperUp_R", "mouthLowerDown_L",
    "mouthLowerDown_R", "mouthPucker", "mouthFunnel", "mouthRollLower", "mouthRollUpper",
    "mouthShrugLower", "mouthShrugUpper", "jawOpen", "jawForward", "jawLeft", "jawRight",
]  # fmt: skip


@pytest.fixture(scope="module")
def demo():
    return build_demo_rig()


def _arkit(name: str) -> str:
    """ICT ``browDown_L`` -> ARKit ``browDownLeft``; ICT splits browInnerUp/cheekPuff by side."""
    base = name.removesuffix("_L").removesuffix("_R")
    if base in ("browInnerUp", "cheekPuff"):
        return base
    return base + ("Left" if name.endswith("_L") else "Right" if name.endswith("_R") else "")


def test_counts_names_and_size(demo):
    neutral, faces, deltas = demo
    assert neutral.shape[0] >= 2000 and neutral.shape[1] == 3 and neutral.dtype == np.float64
    assert faces.dtype == np.int64 and faces.shape[1] == 3
    assert len(deltas) >= 30 and tuple(deltas) == SHAPE_NAMES
    assert all(_arkit(n) in ARKIT for n in deltas), [n for n in deltas if _arkit(n) not in ARKIT]
    assert set(REQUIRED) <= set(deltas)
    width, height, depth = neutral.max(0) - neutral.min(0)
    assert 13.0 < width < 17.0 and 20.0 < height < 26.0 and 17.0 < depth < 24.0


def test_mesh_is_clean_and_manifold(demo):
    from scipy.spatial import cKDTree

    neutral, faces, _ = demo
    assert len(cKDTree(neutral).query_pairs(1e-3)) == 0  # no duplicate vertices
    assert np.array_equal(np.unique(faces), np.arange(len(neutral)))  # every vertex used
    tri = neutral[faces]
    e = [tri[:, (k + 1) % 3] - tri[:, k] for k in range(3)]
    cos = [np.sum(-e[k - 1] * e[k], 1) / np.linalg.norm(e[k - 1], axis=1)
           / np.linalg.norm(e[k], axis=1) for k in range(3)]
    angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert angles.min() > 1.0  # no degenerate triangle: cotangent weights stay finite
    # Directed edges: each appears once; an undirected edge has 1 or 2 faces, opposite ways.
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)  # consistent orientation
    und, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert counts.max() == 2
    boundary = und[counts == 1]
    # The only boundary is the mouth slit: one loop around the lip line.
    loop_vertices = np.unique(boundary)
    assert len(boundary) == len(loop_vertices) and 10 < len(boundary) < 100
    assert np.all(np.abs(neutral[loop_vertices, 1] - demo_rig.LIP_Y) < 0.2)
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    assert 2500.0 < volume < 5000.0  # outward normals, a head-sized volume (cm³)


def test_cotangent_weights_finite(demo):
    neutral, faces, _ = demo
    tri = neutral[faces]
    cots = []
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cots.append(np.sum(a * b, 1) / np.linalg.norm(np.cross(a, b), axis=1))
    cots = np.concatenate(cots)
    assert np.isfinite(cots).all() and np.abs(cots).max() < 60.0


def test_mirror_symmetry(demo):
    neutral, _, deltas = demo
    flip = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(neutral[MIRROR] * flip, neutral, atol=1e-12)
    for name in SHAPE_NAMES:
        if name.endswith("_L"):
            other = deltas[name[:-2] + "_R"]
            np.testing.assert_allclose(other[MIRROR] * flip, deltas[name], atol=1e-12)
        elif name in ("mouthLeft", "jawLeft"):
            other = deltas[name.replace("Left", "Right")]
            np.testing.assert_allclose(other[MIRROR] * flip, deltas[name], atol=1e-12)
    # Left shapes act on the left (+X) side.
    for name in ("browDown_L", "mouthSmile_L", "eyeBlink_L", "noseSneer_L"):
        mag = np.linalg.norm(deltas[name], axis=1)
        assert neutral[mag.argmax(), 0] > 0


def test_shapes_are_localised_and_skull_is_rigid(demo):
    neutral, _, deltas = demo
    skull = demo_skull_mask()
    assert 0.3 < skull.mean() < 0.7
    # The skull is the back and top of the head.
    assert neutral[skull, 2].mean() < 0 and neutral[~skull, 2].min() > 0.5
    for name, d in deltas.items():
        mag = np.linalg.norm(d, axis=1) * 10.0  # mm
        assert np.all(d[skull] == 0.0), name
        assert 2.0 <= mag.max() <= 15.0, (name, mag.max())
        assert (mag > 0.1 * mag.max()).mean() < 0.2, name  # local, not global
    head = [v for _, v, role in DEMO_MARKERS if role == "head"]
    assert len(head) in (3, 4) and skull[head].all()


def test_shapes_distinguishable_from_markers(demo):
    _, _, deltas = demo
    face = demo_marker_map().face().vertices
    basis = np.stack([deltas[n][face].ravel() for n in SHAPE_NAMES], axis=1)
    basis /= np.linalg.norm(basis, axis=0)
    sv = np.linalg.svd(basis, compute_uv=False)
    assert np.linalg.matrix_rank(basis, tol=1e-3) == len(SHAPE_NAMES)
    assert sv[-1] > 1e-3
    # No two shapes are the same up to scale.
    gram = basis.T @ basis
    np.fill_diagonal(gram, 0.0)
    assert np.abs(gram).max() < 0.99


def test_deterministic_without_cache(demo):
    fresh = demo_rig._build.__wrapped__()
    np.testing.assert_array_equal(fresh[0], demo[0])
    np.testing.assert_array_equal(fresh[1], demo[1])


def test_write_and_reload_through_io(tmp_path, demo):
    neutral, faces, deltas = demo
    paths = demo_rig.write_demo_rig(tmp_path / "rig")
    assert paths[0].name == "neutral.obj" and len(paths) == 1 + len(SHAPE_NAMES)
    assert [p.stem for p in paths[1:]] == list(SHAPE_NAMES)
    loaded = load_rig(tmp_path / "rig", units="cm")
    assert loaded.shape_names == tuple(sorted(SHAPE_NAMES))
    np.testing.assert_allclose(loaded.neutral, neutral * 10.0, rtol=1e-8, atol=1e-7)
    np.testing.assert_array_equal(loaded.faces, faces)
    for k, name in enumerate(loaded.shape_names):
        np.testing.assert_allclose(loaded.deltas[k], deltas[name] * 10.0, atol=1e-6)


def test_build_returns_copies(demo):
    neutral, _, deltas = build_demo_rig()
    neutral[:] = 0.0
    deltas["jawOpen"][:] = 1.0
    again = build_demo_rig()
    assert again[0].any() and not np.all(again[2]["jawOpen"] == 1.0)


@pytest.mark.shared
def test_names_match_ict(shared_dir):
    ict = json.loads((shared_dir / "data" / "ict-facekit" / "vertex_indices.json").read_text())
    assert set(SHAPE_NAMES) <= set(ict["expressions"])
