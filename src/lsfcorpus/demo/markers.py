"""The demo's marker layout: 55 face markers glued on the avatar and 4 head markers."""

from __future__ import annotations

import numpy as np

from lsfcorpus.demo.rig import LIP_Y, MIRROR, build_demo_rig, demo_skull_mask, face_point
from lsfcorpus.io.markermap import MarkerMap

__all__ = ["DEMO_MARKERS", "demo_marker_map"]

# Face markers on the avatar's left (mirrored to ``_R``) and on the midline: label stem and
# face point (x, y) in cm, where the marker is glued (see lsfcorpus.demo.rig.face_point).
_SIDED = (
    ("forehead", 2.4, 4.4), ("forehead_outer", 4.2, 4.0), ("brow_inner", 1.2, 2.4),
    ("brow_mid", 2.8, 2.7), ("brow_outer", 4.4, 2.3), ("lid_upper", 3.2, 1.0),
    ("lid_lower", 3.2, -0.45), ("eye_outer", 5.0, 0.4), ("nose_side", 1.3, -2.2),
    ("nose_wing", 1.45, -4.2), ("cheek_inner", 2.3, -3.0), ("cheek_upper", 3.8, -1.7),
    ("cheek_mid", 4.8, -3.6), ("cheek_low", 4.3, -6.0), ("nasolabial", 2.6, -5.0),
    ("mouth_corner", 2.65, LIP_Y), ("mouth_side", 3.5, LIP_Y - 0.5),
    ("lip_upper", 1.2, LIP_Y + 0.3), ("lip_upper_outer", 2.0, LIP_Y + 0.22),
    ("lip_lower", 1.2, LIP_Y - 0.35), ("lip_lower_outer", 2.0, LIP_Y - 0.28),
    ("below_lip", 1.6, LIP_Y - 1.4), ("chin", 2.2, -9.2), ("jaw", 5.2, -8.2),
)
_MIDLINE = (
    ("forehead_C", 0.0, 4.7), ("nose_bridge_C", 0.0, 0.8), ("nose_tip_C", 0.0, -3.6),
    ("lip_upper_C", 0.0, LIP_Y + 0.35), ("lip_lower_C", 0.0, LIP_Y - 0.4),
    ("chin_upper_C", 0.0, -8.4), ("chin_C", 0.0, -9.8),
)
# Head markers (rigid skull): label and a 3-D point (cm) they are glued nearest to.
_HEAD = (
    ("head_front", (0.0, 9.0, 5.5)), ("head_L", (6.6, 5.5, -2.0)),
    ("head_R", (-6.6, 5.5, -2.0)), ("head_back", (0.0, 6.0, -8.5)),
)


def _marker_layout() -> tuple[tuple[str, int, str], ...]:
    """(label, vertex, role) of every demo marker."""
    rows: list[tuple[str, int, str]] = []
    for stem, x, y in _SIDED:
        v = face_point(x, y)
        rows.append((f"{stem}_L", v, "face"))
        rows.append((f"{stem}_R", int(MIRROR[v]), "face"))
    rows += [(label, face_point(x, y), "face") for label, x, y in _MIDLINE]
    neutral = build_demo_rig()[0]
    skull = np.flatnonzero(demo_skull_mask())
    for label, point in _HEAD:
        d = np.linalg.norm(neutral[skull] - np.asarray(point), axis=1)
        rows.append((label, int(skull[np.argmin(d)]), "head"))
    vertices = [v for _, v, _ in rows]
    if len(set(vertices)) != len(vertices):
        raise AssertionError("two demo markers share a vertex")
    return tuple(rows)


#: ``(label, vertex, role)`` of the demo's markers: 55 face markers, 4 head markers.
DEMO_MARKERS: tuple[tuple[str, int, str], ...] = _marker_layout()


def demo_marker_map() -> MarkerMap:
    """The demo's :class:`~lsfcorpus.io.markermap.MarkerMap` (55 face + 4 head markers)."""
    labels, vertices, roles = zip(*DEMO_MARKERS, strict=True)
    return MarkerMap(labels, np.array(vertices, dtype=np.int64), roles)

