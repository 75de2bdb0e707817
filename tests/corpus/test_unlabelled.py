"""A synthesis-only corpus: 'lsfcorpus corpus --annotation-skipped' writes every column with
null labels and records why; the report says so instead of showing empty annotation sections."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.cli import main
from lsfcorpus.corpus.dataset import frame_schema, read_corpus_meta
from lsfcorpus.io.tables import write_table
from lsfcorpus.report.html import write_report

SHAPES = ["jawOpen", "mouthSmile_L"]
WHY = "no IE take has a manual annotation (annotate.enabled: auto)"


def _solve_table(path, n=40, rate=100.0):
    rng = np.random.default_rng(0)
    cols = {"frame": np.arange(n), "time_s": np.arange(n) / rate}
    for s in SHAPES:
        cols[f"bs_{s}"] = rng.uniform(0, 1, n).astype(np.float32)
    cols["marker_rmse_mm"] = np.full(n, 1.0)
    cols["valid"] = np.ones(n, dtype=bool)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_table(path, pd.DataFrame(cols), {"stage": "solve", "rate": rate, "shapes": SHAPES})
    return str(path)


@pytest.fixture
def results(tmp_path):
    return tmp_path / "results"


def _corpus(results, *extra):
    tables = [_solve_table(results / "solve/alice/singing_01.parquet"),
              _solve_table(results / "solve/alice/IE_joy.parquet", n=30)]
    return main(["corpus", "--coefficients", *tables,
                 "--specs", "alice:singing_01:other:", "alice:IE_joy:IE:joy",
                 "--rig", "rig", "--frames", str(results / "corpus/frames"),
                 "--segments", str(results / "corpus/segments.parquet"), *extra])


def test_synthesis_only_corpus_has_every_column_and_null_labels(results, capsys):
    assert _corpus(results, "--annotation-skipped", WHY) == 0
    assert f"not labelled: annotation skipped: {WHY}" in capsys.readouterr().err
    frames = pd.read_parquet(results / "corpus/frames")
    assert list(frames.columns) == frame_schema(SHAPES).names
    assert len(frames) == 70
    for col in ("label_auto", "label_confidence", "label_discriminative",
                "confidence_discriminative", "label_manual"):
        assert frames[col].isna().all(), col
    assert read_corpus_meta(results / "corpus/frames")["annotation_skipped"] == WHY
    assert len(pd.read_parquet(results / "corpus/segments.parquet")) == 0

    out = results.parent / "report.html"
    write_report(results, results.parent / "metrics.json", out)
    html = out.read_text()
    assert f"<b>Synthesis only</b>: annotation was skipped: {WHY}" in html
    assert html.count("Not annotated: annotation was skipped") == 3  # the annotation sections


def test_corpus_wants_annotations_or_a_reason(results, capsys):
    assert _corpus(results) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lsfcorpus corpus: error: ")
    assert "--annotations/--annotation-skipped" in err[0]
