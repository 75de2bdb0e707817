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
from lsfcorpus.io.markers import Markers, read_markers, write_c3d
from lsfcorpus.io.rig import load_rig
from lsfcorpus.synthesis.mapping import ALIGNMENT_ROW, REPORT_COLUMNS, map_take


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


def test_a_capture_turned_upside_down_maps_the_same(demo, tmp_path):
    """The up/front prior is read off the capture itself (its face bulges to the front, its
    head markers sit above): a take turned 180° (lab axes upside down) maps as before."""
    take = read_markers(demo / "captures" / "actor01" / "IE_joy.c3d")
    rig = load_rig(demo / "rig", cache_dir=tmp_path / "cache")
    flip = np.diag([1.0, -1.0, -1.0])  # 180° about x
    turned = Markers(take.positions @ flip.T + [100.0, -2000.0, 300.0], take.labels, take.rate)
    write_c3d(tmp_path / "turned.c3d", turned)
    turned = read_markers(tmp_path / "turned.c3d")
    heads = ["head_front", "head_L", "head_R", "head_back"]
    a = map_take(take, rig.neutral, rig.faces, head_labels=heads)
    b = map_take(turned, rig.neutral, rig.faces, head_labels=heads)
    for tm in (a, b):
        rep = tm.report
        assert rep["prior_ok"] and rep["warnings"] == [], rep["warnings"]
        assert rep["up_angle_deg"] < 20 and rep["front_angle_deg"] < 20
    same = a.rows["vertex"].to_numpy() == b.rows["vertex"].to_numpy()
    assert same.mean() > 0.9
    assert np.allclose(a.aligned_mm, b.aligned_mm, atol=1.0)


def test_a_fit_against_the_prior_is_never_silent(demo, tmp_path):
    """A rig given as facing -y (wrong): the best fit that agrees with that prior costs
    more than the true one, so map-markers warns, and the table and picture say why."""
    take = demo / "captures" / "actor01" / "IE_joy.c3d"
    out = tmp_path / "marker_map.csv"
    cmd = [sys.executable, "-m", "lsfcorpus", "map-markers", str(take), "--rig",
           str(demo / "rig"), "--cache-dir", str(tmp_path / "cache"), "--head", "head_front",
           "head_L", "head_R", "head_back", "--rig-up", "+z", "--rig-front=-y", "--out",
           str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "warning: alignment: the lowest-cost fit (cost 0.53) is turned against the " \
        "up/front prior" in proc.stderr
    table = pd.read_csv(tmp_path / "marker_map.report.csv")
    rows = table[table["marker"] == ALIGNMENT_ROW]
    assert table["marker"].iloc[-1] == ALIGNMENT_ROW and rows["role"].isna().all()
    assert rows["check"].str.startswith("warning: the lowest-cost fit (cost 0.53)").any()
    assert _png_size(tmp_path / "marker_map.png")[0] > 0
    # The prior off: the cost alone, the true orientation, no warning.
    proc = subprocess.run([*cmd[:-2], "--no-orientation-prior", "--out",
                           str(tmp_path / "plain.csv")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and "warning: alignment" not in proc.stderr, proc.stderr
    # A rig up along its front is refused in one line.
    proc = subprocess.run([*cmd[:-5], "--rig-up", "+z", "--rig-front=-z", "--out",
                           str(tmp_path / "bad.csv")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2 and "rig_up/rig_front" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "bad.csv").exists()
