"""Model sets trained in one study and used to label another (config ``models_from``).

A model set is a folder ``results/models/<set>/`` holding the files the annotate stage reads
(:data:`MODEL_FILES`) and, since models carry their provenance, ``model_set.json``
(:data:`INFO`: the emotions, training takes, frame rate and package version of the study that
trained them; written by ``lsfcorpus model-set``). :func:`model_set_dir` finds the set a
``models_from`` value names, :func:`read_model_source` reads what labelling with it needs
(emotions, feature definition, frame rate) from the files' metadata alone, and
:func:`check_model_source` says in one line why a study cannot use it.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lsfcorpus.errors import InputError

__all__ = [
    "INFO",
    "MODEL_FILES",
    "ModelSource",
    "check_model_source",
    "model_set_dir",
    "npz_meta",
    "read_model_source",
]

#: The files of a model set the annotate stage reads.
MODEL_FILES = ("composite.npz", "discriminative.npz", "calibration.json")
#: The model set's provenance, written beside its models.
INFO = "model_set.json"
#: Keys of the stored feature definition the actor normalisation of a new study must share.
NORMALISATION_KEYS = ("normalise", "range_quantile", "range_floor")

_FIX = ("set models_from to a model set folder (<other study>/results/models/pooled), the "
        "corpus folder of a built study (<other study>/results/corpus), or remove it to train "
        "on this study's own annotated IE takes")


def model_set_dir(value: str | Path, root: str | Path = ".") -> Path | None:
    """The model set a ``models_from`` value names: the folder itself, a corpus folder (its
    study's ``models/pooled`` beside it) or a study folder (``results/models/pooled``)."""
    p = Path(root) / value
    for cand in (p, p.parent / "models" / "pooled", p / "results" / "models" / "pooled"):
        if (cand / "composite.npz").is_file():
            return cand
    return None


def npz_meta(path: Path) -> dict[str, Any]:
    """The ``__meta__`` document of a model file (its arrays are not read)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["__meta__"]))


@dataclass(frozen=True)
class ModelSource:
    """A model set to label with, as its files describe it.

    Attributes
    ----------
    folder : Path
        The model set folder.
    emotions : tuple of str
        Emotions its composite labels (besides ``neutral``).
    definition : dict
        Its stored feature definition (``normalise``, ``range_quantile``, ``range_floor``,
        ``smooth_s``): a new study's actor normalisations are fitted with the same one.
    rate_hz : float or None
        Frame rate of its training takes (None for a set written without ``model_set.json``).
    info : dict
        ``model_set.json`` ({} when absent).
    """

    folder: Path
    emotions: tuple[str, ...]
    definition: dict[str, Any]
    rate_hz: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def normalisation_args(self) -> str:
        """The definition as ``lsfcorpus actor-norm`` options."""
        d = self.definition
        return (f"--normalise {d['normalise']} --range-quantile {d['range_quantile']} "
                f"--range-floor {d['range_floor']}")


def read_model_source(
    value: str | Path, root: str | Path = ".", config_path: str | Path | None = None
) -> ModelSource:
    """Read the model set a ``models_from`` value names (metadata only, no arrays).

    Raises
    ------
    InputError
        (``config_path``, ``models_from``) when the path does not exist, holds no model set,
        lacks one of :data:`MODEL_FILES`, or a file is not an lsfcorpus model.
    """
    where = Path(root) / value
    if not where.exists():
        raise InputError(config_path, "models_from", f"{value} does not exist", _FIX)
    folder = model_set_dir(value, root)
    if folder is None:
        raise InputError(config_path, "models_from",
                         f"{value} holds no model set (no composite.npz in it, in "
                         "../models/pooled or in results/models/pooled)", _FIX)
    missing = [f for f in MODEL_FILES if not (folder / f).is_file()]
    if missing:
        raise InputError(config_path, "models_from",
                         f"the model set {folder} lacks {missing}",
                         "finish the other study's build (its calibrate stage writes "
                         "calibration.json), or " + _FIX)
    try:
        meta = npz_meta(folder / "composite.npz")
        info = json.loads((folder / INFO).read_text()) if (folder / INFO).is_file() else {}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise InputError(config_path, "models_from",
                         f"{folder}: not a readable lsfcorpus model set ({exc})", _FIX) from None
    if meta.get("kind") != "composite" or not meta.get("classes"):
        raise InputError(config_path, "models_from",
                         f"{folder / 'composite.npz'} is not a composite model "
                         f"(kind {meta.get('kind')!r})", _FIX)
    classes = list(meta["classes"])
    emotions = tuple(c for c in classes if c != "neutral" and not c.startswith("neutral_"))
    scaler = meta.get("scaler") or {}
    definition = {"normalise": scaler.get("normalise", "none"),
                  "range_quantile": scaler.get("range_quantile", 95.0),
                  "range_floor": scaler.get("range_floor", 0.05),
                  "smooth_s": scaler.get("smooth_s", 0.0)}
    rate = info.get("rate_hz")
    return ModelSource(folder, emotions, definition, None if rate is None else float(rate),
                       info)


def check_model_source(
    source: ModelSource,
    emotions: Sequence[str],
    rates: Sequence[float] = (),
    config_path: str | Path | None = None,
) -> None:
    """A study can be labelled with ``source`` when its emotions are the models' and its
    takes are at the models' frame rate (the HMMs count time in frames).

    Raises
    ------
    InputError
        (``config_path``, ``models_from``/``emotions``) naming what differs.
    """
    if sorted(emotions) != sorted(source.emotions):
        raise InputError(config_path, "emotions",
                         f"the models of models_from ({source.folder}) label "
                         f"{list(source.emotions)}, this config names {list(emotions)}",
                         f"set emotions: [{', '.join(source.emotions)}], or use models "
                         "trained on this study's emotions")
    other = sorted({r for r in rates if source.rate_hz is not None and r != source.rate_hz})
    if other:
        raise InputError(config_path, "models_from",
                         f"the models were trained on takes at {source.rate_hz:g} Hz and this "
                         f"study has takes at {', '.join(f'{r:g}' for r in other)} Hz; the "
                         "annotators' HMMs count time in frames",
                         f"export the takes at {source.rate_hz:g} Hz, or use models trained "
                         "at this study's rate")
