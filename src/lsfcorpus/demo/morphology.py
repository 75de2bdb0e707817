"""Actor morphology: the smooth, non-linear identity field from the avatar to an actor's face."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lsfcorpus.demo.rig import bump

__all__ = ["Morphology", "apply_morphology", "draw_morphology"]


@dataclass(frozen=True)
class Morphology:
    """An actor's face relative to the avatar: parameters of the identity field.

    Attributes
    ----------
    scale : float
        Global size factor (0.9–1.15).
    stretch : tuple of 3 float
        Extra factors along X, Y, Z (0.95–1.05).
    jaw_width : float
        Relative widening of the lower face (−0.1–0.12).
    face_length : float
        Relative lengthening of the face below the eyes (−0.06–0.1).
    nose_length, brow, cheek : float
        Forward offsets of the nose, brow ridge and cheeks, cm.
    eye_spacing : float
        Outward offset of the eye regions, cm.
    asymmetry : float
        Sideways offset of the left lower face, cm.
    """

    scale: float = 1.0
    stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)
    jaw_width: float = 0.0
    face_length: float = 0.0
    nose_length: float = 0.0
    brow: float = 0.0
    cheek: float = 0.0
    eye_spacing: float = 0.0
    asymmetry: float = 0.0


def draw_morphology(rng: np.random.Generator, rank: float) -> Morphology:
    """Draw an actor's morphology; ``rank`` in ``[0, 1]`` spreads the actors' sizes.

    The scale is ``0.9 + 0.25·rank`` plus a small jitter (±0.02), so actors given
    distinct ranks differ in size; the other parameters are drawn uniformly in their
    ranges (see :class:`Morphology`).
    """
    scale = float(np.clip(0.9 + 0.25 * rank + rng.uniform(-0.02, 0.02), 0.9, 1.15))
    return Morphology(
        scale=scale,
        stretch=tuple(float(v) for v in rng.uniform(0.95, 1.05, 3)),
        jaw_width=float(rng.uniform(-0.1, 0.12)),
        face_length=float(rng.uniform(-0.06, 0.1)),
        nose_length=float(rng.uniform(-0.25, 0.45)),
        brow=float(rng.uniform(-0.15, 0.25)),
        cheek=float(rng.uniform(-0.2, 0.3)),
        eye_spacing=float(rng.uniform(-0.25, 0.3)),
        asymmetry=float(rng.uniform(-0.12, 0.12)),
    )


def apply_morphology(points_cm: np.ndarray, morph: Morphology | None) -> np.ndarray:
    """The identity field ``F_a``: avatar points (cm) to the actor's face (mm).

    ``F_a`` is smooth and non-linear (local bumps on top of an anisotropic scaling), so an
    expression displacement ``d`` becomes ``F_a(p + d) − F_a(p)``, which depends on where
    it happens, as between two real faces. ``morph=None`` gives ``10·p`` (cm → mm).

    Parameters
    ----------
    points_cm : (..., 3) float64
        Points in the avatar frame, cm.
    morph : Morphology or None

    Returns
    -------
    (..., 3) float64
        Points in the actor frame, mm.
    """
    p = np.asarray(points_cm, dtype=np.float64)
    if morph is None:
        return 10.0 * p
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ax = np.abs(x)
    front = np.clip(z / 5.0, 0.0, 1.0) ** 2 * (3.0 - 2.0 * np.clip(z / 5.0, 0.0, 1.0))
    lower = np.clip((-2.0 - y) / 8.0, 0.0, 1.0)
    lower = lower * lower * (3.0 - 2.0 * lower)
    eyes = bump((ax - 3.2) ** 2 / 2.5**2 + (y - 0.4) ** 2 / 2.0**2, 1.0)
    x1 = x * (1.0 + morph.jaw_width * lower) + morph.eye_spacing * (x / 3.2) * eyes
    x1 = x1 + morph.asymmetry * bump(((x - 3.0) ** 2 + (y + 4.0) ** 2) / 16.0, 1.0)
    u = y + 1.0
    y1 = y + morph.face_length * 0.5 * (u - np.sqrt(u * u + 1.0))
    z1 = z + front * (
        morph.nose_length * bump(x * x / 1.4**2 + (y + 2.8) ** 2 / 2.8**2, 1.0)
        + morph.brow * bump(x * x / 4.5**2 + (y - 2.3) ** 2 / 1.2**2, 1.0)
        + morph.cheek * bump((ax - 4.2) ** 2 / 2.0**2 + (y + 3.0) ** 2 / 2.0**2, 1.0)
    )
    s = 10.0 * morph.scale * np.asarray(morph.stretch)
    return np.stack([x1 * s[0], y1 * s[1], z1 * s[2]], axis=-1)

