"""Shaded renders of the avatar: the same frame solved in each mode, side by side.

Like the paper's fig. 2, with the measured numbers under each panel. Pure matplotlib
(Agg): per-face Lambert shading, back faces culled, painter's-algorithm depth order. The
mesh is assumed Y-up and facing +Z (the ICT rig and most OBJ heads); ``view`` turns it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from lsfcorpus.io.atomic import atomic_path

__all__ = ["posed_vertices", "render_modes", "view_rotation"]

_SKIN = np.array([0.86, 0.72, 0.62])


def view_rotation(elev_deg: float = 0.0, azim_deg: float = 0.0) -> np.ndarray:
    """Rotation taking rig coordinates to view coordinates (x right, y up, z to the viewer).

    ``azim_deg`` turns the head about its vertical (Y) axis (positive: the head turns to
    its left, showing its right cheek), then ``elev_deg`` tilts it about X (positive: seen
    from above).
    """
    a, e = np.radians(azim_deg), np.radians(elev_deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return Rx @ Ry


def posed_vertices(neutral: np.ndarray, deltas: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """``B0 + Σ_j X_j B_j``: (n, 3) from neutral (n, 3), deltas (b, n, 3), coeffs (b,)."""
    x = np.asarray(coeffs, dtype=np.float64).ravel()
    if x.shape[0] != deltas.shape[0] or not np.isfinite(x).all():
        raise ValueError(f"coeffs must be {deltas.shape[0]} finite numbers, got {x.shape}")
    return np.asarray(neutral, dtype=np.float64) + np.tensordot(x, deltas, axes=1)


def _orientation(v: np.ndarray, f: np.ndarray) -> float:
    """+1 if the faces are wound outwards overall, -1 if inwards (neutral mesh)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    c = v[f].mean(axis=1) - v[np.unique(f)].mean(axis=0)
    return 1.0 if np.sum(n * c) >= 0 else -1.0


def _draw(ax, v: np.ndarray, f: np.ndarray, sign: float, light: np.ndarray) -> None:
    tri = v[f]  # (k, 3, 3) view coordinates
    n = sign * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    keep = (n[:, 2] > 0) & (norm > 0)  # facing the viewer
    tri, n, norm = tri[keep], n[keep], norm[keep]
    n = n / norm[:, None]
    shade = 0.25 + 0.75 * np.clip(n @ light, 0.0, 1.0)
    colours = np.clip(shade[:, None] * _SKIN, 0, 1)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # far first
    coll = PolyCollection(tri[order, :, :2], facecolors=colours[order],
                          edgecolors=colours[order], linewidths=0.15, antialiased=False)
    ax.add_collection(coll)


def render_modes(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    coeffs: Mapping[str, np.ndarray],
    captions: Mapping[str, str],
    path: str | Path,
    *,
    view: tuple[float, float] = (0.0, 0.0),
    face_subset: np.ndarray | None = None,
    title: str | None = None,
    panel_size_in: float = 3.2,
    dpi: int = 110,
    order: Sequence[str] | None = None,
) -> Path:
    """Render the avatar posed by each mode's coefficients, side by side, to a PNG.

    Parameters
    ----------
    neutral : ndarray, shape (n, 3)
        Rig neutral, mm.
    faces : ndarray of int, shape (k, 3)
        Triangles.
    deltas : ndarray, shape (b, n, 3)
        Blendshape deltas, mm.
    coeffs : mapping mode -> ndarray (b,)
        The coefficients of one frame per mode (e.g. the peak frame).
    captions : mapping mode -> str
        Text under each panel (e.g. the mode and its measured numbers; may hold newlines).
    path : str or Path
        Output PNG, written atomically.
    view : (elev_deg, azim_deg)
        See :func:`view_rotation`.
    face_subset : ndarray of int or bool, optional
        Faces to draw (e.g. drop the back of the head to save time); default all.
    title : str, optional
        Figure title.
    panel_size_in, dpi
        Panel size in inches and resolution.
    order : sequence of str, optional
        Panel order; default the order of ``coeffs``.

    Returns
    -------
    Path
        ``path``.
    """
    v0 = np.asarray(neutral, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    d = np.asarray(deltas, dtype=np.float64)
    if face_subset is not None:
        f = f[np.asarray(face_subset)]
    modes = list(order) if order is not None else list(coeffs)
    if not modes:
        raise ValueError("no modes to render")
    R = view_rotation(*view)
    sign = _orientation(v0, f)
    light = np.array([-0.35, 0.45, 1.0])
    light /= np.linalg.norm(light)
    posed = {m: posed_vertices(v0, d, coeffs[m]) @ R.T for m in modes}
    # One frame for every panel, from the neutral (a wild solve, e.g. unregularised least
    # squares, is clipped by the panel instead of shrinking all the others).
    ref = (v0 @ R.T)[np.unique(f)]
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    pad = 0.06 * float(np.max(hi - lo))
    n_lines = max(str(captions.get(m, m)).count("\n") + 1 for m in modes)
    fig = Figure(figsize=(panel_size_in * len(modes),
                          panel_size_in * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9)
                          + 0.18 * n_lines + (0.35 if title else 0.0)), dpi=dpi)
    for k, m in enumerate(modes):
        ax = fig.add_subplot(1, len(modes), k + 1)
        _draw(ax, posed[m], f, sign, light)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_autoscale_on(False)
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(False)
        ax.set_xlabel(str(captions.get(m, m)), fontsize=8, family="monospace")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
