"""The report's synthesis section: trust metrics per mode and the quality gates in red."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pandas as pd

from lsfcorpus.report.html import _synthesis


def _results(tmp_path, flags):
    gates = tmp_path / "results/gates"
    gates.mkdir(parents=True)
    pd.DataFrame(
        {
            "actor": ["alice"] * len(flags),
            "take": [f"T{i}" for i in range(len(flags))],
            "mode": "sparse",
            "median_residual_mm": [1.0 if not f else 88.0 for f in flags],
            "p95_residual_mm": 2.0,
            "invalid_fraction": 0.0,
            "neutral_coef_sum": 0.3,
            "actor_median_residual_mm": 1.0,
            "passed": [not f for f in flags],
            "quality_flag": flags,
            "cause": ["" if not f else "head frame" for f in flags],
        }
    ).to_csv(gates / "alice.csv", index=False)
    q = tmp_path / "results/quality"
    q.mkdir()
    rows = []
    for take in ("T0", "T1"):
        for mode, rest in (("sparse", 0.2), ("paper", 8.8)):
            rows.append({"actor": "alice", "take": take, "mode": mode, "n_frames": 10,
                         "n_valid": 10, "coef_rmse": 0.1, "marker_residual_mm": 1.0,
                         "rest_coef_sum": rest, "rest_coef_sum_true": 0.95,
                         "cardinality": 3.0, "roughness": 0.01,
                         "default": mode == "sparse",
                         "cv_error_mm": 0.78 if mode == "sparse" else np.nan})
    pd.DataFrame(rows).to_csv(q / "synthesis_quality.csv", index=False)
    return tmp_path / "results"


def test_flagged_take_is_red_and_metrics_are_per_mode(tmp_path):
    html = _synthesis(_results(tmp_path, ["", "median_residual_mm", ""]), tmp_path)
    html = html.replace("<wbr>", "")
    red = re.findall(r'<tr class="fail">(.*?)</tr>', html)
    assert len(red) == 1 and "<td>T1</td>" in red[0] and "median_residual_mm" in red[0]
    assert '<p class="fail">1 of 3 takes failed the quality gates' in html
    for col in ("rest_coef_sum", "rest_coef_sum_true", "cardinality", "roughness",
                "cv_error_mm", "coef_rmse"):
        assert f"<th>{col}</th>" in html, col
    mean = html[html.index("<td>sparse (default)</td>"):]
    row = mean[: mean.index("</tr>")]
    assert "<td>0.2</td>" in row and "<td>0.78</td>" in row  # rest sum, cv error of the default
    assert "<td>0.95</td>" in row  # the truth's rest sum beside the solve's
    assert "<td>8.8</td>" in html  # the paper mode's rest sum beside it


def test_the_kernel_row_is_explained_only_when_there_is_one(tmp_path):
    results = _results(tmp_path, [""])
    html = _synthesis(results, tmp_path)
    assert "retarget' is the default mode" not in html
    q = results / "quality" / "synthesis_quality.csv"
    df = pd.read_csv(q)
    extra = df[df["mode"] == "sparse"].assign(mode="sparse, cubic retarget", default=False)
    pd.concat([df, extra]).to_csv(q, index=False)
    html = _synthesis(results, tmp_path)
    assert "retarget' is the default mode" in html and "<td>sparse, cubic retarget</td>" in html


def test_all_pass(tmp_path):
    html = _synthesis(_results(tmp_path, ["", ""]), tmp_path)
    assert 'class="fail"' not in html and "All 2 takes pass the quality gates." in html


def test_strengths_of_each_actor_are_shown(tmp_path):
    results = _results(tmp_path, [""])
    (results / "strengths").mkdir()
    for actor, l1 in (("alice", 0.03), ("bob", 0.001)):
        (results / "strengths" / f"{actor}.json").write_text(json.dumps({
            "mode": "temporal", "tikhonov": 0.01, "l1": l1, "temporal_s": 0.02,
            "chosen_by": "cv", "rule": "one_se", "cv_error_mm": 1.4522, "cv_error_min_mm": 1.4349,
            "cv_error_temporal_mm": float("nan"), "n_folds": 10, "n_frames": 594,
            "candidates": [{"tikhonov": 0.01}]}))
    html = _synthesis(results, tmp_path).replace("<wbr>", "")
    rows = re.findall(r"<tr><td>(alice|bob)</td><td>temporal</td>(.*?)</tr>", html)
    assert [a for a, _ in rows] == ["alice", "bob"]
    cells = re.findall(r"<td>(.*?)</td>", rows[0][1])
    assert cells == ["0.01", "0.03", "0.02", "cv", "one_se", "1.452", "1.435", "–", "10", "594"]
    assert "<th>cv_error_min_mm</th>" in html and "the standard error of its per-fold" in html


def test_strengths_from_an_older_version_and_without_a_quality_table(tmp_path):
    results = tmp_path / "results"
    (results / "strengths").mkdir(parents=True)
    # Written before the rule and the lowest error were recorded: chosen by the lowest.
    (results / "strengths" / "alice.json").write_text(json.dumps({
        "mode": "sparse", "tikhonov": 0.03, "l1": 0.0, "temporal_s": 0.0, "chosen_by": "cv",
        "cv_error_mm": 1.5, "n_folds": 10, "n_frames": 600}))
    html = _synthesis(results, tmp_path).replace("<wbr>", "")
    assert "No synthesis quality table." in html
    row = re.search(r"<tr><td>alice</td>(.*?)</tr>", html).group(1)
    assert re.findall(r"<td>(.*?)</td>", row) == [
        "sparse", "0.03", "0", "0", "cv", "min", "1.5", "–", "–", "10", "600"]


def test_marker_residuals_are_mapped_and_the_worst_listed_per_actor(tmp_path, monkeypatch):
    import lsfcorpus.report.figures as figures

    results = _results(tmp_path, [""])
    names = ["brow_L", "brow_R", "lip_L", "lip_R", "chin", "nose", "cheek_L", "cheek_R", "ear"]
    # (median, p95), mm: lip_L bad throughout, nose followed at rest but 40 mm off in part
    # of one take of three (T1), brow_L off by a constant (a marker-map error), the rest
    # small; "ear" never seen, and chin not seen in T2.
    rows = []
    for actor in ("007", "bob"):
        for take in ("T0", "T1", "T2"):
            for k, name in enumerate(names):
                med, p95 = {"lip_L": (9.0, 12.0), "brow_L": (3.0, 3.1), "ear": (np.nan, np.nan),
                            "nose": (0.6, 40.0 if take == "T1" else 4.0)}.get(
                                name, (0.1 * (k + 1), 4.0 + k))
                if name == "chin" and take == "T2":
                    med = p95 = np.nan
                rows.append({"actor": actor, "take": take, "marker": name, "x_mm": float(k),
                             "y_mm": float(-k), "z_mm": 0.0, "median_mm": med, "p95_mm": p95,
                             "visible_fraction": 0.0 if name == "ear" else 0.9})
    pd.DataFrame(rows).to_csv(results / "quality" / "marker_residuals.csv", index=False)
    drawn = {}
    real = figures.marker_residual_figure
    monkeypatch.setattr(figures, "marker_residual_figure",
                        lambda per, path, **kw: drawn.update(real(per, path, **kw)))
    html = _synthesis(results, tmp_path).replace("<wbr>", "")
    assert "<h3>Marker residuals</h3>" in html and 'alt="marker residuals on the face"' in html
    table = html[html.index("The 5 largest of each per actor"):]
    cells = [c for c in (re.findall(r"<td>(.*?)</td>", r)
                         for r in re.findall(r"<tr>(.*?)</tr>", table)) if c]
    a007 = {c[1]: c[2:] for c in cells if c[0] == "007"}  # the actor id stays a string
    # The five largest 95th percentiles by rank, then the median's own top five not among
    # them; each the largest over the actor's takes, so one bad take is enough.
    assert list(a007) == ["nose", "lip_L", "cheek_R", "cheek_L", "chin", "brow_L"]
    # median, its rank, p95, its rank, worst take, visible, takes seen
    assert a007["nose"] == ["0.6", "5", "40", "1", "T1", "0.9", "3 of 3"]
    assert a007["lip_L"] == ["9", "1", "12", "2", "T0", "0.9", "3 of 3"]
    assert a007["brow_L"] == ["3", "2", "3.1", "", "T0", "0.9", "3 of 3"]  # the offset
    assert a007["chin"][-1] == "2 of 3"
    assert len([c for c in cells if c[0] == "bob"]) == 6
    assert "ear" not in a007  # never seen: in the figure (hollow), not the table
    # The figure numbers exactly the table's ranks.
    for key, col in (("median", 3), ("p95", 5)):
        table_ranks = sorted((m, int(v[col - 2])) for m, v in a007.items() if v[col - 2])
        assert sorted(drawn[("007", key)]) == table_ranks
    assert "<details><summary>The maps" not in html  # two actors: shown, not folded


def test_marker_maps_of_many_actors_fold(tmp_path):
    results = _results(tmp_path, [""])
    rows = [{"actor": f"a{i}", "take": "T0", "marker": f"m{k}", "x_mm": float(k),
             "y_mm": float(i), "z_mm": 0.0, "median_mm": 1.0 + k, "p95_mm": 2.0 + k,
             "visible_fraction": 1.0} for i in range(5) for k in range(3)]
    pd.DataFrame(rows).to_csv(results / "quality" / "marker_residuals.csv", index=False)
    html = _synthesis(results, tmp_path)
    folded = html[html.index("<details><summary>The maps of the 5 actors</summary>"):]
    assert folded.index('alt="marker residuals on the face"') < folded.index("</details>")


def test_the_report_says_how_the_actors_were_held_out(tmp_path):
    """One set per actor, or k folds over actors (evaluation.actor_folds), read from the
    annotate folders: which actors each held-out set labelled."""
    from lsfcorpus.report.html import _held_out_sets

    ann = tmp_path / "annotate"
    for folder in ("pooled/a", "pooled/b", "loao-a/a", "loao-b/b"):
        (ann / folder).mkdir(parents=True)
    assert _held_out_sets(tmp_path) == "one model set per actor, 2 in all"
    for s in ("loao-a", "loao-b"):
        shutil.rmtree(ann / s)
    for folder in ("fold1/a", "fold1/c", "fold2/b"):
        (ann / folder).mkdir(parents=True)
    text = _held_out_sets(tmp_path)
    assert text.startswith("2-fold over 3 actors (evaluation.actor_folds), each actor held out "
                           "exactly once, so 3 model sets are trained, not 4")
    assert text.endswith("fold1: a, c, fold2: b")
