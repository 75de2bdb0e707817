"""`lsfcorpus calibrate` and `annotate --calibration` on real files (issue 14, 4)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
from synth_annotation import EMOTIONS, make_corpus

from lsfcorpus.annotation.composite import build_composite, neutral_class
from lsfcorpus.annotation.discriminative import train_discriminative
from lsfcorpus.annotation.durations import learn_durations
from lsfcorpus.annotation.features import fit_feature_scaler, split_runs
from lsfcorpus.annotation.persist import save_model
from lsfcorpus.annotation.train import train_class_model
from lsfcorpus.io.tables import read_table, write_table

RUN = [sys.executable, "-m", "lsfcorpus"]


def _solve_table(path, X, rate):
    shapes = [f"s{i}" for i in range(X.shape[1])]
    write_table(path, pd.DataFrame({f"bs_{s}": X[:, i] for i, s in enumerate(shapes)}),
                {"rate": rate, "shapes": shapes})


def test_calibrate_then_annotate(tmp_path):
    takes = make_corpus(seed=5, actors=2, reps=2, nan_runs=False)
    train = [t for t in takes if t.kind == "IE" and t.actor == "A0"]
    held = [t for t in takes if t.kind == "IE" and t.actor == "A1"]
    sc = fit_feature_scaler([t.X for t in train])
    seqs: dict[str, list] = {}
    for t in train:
        F = sc.transform(t.X)
        seqs.setdefault(t.emotion, []).extend(split_runs(F, t.manual == t.emotion))
        seqs.setdefault(neutral_class(t.emotion), []).extend(split_runs(F, t.manual == "neutral"))
    models = {n: train_class_model(seqs[n], n_states=2, n_mix=1, seeds=(0,), n_iter=10,
                                   class_name=n).model
              for n in [*EMOTIONS, *(neutral_class(e) for e in EMOTIONS)]}
    dur = learn_durations({lab: [1.0] for lab in [*EMOTIONS, "neutral"]}, 50.0)
    save_model(tmp_path / "c.npz", build_composite(models, scaler=sc, decoding="duration",
                                                   durations=dur))
    save_model(tmp_path / "d.npz", train_discriminative([t.X for t in train],
                                                        [t.manual for t in train], scaler=sc,
                                                        decoding="duration", durations=dur))
    coefs, segs = [], []
    for t in held:
        c, s = tmp_path / f"{t.emotion}.parquet", tmp_path / f"seg_{t.emotion}.parquet"
        _solve_table(c, t.X, t.rate)
        write_table(s, pd.DataFrame({"phase": np.full(len(t.X), "transition", dtype=object),
                                     "label_manual": t.manual}),
                    {"rate": t.rate, "emotion": t.emotion})
        coefs.append(c)
        segs.append(s)
    p = subprocess.run([*RUN, "calibrate", "--composite", tmp_path / "c.npz",
                        "--discriminative", tmp_path / "d.npz", "--coefficients", *coefs,
                        "--segments", *segs, "--out", tmp_path / "cal.json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    cal = json.loads((tmp_path / "cal.json").read_text())
    assert cal["n_frames"] > 1000 and cal["fitted_on"] == "held-out IE takes"
    t_hmm = cal["temperature"]["hmm"]
    assert cal["nll"]["hmm"][str(float(t_hmm))] <= cal["nll"]["hmm"]["1.0"]
    p = subprocess.run([*RUN, "calibrate", "--composite", tmp_path / "c.npz",
                        "--discriminative", tmp_path / "d.npz", "--from", tmp_path / "cal.json",
                        "--out", tmp_path / "pooled.json"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    pooled = json.loads((tmp_path / "pooled.json").read_text())
    assert pooled["temperature"]["hmm"] == t_hmm
    for name in ("hmm", "discriminative"):  # the review tier, chosen on the held-out frames
        rev = cal["review"][name]
        assert rev["fitted"]["fraction"] <= 0.15 and rev["fitted"]["n_frames"] > 1000
        assert pooled["review"][name]["threshold"] == rev["threshold"]
    out = {}
    for name, extra in (("raw", []), ("cal", ["--calibration", tmp_path / "cal.json"])):
        p = subprocess.run([*RUN, "annotate", coefs[0], "--composite", tmp_path / "c.npz",
                            "--discriminative", tmp_path / "d.npz", "--labels", *EMOTIONS,
                            "neutral", "--out", tmp_path / f"{name}.parquet", *extra],
                           capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        out[name] = read_table(tmp_path / f"{name}.parquet")
    raw, cal_ann = out["raw"][0], out["cal"][0]
    assert (raw["label_hmm"] == cal_ann["label_hmm"]).all()  # calibration keeps the labels
    assert "review_hmm" not in raw  # uncalibrated: no review model
    thr = out["cal"][1]["review_below"]["hmm"]
    assert thr == cal["review"]["hmm"]["threshold"]
    flagged = cal_ann["review_hmm"].to_numpy(bool)
    assert (cal_ann["review_confidence_hmm"][flagged] < thr).all()
    assert flagged.mean() <= 0.15 + 1e-9  # at most review-fraction of the take's frames
    assert cal_ann["review_disc"].dtype == bool
    assert out["cal"][1]["temperature"]["hmm"] == t_hmm
    if t_hmm > 1:
        assert cal_ann["confidence_hmm"].mean() < raw["confidence_hmm"].mean()
    p = subprocess.run([*RUN, "annotate", coefs[0], "--composite", tmp_path / "c.npz",
                        "--discriminative", tmp_path / "d.npz", "--labels", *EMOTIONS,
                        "neutral", "--calibration", segs[0], "--out", tmp_path / "bad.parquet"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not a calibration file" in p.stderr
