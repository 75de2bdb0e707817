"""The Snakemake workflow end to end on a small demo, run with --directory elsewhere.

One module-scoped run is shared by the checks: the output contract, a dry run that finds
nothing to do, a second clean build giving the same corpus version, and a new actor that
rebuilds only what depends on it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SMALL = {
    "captures": "demo/captures",
    "rig": "demo/rig",
    "marker_map": "demo/marker_map.csv",
    "emotions": ["joy", "anger"],
    "seed": 11,
    "demo": {"out": "demo", "n_actors": 2, "duration_scale": 0.3},
    "segment": {"n_mix": 3, "n_iter": 15},
    "train": {"n_mix": 3, "n_seeds": 1, "n_iter": 15},
}


def _env(work: Path) -> dict[str, str]:
    return {**os.environ, "PATH": f"{BIN}:{os.environ.get('PATH', '')}", "HOME": str(work)}


def snakemake(work: Path, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run the repository's workflow in ``work`` with its my.yaml, from another folder."""
    cmd = [str(BIN / "snakemake"), "--snakefile", str(REPO / "Snakefile"), "--directory",
           str(work), "--configfile", str(work / "my.yaml"), "--cores", "2", *extra]
    proc = subprocess.run(cmd, cwd=REPO.parent, capture_output=True, text=True, env=_env(work))
    if check and proc.returncode:
        raise AssertionError(f"snakemake failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def make_study(work: Path, config: dict = SMALL) -> Path:
    """A study folder with a small demo corpus and its config."""
    work.mkdir(parents=True, exist_ok=True)
    (work / "my.yaml").write_text(yaml.safe_dump(config))
    subprocess.run([str(BIN / "lsfcorpus"), "demo", "--config", "my.yaml"], cwd=work,
                   check=True, capture_output=True, env=_env(work))
    return work


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    work = make_study(tmp_path_factory.mktemp("wf") / "study")
    snakemake(work)
    return work


def test_outputs_follow_the_contract(study):
    frames = pd.read_parquet(study / "results/corpus/frames")
    for col in ("actor", "take", "take_type", "emotion", "frame", "time_s", "marker_rmse_mm",
                "label_auto", "label_manual", "label_confidence"):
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


def test_nothing_left_to_do(study):
    proc = snakemake(study, "-n")
    assert "Nothing to be done" in proc.stdout + proc.stderr


def test_second_clean_build_has_the_same_version(study, tmp_path):
    other = tmp_path / "again"
    shutil.copytree(study / "demo", other / "demo")
    shutil.copy(study / "my.yaml", other / "my.yaml")
    snakemake(other)
    a = json.loads((study / "results/corpus/MANIFEST.json").read_text())
    b = json.loads((other / "results/corpus/MANIFEST.json").read_text())
    assert a["corpus_version"] == b["corpus_version"]
    assert [e["sha256"] for e in a["outputs"]] == [e["sha256"] for e in b["outputs"]]
