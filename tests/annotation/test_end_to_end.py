"""The whole annotation wing on synthetic emotion-like takes: IE segmentation, class models,
composite, Viterbi labels, discriminative annotator, both protocols, evaluation files.

Model sizes are reduced for test speed (the paper's 3x20 / 5x20 are the library defaults);
the thresholds are "far above chance", not tuned figures.
"""

from __future__ import annotations

import json

import numpy as np
from synth_annotation import EMOTIONS, make_corpus

from lsfcorpus.annotation.composite import build_composite, neutral_class
from lsfcorpus.annotation.decode import annotate
from lsfcorpus.annotation.discriminative import annotate_discriminative, train_discriminative
from lsfcorpus.annotation.evaluate import evaluate
from lsfcorpus.annotation.features import fit_feature_scaler, split_runs
from lsfcorpus.annotation.segment import score_segmentation, segment_take
from lsfcorpus.annotation.train import train_class_model
from lsfcorpus.report.evaluation import write_evaluation


def train_annotators(ie, segs):
    scaler = fit_feature_scaler([t.X for t in ie])
    seqs: dict[str, list[np.ndarray]] = {}
    labels = []
    for t, s in zip(ie, segs, strict=True):
        F = scaler.transform(t.X)
        seqs.setdefault(t.emotion, []).extend(split_runs(F, s.phase == "peak"))
        seqs.setdefault(neutral_class(t.emotion), []).extend(split_runs(F, s.phase == "neutral"))
        labels.append(np.array([t.emotion if p == "peak" else "neutral" if p == "neutral"
                                else None for p in s.phase], dtype=object))
    models = {}
    for name in [*EMOTIONS, *(neutral_class(e) for e in EMOTIONS)]:
        res = train_class_model(seqs[name], n_states=2, n_mix=2, seeds=(0,), n_iter=25,
                                frame_step=2, class_name=name)
        assert np.isfinite(res.log_likelihood)
        models[name] = res.model
    comp = build_composite(models, prob_out=0.01, scaler=scaler, frame_step=2)
    disc = train_discriminative([t.X for t in ie], labels, frame_step=2)
    return comp, disc


def test_pipeline_pooled_and_leave_one_actor_out(tmp_path):
    takes = make_corpus(seed=11, actors=2, reps=3)
    ie = [t for t in takes if t.kind == "IE"]
    se = [t for t in takes if t.kind == "SE"]
    segs = [segment_take(t.X, n_states=3, n_mix=2, seed=0, n_iter=25, frame_step=2)
            for t in ie]
    seg_acc = [score_segmentation(s.phase, t.manual, t.rate)["accuracy"]
               for s, t in zip(segs, ie, strict=True)]
    assert np.median(seg_acc) > 0.9

    records = []
    pooled = train_annotators(ie, segs)
    for t in se:
        for name, ann in (("hmm", annotate(pooled[0], t.X)),
                          ("discriminative", annotate_discriminative(pooled[1], t.X))):
            records.append({"protocol": "pooled", "annotator": name, "actor": t.actor,
                            "take": f"{t.actor}_{t.emotion}", "true": t.manual,
                            "pred": ann.label, "rate": t.rate})
    for held in ("A0", "A1"):
        keep = [i for i, t in enumerate(ie) if t.actor != held]
        comp, disc = train_annotators([ie[i] for i in keep], [segs[i] for i in keep])
        for t in (t for t in se if t.actor == held):
            for name, ann in (("hmm", annotate(comp, t.X)),
                              ("discriminative", annotate_discriminative(disc, t.X))):
                records.append({"protocol": "leave-one-actor-out", "annotator": name,
                                "actor": t.actor, "take": f"{t.actor}_{t.emotion}",
                                "true": t.manual, "pred": ann.label, "rate": t.rate})
    result = evaluate(records)
    true = np.concatenate([t.manual for t in se])
    known = true[[v is not None for v in true]]
    _, counts = np.unique(known.astype(str), return_counts=True)
    majority = counts.max() / counts.sum()
    pooled_hmm = result["results"]["pooled"]["hmm"]["frame"]
    assert pooled_hmm["accuracy"] > max(0.6, majority + 0.2)
    assert pooled_hmm["n_pred_none"] == 5 * len(se)  # 5 NaN frames per SE take, unlabelled
    assert result["results"]["pooled"]["discriminative"]["frame"]["accuracy"] > 0.85
    for ann in ("hmm", "discriminative"):
        r = result["results"]["leave-one-actor-out"][ann]
        assert r["frame"]["accuracy"] > majority  # reported, whatever it is
        assert r["n_takes"] == len(se)
    files = write_evaluation(result, tmp_path / "results" / "evaluation",
                             tmp_path / "reports" / "metrics.json")
    assert len(files) == 1 + 4 * 6 + 1
    metrics = json.loads((tmp_path / "reports" / "metrics.json").read_text())
    assert set(metrics["results"]) == {"pooled", "leave-one-actor-out"}
