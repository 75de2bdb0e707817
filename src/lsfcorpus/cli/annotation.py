"""Annotation stages: segment, train, composite, train-discriminative, annotate, evaluate."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lsfcorpus.cli import add_config_arg, annotation_warning, naming, progress
from lsfcorpus.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the annotation sub-commands."""
    _add_segment(sub)
    _add_actor_norm(sub)
    _add_features(sub)
    _add_train(sub)
    _add_model_choice(sub)
    _add_composite(sub)
    _add_train_discriminative(sub)
    _add_annotate(sub)
    _add_calibrate(sub)
    _add_model_set(sub)
    _add_evaluate(sub)


def _add_segment(sub: argparse._SubParsersAction) -> None:
    """The ``segment`` command."""
    p = sub.add_parser("segment", help="3-state GMM-HMM segmentation of one IE take")
    p.add_argument("coefficients", help="solve table of an IE take")
    p.add_argument("--emotion", required=True,
                   help="emotion of the IE take (its stem is IE_<emotion>), recorded with the "
                        "segmentation")
    p.add_argument("--annotation", default=None, help="manual annotation (.eaf or .csv)")
    add_config_arg(p, "--tier", "annotation_tier",
                   help="tier of the manual annotation that holds the emotion labels (default: "
                        "%(default)s)")
    p.add_argument(
        "--labels", nargs="+", default=None, help="allowed manual labels (checked when given)"
    )
    add_config_arg(p, "--n-states", "segment.n_states", type=int,
                   help="hidden states of the take's HMM (default: %(default)s)")
    add_config_arg(p, "--n-mix", "segment.n_mix", type=int,
                   help="Gaussian mixture components per state (default: %(default)s)")
    add_config_arg(p, "--n-iter", "segment.n_iter", type=int,
                   help="EM iterations (default: %(default)s)")
    add_config_arg(p, "--seed", "seed", type=int,
                   help="seed of the HMM initialisation (default: %(default)s)")
    add_config_arg(p, "--smooth-s", "segment.smooth_s", type=float,
                   help="Gaussian smoothing (s.d., s) of the coefficients before fitting and "
                        "decoding; 0 switches it off (default: %(default)s)")
    add_config_arg(p, "--min-duration-s", "segment.min_duration_s", type=float,
                   help="shortest state run the Viterbi decoding allows, s; 0: plain Viterbi "
                        "(default: %(default)s)")
    add_config_arg(p, "--dwell-s", "segment.dwell_s", type=float,
                   help="expected state dwell time of the Dirichlet transition prior, s (default: "
                        "%(default)s)")
    add_config_arg(p, "--dwell-prior-s", "segment.dwell_prior_s", type=float,
                   help="weight of the Dirichlet transition prior, s of pseudo-data per state; 0: "
                        "off (default: %(default)s)")
    add_config_arg(p, "--boundary-tolerance-s", "segment.boundary_tolerance_s", type=float,
                   help="a predicted boundary matches a manual one when closer than this, s "
                        "(boundary F1; default: %(default)s)")
    add_config_arg(p, "--peaks", "segment.peaks", choices=["states", "repetitions"],
                   help="phases from the HMM states, or from each repetition's own height")
    add_config_arg(p, "--peak-fraction", "segment.peak_fraction", type=float,
                   help="with --peaks repetitions: a repetition's frames at least this fraction "
                        "of its height above neutral are peak, its others transition (default: "
                        "%(default)s)")
    add_config_arg(p, "--peak-min-height", "segment.peak_min_height", type=float,
                   help="with --peaks repetitions: smallest rise above the take's neutral pose "
                        "that makes a repetition, coefficient units (default: %(default)s)")
    add_config_arg(p, "--peak-min-hold-s", "segment.peak_min_hold_s", type=float,
                   help="with --peaks repetitions: shortest hold near a repetition's top, s; "
                        "shorter rises (blinks) are not repetitions (default: %(default)s)")
    p.add_argument("--out", required=True,
                   help="segmentation table to write (Parquet: phase and manual label per frame)")
    p.set_defaults(func=cmd_segment)


def _add_actor_norm(sub: argparse._SubParsersAction) -> None:
    """The ``actor-norm`` command."""
    p = sub.add_parser("actor-norm", help="one actor's coefficient normalisation (IE takes)")
    p.add_argument("--coefficients", nargs="+", required=True, help="the actor's IE solve tables")
    p.add_argument("--segments", nargs="*", default=[],
                   help="their segmentations, same order; none for an actor without IE takes "
                        "(then give any of its solve tables: its features are not normalised)")
    p.add_argument("--actor", default=None,
                   help="actor name, recorded in the normalisation and named in the log")
    _normalisation(p)
    p.add_argument("--out", required=True,
                   help="actor normalisation to write (.npz: neutral pose and expression range "
                        "per shape)")
    p.set_defaults(func=cmd_actor_norm)


def _add_features(sub: argparse._SubParsersAction) -> None:
    """The ``features`` command."""
    p = sub.add_parser("features", help="fit the feature definition (scaler) of a model set")
    p.add_argument("--coefficients", nargs="+", required=True, help="solve tables of IE takes")
    p.add_argument("--actor-norm", nargs="*", default=[],
                   help="each take's actor normalisation, same order (when --normalise)")
    p.add_argument("--no-standardise", action="store_true",
                   help="keep the coefficients' scale (no per-shape mean and variance "
                        "standardisation)")
    _smoothing(p)
    _normalisation(p)
    p.add_argument("--out", required=True, help="feature definition (scaler) to write (.npz)")
    p.set_defaults(func=cmd_features)


def _add_train(sub: argparse._SubParsersAction) -> None:
    """The ``train`` command."""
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
    add_config_arg(p, "--n-states", "train.n_states", type=int,
                   help="hidden states per class model (default: %(default)s)")
    add_config_arg(p, "--n-mix", "train.n_mix", type=int,
                   help="Gaussian mixture components per state (default: %(default)s)")
    add_config_arg(p, "--n-seeds", "train.n_seeds", type=int,
                   help="random restarts (seeds --seed, --seed + 1, ...); the best likelihood is "
                        "kept (default: %(default)s)")
    add_config_arg(p, "--n-iter", "train.n_iter", type=int,
                   help="EM iterations per restart (default: %(default)s)")
    add_config_arg(p, "--covar-floor", "train.covar_floor", type=float,
                   help="variance floor of the class models, in standardised feature units")
    add_config_arg(p, "--covariance", "train.covariance", choices=["diag", "full", "spherical"],
                   help="covariance type of the mixture components (default: %(default)s)")
    p.add_argument("--model-choice", default=None,
                   help="model size chosen by 'lsfcorpus model-choice' (overrides --n-states, "
                        "--n-mix and --covariance; recorded with each model)")
    p.add_argument("--out", nargs="+", required=True, help="one model file per --class, in order")
    p.set_defaults(func=cmd_train)


def _add_model_choice(sub: argparse._SubParsersAction) -> None:
    """The ``model-choice`` command."""
    p = sub.add_parser("model-choice", help="class model size by cross-validation over IE takes")
    _training_inputs(p)
    add_config_arg(p, "--mode", "train.model_choice.mode", choices=["cv", "fixed"],
                   help="cv: cross-validate the grid below; fixed: --n-states x --n-mix "
                        "(default: %(default)s)")
    add_config_arg(p, "--states", "train.model_choice.states", type=int, nargs="+",
                   help="candidate hidden states per class model (default: %(default)s)")
    add_config_arg(p, "--mixtures", "train.model_choice.mixtures", type=int, nargs="+",
                   help="candidate mixture components per state (default: %(default)s)")
    add_config_arg(p, "--covariances", "train.model_choice.covariance", nargs="+",
                   choices=["diag", "full", "spherical"],
                   help="candidate covariance types (default: %(default)s)")
    add_config_arg(p, "--criterion", "train.model_choice.criterion", choices=["accuracy", "loglik"],
                   help="what picks the candidate: composite frame accuracy or class-model "
                        "log-likelihood per frame on the held-out IE frames "
                        "(default: %(default)s)")
    add_config_arg(p, "--folds", "train.model_choice.folds", type=int,
                   help="cross-validation folds over the IE takes (default: %(default)s)")
    add_config_arg(p, "--cv-frame-step", "train.model_choice.frame_step", type=int,
                   help="train every n-th frame in the cross-validation (default: %(default)s)")
    add_config_arg(p, "--cv-n-iter", "train.model_choice.n_iter", type=int,
                   help="EM iterations per candidate in the cross-validation "
                        "(default: %(default)s)")
    add_config_arg(p, "--covar-floor", "train.covar_floor", type=float,
                   help="variance floor of the class models, in standardised feature units "
                        "(default: %(default)s)")
    add_config_arg(p, "--prob-out", "composite.prob_out", type=float,
                   help="probability per frame of leaving a class in the held-out composite "
                        "(probOut, eq. 8; default: %(default)s)")
    _decoding(p)
    add_config_arg(p, "--n-states", "train.n_states", type=int,
                   help="hidden states in mode fixed (default: %(default)s)")
    add_config_arg(p, "--n-mix", "train.n_mix", type=int,
                   help="mixture components in mode fixed (default: %(default)s)")
    add_config_arg(p, "--covariance", "train.covariance", choices=["diag", "full", "spherical"],
                   help="covariance type in mode fixed (default: %(default)s)")
    p.add_argument("--out", required=True, help="the choice and every candidate's scores (JSON)")
    p.add_argument("--table", default=None, help="the candidates' scores as CSV")
    p.set_defaults(func=cmd_model_choice)


def _add_composite(sub: argparse._SubParsersAction) -> None:
    """The ``composite`` command."""
    p = sub.add_parser("composite", help="assemble the composite HMM of eqs. 7-9")
    p.add_argument("models", nargs="+", help="class model files")
    p.add_argument("--scaler", required=True,
                   help="feature definition of the model set (lsfcorpus features)")
    add_config_arg(p, "--prob-out", "composite.prob_out", type=float,
                   help="probability per frame of leaving a class (probOut, eq. 8; default: "
                        "%(default)s)")
    add_config_arg(p, "--frame-step", "train.frame_step", type=int,
                   help="decode every n-th frame; labels are held over the skipped ones (default: "
                        "%(default)s)")
    p.add_argument("--segments", nargs="*", default=[],
                   help="IE segmentations the label durations are learned from")
    _decoding(p)
    p.add_argument("--out", required=True, help="composite model to write (.npz)")
    p.set_defaults(func=cmd_composite)


def _add_train_discriminative(sub: argparse._SubParsersAction) -> None:
    """The ``train-discriminative`` command."""
    p = sub.add_parser("train-discriminative", help="train the discriminative frame annotator")
    _training_inputs(p)
    add_config_arg(p, "--prob-out", "composite.prob_out", type=float,
                   help="probability per frame of leaving a class in the annotator's sticky "
                        "decoding (default: %(default)s)")
    _decoding(p)
    p.add_argument("--out", required=True, help="discriminative annotator to write (.npz)")
    p.set_defaults(func=cmd_train_discriminative)


def _add_annotate(sub: argparse._SubParsersAction) -> None:
    """The ``annotate`` command."""
    p = sub.add_parser("annotate", help="label every frame of a take (both annotators)")
    p.add_argument("coefficients", help="solve table of the take")
    p.add_argument("--composite", required=True,
                   help="composite model of the model set (lsfcorpus composite)")
    p.add_argument("--discriminative", required=True,
                   help="discriminative annotator of the model set (lsfcorpus "
                        "train-discriminative)")
    p.add_argument("--annotation", default=None, help="manual annotation (.eaf or .csv)")
    add_config_arg(p, "--tier", "annotation_tier",
                   help="tier of the manual annotation that holds the emotion labels (default: "
                        "%(default)s)")
    p.add_argument("--labels", nargs="+", required=True, help="allowed manual labels")
    p.add_argument("--actor-norm", default=None,
                   help="the take's actor normalisation (when the models use one)")
    p.add_argument("--calibration", default=None,
                   help="confidence temperatures (lsfcorpus calibrate); none: uncalibrated")
    p.add_argument("--out", required=True,
                   help="annotate table to write (Parquet: both annotators' label and confidence "
                        "per frame, beside the manual label)")
    p.set_defaults(func=cmd_annotate)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    """The ``calibrate`` command."""
    p = sub.add_parser("calibrate", help="confidence temperatures of a model set's annotators")
    p.add_argument("--composite", required=True,
                   help="composite model of the model set (lsfcorpus composite)")
    p.add_argument("--discriminative", required=True,
                   help="discriminative annotator of the model set (lsfcorpus "
                        "train-discriminative)")
    p.add_argument("--coefficients", nargs="*", default=[],
                   help="held-out IE takes (not trained on by these models)")
    p.add_argument("--segments", nargs="*", default=[], help="their segmentations, same order")
    p.add_argument("--actor-norm", nargs="*", default=[], help="their actor normalisations")
    p.add_argument("--from", dest="others", nargs="*", default=[],
                   help="calibrations of other model sets to average (no held-out takes)")
    add_config_arg(p, "--review-fraction", "annotate.review_fraction", type=float,
                   help="largest fraction of the held-out frames the review tier may flag "
                        "(default: %(default)s)")
    p.add_argument("--out", required=True,
                   help="calibration JSON to write (a confidence temperature per annotator)")
    p.set_defaults(func=cmd_calibrate)


def _add_model_set(sub: argparse._SubParsersAction) -> None:
    """The ``model-set`` command."""
    p = sub.add_parser("model-set", help="write a model set's provenance (model_set.json)")
    p.add_argument("--name", required=True, help="the model set (pooled, loao-<actor>)")
    p.add_argument("--coefficients", nargs="+", required=True,
                   help="solve tables of its training takes (results/solve/<actor>/<take>)")
    p.add_argument("--emotions", nargs="+", required=True,
                   help="the study's emotions; the labels are these and neutral")
    p.add_argument("--out", required=True, help="<model set folder>/model_set.json")
    p.set_defaults(func=cmd_model_set)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    """The ``evaluate`` command."""
    p = sub.add_parser("evaluate", help="score both annotators under both protocols")
    p.add_argument("annotations", nargs="+", help="results/annotate/<set>/<actor>/<take>.parquet")
    p.add_argument("--segments", nargs="*", default=[], help="IE segmentation tables")
    p.add_argument("--emotions", nargs="+", required=True,
                   help="the study's emotions; the labels are these and neutral")
    add_config_arg(p, "--review-below", "annotate.review_confidence", type=float,
                   help="confidence below which a frame is in the review tier")
    p.add_argument("--out-dir", required=True,
                   help="folder to write the evaluation tables and figures into (CSV, PNG)")
    p.add_argument("--metrics", required=True,
                   help="metrics JSON to write (read by lsfcorpus report)")
    p.set_defaults(func=cmd_evaluate)


def _training_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scaler", required=True,
                   help="feature definition of the model set (smoothing, normalisation, scale)")
    p.add_argument("--coefficients", nargs="+", required=True, help="solve tables of IE takes")
    p.add_argument("--segments", nargs="*", default=[],
                   help="their segmentations, same order; none for an actor without IE takes "
                        "(then give any of its solve tables: its features are not normalised)")
    p.add_argument("--actor-norm", nargs="*", default=[],
                   help="each take's actor normalisation, same order (when the scaler uses one)")
    add_config_arg(p, "--frame-step", "train.frame_step", type=int,
                   help="train on every n-th frame (200 Hz captures are highly redundant; "
                        "default: %(default)s)")
    add_config_arg(p, "--seed", "seed", type=int,
                   help="seed of the model initialisation (default: %(default)s)")


def _smoothing(p: argparse.ArgumentParser) -> None:
    add_config_arg(
        p, "--smooth-s", "train.smooth_s", type=float,
        help="temporal smoothing (s.d., s) of the coefficients; same for training and annotation",
    )


def _normalisation(p: argparse.ArgumentParser) -> None:
    add_config_arg(p, "--normalise", "train.normalise", choices=["none", "neutral", "range"],
                   help="per-actor normalisation: none, its neutral pose, and its range")
    add_config_arg(p, "--range-quantile", "train.range_quantile", type=float,
                   help="percentile of the peak frames' distance to neutral taken as an actor's "
                        "expression range per shape (--normalise range; default: %(default)s)")
    add_config_arg(p, "--range-floor", "train.range_floor", type=float,
                   help="smallest expression range of a shape, coefficient units (--normalise "
                        "range; default: %(default)s)")


def _decoding(p: argparse.ArgumentParser) -> None:
    add_config_arg(p, "--decoding", "composite.decoding", choices=["paper", "duration"],
                   help="paper: eqs. 7-9 / sticky; duration: label durations from IE takes")
    add_config_arg(p, "--min-duration-fraction", "composite.min_duration_fraction", type=float,
                   help="minimum label duration as a fraction of its short IE runs (p10)")


def _actor_norms(paths: list[str], n: int, needed: bool):
    """One actor normalisation per take (None each when not needed)."""
    from lsfcorpus.annotation.persist import load_model

    if not needed:
        return [None] * n
    if len(paths) != n:
        raise InputError(None, "--actor-norm", f"{len(paths)} actor normalisations for {n} "
                         "coefficient tables", "give one per take, in the same order")
    loaded = {p: load_model(p) for p in dict.fromkeys(paths)}
    return [loaded[p] for p in paths]


def _one_per_take(segments: list[str], coefficients: list[str]) -> None:
    """Check that every coefficient table has its segmentation."""
    if len(segments) != len(coefficients):
        raise InputError(None, "--segments", f"{len(segments)} segmentations for "
                         f"{len(coefficients)} coefficient tables", "give one per take")


def _durations(args: argparse.Namespace, segments: list[str], frame_step: int):
    """Label durations learned from IE segmentations, or None for the paper decoding."""
    from lsfcorpus.annotation.trainset import segmentation_durations
    from lsfcorpus.io.tables import read_table

    if args.decoding != "duration":
        return None
    if not segments:
        raise InputError(None, "--segments", "the duration decoding learns from the IE "
                         "segmentations, none given", "pass --segments or --decoding paper")
    phases, emotions, rate = [], [], None
    for path in segments:
        seg, meta = read_table(path)
        phases.append(seg["phase"].to_numpy(object))
        emotions.append(meta["emotion"])
        rate = rate or float(meta["rate"])
    return segmentation_durations(phases, emotions, rate, frame_step, args.min_duration_fraction)


def _coefficients(path: str) -> tuple[np.ndarray, dict]:
    """(n_frames, n_shapes) coefficients of a solve table (NaN rows where invalid) and its meta."""
    from lsfcorpus.io.tables import read_table

    df, meta = read_table(path)
    return df[[f"bs_{s}" for s in meta["shapes"]]].to_numpy(np.float64), meta


def cmd_segment(args: argparse.Namespace) -> None:
    """Neutral / transition / peak per frame of one IE take, scored against the manual labels."""
    from lsfcorpus.annotation.segment import segment_ie_take
    from lsfcorpus.io.tables import write_table

    t0 = time.perf_counter()
    X, meta = _coefficients(args.coefficients)
    rate = meta["rate"]
    from lsfcorpus.io.annotations import manual_labels

    manual = manual_labels(args.annotation, args.tier, len(X), rate, labels=args.labels,
                           warn=annotation_warning)
    with naming(args.coefficients):
        seg, df, out_meta = segment_ie_take(
            X, rate, manual, emotion=args.emotion, shapes=meta["shapes"], seed=args.seed,
            boundary_tolerance_s=args.boundary_tolerance_s,
            n_states=args.n_states, n_mix=args.n_mix, n_iter=args.n_iter,
            smooth_s=args.smooth_s, min_duration_s=args.min_duration_s, dwell_s=args.dwell_s,
            dwell_prior_s=args.dwell_prior_s, peaks=args.peaks,
            peak_options={"peak_fraction": args.peak_fraction,
                          "min_height": args.peak_min_height,
                          "min_peak_s": args.peak_min_hold_s},
        )
    for w in seg.warnings:
        progress("segment", f"{args.coefficients}: warning: {w}")
    out_meta["source"] = str(args.coefficients)
    write_table(args.out, df, out_meta)
    score = out_meta["score"]
    extra = (
        ""
        if score is None
        else ", " + ", ".join(f"{k} {v:.3g}" for k, v in score.items() if isinstance(v, float))
    )
    progress("segment", f"{args.coefficients}{extra}", len(X), time.perf_counter() - t0)


def cmd_features(args: argparse.Namespace) -> None:
    """Fit the standardisation shared by every model of a set, on its IE takes' valid frames."""
    from lsfcorpus.annotation.features import fit_model_features
    from lsfcorpus.annotation.persist import save_model

    norms = _actor_norms(args.actor_norm, len(args.coefficients), args.normalise != "none")
    takes, names = [], None
    for path, norm in zip(args.coefficients, norms, strict=True):
        X, meta = _coefficients(path)
        names = names or meta["shapes"]
        takes.append((X, meta["rate"], norm))
    scaler, frames = fit_model_features(
        takes, standardise=not args.no_standardise, names=names, smooth_s=args.smooth_s,
        normalise=args.normalise, range_quantile=args.range_quantile,
        range_floor=args.range_floor)
    save_model(args.out, scaler)
    progress(
        "features",
        f"{len(frames)} takes, {int(np.sum(scaler.keep))} of {len(names)} "
        "shapes kept (the others are constant in the training data)",
        sum(map(len, frames)),
    )


def cmd_actor_norm(args: argparse.Namespace) -> None:
    """An actor's neutral pose and expression range from its IE takes and their phases."""
    from lsfcorpus.annotation.features import actor_norm_warning, fit_actor_norm
    from lsfcorpus.annotation.persist import save_model
    from lsfcorpus.io.tables import read_table

    if args.segments:
        _one_per_take(args.segments, args.coefficients)
    Xs, phases = [], []
    for i, coef in enumerate(args.coefficients):
        X, _ = _coefficients(coef)
        Xs.append(X)
        if not args.segments:  # no IE take: nothing says which frames are neutral or peak
            phases.append(np.full(len(X), None, dtype=object))
            continue
        seg, _ = read_table(args.segments[i])
        if len(seg) != len(X):
            raise InputError(args.segments[i], "frames", f"{len(seg)} rows for {len(X)} "
                             "coefficient frames", "rerun 'segment' on the current coefficients")
        phases.append(seg["phase"].to_numpy(object))
    norm = fit_actor_norm(Xs, phases, normalise=args.normalise,
                          range_quantile=args.range_quantile, range_floor=args.range_floor,
                          actor=args.actor)
    note = actor_norm_warning(norm, bool(args.segments))
    if note:
        progress("actor-norm", f"{args.actor}: warning: {note}")
    save_model(args.out, norm)
    progress("actor-norm", f"{args.actor}: {norm.n_neutral} neutral, {norm.n_peak} peak "
             f"frames, median range {float(np.median(norm.scale)):.3g}")


def _training_data(args: argparse.Namespace):
    """The model set's IE takes (:class:`~lsfcorpus.annotation.trainset.TrainingTake`, the
    scaler's definition applied before scaling) and its feature scaler."""
    from lsfcorpus.annotation.persist import load_model
    from lsfcorpus.annotation.trainset import training_takes
    from lsfcorpus.io.tables import read_table

    _one_per_take(args.segments, args.coefficients)
    scaler = load_model(args.scaler)
    norms = _actor_norms(args.actor_norm, len(args.coefficients), scaler.normalise != "none")
    takes = []
    for coef, segp, norm in zip(args.coefficients, args.segments, norms, strict=True):
        X, meta = _coefficients(coef)
        seg, smeta = read_table(segp)
        manual = seg["label_manual"].to_numpy(object) if "label_manual" in seg else None
        takes += training_takes([X], [meta["rate"]], [seg["phase"].to_numpy(object)],
                                [smeta["emotion"]], scaler, [norm], names=[segp],
                                manuals=[manual])
    return takes, scaler


def cmd_train(args: argparse.Namespace) -> None:
    """Train HMM[emotion] on peak runs and HMM[neutral_emotion] on neutral runs of IE takes.

    Several classes share one read of the training data; every class is trained before any
    file is written, so a failure writes none.
    """
    from lsfcorpus.annotation.persist import save_model
    from lsfcorpus.annotation.trainset import class_runs, train_class

    if len(args.out) != len(args.cls) or len(set(args.cls)) != len(args.cls):
        raise InputError(
            None,
            "--out",
            f"{len(args.out)} output files for the classes {', '.join(args.cls)}",
            "give each class once, and one --out file per --class in the same order",
        )
    takes, scaler = _training_data(args)
    choice = _model_choice(args.model_choice)
    if choice is not None:
        args.n_states, args.n_mix, args.covariance = (choice.n_states, choice.n_mix,
                                                      choice.covariance)
    results = []
    for cls in args.cls:
        t0 = time.perf_counter()
        cr = class_runs(takes, cls, scaler, args.frame_step)
        for segp in cr.empty:
            progress("train", f"{cls}: warning: {segp}: {cr.missing} (no valid "
                     f"'{cr.phase}' frames); this take does not train '{cls}'")
        with naming(", ".join(cr.used)):
            res = train_class(cr, cls, n_states=args.n_states, n_mix=args.n_mix,
                              seed=args.seed, n_seeds=args.n_seeds, n_iter=args.n_iter,
                              covar_floor=args.covar_floor, covariance=args.covariance)
        for w in res.warnings:
            progress("train", f"{cls}: warning: {w}")
        progress("train", f"{cls}: {len(cr.sequences)} sequences, log-likelihood "
                 f"{res.log_likelihood:.1f}, converged {res.converged}, seed {res.seed}"
                 + (f", fallback {res.fallback}" if res.fallback else ""),
                 sum(len(s) for s in cr.sequences), time.perf_counter() - t0)
        results.append(res)
    if choice is not None:
        for res in results:
            res.selection = choice.selection()
    for out, res in zip(args.out, results, strict=True):
        save_model(out, res)


def _model_choice(path: str | None):
    """The :class:`~lsfcorpus.annotation.modelchoice.ModelChoice` in a model-choice file."""
    import json

    from lsfcorpus.annotation.modelchoice import ModelChoice

    if not path:
        return None
    try:
        return ModelChoice.from_dict(json.loads(Path(path).read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, "model choice", f"not a model-choice file ({exc})",
                         "re-run 'lsfcorpus model-choice'") from exc


def cmd_model_choice(args: argparse.Namespace) -> None:
    """Choose the class models' states, mixture components and covariance type by
    cross-validation over the model set's IE takes (or record the fixed size)."""
    import json

    from lsfcorpus.annotation.modelchoice import (
        CVSettings,
        ModelChoice,
        candidate_grid,
        choice_table,
    )
    from lsfcorpus.annotation.trainset import choose_class_size
    from lsfcorpus.io.atomic import atomic_path, atomic_write_text

    t0 = time.perf_counter()
    if args.mode == "fixed":
        choice = ModelChoice(mode="fixed", n_states=args.n_states, n_mix=args.n_mix,
                             covariance=args.covariance, criterion="fixed")
    else:
        try:
            grid = candidate_grid(args.states, args.mixtures, args.covariances)
        except ValueError as exc:
            raise InputError(None, "--states/--mixtures/--covariances", str(exc),
                             "give at least one value of each") from exc
        if args.folds < 2:
            raise InputError(None, "--folds", f"{args.folds} folds", "give at least 2")
        takes, scaler = _training_data(args)
        settings = CVSettings(folds=args.folds, frame_step=args.cv_frame_step,
                              n_iter=args.cv_n_iter, seed=args.seed, covar_floor=args.covar_floor,
                              prob_out=args.prob_out, decoding=args.decoding,
                              min_duration_fraction=args.min_duration_fraction,
                              criterion=args.criterion)
        choice = choose_class_size(
            takes, scaler, grid, settings, fixed=(args.n_states, args.n_mix, args.covariance),
            threads=args.threads or 1, warn=lambda m: progress("model-choice", m))
    atomic_write_text(Path(args.out), json.dumps(choice.to_dict(), indent=1) + "\n")
    if args.table:
        with atomic_path(Path(args.table)) as tmp:
            choice_table(choice).to_csv(tmp, index=False, float_format="%.6g")
    progress("model-choice", f"{choice.mode}: {choice.n_states} states x {choice.n_mix} "
             f"components, {choice.covariance}" + (
                 f" ({choice.criterion} over {choice.n_folds} folds of {choice.scheme}, "
                 f"{len(choice.table)} candidates)" if choice.mode == "cv" else ""),
             seconds=time.perf_counter() - t0)


def cmd_composite(args: argparse.Namespace) -> None:
    """Assemble the class models into one composite GMM-HMM (eqs. 7-9)."""
    from lsfcorpus.annotation.composite import build_composite
    from lsfcorpus.annotation.persist import load_model, save_model

    models = {}
    for path in args.models:
        res = load_model(path)
        models[res.class_name or Path(path).stem] = res.model
    comp = build_composite(
        models, prob_out=args.prob_out, scaler=load_model(args.scaler),
        frame_step=args.frame_step, decoding=args.decoding,
        durations=_durations(args, args.segments, args.frame_step),
    )
    save_model(args.out, comp)
    progress(
        "composite",
        f"{len(models)} classes, {comp.model.n_components} states, probOut {args.prob_out}, "
        f"decoding {comp.decoding}" + _duration_note(comp.durations),
    )


def _duration_note(d) -> str:
    if d is None:
        return ""
    return ", minimum durations " + ", ".join(f"{k} {v:.2f} s" for k, v in d.min_s.items())


def cmd_train_discriminative(args: argparse.Namespace) -> None:
    """Train the second annotator on peak (emotion) and neutral frames of IE takes."""
    from lsfcorpus.annotation.discriminative import train_discriminative
    from lsfcorpus.annotation.persist import save_model
    from lsfcorpus.annotation.trainset import discriminative_labels

    t0 = time.perf_counter()
    takes, scaler = _training_data(args)
    Xs, ys = discriminative_labels(takes)
    model = train_discriminative(
        Xs, ys, prob_out=args.prob_out, scaler=scaler, frame_step=args.frame_step,
        decoding=args.decoding, durations=_durations(args, args.segments, args.frame_step),
    )
    save_model(args.out, model)
    progress(
        "train-discriminative", f"{len(takes)} takes", sum(map(len, Xs)), time.perf_counter() - t0
    )


def cmd_annotate(args: argparse.Namespace) -> None:
    """Labels and confidences of both annotators for every frame, beside the manual labels."""
    from lsfcorpus.annotation.annotators import agreement, annotate_take
    from lsfcorpus.annotation.persist import load_model
    from lsfcorpus.io.tables import write_table

    t0 = time.perf_counter()
    X, meta = _coefficients(args.coefficients)
    rate = meta["rate"]
    from lsfcorpus.io.annotations import manual_labels

    manual = manual_labels(args.annotation, args.tier, len(X), rate, labels=args.labels,
                           warn=annotation_warning)
    comp = load_model(args.composite, inference=True)
    norm = load_model(args.actor_norm) if args.actor_norm else None
    if norm is None and comp.scaler is not None and comp.scaler.normalise != "none":
        raise InputError(args.composite, "normalise", f"the models normalise each actor's "
                         f"coefficients ('{comp.scaler.normalise}') and no --actor-norm was "
                         "given", "pass the actor's normalisation (lsfcorpus actor-norm)")
    temps = _temperatures(args.calibration)
    df, review_below = annotate_take(comp, load_model(args.discriminative), X, rate, manual,
                                     actor=norm, temperatures=temps,
                                     reviews=_review_models(args.calibration))
    write_table(
        args.out,
        df,
        {
            "stage": "annotate",
            "rate": rate,
            "composite": args.composite,
            "discriminative": args.discriminative,
            "actor_norm": args.actor_norm,
            "decoding": comp.decoding,
            "temperature": temps,
            "review_below": review_below or None,
            "source": str(args.coefficients),
        },
    )
    agree = agreement(df["label_hmm"].to_numpy(object), manual)
    progress(
        "annotate",
        f"{args.coefficients}"
        + (f", HMM agrees with manual on {agree:.1%}" if agree is not None else ""),
        len(X),
        time.perf_counter() - t0,
    )


def _temperatures(path: str | None) -> dict[str, float]:
    """Temperature per annotator from a calibration file (1 = uncalibrated)."""
    import json

    if not path:
        return {"hmm": 1.0, "discriminative": 1.0}
    try:
        doc = json.loads(Path(path).read_text())
        return {k: float(doc["temperature"][k]) for k in ("hmm", "discriminative")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, "temperature", f"not a calibration file ({exc})",
                         "re-run 'lsfcorpus calibrate'") from exc


def _review_models(path: str | None) -> dict:
    """Review model per annotator from a calibration file (none: the confidence alone)."""
    import json

    from lsfcorpus.annotation.review import ReviewModel

    if not path:
        return {}
    try:
        doc = json.loads(Path(path).read_text()).get("review") or {}
        return {k: ReviewModel.from_dict(v) for k, v in doc.items() if v}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(path, "review", f"not a calibration file ({exc})",
                         "re-run 'lsfcorpus calibrate'") from exc


def cmd_calibrate(args: argparse.Namespace) -> None:
    """Fit a confidence temperature per annotator on held-out IE takes (manual labels where
    the take has them, else its segmentation: peak = the emotion, neutral = neutral), or
    average other model sets' temperatures."""
    import json

    from lsfcorpus.annotation.annotators import (
        average_calibrations,
        calibrate_annotators,
        calibration_reference,
    )
    from lsfcorpus.annotation.persist import load_model
    from lsfcorpus.io.atomic import atomic_write_text
    from lsfcorpus.io.tables import read_table

    if not 0 < args.review_fraction < 1:
        raise InputError(None, "--review-fraction", f"{args.review_fraction} is not in (0, 1)",
                         "give the largest fraction of frames to flag, e.g. 0.15")
    doc: dict = {"temperature": {}, "nll": {}, "n_frames": 0, "takes": list(args.coefficients),
                 "review": {}}
    if args.coefficients:
        comp = load_model(args.composite, inference=True)
        disc = load_model(args.discriminative)
        need = comp.scaler is not None and comp.scaler.normalise != "none"
        norms = _actor_norms(args.actor_norm, len(args.coefficients), need)
        _one_per_take(args.segments, args.coefficients)
        held_out = []
        for coef, segp, norm in zip(args.coefficients, args.segments, norms, strict=True):
            X, meta = _coefficients(coef)
            seg, smeta = read_table(segp)
            manual = seg["label_manual"].to_numpy(object) if "label_manual" in seg else None
            held_out.append((X, meta["rate"], norm, calibration_reference(
                seg["phase"].to_numpy(object), smeta["emotion"], manual)))
        doc.update(calibrate_annotators(comp, disc, held_out,
                                        review_fraction=args.review_fraction))
        doc["fitted_on"] = "held-out IE takes"
    else:
        others = [json.loads(Path(p).read_text()) for p in args.others]
        doc.update(average_calibrations(others))
        doc["fitted_on"] = ("geometric mean of " + ", ".join(args.others) if others
                            else "nothing (no held-out take): uncalibrated")
        if not others:
            progress("calibrate", "warning: no held-out IE take and no other model set: "
                     "confidences are left uncalibrated (temperature 1)")
    atomic_write_text(Path(args.out), json.dumps(doc, indent=1) + "\n")
    progress("calibrate", ", ".join(f"{k} temperature {v:.3g}"
                                    for k, v in doc["temperature"].items())
             + f" ({doc['fitted_on']})")
    for name, r in doc["review"].items():
        fit = r.get("fitted", {})
        if fit.get("n_wrong"):
            progress("calibrate", f"{name} review tier on the held-out frames: "
                     f"{fit['fraction']:.1%} flagged hold {fit['error_share']:.1%} of the "
                     f"{fit['n_wrong']} wrong frames (posterior alone: "
                     f"{fit['posterior_error_share']:.1%})")


def cmd_model_set(args: argparse.Namespace) -> None:
    """Record what trained a model set beside its models, for studies labelled with it."""
    import json

    from lsfcorpus.annotation.persist import model_set_info
    from lsfcorpus.io.atomic import atomic_write_text
    from lsfcorpus.io.tables import read_meta

    takes = [f"{Path(c).parent.name}/{Path(c).stem}" for c in args.coefficients]
    rates = sorted({float(read_meta(c)["rate"]) for c in args.coefficients})
    info = model_set_info(Path(args.out).parent, args.name, takes, rates[0], args.emotions)
    atomic_write_text(Path(args.out), json.dumps(info, indent=1) + "\n")
    progress("model-set", f"{args.name}: {len(takes)} training takes of "
             f"{len(info['actors'])} actors at {rates[0]:g} Hz")


def cmd_evaluate(args: argparse.Namespace) -> None:
    """Score both annotators, pooled and leave-one-actor-out, on SE takes."""
    from lsfcorpus.annotation.evaluate import evaluate, scored_take, take_records
    from lsfcorpus.io.tables import read_meta, read_table
    from lsfcorpus.report.evaluation import write_evaluation

    records = []
    for path in args.annotations:
        p = Path(path)
        model_set, actor, take = p.parts[-3], p.parts[-2], p.stem
        if not scored_take(take):
            continue
        df, meta = read_table(p)
        records += take_records(df, meta["rate"], model_set=model_set, actor=actor, take=take)
    if not records:
        raise InputError(
            None,
            "annotations",
            "no SE take with annotations to score",
            "record SE_<emotion> takes with a manual annotation beside them",
        )
    labels = [*args.emotions, "neutral"]
    result = evaluate(records, labels=labels, review_below=args.review_below)
    result["segmentation"] = {
        f"{Path(s).parent.name}/{Path(s).stem}": read_meta(s).get("score") for s in args.segments
    }
    write_evaluation(result, args.out_dir, args.metrics)
    lines = []
    for key, val in result.get("summary", {}).items():
        lines.append(f"{key}: accuracy {val['accuracy']:.3f}, macro-F1 {val['macro_f1']:.3f}")
    progress("evaluate", "; ".join(lines) or f"{len(records)} records scored")
