"""Annotation stages: segment, train, composite, train-discriminative, annotate, evaluate."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lsfcorpus.cli import naming, progress
from lsfcorpus.errors import InputError

if TYPE_CHECKING:
    from lsfcorpus.annotation.features import FeatureScaler
    from lsfcorpus.annotation.train import TrainResult


def register(sub: argparse._SubParsersAction) -> None:
    """Add the annotation sub-commands."""
    p = sub.add_parser("segment", help="3-state GMM-HMM segmentation of one IE take")
    p.add_argument("coefficients", help="solve table of an IE take")
    p.add_argument("--emotion", required=True)
    p.add_argument("--annotation", default=None, help="manual annotation (.eaf or .csv)")
    p.add_argument("--tier", default="emotion")
    p.add_argument(
        "--labels", nargs="+", default=None, help="allowed manual labels (checked when given)"
    )
    p.add_argument("--n-states", type=int, default=3)
    p.add_argument("--n-mix", type=int, default=20)
    p.add_argument("--n-iter", type=int, default=30)
    p.add_argument("--seed", type=int, default=2016)
    p.add_argument("--smooth-s", type=float, default=0.02)
    p.add_argument("--min-duration-s", type=float, default=0.1)
    p.add_argument("--dwell-s", type=float, default=1.0)
    p.add_argument("--dwell-prior-s", type=float, default=0.0)
    p.add_argument("--boundary-tolerance-s", type=float, default=0.2)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("features", help="fit the feature scaler of a model set")
    p.add_argument("--coefficients", nargs="+", required=True, help="solve tables of IE takes")
    p.add_argument("--no-standardise", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_features)

    p = sub.add_parser(
        "train", help="train class GMM-HMMs (an emotion and/or neutral_<emotion>)"
    )
    p.add_argument(
        "--class",
        dest="cls",
        nargs="+",
        required=True,
        help="classes to train; they share one read of the training data",
    )
    _training_inputs(p)
    p.add_argument("--n-states", type=int, default=5)
    p.add_argument("--n-mix", type=int, default=20)
    p.add_argument("--n-seeds", type=int, default=3)
    p.add_argument("--n-iter", type=int, default=30)
    p.add_argument("--covar-floor", type=float, default=1e-2,
                   help="variance floor of the class models, in standardised feature units")
    p.add_argument("--out", nargs="+", required=True, help="one model file per --class, in order")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("composite", help="assemble the composite HMM of eqs. 7-9")
    p.add_argument("models", nargs="+", help="class model files")
    p.add_argument("--scaler", required=True)
    p.add_argument("--prob-out", type=float, default=0.01)
    p.add_argument("--frame-step", type=int, default=1)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_composite)

    p = sub.add_parser("train-discriminative", help="train the discriminative frame annotator")
    _training_inputs(p)
    p.add_argument("--prob-out", type=float, default=0.01)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_train_discriminative)

    p = sub.add_parser("annotate", help="label every frame of a take (both annotators)")
    p.add_argument("coefficients")
    p.add_argument("--composite", required=True)
    p.add_argument("--discriminative", required=True)
    p.add_argument("--annotation", default=None, help="manual annotation (.eaf or .csv)")
    p.add_argument("--tier", default="emotion")
    p.add_argument("--labels", nargs="+", required=True, help="allowed manual labels")
    _smoothing(p)
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_annotate)

    p = sub.add_parser("evaluate", help="score both annotators under both protocols")
    p.add_argument("annotations", nargs="+", help="results/annotate/<set>/<actor>/<take>.parquet")
    p.add_argument("--segments", nargs="*", default=[], help="IE segmentation tables")
    p.add_argument("--emotions", nargs="+", required=True)
    p.add_argument("--out-dir", required=True)
    p.add_argument("--metrics", required=True)
    p.set_defaults(func=cmd_evaluate)


def _training_inputs(p: argparse.ArgumentParser) -> None:
    _smoothing(p)
    p.add_argument("--scaler", required=True, help="feature scaler of the model set")
    p.add_argument("--coefficients", nargs="+", required=True, help="solve tables of IE takes")
    p.add_argument("--segments", nargs="+", required=True, help="their segmentations, same order")
    p.add_argument("--frame-step", type=int, default=1)
    p.add_argument("--seed", type=int, default=2016)


def _smoothing(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--smooth-s",
        type=float,
        default=0.02,
        help="temporal smoothing (s.d., s) of the coefficients; same for training and annotation",
    )


def _smoothed(X: np.ndarray, rate: float, smooth_s: float) -> np.ndarray:
    """The coefficients as the class models and annotators see them."""
    from lsfcorpus.annotation.features import smooth_features

    return smooth_features(X, rate, smooth_s) if smooth_s > 0 else X


def _coefficients(path: str) -> tuple[np.ndarray, dict]:
    """(n_frames, n_shapes) coefficients of a solve table (NaN rows where invalid) and its meta."""
    from lsfcorpus.io.tables import read_table

    df, meta = read_table(path)
    return df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(np.float64), meta


def manual_annotation(path: str | None, tier: str) -> str | None:
    """The annotation file to use as manual labels, or None.

    An ELAN file lsfcorpus wrote and pre-filled from its own automatic labels, put back in
    the captures folder without correction, is not a manual annotation: it is ignored with a
    warning instead of being scored as ground truth.
    """
    if path and path.endswith(".eaf"):
        from lsfcorpus.corpus.elan import manual_tier_status

        if manual_tier_status(path, manual_tier=tier) == "prefilled":
            progress(
                "annotations",
                f"warning: {path} holds uncorrected automatic labels on tier "
                f"'{tier}'; ignored as manual annotation (correct it in ELAN first)",
            )
            return None
    return path


def manual_labels(
    path: str | None, tier: str, n_frames: int, rate: float, labels=None
) -> np.ndarray:
    """Manual label of every frame, shape (n_frames,) object, None where unannotated.

    The annotation is checked: tier present, labels in ``labels`` (when given), no overlap,
    nothing past the end of the take (``n_frames / rate`` s) by more than one frame (such an
    end, where ELAN puts the media's end, is clipped to the take). A pre-filled, uncorrected
    lsfcorpus ELAN file counts as no annotation (:func:`manual_annotation`).
    """
    from lsfcorpus.io.annotations import check_annotations, read_annotations, segments_to_frames

    path = manual_annotation(path, tier)
    if not path:
        return np.full(n_frames, None, dtype=object)
    seg = read_annotations(path, tier=tier, labels=labels)
    seg = check_annotations(seg, n_frames / rate, path, rate=rate)
    return segments_to_frames(seg, n_frames, rate)


def cmd_segment(args: argparse.Namespace) -> None:
    """Neutral / transition / peak per frame of one IE take, scored against the manual labels."""
    import pandas as pd

    from lsfcorpus.annotation.segment import score_segmentation, segment_take
    from lsfcorpus.io.tables import write_table

    t0 = time.perf_counter()
    X, meta = _coefficients(args.coefficients)
    rate = meta["rate"]
    manual = manual_labels(args.annotation, args.tier, len(X), rate, labels=args.labels)
    with naming(args.coefficients):
        seg = segment_take(
            X,
            n_states=args.n_states,
            n_mix=args.n_mix,
            n_iter=args.n_iter,
            seed=args.seed,
            rate=rate,
            smooth_s=args.smooth_s,
            min_duration_s=args.min_duration_s,
            dwell_s=args.dwell_s,
            dwell_prior_s=args.dwell_prior_s,
        )
    for w in seg.warnings:
        progress("segment", f"{args.coefficients}: warning: {w}")
    known = any(m is not None for m in manual)
    score = (
        score_segmentation(seg.phase, manual, rate, tolerance_s=args.boundary_tolerance_s)
        if known
        else None
    )
    n = len(X)
    df = pd.DataFrame(
        {
            "frame": np.arange(n),
            "time_s": np.arange(n) / rate,
            "phase": seg.phase,
            "label_manual": manual,
        }
    )
    out_meta = {
        "stage": "segment",
        "rate": rate,
        "emotion": args.emotion,
        "shapes": meta["shapes"],
        "state_map": {str(k): v for k, v in seg.state_map.items()},
        "log_likelihood": seg.log_likelihood,
        "converged": seg.converged,
        "history": list(seg.history),
        "score": score,
        "seed": args.seed,
        "settings": seg.settings,
        "n_state_changes": int(seg.n_state_changes),
        "transmat": np.asarray(seg.transmat).tolist(),
        "warnings": list(seg.warnings),
        "source": str(args.coefficients),
    }
    write_table(args.out, df, out_meta)
    extra = (
        ""
        if score is None
        else ", " + ", ".join(f"{k} {v:.3g}" for k, v in score.items() if isinstance(v, float))
    )
    progress("segment", f"{args.coefficients}{extra}", n, time.perf_counter() - t0)


def cmd_features(args: argparse.Namespace) -> None:
    """Fit the standardisation shared by every model of a set, on its IE takes' valid frames."""
    from lsfcorpus.annotation.features import fit_feature_scaler
    from lsfcorpus.annotation.persist import save_model

    frames, names = [], None
    for path in args.coefficients:
        X, meta = _coefficients(path)
        names = names or meta["shapes"]
        frames.append(X[np.isfinite(X).all(1)])
    scaler = fit_feature_scaler(frames, standardise=not args.no_standardise, names=names)
    save_model(args.out, scaler)
    progress(
        "features",
        f"{len(frames)} takes, {int(np.sum(scaler.keep))} of {len(names)} "
        "shapes kept (the others are constant in the training data)",
        sum(map(len, frames)),
    )


def _training_data(args: argparse.Namespace):
    """Per take: coefficients, phases, emotion; plus the model set's feature scaler."""
    from lsfcorpus.annotation.persist import load_model
    from lsfcorpus.io.tables import read_table

    if len(args.coefficients) != len(args.segments):
        raise InputError(
            None,
            "--segments",
            f"{len(args.segments)} segmentations for {len(args.coefficients)} coefficient tables",
            "give one per take",
        )
    takes = []
    for coef, segp in zip(args.coefficients, args.segments, strict=True):
        X, meta = _coefficients(coef)
        X = _smoothed(X, meta["rate"], args.smooth_s)
        seg, smeta = read_table(segp)
        if len(seg) != len(X):
            raise InputError(
                segp,
                "frames",
                f"{len(seg)} rows for {len(X)} coefficient frames",
                "rerun 'segment' on the current coefficients",
            )
        takes.append((X, seg["phase"].to_numpy(object), smeta["emotion"], segp))
    return takes, load_model(args.scaler)


def _runs(mask: np.ndarray) -> list[slice]:
    """Contiguous True runs of a boolean mask as slices."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return [
        slice(a, b) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)
    ]


def cmd_train(args: argparse.Namespace) -> None:
    """Train HMM[emotion] on peak runs and HMM[neutral_emotion] on neutral runs of IE takes.

    Several classes share one read of the training data; every class is trained before any
    file is written, so a failure writes none.
    """
    from lsfcorpus.annotation.persist import save_model

    if len(args.out) != len(args.cls) or len(set(args.cls)) != len(args.cls):
        raise InputError(
            None,
            "--out",
            f"{len(args.out)} output files for the classes {', '.join(args.cls)}",
            "give each class once, and one --out file per --class in the same order",
        )
    takes, scaler = _training_data(args)
    results = [_train_class(args, cls, takes, scaler) for cls in args.cls]
    for out, res in zip(args.out, results, strict=True):
        save_model(out, res)


def _train_class(
    args: argparse.Namespace, cls: str, takes: list, scaler: FeatureScaler
) -> TrainResult:
    """One class model from the runs of its phase in the IE takes of its emotion."""
    from lsfcorpus.annotation.train import train_class_model

    t0 = time.perf_counter()
    emotion = cls.removeprefix("neutral_")
    phase = "neutral" if cls.startswith("neutral_") else "peak"
    seqs, used, empty = [], [], []
    for X, ph, take_emotion, segp in takes:
        if take_emotion != emotion:
            continue
        Z = scaler.transform(X)
        runs = _runs((ph == phase) & np.isfinite(X).all(1))
        (used if runs else empty).append(segp)
        for run in runs:
            seqs.append(Z[run][:: args.frame_step])
    what = "no expressive peak was found" if phase == "peak" else "no neutral phase was found"
    if not seqs and not empty:
        raise InputError(
            None,
            "--segments",
            f"no IE take of '{emotion}' among the training takes, nothing trains '{cls}'",
            f"record an IE_{emotion} take for at least one actor of this model set",
        )
    if not seqs:
        raise InputError(
            ", ".join(empty),
            "phase",
            f"{what} in any IE take of '{emotion}': no valid '{phase}' frames train '{cls}'",
            f"check these IE_{emotion} takes (capture, solve, segmentation) or record one "
            "with clear expressions",
        )
    for segp in empty:
        progress(
            "train",
            f"{cls}: warning: {segp}: {what} (no valid '{phase}' frames); this take "
            f"does not train '{cls}'",
        )
    seeds = tuple(range(args.seed, args.seed + args.n_seeds))
    with naming(", ".join(used)):
        res = train_class_model(
            seqs,
            n_states=args.n_states,
            n_mix=args.n_mix,
            seeds=seeds,
            n_iter=args.n_iter,
            class_name=cls,
            covar_floor=args.covar_floor,
        )
    for w in res.warnings:
        progress("train", f"{cls}: warning: {w}")
    progress(
        "train",
        f"{cls}: {len(seqs)} sequences, log-likelihood "
        f"{res.log_likelihood:.1f}, converged {res.converged}, seed {res.seed}"
        + (f", fallback {res.fallback}" if res.fallback else ""),
        sum(len(s) for s in seqs),
        time.perf_counter() - t0,
    )
    return res


def cmd_composite(args: argparse.Namespace) -> None:
    """Assemble the class models into one composite GMM-HMM (eqs. 7-9)."""
    from lsfcorpus.annotation.composite import build_composite
    from lsfcorpus.annotation.persist import load_model, save_model

    models = {}
    for path in args.models:
        res = load_model(path)
        models[res.class_name or Path(path).stem] = res.model
    comp = build_composite(
        models, prob_out=args.prob_out, scaler=load_model(args.scaler), frame_step=args.frame_step
    )
    save_model(args.out, comp)
    progress(
        "composite",
        f"{len(models)} classes, {comp.model.n_components} states, probOut {args.prob_out}",
    )


def cmd_train_discriminative(args: argparse.Namespace) -> None:
    """Train the second annotator on peak (emotion) and neutral frames of IE takes."""
    from lsfcorpus.annotation.discriminative import train_discriminative
    from lsfcorpus.annotation.persist import save_model

    t0 = time.perf_counter()
    takes, scaler = _training_data(args)
    Xs, ys = [], []
    for X, ph, emotion, _ in takes:
        Xs.append(X)
        y = np.full(len(X), None, dtype=object)  # transition and invalid frames train nothing
        y[ph == "neutral"] = "neutral"
        y[ph == "peak"] = emotion
        ys.append(y)
    model = train_discriminative(
        Xs, ys, prob_out=args.prob_out, scaler=scaler, frame_step=args.frame_step
    )
    save_model(args.out, model)
    progress(
        "train-discriminative", f"{len(takes)} takes", sum(map(len, Xs)), time.perf_counter() - t0
    )


def cmd_annotate(args: argparse.Namespace) -> None:
    """Labels and confidences of both annotators for every frame, beside the manual labels."""
    import pandas as pd

    from lsfcorpus.annotation.decode import annotate
    from lsfcorpus.annotation.discriminative import annotate_discriminative
    from lsfcorpus.annotation.persist import load_model
    from lsfcorpus.io.tables import write_table

    t0 = time.perf_counter()
    X, meta = _coefficients(args.coefficients)
    rate = meta["rate"]
    manual = manual_labels(args.annotation, args.tier, len(X), rate, labels=args.labels)
    Xs = _smoothed(X, rate, args.smooth_s)
    hmm = annotate(load_model(args.composite, inference=True), Xs)
    dis = annotate_discriminative(load_model(args.discriminative), Xs)
    n = len(X)
    df = pd.DataFrame(
        {
            "frame": np.arange(n),
            "time_s": np.arange(n) / rate,
            "label_hmm": hmm.label,
            "confidence_hmm": hmm.confidence,
            "label_disc": dis.label,
            "confidence_disc": dis.confidence,
            "label_manual": manual,
        }
    )
    write_table(
        args.out,
        df,
        {
            "stage": "annotate",
            "rate": rate,
            "composite": args.composite,
            "discriminative": args.discriminative,
            "smooth_s": args.smooth_s,
            "source": str(args.coefficients),
        },
    )
    agree = _agreement(hmm.label, manual)
    progress(
        "annotate",
        f"{args.coefficients}"
        + (f", HMM agrees with manual on {agree:.1%}" if agree is not None else ""),
        n,
        time.perf_counter() - t0,
    )


def _agreement(pred: np.ndarray, manual: np.ndarray) -> float | None:
    known = np.array([m is not None for m in manual])
    if not known.any():
        return None
    return float(np.mean(pred[known] == manual[known]))


def cmd_evaluate(args: argparse.Namespace) -> None:
    """Score both annotators, pooled and leave-one-actor-out, on SE takes."""
    from lsfcorpus.annotation.evaluate import evaluate, write_evaluation
    from lsfcorpus.io.tables import read_meta, read_table

    records = []
    for path in args.annotations:
        p = Path(path)
        model_set, actor, take = p.parts[-3], p.parts[-2], p.stem
        if not take.startswith("SE_"):
            continue
        protocol = "pooled" if model_set == "pooled" else "leave_one_actor_out"
        df, meta = read_table(p)
        true = df["label_manual"].to_numpy(object)
        for annotator, col in (("hmm", "label_hmm"), ("discriminative", "label_disc")):
            records.append(
                {
                    "protocol": protocol,
                    "annotator": annotator,
                    "actor": actor,
                    "take": take,
                    "true": true,
                    "pred": df[col].to_numpy(object),
                    "rate": meta["rate"],
                }
            )
    if not records:
        raise InputError(
            None,
            "annotations",
            "no SE take with annotations to score",
            "record SE_<emotion> takes with a manual annotation beside them",
        )
    labels = [*args.emotions, "neutral"]
    result = evaluate(records, labels=labels)
    result["segmentation"] = {
        f"{Path(s).parent.name}/{Path(s).stem}": read_meta(s).get("score") for s in args.segments
    }
    write_evaluation(result, args.out_dir, args.metrics)
    lines = []
    for key, val in result.get("summary", {}).items():
        lines.append(f"{key}: accuracy {val['accuracy']:.3f}, macro-F1 {val['macro_f1']:.3f}")
    progress("evaluate", "; ".join(lines) or f"{len(records)} records scored")
