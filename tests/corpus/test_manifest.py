"""Manifest, content version, verify and diff."""

from __future__ import annotations

import json

import pandas as pd
from corpus_helpers import SHAPES, make_take

from lsfcorpus.cli import main
from lsfcorpus.corpus.dataset import corpus_metadata, write_corpus
from lsfcorpus.corpus.manifest import build_manifest, diff, verify, write_manifest


def _corpus(root, takes):
    write_corpus(
        root / "frames",
        root / "segments.parquet",
        takes,
        SHAPES,
        corpus_metadata(SHAPES, rig="rig", rates={}),
    )
    inp = root.parent / "input.c3d"
    inp.write_bytes(b"capture")
    man = build_manifest(root, [inp], {"seed": 1}, root=root.parent)
    write_manifest(root, man)
    return man


def test_same_content_same_version_and_verify(tmp_path, capsys):
    a = _corpus(tmp_path / "a" / "corpus", [make_take("x", "IE_joy")])
    b = _corpus(tmp_path / "b" / "corpus", [make_take("x", "IE_joy")])
    assert a["corpus_version"] == b["corpus_version"]
    assert {e["path"] for e in a["outputs"]} == {
        "frames/x.parquet",
        "segments.parquet",
    }
    assert a["config"] == {"seed": 1} and a["lsfcorpus_version"]
    assert verify(tmp_path / "a" / "corpus", root=tmp_path / "a") == []
    c = _corpus(tmp_path / "c" / "corpus", [make_take("x", "IE_joy", seed=5)])
    assert c["corpus_version"] != a["corpus_version"]


def test_verify_catches_a_modified_file(tmp_path):
    corpus = tmp_path / "corpus"
    _corpus(corpus, [make_take("x", "IE_joy")])
    seg = corpus / "segments.parquet"
    df = pd.read_parquet(seg)
    df["label"] = df["label"].astype(object)  # a category: plain strings to add one
    df.loc[0, "label"] = "anger"
    df.to_parquet(seg)
    problems = verify(corpus, root=tmp_path)
    assert problems and "modified segments.parquet" in problems[0]
    (tmp_path / "input.c3d").write_bytes(b"changed")
    (corpus / "stray.txt").write_text("?")
    problems = verify(corpus, root=tmp_path)
    assert any("inputs: modified" in p for p in problems)
    assert any("not in manifest stray.txt" in p for p in problems)


def test_verify_cli_exit_codes(tmp_path, capsys):
    corpus = tmp_path / "corpus"
    _corpus(corpus, [make_take("x", "IE_joy")])
    assert main(["verify", str(corpus), "--root", str(tmp_path)]) == 0
    (corpus / "segments.parquet").write_bytes(b"junk")
    try:
        main(["verify", str(corpus), "--root", str(tmp_path)])
    except SystemExit as exc:
        assert exc.code == 1
    else:
        raise AssertionError("verify should exit 1 on drift")
    assert "modified segments.parquet" in capsys.readouterr().err


def test_diff_reports_takes_and_changed_labels(tmp_path, capsys):
    t1 = make_take("x", "IE_joy")
    _corpus(tmp_path / "a" / "corpus", [t1])
    t2 = make_take("x", "IE_joy")
    t2.annotations.loc[:9, "label_hmm"] = "anger"
    _corpus(tmp_path / "b" / "corpus", [t2, make_take("y", "SE_joy")])
    d = diff(tmp_path / "a" / "corpus", tmp_path / "b" / "corpus")
    assert d["takes_added"] == ["y/SE_joy"] and d["takes_removed"] == []
    assert d["frames_changed_per_take"]["label_auto"] == {"x/IE_joy": 10}
    assert d["frames_changed"]["label_manual"] == 0
    assert (
        main(["diff", str(tmp_path / "a" / "corpus"), str(tmp_path / "b" / "corpus"), "--json"])
        == 0
    )
    assert json.loads(capsys.readouterr().out)["takes_added"] == ["y/SE_joy"]


def test_manifest_records_the_quality_gates(tmp_path, capsys):
    """The gate tables of 'lsfcorpus gate' enter MANIFEST.json: numbers and flag per take."""
    root = tmp_path / "corpus"
    _corpus(root, [make_take("a", "IE_joy")])
    gates = tmp_path / "a.csv"
    pd.DataFrame(
        {
            "actor": ["a", "a"],
            "take": ["IE_joy", "SE_joy"],
            "median_residual_mm": [1.1, 88.0],
            "p95_residual_mm": [2.0, 120.0],
            "invalid_fraction": [0.0, 0.1],
            "neutral_coef_sum": [0.2, float("nan")],
            "quality_flag": ["", "median_residual_mm;p95_residual_mm"],
        }
    ).to_csv(gates, index=False)
    code = main(["manifest", "--corpus", str(root), "--gates", str(gates),
                 "--out", str(root / "MANIFEST.json")])
    assert code == 0, capsys.readouterr().err
    q = json.loads((root / "MANIFEST.json").read_text())["quality"]
    assert q["flagged"] == ["a/SE_joy"]
    assert q["takes"]["a/IE_joy"] == {"median_residual_mm": 1.1, "p95_residual_mm": 2.0,
                                       "invalid_fraction": 0.0, "neutral_coef_sum": 0.2,
                                       "quality_flag": None}
    assert q["takes"]["a/SE_joy"]["neutral_coef_sum"] is None
    assert q["takes"]["a/SE_joy"]["quality_flag"] == "median_residual_mm;p95_residual_mm"
