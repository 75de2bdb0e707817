"""One demo take: its actor, its synthesis (coefficients → markers in the lab) and its files.

:func:`synthesise_take` makes the arrays of a take (see :mod:`lsfcorpus.demo.captures` for
how a frame is made), :func:`write_take` writes them as the C3D, the manual annotation (EAF)
and the ground truth (Parquet). Each random part of a take (schedule, coefficients, head
motion, noise, gaps, annotation) has its own stream (:func:`take_rng`), so switching one
off leaves the others as they were.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lsfcorpus.arrays import label_runs
from lsfcorpus.demo.expressions import EMOTIONS, NEUTRAL, actor_prototypes, prototype_matrix
from lsfcorpus.demo.headpose import NECK_PIVOT_CM, head_pose, head_quaternions, lab_placement
from lsfcorpus.demo.manifest import DemoTake
from lsfcorpus.demo.morphology import Morphology, apply_morphology, draw_morphology
from lsfcorpus.demo.noise import seeded_rng
from lsfcorpus.demo.occlusion import occlusion_mask, occlusion_propensity
from lsfcorpus.demo.rig import SHAPE_NAMES, build_demo_rig
from lsfcorpus.demo.schedules import (
    Schedule,
    frame_labels,
    ie_schedule,
    manual_annotation,
    se_schedule,
    take_coefficients,
)
from lsfcorpus.io.annotations import write_eaf
from lsfcorpus.io.markermap import MarkerMap
from lsfcorpus.io.markers import Markers, write_c3d
from lsfcorpus.io.tables import write_table

__all__ = [
    "DemoActor",
    "MarkerRig",
    "TakeData",
    "TakeOptions",
    "draw_actor",
    "marker_rig",
    "synthesise_take",
    "take_rng",
    "take_schedule",
    "write_take",
]

#: The DATE of the demo's EAF files (the corpus' recording date), fixed so that the files are
#: byte-identical run after run.
EAF_DATE = "2016-11-16T00:00:00+01:00"


@dataclass(frozen=True)
class MarkerRig:
    """The avatar at the demo markers, what every take deforms.

    Attributes
    ----------
    b0 : (n_markers, 3) float64
        Neutral positions of the markers' vertices, cm.
    basis : (n_shapes, n_markers, 3) float64
        Shape deltas at those vertices, cm, in :data:`~lsfcorpus.demo.rig.SHAPE_NAMES` order.
    labels : tuple of str
        Marker labels.
    propensity : (n_markers,) float64
        Relative occlusion rate of each marker.
    """

    b0: np.ndarray
    basis: np.ndarray
    labels: tuple[str, ...]
    propensity: np.ndarray


def marker_rig(mmap: MarkerMap) -> MarkerRig:
    """The demo rig sampled at the vertices of ``mmap``."""
    neutral, _, deltas = build_demo_rig()
    verts = np.asarray(mmap.vertices)
    labels = tuple(mmap.markers)
    return MarkerRig(neutral[verts], np.stack([deltas[n][verts] for n in SHAPE_NAMES]),
                     labels, occlusion_propensity(labels))


@dataclass(frozen=True)
class DemoActor:
    """One actor: identity field, expression style and placement in the lab.

    Attributes
    ----------
    name : str
        ``actor01`` …
    record : Morphology
        The morphology written to the manifest (the plain avatar without morphology).
    morphology : Morphology or None
        The identity field applied to the markers; None keeps the avatar's shape (in mm).
    prototypes : dict of str to (n_shapes,) float64
        The actor's prototype of every emotion.
    pivot_mm : (3,) float64
        The neck pivot of the head motion in the actor's frame, mm.
    lab_rot : (3, 3) float64
    lab_t : (3,) float64
        Placement in the lab (see :func:`~lsfcorpus.demo.headpose.lab_placement`).
    """

    name: str
    record: Morphology
    morphology: Morphology | None
    prototypes: dict[str, np.ndarray]
    pivot_mm: np.ndarray
    lab_rot: np.ndarray
    lab_t: np.ndarray


def draw_actor(seed: int, name: str, rank: int, morphology: bool, style: bool) -> DemoActor:
    """Draw actor number ``rank`` (0-based): morphology, style and placement streams."""

    def rng(part: str) -> np.random.Generator:
        return seeded_rng(seed, "actor", name, part)

    # Golden-ratio spread of the actors' sizes, independent of how many there are.
    morph = draw_morphology(rng("morphology"), (0.5 + 0.6180339887 * rank) % 1.0)
    protos_all = (actor_prototypes(rng("style"), SHAPE_NAMES, EMOTIONS)
                  if style else prototype_matrix(SHAPE_NAMES, EMOTIONS))
    lab_rot, lab_t = lab_placement(rng("placement"))
    field = morph if morphology else None
    return DemoActor(name, morph if morphology else Morphology(), field,
                     {e: protos_all[EMOTIONS.index(e)] for e in EMOTIONS},
                     apply_morphology(NECK_PIVOT_CM, field), lab_rot, lab_t)


@dataclass(frozen=True)
class TakeOptions:
    """What is added on top of the expression: noise, gaps, head motion, idle activity."""

    noise_mm: float
    occlusion: bool
    occlusion_fraction: float
    head_motion: bool
    idle: bool


@dataclass(frozen=True)
class TakeData:
    """The arrays of one synthesised take.

    Attributes
    ----------
    time_s : (n_frames,) float64
    coeffs : (n_frames, n_shapes) float32
        True coefficients, the ones that made the markers.
    markers : (n_frames, n_markers, 3) float64
        Markers in the lab, mm, NaN where occluded.
    rot : (n_frames, 3, 3) float64
    trans : (n_frames, 3) float64
        Head pose, ``lab = rot · actor + trans`` (mm).
    label, phase : (n_frames,) object
        True label and phase of every frame.
    annotation : DataFrame
        The "human" annotation, segments ``start_s, end_s, label``.
    """

    time_s: np.ndarray
    coeffs: np.ndarray
    markers: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    label: np.ndarray
    phase: np.ndarray
    annotation: pd.DataFrame

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.time_s.size)


def take_rng(seed: int, actor: str, take: str, part: str) -> np.random.Generator:
    """The random stream of one ``part`` of a take (``schedule``, ``noise`` …)."""
    return seeded_rng(seed, "take", actor, take, part)


def take_schedule(seed: int, actor: str, take_type: str, emotion: str,
                  emotions: tuple[str, ...], reps: tuple[int, int],
                  duration_scale: float) -> Schedule:
    """The expression schedule of ``<take_type>_<emotion>`` (IE or SE) of ``actor``."""
    rng = take_rng(seed, actor, f"{take_type}_{emotion}", "schedule")
    if take_type == "IE":
        return ie_schedule(rng, emotion, reps, duration_scale)
    return se_schedule(rng, emotion, emotions, duration_scale)


def synthesise_take(seed: int, actor: DemoActor, take: str, sched: Schedule, rig: MarkerRig,
                    rate: float, options: TakeOptions) -> TakeData:
    """The arrays of one take: true coefficients, markers in the lab, head pose, labels."""

    def rng(part: str) -> np.random.Generator:
        return take_rng(seed, actor.name, take, part)

    n_frames = int(np.ceil(sched.duration_s * rate))
    time_s = np.arange(n_frames) / rate
    coeffs, env = take_coefficients(rng("coefficients"), sched, actor.prototypes, time_s, rate,
                                    options.idle)
    coeffs32 = coeffs.astype(np.float32)
    rot, trans = head_pose(rng("motion"), n_frames, rate, actor.pivot_mm, actor.lab_rot,
                           actor.lab_t, options.head_motion)
    lab = _lab_markers(coeffs32, rig, actor.morphology, rot, trans)
    if options.noise_mm > 0:
        lab += rng("noise").normal(0.0, options.noise_mm, size=lab.shape)
    if options.occlusion and options.occlusion_fraction > 0:
        gaps = occlusion_mask(rng("gaps"), n_frames, rig.propensity, rate,
                              options.occlusion_fraction)
        lab[gaps] = np.nan
    label, phase = frame_labels(sched, env)
    annotation = manual_annotation(rng("annotation"), label, rate)
    return TakeData(time_s, coeffs32, lab, rot, trans, label, phase, annotation)


def _lab_markers(coeffs32: np.ndarray, rig: MarkerRig, morph: Morphology | None,
                 rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Noiseless markers in the lab, mm: avatar ``B0 + X·B`` → actor's face → ``R q + T``."""
    # Markers come from the stored (float32) coefficients, so the truth is exact.
    x = coeffs32.astype(np.float64)
    n_frames = x.shape[0]
    basis = rig.basis
    avatar = rig.b0[None] + (x @ basis.reshape(basis.shape[0], -1)).reshape(n_frames, -1, 3)
    face = apply_morphology(avatar, morph)  # (f, m, 3) mm, actor frame
    return face @ rot.transpose(0, 2, 1) + trans[:, None, :]  # R q + T per frame


def write_take(actor_dir: Path, actor: str, take_type: str, emotion: str, data: TakeData,
               labels: tuple[str, ...], rate: float, progress: bool) -> DemoTake:
    """Write a take's C3D, EAF and truth Parquet under ``actor_dir`` and describe them."""
    take = f"{take_type}_{emotion}"
    stem = actor_dir / take
    c3d, eaf, truth = (Path(f"{stem}.c3d"), Path(f"{stem}.eaf"), Path(f"{stem}.truth.parquet"))
    write_c3d(c3d, Markers(data.markers, labels, rate))
    write_eaf(eaf, {"emotion": data.annotation}, vocabularies={"emotion": [NEUTRAL, *EMOTIONS]},
              date=EAF_DATE)
    meta = {"actor": actor, "take": take, "take_type": take_type, "emotion": emotion,
            "rate": rate, "shape_names": list(SHAPE_NAMES), "marker_units": "mm",
            "pose": "lab = R(q) @ actor + t, mm", "label_rule": "activation >= 0.5"}
    write_table(truth, _truth_table(data), meta)
    n_frames = data.n_frames
    if progress:
        print(f"demo: {actor} {take}: {n_frames} frames ({n_frames / rate:.1f} s)",
              file=sys.stderr)
    return DemoTake(actor, take, take_type, emotion, c3d, eaf, truth, n_frames,
                    n_frames / rate, tuple(str(v) for v in label_runs(data.label)[2]))


def _truth_table(data: TakeData) -> pd.DataFrame:
    """The ground truth of a take, one row per frame (columns: :mod:`lsfcorpus.demo.captures`)."""
    quat = head_quaternions(data.rot)
    trans = data.trans
    cols: dict[str, Any] = {"frame": np.arange(data.n_frames, dtype=np.int64),
                            "time_s": data.time_s}
    cols.update({f"bs_{n}": data.coeffs[:, i] for i, n in enumerate(SHAPE_NAMES)})
    cols.update({"label": pd.Series(data.label, dtype=object),
                 "phase": pd.Series(data.phase, dtype=object),
                 "head_qw": quat[:, 3], "head_qx": quat[:, 0], "head_qy": quat[:, 1],
                 "head_qz": quat[:, 2], "head_tx": trans[:, 0], "head_ty": trans[:, 1],
                 "head_tz": trans[:, 2]})
    return pd.DataFrame(cols)

