"""Generate a demo corpus that looks like a user's: rig, marker map, C3D takes, ELAN files.

The takes follow the paper's protocol (Reverdy et al. 2016, §2.1; method notes "Corpus
protocol"), for every actor and emotion:

- ``IE_<emotion>`` (isolated expressions): 5 to 6 cycles neutral → emotion → neutral.
  Each cycle draws its own rest (0.8–1.6 s), onset (0.2–0.5 s), hold (0.6–1.5 s), offset
  (0.2–0.5 s) and intensity (0.6–1.0).
- ``SE_<emotion>`` (expression sequence): neutral, then ``e o1 e o2 … o5 e`` where
  ``o1 … o5`` are the other emotions in the paper's order (for joy: "neutre joie surprise
  joie colère joie peur joie tristesse joie dégoût joie"). Consecutive expressions
  cross-fade into each other (0.2–0.5 s) without a neutral rest between them; the take
  starts and ends on a neutral rest.

Layout written under ``out_dir`` (what a user brings, plus the ground truth)::

    rig/neutral.obj, rig/<shape>.obj      the avatar (cm), see lsfcorpus.demo.rig
    marker_map.csv                        marker,vertex,role (face + 4 head markers)
    captures/actorNN/IE_<emotion>.c3d     markers in a lab frame, mm, Z up, NaN gaps
    captures/actorNN/IE_<emotion>.eaf     manual annotation, tier "emotion"
    captures/actorNN/IE_<emotion>.truth.parquet   ground truth per frame
    (same three files for SE_<emotion>)
    demo_manifest.json                    the options and the file list

How a frame is made, for actor ``a``: the true coefficients ``X`` (prototype of the
active emotion × intensity, the actor's style, blinks and a little idle activity) deform
the avatar, ``p = B0[V] + X · B[V]`` (cm); the actor's morphology ``F_a`` (a smooth,
non-linear identity field: size, proportions, jaw width, nose, brows, cheeks, a slight
asymmetry) maps it to the actor's face in mm, ``q = F_a(p)``, so the expression is
transferred through the same deformation and a retargeting RBF is needed; a smooth rigid
head motion and the placement in the lab give ``m = R(t) q + T(t)``; then Gaussian noise
and occlusion gaps (NaN) are added.

Ground truth (``<stem>.truth.parquet``, one row per frame): ``frame`` (int64), ``time_s``,
``bs_<shape>`` (float32, the coefficients that made the markers), ``label`` (``neutral``
or the emotion), ``phase`` (``neutral``, ``transition``, ``peak``), and the head pose
``head_qw, head_qx, head_qy, head_qz`` (unit quaternion of ``R(t)``) and
``head_tx, head_ty, head_tz`` (``T(t)``, mm) with ``lab = R(t) · actor + T(t)``.

Label rule: each expression event has an activation envelope ``e_k(t)`` in ``[0, 1]``
(smoothstep onset, hold at 1, smoothstep offset). A frame is labelled with the emotion of
the most active event if that activation is at least 0.5, else ``neutral``. So onsets
and offsets split at their midpoint, and an SE cross-fade switches label half-way. The
phase is ``peak`` where an event is fully active (its hold), ``neutral`` where none is
active, ``transition`` otherwise. The manual annotation (EAF) is the label runs with
every inner boundary moved by a uniform ±40 ms "human" jitter.

Deterministic: the same arguments give byte-identical C3D, EAF and Parquet files. Every
random draw comes from a generator seeded by ``seed``, the names of the actor and take
and the part drawn (coefficients, motion, noise, gaps, annotation), so a smaller demo is
a subset of the bigger one, not a different corpus, and switching noise or gaps off leaves
everything else unchanged.
"""

from __future__ import annotations

import json
import re
import sys
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from lsfcorpus.demo.expressions import (
    EMOTIONS,
    NEUTRAL,
    actor_prototypes,
    check_emotions,
    prototype_matrix,
)
from lsfcorpus.demo.rig import (
    LIP_Y,
    MIRROR,
    SHAPE_NAMES,
    build_demo_rig,
    bump,
    demo_skull_mask,
    face_point,
    write_demo_rig,
)
from lsfcorpus.errors import InputError
from lsfcorpus.io.annotations import frames_to_segments, write_eaf
from lsfcorpus.io.atomic import atomic_write_bytes, atomic_write_text
from lsfcorpus.io.markermap import MarkerMap, write_marker_map
from lsfcorpus.io.markers import Markers, write_c3d
from lsfcorpus.io.tables import write_table

__all__ = [
    "DEMO_MARKERS",
    "EAF_DATE",
    "SMALL_DEMO",
    "DemoManifest",
    "DemoTake",
    "Morphology",
    "Schedule",
    "apply_morphology",
    "demo_marker_map",
    "draw_morphology",
    "envelopes",
    "frame_labels",
    "generate_demo",
    "ie_schedule",
    "manual_annotation",
    "occlusion_mask",
    "se_schedule",
    "se_sequence",
]

#: Options for a tiny corpus (2 actors × 2 emotions, 2 cycles per IE take, shorter
#: phases), e.g. for a workflow test: ``generate_demo(out, **SMALL_DEMO)``.
SMALL_DEMO: dict[str, Any] = {"emotions": ("joy", "anger"), "reps": (2, 2),
                              "duration_scale": 0.7}

#: A fixed date for the EAF header, so that files are byte-identical run after run.
EAF_DATE = "2016-11-16T00:00:00+01:00"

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


# --------------------------------------------------------------------------------------
# Randomness
# --------------------------------------------------------------------------------------

def _rng(seed: int, *keys: str) -> np.random.Generator:
    """A generator seeded by ``seed`` and names (CRC-32), independent of other streams."""
    words = [int(seed) & 0xFFFFFFFF] + [zlib.crc32(k.encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence(words))


def _smooth_noise(rng: np.random.Generator, n_frames: int, n_dims: int, rate: float,
                  timescale_s: float) -> np.ndarray:
    """Smooth random signals (Gaussian-filtered white noise), zero mean, unit std per column.

    The noise is drawn and filtered on a grid ``timescale/8`` apart (a Gaussian of width
    ``timescale`` has no detail finer than that), then interpolated by a cubic spline to
    every frame, which keeps long timescales cheap.

    Returns
    -------
    (n_frames, n_dims) float64
    """
    sigma = max(timescale_s * rate, 1e-3)  # in frames
    step = max(1, int(sigma // 8))
    n_coarse = (n_frames - 1) // step + 2
    white = rng.normal(size=(n_coarse, n_dims))
    coarse = gaussian_filter1d(white, sigma=sigma / step, axis=0, mode="reflect")
    if step > 1:
        knots = np.arange(n_coarse) * step
        sm = CubicSpline(knots, coarse, axis=0)(np.arange(n_frames))
    else:
        sm = coarse[:n_frames]
    sm -= sm.mean(axis=0)
    std = sm.std(axis=0)
    return sm / np.where(std > 0, std, 1.0)


# --------------------------------------------------------------------------------------
# Schedules, envelopes, labels
# --------------------------------------------------------------------------------------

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
    """True label and phase of every frame (the rule is in the module docstring).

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


def _take_coefficients(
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
        coeffs += 0.02 * np.abs(_smooth_noise(rng, n_frames, n_shapes, rate, 0.25))
        blink = _blinks(rng, time_s)
        for name in ("eyeBlink_L", "eyeBlink_R"):
            k = SHAPE_NAMES.index(name)
            coeffs[:, k] = np.maximum(coeffs[:, k], blink)
    return np.clip(coeffs, 0.0, 1.0), env


# --------------------------------------------------------------------------------------
# Actor morphology
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Head motion, placement, noise, gaps
# --------------------------------------------------------------------------------------

# Avatar frame (X left, Y up, Z forward) to the lab (Z up): X -> -X, Y -> Z, Z -> Y.
_AVATAR_TO_LAB = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
_NECK_PIVOT_CM = np.array([0.0, -11.0, -3.0])


def _head_pose(rng: np.random.Generator, n_frames: int, rate: float, pivot_mm: np.ndarray,
               lab_rot: np.ndarray, lab_t: np.ndarray, motion: bool
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rigid pose ``lab = R q + T`` of the actor's head.

    The head turns about a neck pivot with smooth random yaw, pitch and roll (std 3°,
    2.5°, 1.5°; a fast part over ~0.7 s and a slow drift over ~4 s) and translates smoothly
    (std 10 mm per axis), then the placement in the lab is applied.

    Returns
    -------
    R : (n_frames, 3, 3) float64
    T : (n_frames, 3) float64, mm
    """
    if motion:
        fast = _smooth_noise(rng, n_frames, 3, rate, 0.7)
        slow = _smooth_noise(rng, n_frames, 3, rate, 4.0)
        angles = (0.6 * fast + 0.8 * slow) * np.array([3.0, 2.5, 1.5])  # deg, yaw pitch roll
        shift = 10.0 * (0.5 * _smooth_noise(rng, n_frames, 3, rate, 0.8)
                        + 0.87 * _smooth_noise(rng, n_frames, 3, rate, 3.0))
        rot = Rotation.from_euler("YXZ", angles, degrees=True).as_matrix()
    else:
        rot = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        shift = np.zeros((n_frames, 3))
    r_total = np.einsum("ij,fjk->fik", lab_rot, rot)
    t_local = pivot_mm[None, :] - np.einsum("fij,j->fi", rot, pivot_mm) + shift
    t_total = t_local @ lab_rot.T + lab_t[None, :]
    return r_total, t_total


def occlusion_mask(rng: np.random.Generator, n_frames: int, propensity: np.ndarray,
                   rate: float, fraction: float = 0.02) -> np.ndarray:
    """Occluded samples of a take: many short gaps and a few long ones.

    Short gaps last 1–20 frames; about one long gap (0.15–0.5 s) per 20 s of take. Gaps
    fall on markers in proportion to ``propensity`` (lips and lids more often, head
    markers rarely); their total is about ``fraction`` of the samples (a little less,
    where gaps overlap).

    Parameters
    ----------
    rng : numpy.random.Generator
    n_frames : int
    propensity : (n_markers,) float
        Relative gap rate of each marker.
    rate : float
        Frame rate, Hz.
    fraction : float
        Target fraction of occluded samples.

    Returns
    -------
    (n_frames, n_markers) bool
        True where the marker is occluded.
    """
    n_markers = propensity.size
    mask = np.zeros((n_markers, n_frames + 1), dtype=np.int64)
    budget = fraction * n_frames * n_markers
    if budget <= 0 or n_frames < 2:
        return np.zeros((n_frames, n_markers), dtype=bool)
    weights = propensity / propensity.sum()
    n_long = int(rng.poisson(n_frames / rate / 20.0))
    long_len = np.round(rng.uniform(0.15, 0.5, n_long) * rate).astype(np.int64)
    long_len = np.clip(long_len, 1, n_frames - 1)
    short_budget = max(budget - long_len.sum(), 0.0)
    lengths_pool = np.arange(1, 21)
    p_len = 1.0 / np.sqrt(lengths_pool)
    p_len /= p_len.sum()
    n_short = round(short_budget / float((lengths_pool * p_len).sum()))
    short_len = rng.choice(lengths_pool, size=n_short, p=p_len)
    lengths = np.minimum(np.concatenate([long_len, short_len]), n_frames - 1)
    who = rng.choice(n_markers, size=lengths.size, p=weights)
    starts = (rng.uniform(0.0, 1.0, lengths.size) * (n_frames - lengths)).astype(np.int64)
    np.add.at(mask, (who, starts), 1)
    np.add.at(mask, (who, starts + lengths), -1)
    return (np.cumsum(mask, axis=1)[:, :n_frames] > 0).T


def _propensity(labels: Sequence[str]) -> np.ndarray:
    """Relative occlusion rate per marker label: lips and lids high, head markers low."""
    out = []
    for lab in labels:
        if lab.startswith("head"):
            out.append(0.3)
        elif lab.startswith(("lip", "lid")):
            out.append(3.0)
        elif lab.startswith(("mouth", "nose_wing", "eye")):
            out.append(1.8)
        else:
            out.append(1.0)
    return np.asarray(out)


# --------------------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DemoTake:
    """One generated take and its files.

    Attributes
    ----------
    actor : str
        Actor folder name (``actor01`` …).
    take : str
        Take name, the file stem (``IE_joy``, ``SE_joy`` …).
    take_type : str
        ``"IE"`` or ``"SE"``.
    emotion : str
    c3d, eaf, truth : Path
        The marker file, its manual annotation and its ground truth.
    n_frames : int
    duration_s : float
        ``n_frames / rate``.
    labels : tuple of str
        The sequence of true labels, one per run (e.g. ``neutral joy neutral …``).
    """

    actor: str
    take: str
    take_type: str
    emotion: str
    c3d: Path
    eaf: Path
    truth: Path
    n_frames: int
    duration_s: float
    labels: tuple[str, ...]


@dataclass(frozen=True)
class DemoManifest:
    """What :func:`generate_demo` wrote.

    Attributes
    ----------
    out_dir : Path
        The demo folder.
    rig_dir : Path
        ``out_dir / "rig"``: ``neutral.obj`` + one OBJ per shape, in ``rig_units``.
    rig_units : str
        ``"cm"``.
    marker_map : Path
        ``out_dir / "marker_map.csv"``.
    captures_dir : Path
        ``out_dir / "captures"``, one sub-folder per actor.
    manifest : Path
        ``out_dir / "demo_manifest.json"`` (this record, paths relative to ``out_dir``).
    actors : tuple of str
    emotions : tuple of str
    shape_names : tuple of str
        The rig's shapes, the order of the ``bs_<shape>`` truth columns.
    rate : float
        Frame rate, Hz.
    seed : int
    takes : tuple of DemoTake
        Sorted by actor, then emotion (in ``emotions`` order), IE before SE.
    morphology : dict of str to Morphology
        Each actor's identity-field parameters.
    options : dict
        The other generation options (noise, gaps, motion …).
    """

    out_dir: Path
    rig_dir: Path
    rig_units: str
    marker_map: Path
    captures_dir: Path
    manifest: Path
    actors: tuple[str, ...]
    emotions: tuple[str, ...]
    shape_names: tuple[str, ...]
    rate: float
    seed: int
    takes: tuple[DemoTake, ...]
    morphology: dict[str, Morphology] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    def take(self, actor: str, take: str) -> DemoTake:
        """The take named ``take`` (e.g. ``"IE_joy"``) of ``actor``."""
        for t in self.takes:
            if t.actor == actor and t.take == take:
                return t
        raise KeyError(f"no take {take!r} for actor {actor!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record with paths relative to ``out_dir``."""
        rel = lambda p: Path(p).relative_to(self.out_dir).as_posix()  # noqa: E731
        return {
            "rig_dir": rel(self.rig_dir), "rig_units": self.rig_units,
            "marker_map": rel(self.marker_map), "captures_dir": rel(self.captures_dir),
            "actors": list(self.actors), "emotions": list(self.emotions),
            "shape_names": list(self.shape_names), "rate": self.rate, "seed": self.seed,
            "options": self.options,
            "morphology": {a: {**vars(m), "stretch": list(m.stretch)}
                           for a, m in self.morphology.items()},
            "takes": [{"actor": t.actor, "take": t.take, "take_type": t.take_type,
                       "emotion": t.emotion, "c3d": rel(t.c3d), "eaf": rel(t.eaf),
                       "truth": rel(t.truth), "n_frames": t.n_frames,
                       "duration_s": t.duration_s, "labels": list(t.labels)}
                      for t in self.takes],
        }


def _check_options(n_actors: int, rate: float, reps: tuple[int, int], noise_mm: float,
                   duration_scale: float, occlusion_fraction: float) -> None:
    """Raise InputError on an option outside its range."""
    checks = [
        ("n_actors", isinstance(n_actors, int | np.integer) and 1 <= n_actors <= 99,
         f"must be an integer in 1..99, got {n_actors!r}", "give 1 to 99 actors"),
        ("rate", np.isfinite(rate) and rate >= 10.0, f"must be >= 10 Hz, got {rate!r}",
         "use a capture rate such as 200"),
        ("reps", len(reps) == 2 and 1 <= reps[0] <= reps[1] <= 20,
         f"must be (low, high) with 1 <= low <= high <= 20, got {reps!r}",
         "the paper uses (5, 6)"),
        ("noise_mm", np.isfinite(noise_mm) and noise_mm >= 0.0,
         f"must be >= 0, got {noise_mm!r}", "use 0.5 mm (0 for noiseless markers)"),
        ("duration_scale", np.isfinite(duration_scale) and 0.1 <= duration_scale <= 10.0,
         f"must be in [0.1, 10], got {duration_scale!r}", "use 1.0 for the protocol's timing"),
        ("occlusion_fraction", 0.0 <= occlusion_fraction <= 0.2,
         f"must be in [0, 0.2], got {occlusion_fraction!r}", "use about 0.02"),
    ]
    for name, ok, problem, fix in checks:
        if not ok:
            raise InputError(None, name, problem, fix)


def _fix_eaf_date(path: Path) -> None:
    """Replace the EAF header's creation DATE by :data:`EAF_DATE` (pympi stamps the clock)."""
    data = path.read_bytes()
    fixed = re.sub(rb'DATE="[^"]*"', f'DATE="{EAF_DATE}"'.encode(), data, count=1)
    if fixed != data:
        atomic_write_bytes(path, fixed)


def _remove_stale_takes(out: Path, takes: Sequence[DemoTake]) -> None:
    """Delete the take files an earlier demo in ``out`` listed and this one did not write.

    Only files named in the previous ``demo_manifest.json`` are touched, so a smaller demo
    written over a bigger one leaves no extra takes behind for the workflow to find.
    """
    path = out / "demo_manifest.json"
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        listed = [t[key] for t in old["takes"] for key in ("c3d", "eaf", "truth")]
    except (OSError, ValueError, KeyError, TypeError):
        return
    keep = {Path(p).resolve() for t in takes for p in (t.c3d, t.eaf, t.truth)}
    root = out.resolve()
    for rel in listed:
        target = (out / str(rel)).resolve()
        if target not in keep and target.is_relative_to(root) and target.is_file():
            target.unlink()


def _run_labels(label: np.ndarray) -> tuple[str, ...]:
    """The label of each run of equal consecutive labels."""
    change = np.ones(label.size, dtype=bool)
    change[1:] = label[1:] != label[:-1]
    return tuple(str(v) for v in label[change])


def generate_demo(
    out_dir: str | Path,
    *,
    seed: int = 2016,
    n_actors: int = 2,
    rate: float = 200.0,
    emotions: Sequence[str] = EMOTIONS,
    noise_mm: float = 0.5,
    occlusion: bool = True,
    occlusion_fraction: float = 0.02,
    head_motion: bool = True,
    morphology: bool = True,
    style: bool = True,
    idle: bool = True,
    reps: tuple[int, int] = (5, 6),
    duration_scale: float = 1.0,
    progress: bool = True,
) -> DemoManifest:
    """Write a demo corpus (rig, marker map, C3D + EAF takes, ground truth) to ``out_dir``.

    Parameters
    ----------
    out_dir : str or Path
        Target folder (created). Files already there with the same names are replaced;
        takes that an earlier demo there listed in its manifest and this one does not
        write are deleted; nothing else is touched.
    seed : int
        Seed of every random draw.
    n_actors : int
        Number of actors (``actor01`` …), each with its own morphology, style and lab
        placement.
    rate : float
        Frame rate, Hz (the paper: 200).
    emotions : sequence of str
        Emotions to record, among :data:`~lsfcorpus.demo.expressions.EMOTIONS`; the SE
        takes alternate with these only.
    noise_mm : float
        Std of the Gaussian marker noise per coordinate, mm.
    occlusion : bool
        Add occlusion gaps (NaN samples).
    occlusion_fraction : float
        Target fraction of occluded samples when ``occlusion`` is on.
    head_motion : bool
        Smooth rigid head motion; without it the head keeps its lab placement.
    morphology : bool
        Actors' faces differ from the avatar (identity field); without it an actor's face
        is the avatar in mm.
    style : bool
        Per-actor perturbation of the prototypes (without it every actor uses the plain
        prototypes; per-repetition variation remains).
    idle : bool
        Blinks and small idle activity.
    reps : (int, int)
        Range of the number of cycles of an IE take (the paper: 5 to 6).
    duration_scale : float
        Factor on every rest, ramp and hold duration.
    progress : bool
        Print one line per take on stderr.

    Returns
    -------
    DemoManifest

    Raises
    ------
    InputError
        An option out of range or an unknown emotion.

    Notes
    -----
    With ``noise_mm=0, occlusion=False, head_motion=False, morphology=False``, the
    markers are exactly ``R · 10 · (B0[V] + X · B[V]) + T`` with ``X`` the truth
    coefficients (float32) and ``R, T`` the truth head pose (the lab placement).
    """
    emotions = check_emotions(emotions)
    reps = (int(reps[0]), int(reps[1]))
    rate = float(rate)
    _check_options(n_actors, rate, reps, float(noise_mm), float(duration_scale),
                   float(occlusion_fraction))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig_dir = out / "rig"
    captures_dir = out / "captures"
    write_demo_rig(rig_dir)
    mmap = demo_marker_map()
    write_marker_map(out / "marker_map.csv", mmap)

    neutral, _, deltas = build_demo_rig()
    verts = np.asarray(mmap.vertices)
    b0 = neutral[verts]  # (m, 3) cm
    basis = np.stack([deltas[n][verts] for n in SHAPE_NAMES])  # (s, m, 3) cm
    labels = tuple(mmap.markers)
    propensity = _propensity(labels)
    actors = tuple(f"actor{k + 1:02d}" for k in range(n_actors))
    options = {"noise_mm": float(noise_mm), "occlusion": bool(occlusion),
               "occlusion_fraction": float(occlusion_fraction), "head_motion": bool(head_motion),
               "morphology": bool(morphology), "style": bool(style), "idle": bool(idle),
               "reps": list(reps), "duration_scale": float(duration_scale),
               "up_axis": "Z", "marker_units": "mm"}
    takes: list[DemoTake] = []
    morphs: dict[str, Morphology] = {}
    for k, actor in enumerate(actors):
        # Golden-ratio spread of the actors' sizes, independent of how many there are.
        morph = draw_morphology(_rng(seed, "actor", actor, "morphology"),
                                (0.5 + 0.6180339887 * k) % 1.0)
        morphs[actor] = morph if morphology else Morphology()
        protos_all = (actor_prototypes(_rng(seed, "actor", actor, "style"), SHAPE_NAMES, EMOTIONS)
                      if style else prototype_matrix(SHAPE_NAMES, EMOTIONS))
        protos = {e: protos_all[EMOTIONS.index(e)] for e in EMOTIONS}
        prng = _rng(seed, "actor", actor, "placement")
        yaw = prng.uniform(-30.0, 30.0)
        lab_rot = Rotation.from_euler("z", yaw, degrees=True).as_matrix() @ _AVATAR_TO_LAB
        lab_t = np.array([prng.uniform(-300, 300), prng.uniform(-300, 300),
                          prng.uniform(1450, 1700)])
        fmorph = morph if morphology else None
        pivot = apply_morphology(_NECK_PIVOT_CM, fmorph)
        actor_dir = captures_dir / actor
        for emotion in emotions:
            for take_type in ("IE", "SE"):
                take = f"{take_type}_{emotion}"
                srng = _rng(seed, "take", actor, take, "schedule")
                if take_type == "IE":
                    sched = ie_schedule(srng, emotion, reps, duration_scale)
                else:
                    sched = se_schedule(srng, emotion, emotions, duration_scale)
                takes.append(_write_take(
                    int(seed), actor_dir, actor, take, take_type, emotion, sched, protos, rate,
                    b0, basis, fmorph, pivot, lab_rot, lab_t, labels, propensity,
                    noise_mm=float(noise_mm), occlusion=occlusion,
                    occlusion_fraction=float(occlusion_fraction), head_motion=head_motion,
                    idle=idle, progress=progress))
    _remove_stale_takes(out, takes)
    manifest = DemoManifest(out, rig_dir, "cm", out / "marker_map.csv", captures_dir,
                            out / "demo_manifest.json", actors, emotions, SHAPE_NAMES, rate,
                            int(seed), tuple(takes), morphs, options)
    atomic_write_text(manifest.manifest,
                      json.dumps(manifest.to_dict(), indent=2, sort_keys=True) + "\n")
    return manifest


def _write_take(
    seed: int,
    actor_dir: Path,
    actor: str,
    take: str,
    take_type: str,
    emotion: str,
    sched: Schedule,
    protos: dict[str, np.ndarray],
    rate: float,
    b0: np.ndarray,
    basis: np.ndarray,
    morph: Morphology | None,
    pivot: np.ndarray,
    lab_rot: np.ndarray,
    lab_t: np.ndarray,
    labels: tuple[str, ...],
    propensity: np.ndarray,
    *,
    noise_mm: float,
    occlusion: bool,
    occlusion_fraction: float,
    head_motion: bool,
    idle: bool,
    progress: bool,
) -> DemoTake:
    """Synthesise one take and write its C3D, EAF and truth Parquet.

    Each random part (coefficients, head motion, noise, gaps, annotation) has its own
    stream, so switching one off leaves the others as they were.
    """

    def rng(part: str) -> np.random.Generator:
        return _rng(seed, "take", actor, take, part)

    n_frames = int(np.ceil(sched.duration_s * rate))
    time_s = np.arange(n_frames) / rate
    coeffs, env = _take_coefficients(rng("coefficients"), sched, protos, time_s, rate, idle)
    coeffs32 = coeffs.astype(np.float32)
    # Markers come from the stored (float32) coefficients, so the truth is exact.
    x = coeffs32.astype(np.float64)
    avatar = b0[None] + (x @ basis.reshape(basis.shape[0], -1)).reshape(n_frames, -1, 3)  # cm
    face = apply_morphology(avatar, morph)  # (f, m, 3) mm, actor frame
    rot, trans = _head_pose(rng("motion"), n_frames, rate, pivot, lab_rot, lab_t, head_motion)
    lab = face @ rot.transpose(0, 2, 1) + trans[:, None, :]  # R q + T per frame
    if noise_mm > 0:
        lab += rng("noise").normal(0.0, noise_mm, size=lab.shape)
    if occlusion and occlusion_fraction > 0:
        gaps = occlusion_mask(rng("gaps"), n_frames, propensity, rate, occlusion_fraction)
        lab[gaps] = np.nan

    label, phase = frame_labels(sched, env)
    annotation = manual_annotation(rng("annotation"), label, rate)

    stem = actor_dir / take
    c3d, eaf, truth = (Path(f"{stem}.c3d"), Path(f"{stem}.eaf"), Path(f"{stem}.truth.parquet"))
    write_c3d(c3d, Markers(lab, labels, rate))
    vocab = [NEUTRAL, *EMOTIONS]
    write_eaf(eaf, {"emotion": annotation}, vocabularies={"emotion": vocab})
    _fix_eaf_date(eaf)
    quat = Rotation.from_matrix(rot).as_quat()  # x, y, z, w
    quat *= np.where(quat[:, 3:] < 0, -1.0, 1.0)  # w >= 0
    cols: dict[str, Any] = {"frame": np.arange(n_frames, dtype=np.int64), "time_s": time_s}
    cols.update({f"bs_{n}": coeffs32[:, i] for i, n in enumerate(SHAPE_NAMES)})
    cols.update({"label": pd.Series(label, dtype=object), "phase": pd.Series(phase, dtype=object),
                 "head_qw": quat[:, 3], "head_qx": quat[:, 0], "head_qy": quat[:, 1],
                 "head_qz": quat[:, 2], "head_tx": trans[:, 0], "head_ty": trans[:, 1],
                 "head_tz": trans[:, 2]})
    meta = {"actor": actor, "take": take, "take_type": take_type, "emotion": emotion,
            "rate": rate, "shape_names": list(SHAPE_NAMES), "marker_units": "mm",
            "pose": "lab = R(q) @ actor + t, mm", "label_rule": "activation >= 0.5"}
    write_table(truth, pd.DataFrame(cols), meta)
    if progress:
        print(f"demo: {actor} {take}: {n_frames} frames ({n_frames / rate:.1f} s)",
              file=sys.stderr)
    return DemoTake(actor, take, take_type, emotion, c3d, eaf, truth, n_frames,
                    n_frames / rate, _run_labels(label))
