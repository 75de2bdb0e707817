"""A marker map you can check (issue 11 §6): ``map-markers`` also writes a per-marker check
table and a front-and-side picture of the map on the rig."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.cli import main
from lsfcorpus.demo.captures import generate_demo
from lsfcorpus.io.markermap import read_marker_map
from lsfcorpus.io.rig import load_rig
from lsfcorpus.synthesis.mapping import REPORT_COLUMNS


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mapcheck") / "demo"
    generate_demo(out, seed=11, n_actors=1, emotions=("joy",), duration_scale=0.15,
                  progress=False)
    return out


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_map_markers_writes_the_check_table_and_the_picture(demo, tmp_path):
    take = demo / "captures" / "actor01" / "IE_joy.c3d"
    out = tmp_path / "marker_map.csv"
    cmd = [sys.executable, "-m", "lsfcorpus", "map-markers", str(take), "--rig",
           str(demo / "rig"), "--cache-dir", str(tmp_path / "cache"), "--head", "head_front",
           "head_L", "head_R", "head_back", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}, {tmp_path / 'marker_map.report.csv'}, {tmp_path / 'marker_map.png'}" \
        in proc.stderr
    rows = pd.read_csv(out)
    assert list(rows.columns) == ["marker", "vertex", "role", "distance_mm", "rigid_spread_mm"]
    table = pd.read_csv(tmp_path / "marker_map.report.csv")
    assert list(table.columns) == REPORT_COLUMNS
    assert table["marker"].tolist() == rows["marker"].tolist()  # no marker dropped here
    head = table[table["role"] == "head"]
    assert sorted(head["marker"]) == ["head_L", "head_R", "head_back", "head_front"]
    # The demo's head markers are rigid: spreads of about 1 mm, every one kept.
    assert head["rigid"].all() and (head["rigid_spread_mm"] < 2.5).all()
    face = table[table["role"] == "face"]
    assert face["rigid_spread_mm"].isna().all() and face["rigid"].isna().all()
    assert (table["seen_fraction"] > 0.9).all()
    # Markers sit 3 mm off the skin: most face markers land there, and on their true vertex
    # (the demo's own map) or a neighbour of it.
    assert np.median(face["distance_mm"]) < 5.0
    assert (face["check"] == "ok").mean() > 0.8
    rig = load_rig(demo / "rig", cache_dir=tmp_path / "cache")
    truth = read_marker_map(demo / "marker_map.csv")
    true_v = dict(zip(truth.markers, truth.vertices.tolist(), strict=True))
    miss = np.linalg.norm(rig.neutral[face["vertex"].to_numpy(int)]
                          - rig.neutral[[true_v[m] for m in face["marker"]]], axis=1)
    assert np.median(miss) < 5.0
    width, height = _png_size(tmp_path / "marker_map.png")
    assert width > height > 500  # front and side, side by side


def test_map_markers_flags_and_checks(demo, tmp_path, capsys):
    take = demo / "captures" / "actor01" / "IE_joy.c3d"
    base = ["map-markers", str(take), "--rig", str(demo / "rig"), "--cache-dir",
            str(tmp_path / "cache")]
    # --no-picture, --no-report: the map alone.
    assert main([*base, "--no-picture", "--no-report", "--out", str(tmp_path / "a.csv")]) == 0
    assert sorted(p.name for p in tmp_path.glob("a*")) == ["a.csv"]
    # Chosen names; a far limit of 0 mm marks every face marker to check.
    pic, rep = tmp_path / "look" / "map.png", tmp_path / "table.csv"
    pic.parent.mkdir()
    capsys.readouterr()
    assert main([*base, "--picture", str(pic), "--report", str(rep), "--far-mm", "0",
                 "--out", str(tmp_path / "b.csv")]) == 0
    err = capsys.readouterr().err
    table = pd.read_csv(rep)
    face = table[table["role"] == "face"]
    assert face["check"].str.startswith("far from the skin (> 0 mm)").all()
    assert all(f"{m} (far from the skin" in err for m in face["marker"])
    assert _png_size(pic)[0] > 0 and not (tmp_path / "b.png").exists()
