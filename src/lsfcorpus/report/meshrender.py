"""Shaded renders of the avatar: the same frame solved in each mode, side by side.

Like the paper's fig. 2, with the measured numbers under each panel. Pure matplotlib
(Agg): per-face Lambert shading, back faces culled, painter's-algorithm depth order. The
mesh is assumed Y-up and facing +Z (the ICT rig and most OBJ heads); ``view`` turns it.

For moving pictures (:func:`render_frames`, the ELAN preview videos) the same view, light
and skin go through an orthographic z-buffer rasteriser compiled by numba (loaded only
then): Lambert shading of the deformed vertex normals, interpolated per pixel.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from lsfcorpus.io.atomic import atomic_path

__all__ = [
    "contact_frames",
    "frame_box",
    "posed_vertices",
    "render_contact_sheet",
    "render_frames",
    "render_marker_map",
    "render_modes",
    "vertex_errors",
    "view_rotation",
]

_SKIN = np.array([0.86, 0.72, 0.62])
_BACKGROUND = np.array([0.16, 0.17, 0.19])


def _light() -> np.ndarray:
    """The key light of every render: from the upper left, in front (unit vector)."""
    light = np.array([-0.35, 0.45, 1.0])
    return light / np.linalg.norm(light)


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


def _draw(ax, v: np.ndarray, f: np.ndarray, sign: float, light: np.ndarray,
          face_rgb: np.ndarray | None = None) -> None:
    """Draw the faces seen from +Z, Lambert-shaded skin, or ``face_rgb`` (k, 3) per face
    (an error map: lightly shaded so the colour stays readable)."""
    tri = v[f]  # (k, 3, 3) view coordinates
    n = sign * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    keep = (n[:, 2] > 0) & (norm > 0)  # facing the viewer
    tri, n, norm = tri[keep], n[keep], norm[keep]
    n = n / norm[:, None]
    lambert = np.clip(n @ light, 0.0, 1.0)
    if face_rgb is None:
        colours = np.clip((0.25 + 0.75 * lambert)[:, None] * _SKIN, 0, 1)
    else:
        colours = np.clip((0.6 + 0.4 * lambert)[:, None] * face_rgb[keep], 0, 1)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # far first
    coll = PolyCollection(tri[order, :, :2], facecolors=colours[order],
                          edgecolors=colours[order], linewidths=0.15, antialiased=False)
    ax.add_collection(coll)


def _bare_axes(ax, lo: Sequence[float], hi: Sequence[float]) -> None:
    """Fix a panel to the box ``lo``–``hi`` at equal aspect, without ticks or frame."""
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_autoscale_on(False)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def vertex_errors(
    neutral: np.ndarray, deltas: np.ndarray, coeffs: Mapping[str, np.ndarray],
    reference: np.ndarray,
) -> dict[str, np.ndarray]:
    """Per-vertex distance (mm, (n,)) of the mesh posed by each mode's coefficients to the
    mesh posed by ``reference`` (e.g. the frame's ground-truth coefficients)."""
    ref = posed_vertices(neutral, deltas, reference)
    return {m: np.linalg.norm(posed_vertices(neutral, deltas, c) - ref, axis=1)
            for m, c in coeffs.items()}


#: PNG text key holding the smallest font of a figure in image pixels (the report's check
#: that the numbers are legible at the size it shows them).
FONT_PX_KEY = "lsfcorpus-min-font-px"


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
    errors: Mapping[str, np.ndarray] | None = None,
    error_label: str = "per-vertex error (mm)",
    font_px: float | None = None,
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
    errors : mapping mode -> ndarray (n,), optional
        Per-vertex errors (:func:`vertex_errors`): a second row of panels colours each face
        by its vertices' mean error, on one colour scale shared by every mode (up to the
        median mode's 99th percentile; beyond it saturates).
    error_label : str
        Label of that colour scale.
    font_px : float, optional
        Size of the captions in image pixels (default 8 pt); recorded in the PNG's text
        (``FONT_PX_KEY``) with the smallest font used.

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
    light = _light()
    posed = {m: posed_vertices(v0, d, coeffs[m]) @ R.T for m in modes}
    # One frame for every panel, from the neutral (a wild solve, e.g. unregularised least
    # squares, is clipped by the panel instead of shrinking all the others).
    ref = (v0 @ R.T)[np.unique(f)]
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    pad = 0.06 * float(np.max(hi - lo))
    n_lines = max(str(captions.get(m, m)).count("\n") + 1 for m in modes)
    pt = 8.0 if font_px is None else font_px * 72.0 / dpi
    line_in = 1.45 * pt / 72.0
    panel_h = panel_size_in * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9)
    rows = 1 if errors is None else 2
    fig = Figure(figsize=(panel_size_in * len(modes),
                          rows * panel_h + line_in * n_lines + (0.35 if title else 0.0)
                          + (0.5 if errors is not None else 0.0)), dpi=dpi,
                 layout="constrained" if errors is not None else None)
    box = ((lo[0] - pad, lo[1] - pad), (hi[0] + pad, hi[1] + pad))
    axes = fig.subplots(rows, len(modes), squeeze=False)
    for k, m in enumerate(modes):
        _draw(axes[0, k], posed[m], f, sign, light)
        _bare_axes(axes[0, k], *box)
        axes[rows - 1, k].set_xlabel(str(captions.get(m, m)), fontsize=pt)
    if errors is not None:
        from matplotlib import colormaps
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        face_err = {m: np.asarray(errors[m], dtype=np.float64)[f].mean(axis=1) for m in modes}
        # The scale ends at the median mode's 99th percentile: a wild mode (unbounded least
        # squares) saturates instead of darkening every other panel.
        top = float(np.median([np.percentile(e, 99) for e in face_err.values()]))
        norm = Normalize(0.0, max(top, 1e-9))
        cmap = colormaps["viridis"]
        for k, m in enumerate(modes):
            _draw(axes[1, k], posed[m], f, sign, light, cmap(norm(face_err[m]))[:, :3])
            _bare_axes(axes[1, k], *box)
        bar = fig.colorbar(ScalarMappable(norm, cmap), ax=axes[1, :], orientation="horizontal",
                           shrink=0.5, aspect=40, extend="max")
        bar.set_label(error_label, fontsize=pt)
        bar.ax.tick_params(labelsize=pt)
    if title:
        fig.suptitle(title, fontsize=pt * 1.15)
    if errors is None:
        fig.tight_layout()
    path = Path(path)
    meta = {} if font_px is None else {FONT_PX_KEY: f"{font_px:g}"}
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", metadata=meta)
    return path


#: Colours of the marker-map picture: face markers, head markers, markers to check.
_ROLE_COLOURS = {"face": "#1f5fbf", "head": "#d07000"}
_CHECK_COLOUR = "#d01010"


_FONT_PT = 6.5  # label size of the marker-map picture


def _place_labels(anchor: np.ndarray, size: np.ndarray, centre: np.ndarray,
                  n_iter: int = 200) -> np.ndarray:
    """Label centres (k, 2) near their anchors (k, 2) whose boxes (k, 2: width, height, data
    units) do not overlap: start a little outwards from ``centre``, then push overlapping
    pairs apart along their smaller overlap while a weak spring pulls each back."""
    k = len(anchor)
    if k == 0:
        return np.zeros((0, 2))
    out = anchor - centre
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    home = anchor + out * (0.5 * size + 0.6 * size[:, 1:2])
    pos = home.copy()
    for _ in range(n_iter):
        d = pos[:, None, :] - pos[None, :, :]  # (k, k, 2)
        need = 0.5 * (size[:, None, :] + size[None, :, :]) - np.abs(d)
        overlap = (need > 0).all(axis=2) & ~np.eye(k, dtype=bool)
        if not overlap.any():
            break
        axis = np.argmin(need, axis=2)  # push along the axis that frees the pair soonest
        push = np.zeros_like(d)
        sgn = np.where(d >= 0, 1.0, -1.0)
        for a in (0, 1):
            sel = overlap & (axis == a)
            push[..., a] = np.where(sel, 0.5 * (need[..., a] + 1e-3) * sgn[..., a], 0.0)
        pos += 0.5 * push.sum(axis=1) + 0.05 * (home - pos)
    return pos


def render_marker_map(
    neutral: np.ndarray,
    faces: np.ndarray,
    markers_mm: np.ndarray,
    vertices: np.ndarray,
    labels: Sequence[str],
    roles: Sequence[str],
    flagged: Sequence[bool],
    path: str | Path,
    *,
    title: str | None = None,
    warnings: Sequence[str] = (),
    margin_mm: float = 25.0,
    panel_size_in: float = 7.0,
    dpi: int = 130,
) -> Path:
    """Draw a marker map on the rig, front and side views, to a PNG (issue 11 §6).

    Each marker (its aligned position, ``markers_mm``) is a dot coloured by role (blue face,
    orange head; red when ``flagged``), joined by a line to a cross on its chosen vertex,
    and labelled. The side view labels only the markers on the near half of the head.

    Parameters
    ----------
    neutral : ndarray, shape (n, 3)
        Rig neutral, mm (Y up, facing +Z).
    faces : ndarray of int, shape (k, 3)
        Triangles.
    markers_mm : ndarray, shape (m, 3)
        Markers aligned onto the rig, mm.
    vertices : ndarray of int, shape (m,)
        The chosen vertex of each marker.
    labels, roles, flagged : sequences of length m
        Marker labels, ``face``/``head``, and whether the marker needs checking.
    path : str or Path
        Output PNG, written atomically.
    title : str, optional
    warnings : sequence of str
        The alignment's warnings: added under the title, which is then red.
    margin_mm : float
        Room around the markers shown in each view, mm.
    panel_size_in, dpi
        Height of each panel in inches, and resolution.
    """
    v0 = np.asarray(neutral, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    P = np.asarray(markers_mm, dtype=np.float64)
    vtx = np.asarray(vertices, dtype=np.int64)
    flagged = np.asarray(flagged, dtype=bool)
    sign = _orientation(v0, f)
    light = _light()
    views = [("front", (0.0, 0.0)), ("side (from the actor's right)", (0.0, 90.0))]
    pts = np.vstack([P, v0[vtx]])
    spans = []
    for _, view in views:
        q = pts @ view_rotation(*view).T
        spans.append((q.min(axis=0) - margin_mm, q.max(axis=0) + margin_mm))
    widths = [float(hi[0] - lo[0]) / float(hi[1] - lo[1]) for lo, hi in spans]
    fig = Figure(figsize=(panel_size_in * sum(widths) + 0.4, panel_size_in + 0.9), dpi=dpi)
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": widths})
    for ax, (name, view), (lo, hi) in zip(axes, views, spans, strict=True):
        R = view_rotation(*view)
        vr = v0 @ R.T
        # Only the triangles in view: a legible close-up, and fewer polygons to draw.
        inside = np.all((vr[f, :2] >= lo[:2]) & (vr[f, :2] <= hi[:2]), axis=2).any(axis=1)
        _draw(ax, vr, f[inside] if inside.any() else f, sign, light)
        q, w = P @ R.T, v0[vtx] @ R.T
        centre = 0.5 * (lo + hi)
        near_half = (q[:, 2] >= np.median(q[:, 2]) - 5.0 if name != "front"
                     else np.ones(len(q), dtype=bool))
        mm_per_pt = float(hi[1] - lo[1]) / (panel_size_in * 72.0)
        shown = np.flatnonzero(near_half)
        size = np.array([[0.62 * len(str(labels[i])) + 0.8, 1.6] for i in shown])
        spot = _place_labels(q[shown, :2], size * _FONT_PT * mm_per_pt, centre[:2])
        for i in range(len(labels)):
            colour = _CHECK_COLOUR if flagged[i] else _ROLE_COLOURS.get(str(roles[i]), "k")
            alpha = 1.0 if near_half[i] else 0.35
            ax.plot([q[i, 0], w[i, 0]], [q[i, 1], w[i, 1]], color=colour, lw=0.8, alpha=alpha)
            ax.plot(w[i, 0], w[i, 1], marker="x", color="k", ms=4, mew=0.9, alpha=alpha)
            ax.plot(q[i, 0], q[i, 1], marker="o", color=colour, ms=5, mec="white", mew=0.6,
                    alpha=alpha)
        for k, i in enumerate(shown):
            colour = _CHECK_COLOUR if flagged[i] else _ROLE_COLOURS.get(str(roles[i]), "k")
            ax.annotate(str(labels[i]), (q[i, 0], q[i, 1]), xytext=tuple(spot[k]),
                        textcoords="data", fontsize=_FONT_PT, color=colour, ha="center",
                        va="center", arrowprops={"arrowstyle": "-", "color": colour, "lw": 0.5,
                                                 "shrinkA": 0, "shrinkB": 2},
                        bbox={"boxstyle": "round,pad=0.12", "fc": "white", "ec": "none",
                              "alpha": 0.8})
        _bare_axes(ax, lo, hi)
        ax.set_title(name, fontsize=9)
    from matplotlib.lines import Line2D

    legend = [Line2D([], [], marker="o", ls="", color=_ROLE_COLOURS["face"], label="face marker"),
              Line2D([], [], marker="o", ls="", color=_ROLE_COLOURS["head"], label="head marker"),
              Line2D([], [], marker="o", ls="", color=_CHECK_COLOUR,
                     label="to check (see the report table)"),
              Line2D([], [], marker="x", ls="", color="k", label="its vertex on the rig")]
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=7.5, frameon=False)
    import textwrap

    title = "\n".join([*([title] if title else []),
                       *(textwrap.fill(f"WARNING: {w}", 120) for w in warnings)])
    if title:
        fig.suptitle(title, fontsize=9, color=_CHECK_COLOUR if warnings else "black")
    fig.tight_layout(rect=(0, 0.05, 1, 1 - (0.035 * (str(title).count("\n") + 1) if title
                                             else 0.0)))
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def contact_frames(X: np.ndarray, n: int = 6) -> np.ndarray:
    """``n`` frames for a contact sheet: evenly spaced over the solved frames, the most
    expressive one (largest coefficient sum) replacing its nearest; sorted, unique."""
    X = np.asarray(X, dtype=np.float64)
    ok = np.flatnonzero(np.isfinite(X).all(axis=1))
    if ok.size == 0:
        return ok
    picks = ok[np.linspace(0, ok.size - 1, min(n, ok.size)).round().astype(np.int64)]
    peak = ok[int(np.argmax(np.abs(X[ok]).sum(axis=1)))]
    picks[int(np.argmin(np.abs(picks - peak)))] = peak
    return np.unique(picks)


def render_contact_sheet(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    shape_names: Sequence[str],
    X: np.ndarray,
    rate: float,
    path: str | Path,
    *,
    n_frames: int = 6,
    title: str | None = None,
) -> np.ndarray:
    """The avatar at a few frames of a solved take, side by side (:func:`contact_frames`),
    each captioned with its frame, time and strongest shapes; returns the frames drawn.

    ``X`` (n_frames, b) are the take's coefficients (NaN rows: unsolved, never drawn).
    """
    frames = contact_frames(X, n_frames)
    if frames.size == 0:
        raise ValueError("no solved frame to draw")
    coeffs, captions = {}, {}
    for k in frames:
        key = f"frame {k}"
        coeffs[key] = np.asarray(X[k], dtype=np.float64)
        top = np.argsort(-coeffs[key], kind="stable")[:2]
        captions[key] = f"frame {k}, {k / rate:.2f} s\n" + "\n".join(
            f"{shape_names[j]} {coeffs[key][j]:.2f}" for j in top if coeffs[key][j] > 0.01)
    render_modes(neutral, faces, deltas, coeffs, captions, path, title=title,
                 panel_size_in=2.6)
    return frames


# --------------------------------------------------------------------------------------
# Frames for video: an orthographic z-buffer rasteriser
# --------------------------------------------------------------------------------------

def frame_box(neutral: np.ndarray, faces: np.ndarray, height: int,
              view: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, float, int]:
    """The picture of :func:`render_frames`: its top-left corner in view coordinates (2,),
    pixels per mm and width (even, for yuv420p video) for ``height`` pixels; the neutral's
    box plus 6 % (as :func:`render_modes`), so every frame of a take has the same framing."""
    v = np.asarray(neutral, dtype=np.float64)[np.unique(faces)] @ view_rotation(*view).T
    lo, hi = v.min(axis=0), v.max(axis=0)
    pad = 0.06 * float(np.max(hi - lo))
    lo, hi = lo - pad, hi + pad
    scale = height / float(hi[1] - lo[1])
    width = max(2, 2 * round(float(hi[0] - lo[0]) * scale / 2))
    return np.array([lo[0], hi[1]]), scale, int(width)


def _raster(V, faces, sign, light, corner, scale, skin, background, zbuf, normals, out):
    """Draw one posed mesh into ``out`` (H, W, 3) uint8: vertex normals from the deformed
    faces, Lambert shade per vertex, then every front face filled pixel by pixel (centre
    sampling) with the nearest depth winning and the shade interpolated (Gouraud)."""
    H, W = out.shape[0], out.shape[1]
    n = V.shape[0]
    for i in range(n):
        normals[i, 0] = 0.0
        normals[i, 1] = 0.0
        normals[i, 2] = 0.0
    for k in range(faces.shape[0]):
        a, b, c = faces[k, 0], faces[k, 1], faces[k, 2]
        ux, uy, uz = V[b, 0] - V[a, 0], V[b, 1] - V[a, 1], V[b, 2] - V[a, 2]
        wx, wy, wz = V[c, 0] - V[a, 0], V[c, 1] - V[a, 1], V[c, 2] - V[a, 2]
        nx = sign * (uy * wz - uz * wy)
        ny = sign * (uz * wx - ux * wz)
        nz = sign * (ux * wy - uy * wx)
        normals[a, 0] += nx
        normals[a, 1] += ny
        normals[a, 2] += nz
        normals[b, 0] += nx
        normals[b, 1] += ny
        normals[b, 2] += nz
        normals[c, 0] += nx
        normals[c, 1] += ny
        normals[c, 2] += nz
    shade = np.empty(n)
    px = np.empty(n)
    py = np.empty(n)
    for i in range(n):
        norm = np.sqrt(normals[i, 0] ** 2 + normals[i, 1] ** 2 + normals[i, 2] ** 2)
        d = 0.0
        if norm > 0.0:
            d = (normals[i, 0] * light[0] + normals[i, 1] * light[1]
                 + normals[i, 2] * light[2]) / norm
        shade[i] = 0.25 + 0.75 * min(max(d, 0.0), 1.0)
        px[i] = (V[i, 0] - corner[0]) * scale
        py[i] = (corner[1] - V[i, 1]) * scale
    for p in range(H * W):
        zbuf[p] = -np.inf
    for y in range(H):
        for x in range(W):
            for ch in range(3):
                out[y, x, ch] = np.uint8(background[ch] * 255.0 + 0.5)
    for k in range(faces.shape[0]):
        a, b, c = faces[k, 0], faces[k, 1], faces[k, 2]
        x0, y0, x1, y1, x2, y2 = px[a], py[a], px[b], py[b], px[c], py[c]
        # Image rows grow downwards: a face turned to the viewer is clockwise here.
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if sign * area >= 0.0:
            continue
        c0 = max(int(np.ceil(min(x0, x1, x2) - 0.5)), 0)
        c1 = min(int(np.floor(max(x0, x1, x2) - 0.5)), W - 1)
        r0 = max(int(np.ceil(min(y0, y1, y2) - 0.5)), 0)
        r1 = min(int(np.floor(max(y0, y1, y2) - 0.5)), H - 1)
        inv = 1.0 / area
        # Barycentric weights are linear in the pixel centre: w = a·x + b·y + c.
        a0, b0 = (y1 - y2) * inv, (x2 - x1) * inv
        a1, b1 = (y2 - y0) * inv, (x0 - x2) * inv
        k0 = (x1 * y2 - x2 * y1) * inv
        k1 = (x2 * y0 - x0 * y2) * inv
        za, zb, zc = V[a, 2], V[b, 2], V[c, 2]
        sa, sb, sc = shade[a], shade[b], shade[c]
        for r in range(r0, r1 + 1):
            yc = r + 0.5
            for col in range(c0, c1 + 1):
                xc = col + 0.5
                w0 = a0 * xc + b0 * yc + k0
                w1 = a1 * xc + b1 * yc + k1
                w2 = 1.0 - w0 - w1
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                z = w0 * za + w1 * zb + w2 * zc
                q = r * W + col
                if z <= zbuf[q]:
                    continue
                zbuf[q] = z
                s = w0 * sa + w1 * sb + w2 * sc
                for ch in range(3):
                    out[r, col, ch] = np.uint8(min(s * skin[ch], 1.0) * 255.0 + 0.5)


_KERNEL = None


def _raster_kernel():
    """:func:`_raster` compiled by numba (disk-cached); imported here so that the stages
    drawing still pictures do not load numba."""
    global _KERNEL
    if _KERNEL is None:
        import numba as nb

        _KERNEL = nb.njit(cache=True, nogil=True)(_raster)
    return _KERNEL


def render_frames(
    neutral: np.ndarray,
    faces: np.ndarray,
    deltas: np.ndarray,
    X: np.ndarray,
    height: int,
    *,
    view: tuple[float, float] = (0.0, 0.0),
    chunk: int = 32,
) -> Iterator[np.ndarray]:
    """The avatar posed by each row of ``X`` (n_frames, b), one RGB picture (height, width,
    3) uint8 per row, framed by :func:`frame_box`; yielded in order, ``chunk`` poses
    computed at a time (one matrix product). Rows must be finite."""
    v0 = np.asarray(neutral, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    d = np.asarray(deltas, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != d.shape[0] or not np.isfinite(X).all():
        raise ValueError(f"X must be (n_frames, {d.shape[0]}) finite numbers, got {X.shape}")
    R = view_rotation(*view)
    # Single precision: a quarter of a micrometre on a 30 cm head, half the product's time.
    rest = (v0 @ R.T).ravel().astype(np.float32)
    basis = (d @ R.T).reshape(d.shape[0], -1).astype(np.float32)
    X = X.astype(np.float32)
    corner, scale, width = frame_box(v0, f, height, view)
    sign = _orientation(v0, f)
    kernel = _raster_kernel()
    zbuf = np.empty(height * width)
    normals = np.empty(v0.shape)
    for start in range(0, len(X), chunk):
        posed = rest + X[start:start + chunk] @ basis
        for row in posed:
            out = np.empty((height, width, 3), dtype=np.uint8)
            kernel(row.reshape(-1, 3), f, sign, _light(), corner, scale, _SKIN, _BACKGROUND,
                   zbuf, normals, out)
            yield out
