"""One take, one command (issue 11 §5): ``lsfcorpus synthesise`` runs the synthesis chain and
gives what the per-stage commands give, plus the .glb, the ARKit CSV and a contact sheet."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.cli import build_parser, main
from lsfcorpus.cli.synthesis import _solve_inputs
from lsfcorpus.demo.captures import generate_demo
from lsfcorpus.io.tables import read_table
from lsfcorpus.synthesis.quality import MARKER_COLUMNS, marker_quality

#: A small strengths search: the test is of the chain, not of the search.
CV = ["--folds", "3", "--frames", "120", "--temporal-frames", "150"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """A one-actor demo with short takes (SE_joy: about 200 frames)."""
    out = tmp_path_factory.mktemp("chain") / "demo"
    generate_demo(out, seed=11, n_actors=1, emotions=("joy", "anger"), duration_scale=0.15,
                  progress=False)
    return out


def _rig(demo: Path, tmp: Path) -> list[str]:
    return ["--rig", str(demo / "rig"), "--cache-dir", str(tmp / "cache")]


def test_synthesise_writes_the_take_like_the_workflow(demo, tmp_path):
    take = demo / "captures" / "actor01" / "SE_joy.c3d"
    out = tmp_path / "quick"
    cmd = [sys.executable, "-m", "lsfcorpus", "synthesise", str(take), *_rig(demo, tmp_path),
           "--marker-map", str(demo / "marker_map.csv"), "--out", str(out), *CV]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    # One progress line per stage, in the chain's order, then the gates' numbers.
    order = ["head-frame:", "stabilise:", "neutral:", "retarget:", "strengths:", "solve:",
             "gates:"]
    at = [err.index(f"[synthesise] {s}") for s in order]
    assert at == sorted(at)
    assert "gates: median residual" in err and ": pass" in err
    assert proc.stdout == ""
    assert sorted(p.name for p in out.iterdir()) == [
        "SE_joy.arkit.csv", "SE_joy.contact.png", "SE_joy.glb", "SE_joy.parquet"]

    df, meta = read_table(out / "SE_joy.parquet")
    n = len(df)
    assert n > 150 and meta["stage"] == "solve" and meta["params"]["mode"] == "temporal"
    assert meta["strengths"]["chosen_by"] == "cv"
    assert meta["chain"]["rigid_from"] == "head markers"
    names = [f"bs_{s}" for s in meta["shapes"]]
    X = df[names].to_numpy(float)
    assert df["valid"].all() and np.isfinite(X).all()
    # The demo has ground truth: the solve follows it.
    truth = pd.read_parquet(demo / "captures" / "actor01" / "SE_joy.truth.parquet")
    rmse = float(np.sqrt(np.mean((X - truth[names].to_numpy(float)) ** 2)))
    assert rmse < 0.1, rmse
    assert np.median(df["marker_rmse_mm"]) < 2.5

    # The same columns and types as the workflow's solve tables (the per-stage commands).
    st, neu, rt, gram = (tmp_path / n for n in ("st.parquet", "n.json", "rt.parquet", "g.npz"))
    rig, mmap = _rig(demo, tmp_path), ["--marker-map", str(demo / "marker_map.csv")]
    assert main(["stabilise", str(take), *mmap, "--out", str(st)]) == 0
    assert main(["neutral", str(st), "--specs", "SE_joy:other:", "--out", str(neu)]) == 0
    assert main(["retarget", str(st), "--neutral", str(neu), *rig, *mmap, "--out", str(rt)]) == 0
    assert main(["thinshell", *rig, *mmap, "--out", str(gram)]) == 0
    fixed = ["--tikhonov", str(meta["params"]["tikhonov"]), "--l1", str(meta["params"]["l1"]),
             "--temporal-s", str(meta["params"]["temporal_s"])]
    staged = tmp_path / "solve.parquet"
    solve_args = ["solve", str(rt), "--gram", str(gram), *rig, *mmap, *fixed]
    assert main([*solve_args, "--out", str(staged)]) == 0
    # A solve job imports what it uses: none of plotting or of the training stacks (issue 27).
    heavy = ("matplotlib", "pandas.plotting._matplotlib", "hmmlearn", "sklearn", "scipy.stats")
    probe = (f"import sys\nfrom lsfcorpus.cli import main\n"
             f"rc = main({[*solve_args, '--out', str(tmp_path / 'probe.parquet')]!r})\n"
             f"print(rc, sorted(m for m in {heavy!r} if m in sys.modules))")
    probed = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            timeout=600)
    assert probed.stdout.split("\n")[-2] == "0 []", probed.stdout + probed.stderr
    ref, ref_meta = read_table(staged)
    assert list(ref.columns) == list(df.columns)
    assert dict(ref.dtypes.astype(str)) == dict(df.dtypes.astype(str))
    assert ref_meta["params"] == meta["params"]
    # The chain is those stages: the same coefficients.
    assert np.allclose(ref[names].to_numpy(float), X, atol=1e-5)
    assert read_table(rt)[1]["kernel"] == "cubic"  # the default, recorded
    tps_rt = tmp_path / "rt_tps.parquet"
    assert main(["retarget", str(st), "--neutral", str(neu), *rig, *mmap, "--kernel",
                 "thin_plate_spline", "--out", str(tps_rt)]) == 0
    c_df, c_meta = read_table(tps_rt)
    assert c_meta["kernel"] == "thin_plate_spline"
    moved = np.abs(c_df.drop(columns=["frame", "time_s"]).to_numpy()
                   - read_table(rt)[0].drop(columns=["frame", "time_s"]).to_numpy())
    assert 1e-3 < np.nanmax(moved) < 2.0  # the same markers, carried over a little differently
    # quality retargets the take with the other kernel than its table's: run on each kernel's
    # table, each one's extra row is the other's default row.
    truth_path = demo / "captures" / "actor01" / "SE_joy.truth.parquet"
    rows = {}
    for kernel, table in (("thin_plate_spline", tps_rt), ("cubic", rt)):
        qcsv = tmp_path / f"q_{kernel}.csv"
        mcsv = tmp_path / f"m_{kernel}.csv"
        assert main(["quality", str(table), "--gram", str(gram), *rig, *mmap, "--mode", "sparse",
                     "--tikhonov", "0.01", "--l1", "0.001", "--truth", str(truth_path),
                     "--stabilised", str(st), "--neutral-pose", str(neu), "--out", str(qcsv),
                     "--peak-out", str(tmp_path / f"q_{kernel}.json"),
                     "--markers-out", str(mcsv)]) == 0
        rows[kernel] = pd.read_csv(qcsv).set_index("mode")
        # Per marker: the default mode's residual distances, pooled per frame they give the
        # table's marker residual; every face marker of the map, seen in most frames.
        per = pd.read_csv(mcsv)
        assert list(per.columns) == ["actor", "take", *MARKER_COLUMNS]
        assert len(per) == len(pd.read_csv(demo / "marker_map.csv").query("role == 'face'"))
        assert (per["median_mm"] <= per["p95_mm"]).all() and per["visible_fraction"].min() > 0.5
    # The cubic table's: exactly marker_quality of the default mode's own solve.
    same = tmp_path / "same.parquet"
    assert main(["solve", str(rt), "--gram", str(gram), *rig, *mmap, "--mode", "sparse",
                 "--tikhonov", "0.01", "--l1", "0.001", "--out", str(same)]) == 0
    ns = build_parser().parse_args(["quality", str(rt), "--gram", str(gram), *rig, *mmap,
                                    "--out", "-", "--peak-out", "-"])
    _, _, rig_obj, mm, _, targets, rest, basis = _solve_inputs(ns)  # as quality reads them
    coef = read_table(same)[0][[f"bs_{n}" for n in rig_obj.shape_names]].to_numpy(float)
    want = marker_quality(list(mm.markers), coef, targets, rest, basis)
    np.testing.assert_allclose(per[["median_mm", "p95_mm", "visible_fraction"]].to_numpy(float),
                               want[["median_mm", "p95_mm", "visible_fraction"]].to_numpy(float),
                               rtol=1e-4, atol=1e-6)
    assert list(per["marker"]) == list(want["marker"])
    cols = ["marker_residual_mm", "coef_rmse", "cardinality"]
    tps, cub = rows["thin_plate_spline"], rows["cubic"]
    np.testing.assert_allclose(tps.loc["sparse, cubic retarget", cols].to_numpy(float),
                               cub.loc["sparse", cols].to_numpy(float), rtol=1e-5)
    np.testing.assert_allclose(cub.loc["sparse, thin_plate_spline retarget", cols].to_numpy(float),
                               tps.loc["sparse", cols].to_numpy(float), rtol=1e-5)
    assert not np.allclose(tps.loc["sparse", cols].to_numpy(float),
                           cub.loc["sparse", cols].to_numpy(float), rtol=1e-5)
    # Half of the pair is an error that names the fix.
    assert main(["quality", str(rt), "--gram", str(gram), *rig, *mmap, "--mode", "sparse",
                 "--stabilised", str(st), "--out", str(tmp_path / "x.csv"),
                 "--peak-out", str(tmp_path / "x.json")]) == 2

    # The strengths stage under the one-standard-error rule: recorded in its file and in the
    # solve table that reads it; sparser than (or as sparse as) the lowest-error choice.
    sj = tmp_path / "strengths.json"
    assert main(["strengths", str(rt), *rig, *mmap, "--mode", "sparse", "--cv-rule", "one_se",
                 "--folds", "3", "--frames", "120", "--out", str(sj)]) == 0
    doc = json.loads(sj.read_text())
    assert doc["rule"] == "one_se" and doc["cv_error_min_mm"] <= doc["cv_error_mm"]
    assert doc["l1"] >= meta["strengths"]["l1"] and meta["strengths"]["rule"] == "min"
    sparse = tmp_path / "sparse.parquet"
    assert main(["solve", str(rt), "--gram", str(gram), *rig, *mmap, "--mode", "sparse",
                 "--strengths", str(sj), "--out", str(sparse)]) == 0
    s_meta = read_table(sparse)[1]
    assert s_meta["strengths"]["rule"] == "one_se" and s_meta["params"]["l1"] == doc["l1"]

    import pygltflib

    glb = pygltflib.GLTF2().load(str(out / "SE_joy.glb"))
    assert len(glb.meshes[0].primitives[0].targets) == len(meta["shapes"])
    assert glb.accessors[glb.animations[0].samplers[0].input].count == n
    arkit = pd.read_csv(out / "SE_joy.arkit.csv")
    # Live Link Face layout: 60 fps over the take's duration, 61 values, head from the fit
    assert len(arkit) == int(np.floor(df["time_s"].iloc[-1] * 60 + 1e-6)) + 1
    assert arkit.columns[:2].tolist() == ["Timecode", "BlendShapeCount"]
    assert arkit.shape[1] == 63 and (arkit["BlendShapeCount"] == 61).all()
    head = arkit[["HeadYaw", "HeadPitch", "HeadRoll"]].to_numpy()
    assert np.isfinite(head).all() and np.abs(head).max() < np.pi / 2
    png = (out / "SE_joy.contact.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    assert width > 3 * height  # a strip of frames


def test_synthesise_fixed_strengths_and_bad_input(demo, tmp_path, capsys):
    take = demo / "captures" / "actor01" / "SE_anger.c3d"
    args = ["synthesise", str(take), *_rig(demo, tmp_path), "--marker-map",
            str(demo / "marker_map.csv"), "--out", str(tmp_path / "q"), "--contact-frames", "0"]
    assert main([*args, "--tikhonov", "0.01", "--l1", "0.001", "--temporal-s", "0.01",
                 "--folds", "3", "--frames", "100", "--temporal-frames", "100"]) == 0
    _, meta = read_table(tmp_path / "q" / "SE_anger.parquet")
    s = meta["strengths"]
    assert (s["tikhonov"], s["l1"], s["temporal_s"], s["chosen_by"]) == (0.01, 0.001, 0.01,
                                                                         "config")
    assert np.isfinite(s["cv_error_mm"])  # fixed, and still measured
    assert not (tmp_path / "q" / "SE_anger.contact.png").exists()
    # A gate over its limit is reported, not fatal (a quick look).
    capsys.readouterr()
    assert main([*args, "--mode", "sparse", "--tikhonov", "0.01", "--l1", "0",
                 "--median-residual-mm", "0.01"]) == 0
    err = capsys.readouterr().err
    assert "gates: median residual" in err and "FAIL" in err
    assert "warning: SE_anger/SE_anger: median marker residual" in err
    # A marker map whose labels the capture lacks: one line, exit 2.
    bad = tmp_path / "bad_map.csv"
    bad.write_text((demo / "marker_map.csv").read_text().replace("forehead_L", "forehead_X"))
    capsys.readouterr()
    assert main([*args[:-4], "--marker-map", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lsfcorpus synthesise: error: ")
    assert "forehead_X" in err[0] and "Fix:" in err[0]
    # The rig read in the wrong units: the retarget stage's units check, one line, exit 2.
    assert main([*args, "--rig-units", "mm"]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # progress lines, then the error
    assert sum("error" in line for line in err) == 1 and "Traceback" not in "".join(err)
    assert err[-1].startswith(f"lsfcorpus synthesise: error: {take}: units: the face is")
    assert "about 10x too large" in err[-1] and "set rig_units: cm" in err[-1]


def test_neutral_specs_take_without_type(demo, tmp_path, capsys):
    """``--specs singing_01`` (no type, no annotation) works; a spec without a take is the
    one-line error."""
    st, neu = tmp_path / "st.parquet", tmp_path / "n.json"
    take = demo / "captures" / "actor01" / "IE_joy.c3d"
    mmap = ["--marker-map", str(demo / "marker_map.csv")]
    assert main(["stabilise", str(take), *mmap, "--out", str(st)]) == 0
    assert main(["neutral", str(st), "--specs", "singing_01", "--out", str(neu)]) == 0
    assert neu.read_text().count('"quietest-frames"') == 1
    capsys.readouterr()
    cmd = [sys.executable, "-m", "lsfcorpus", "neutral", str(st), "--specs", ":IE:",
           "--out", str(tmp_path / "m.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--specs: ':IE:' names no take" in lines[0]
    assert "Traceback" not in proc.stderr and not (tmp_path / "m.json").exists()
