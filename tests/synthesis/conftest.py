"""Synthetic meshes, rigs and motions shared by the synthesis tests."""

from __future__ import annotations

import numpy as np
import pytest


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform random proper rotation(s): (3, 3), or (n, 3, 3)."""
    k = 1 if n is None else n
    q, r = np.linalg.qr(rng.normal(size=(k, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q[0] if n is None else q


def head_mesh(n_lat: int = 24, n_lon: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """An open ellipsoidal 'head' (mm, Y up, facing +Z) with a nose bump; (v, faces)."""
    th = np.linspace(0.12 * np.pi, 0.88 * np.pi, n_lat)  # from the top down
    ph = np.linspace(-np.pi, np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    x = 75 * np.sin(T) * np.sin(P)
    y = 110 * np.cos(T)
    z = 95 * np.sin(T) * np.cos(P)
    nose = 25 * np.exp(-((P / 0.25) ** 2 + ((T - 0.55 * np.pi) / 0.12) ** 2))
    z = z + nose * np.sin(T)
    v = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    idx = np.arange(n_lat * n_lon).reshape(n_lat, n_lon)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                            np.stack([b, c, d], -1).reshape(-1, 3)])
    return v, faces.astype(np.int64)


def toy_rig(rng: np.random.Generator, n_shapes: int = 8, n_markers: int = 24):
    """(neutral, faces, deltas (b, n, 3), marker_vertices (m,)): smooth bump shapes."""
    v, f = head_mesh()
    front = np.nonzero(v[:, 2] > 30)[0]
    centres = v[rng.choice(front, n_shapes, replace=False)]
    dist = np.linalg.norm(v[None] - centres[:, None], axis=2)
    amp = np.exp(-((dist / 30.0) ** 2))
    dirs = rng.normal(size=(n_shapes, 1, 3))
    deltas = 8.0 * amp[..., None] * dirs / np.linalg.norm(dirs, axis=2, keepdims=True)
    markers = np.sort(rng.choice(front, n_markers, replace=False))
    return v, f, deltas, markers


@pytest.fixture
def toy(rng):
    """A toy rig: see :func:`toy_rig`."""
    return toy_rig(rng)


@pytest.fixture
def rotations():
    """The :func:`random_rotation` function."""
    return random_rotation


@pytest.fixture
def mesh():
    """The :func:`head_mesh` function."""
    return head_mesh
