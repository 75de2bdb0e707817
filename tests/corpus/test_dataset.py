"""The frame and segment corpora: declared schema, metadata, determinism, round trip."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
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
    ) == ["frames/actor=a/part-0.parquet", "frames/actor=b/part-0.parquet"]
    df = read_frames(tmp_path / "frames")
    assert list(df.columns) == frame_schema(SHAPES).names
    file_schema = pq.read_schema(tmp_path / "frames/actor=a/part-0.parquet")
    assert file_schema.remove_metadata().equals(frame_schema(SHAPES, with_actor=False))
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
    for rel in ("frames/actor=a/part-0.parquet", "segments.parquet"):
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
