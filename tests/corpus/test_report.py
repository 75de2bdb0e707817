"""The report a researcher can cite (issue 12 §4), built from the session's small study:
provenance, the leave-one-actor-out table per actor, one timeline per SE take, legible
solve-mode numbers, and one colour per label across figures."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.image import imread

from lsfcorpus import __version__
from lsfcorpus.config import schema
from lsfcorpus.corpus.manifest import verify
from lsfcorpus.report import html as report_html
from lsfcorpus.report.confusion import plot_confusion, plot_per_class_f1
from lsfcorpus.report.figures import segmentation_figure, timeline_strip
from lsfcorpus.report.html import provenance, write_report
from lsfcorpus.report.palette import LABEL_COLOURS, label_colours

pytestmark = pytest.mark.slow  # the session study


@pytest.fixture(scope="module")
def built(study, tmp_path_factory) -> tuple[Path, str]:
    """The study's report written again (fixed build date) beside the read-only study."""
    out = tmp_path_factory.mktemp("report") / "evaluation.html"
    mp = pytest.MonkeyPatch()
    mp.setenv("SOURCE_DATE_EPOCH", "1000000000")
    try:
        write_report(study / "results", study / "reports/metrics.json", out)
    finally:
        mp.undo()
    return out, out.read_text()


def _field(page: str, name: str) -> str:
    found = re.findall(rf'<dd data-field="{re.escape(name)}">(.*?)</dd>', page)
    assert len(found) == 1, name
    return found[0]


def test_provenance_fields(study, built):
    _, page = built
    man = json.loads((study / "results/corpus/MANIFEST.json").read_text())
    assert _field(page, "corpus version") == man["corpus_version"]
    assert _field(page, "lsfcorpus version") == __version__
    commit = _field(page, "git commit")
    assert commit == (man["git_commit"] or "unknown")
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?|unknown", commit)
    assert _field(page, "report built (UTC)") == "2001-09-09T01:46:40Z"
    assert _field(page, "seeds") == "seed = 11, train.n_seeds = 1"  # studykit.TINY
    import numpy
    import pyarrow

    assert _field(page, "numpy") == numpy.__version__
    assert _field(page, "pyarrow") == pyarrow.__version__
    assert re.fullmatch(r"3\.\d+\.\d+", _field(page, "Python"))
    for lib in ("scipy", "numba", "hmmlearn", "scikit-learn", "pandas", "snakemake"):
        assert re.match(r"\d", _field(page, lib)), lib
    # The machine whose rounding the numbers carry, from the manifest.
    plat = _field(page, "numeric platform")
    assert plat == html.escape(report_html._platform_line(man["platform"]))
    assert f"numba_cpu {man['platform']['numba_cpu']};" in html.unescape(plat)
    # The config with the schema's defaults filled, folded away.
    prov = provenance(study / "results")
    default = schema()["properties"]["annotate"]["properties"]["review_confidence"]["default"]
    assert prov["config"]["annotate"]["review_confidence"] == default
    assert "review_confidence" not in (study / "my.yaml").read_text()
    assert "<details><summary>Config (defaults filled)</summary>" in page
    assert "review_confidence: " in page


def test_build_date_is_not_in_the_corpus_version(study, built, tmp_path, monkeypatch):
    _, page = built
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "2000000000")
    later = tmp_path / "later.html"
    write_report(study / "results", study / "reports/metrics.json", later)
    assert _field(later.read_text(), "report built (UTC)") == "2033-05-18T03:33:20Z"
    assert _field(later.read_text(), "corpus version") == _field(page, "corpus version")
    # The version hashes the corpus folder only; neither report is in it or in the manifest.
    corpus = study / "results/corpus"
    man = json.loads((corpus / "MANIFEST.json").read_text())
    listed = [e["path"] for e in man["outputs"] + man["other_outputs"]]
    assert not [p for p in listed if p.endswith(".html")]
    assert verify(corpus, outputs_only=True) == []  # the files still carry that version


def test_provenance_never_fails(tmp_path, monkeypatch):
    """No manifest, no git: every field reads 'unknown' or the running versions."""
    import lsfcorpus.corpus.manifest as manifest

    monkeypatch.setattr(manifest, "git_commit", lambda where=None: None)
    prov = provenance(tmp_path)
    assert prov["corpus_version"] == prov["git_commit"] == "unknown"
    assert prov["lsfcorpus_version"] == __version__ and prov["config"] == {}
    assert prov["platform"] == "unknown"
    (tmp_path / "corpus").mkdir()
    (tmp_path / "corpus/MANIFEST.json").write_text("{not json")
    assert provenance(tmp_path)["corpus_version"] == "unknown"
    assert "unknown (no MANIFEST.json)" in report_html._provenance(prov)


def test_loao_table_has_a_row_per_actor_for_both_annotators(study, built):
    _, page = built
    metrics = json.loads((study / "reports/metrics.json").read_text())
    loao = metrics["results"]["leave_one_actor_out"]
    assert set(loao) == {"hmm", "discriminative"}
    block = page[page.index('<div id="loao-per-actor">'):]
    block = block[: block.index("</div>")]
    head = re.findall(r"<th>(.*?)</th>", block)
    body = [re.findall(r"<td>(.*?)</td>", r) for r in re.findall(r"<tr>(.*?)</tr>", block)]
    table = pd.DataFrame([r for r in body if r], columns=head)
    assert list(table["held-out actor"]) == ["actor01", "actor02"]
    for annotator in ("hmm", "discriminative"):
        for actor, row in table.set_index("held-out actor").iterrows():
            want = loao[annotator]["per_actor"][actor]
            assert float(row[f"LOAO {annotator}: accuracy"]) == pytest.approx(
                want["accuracy"], rel=5e-3)
            assert float(row[f"LOAO {annotator}: macro-F1"]) == pytest.approx(
                want["macro_f1"], rel=5e-3)
            assert int(row["frames"]) == want["n_frames"]


def test_one_timeline_per_se_take(study, built):
    _, page = built
    frames = pd.read_parquet(study / "results/corpus/frames", columns=["actor", "take",
                                                                         "take_type"])
    se = frames[frames["take_type"].astype(str) == "SE"]
    want = sorted({f"{a}/{t}" for a, t in zip(se["actor"].astype(str), se["take"].astype(str),
                                              strict=True)})
    assert len(want) == 4  # two actors x SE_joy, SE_anger
    shown = re.findall(r'<figure class="timeline" data-take="([^"]+)"><img ', page)
    assert shown == want


def test_solve_mode_figure_is_legible_with_an_error_map(built):
    _, page = built
    tags = [t for t in re.findall(r"<img [^>]*>", page) if "data-font-px" in t]
    assert len(tags) == 1 and 'alt="mesh in each mode"' in tags[0]
    font = float(re.search(r'data-font-px="([\d.]+)"', tags[0]).group(1))
    width = int(re.search(r'style="width:(\d+)px"', tags[0]).group(1))
    assert font >= 11 and width <= 1100  # shown at its own size: the numbers stay >= 11 px
    assert "distance to the mesh the frame's ground truth poses" in page


def _has(img: np.ndarray, colour: str, tol: float = 1.5 / 255) -> bool:
    from matplotlib.colors import to_rgb

    return bool((np.abs(img[..., :3] - np.array(to_rgb(colour))) <= tol).all(axis=2).any())


def test_same_label_same_colour_in_every_figure(tmp_path):
    """A label keeps its palette colour in the timeline, the IE segmentation, the confusion
    matrix and the per-class F1; neutral is grey, and no other label's colour leaks in."""
    labels = ["neutral", "joy", "anger"]
    colours = label_colours(labels)
    assert colours["neutral"] == LABEL_COLOURS["neutral"] == "#8c8c8c"
    assert len(set(colours.values())) == 3
    t = np.arange(400) / 100.0
    auto = np.array(["neutral"] * 150 + ["anger"] * 150 + ["joy"] * 100, dtype=object)
    manual = np.array(["neutral"] * 140 + ["anger"] * 170 + ["joy"] * 90, dtype=object)
    timeline_strip(t, auto, manual, labels, tmp_path / "strip.png", title="a take")
    phase = np.array(["neutral"] * 150 + ["transition"] * 50 + ["peak"] * 200, dtype=object)
    ie = np.array(["neutral"] * 160 + ["anger"] * 240, dtype=object)
    segmentation_figure(t, phase, ie, tmp_path / "seg.png", title="IE_anger")
    counts = pd.DataFrame([[5, 1, 0], [1, 6, 0], [0, 2, 7]], index=labels, columns=labels)
    plot_confusion(counts, counts.div(counts.sum(axis=1), axis=0), tmp_path / "conf.png")
    per_class = pd.DataFrame({"precision": [0.9, 0.5, 0.7], "recall": [0.8, 0.6, 0.7],
                              "f1": [0.85, 0.55, 0.7]}, index=labels)
    plot_per_class_f1(per_class, tmp_path / "f1.png")
    figures = {name: imread(tmp_path / f"{name}.png")
               for name in ("strip", "seg", "conf", "f1")}
    for name, img in figures.items():
        assert _has(img, colours["neutral"]), name
        assert _has(img, colours["anger"]), name
    assert _has(figures["strip"], colours["joy"]) and _has(figures["conf"], colours["joy"])
    # The anger IE take: no joy pink in its segmentation (the phases take anger's colour).
    assert not _has(figures["seg"], colours["joy"])


def test_report_legend_uses_the_palette(built):
    _, page = built
    legend = dict(re.findall(r'<span data-label="([^"]+)"><i style="background:(#[0-9a-f]+)">',
                             page))
    assert legend == label_colours(list(legend)) and legend["neutral"] == "#8c8c8c"


def test_solve_metrics_of_every_mode_are_shown(study, built):
    """Issue 10's trust metrics, a row per mode, in the synthesis section."""
    page = built[1].replace("<wbr>", "")  # the headers' break points
    section = page[page.index('<section id="synthesis">'):]
    section = section[: section.index("</section>")]
    for col in ("rest_coef_sum", "cardinality", "roughness", "cv_error_mm",
                "marker_residual_mm", "coef_rmse"):
        assert f"<th>{col}</th>" in section, col
    quality = pd.read_csv(study / "results/quality/synthesis_quality.csv")
    modes = quality["mode"].unique()
    # The default mode on the other kernel's retarget (the thin-plate spline), on every take.
    variant = quality[quality["mode"] == "temporal, thin_plate_spline retarget"]
    assert len(variant) == (quality["mode"] == "temporal").sum() > 0
    assert np.isfinite(variant["marker_residual_mm"]).all()
    main = quality[quality["mode"] == "temporal"]
    assert not np.allclose(variant["marker_residual_mm"].to_numpy(),
                           main["marker_residual_mm"].to_numpy(), rtol=1e-4)
    for mode in modes:
        assert re.search(rf"<tr><td>{mode}( \(default\))?</td>", section), mode
    # Each actor's strengths, as its strengths file says, with the rule that chose them.
    for f in sorted((study / "results/strengths").glob("*.json")):
        doc = json.loads(f.read_text())
        assert doc["rule"] == "min" and doc["cv_error_min_mm"] == doc["cv_error_mm"]
        assert re.search(rf"<tr><td>{f.stem}</td><td>{doc['mode']}</td><td>{doc['tikhonov']:.4g}"
                         rf"</td><td>{doc['l1']:.4g}</td>", section), f.stem
