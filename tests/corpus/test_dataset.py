"""The frame and segment corpora: declared schema, metadata, determinism, round trip."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from corpus_helpers import SHAPES, make_take

from lsfcorpus.corpus.dataset import (
    SCHEMA_VERSION,
    corpus_metadata,
    frame_schema,
    read_corpus_meta,
    read_frames,
    write_corpus,
)


def test_write_read_contract_and_metadata(tmp_path):
    takes = [make_take("b", "IE_joy"), make_take("a", "SE_joy", seed=1)]
    meta = corpus_metadata(SHAPES, rig="rig", rates={"a/SE_joy": 100.0, "b/IE_joy": 100.0})
    counts = write_corpus(tmp_path / "frames", tmp_path / "segments.parquet", takes, SHAPES, meta)
    assert counts == {"a": 50, "b": 50}
    assert sorted(
        p.relative_to(tmp_path).as_posix() for p in (tmp_path / "frames").rglob("*.parquet")
    ) == ["frames/a.parquet", "frames/b.parquet"]
    df = read_frames(tmp_path / "frames")
    assert list(df.columns) == frame_schema(SHAPES).names
    file_schema = pq.read_schema(tmp_path / "frames/a.parquet")
    assert file_schema.remove_metadata().equals(frame_schema(SHAPES))
    assert df["bs_jawOpen"].dtype == np.float32
    assert df.loc[(df.actor == "b") & (df.frame == 3), "label_auto"].isna().all()
    md = read_corpus_meta(tmp_path / "frames")
    assert md["schema_version"] == SCHEMA_VERSION and md["shapes"] == SHAPES
    assert md["units"]["length"] == "mm"
    seg = pd.read_parquet(tmp_path / "segments.parquet")
    manual = seg[(seg.actor == "a") & (seg.source == "manual")]
    assert manual[["start_s", "end_s", "label"]].values.tolist() == [
        [0.0, 0.25, "neutral"],
        [0.25, 0.5, "joy"],
    ]
    auto = seg[(seg.actor == "a") & (seg.source == "auto")]
    assert auto.label.tolist() == ["neutral", "neutral", "joy"]  # frame 3 unlabelled splits it
    conf = np.linspace(0.5, 1, 50)
    assert np.isclose(auto.confidence_mean.iloc[2], conf[20:].mean())


def test_rebuild_is_byte_identical(tmp_path):
    meta = corpus_metadata(SHAPES, rig="rig", rates={})
    for out in ("one", "two"):
        write_corpus(
            tmp_path / out / "frames",
            tmp_path / out / "segments.parquet",
            [make_take("a", "IE_joy")],
            SHAPES,
            meta,
        )
    for rel in ("frames/a.parquet", "segments.parquet"):
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes()


def test_quality_flag_marks_every_frame_of_a_flagged_take(tmp_path):
    from dataclasses import replace

    takes = [
        make_take("a", "IE_joy"),
        replace(make_take("a", "SE_joy", seed=1), quality_flag="median_residual_mm"),
    ]
    meta = corpus_metadata(SHAPES, rig="rig", rates={}, quality_flags={"a/SE_joy": "m"})
    write_corpus(tmp_path / "frames", tmp_path / "segments.parquet", takes, SHAPES, meta)
    df = read_frames(tmp_path / "frames")
    flags = df.groupby("take")["quality_flag"].agg(lambda s: set(s.fillna("<null>")))
    assert flags.to_dict() == {"IE_joy": {"<null>"}, "SE_joy": {"median_residual_mm"}}
    assert read_corpus_meta(tmp_path / "frames")["quality_flags"] == {"a/SE_joy": "m"}


def _two_actor_corpus(root):
    takes = [make_take("b", "IE_joy"), make_take("a", "SE_joy", seed=1)]
    meta = corpus_metadata(SHAPES, rig="rig", rates={})
    write_corpus(root / "frames", root / "segments.parquet", takes, SHAPES, meta)
    return root


def test_labels_are_dictionary_encoded_and_actor_comes_first(tmp_path):
    import pyarrow as pa
    import pyarrow.dataset as ds

    root = _two_actor_corpus(tmp_path)
    frames = pd.read_parquet(root / "frames")  # pandas, no options
    assert list(frames.columns) == frame_schema(SHAPES).names
    assert frames.columns[0] == "actor" and sorted(frames.actor.unique()) == ["a", "b"]
    for col in ("actor", "take_type", "emotion", "label_auto", "label_discriminative",
                "label_manual"):
        assert isinstance(frames[col].dtype, pd.CategoricalDtype), col
    # one dictionary per column for the whole corpus: the per-actor files share it
    assert list(frames["label_manual"].cat.categories) == ["joy", "neutral"]
    assert frames["label_auto"].isna().sum() == 2  # frame 3 of each take
    table = ds.dataset(str(root / "frames"), format="parquet").to_table()  # pyarrow
    assert pa.types.is_dictionary(table.schema.field("label_auto").type)
    assert table.schema.names == frame_schema(SHAPES).names
    seg = pq.read_table(root / "segments.parquet")
    assert pa.types.is_dictionary(seg.schema.field("label").type)
    assert pa.types.is_dictionary(seg.schema.field("source").type)
    # the project's own reader gives plain strings (the stages compare them)
    assert read_frames(root / "frames")["label_auto"].dtype == object


def test_files_carry_the_corpus_version_and_commit(tmp_path, monkeypatch):
    from lsfcorpus.corpus import manifest

    a = _two_actor_corpus(tmp_path / "a")
    files = [*sorted((a / "frames").glob("*.parquet")), a / "segments.parquet"]
    kv = [pq.read_metadata(p).metadata for p in files]
    versions = {m[b"corpus_version"] for m in kv}
    assert len(versions) == 1 and len(versions.pop()) == 16
    assert {m[b"git_commit"] for m in kv} == {(manifest.git_commit() or "unknown").encode()}
    man = manifest.build_manifest(a, [], {})
    manifest.write_manifest(a, man)
    assert man["corpus_version"] == read_corpus_meta(a / "frames")["corpus_version"]
    assert manifest.verify(a, root=tmp_path) == []

    monkeypatch.setattr(manifest, "git_commit", lambda: None)  # not a git checkout
    b = _two_actor_corpus(tmp_path / "b")
    assert read_corpus_meta(b / "segments.parquet")["git_commit"] == "unknown"
    # the version names the content, not the build: another commit, the same version
    assert read_corpus_meta(b / "frames")["corpus_version"] == man["corpus_version"]
    c = tmp_path / "c"
    write_corpus(c / "frames", c / "segments.parquet", [make_take("a", "SE_joy", seed=2)],
                 SHAPES, corpus_metadata(SHAPES, rig="rig", rates={}))
    assert read_corpus_meta(c / "frames")["corpus_version"] != man["corpus_version"]


def test_polars_and_duckdb_read_it_without_options(tmp_path):
    root = _two_actor_corpus(tmp_path)
    n = len(pd.read_parquet(root / "frames"))
    try:
        import polars as pl
    except ImportError:
        pl = None
    try:
        import duckdb
    except ImportError:
        duckdb = None
    if pl is None and duckdb is None:
        pytest.skip("neither polars nor duckdb is installed")
    if pl is not None:
        df = pl.read_parquet(str(root / "frames" / "*.parquet"))
        assert df.columns[0] == "actor" and df.height == n
    if duckdb is not None:
        rel = duckdb.sql(f"select * from '{root / 'frames' / '*.parquet'}'")
        assert rel.columns[0] == "actor" and len(rel.fetchall()) == n


def test_verify_names_files_of_two_builds(tmp_path):
    import shutil

    from lsfcorpus.corpus import manifest

    a = _two_actor_corpus(tmp_path / "a")
    manifest.write_manifest(a, manifest.build_manifest(a, [], {}))
    other = tmp_path / "c"
    write_corpus(other / "frames", other / "segments.parquet", [make_take("a", "SE_joy", seed=2)],
                 SHAPES, corpus_metadata(SHAPES, rig="rig", rates={}))
    shutil.copy(other / "frames" / "a.parquet", a / "frames" / "a.parquet")
    problems = manifest.verify(a, root=tmp_path)
    assert "outputs: modified frames/a.parquet" in problems
    assert any(p.startswith("outputs: files of different corpus versions [") for p in problems)
    with pytest.raises(manifest.InputError, match="files of different corpus versions"):
        manifest.build_manifest(a, [], {})
