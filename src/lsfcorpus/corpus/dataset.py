"""The corpus as Parquet: one row per frame (one file per actor) and one row per segment.

Column contract of ``results/corpus/frames/`` (schema version :data:`SCHEMA_VERSION`):
``actor, take, take_type, emotion, frame, time_s, bs_<shape>... (float32), marker_rmse_mm,
valid, quality_flag, label_auto, label_confidence, label_discriminative,
confidence_discriminative, label_manual``, in that order, one file per actor
(``frames/<actor>.parquet``). Labels are the config's emotions plus ``neutral``; null
where unknown (no manual annotation, or a frame the solver flagged invalid).
``quality_flag`` is null for a take that passed the quality gates, else the names of the
gates it failed joined by ``;`` (kept only with ``quality_gates.on_fail: flag``).

The label columns (:data:`LABEL_COLUMNS`: ``actor``, ``take_type``, ``emotion``, the three
``label_*``; ``label`` and ``source`` of the segments) are dictionary-encoded (Arrow
``dictionary<int32, string>``, pandas ``category``); every file of one build shares one
dictionary per column (the sorted values of the whole corpus), so the per-actor files
concatenate as one categorical.

Every file's key-value metadata holds ``lsfcorpus`` (JSON: schema version, rig, shapes,
rates, units), ``corpus_version`` and ``git_commit`` (of the lsfcorpus source, ``unknown``
outside a git checkout). The corpus version is the manifest's
(:func:`lsfcorpus.corpus.manifest.content_version`) over the files as written **without**
those two keys, so it names the content and not the build: the same inputs give the same
version, and a file can carry the version of the corpus it belongs to.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from lsfcorpus.io.annotations import frames_to_segments
from lsfcorpus.io.atomic import atomic_path

SCHEMA_VERSION = "1.3"
META_KEY = b"lsfcorpus"
VERSION_KEY = b"corpus_version"
COMMIT_KEY = b"git_commit"
#: Dictionary-encoded columns of the frame and segment tables.
LABEL_COLUMNS = ("actor", "take_type", "emotion", "label_auto", "label_discriminative",
                 "label_manual", "label", "source")
_LABEL = pa.dictionary(pa.int32(), pa.string())
SEGMENT_SCHEMA = pa.schema(
    [
        ("actor", _LABEL),
        ("take", pa.string()),
        ("start_s", pa.float64()),
        ("end_s", pa.float64()),
        ("label", _LABEL),
        ("source", _LABEL),
        ("confidence_mean", pa.float64()),
    ]
)


def frame_schema(shapes: Sequence[str], with_actor: bool = True) -> pa.Schema:
    """The declared Arrow schema of the frame corpus for a rig's shape list (label columns
    dictionary-encoded)."""
    fields = [("actor", _LABEL)] if with_actor else []
    fields += [
        ("take", pa.string()),
        ("take_type", _LABEL),
        ("emotion", _LABEL),
        ("frame", pa.int64()),
        ("time_s", pa.float64()),
    ]
    fields += [(f"bs_{s}", pa.float32()) for s in shapes]
    fields += [
        ("marker_rmse_mm", pa.float64()),
        ("valid", pa.bool_()),
        ("quality_flag", pa.string()),
        ("label_auto", _LABEL),
        ("label_confidence", pa.float64()),
        ("label_discriminative", _LABEL),
        ("confidence_discriminative", pa.float64()),
        ("label_manual", _LABEL),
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


def _with_meta(schema: pa.Schema, meta: dict, provenance: dict[bytes, bytes] | None = None
               ) -> pa.Schema:
    md = {META_KEY: json.dumps(meta, sort_keys=True).encode()}
    return schema.with_metadata(md | (provenance or {}))


def _categorical(df: pd.DataFrame, vocab: dict[str, list[str]]) -> pd.DataFrame:
    """The label columns of ``df`` as categoricals over the corpus-wide vocabularies."""
    out = df.copy()
    for col, cats in vocab.items():
        if col in out.columns:
            out[col] = pd.Categorical(out[col].astype(object).where(out[col].notna(), None),
                                      categories=cats)
    return out


def _vocab(frames: Sequence[pd.DataFrame], columns: Iterable[str]) -> dict[str, list[str]]:
    """Sorted distinct non-null values per label column over all tables."""
    vocab = {}
    for col in columns:
        values: set[str] = set()
        for df in frames:
            if col in df.columns:
                values.update(str(v) for v in df[col].dropna().unique())
        vocab[col] = sorted(values)
    return vocab


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def write_corpus(
    frames_dir: str | Path,
    segments_path: str | Path,
    takes: Iterable[TakeFrames],
    shapes: Sequence[str],
    meta: dict,
    *,
    git_commit: str | None = None,
) -> dict[str, int]:
    """Write the frame dataset (one file per actor) and the segments table, atomically.

    Files are written deterministically (fixed names, sorted rows, no timestamps) so that two
    builds from the same inputs and source are byte-identical. Each file carries the corpus
    version and ``git_commit`` (default: the lsfcorpus source's, ``unknown`` outside git) in
    its key-value metadata (module docstring). Returns row counts per actor.
    """
    from lsfcorpus.corpus.manifest import content_version
    from lsfcorpus.corpus.manifest import git_commit as source_commit

    takes = sorted(takes, key=lambda t: (t.actor, t.take))
    frames_dir, segments_path = Path(frames_dir), Path(segments_path)
    schema = frame_schema(shapes)
    per_actor = {
        actor: pd.concat([take_frame_table(t, shapes) for t in takes if t.actor == actor],
                         ignore_index=True)
        for actor in sorted({t.actor for t in takes})
    }
    seg_tables = [take_segments(t) for t in takes]
    seg = (
        pd.concat(seg_tables, ignore_index=True)
        if seg_tables
        else pd.DataFrame({c: pd.Series(dtype=object) for c in SEGMENT_SCHEMA.names})
    )
    seg = seg.sort_values(["actor", "take", "source", "start_s"], kind="stable")
    vocab = _vocab([*per_actor.values(), seg], LABEL_COLUMNS)

    def tables(provenance: dict[bytes, bytes] | None) -> dict[Path, pa.Table]:
        out = {
            frames_dir / f"{actor}.parquet": pa.Table.from_pandas(
                _categorical(df, vocab), schema=_with_meta(schema, meta, provenance),
                preserve_index=False)
            for actor, df in per_actor.items()
        }
        out[segments_path] = pa.Table.from_pandas(
            _categorical(seg, vocab), schema=_with_meta(SEGMENT_SCHEMA, meta, provenance),
            preserve_index=False)
        return out

    root = Path(os.path.commonpath([frames_dir.resolve(), segments_path.resolve().parent]))
    version = content_version(
        {"path": p.resolve().relative_to(root).as_posix(),
         "sha256": hashlib.sha256(_parquet_bytes(t)).hexdigest()}
        for p, t in tables(None).items())
    commit = git_commit or source_commit() or "unknown"
    final = tables({VERSION_KEY: version.encode(), COMMIT_KEY: commit.encode()})
    with atomic_path(frames_dir, suffix="") as tmp:
        tmp.mkdir(parents=True)
        for path, table in final.items():
            if path.parent == frames_dir:
                pq.write_table(table, tmp / path.name, compression="zstd")
    with atomic_path(segments_path) as tmp:
        pq.write_table(final[segments_path], tmp, compression="zstd")
    return {actor: len(df) for actor, df in per_actor.items()}


def read_frames(frames_dir: str | Path, columns: list[str] | None = None) -> pd.DataFrame:
    """Read the frame corpus back as one DataFrame, labels as plain strings (``object``), for
    the stages that compare them; a corpus written as ``actor=<name>/`` folders reads too."""
    import pyarrow.dataset as ds

    path = str(frames_dir)
    dataset = ds.dataset(path, format="parquet")
    if "actor" not in dataset.schema.names:  # hive layout of schema 1.2
        dataset = ds.dataset(path, format="parquet", partitioning="hive")
    df = dataset.to_table(columns=columns).to_pandas()
    for col in df.columns:
        if isinstance(df[col].dtype, pd.CategoricalDtype) or col == "actor":
            df[col] = df[col].astype(object).where(df[col].notna(), None)
            if col == "actor":
                df[col] = df[col].astype(str)
    if "actor" in df.columns:
        df = df[["actor", *[c for c in df.columns if c != "actor"]]]
    sort = [c for c in ("actor", "take", "frame") if c in df.columns]
    return df.sort_values(sort, kind="stable").reset_index(drop=True) if sort else df


def corpus_frames(corpus: str | Path) -> int:
    """Frames in a corpus folder's frame tables (``frames/*.parquet``, from their footers)."""
    return int(sum(pq.ParquetFile(p).metadata.num_rows
                   for p in sorted((Path(corpus) / "frames").glob("*.parquet"))))


def read_corpus_meta(path: str | Path) -> dict:
    """The metadata of a corpus Parquet file (or of the first file of a dataset folder): the
    ``lsfcorpus`` blob plus ``corpus_version`` and ``git_commit`` when the file has them."""
    path = Path(path)
    if path.is_dir():
        path = sorted(path.rglob("*.parquet"))[0]
    md = pq.read_schema(path).metadata or {}
    out = json.loads(md.get(META_KEY, b"{}"))
    for key in (VERSION_KEY, COMMIT_KEY):
        if key in md:
            out[key.decode()] = md[key].decode()
    return out


def embedded_version(paths: Iterable[str | Path]) -> str | None:
    """The corpus version the Parquet files among ``paths`` carry; None when none carries
    one; ``ValueError`` when they disagree (files of two builds mixed)."""
    found = {}
    for p in paths:
        if str(p).endswith(".parquet"):
            try:
                md = pq.read_schema(p).metadata or {}
            except (pa.ArrowInvalid, OSError):  # a damaged file: its hash check reports it
                continue
            if VERSION_KEY in md:
                found[str(p)] = md[VERSION_KEY].decode()
    versions = sorted(set(found.values()))
    if len(versions) > 1:
        raise ValueError(f"files of different corpus versions {versions}")
    return versions[0] if versions else None
