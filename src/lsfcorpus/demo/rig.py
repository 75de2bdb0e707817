"""A procedural blendshape avatar with ARKit (ICT ``_L``/``_R``) shape names, built from code.

The head is a star-shaped surface over a latitude-longitude grid (denser on the face),
a deformed ellipsoid with a brow ridge, eye sockets, cheekbones, a nose, lips with an
open mouth slit and a chin: 7,682 vertices, 15,328 triangles, about 15 cm wide and
23.5 cm from crown to the bottom of the neck stump, closed except for the mouth slit.
Each blendshape is a smooth, localised displacement field: a sum of compactly supported
bumps :func:`bump` (Gaussian-like falloff that reaches exact zero) pushing a facial region
in one direction, plus a weighted rotation of the lower face for the jaw shapes. Every
field is multiplied by a face mask that is exactly zero on the skull (back and top of the
head), where the head markers live.

Frame and units: centimetres, ``Y`` up, ``Z`` forward (the face looks along ``+Z``),
``+X`` the avatar's own left, as the ICT FaceKit model; ``_L`` shapes act on ``X > 0``.
``_R`` shapes are exact mirror images (``X -> -X``) of their ``_L`` shape.

Examples
--------
>>> neutral, faces, deltas = build_demo_rig()
>>> neutral.shape[0] >= 2000, len(deltas) >= 30
(True, True)
>>> bool(np.allclose(deltas["browDown_R"][MIRROR] * [-1, 1, 1], deltas["browDown_L"]))
True
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lsfcorpus.io.mesh import vertex_normals
from lsfcorpus.io.rig import write_obj

__all__ = [
    "LIP_Y",
    "MIRROR",
    "SHAPE_NAMES",
    "build_demo_rig",
    "bump",
    "demo_skull_mask",
    "face_point",
    "write_demo_rig",
]

# Grid resolution: columns around the head (periodic), rows from chin-side pole to crown pole.
_N_COLS = 96
_N_ROWS = 80
# Base ellipsoid half-axes, cm (width 15, height 22, depth 19 before features).
_AX, _AY, _AZ = 7.4, 11.0, 9.6
_AY_DOWN = 12.5  # the lower half-axis, to the bottom of the neck stump
# Landmarks on the base surface, cm (Y of the head centre is 0).
LIP_Y = -6.6  # the lip line (mouth slit) height
_EYE_X, _EYE_Y = 3.2, 0.4
_BROW_Y = 2.3
_MOUTH_HALF_W = 2.5  # half width of the slit, cm
_HAIRLINE_Y = 6.0
_LIP_GAP = 0.15  # opening of the mouth slit in the neutral, cm

# The 45 ICT FaceKit expression names, minus the 8 eyeLook* shapes (eyeball rotations,
# which move no skin marker).
SHAPE_NAMES: tuple[str, ...] = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L",
    "browOuterUp_R", "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R",
    "eyeBlink_L", "eyeBlink_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R",
    "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L",
    "mouthDimple_R", "mouthFrown_L", "mouthFrown_R", "mouthFunnel", "mouthLeft",
    "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L", "mouthPress_R", "mouthPucker",
    "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L",
    "mouthUpperUp_R", "noseSneer_L", "noseSneer_R",
)  # fmt: skip


def bump(d2: np.ndarray, radius: float) -> np.ndarray:
    """Compactly supported Gaussian-like falloff ``(1 - d²/R²)³`` for ``d < R``, else 0.

    Parameters
    ----------
    d2 : (...) float
        Squared distances (any unit, the same as ``radius``).
    radius : float
        Support radius; the value is 1 at ``d = 0`` and exactly 0 from ``d = R`` on.

    Returns
    -------
    (...) float
        Weights in ``[0, 1]``, C² smooth.

    Examples
    --------
    >>> bump(np.array([0.0, 0.25, 1.0, 4.0]), 1.0).round(4).tolist()
    [1.0, 0.4219, 0.0, 0.0]
    """
    t = np.clip(1.0 - np.asarray(d2, dtype=np.float64) / (radius * radius), 0.0, None)
    return t * t * t


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """C¹ ramp from 0 at ``x <= lo`` to 1 at ``x >= hi`` (``lo > hi`` ramps downward)."""
    t = np.clip((np.asarray(x, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _warped_grid(n: int, lo: float, hi: float, centre: float, width: float, gain: float, power: int,
                 periodic: bool) -> np.ndarray:
    """``n`` angles in ``[lo, hi]`` whose density is ``1 + gain·exp(-((a - centre)/width)²)``.

    Without ``periodic`` the end points are excluded (they are the poles).
    """
    fine = np.linspace(lo, hi, 4097)
    dens = 1.0 + gain * np.exp(-(((fine - centre) / width) ** power))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(fine))])
    cdf /= cdf[-1]
    q = np.arange(n) / n if periodic else (np.arange(n) + 1.0) / (n + 1.0)
    return np.interp(q, cdf, fine)


def _face_features(x: np.ndarray, y: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Outward height (cm) of the facial relief at base-surface coordinates ``x, y``."""
    ax = np.abs(x)
    h = np.zeros_like(x)
    # Forehead slightly flattened forward, brow ridge.
    h += 0.35 * bump((y - 4.5) ** 2 / 4.0 + x * x / 16.0, 1.0)
    h += 0.5 * bump((y - _BROW_Y + 0.1) ** 2 / 0.9 + (ax - 2.9) ** 2 / 5.0, 1.0)
    # Eye sockets (a depression) with the eyeball bulging inside.
    eye = (ax - _EYE_X) ** 2 / 2.6 + (y - _EYE_Y) ** 2 / 1.6
    h -= 0.9 * bump(eye, 1.0)
    h += 0.5 * bump((ax - _EYE_X) ** 2 / 1.1 + (y - _EYE_Y) ** 2 / 0.6, 1.0)
    # Cheekbones.
    h += 0.5 * bump((ax - 4.4) ** 2 / 3.5 + (y + 1.8) ** 2 / 2.0, 1.0)
    # Nose: a ridge rising from the bridge to the tip, the tip, then the wings.
    along = _smoothstep(y, 1.0, -3.4) * _smoothstep(y, -5.0, -4.1)
    halfw = 0.7 + 0.5 * _smoothstep(y, 0.0, -4.0)
    h += 1.45 * along * bump(x * x, halfw)
    h += 0.45 * bump(x * x / 0.5 + (y + 3.7) ** 2 / 0.6, 1.0)
    h += 0.6 * bump((ax - 1.2) ** 2 / 0.4 + (y + 4.2) ** 2 / 0.5, 1.0)
    # Lips: upper and lower protrusions either side of the slit.
    lipw = bump(x * x, _MOUTH_HALF_W + 0.5)
    h += 0.5 * lipw * bump((y - LIP_Y - 0.45) ** 2, 0.6)
    h += 0.55 * lipw * bump((y - LIP_Y + 0.5) ** 2, 0.65)
    # Chin.
    h += 0.45 * bump(x * x / 4.0 + (y + 9.6) ** 2 / 1.4, 1.0)
    return h * front


def _base_radius(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Radius (cm) of the base head surface along the direction ``(lon, lat)``.

    An ellipsoid (longer below the eyes than above), with the lower face pushed forward
    into a jaw and chin, as the face is flatter in profile than an ellipsoid.
    """
    cl, sl = np.cos(lat), np.sin(lat)
    ay = np.where(lat < 0, _AY_DOWN, _AY)
    r = 1.0 / np.sqrt(
        (cl * np.sin(lon) / _AX) ** 2 + (sl / ay) ** 2 + (cl * np.cos(lon) / _AZ) ** 2)
    ext = 0.26 * bump(lon * lon, 1.25) * bump((lat + 0.8) ** 2, 0.75)
    return r * (1.0 + ext)


def _direction(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """Unit vectors ``(..., 3)`` of the grid directions (``lon = 0`` faces ``+Z``)."""
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)


def _grid_angles() -> tuple[np.ndarray, np.ndarray, int]:
    """Longitudes (around Y, 0 = facing +Z), latitudes (radians) and the lip row index."""
    lon = _warped_grid(_N_COLS, -np.pi, np.pi, 0.0, 0.9, 2.5, 2, periodic=True)
    # Make the columns exactly symmetric about the midline (lon_k = -lon_{n-k}).
    lon[1:] = 0.5 * (lon[1:] - lon[1:][::-1])
    lon[0] = -np.pi
    lat = _warped_grid(_N_ROWS, -np.pi / 2, np.pi / 2, -0.35, 0.75, 4.0, 4, periodic=False)
    # Latitude of the lip line on the midline, then snap the nearest row onto it so the
    # mouth slit lies between two rows.
    fine = np.linspace(-1.2, 0.0, 2001)
    y = _base_radius(np.zeros_like(fine), fine) * np.sin(fine)
    lat_lip = float(np.interp(LIP_Y, y, fine))
    mid = 0.5 * (lat[1:] + lat[:-1])
    k = int(np.argmin(np.abs(mid - lat_lip)))
    lat = lat + (lat_lip - mid[k]) * np.exp(-(((lat - mid[k]) / 0.12) ** 2))
    return lon, lat, k


@lru_cache(maxsize=1)
def _build() -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Neutral vertices (cm), faces, row index of every vertex and the lip row index."""
    lon, lat, lip_row = _grid_angles()
    lo, la = np.meshgrid(lon, lat)  # (rows, cols)
    base = (_base_radius(lo, la)[..., None] * _direction(lo, la)).reshape(-1, 3)
    poles = np.array([[0.0, -_AY_DOWN, 0.0], [0.0, _AY, 0.0]])
    base = np.vstack([base, poles])
    base[np.abs(base[:, 0]) < 1e-9, 0] = 0.0  # the midline columns (sin(±π) is not 0 in floats)
    rows = np.concatenate([np.repeat(np.arange(_N_ROWS), _N_COLS), [-1, _N_ROWS]])
    faces = _grid_faces(lip_row, base)
    normal = vertex_normals(base, faces, outward=False, isolated="zero")
    front = _smoothstep(base[:, 2], 0.5, 4.5)
    h = _face_features(base[:, 0], base[:, 1], front)
    verts = base + h[:, None] * normal
    # Pinch the lip rows towards the lip line: a slit about 1.5 mm wide in the neutral.
    # Full inside the mouth and fading beyond the corners; the slit narrows to 40 % of its
    # width at the corners.
    ax = np.abs(base[:, 0])
    in_mouth = front * _smoothstep(ax, _MOUTH_HALF_W + 1.0, _MOUTH_HALF_W + 0.1)
    half_gap = 0.5 * _LIP_GAP * (0.4 + 0.6 * np.clip(1.0 - (ax / _MOUTH_HALF_W) ** 2, 0.0, 1.0))
    for row, sign in ((lip_row, -1.0), (lip_row + 1, 1.0)):
        sel = rows == row
        verts[sel, 1] += (LIP_Y + sign * half_gap[sel] - verts[sel, 1]) * in_mouth[sel]
    return verts, faces, rows, lip_row


def _grid_faces(lip_row: int, base: np.ndarray) -> np.ndarray:
    """Triangles of the latitude-longitude grid, with the mouth slit's quads left out."""
    nr, nc = _N_ROWS, _N_COLS
    idx = np.arange(nr * nc).reshape(nr, nc)
    a = idx[:-1, :]
    b = np.roll(idx[:-1, :], -1, axis=1)
    c = np.roll(idx[1:, :], -1, axis=1)
    d = idx[1:, :]
    # Quads between rows j and j+1; leave out the band above the lip row inside the mouth.
    mid = 0.5 * (base[a] + base[b])  # (rows-1, cols, 3) bottom-edge midpoints
    slit = np.zeros((nr - 1, nc), dtype=bool)
    slit[lip_row, :] = (np.abs(mid[lip_row, :, 0]) < _MOUTH_HALF_W) & (mid[lip_row, :, 2] > 0)
    keep = ~slit
    flip = mid[..., 0] < 0
    # Split each quad along alternating diagonals, mirrored about the face midline so that
    # the triangulation is left-right symmetric.
    t1 = np.where(flip[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    t2 = np.where(flip[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
    tris = [t1[keep], t2[keep]]
    south, north = nr * nc, nr * nc + 1
    row0, rowl = idx[0], idx[-1]
    tris.append(np.stack([np.full(nc, south), np.roll(row0, -1), row0], -1))
    tris.append(np.stack([np.full(nc, north), rowl, np.roll(rowl, -1)], -1))
    return np.concatenate(tris).astype(np.int64)


def face_point(x: float, y: float) -> int:
    """Index of the front-facing neutral vertex nearest to the face point ``(x, y)`` (cm).

    The distance is measured in the ``XY`` plane among vertices of the face (``Z > 2`` cm),
    which is how a marker placed at a facial landmark is attached to the mesh.
    """
    verts = _build()[0]
    cand = np.flatnonzero(verts[:, 2] > 2.0)
    d2 = (verts[cand, 0] - x) ** 2 + (verts[cand, 1] - y) ** 2
    return int(cand[np.argmin(d2)])


def _mirror_index() -> np.ndarray:
    """For each vertex, the index of its mirror image through the plane ``X = 0``."""
    verts = _build()[0]
    dist, idx = cKDTree(verts).query(verts * [-1.0, 1.0, 1.0])
    if dist.max() > 1e-9:
        raise AssertionError(f"demo mesh is not left-right symmetric (max {dist.max():.2e} cm)")
    return idx.astype(np.int64)


def demo_skull_mask() -> np.ndarray:
    """``(n,) bool``: vertices of the rigid skull, which no blendshape moves."""
    return _movable_weight() == 0.0


def _movable_weight() -> np.ndarray:
    """``(n,)`` face mask in ``[0, 1]``: exactly 0 on the skull (back, top, behind the ears)."""
    verts = _build()[0]
    x, y, z = verts.T
    w = _smoothstep(z, 1.0, 4.0) * _smoothstep(y, _HAIRLINE_Y, _HAIRLINE_Y - 2.0)
    w *= _smoothstep(y, -14.0, -11.5) * _smoothstep(np.abs(x), 7.6, 6.0)
    return w


def _region(cx: float, cy: float, rx: float, ry: float, side: float = 1.0) -> np.ndarray:
    """Elliptic bump around the face point ``(side·cx, cy)``, radii ``rx, ry`` cm."""
    verts, _, _, _ = _build()
    x, y = verts[:, 0], verts[:, 1]
    front = verts[:, 2] > 0
    return bump((x - side * cx) ** 2 / rx**2 + (y - cy) ** 2 / ry**2, 1.0) * front


def _upper_lip() -> np.ndarray:
    """Weight of the upper lip (rows above the slit, face front)."""
    verts, _, rows, lip_row = _build()
    x, y = verts[:, 0], verts[:, 1]
    w = bump(x**2 / (_MOUTH_HALF_W + 0.7) ** 2 + (y - LIP_Y - 0.3) ** 2 / 1.2**2, 1.0)
    return w * (rows > lip_row) * (verts[:, 2] > 0)


def _lower_lip() -> np.ndarray:
    """Weight of the lower lip (rows below the slit, face front)."""
    verts, _, rows, lip_row = _build()
    x, y = verts[:, 0], verts[:, 1]
    w = bump(x**2 / (_MOUTH_HALF_W + 0.7) ** 2 + (y - LIP_Y + 0.3) ** 2 / 1.2**2, 1.0)
    return w * (rows <= lip_row) * (verts[:, 2] > 0)


def _jaw_weight() -> np.ndarray:
    """Weight of the lower face carried by the jaw: 1 on the chin, 0 above the lip line.

    The ramp under the lip line is short at the middle of the mouth (the lower lip follows
    the jaw) and long towards the corners, so the mouth opens as a lens, not a box.
    """
    verts = _build()[0]
    x, y, z = verts.T
    ax = np.abs(x)
    top = LIP_Y + _LIP_GAP / 2
    lens = np.clip(1.0 - (ax / _MOUTH_HALF_W) ** 2, 0.0, 1.0) ** 0.6
    sharp = _smoothstep(y, top, top - _LIP_GAP)
    soft = _smoothstep(y, top, top - 1.5 - 1.5 * _smoothstep(ax, _MOUTH_HALF_W, 2 * _MOUTH_HALF_W))
    below = lens * sharp + (1.0 - lens) * soft
    # Fade towards the ears and the neck.
    side = _smoothstep(ax, 6.8, 4.5) * _smoothstep(z, 1.0, 5.0)
    neck = _smoothstep(y, -13.5, -11.0)
    return below * side * neck


def _rotation_field(weight: np.ndarray, axis: np.ndarray, angle: float,
                    pivot: np.ndarray) -> np.ndarray:
    """Displacement of a weighted rotation: ``w · (R(angle)(p - pivot) + pivot - p)``, cm."""
    verts = _build()[0]
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    kx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * kx @ kx
    rel = verts - pivot
    return weight[:, None] * (rel @ rot.T - rel)


def _shape_fields() -> dict[str, np.ndarray]:
    """Displacement fields (n, 3) cm of the ``_L`` and unsided shapes, before masking."""
    verts = _build()[0]
    n = len(verts)
    x = verts[:, 0]
    up, down = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])
    fwd, back = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    lat = np.array([1.0, 0.0, 0.0])  # towards +X (the _L side)

    def push(weight: np.ndarray, vec: np.ndarray | list[float], mag: float) -> np.ndarray:
        return mag * weight[:, None] * np.asarray(vec, dtype=np.float64)[None, :]

    upper_lip, lower_lip = _upper_lip(), _lower_lip()
    left = _smoothstep(x, -0.8, 0.8)  # left half, soft across the midline
    lip_l = lambda w: w * left  # noqa: E731
    corner = _region(_MOUTH_HALF_W + 0.1, LIP_Y, 1.9, 1.5)
    eye_up = _region(_EYE_X, _EYE_Y + 0.55, 1.7, 0.75)  # upper lid
    eye_lo = _region(_EYE_X, _EYE_Y - 0.75, 1.6, 0.75)  # lower lid
    f: dict[str, np.ndarray] = {}
    # Brows and forehead (frontalis, corrugator, procerus).
    f["browDown_L"] = (push(_region(2.7, _BROW_Y + 0.2, 3.0, 1.9), down, 0.55)
                       + push(_region(1.3, _BROW_Y - 0.1, 1.7, 1.4), [-0.6, -0.3, 0.2], 0.45)
                       + push(eye_up, down, 0.12)
                       + push(_region(0.0, 1.2, 1.3, 1.3), [0.0, -0.6, 0.3], 0.15))
    f["browInnerUp_L"] = (push(_region(1.4, _BROW_Y + 0.1, 2.2, 1.8), [-0.15, 1.0, 0.0], 0.75)
                          + push(_region(1.2, _BROW_Y + 2.0, 2.8, 2.2), up, 0.35)
                          + push(_region(2.6, _EYE_Y + 0.8, 1.5, 0.9), up, 0.12))
    f["browOuterUp_L"] = (push(_region(4.3, _BROW_Y, 2.3, 1.8), up, 0.7)
                          + push(_region(3.8, _BROW_Y + 1.8, 2.7, 2.0), up, 0.3)
                          + push(_region(3.9, _EYE_Y + 0.8, 1.5, 0.8), up, 0.12))
    # Lids.
    f["eyeBlink_L"] = (push(eye_up, [0.0, -1.0, 0.15], 0.85) + push(eye_lo, up, 0.12)
                       + push(_region(_EYE_X, _BROW_Y, 2.0, 1.0), down, 0.05))
    f["eyeSquint_L"] = (push(eye_lo, [0.0, 1.0, 0.1], 0.3) + push(eye_up, down, 0.13)
                        + push(_region(_EYE_X + 0.2, _EYE_Y - 1.4, 2.0, 1.2), up, 0.15)
                        + push(_region(_EYE_X + 1.9, _EYE_Y - 0.1, 1.4, 1.6), [-0.4, 0.6, 0.0],
                               0.25))
    f["eyeWide_L"] = (push(eye_up, [0.0, 1.0, 0.05], 0.33) + push(eye_lo, down, 0.12)
                      + push(_region(_EYE_X, _BROW_Y, 2.4, 1.3), up, 0.12))
    # Cheeks and nose.
    f["cheekSquint_L"] = (push(_region(3.9, -1.9, 2.6, 2.0), [0.1, 1.0, 0.35], 0.45)
                          + push(eye_lo, up, 0.15)
                          + push(_region(2.8, -4.6, 1.8, 1.6), [0.1, 1.0, 0.2], 0.15))
    f["cheekPuff_L"] = (push(_region(4.0, -5.6, 2.8, 2.6), [0.85, 0.0, 0.5], 0.85)
                        + push(corner, [1.0, 0.0, 0.0], 0.1))
    f["noseSneer_L"] = (push(_region(1.3, -4.1, 1.4, 1.4), [0.1, 1.0, 0.0], 0.38)
                        + push(_region(1.1, -2.0, 1.3, 2.0), [0.0, 0.7, -0.2], 0.28)
                        + push(_region(1.4, _BROW_Y - 0.3, 1.4, 1.1), down, 0.15)
                        + push(_region(1.0, LIP_Y + 0.6, 1.5, 1.0), up, 0.1)
                        + push(_region(2.3, -2.8, 1.4, 1.4), up, 0.12))
    # Mouth corners.
    f["mouthSmile_L"] = (push(corner, [0.6, 0.6, -0.3], 0.8)
                         + push(_region(3.4, -4.2, 2.2, 2.0), [0.3, 0.5, 0.2], 0.35)
                         + push(_region(3.2, _EYE_Y - 0.9, 1.6, 0.8), up, 0.08)
                         + push(lip_l(upper_lip + lower_lip), lat, 0.15))
    f["mouthFrown_L"] = (push(corner, [0.15, -1.0, 0.0], 0.5)
                         + push(_region(2.4, LIP_Y - 1.3, 1.6, 1.6), down, 0.22)
                         + push(lip_l(lower_lip), down, 0.08))
    f["mouthStretch_L"] = (push(corner, [1.0, -0.35, -0.1], 0.55)
                           + push(lip_l(lower_lip), [0.3, -1.0, 0.0], 0.2)
                           + push(_region(3.0, LIP_Y - 2.0, 2.2, 2.2), [0.3, -0.6, 0.0], 0.25))
    f["mouthDimple_L"] = (push(corner, [0.25, 0.0, -1.0], 0.38)
                          + push(_region(3.4, LIP_Y, 1.6, 1.6), back, 0.15))
    # Lips.
    f["mouthPress_L"] = (push(lip_l(upper_lip), [0.0, -0.5, -0.8], 0.25)
                         + push(lip_l(lower_lip), [0.0, 0.7, -0.7], 0.3)
                         + push(_region(1.0, LIP_Y - 1.6, 1.8, 1.2), up, 0.1))
    f["mouthUpperUp_L"] = (push(lip_l(upper_lip) * _region(1.3, LIP_Y, 2.4, 2.8), [0, 1, 0.3], 0.6)
                           + push(_region(2.2, -4.6, 1.5, 1.5), up, 0.2)
                           + push(_region(1.3, -4.1, 1.2, 1.2), up, 0.1))
    f["mouthLowerDown_L"] = (push(lip_l(lower_lip) * _region(1.3, LIP_Y, 2.4, 2.8), [0, -1, 0.2],
                                  0.55)
                             + push(_region(1.3, LIP_Y - 1.3, 1.8, 1.4), down, 0.2))
    # Unsided shapes (symmetric fields).
    both_lips = upper_lip + lower_lip
    corners = _region(_MOUTH_HALF_W + 0.1, LIP_Y, 1.9, 1.5) + _region(
        _MOUTH_HALF_W + 0.1, LIP_Y, 1.9, 1.5, side=-1.0)
    f["mouthPucker"] = (push(both_lips, fwd, 0.75)
                        + 0.6 * corners[:, None] * np.stack([-np.sign(x), 0 * x, 0.3 + 0 * x], 1))
    f["mouthFunnel"] = (push(both_lips, fwd, 0.5) + push(upper_lip, up, 0.3)
                        + push(lower_lip, down, 0.35)
                        + 0.35 * corners[:, None] * np.stack([-np.sign(x), 0 * x, 0 * x], 1))
    f["mouthRollLower"] = push(lower_lip, [0.0, 0.3, -1.0], 0.45)
    f["mouthRollUpper"] = push(upper_lip, [0.0, -0.3, -1.0], 0.4)
    chin = _region(0.0, -9.4, 2.8, 1.8)
    f["mouthShrugLower"] = push(lower_lip, [0.0, 1.0, 0.3], 0.35) + push(chin, [0, 0.8, 0.5], 0.35)
    f["mouthShrugUpper"] = push(upper_lip, [0.0, 0.8, 0.6], 0.3)
    f["mouthClose"] = push(lower_lip, up, 0.35) + push(upper_lip, down, 0.15)
    mouth_area = _region(0.0, LIP_Y, _MOUTH_HALF_W + 2.2, 2.2)
    # Pulled towards +X by the left corner: that corner also goes back and up a little, so
    # mouthLeft is not the exact negative of mouthRight.
    f["mouthLeft"] = push(mouth_area, lat, 0.6) + push(corner, [0.0, 0.4, -1.0], 0.2)
    jaw = _jaw_weight()
    pivot = np.array([0.0, -1.5, -3.0])
    f["jawOpen"] = _rotation_field(jaw, [1.0, 0.0, 0.0], np.deg2rad(5.5), pivot)
    f["jawForward"] = push(jaw, fwd, 0.5)
    # Sideways jaw motion opens the jaw slightly too (not the exact negative of jawRight).
    f["jawLeft"] = _rotation_field(jaw, [0.3, 1.0, 0.0], np.deg2rad(3.6), pivot)
    assert all(v.shape == (n, 3) for v in f.values())
    return f


@lru_cache(maxsize=1)
def _rig() -> tuple[np.ndarray, np.ndarray, tuple[tuple[str, np.ndarray], ...]]:
    verts, faces, _, _ = _build()
    mirror = _mirror_index()
    mask = _movable_weight()[:, None]
    fields = _shape_fields()
    flipx = np.array([-1.0, 1.0, 1.0])
    pairs = {"mouthLeft": "mouthRight", "jawLeft": "jawRight"}
    out: dict[str, np.ndarray] = {}
    for name, field in fields.items():
        d = field * mask
        out[name] = d
        if name.endswith("_L"):
            out[name[:-2] + "_R"] = d[mirror] * flipx
        elif name in pairs:
            out[pairs[name]] = d[mirror] * flipx
    missing = set(SHAPE_NAMES) ^ set(out)
    if missing:
        raise AssertionError(f"demo rig shape set mismatch: {sorted(missing)}")
    shapes = tuple((name, out[name]) for name in SHAPE_NAMES)
    for _, d in shapes:
        d.setflags(write=False)
    verts.setflags(write=False)
    faces.setflags(write=False)
    return verts, faces, shapes


def build_demo_rig() -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Build the procedural avatar: neutral mesh, triangles and blendshape deltas.

    Deterministic (no randomness); the arrays are computed once and cached, and copies are
    returned.

    Returns
    -------
    neutral : (n_vertices, 3) float64
        Neutral head, cm, ``Y`` up, ``Z`` forward, ``+X`` the avatar's left.
    faces : (n_faces, 3) int64
        Triangles, counter-clockwise seen from outside (outward normals).
    deltas : dict[str, (n_vertices, 3) float64]
        Blendshape displacement (shape − neutral), cm, keyed by ICT/ARKit name in
        :data:`SHAPE_NAMES` order.
    """
    verts, faces, shapes = _rig()
    return verts.copy(), faces.copy(), {name: d.copy() for name, d in shapes}


def write_demo_rig(folder: str | Path) -> list[Path]:
    """Write the avatar as an OBJ folder: ``neutral.obj`` plus one ``<shape>.obj`` per shape.

    Each file is written atomically by :func:`lsfcorpus.io.rig.write_obj` and holds the full
    shape (neutral + delta), same vertex order and faces, in cm. The folder loads back with
    ``lsfcorpus.io.rig.load_rig(folder, units="cm")``.

    Returns
    -------
    list of Path
        ``neutral.obj`` first, then the shapes in :data:`SHAPE_NAMES` order.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    verts, faces, shapes = _rig()
    paths = [folder / "neutral.obj"]
    write_obj(paths[0], verts, faces)
    for name, d in shapes:
        path = folder / f"{name}.obj"
        write_obj(path, verts + d, faces)
        paths.append(path)
    return paths


MIRROR: np.ndarray = _mirror_index()
"""``(n,) int64``: index of each vertex's mirror image through ``X = 0``."""
MIRROR.setflags(write=False)
