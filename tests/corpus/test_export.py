"""``lsfcorpus export`` end to end: a demo take stabilised by the command, its head motion
read back from the Live Link Face CSV and compared with the demo's ground truth."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from corpus_helpers import LLF_HEADER, read_live_link

from lsfcorpus.demo.captures import generate_demo
from lsfcorpus.io.tables import read_table, write_table

LSF = [sys.executable, "-m", "lsfcorpus"]


@pytest.fixture(scope="module")
def take(tmp_path_factory) -> dict[str, Path]:
    """One short demo take (head motion, noise, gaps), stabilised by the command, and a
    coefficients table made from its true coefficients."""
    work = tmp_path_factory.mktemp("export")
    demo = work / "demo"
    generate_demo(demo, seed=3, n_actors=1, emotions=("joy",), duration_scale=0.3,
                  progress=False)
    capture = demo / "captures" / "actor01" / "SE_joy.c3d"
    st = work / "SE_joy.stabilise.parquet"
    proc = subprocess.run([*LSF, "stabilise", str(capture), "--marker-map",
                           str(demo / "marker_map.csv"), "--out", str(st)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    truth, _ = read_table(capture.with_suffix(".truth.parquet"))
    shapes = [c[3:] for c in truth.columns if c.startswith("bs_")]
    coef = truth[["frame", "time_s", *(f"bs_{s}" for s in shapes)]].copy()
    coef["valid"] = True
    write_table(work / "SE_joy.parquet", coef, {"shapes": shapes, "rate": 200.0})
    return {"work": work, "demo": demo, "stabilised": st, "coefficients": work / "SE_joy.parquet",
            "truth": capture.with_suffix(".truth.parquet")}


def _export(take: dict[str, Path], out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*LSF, "export", str(take["coefficients"]), "--rig", str(take["demo"] / "rig"),
         "--cache-dir", str(take["work"] / "cache"), "--glb", str(out / "t.glb"),
         "--csv", str(out / "t.csv"), *extra],
        capture_output=True, text=True, timeout=300)


def test_head_rotation_follows_the_true_head_motion(take, tmp_path):
    from scipy.spatial.transform import Rotation

    st, _ = read_table(take["stabilised"])
    assert {"head_qx", "head_qy", "head_qz", "head_qw", "head_tx_mm"} <= set(st.columns)
    proc = _export(take, tmp_path, "--stabilised", str(take["stabilised"]),
                   "--marker-map", str(take["demo"] / "marker_map.csv"))
    assert proc.returncode == 0, proc.stderr
    assert "written as 0 (not in the rig): ['EyeLookDownLeft'" in proc.stderr
    header, sec, count, val = read_live_link(tmp_path / "t.csv")
    truth, _ = read_table(take["truth"])
    assert header == LLF_HEADER and (count == 61).all()
    t = truth["time_s"].to_numpy()
    np.testing.assert_allclose(np.diff(sec), 1 / 60, atol=1e-9)
    assert abs(sec[-1] - t[-1]) < 1 / 60 and val[:, :52].min() >= 0 and val[:, :52].max() <= 1
    # the demo turns the head by Ry(yaw) Rx(pitch) Rz(roll) in the avatar's axes: the
    # same convention, taken relative to the take's mean orientation
    head = Rotation.from_quat(truth[["head_qx", "head_qy", "head_qz", "head_qw"]].to_numpy())
    rel = (head.mean().inv() * head).as_euler("YXZ")
    want = np.column_stack([np.interp(sec, t, rel[:, j]) for j in range(3)])
    got = val[:, 52:55]
    assert np.degrees(np.ptp(want, axis=0)).min() > 3  # the head really moves
    assert np.degrees(np.abs(got - want).max()) < 1.5  # noise 0.5 mm on 4 head markers
    for j in range(3):
        assert np.corrcoef(got[:, j], want[:, j])[0, 1] > 0.95, LLF_HEADER[54 + j]


def test_without_the_stabilised_table_the_head_is_zero(take, tmp_path):
    proc = _export(take, tmp_path)
    assert proc.returncode == 0, proc.stderr
    _, _, _, val = read_live_link(tmp_path / "t.csv")
    assert (val[:, 52:] == 0).all()


def test_export_errors_are_one_line(take, tmp_path):
    proc = _export(take, tmp_path, "--stabilised", str(take["stabilised"]))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "--stabilised needs the take's marker map" in proc.stderr
    old = tmp_path / "old.parquet"  # a stabilise table written before it kept the transform
    st, meta = read_table(take["stabilised"])
    write_table(old, st.drop(columns=[c for c in st.columns if c.startswith("head_")]), meta)
    proc = _export(take, tmp_path, "--stabilised", str(old),
                   "--marker-map", str(take["demo"] / "marker_map.csv"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "no rigid transform columns" in proc.stderr and "rerun 'stabilise'" in proc.stderr
    assert not (tmp_path / "t.csv").exists() and not (tmp_path / "t.glb").exists()
