"""The study check: what a study holds, and whether the workflow can build it, before any job.

:func:`plan_study` decides from the file listing alone (cheap, and the same in every process
that parses the workflow): the takes, whether the study is annotated and why, the model sets.
:func:`check_study` then reads every take's header (labels, frame rate, frames; no samples),
its marker map and its manual annotation, and returns a :class:`StudyCheck` whose
:meth:`~StudyCheck.summary` lists actors, takes, take types, annotations, frame rates and the
marker labels the map covers. Problems of the study as a whole raise
:class:`~lsfcorpus.errors.InputError` at once; problems of single files are collected in
:attr:`StudyCheck.problems` (the workflow stops on them unless ``--keep-going``, when the jobs
of the other takes still run).

The requirements of annotation live in two named functions, :func:`require_training_takes`
(every emotion needs an annotated IE take) and :func:`require_scored_takes` (an annotated SE
take to score on), so that a study labelled with models trained elsewhere can relax them:
with ``models_from`` (:mod:`lsfcorpus.io.modelset`) nothing is trained, no annotated take is
needed, and the labels are scored only when an SE take is annotated.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lsfcorpus.errors import InputError
from lsfcorpus.io.captures import Take, discover_takes

__all__ = [
    "StudyCheck",
    "StudyPlan",
    "TakeCheck",
    "check_study",
    "held_out_sets",
    "marker_map_for",
    "model_sets",
    "plan_models_from",
    "plan_study",
    "require_one_rate",
    "require_scored_takes",
    "require_training_takes",
]

#: How the fix of every annotation requirement ends: the way out of annotating.
SYNTHESIS_ONLY = "or set annotate: {enabled: false} to build a synthesis-only corpus"


@dataclass(frozen=True)
class StudyPlan:
    """What the workflow builds for a study, decided from the file listing alone.

    Attributes
    ----------
    takes : tuple of Take
        Every take, sorted by actor then take (:func:`lsfcorpus.io.captures.discover_takes`).
    emotions : tuple of str
    annotate : bool
        Whether the frames are labelled (segment, train, annotate, evaluate, ELAN).
    reason : str
        One line saying why the study is annotated, or why annotation is skipped.
    model_sets : tuple of str
        ``pooled`` and the held-out sets that can be trained and scored (empty when not
        annotated): ``loao-<actor>`` with at most ``evaluation.actor_folds`` actors to score,
        ``fold<k>`` beyond (:func:`held_out_sets`).
    notes : tuple of str
        Model sets left out, and why.
    models_from : str or None
        The model set folder labelling the takes when the config's ``models_from`` names
        one (nothing is trained then); None otherwise.
    scored : bool
        Whether the labels are scored (evaluate): an annotated study, or one labelled with
        ``models_from`` that has an annotated SE take.
    held_out : dict of str to tuple of str
        The actors each held-out set never sees (and labels), by set name.
    """

    takes: tuple[Take, ...]
    emotions: tuple[str, ...]
    annotate: bool
    reason: str
    model_sets: tuple[str, ...]
    notes: tuple[str, ...] = ()
    models_from: str | None = None
    scored: bool = False
    held_out: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def actors(self) -> list[str]:
        """Actor names, sorted."""
        return sorted({t.actor for t in self.takes})


def marker_map_for(captures: str | Path, actor: str, default: str | Path) -> str:
    """An actor's own ``<captures>/<actor>/marker_map.csv`` if present, else ``default``."""
    own = Path(captures) / actor / "marker_map.csv"
    return str(own) if own.is_file() else str(default)


def require_training_takes(
    takes: Sequence[Take], emotions: Sequence[str], captures: str | Path
) -> None:
    """Every emotion needs at least one IE take with a manual annotation to train its models.

    Raises
    ------
    InputError
        Naming the first emotion without one, and the takes that would do.
    """
    have = {t.emotion for t in takes if t.take_type == "IE" and t.annotation is not None}
    for emotion in emotions:
        if emotion not in have:
            bare = [f"{t.actor}/{t.take}" for t in takes
                    if t.take_type == "IE" and t.emotion == emotion]
            found = (f"IE takes {bare} have no annotation beside them" if bare
                     else f"no actor has an IE_{emotion} take")
            raise InputError(
                captures,
                f"emotion {emotion!r}",
                f"no annotated IE take to train its class models ({found})",
                f"record IE_{emotion} and annotate it (IE_{emotion}.eaf or "
                f"IE_{emotion}.labels.csv beside it), remove {emotion!r} from emotions, "
                + SYNTHESIS_ONLY,
            )


def require_scored_takes(takes: Sequence[Take], captures: str | Path) -> None:
    """The annotators are scored on SE takes with a manual annotation: at least one is needed.

    Raises
    ------
    InputError
        When no SE take is annotated.
    """
    if not any(t.take_type == "SE" and t.annotation is not None for t in takes):
        se = [f"{t.actor}/{t.take}" for t in takes if t.take_type == "SE"]
        raise InputError(
            captures,
            "SE takes",
            f"no annotated SE take to score the annotators on (SE takes: {se[:6]}"
            f"{' ...' if len(se) > 6 else ''})",
            "annotate at least one SE_<emotion> take (<stem>.eaf or <stem>.labels.csv beside "
            "it), " + SYNTHESIS_ONLY,
        )


def held_out_sets(
    takes: Sequence[Take], emotions: Sequence[str], folds: int = 5
) -> tuple[dict[str, tuple[str, ...]], list[str]]:
    """The model sets that hold actors out, ``{name: held-out actors}``, and notes.

    Every actor with an annotated SE take (to score) is held out exactly once. With at most
    ``folds`` such actors each has its own set, ``loao-<actor>`` (leave-one-actor-out);
    with more, they are dealt in sorted order into ``folds`` sets ``fold1`` ... (k-fold over
    actors), so the number of sets trained stays ``folds + 1`` however many actors the
    corpus has. A set needs the actors it trains on to cover every emotion with IE takes;
    sets without, and actors without an annotated SE take, are left out with a note.

    Examples
    --------
    >>> from lsfcorpus.io.captures import Take
    >>> takes = [Take(a, f"{k}_joy", f"{a}/{k}_joy.c3d", k, "joy", f"{a}/{k}_joy.eaf")
    ...          for a in "abcdefg" for k in ("IE", "SE")]
    >>> sets, _ = held_out_sets(takes, ["joy"], folds=5)
    >>> sets["fold1"], sets["fold5"]
    (('a', 'f'), ('e',))
    """
    actors = sorted({t.actor for t in takes})
    notes: list[str] = []
    if len(actors) < 2:
        return {}, notes
    scored = [a for a in actors if any(t.actor == a and t.take_type == "SE"
                                       and t.annotation is not None for t in takes)]
    for a in actors:
        if a not in scored:
            notes.append(f"{a} is never held out: it has no annotated SE take to score the "
                         "held-out models on")
    if len(scored) <= folds:
        groups = {f"loao-{a}": (a,) for a in scored}
    else:
        groups = {f"fold{k + 1}": tuple(scored[k::folds]) for k in range(folds)}
    sets = {}
    for name, held in groups.items():
        others = {t.emotion for t in takes if t.take_type == "IE" and t.actor not in held}
        missing = [e for e in emotions if e not in others]
        if missing:
            notes.append(f"no held-out models without {', '.join(held)} ({name}): the other "
                         f"actors have no IE takes of {missing}")
        else:
            sets[name] = held
    return sets, notes


def model_sets(takes: Sequence[Take], emotions: Sequence[str], folds: int = 5
               ) -> tuple[list[str], list[str]]:
    """``pooled`` and every held-out set (:func:`held_out_sets`) that can be trained and
    scored, and notes."""
    sets, notes = held_out_sets(takes, emotions, folds)
    return ["pooled", *sets], notes


def plan_study(config: dict[str, Any], root: str | Path = ".") -> StudyPlan:
    """Discover the takes of a validated config and decide what the workflow builds.

    ``annotate.enabled``: ``false`` builds synthesis only; ``true`` annotates and requires
    what annotation needs (:func:`require_training_takes`, :func:`require_scored_takes`);
    ``auto`` annotates when at least one IE take has a manual annotation, and then requires
    the same. Relative paths are read from ``root`` (the study folder).

    With ``models_from`` (and annotation not switched off) the takes are labelled with those
    models: no annotated take is required, and the labels are scored when an SE take is
    annotated (:func:`plan_models_from`).

    Raises
    ------
    InputError
        No takes, clashing take names, or an annotated study missing what annotation needs.
    """
    captures = Path(root) / config["captures"]
    emotions = tuple(config["emotions"])
    takes = tuple(discover_takes(captures, emotions))
    enabled = (config.get("annotate") or {}).get("enabled", "auto")
    annotated_ie = [t for t in takes if t.take_type == "IE" and t.annotation is not None]
    if enabled is False:
        return StudyPlan(takes, emotions, False, "annotate.enabled is false", ())
    if config.get("models_from"):
        return plan_models_from(takes, emotions, config["models_from"], root)
    if enabled == "auto" and not annotated_ie:
        n_ann = sum(t.annotation is not None for t in takes)
        return StudyPlan(
            takes, emotions, False,
            "no IE take has a manual annotation (annotate.enabled: auto"
            + (f"; {n_ann} other takes are annotated" if n_ann else "") + ")",
            (),
        )
    require_training_takes(takes, emotions, captures)
    require_scored_takes(takes, captures)
    held, notes = held_out_sets(takes, emotions,
                                (config.get("evaluation") or {}).get("actor_folds", 5))
    n_se = sum(t.take_type == "SE" and t.annotation is not None for t in takes)
    counts = ", ".join(f"{e} {sum(t.emotion == e for t in annotated_ie)}" for e in emotions)
    reason = (f"annotate.enabled: {'auto' if enabled == 'auto' else 'true'}; annotated IE "
              f"takes per emotion: {counts}; {n_se} annotated SE takes to score")
    return StudyPlan(takes, emotions, True, reason, ("pooled", *held), tuple(notes),
                     scored=True, held_out=held)


def plan_models_from(
    takes: tuple[Take, ...], emotions: tuple[str, ...], value: str, root: str | Path = "."
) -> StudyPlan:
    """The plan of a study labelled with models trained elsewhere: one model set (``pooled``,
    the given models), scored only when an SE take has a manual annotation. An actor's
    normalisation comes from its own IE takes (segmented without labels); the notes name the
    actors without one."""
    from lsfcorpus.io.modelset import model_set_dir

    folder = model_set_dir(value, root) or Path(root) / value
    n_se = sum(t.take_type == "SE" and t.annotation is not None for t in takes)
    score = (f"{n_se} annotated SE takes to score" if n_se
             else "no annotated SE take: the labels are unscored")
    reason = f"labelled with the models of models_from {value} (nothing trained); {score}"
    bare = sorted({t.actor for t in takes} - {t.actor for t in takes if t.take_type == "IE"})
    notes = tuple(f"{a} has no IE take: its coefficients reach the models without the "
                  "actor normalisation (offset 0, scale 1); record IE takes (no annotation "
                  "needed) to normalise it" for a in bare)
    return StudyPlan(takes, emotions, True, reason, ("pooled",), notes,
                     models_from=str(folder), scored=n_se > 0)


@dataclass(frozen=True)
class TakeCheck:
    """What the check found for one take (``header`` None when its file could not be read)."""

    take: Take
    header: Any  # lsfcorpus.io.markers.MarkerHeader | None
    marker_map: str
    mapped: int = 0  # map markers found in the capture
    unmapped: tuple[str, ...] = ()  # capture labels the map does not name (ignored)
    segments: int | None = None  # manual annotation segments (None: no annotation)


@dataclass
class StudyCheck:
    """The result of :func:`check_study`: the plan, every take, and single-file problems."""

    plan: StudyPlan
    config_path: str | None
    tier: str
    takes: list[TakeCheck]
    maps: dict[str, tuple[int, int, int]]  # path -> (markers, face, head)
    problems: list[InputError] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> list[str]:
        """The check as lines of text: study, actors, one row per take, annotation, problems."""
        from collections import Counter

        takes = self.takes
        types = Counter(t.take.take_type for t in takes)
        rates = sorted({t.header.rate for t in takes if t.header is not None})
        n_ann = sum(t.take.annotation is not None for t in takes)
        lines = [
            f"study {self.config_path or '<config>'}: {_n(len(self.plan.actors), 'actor')}, "
            f"{_n(len(takes), 'take')} (IE {types['IE']}, SE {types['SE']}, "
            f"other {types['other']}), "
            f"{n_ann} annotated (tier {self.tier!r}), frame rates "
            f"{', '.join(f'{r:g} Hz' for r in rates) or '?'}; checked in {self.seconds:.2f} s"
        ]
        head = f"  {'take':<20} {'type':<5} {'emotion':<10} {'rate':>8} {'frames':>8} " \
               f"{'duration':>9}  {'annotation':<28} labels mapped"
        for actor in self.plan.actors:
            rows = [t for t in takes if t.take.actor == actor]
            mpath = rows[0].marker_map
            n, face, headm = self.maps.get(mpath, (0, 0, 0))
            lines.append(f"{actor}: {_n(len(rows), 'take')}; marker map {mpath} ({n} markers: "
                         f"{face} face, {headm} head)")
            lines.append(head)
            for t in rows:
                h = t.header
                ann = "-" if t.take.annotation is None else (
                    f"{t.take.annotation.name} ({t.segments} segments)"
                    if t.segments is not None else f"{t.take.annotation.name} (unreadable)")
                if h is None:
                    nums = f"{'?':>8} {'?':>8} {'?':>9}"
                    cover = "? (unreadable)"
                else:
                    nums = f"{h.rate:>5g} Hz {h.n_frames:>8,} {h.duration_s:>7.1f} s"
                    cover = f"{t.mapped} of {len(h.labels)}"
                    if t.unmapped:
                        cover += (f" (not in the map, ignored: {list(t.unmapped[:5])}"
                                  f"{' ...' if len(t.unmapped) > 5 else ''})")
                lines.append(f"  {t.take.take:<20} {t.take.take_type:<5} "
                             f"{t.take.emotion or '-':<10} {nums}  {ann:<28} {cover}")
        if self.plan.annotate:
            lines.append(f"annotation: on ({self.plan.reason}); model sets: "
                         f"{', '.join(self.plan.model_sets)}")
        else:
            lines.append(f"annotation: skipped: {self.plan.reason}; the corpus holds "
                         "coefficients, animation and quality, its label columns are empty")
        lines += [f"note: {n}" for n in self.plan.notes]
        lines += [f"error: {p}" for p in self.problems]
        return lines


def _n(count: int, noun: str) -> str:
    """'1 take', '2 takes'."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def require_one_rate(checks: Sequence[TakeCheck], captures: str | Path) -> None:
    """The HMMs count time in frames: the takes they train on and label share one frame rate.

    Raises
    ------
    InputError
        Listing the rates found and a take at each.
    """
    by_rate: dict[float, list[str]] = {}
    for t in checks:
        if t.header is not None:
            by_rate.setdefault(t.header.rate, []).append(f"{t.take.actor}/{t.take.take}")
    if len(by_rate) > 1:
        seen = "; ".join(f"{r:g} Hz: {names[:3]}{' ...' if len(names) > 3 else ''}"
                         for r, names in sorted(by_rate.items()))
        raise InputError(
            captures,
            "frame rate",
            f"takes at {len(by_rate)} frame rates ({seen}); the annotators' HMMs count time "
            "in frames, so the takes they are trained on and label must share one rate",
            "export every take at one frame rate, " + SYNTHESIS_ONLY,
        )


def check_study(
    config: dict[str, Any], config_path: str | Path | None = None, root: str | Path = "."
) -> StudyCheck:
    """Check a validated config's study before any job: paths, takes, headers, maps, labels.

    Reads only what is cheap: each marker file's header (labels, rate, frame count), each
    marker map, each manual annotation (checked against the config's labels and the take's
    length). A study of 36 takes checks in well under a second.

    Raises
    ------
    InputError
        A missing path (:func:`lsfcorpus.config.check_config_paths`), no takes, an annotated
        study that lacks what annotation needs, takes at several frame rates when
        annotating, or a ``models_from`` that names no usable model set
        (:func:`lsfcorpus.io.modelset.check_model_source`). Problems of single files
        (unreadable header, marker map naming markers a capture lacks, a bad annotation)
        are in :attr:`StudyCheck.problems` instead.
    """
    from lsfcorpus.config import check_config_paths
    from lsfcorpus.io.annotations import check_annotations, read_annotations
    from lsfcorpus.io.markermap import read_marker_map
    from lsfcorpus.io.markers import read_marker_header

    t0 = time.perf_counter()
    root = Path(root)
    check_config_paths(config, config_path, root)
    plan = plan_study(config, root)
    captures = root / config["captures"]
    tier = config["annotation_tier"]
    labels = [*config["emotions"], "neutral"]
    maps: dict[str, Any] = {}
    problems: list[InputError] = []
    checks: list[TakeCheck] = []
    for take in plan.takes:
        mpath = marker_map_for(captures, take.actor, root / config["marker_map"])
        if mpath not in maps:
            try:
                maps[mpath] = read_marker_map(mpath)
            except InputError as exc:
                maps[mpath] = None
                problems.append(exc)
        mm = maps[mpath]
        try:
            header = read_marker_header(take.path)
        except InputError as exc:
            problems.append(exc)
            checks.append(TakeCheck(take, None, mpath))
            continue
        have = set(header.labels)
        mapped, unmapped = 0, ()
        if mm is not None:
            missing = [m for m in mm.markers if m not in have]
            if missing:
                problems.append(InputError(
                    mpath, "marker",
                    f"markers {missing} are not in the capture {take.path} (it has "
                    f"{list(header.labels)[:40]})",
                    "rename them in the marker map to the capture's labels, or remove them; "
                    "an actor whose labels differ can have its own <actor>/marker_map.csv",
                ))
            named = set(mm.markers)
            mapped = sum(lab in named for lab in header.labels)
            unmapped = tuple(lab for lab in header.labels if lab not in named)
        segments = None
        if take.annotation is not None:
            try:
                seg = read_annotations(take.annotation, tier=tier, labels=labels)
                seg = check_annotations(seg, header.duration_s, take.annotation,
                                        rate=header.rate)
                segments = len(seg)
            except InputError as exc:
                problems.append(exc)
        checks.append(TakeCheck(take, header, mpath, mapped, unmapped, segments))
    if plan.annotate:
        require_one_rate(checks, captures)
    if plan.models_from is not None:
        from lsfcorpus.io.modelset import check_model_source, read_model_source

        source = read_model_source(config["models_from"], root, config_path)
        rates = [t.header.rate for t in checks if t.header is not None]
        check_model_source(source, config["emotions"], rates, config_path)
    summary_maps = {
        p: (len(m), len(m.face()), len(m.head())) for p, m in maps.items() if m is not None
    }
    return StudyCheck(plan, None if config_path is None else str(config_path), tier, checks,
                      summary_maps, problems, time.perf_counter() - t0)
