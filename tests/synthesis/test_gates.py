"""Quality gates on solve tables written as the solve stage writes them (issue 10 §5)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lsfcorpus.cli import main
from lsfcorpus.io.tables import write_table
from lsfcorpus.synthesis.gates import GateThresholds, gate_takes, take_gate_stats

SHAPES = ["jawOpen", "mouthSmile_L", "browDown_L", "eyeBlink_R"]
RATE = 100.0


def solve_table(path, residual_mm, n=200, coef=0.02, invalid=0, seed=0):
    """A solve-stage table: coefficients ``coef`` ± noise, per-frame residuals spread ±10 %
    evenly about ``residual_mm`` (so their median is ``residual_mm``), the first ``invalid``
    frames unsolved."""
    rng = np.random.default_rng(seed)
    cols = {"frame": np.arange(n), "time_s": np.arange(n) / RATE}
    X = np.clip(coef + 0.01 * rng.standard_normal((n, len(SHAPES))), 0, 1)
    X[:invalid] = np.nan
    for j, s in enumerate(SHAPES):
        cols[f"bs_{s}"] = X[:, j].astype(np.float32)
    res = residual_mm * (1 + 0.1 * rng.permutation(np.linspace(-1, 1, n)))
    res[:invalid] = np.nan
    cols["marker_rmse_mm"] = res
    cols["n_visible"] = np.full(n, 30, dtype=np.int32)
    cols["valid"] = np.arange(n) >= invalid
    meta = {"stage": "solve", "rate": RATE, "shapes": SHAPES, "units": "mm",
            "params": {"mode": "box"}}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_table(path, pd.DataFrame(cols), meta)
    return path


@pytest.fixture
def actor(tmp_path):
    """Four takes of one actor solved well (about 1 mm) and one at 88 mm: the no-head-marker
    study of issue 10 whose takes are each in their own head frame."""
    d = tmp_path / "results/solve/alice"
    tables = {
        "IE_joy": solve_table(d / "IE_joy.parquet", 1.0, seed=1),
        "IE_anger": solve_table(d / "IE_anger.parquet", 1.2, seed=2),
        "SE_joy": solve_table(d / "SE_joy.parquet", 0.9, seed=3),
        "SE_anger": solve_table(d / "SE_anger.parquet", 88.0, seed=4),
    }
    specs = [f"{t}:{t[:2]}:" for t in tables]
    return tmp_path, [str(p) for p in tables.values()], specs


def run_gate(capsys, tables, specs, out, *extra):
    capsys.readouterr()
    code = main(["gate", *tables, "--specs", *specs, "--out", str(out), *extra])
    return code, capsys.readouterr().err


def test_88mm_take_stops_with_one_line_naming_it(actor, capsys):
    tmp, tables, specs = actor
    out = tmp / "results/gates/alice.csv"
    code, err = run_gate(capsys, tables, specs, out)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("lsfcorpus gate: error: ")
    assert "results/solve/alice/SE_anger.parquet" in line and "alice/SE_anger" in line
    assert "median marker residual 88 mm > 5 mm (quality_gates.median_residual_mm)" in line
    assert "and > 3 x 1.00 mm (the actor's other takes" in line
    assert "quality_gates.median_residual_mm" in line
    assert "this take alone is off" in line and "head" in line  # the likely cause
    assert "on_fail: flag" in line  # how to keep going
    assert not out.exists()  # nothing for the corpus to read


def test_flag_mode_writes_the_table_with_the_take_flagged(actor, capsys):
    tmp, tables, specs = actor
    out = tmp / "results/gates/alice.csv"
    code, err = run_gate(capsys, tables, specs, out, "--on-fail", "flag")
    assert code == 0, err
    assert "warning: flagged alice/SE_anger" in err
    df = pd.read_csv(out, dtype={"quality_flag": str}).set_index("take")
    assert df.loc["SE_anger", "quality_flag"] == (
        "median_residual_mm;actor_median_factor;p95_residual_mm"
    )
    assert not df.loc["SE_anger", "passed"]
    assert df.loc[["IE_joy", "IE_anger", "SE_joy"], "passed"].all()
    assert df.loc[["IE_joy", "IE_anger", "SE_joy"], "quality_flag"].isna().all()
    assert df.loc["SE_anger", "median_residual_mm"] == pytest.approx(88.0)
    assert df.loc["SE_anger", "actor_median_residual_mm"] == pytest.approx(1.0)  # of 0.9 1 1.2
    assert (df["mode"] == "box").all()


def test_thresholds_are_options_and_off_disables(actor, capsys):
    tmp, tables, specs = actor
    out = tmp / "g.csv"
    # 88 mm passes once every residual gate is off or above it.
    code, err = run_gate(capsys, tables, specs, out, "--median-residual-mm", "100",
                         "--actor-median-factor", "off", "--p95-residual-mm", "off")
    assert code == 0, err
    assert pd.read_csv(out)["passed"].all()
    code, err = run_gate(capsys, tables[:3], specs[:3], out, "--median-residual-mm", "0.5")
    assert code == 2 and "every take of this actor is off" in err and "units" in err


def test_relative_gate_and_invalid_fraction():
    t = GateThresholds()
    base = dict(p95_residual_mm=2.0, invalid_fraction=0.0, neutral_coef_sum=np.nan,
                neutral_coef_mean=np.nan, n_neutral_frames=0, n_frames=100, n_valid=100,
                mode="")
    stats = [
        {"actor": "a", "take": "x", "median_residual_mm": 1.5, **base},
        {"actor": "a", "take": "y", "median_residual_mm": 1.6, **base},
        {"actor": "a", "take": "z", "median_residual_mm": 4.9, **base},  # < 5 mm, > 3 x 1.55
        {"actor": "b", "take": "x", "median_residual_mm": 2.9, **base},  # actor b: under 3x1
        {"actor": "b", "take": "y", "median_residual_mm": 0.2, **base},
        {"actor": "c", "take": "x", "median_residual_mm": 1.0,
         **{**base, "invalid_fraction": 0.8}},
    ]
    g = gate_takes(stats, t).set_index(["actor", "take"])
    assert g.loc[("a", "z"), "quality_flag"] == "actor_median_factor"
    assert g.loc[("a", "x"), "passed"] and g.loc[("a", "y"), "passed"]
    # The floor: 2.9 mm is not 3x the other take's 0.2 mm once that is raised to 1 mm.
    assert g.loc[("b", "x"), "passed"] and g.loc[("b", "y"), "passed"]
    assert g.loc[("c", "x"), "quality_flag"] == "invalid_fraction"
    assert "marker map's labels" in g.loc[("c", "x"), "cause"]


def test_neutral_take_coefficients_are_gated(tmp_path, capsys):
    """Every frame of the actor's neutral take is a neutral frame: solved at 0.8 per shape
    there, the face never rests and the take fails; at 0.02 it passes."""
    d = tmp_path / "results/solve/bob"
    ok = solve_table(d / "IE_joy.parquet", 1.0)
    bad = solve_table(d / "neutral.parquet", 1.0, coef=0.8)
    code, err = run_gate(capsys, [str(ok), str(bad)], ["IE_joy:IE:", "neutral:other:"],
                         tmp_path / "g.csv")
    assert code == 2 and "bob/neutral" in err
    assert "mean coefficient per shape on neutral frames 0.8" in err and "> 0.5" in err
    s = take_gate_stats("bob", "neutral", np.full((10, 4), 0.02), np.ones(10),
                        np.ones(10, bool), np.ones(10, bool))
    assert s["neutral_coef_sum"] == pytest.approx(0.08) and s["n_neutral_frames"] == 10
    assert gate_takes([s], GateThresholds())["passed"].all()


def test_annotated_neutral_frames(tmp_path, capsys):
    """Frames manually labelled neutral (a CSV annotation) are the neutral frames."""
    d = tmp_path / "results/solve/carol"
    path = solve_table(d / "IE_joy.parquet", 1.0, coef=0.02)
    ann = tmp_path / "IE_joy.csv"
    ann.write_text("start_s,end_s,label\n0.0,0.5,neutral\n0.5,2.0,joy\n")
    out = tmp_path / "g.csv"
    code, err = run_gate(capsys, [str(path)], [f"IE_joy:IE:{ann}"], out, "--labels", "joy",
                         "neutral")
    assert code == 0, err
    row = pd.read_csv(out).iloc[0]
    assert row["n_neutral_frames"] == 50
    assert 0.04 < row["neutral_coef_sum"] < 0.15


def test_no_neutral_frames_is_said_and_that_gate_passes(actor, capsys):
    """A synthesis-only study (no annotation, no neutral take): the neutral-coefficient gate
    has no frames; the table says 0 and the log says why it passed."""
    tmp, tables, specs = actor
    out = tmp / "results/gates/alice.csv"
    code, err = run_gate(capsys, tables[:3], specs[:3], out, "--actor", "alice")
    assert code == 0, err
    table = pd.read_csv(out)
    assert (table["n_neutral_frames"] == 0).all() and table["neutral_coef_sum"].isna().all()
    assert table["passed"].all()
    assert "[gate] warning: alice: no neutral frames (no take named 'neutral', no frame " \
           "annotated 'neutral')" in err
