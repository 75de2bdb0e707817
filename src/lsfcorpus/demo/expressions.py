"""FACS-inspired emotion prototypes over the demo rig's shapes, and per-actor style.

Each of the six emotions is a prototype: a coefficient in ``[0, 1]`` per blendshape
(ICT/ARKit names), loosely following the FACS action units usually given for the
emotion (Ekman & Friesen):

- joy: cheek raiser + lip corner puller (AU6 + AU12): ``cheekSquint``, ``mouthSmile``,
  a little ``eyeSquint`` and ``mouthDimple``;
- surprise: brow raisers, upper lid raiser, jaw drop (AU1 + AU2 + AU5 + AU26):
  ``browInnerUp``, ``browOuterUp``, ``eyeWide``, ``jawOpen``;
- anger: brow lowerer, lid tightener, lip presser (AU4 + AU7 + AU24): ``browDown``,
  ``eyeSquint``, ``mouthPress``, a little ``noseSneer``;
- fear: brow raise drawn together, upper lid raiser, lip stretcher, jaw drop
  (AU1 + AU2 + AU4 + AU5 + AU20 + AU26): ``browInnerUp``, ``eyeWide``, ``mouthStretch``,
  a little ``jawOpen``;
- sadness: inner brow raiser, lip corner depressor, chin raiser (AU1 + AU15 + AU17):
  ``browInnerUp``, ``mouthFrown``, ``mouthShrugLower``;
- disgust: nose wrinkler, upper lip raiser (AU9 + AU10): ``noseSneer``, ``mouthUpperUp``,
  a little ``browDown`` and ``cheekSquint``.

The overlaps of real faces are kept on purpose (surprise and fear share brows and lids,
joy and disgust share the cheeks, anger and disgust the brow lowerer): the annotation
task must be as hard as in the paper, not easier.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lsfcorpus.errors import InputError

__all__ = [
    "EMOTIONS",
    "NEUTRAL",
    "PROTOTYPES",
    "actor_prototypes",
    "check_emotions",
    "prototype_matrix",
]

#: The six emotions of the protocol, in the paper's order (joy first).
EMOTIONS: tuple[str, ...] = ("joy", "surprise", "anger", "fear", "sadness", "disgust")
#: Label of rest frames.
NEUTRAL = "neutral"

#: Prototype coefficients at full intensity. A name without ``_L``/``_R`` that the rig
#: only has in sided form stands for both sides.
PROTOTYPES: dict[str, dict[str, float]] = {
    "joy": {"cheekSquint": 0.75, "mouthSmile": 0.9, "eyeSquint": 0.3, "mouthDimple": 0.2,
            "jawOpen": 0.08, "mouthUpperUp": 0.1},
    "surprise": {"browInnerUp": 0.8, "browOuterUp": 0.9, "eyeWide": 0.8, "jawOpen": 0.55,
                 "mouthFunnel": 0.15, "mouthLowerDown": 0.2},
    "anger": {"browDown": 0.9, "eyeSquint": 0.5, "mouthPress": 0.6, "noseSneer": 0.25,
              "mouthFrown": 0.15, "eyeWide": 0.1},
    "fear": {"browInnerUp": 0.85, "browOuterUp": 0.35, "browDown": 0.2, "eyeWide": 0.75,
             "mouthStretch": 0.65, "jawOpen": 0.25, "mouthLowerDown": 0.2},
    "sadness": {"browInnerUp": 0.7, "browDown": 0.15, "mouthFrown": 0.7,
                "mouthShrugLower": 0.5, "eyeBlink": 0.15, "mouthPress": 0.15},
    "disgust": {"noseSneer": 0.8, "mouthUpperUp": 0.7, "browDown": 0.3, "cheekSquint": 0.4,
                "eyeSquint": 0.3, "mouthShrugUpper": 0.2, "mouthFrown": 0.2},
}


def check_emotions(emotions: Sequence[str]) -> tuple[str, ...]:
    """Validate a list of emotion names (known, unique, at least one).

    Raises
    ------
    InputError
        Naming the unknown or repeated emotions and the allowed ones.
    """
    emotions = tuple(str(e) for e in emotions)
    unknown = [e for e in emotions if e not in EMOTIONS]
    if unknown or not emotions or len(set(emotions)) != len(emotions):
        problem = (f"unknown emotions {unknown}" if unknown
                   else "no emotion given" if not emotions else f"repeated emotions in {emotions}")
        raise InputError(None, "emotions", problem, f"choose distinct names among {list(EMOTIONS)}")
    return emotions


def prototype_matrix(shape_names: Sequence[str], emotions: Sequence[str] = EMOTIONS) -> np.ndarray:
    """Prototype coefficients as an array.

    Parameters
    ----------
    shape_names : sequence of str, length n_shapes
        The rig's shapes.
    emotions : sequence of str, length n_emotions

    Returns
    -------
    (n_emotions, n_shapes) float64
        Coefficients in ``[0, 1]``; a sided prototype entry fills both ``_L`` and ``_R``.

    Examples
    --------
    >>> from lsfcorpus.demo.rig import SHAPE_NAMES
    >>> p = prototype_matrix(SHAPE_NAMES, ["joy", "surprise"])
    >>> p.shape, float(p[0, SHAPE_NAMES.index("mouthSmile_R")])
    ((2, 45), 0.9)
    """
    names = list(shape_names)
    index = {n: i for i, n in enumerate(names)}
    out = np.zeros((len(emotions), len(names)))
    for k, emo in enumerate(check_emotions(emotions)):
        for shape, value in PROTOTYPES[emo].items():
            targets = [shape] if shape in index else [shape + "_L", shape + "_R"]
            missing = [t for t in targets if t not in index]
            if missing:
                raise ValueError(f"prototype {emo!r} needs shapes {missing} the rig lacks")
            out[k, [index[t] for t in targets]] = value
    return out


def _side_index(shape_names: Sequence[str]) -> np.ndarray:
    """+1 for ``_L`` shapes, −1 for ``_R`` shapes, 0 otherwise, shape (n_shapes,)."""
    return np.array([1.0 if n.endswith("_L") else -1.0 if n.endswith("_R") else 0.0
                     for n in shape_names])


def actor_prototypes(
    rng: np.random.Generator,
    shape_names: Sequence[str],
    emotions: Sequence[str] = EMOTIONS,
    *,
    style: float = 0.25,
    asymmetry: float = 0.1,
    leak: float = 0.1,
    drop: float = 0.2,
) -> np.ndarray:
    """One actor's own way of making each emotion: the prototypes, perturbed.

    Each non-zero weight is multiplied by a log-normal factor (``style``); each secondary
    component (prototype weight ≤ 0.3) is left out with probability ``drop``; the sided
    shapes get a side bias common to the actor plus a little per emotion (``asymmetry``:
    ``_L × (1 + a)``, ``_R × (1 − a)``); and three shapes the prototype does not use get a
    small weight (up to ``leak``), as real actors recruit a few extra muscles.

    Parameters
    ----------
    rng : numpy.random.Generator
    shape_names : sequence of str, length n_shapes
    emotions : sequence of str, length n_emotions
    style, asymmetry, leak, drop : float
        Sizes of the perturbations (all 0 gives the plain prototypes).

    Returns
    -------
    (n_emotions, n_shapes) float64
        Coefficients clipped to ``[0, 1]``.
    """
    base = prototype_matrix(shape_names, emotions)
    side = _side_index(shape_names)
    n_emo = base.shape[0]
    bias = rng.uniform(-asymmetry, asymmetry)
    factor = np.exp(rng.normal(0.0, style, size=base.shape))
    per_emo = bias + rng.normal(0.0, asymmetry / 3.0, size=(n_emo, 1))
    out = base * factor * (1.0 + per_emo * side[None, :])
    # Drop secondary components, both sides together.
    stems = [n.removesuffix("_L").removesuffix("_R") for n in shape_names]
    groups = {s: [i for i, t in enumerate(stems) if t == s] for s in dict.fromkeys(stems)}
    for k in range(n_emo):
        for idx in groups.values():
            w = base[k, idx].max()
            if 0.0 < w <= 0.3 and rng.uniform() < drop:
                out[k, idx] = 0.0
        unused = np.flatnonzero(base[k] == 0)
        pick = rng.choice(unused, size=min(3, unused.size), replace=False)
        out[k, pick] = rng.uniform(0.0, leak, size=pick.size)
    return np.clip(out, 0.0, 1.0)
