"""Manifest, content version, verify and diff."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys

import pandas as pd
from corpus_helpers import SHAPES, make_take

from lsfcorpus.cli import main
from lsfcorpus.corpus.dataset import corpus_metadata, write_corpus
from lsfcorpus.corpus.manifest import build_manifest, diff, verify, write_manifest
from lsfcorpus.corpus.numerics import numeric_platform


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
    try:  # they differ: exit 1, as diff(1)
        main(["diff", str(tmp_path / "a" / "corpus"), str(tmp_path / "b" / "corpus"), "--json"])
    except SystemExit as exc:
        assert exc.code == 1
    else:
        raise AssertionError("diff should exit 1 when the corpora differ")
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


def _lsf(*args, cwd):
    """``lsfcorpus ARGS`` in a subprocess from folder ``cwd``."""
    return subprocess.run([sys.executable, "-m", "lsfcorpus", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def _study(tmp_path, name="study", seed=0):
    """A study folder as the workflow leaves it: a capture, an ELAN output and the corpus,
    its manifest written by the CLI from the study folder with relative paths."""
    study = tmp_path / name
    corpus = study / "results" / "corpus"
    write_corpus(corpus / "frames", corpus / "segments.parquet",
                 [make_take("x", "IE_joy", seed=seed)], SHAPES,
                 corpus_metadata(SHAPES, rig="rig", rates={}))
    (study / "captures" / "x").mkdir(parents=True)
    (study / "captures" / "x" / "IE_joy.c3d").write_bytes(b"capture")
    (study / "results" / "elan" / "x").mkdir(parents=True)
    (study / "results" / "elan" / "x" / "IE_joy.eaf").write_text("<ANNOTATION_DOCUMENT/>")
    r = _lsf("manifest", "--corpus", "results/corpus", "--inputs", "captures/x/IE_joy.c3d",
             "--outputs", "results/elan/x/IE_joy.eaf", "--study", ".",
             "--out", "results/corpus/MANIFEST.json", cwd=study)
    assert r.returncode == 0, r.stderr
    return study, corpus


def test_manifest_paths_are_relative_to_the_corpus_and_the_study(tmp_path):
    _, corpus = _study(tmp_path)
    man = json.loads((corpus / "MANIFEST.json").read_text())
    assert man["study_root"] == "../.."
    assert [e["path"] for e in man["inputs"]] == ["captures/x/IE_joy.c3d"]
    assert [e["path"] for e in man["other_outputs"]] == ["results/elan/x/IE_joy.eaf"]
    assert {e["path"] for e in man["outputs"]} == {"frames/x.parquet",
                                                   "segments.parquet"}


def test_verify_from_another_folder_checks_outputs_and_inputs(tmp_path):
    study, corpus = _study(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = _lsf("verify", corpus, cwd=elsewhere)
    assert r.returncode == 0, r.stderr
    assert "2 outputs, 1 inputs, 1 other outputs" in r.stdout and "missing" not in r.stdout
    (study / "captures" / "x" / "IE_joy.c3d").write_bytes(b"changed")
    r = _lsf("verify", corpus, cwd=elsewhere)
    assert r.returncode == 1
    assert "inputs: modified captures/x/IE_joy.c3d" in r.stderr
    assert "Traceback" not in r.stderr
    # The inputs skipped on request: the corpus's own files still match.
    r = _lsf("verify", corpus, "--outputs-only", cwd=elsewhere)
    assert r.returncode == 0, r.stderr


def test_verify_of_a_corpus_copied_without_its_study(tmp_path):
    _, corpus = _study(tmp_path)
    copy = tmp_path / "received" / "corpus"
    shutil.copytree(corpus, copy)
    r = _lsf("verify", copy, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "every hash matches the manifest: 2 outputs" in r.stdout
    assert "inputs not present" in r.stdout and "1 inputs, 1 other outputs not checked" in r.stdout
    assert "missing" not in r.stdout + r.stderr
    r = _lsf("verify", copy, "--outputs-only", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "not checked (--outputs-only): 1 inputs, 1 other outputs" in r.stdout
    # A tampered file of the corpus: exit 1, the file named.
    seg = copy / "segments.parquet"
    df = pd.read_parquet(seg).astype({"label": str})  # dictionary-encoded in the file
    df.loc[0, "label"] = "anger"
    df.to_parquet(seg)
    r = _lsf("verify", copy, "--outputs-only", cwd=tmp_path)
    assert r.returncode == 1
    assert "outputs: modified segments.parquet" in r.stderr


def test_diff_exit_codes_like_diff(tmp_path):
    _, a = _study(tmp_path, "a")
    _, b = _study(tmp_path, "b")
    r = _lsf("diff", a, b, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "identical" in r.stdout
    frames = b / "frames" / "x.parquet"
    df = pd.read_parquet(frames)
    df.loc[:4, "bs_jawOpen"] += 0.25
    df.loc[7, "bs_jawOpen"] -= 3e-4  # as a rebuild on another CPU kind would move it
    df.to_parquet(frames)
    r = _lsf("diff", a, b, cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert "~ file frames/x.parquet" in r.stdout
    assert "~ take x/IE_joy: 6 frames changed coefficients (max |change| 0.25)" in r.stdout
    assert "coefficients 6; largest coefficient change 0.25" in r.stdout
    r = _lsf("diff", a, b, "--json", cwd=tmp_path)
    out = json.loads(r.stdout)
    assert r.returncode == 1 and out["files_changed"] == ["frames/x.parquet"]
    assert abs(out["coefficients_max_change"] - 0.25) < 1e-12
    df = pd.read_parquet(frames)
    df.loc[:4, "bs_jawOpen"] -= 0.25
    df.to_parquet(frames)
    r = _lsf("diff", a, b, "--json", cwd=tmp_path)
    assert abs(json.loads(r.stdout)["coefficients_max_change_per_take"]["x/IE_joy"]
               - 3e-4) < 1e-6  # float32 columns


def test_diff_and_verify_on_a_wrong_folder_say_one_line(tmp_path):
    _, a = _study(tmp_path, "a")
    not_corpus = tmp_path / "a"  # the study, not its corpus
    for args in (("diff", a, not_corpus), ("diff", a, tmp_path / "nowhere"),
                 ("verify", not_corpus), ("verify", a / "segments.parquet")):
        r = _lsf(*args, cwd=tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"lsfcorpus {args[0]}: error: "), lines
        assert "Fix: " in lines[0]


def test_the_manifest_records_the_numeric_platform_of_the_machine(tmp_path):
    """Rounding depends on the CPU kind (SIMD width, numba's target): the manifest says which
    one built the corpus, as the running libraries see it. Here numba is told to compile for
    another CPU, as on an older machine, and the record follows."""
    probe = ("import json; from lsfcorpus.corpus.numerics import numeric_platform; "
             "print(json.dumps(numeric_platform()))")
    env = {**os.environ, "NUMBA_CPU_NAME": "haswell"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                         text=True, check=True).stdout
    plat = json.loads(out)
    assert plat["numba_cpu"] == "haswell"
    here = numeric_platform()
    assert plat["machine"] == here["machine"] == platform.machine()
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    assert here["numpy_simd"] in [t for t in __cpu_dispatch__ if __cpu_features__[t]] + [
        "baseline"]
    assert "openblas" in here["blas"].lower() or here["blas"] == "unknown"
    man = _corpus(tmp_path / "corpus", [make_take("x", "IE_joy")])
    assert man["platform"] == here


def test_the_manifest_records_what_the_build_cost_outside_the_version(tmp_path, capsys):
    """manifest --usage: the jobs' usage records summed (issue 27 §1); the corpus version is
    the same with and without them, and a missing record is counted, not an error."""
    from lsfcorpus.report.html import _build_line

    root = tmp_path / "corpus"
    before = _corpus(root, [make_take("a", "IE_joy"), make_take("b", "IE_joy")])
    usage = tmp_path / "logs" / "usage"
    usage.mkdir(parents=True)
    for name, start, end, cpu in (("synthesis_a", 0.0, 10.0, 8.0), ("train", 20.0, 24.0, 4.0)):
        (usage / f"{name}.json").write_text(json.dumps({
            "command": "batch", "started": start, "ended": end, "cpu_s": cpu,
            "wall_s": end - start, "started_utc": f"t{start}", "ended_utc": f"t{end}",
            "max_rss_mb": 300.0, "stages": [{"stage": "solve", "cpu_s": cpu - 1.0}]}))
    code = main(["manifest", "--corpus", str(root), "--usage", str(usage / "synthesis_a.json"),
                 str(usage / "train.json"), str(usage / "lost.json"),
                 "--out", str(root / "MANIFEST.json")])
    assert code == 0, capsys.readouterr().err
    man = json.loads((root / "MANIFEST.json").read_text())
    assert man["corpus_version"] == before["corpus_version"]
    b = man["build"]
    assert (b["n_jobs"], b["n_unrecorded"], b["cpu_s"], b["busy_wall_s"]) == (2, 1, 12.0, 14.0)
    assert b["n_frames"] == 100 and b["frames_per_cpu_s"] == round(100 / 12.0, 1)
    assert b["per_stage"] == {"solve": {"runs": 2, "cpu_s": 10.0}}
    assert "built by 2 jobs in 12 CPU-s" in capsys.readouterr().err
    line = _build_line(b)
    assert line.startswith("2 jobs, 12 CPU-s for 100 frames (8 frames per CPU-second), 14 s")
    assert "1 jobs without a usage record" in line and "solve 10" in line
