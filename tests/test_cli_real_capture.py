"""The real vendor capture through the command line, as a user would run it (issue 3 §8):
map-markers proposes a map onto the ICT rig, then stabilise, neutral, thinshell, retarget and
solve give coefficients for all 3,000 frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lsfcorpus.cli import main
from lsfcorpus.io.tables import read_table

pytestmark = pytest.mark.shared


def test_facial_sing_onto_ict_through_the_cli(shared_dir, tmp_path, capsys):
    capture = shared_dir / "data" / "real-captures" / "Facial-Sing.c3d"
    rig = ["--rig", str(shared_dir / "data" / "ict-facekit"), "--rig-neutral",
           "generic_neutral_mesh.obj", "--rig-units", "cm", "--cache-dir", str(tmp_path / "cache")]
    mmap = tmp_path / "marker_map.csv"
    assert main(["map-markers", str(capture), *rig, "--out", str(mmap)]) == 0
    lines = mmap.read_text().splitlines()
    assert lines[0] == "marker,vertex,role,distance_mm,rigid_spread_mm" and len(lines) == 38
    assert sum(",head," in line for line in lines) == 6  # 37 kept slots, 6 on the head
    # Issue 10 §4: root-5/6 follow the mouth; map-markers says so and marks them.
    err = capsys.readouterr().err
    assert "head marker root-5 is not rigid" in err and "head marker root-6 is not rigid" in err
    assert sum("is not rigid" in line for line in err.splitlines()) == 2
    spread = {ln.split(",")[0]: ln.split(",")[4] for ln in lines[1:] if ",head," in ln}
    assert all(float(spread[f"root-{k}"]) > 2.5 for k in (5, 6))
    assert all(float(spread[f"root-{k}"]) < 2.5 for k in (1, 2, 3, 4))
    st, neutral = tmp_path / "st.parquet", tmp_path / "neutral.json"
    assert main(["stabilise", str(capture), "--marker-map", str(mmap), "--out", str(st)]) == 0
    df, meta = read_table(st)
    assert meta["rigid_from"] == "head markers" and len(df) == 3000
    assert meta["rigid_markers"] == [f"root-{k}" for k in range(1, 5)]
    assert meta["rigid_dropped"] == ["root-5", "root-6"]
    assert np.nanmedian(df["rigid_residual_mm"]) < 0.5  # from ~130 mm of head motion
    assert main(["neutral", str(st), "--specs", "Facial-Sing:other:", "--out", str(neutral)]) == 0
    gram, rt, coef = tmp_path / "g.npz", tmp_path / "rt.parquet", tmp_path / "coef.parquet"
    assert main(["thinshell", *rig, "--marker-map", str(mmap), "--out", str(gram)]) == 0
    assert main(["retarget", str(st), "--neutral", str(neutral), *rig, "--marker-map",
                 str(mmap), "--out", str(rt)]) == 0
    assert main(["solve", str(rt), "--gram", str(gram), *rig, "--marker-map", str(mmap),
                 "--out", str(coef)]) == 0
    out, meta = read_table(coef)
    X = out[[f"bs_{s}" for s in meta["shapes"]]].to_numpy()
    assert len(meta["shapes"]) == 53 and X.shape == (3000, 53)
    assert out["valid"].all() and np.isfinite(X).all()
    assert np.median(out["marker_rmse_mm"]) < 5.0
    assert Path(coef).stat().st_size > 0


def test_facial_sing_map_check_and_one_take_synthesis(shared_dir, tmp_path):
    """Issue 11 §5-6 on the real capture: map-markers' check table and picture, then
    ``lsfcorpus synthesise`` in a subprocess writes the coefficients, .glb, ARKit CSV and
    contact sheet of all 3,000 frames."""
    import subprocess
    import sys

    import pandas as pd

    capture = shared_dir / "data" / "real-captures" / "Facial-Sing.c3d"
    rig = ["--rig", str(shared_dir / "data" / "ict-facekit"), "--rig-neutral",
           "generic_neutral_mesh.obj", "--rig-units", "cm", "--cache-dir", str(tmp_path / "cache")]
    mmap = tmp_path / "marker_map.csv"
    lsf = [sys.executable, "-m", "lsfcorpus"]
    proc = subprocess.run([*lsf, "map-markers", str(capture), *rig, "--out", str(mmap)],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr
    table = pd.read_csv(tmp_path / "marker_map.report.csv")
    assert len(table) == 38  # 37 mapped, Unlabeled1 dropped (seen in 1% of frames)
    assert table.iloc[-1]["marker"] == "Unlabeled1" and "dropped" in table.iloc[-1]["check"]
    # The right way up (the up/front prior): no head marker inside the avatar, no warning.
    assert not table["check"].str.contains("inside the avatar|warning").any()
    assert "warning: alignment" not in proc.stderr
    head = table[table["role"] == "head"].set_index("marker")
    assert head.loc[["root-5", "root-6"], "rigid"].eq(False).all()
    assert head.loc[[f"root-{k}" for k in range(1, 5)], "rigid"].all()
    assert (tmp_path / "marker_map.png").stat().st_size > 50_000

    out = tmp_path / "quick"
    proc = subprocess.run([*lsf, "synthesise", str(capture), *rig, "--marker-map", str(mmap),
                           "--out", str(out), "--folds", "3", "--frames", "300",
                           "--temporal-frames", "300"],
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr
    assert "[synthesise] gates: median residual" in proc.stderr
    assert "head-frame: 4 rigid markers (head markers: root-1, root-2, root-3, root-4)" \
        in proc.stderr
    df, meta = read_table(out / "Facial-Sing.parquet")
    X = df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy()
    assert X.shape == (3000, 53) and df["valid"].all() and np.isfinite(X).all()
    assert np.median(df["marker_rmse_mm"]) < 5.0
    assert meta["chain"]["rigid_dropped"] == ["root-5", "root-6"]
    arkit = pd.read_csv(out / "Facial-Sing.arkit.csv")  # 60 fps over the take
    assert len(arkit) == int(np.floor(df["time_s"].iloc[-1] * 60 + 1e-6)) + 1
    assert arkit.shape[1] == 63
    assert (out / "Facial-Sing.glb").stat().st_size > 1_000_000
    assert (out / "Facial-Sing.contact.png").read_bytes()[:4] == b"\x89PNG"
