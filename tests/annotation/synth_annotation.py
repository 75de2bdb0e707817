"""Seeded synthetic emotion-like coefficient takes for the annotation tests.

Not the demo generator: a small stand-in with the properties that matter to the models.
Each emotion activates a few of ``n_shapes`` blendshapes (confusable pairs share shapes:
joy/anger, surprise/fear); each actor scales every shape by its own gain (morphology);
expressions rise and fall with smooth ramps; noise is clipped at 0, so neutral spans hold
exact zeros; two shapes never move. Manual labels put the boundary at the middle of each
ramp, and the first frames are unannotated (None).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

EMOTIONS = ("joy", "surprise", "anger", "fear", "sadness", "disgust")
N_SHAPES = 16

# shape indices activated by each emotion (shapes 14, 15 never move)
_ACTIVE = {
    "joy": (0, 1, 2, 3),
    "anger": (2, 3, 4, 5),
    "surprise": (6, 7, 8, 9),
    "fear": (8, 9, 10, 11),
    "sadness": (12, 13, 0, 10),
    "disgust": (4, 5, 12, 7),
}


@dataclass
class Take:
    actor: str
    emotion: str
    kind: str  # "IE" or "SE"
    X: np.ndarray  # (n_frames, N_SHAPES)
    manual: np.ndarray  # (n_frames,) object
    rate: float


def prototypes(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Emotion prototypes (n_shapes,), values in [0.45, 0.9] on the active shapes."""
    out = {}
    for e in EMOTIONS:
        p = np.zeros(N_SHAPES)
        p[list(_ACTIVE[e])] = rng.uniform(0.45, 0.9, 4)
        out[e] = p
    return out


def _smoothstep(n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return t * t * (3 - 2 * t)


def _render(segments, protos, gain, rate, rng, noise):
    """segments: list of (label, hold_s); expressions are joined by ramps of ~0.4 s."""
    targets, labels = [], []
    prev = np.zeros(N_SHAPES)
    prev_label = None
    for label, hold in segments:
        target = np.zeros(N_SHAPES) if label == "neutral" else protos[label] * gain
        if prev_label is not None:
            n_ramp = int(rng.uniform(0.3, 0.5) * rate)
            ramp = _smoothstep(n_ramp)[:, None]
            targets.append(prev + (target - prev) * ramp)
            half = n_ramp // 2
            labels += [prev_label] * half + [label] * (n_ramp - half)
        n_hold = int(hold * rate)
        wobble = 1.0 + 0.05 * np.sin(np.linspace(0, rng.uniform(2, 6), n_hold))[:, None]
        targets.append(np.repeat(target[None], n_hold, axis=0) * wobble)
        labels += [label] * n_hold
        prev, prev_label = target, label
    X = np.concatenate(targets)
    X = np.clip(X + rng.normal(0.0, noise, X.shape), 0.0, 1.0)
    X[:, 14:] = 0.0
    manual = np.array(labels, dtype=object)
    manual[: int(0.2 * rate)] = None
    return X, manual


def make_corpus(
    seed: int = 0, actors: int = 3, rate: float = 50.0, reps: int = 5, noise: float = 0.02,
    nan_runs: bool = True,
) -> list[Take]:
    """IE and SE takes for every actor and emotion."""
    rng = np.random.default_rng(seed)
    protos = prototypes(rng)
    takes: list[Take] = []
    for a in range(actors):
        gain = rng.uniform(0.75, 1.25, N_SHAPES)
        for e in EMOTIONS:
            seg = []
            for _ in range(reps):
                seg += [("neutral", rng.uniform(0.8, 1.4)), (e, rng.uniform(0.9, 1.5))]
            seg.append(("neutral", 1.0))
            X, manual = _render(seg, protos, gain, rate, rng, noise)
            takes.append(Take(f"A{a}", e, "IE", X, manual, rate))
            others = [o for o in EMOTIONS if o != e]
            rng.shuffle(others)
            seg = [("neutral", 1.0), (e, rng.uniform(0.9, 1.4))]
            for o in others:
                seg += [(o, rng.uniform(0.9, 1.4)), (e, rng.uniform(0.9, 1.4))]
            seg.append(("neutral", 1.0))
            X, manual = _render(seg, protos, gain, rate, rng, noise)
            if nan_runs:
                start = int(rng.integers(len(X) // 4, len(X) // 2))
                X[start:start + 5] = np.nan
            takes.append(Take(f"A{a}", e, "SE", X, manual, rate))
    return takes
