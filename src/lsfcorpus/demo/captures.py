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

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lsfcorpus.demo.expressions import EMOTIONS, check_emotions
from lsfcorpus.demo.manifest import MANIFEST_NAME, DemoManifest, DemoTake, remove_stale_takes
from lsfcorpus.demo.markers import DEMO_MARKERS, demo_marker_map
from lsfcorpus.demo.morphology import Morphology, apply_morphology, draw_morphology
from lsfcorpus.demo.occlusion import occlusion_mask
from lsfcorpus.demo.rig import SHAPE_NAMES, write_demo_rig
from lsfcorpus.demo.schedules import (
    Schedule,
    envelopes,
    frame_labels,
    ie_schedule,
    manual_annotation,
    se_schedule,
    se_sequence,
)
from lsfcorpus.demo.writer import (
    EAF_DATE,
    MarkerRig,
    TakeOptions,
    draw_actor,
    marker_rig,
    synthesise_take,
    take_schedule,
    write_take,
)
from lsfcorpus.errors import InputError
from lsfcorpus.io.markermap import write_marker_map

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
    rate, seed = float(rate), int(seed)
    _check_options(n_actors, rate, reps, float(noise_mm), float(duration_scale),
                   float(occlusion_fraction))
    out = Path(out_dir)
    rig = _write_rig_and_marker_map(out)
    options = TakeOptions(float(noise_mm), bool(occlusion), float(occlusion_fraction),
                          bool(head_motion), bool(idle))
    actors = [draw_actor(seed, f"actor{k + 1:02d}", k, morphology, style)
              for k in range(n_actors)]
    takes: list[DemoTake] = []
    for actor in actors:
        for emotion in emotions:
            for take_type in ("IE", "SE"):
                sched = take_schedule(seed, actor.name, take_type, emotion, emotions, reps,
                                      duration_scale)
                data = synthesise_take(seed, actor, f"{take_type}_{emotion}", sched, rig, rate,
                                       options)
                takes.append(write_take(out / "captures" / actor.name, actor.name, take_type,
                                        emotion, data, rig.labels, rate, progress))
    remove_stale_takes(out, takes)
    manifest = DemoManifest(
        out, out / "rig", "cm", out / "marker_map.csv", out / "captures", out / MANIFEST_NAME,
        tuple(a.name for a in actors), emotions, SHAPE_NAMES, rate, seed, tuple(takes),
        {a.name: a.record for a in actors},
        _options_record(options, morphology, style, reps, duration_scale))
    manifest.write()
    return manifest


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



def _write_rig_and_marker_map(out: Path) -> MarkerRig:
    """Write the avatar and the marker map under ``out`` (created); the rig at the markers."""
    out.mkdir(parents=True, exist_ok=True)
    write_demo_rig(out / "rig")
    mmap = demo_marker_map()
    write_marker_map(out / "marker_map.csv", mmap)
    return marker_rig(mmap)


def _options_record(options: TakeOptions, morphology: bool, style: bool,
                    reps: tuple[int, int], duration_scale: float) -> dict[str, Any]:
    """The generation options as the manifest records them."""
    return {"noise_mm": options.noise_mm, "occlusion": options.occlusion,
            "occlusion_fraction": options.occlusion_fraction,
            "head_motion": options.head_motion, "morphology": bool(morphology),
            "style": bool(style), "idle": options.idle, "reps": list(reps),
            "duration_scale": float(duration_scale), "up_axis": "Z", "marker_units": "mm"}
