"""The corpus stages as plain functions over tables: what ``lsfcorpus corpus`` and
``lsfcorpus elan`` do, callable from tests and notebooks without the CLI.

- :func:`build_corpus`: every take's solve and annotate tables (gate flags attached) into
  the frame dataset and the segments table;
- :func:`annotated_take_eaf`: one take's ELAN file from its annotate table, with the review
  confidence and threshold the annotate stage chose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lsfcorpus.corpus.dataset import TakeFrames, corpus_metadata, unlabelled, write_corpus
from lsfcorpus.corpus.elan import LABELS, write_take_eaf
from lsfcorpus.corpus.manifest import read_gates
from lsfcorpus.errors import InputError
from lsfcorpus.io.tables import read_table

__all__ = ["CorpusBuild", "annotated_take_eaf", "build_corpus", "gate_flags", "read_corpus_takes"]


def gate_flags(paths: Sequence[str | Path]) -> dict[tuple[str, str], str | None]:
    """``(actor, take) -> quality_flag`` (None when the take passed) from gate tables."""
    table = read_gates(paths)
    return {
        (a, t): (f or None)
        for a, t, f in table[["actor", "take", "quality_flag"]].itertuples(index=False)
    }


def read_corpus_takes(
    coefficients: Sequence[str | Path],
    annotations: Sequence[str | Path | None],
    specs: Sequence[str],
    gates: Sequence[str | Path] = (),
) -> tuple[list[TakeFrames], list[str], dict[str, float]]:
    """Every take's inputs to the corpus, the rig's shapes and each take's rate.

    Parameters
    ----------
    coefficients, annotations, specs : sequences, one entry per take
        Solve tables, annotate tables (None: the take is unlabelled) and
        ``actor:take:type:emotion`` specs.
    gates : sequence of paths
        Gate tables; when given, every take needs a row (its quality flag).

    Returns
    -------
    takes : list of TakeFrames
    shapes : list of str
    rates : dict
        ``"actor/take" -> rate`` (Hz).

    Raises
    ------
    InputError
        A take without a gate row, or takes solved with different rigs.
    """
    flags = gate_flags(gates)
    takes, shapes, rates = [], None, {}
    for coef, ann, spec in zip(coefficients, annotations, specs, strict=True):
        actor, take, take_type, emotion = spec.split(":")
        if gates and (actor, take) not in flags:
            raise InputError(
                gates[0],
                "take",
                f"no quality gate row for {actor}/{take}",
                "rerun 'gate' for the actor's current takes",
            )
        c, meta = read_table(coef)
        a = unlabelled(len(c)) if ann is None else read_table(ann)[0]
        shapes = shapes or meta["shapes"]
        if meta["shapes"] != shapes:
            raise InputError(
                coef,
                "shapes",
                "takes were solved with different rigs",
                "rebuild every take with one rig",
            )
        rates[f"{actor}/{take}"] = meta["rate"]
        takes.append(
            TakeFrames(
                actor, take, take_type, emotion or None, c, a, meta["rate"],
                quality_flag=flags.get((actor, take)),
            )
        )
    return takes, shapes, rates


@dataclass(frozen=True)
class CorpusBuild:
    """What :func:`build_corpus` wrote.

    Attributes
    ----------
    n_takes : int
    counts : dict of str to int
        Frame rows per actor.
    flagged : dict of str to str
        ``"actor/take" -> quality_flag`` of the takes the gates flagged, sorted.
    """

    n_takes: int
    counts: dict[str, int]
    flagged: dict[str, str]


def build_corpus(
    frames: str | Path,
    segments: str | Path,
    coefficients: Sequence[str | Path],
    annotations: Sequence[str | Path | None],
    specs: Sequence[str],
    *,
    rig: str,
    rig_units: str = "cm",
    rig_neutral: str = "neutral.obj",
    gates: Sequence[str | Path] = (),
    annotation_skipped: str | None = None,
) -> CorpusBuild:
    """Write the frame dataset (folder ``frames``) and the segments table (``segments``).

    The takes are read by :func:`read_corpus_takes`; the metadata records the rig, its
    units and neutral file, the rates, the flagged takes and, for a study nobody annotated,
    ``annotation_skipped`` (why).
    """
    takes, shapes, rates = read_corpus_takes(coefficients, annotations, specs, gates)
    flagged = {f"{t.actor}/{t.take}": t.quality_flag for t in takes if t.quality_flag}
    meta = corpus_metadata(
        shapes,
        rig=str(rig),
        rates=rates,
        rig_units=rig_units,
        rig_neutral=rig_neutral,
        quality_flags=dict(sorted(flagged.items())),
        **({"annotation_skipped": annotation_skipped} if annotation_skipped else {}),
    )
    counts = write_corpus(frames, segments, takes, shapes, meta)
    return CorpusBuild(len(takes), counts, flagged)


def annotated_take_eaf(
    path: str | Path,
    annotations: pd.DataFrame,
    meta: dict,
    *,
    phase: np.ndarray | None = None,
    labels: Sequence[str] = LABELS,
    source: str | Path | None = None,
    review_below: float = 0.6,
    **eaf_options,
) -> dict[str, pd.DataFrame]:
    """Write a take's ELAN file from its annotate table (``annotations``, metadata ``meta``).

    The automatic tiers take the pooled models' labels and confidences (``label_hmm``,
    ``confidence_hmm``); the manual tier the manual labels when the take has any. When the
    annotate stage chose a review threshold on held-out takes (``meta["review_below"]
    ["hmm"]``), the review tier marks its flagged frames by their review confidence at that
    threshold instead of ``review_below``. ``eaf_options`` go to
    :func:`~lsfcorpus.corpus.elan.write_take_eaf` (``manual_tier``, ``media``, ``preview``,
    ``participant`` …).

    Raises
    ------
    InputError
        Labels outside ``labels`` (named with ``source``, the annotate table).
    """
    df = annotations
    manual = df["label_manual"].to_numpy(object)
    review_conf = None
    if "review_confidence_hmm" in df and (meta.get("review_below") or {}).get("hmm") is not None:
        # the annotate stage's review confidence and the threshold chosen on held-out takes
        review_below = float(meta["review_below"]["hmm"])
        review_conf = (df["review_confidence_hmm"]  # the flagged (capped) frames only
                       .where(df["review_hmm"].astype(bool)).to_numpy(float))
    present = {str(x) for x in pd.unique(pd.Series([*df["label_hmm"], *manual]).dropna())}
    unknown = sorted(present - set(labels))
    if unknown:
        raise InputError(source, "labels",
                         f"labels {unknown} are not in --labels {list(labels)}",
                         "give every emotion of the study and neutral to --labels (the "
                         "workflow passes the config's emotions)")
    return write_take_eaf(
        path,
        meta["rate"],
        len(df),
        df["label_hmm"].to_numpy(object),
        df["confidence_hmm"].to_numpy(float),
        phase=phase,
        label_manual=manual if any(m is not None for m in manual) else None,
        review_below=review_below,
        labels=labels,
        review_confidence=review_conf,
        **eaf_options,
    )
