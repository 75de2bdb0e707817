"""The corpus as Parquet: one row per frame (partitioned by actor) and one row per segment.

Column contract of ``results/corpus/frames/`` (schema version :data:`SCHEMA_VERSION`):
``actor, take, take_type, emotion, frame, time_s, bs_<shape>... (float32), marker_rmse_mm,
valid, quality_flag, label_auto, label_confidence, label_discriminative,
confidence_discriminative, label_manual``. ``actor`` is the hive partition key
(``actor=<name>/part-0.parquet``). Labels are the config's emotions plus ``neutral``; null
where unknown (no manual annotation, or a frame the solver flagged invalid).
``quality_flag`` is null for a take that passed the quality gates, else the names of the
gates it failed joined by ``;`` (kept only with ``quality_gates.on_fail: flag``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from lsfcorpus.io.annotations import frames_to_segments
from lsfcorpus.io.atomic import atomic_path

SCHEMA_VERSION = "1.2"
META_KEY = b"lsfcorpus"
SEGMENT_SCHEMA = pa.schema(
    [
        ("actor", pa.string()),
        ("take", pa.string()),
        ("start_s", pa.float64()),
        ("end_s", pa.float64()),
        ("label", pa.string()),
        ("source", pa.string()),
        ("confidence_mean", pa.float64()),
    ]
)


def frame_schema(shapes: Sequence[str], with_actor: bool = True) -> pa.Schema:
    """The declared Arrow schema of the frame corpus for a rig's shape list."""
    fields = [("actor", pa.string())] if with_actor else []
    fields += [
        ("take", pa.string()),
        ("take_type", pa.string()),
        ("emotion", pa.string()),
        ("frame", pa.int64()),
        ("time_s", pa.float64()),
    ]
    fields += [(f"bs_{s}", pa.float32()) for s in shapes]
    fields += [
        ("marker_rmse_mm", pa.float64()),
        ("valid", pa.bool_()),
        ("quality_flag", pa.string()),
        ("label_auto", pa.string()),
        ("label_confidence", pa.float64()),
        ("label_discriminative", pa.string()),
        ("confidence_discriminative", pa.float64()),
        ("label_manual", pa.string()),
    ]
    return pa.schema(fields)


@dataclass(frozen=True)
class TakeFrames:
    """One take's inputs to the corpus: its coefficients and its annotation table."""

    actor: str
    take: str
    take_type: str
    emotion: str | None
    coefficients: pd.DataFrame  # frame, time_s, bs_*, marker_rmse_mm, valid
    annotations: (
        pd.DataFrame
    )  # label_hmm, confidence_hmm, label_disc, confidence_disc, label_manual
    rate: float
    quality_flag: str | None = None  # failed quality gates ("a;b"), None when it passed


def unlabelled(n_frames: int) -> pd.DataFrame:
    """The annotation table of a take nobody labelled (a synthesis-only study): every label
    and confidence null, ``n_frames`` rows."""
    none = np.full(n_frames, None, dtype=object)
    nan = np.full(n_frames, np.nan)
    return pd.DataFrame({"label_hmm": none, "confidence_hmm": nan, "label_disc": none,
                         "confidence_disc": nan, "label_manual": none})


def take_frame_table(t: TakeFrames, shapes: Sequence[str]) -> pd.DataFrame:
    """The corpus rows of one take, columns in contract order (``actor`` included)."""
    c, a = t.coefficients, t.annotations
    if len(c) != len(a):
        raise ValueError(f"{t.actor}/{t.take}: {len(c)} coefficient rows but {len(a)} label rows")
    n = len(c)
    out = {
        "actor": np.full(n, t.actor, dtype=object),
        "take": np.full(n, t.take, dtype=object),
        "take_type": np.full(n, t.take_type, dtype=object),
        "emotion": np.full(n, t.emotion, dtype=object),
        "frame": c["frame"].to_numpy(np.int64),
        "time_s": c["time_s"].to_numpy(np.float64),
    }
    for s in shapes:
        out[f"bs_{s}"] = c[f"bs_{s}"].to_numpy(np.float32)
    out["marker_rmse_mm"] = c["marker_rmse_mm"].to_numpy(np.float64)
    out["valid"] = c["valid"].to_numpy(bool)
    out["quality_flag"] = np.full(n, t.quality_flag or None, dtype=object)
    out["label_auto"] = a["label_hmm"].to_numpy(object)
    out["label_confidence"] = a["confidence_hmm"].to_numpy(np.float64)
    out["label_discriminative"] = a["label_disc"].to_numpy(object)
    out["confidence_discriminative"] = a["confidence_disc"].to_numpy(np.float64)
    out["label_manual"] = a["label_manual"].to_numpy(object)
    return pd.DataFrame(out)


def take_segments(t: TakeFrames) -> pd.DataFrame:
    """Automatic and manual segments of one take, with mean confidence for the automatic ones."""
    rows = []
    a = t.annotations
    for source, col, conf in (
        ("auto", "label_hmm", "confidence_hmm"),
        ("manual", "label_manual", None),
    ):
        labels = a[col].to_numpy(object)
        seg = frames_to_segments(labels, t.rate)
        if conf is not None and len(seg):
            c = a[conf].to_numpy(np.float64)
            start = np.rint(seg["start_s"].to_numpy() * t.rate).astype(int)
            stop = np.rint(seg["end_s"].to_numpy() * t.rate).astype(int)
            csum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(c))])
            seg["confidence_mean"] = (csum[stop] - csum[start]) / np.maximum(stop - start, 1)
        else:
            seg["confidence_mean"] = np.nan
        seg.insert(0, "take", t.take)
        seg.insert(0, "actor", t.actor)
        seg["source"] = source
        rows.append(seg)
    df = pd.concat(rows, ignore_index=True)
    return df[[f.name for f in SEGMENT_SCHEMA]]


def corpus_metadata(shapes: Sequence[str], rig: str, rates: dict[str, float], **extra) -> dict:
    """Metadata carried by every corpus file: schema version, rig, shapes, frame rates, units."""
    return {
        "schema_version": SCHEMA_VERSION,
        "rig": rig,
        "shapes": list(shapes),
        "frame_rate_hz": rates,
        "units": {"time": "s", "length": "mm", "coefficients": "blendshape weight"},
        **extra,
    }


def _with_meta(schema: pa.Schema, meta: dict) -> pa.Schema:
    return schema.with_metadata({META_KEY: json.dumps(meta, sort_keys=True).encode()})


def write_corpus(
    frames_dir: str | Path,
    segments_path: str | Path,
    takes: Iterable[TakeFrames],
    shapes: Sequence[str],
    meta: dict,
) -> dict[str, int]:
    """Write the frame dataset (one file per actor) and the segments table, atomically.

    Files are written deterministically (fixed names, sorted rows, no timestamps) so that two
    builds from the same inputs are byte-identical. Returns row counts per actor.
    """
    takes = sorted(takes, key=lambda t: (t.actor, t.take))
    schema = _with_meta(frame_schema(shapes, with_actor=False), meta)
    counts: dict[str, int] = {}
    seg_tables = []
    with atomic_path(frames_dir, suffix="") as tmp:
        tmp.mkdir(parents=True)
        for actor in sorted({t.actor for t in takes}):
            tables = [take_frame_table(t, shapes) for t in takes if t.actor == actor]
            df = pd.concat(tables, ignore_index=True).drop(columns="actor")
            table = pa.Table.from_pandas(df, schema=schema, preserve_index=False)
            part = tmp / f"actor={actor}"
            part.mkdir()
            pq.write_table(table, part / "part-0.parquet", compression="zstd")
            counts[actor] = len(df)
        seg_tables = [take_segments(t) for t in takes]
    seg = (
        pd.concat(seg_tables, ignore_index=True)
        if seg_tables
        else pd.DataFrame(columns=SEGMENT_SCHEMA.names)
    )
    seg = seg.sort_values(["actor", "take", "source", "start_s"], kind="stable")
    table = pa.Table.from_pandas(seg, schema=_with_meta(SEGMENT_SCHEMA, meta), preserve_index=False)
    with atomic_path(segments_path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return counts


def read_frames(frames_dir: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    """Read the frame corpus back as one DataFrame (``actor`` as a string column)."""
    import pyarrow.dataset as ds

    dataset = ds.dataset(str(frames_dir), format="parquet", partitioning="hive")
    df = dataset.to_table(columns=columns).to_pandas()
    if "actor" in df.columns:
        df["actor"] = df["actor"].astype(str)
        df = df[["actor", *[c for c in df.columns if c != "actor"]]]
    sort = [c for c in ("actor", "take", "frame") if c in df.columns]
    return df.sort_values(sort, kind="stable").reset_index(drop=True) if sort else df


def read_corpus_meta(path: str | Path) -> dict:
    """The metadata blob of a corpus Parquet file (or of the first file of a dataset folder)."""
    path = Path(path)
    if path.is_dir():
        path = sorted(path.rglob("*.parquet"))[0]
    md = pq.read_schema(path).metadata or {}
    return json.loads(md.get(META_KEY, b"{}"))
