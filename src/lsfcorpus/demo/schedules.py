"""Expression schedules of the demo takes: events, activation envelopes, labels, coefficients.

An IE take is cycles of neutral → emotion → neutral (:func:`ie_schedule`), an SE take the
cross-faded sequence of :func:`se_sequence` (:func:`se_schedule`). Each event has an
activation envelope (:func:`envelopes`); the true label and phase of every frame follow from
them (:func:`frame_labels`, the rule is in :mod:`lsfcorpus.demo.captures`), the "human"
annotation from the labels (:func:`manual_annotation`) and the true coefficients from the
envelopes, the actor's prototypes, blinks and idle activity (:func:`take_coefficients`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lsfcorpus.demo.expressions import EMOTIONS, NEUTRAL
from lsfcorpus.demo.noise import smooth_noise
from lsfcorpus.demo.rig import SHAPE_NAMES
from lsfcorpus.io.annotations import frames_to_segments

__all__ = [
    "Schedule",
    "envelopes",
    "frame_labels",
    "ie_schedule",
    "manual_annotation",
    "se_schedule",
    "se_sequence",
    "take_coefficients",
]


@dataclass(frozen=True)
class Schedule:
    """The expression events of one take.

    Event ``k`` ramps up from ``start[k]`` to ``hold[k]``, stays fully active until
    ``release[k]`` and ramps down until ``end[k]`` (all in s).

    Attributes
    ----------
    start, hold, release, end : (n_events,) float64
        Event times, s.
    emotion : tuple of str, length n_events
    intensity : (n_events,) float64
        Intensity of each event in ``[0, 1]``.
    duration_s : float
        Length of the take, s.
    """

    start: np.ndarray
    hold: np.ndarray
    release: np.ndarray
    end: np.ndarray
    emotion: tuple[str, ...]
    intensity: np.ndarray
    duration_s: float


def ie_schedule(rng: np.random.Generator, emotion: str, reps: tuple[int, int] = (5, 6),
                duration_scale: float = 1.0) -> Schedule:
    """Schedule of an IE take: ``reps`` cycles of neutral rest → emotion → neutral.

    Rest 0.8–1.6 s, onset 0.2–0.5 s, hold 0.6–1.5 s, offset 0.2–0.5 s, intensity 0.6–1.0,
    each drawn per cycle (durations times ``duration_scale``); the take starts and ends
    with a rest.
    """
    n = int(rng.integers(reps[0], reps[1] + 1))
    s = float(duration_scale)
    rest = rng.uniform(0.8, 1.6, n + 1) * s
    onset = rng.uniform(0.2, 0.5, n) * s
    hold = rng.uniform(0.6, 1.5, n) * s
    offset = rng.uniform(0.2, 0.5, n) * s
    intensity = rng.uniform(0.6, 1.0, n)
    cycle = onset + hold + offset + rest[1:]
    start = rest[0] + np.concatenate([[0.0], np.cumsum(cycle)[:-1]])
    return Schedule(start, start + onset, start + onset + hold, start + onset + hold + offset,
                    (emotion,) * n, intensity, float(rest[0] + cycle.sum()))


def se_sequence(emotion: str, emotions: Sequence[str] = EMOTIONS) -> tuple[str, ...]:
    """The SE order for ``emotion``: ``e o1 e o2 … e`` over the other ``emotions``.

    Examples
    --------
    >>> se_sequence("joy", ("joy", "surprise", "anger"))
    ('joy', 'surprise', 'joy', 'anger', 'joy')
    """
    others = [e for e in emotions if e != emotion]
    seq = [emotion]
    for o in others:
        seq += [o, emotion]
    return tuple(seq)


def se_schedule(rng: np.random.Generator, emotion: str, emotions: Sequence[str] = EMOTIONS,
                duration_scale: float = 1.0) -> Schedule:
    """Schedule of an SE take: rest, then :func:`se_sequence` with cross-fades, then rest.

    Each expression holds 0.6–1.5 s with intensity 0.6–1.0; the first onset and the last
    offset take 0.2–0.5 s; between two expressions the offset of one is the onset of the
    next (0.2–0.5 s); the rests at both ends last 0.8–1.6 s.
    """
    seq = se_sequence(emotion, emotions)
    n = len(seq)
    s = float(duration_scale)
    rest = rng.uniform(0.8, 1.6, 2) * s
    ramps = rng.uniform(0.2, 0.5, n + 1) * s  # ramp k precedes event k; ramp n ends the last
    hold = rng.uniform(0.6, 1.5, n) * s
    intensity = rng.uniform(0.6, 1.0, n)
    # start[k] = rest0 + sum_{j<k} (ramp[j] + hold[j]); event k ramps in over ramps[k].
    start = rest[0] + np.concatenate([[0.0], np.cumsum(ramps[:-1] + hold)[:-1]])
    hold_t = start + ramps[:-1]
    release = hold_t + hold
    end = release + ramps[1:]
    return Schedule(start, hold_t, release, end, seq, intensity, float(end[-1] + rest[1]))


def _ease(u: np.ndarray) -> np.ndarray:
    """Smoothstep ``3u² − 2u³`` on ``[0, 1]`` (u already clipped)."""
    return u * u * (3.0 - 2.0 * u)


def envelopes(schedule: Schedule, time_s: np.ndarray) -> np.ndarray:
    """Activation of every event at every frame.

    Parameters
    ----------
    schedule : Schedule
    time_s : (n_frames,) float64
        Frame times, s.

    Returns
    -------
    (n_events, n_frames) float64
        ``e_k(t)`` in ``[0, 1]``: 0 before ``start`` and after ``end``, 1 during the hold,
        smoothstep ramps between. In an SE cross-fade the two envelopes sum to 1.
    """
    t = np.asarray(time_s, dtype=np.float64)[None, :]
    a, b = schedule.start[:, None], schedule.hold[:, None]
    c, d = schedule.release[:, None], schedule.end[:, None]
    up = _ease(np.clip((t - a) / (b - a), 0.0, 1.0))
    down = _ease(np.clip((t - c) / (d - c), 0.0, 1.0))
    return up * (1.0 - down)


def frame_labels(schedule: Schedule, env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True label and phase of every frame (the rule: :mod:`lsfcorpus.demo.captures`).

    Returns
    -------
    label : (n_frames,) object
        ``"neutral"`` or the emotion of the most active event (activation ≥ 0.5).
    phase : (n_frames,) object
        ``"peak"`` (an event at 1), ``"neutral"`` (none active) or ``"transition"``.
    """
    n_frames = env.shape[1]
    if env.shape[0] == 0:
        neutral = np.full(n_frames, NEUTRAL, dtype=object)
        return neutral, neutral.copy()
    top = env.max(axis=0)
    which = env.argmax(axis=0)
    emo = np.asarray(schedule.emotion, dtype=object)[which]
    label = np.where(top >= 0.5, emo, NEUTRAL).astype(object)
    phase = np.where(top >= 1.0, "peak", np.where(top > 0.0, "transition", NEUTRAL)).astype(object)
    return label, phase


def manual_annotation(rng: np.random.Generator, label: np.ndarray, rate: float,
                      jitter_s: float = 0.04) -> pd.DataFrame:
    """A "human" annotation: the runs of ``label`` with inner boundaries jittered.

    Parameters
    ----------
    rng : numpy.random.Generator
    label : (n_frames,) object
        True per-frame labels.
    rate : float
        Frame rate, Hz.
    jitter_s : float
        Each inner boundary moves by a uniform draw in ``[-jitter_s, jitter_s]``.

    Returns
    -------
    DataFrame
        Segments ``start_s, end_s, label`` covering ``[0, n_frames / rate]``.
    """
    seg = frames_to_segments(label, rate)
    bounds = np.concatenate([seg["start_s"].to_numpy(), seg["end_s"].to_numpy()[-1:]])
    inner = bounds[1:-1] + rng.uniform(-jitter_s, jitter_s, bounds.size - 2)
    bounds = np.concatenate([bounds[:1], inner, bounds[-1:]])
    # Keep every segment at least 20 ms long whatever the jitter did.
    bounds = np.maximum.accumulate(np.maximum(bounds, bounds[0] + 0.02 * np.arange(bounds.size)))
    return pd.DataFrame({"start_s": bounds[:-1], "end_s": bounds[1:],
                         "label": seg["label"].to_numpy()})



# --------------------------------------------------------------------------------------
# Coefficients
# --------------------------------------------------------------------------------------

def _blinks(rng: np.random.Generator, time_s: np.ndarray) -> np.ndarray:
    """Eye-blink activation ``(n_frames,)``: a blink every 2–6 s, 0.15–0.3 s long."""
    duration = float(time_s[-1]) if time_s.size else 0.0
    gaps = rng.uniform(2.0, 6.0, int(duration / 2.0) + 2)
    onsets = rng.uniform(0.3, 2.0) + np.concatenate([[0.0], np.cumsum(gaps)[:-1]])
    onsets = onsets[onsets < duration]
    lengths = rng.uniform(0.15, 0.3, onsets.size)
    amps = rng.uniform(0.75, 1.0, onsets.size)
    u = (time_s[None, :] - onsets[:, None]) / lengths[:, None]
    # Fast close (first 35 %), slower opening.
    shape = np.where(u < 0.35, np.sin(0.5 * np.pi * u / 0.35) ** 2,
                     np.cos(0.5 * np.pi * (u - 0.35) / 0.65) ** 2)
    shape = np.where((u >= 0) & (u <= 1), shape, 0.0)
    return (amps[:, None] * shape).max(axis=0, initial=0.0)


def take_coefficients(
    rng: np.random.Generator,
    schedule: Schedule,
    protos: dict[str, np.ndarray],
    time_s: np.ndarray,
    rate: float,
    idle: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """True coefficients ``(n_frames, n_shapes)`` in ``[0, 1]`` and the envelopes."""
    env = envelopes(schedule, time_s)
    n_shapes = len(SHAPE_NAMES)
    # Per-event coefficients: intensity × the actor's prototype × a small per-repetition
    # variation of each weight.
    jitter = np.exp(rng.normal(0.0, 0.12, size=(len(schedule.emotion), n_shapes)))
    events = np.stack([protos[e] for e in schedule.emotion]) if schedule.emotion else (
        np.zeros((0, n_shapes)))
    coeffs = env.T @ (schedule.intensity[:, None] * events * jitter)
    if idle:
        n_frames = time_s.size
        coeffs += 0.02 * np.abs(smooth_noise(rng, n_frames, n_shapes, rate, 0.25))
        blink = _blinks(rng, time_s)
        for name in ("eyeBlink_L", "eyeBlink_R"):
            k = SHAPE_NAMES.index(name)
            coeffs[:, k] = np.maximum(coeffs[:, k], blink)
    return np.clip(coeffs, 0.0, 1.0), env

