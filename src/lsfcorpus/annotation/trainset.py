"""The training set of a model set: its IE takes as the class models, the discriminative
annotator and the model choice see them, and the stage functions that train on them.

A notebook that holds a model set's IE takes as arrays (coefficients, segmentation phases,
emotion, frame rate) trains exactly what the workflow trains by calling these functions: the
``train``, ``train-discriminative``, ``model-choice`` and ``composite`` commands only read the
files, call one of them and write the result.

Every take's coefficients go through the model set's feature definition once
(:func:`training_takes`: :meth:`FeatureScaler.prepare
<lsfcorpus.annotation.features.FeatureScaler.prepare>`, the actor's normalisation and the
temporal smoothing); each model then applies the scaler's selection and standardisation
(:meth:`~lsfcorpus.annotation.features.FeatureScaler.transform`), so the features a class
model is trained on are :meth:`~lsfcorpus.annotation.features.FeatureScaler.features` of the
raw coefficients: the features it sees when it annotates.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lsfcorpus.annotation.features import ActorNorm, FeatureScaler, runs, valid_frames
from lsfcorpus.errors import InputError

if TYPE_CHECKING:
    from lsfcorpus.annotation.durations import DurationModel
    from lsfcorpus.annotation.modelchoice import CVTake
    from lsfcorpus.annotation.train import TrainResult


@dataclass
class TrainingTake:
    """One IE take of a model set's training data.

    Attributes
    ----------
    X : (n_frames, n_shapes) float
        Coefficients prepared by the model set's feature definition (normalised, smoothed;
        not yet selected or standardised); NaN rows are invalid frames.
    phase : (n_frames,) object
        The take's IE segmentation: ``"neutral"``, ``"transition"``, ``"peak"`` or None.
    emotion : str
    name : str
        Where it came from (its segmentation file), for messages.
    rate : float
        Frame rate (Hz).
    manual : (n_frames,) object, optional
        Manual labels of the take, when its segmentation recorded them.
    """

    X: np.ndarray
    phase: np.ndarray
    emotion: str
    name: str = ""
    rate: float = float("nan")
    manual: np.ndarray | None = None


def training_takes(
    raw: Sequence[np.ndarray],
    rates: Sequence[float],
    phases: Sequence[np.ndarray],
    emotions: Sequence[str],
    scaler: FeatureScaler,
    norms: Sequence[ActorNorm | None],
    *,
    names: Sequence[str] | None = None,
    manuals: Sequence[np.ndarray | None] | None = None,
) -> list[TrainingTake]:
    """The model set's IE takes with the scaler's feature definition applied (one per take).

    Raises
    ------
    InputError
        A segmentation whose length is not its take's (naming the segmentation).
    """
    names = list(names) if names is not None else [""] * len(raw)
    manuals = list(manuals) if manuals is not None else [None] * len(raw)
    takes = []
    for X, rate, ph, emotion, norm, name, manual in zip(
            raw, rates, phases, emotions, norms, names, manuals, strict=True):
        X = scaler.prepare(X, rate, norm)
        if len(ph) != len(X):
            raise InputError(name or None, "frames", f"{len(ph)} rows for {len(X)} coefficient "
                             "frames", "rerun 'segment' on the current coefficients")
        takes.append(TrainingTake(X, np.asarray(ph, dtype=object), str(emotion), name,
                                  float(rate), manual))
    return takes


@dataclass
class ClassRuns:
    """The training sequences of one class model and the takes they came from."""

    sequences: list[np.ndarray]
    used: list[str]
    empty: list[str]
    phase: str
    emotion: str

    @property
    def missing(self) -> str:
        """What an empty take lacks, for messages."""
        return ("no expressive peak was found" if self.phase == "peak"
                else "no neutral phase was found")


def class_runs(
    takes: Sequence[TrainingTake], cls: str, scaler: FeatureScaler, frame_step: int = 1
) -> ClassRuns:
    """Model features of the valid runs that train ``cls``: the peak runs of the IE takes of
    its emotion for ``emotion``, their neutral runs for ``neutral_<emotion>``, every
    ``frame_step``-th frame.

    Raises
    ------
    InputError
        No IE take of the class's emotion, or none with a valid frame of its phase.
    """
    emotion = cls.removeprefix("neutral_")
    phase = "neutral" if cls.startswith("neutral_") else "peak"
    out = ClassRuns([], [], [], phase, emotion)
    for t in takes:
        if t.emotion != emotion:
            continue
        Z = scaler.transform(t.X)
        spans = runs((t.phase == phase) & valid_frames(t.X))
        (out.used if spans else out.empty).append(t.name)
        out.sequences += [Z[a:b][::frame_step] for a, b in spans]
    if not out.sequences and not out.empty:
        raise InputError(
            None,
            "--segments",
            f"no IE take of '{emotion}' among the training takes, nothing trains '{cls}'",
            f"record an IE_{emotion} take for at least one actor of this model set",
        )
    if not out.sequences:
        raise InputError(
            ", ".join(out.empty),
            "phase",
            f"{out.missing} in any IE take of '{emotion}': no valid '{phase}' frames train "
            f"'{cls}'",
            f"check these IE_{emotion} takes (capture, solve, segmentation) or record one "
            "with clear expressions",
        )
    return out


def train_class(
    class_runs_: ClassRuns,
    cls: str,
    *,
    n_states: int,
    n_mix: int,
    seed: int,
    n_seeds: int,
    n_iter: int,
    covar_floor: float,
    covariance: str,
) -> TrainResult:
    """One class model from its runs (:func:`class_runs`): seeds ``seed`` to
    ``seed + n_seeds - 1``, the best likelihood kept (:func:`~lsfcorpus.annotation.train.
    train_class_model`)."""
    from lsfcorpus.annotation.train import train_class_model

    return train_class_model(
        class_runs_.sequences,
        n_states=n_states,
        n_mix=n_mix,
        seeds=tuple(range(seed, seed + n_seeds)),
        n_iter=n_iter,
        class_name=cls,
        covar_floor=covar_floor,
        covariance_type=covariance,
    )


def discriminative_labels(
    takes: Sequence[TrainingTake],
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per take the coefficients and the discriminative annotator's training labels: the
    emotion on peak frames, ``"neutral"`` on neutral frames, None elsewhere (transition and
    invalid frames train nothing)."""
    Xs, ys = [], []
    for t in takes:
        Xs.append(t.X)
        y = np.full(len(t.X), None, dtype=object)
        y[t.phase == "neutral"] = "neutral"
        y[t.phase == "peak"] = t.emotion
        ys.append(y)
    return Xs, ys


def cv_takes(takes: Sequence[TrainingTake], scaler: FeatureScaler) -> list[CVTake]:
    """The takes as the model choice's cross-validation sees them (features scaled)."""
    from lsfcorpus.annotation.modelchoice import CVTake

    return [CVTake(scaler.transform(t.X), t.phase, t.emotion, t.rate, t.manual, t.name)
            for t in takes]


def segmentation_durations(
    phases: Sequence[np.ndarray], emotions: Sequence[str], rate: float, frame_step: int,
    min_fraction: float,
) -> DurationModel:
    """Label durations learned from IE segmentations (the duration decoding of both
    annotators), at the decoded rate ``rate / frame_step``."""
    from lsfcorpus.annotation.durations import learn_durations, phase_runs_s

    return learn_durations(phase_runs_s(phases, emotions, rate), rate / frame_step,
                           min_fraction=min_fraction)


def choose_class_size(
    takes: Sequence[TrainingTake],
    scaler: FeatureScaler,
    grid: Sequence[tuple[int, int, str]],
    settings: Any,
    *,
    fixed: tuple[int, int, str],
    threads: int = 1,
    warn: Callable[[str], None] | None = None,
) -> Any:
    """The class models' size by cross-validation (:func:`~lsfcorpus.annotation.modelchoice.
    choose_model`), or the ``fixed`` (states, components, covariance) when no candidate can
    be trained on every fold (``warn`` says so)."""
    from lsfcorpus.annotation.modelchoice import ModelChoice, choose_model

    cv = cv_takes(takes, scaler)
    try:
        return choose_model(cv, grid, settings, threads=threads)
    except ValueError as exc:  # a fold too short for every candidate: the fixed size
        n_states, n_mix, covariance = fixed
        if warn is not None:
            warn(f"warning: {exc}; the fixed size is trained instead "
                 f"({n_states} states x {n_mix} components, {covariance})")
        return ModelChoice(mode="fixed", n_states=n_states, n_mix=n_mix,
                           covariance=covariance, criterion="fixed",
                           settings={"cv_failed": str(exc)})
