"""The Snakemake workflow end to end on the tiny demo, run with --directory elsewhere.

The session's study (tests/conftest.py, built by the README's command) is shared by the
checks: the output contract, a dry run that finds nothing to do, and a new actor that rebuilds
only what depends on it. A second clean build giving the same corpus byte for byte is in
tests/faults/test_run_lock.py, where it is also the run that a second run beside it must not
disturb.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import studykit
from studykit import TINY

pytestmark = pytest.mark.slow

def snakemake(work: Path, *extra: str) -> subprocess.CompletedProcess:
    """Run the repository's workflow in ``work``; a failure raises with its output."""
    return studykit.snakemake(work, *extra, check=True)


def make_study(work: Path, config: dict = TINY) -> Path:
    """A study folder with a small demo corpus and its config."""
    return studykit.make_study(work, config)


def test_outputs_follow_the_contract(study, user_cache):
    frames = pd.read_parquet(study / "results/corpus/frames")
    for col in (
        "actor",
        "take",
        "take_type",
        "emotion",
        "frame",
        "time_s",
        "marker_rmse_mm",
        "label_auto",
        "label_manual",
        "label_confidence",
    ):
        assert col in frames.columns, col
    bs = [c for c in frames.columns if c.startswith("bs_")]
    assert len(bs) >= 30 and all(frames[c].dtype == np.float32 for c in bs)
    assert set(frames["actor"].astype(str)) == {"actor01", "actor02"}
    assert set(frames["take"]) == {"IE_joy", "IE_anger", "SE_joy", "SE_anger"}
    labels = set(frames["label_auto"].dropna())
    assert labels <= {"joy", "anger", "neutral"} and "neutral" in labels
    valid = frames["valid"].to_numpy()
    assert np.isfinite(frames.loc[valid, bs].to_numpy()).all()
    # Labels track the manual annotation far above chance even on this tiny demo.
    known = frames["label_manual"].notna() & frames["label_auto"].notna()
    agree = (frames.loc[known, "label_auto"] == frames.loc[known, "label_manual"]).mean()
    assert agree > 0.6, agree
    metrics = json.loads((study / "reports/metrics.json").read_text())
    assert metrics
    html = (study / "reports/evaluation.html").read_text()
    assert "data:image/png;base64," in html
    assert (study / "logs").is_dir() and any((study / "logs").rglob("*.log"))
    # results/ holds only declared outputs: the parsed rig and G are cached in the user's cache.
    assert not (study / "results/cache").exists()
    assert list(user_cache.glob("rig-*.npz")) and list(user_cache.glob("thinshell-*.npz"))


def test_nothing_left_to_do(study):
    proc = snakemake(study, "-n")
    assert "Nothing to be done" in proc.stdout + proc.stderr


def test_new_actor_rebuilds_only_what_depends_on_it(study, tmp_path):
    """A third actor: its takes, every model set (all their training data changed), the corpus
    and the report are rebuilt; no synthesis or segmentation of the first two actors is."""
    work = tmp_path / "grow"
    shutil.copytree(study, work, symlinks=True)
    bigger = make_study(tmp_path / "three", {**TINY, "demo": {**TINY["demo"], "n_actors": 3}})
    shutil.copytree(bigger / "demo/captures/actor03", work / "demo/captures/actor03")
    proc = snakemake(work, "-n", "--quiet", "rules")
    plan = proc.stdout + proc.stderr
    jobs = snakemake(work, "-n", "--printshellcmds")
    text = jobs.stdout
    for stage in ("stabilise", "retarget", "solve", "segment"):
        assert f"results/{stage}/actor03/" in text, stage
        for old in ("actor01", "actor02"):
            assert f"output: results/{stage}/{old}/" not in text, (stage, old)
    assert "results/neutral/actor03.json" in text
    assert "output: results/neutral/actor01.json" not in text
    for model_set in ("pooled", "loao-actor01", "loao-actor02", "loao-actor03"):
        assert f"results/models/{model_set}/composite.npz" in text, model_set
    assert "results/corpus/MANIFEST.json" in text and "reports/evaluation.html" in text
    assert "synthesis_actor03" in plan and "train_pooled" in plan
    assert "synthesis_actor01" not in plan and "segment_actor02" not in plan
    snakemake(work)
    frames = pd.read_parquet(work / "results/corpus/frames", columns=["actor"])
    assert set(frames["actor"].astype(str)) == {"actor01", "actor02", "actor03"}


CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(
    _chromium() is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_report_renders_every_section_in_chromium(study, tmp_path):
    from matplotlib.image import imread

    page = (study / "reports/evaluation.html").resolve().as_uri()
    base = [_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([*base, "--dump-dom", page], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    for section in ("summary", "synthesis", "segmentation", "timelines", "evaluation"):
        assert f'<section id="{section}">' in dom.stdout, section
    assert dom.stdout.count("<img") >= 6
    shot = tmp_path / "report.png"
    proc = subprocess.run(
        [*base, "--window-size=1200,6000", f"--screenshot={shot}", page],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    img = imread(shot)[..., :3]
    rows_with_content = (img.std(axis=(1, 2)) > 0.02).mean()
    assert rows_with_content > 0.5, rows_with_content  # figures and tables fill the page
    # Measured in the laid-out page (every <details> open): each table fits 1,400 px, and the
    # solve-mode figure's numbers are >= 11 px as shown (font in the PNG x shown / own width).
    measure = (
        "<script>document.querySelectorAll('details').forEach(d => d.open = true);"
        "const out = {tables: [...document.querySelectorAll('table')].map("
        "t => t.getBoundingClientRect().width), fonts: [...document.querySelectorAll("
        "'img[data-font-px]')].map(i => parseFloat(i.dataset.fontPx) * "
        "i.getBoundingClientRect().width / parseFloat(i.style.width))};"
        "const pre = document.createElement('pre'); pre.id = 'measured';"
        "pre.textContent = JSON.stringify(out); document.body.appendChild(pre);</script>"
    )
    probe = tmp_path / "probe.html"
    probe.write_text((study / "reports/evaluation.html").read_text().replace(
        "</body>", measure + "</body>"))
    dom = subprocess.run([*base, "--window-size=1200,3000", "--dump-dom", probe.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    import html as htmllib
    import re

    found = re.search(r'<pre id="measured">(.*?)</pre>', dom.stdout, re.S)
    assert found, dom.stdout[-2000:]
    measured = json.loads(htmllib.unescape(found.group(1)))
    assert len(measured["tables"]) >= 8 and min(measured["tables"]) > 0, measured
    assert max(measured["tables"]) <= 1400, measured["tables"]
    assert measured["fonts"] and min(measured["fonts"]) >= 11, measured["fonts"]
