# Annotation (paper 2.3): segment IE takes -> actor normalisation -> per-class GMM-HMMs ->
# composite (eqs. 7-9; decoded with label durations by default) -> labels.


rule segment:
    input:
        coefficients="results/solve/{actor}/{take}.parquet",
        annotation=annotation_path,
    output:
        "results/segment/{actor}/{take}.parquet",
    params:
        n_states=config["segment"]["n_states"],
        n_mix=config["segment"]["n_mix"],
        n_iter=config["segment"]["n_iter"],
        seed=config["seed"],
        tier=config["annotation_tier"],
        emotion=emotion_of,
        annotation=optional_input("annotation", "annotation"),
        labels=" ".join(EMOTIONS + ["neutral"]),
        extra=(
            "--smooth-s {smooth_s} --min-duration-s {min_duration_s} --dwell-s {dwell_s}"
            " --dwell-prior-s {dwell_prior_s} --boundary-tolerance-s {boundary_tolerance_s}"
            " --peaks {peaks} --peak-fraction {peak_fraction} --peak-min-height {peak_min_height}"
            " --peak-min-hold-s {peak_min_hold_s}"
        ).format(**config["segment"]),
    log:
        "logs/segment/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/segment/{actor}/{take}.tsv"
    threads: 1
    group: "take"
    resources:
        mem_mb=2000,
        runtime=30,
    shell:
        "{LSF} --threads {threads} segment {input.coefficients} --emotion {params.emotion} {params.annotation}"
        " --tier {params.tier} --n-states {params.n_states} --n-mix {params.n_mix}"
        " --n-iter {params.n_iter} --seed {params.seed} {params.extra} --labels {params.labels}"
        " --out {output} 2> {log}"


NORMALISATION = (
    "--normalise {normalise} --range-quantile {range_quantile} --range-floor {range_floor}"
).format(**config["train"])
if MODELS_FROM:
    # A new study's actors are normalised as the borrowed models' features were (their stored
    # definition), from their own IE takes; the config's train block is not used.
    from lsfcorpus.io.modelset import read_model_source

    NORMALISATION = read_model_source(config["models_from"]).normalisation_args()
DECODING = "--decoding {decoding} --min-duration-fraction {min_duration_fraction}".format(
    **config["composite"]
)


def train_inputs(wildcards):
    """Coefficients, IE segmentations and actor normalisations of every take training a
    model set, and its scaler."""
    takes = training_takes(wildcards.model_set)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
        "actor_norm": [f"results/features/{t.actor}.npz" for t in takes],
        "scaler": f"results/models/{wildcards.model_set}/scaler.npz",
    }


def actor_norm_inputs(wildcards):
    """An actor's IE takes and their segmentations (its normalisation needs no labels); an
    actor without IE takes gets one of its solve tables and no segmentation (identity)."""
    takes = takes_of(wildcards.actor, "IE")
    if not takes:
        return {"coefficients": [f"results/solve/{t.actor}/{t.take}.parquet"
                                 for t in takes_of(wildcards.actor)[:1]], "segments": []}
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
    }


rule actor_norm:
    input:
        unpack(actor_norm_inputs),
    output:
        "results/features/{actor}.npz",
    params:
        normalisation=NORMALISATION,
    log:
        "logs/actor_norm/{actor}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} actor-norm --coefficients {input.coefficients}"
        " --segments {input.segments} --actor {wildcards.actor} {params.normalisation}"
        " --out {output} 2> {log}"


def scaler_inputs(wildcards):
    """Coefficients and actor normalisations of every IE take training a model set."""
    takes = training_takes(wildcards.model_set)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "actor_norm": [f"results/features/{t.actor}.npz" for t in takes],
    }


rule features:
    input:
        unpack(scaler_inputs),
    output:
        "results/models/{model_set}/scaler.npz",
    params:
        normalisation=NORMALISATION,
        smooth_s=config["train"]["smooth_s"],
    log:
        "logs/features/{model_set}.log",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} features --coefficients {input.coefficients}"
        " --actor-norm {input.actor_norm} --smooth-s {params.smooth_s} {params.normalisation}"
        " --out {output} 2> {log}"


MODEL_CHOICE = config["train"]["model_choice"]


def class_train_inputs(wildcards):
    """Coefficients and IE segmentations of the takes of one emotion in a model set (the only
    data its two class models see), the model set's scaler and, with model_choice cv, the
    model size chosen for the set."""
    takes = training_takes(wildcards.model_set, wildcards.emotion)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
        "actor_norm": [f"results/features/{t.actor}.npz" for t in takes],
        "scaler": f"results/models/{wildcards.model_set}/scaler.npz",
        "choice": ([f"results/models/{wildcards.model_set}/model_choice.json"]
                   if MODEL_CHOICE["mode"] == "cv" else []),
    }


# Class model size by cross-validation over the set's IE takes (train.model_choice.mode cv):
# candidates x folds run side by side on the job's threads.
rule model_choice:
    input:
        unpack(train_inputs),
    output:
        choice="results/models/{model_set}/model_choice.json",
        table="results/models/{model_set}/model_choice.csv",
    params:
        grid=" ".join([
            "--states", *map(str, MODEL_CHOICE["states"]),
            "--mixtures", *map(str, MODEL_CHOICE["mixtures"]),
            "--covariances", *MODEL_CHOICE["covariance"],
        ]),
        cv=("--criterion {criterion} --folds {folds} --cv-frame-step {frame_step}"
            " --cv-n-iter {n_iter}").format(**MODEL_CHOICE),
        covar_floor=config["train"]["covar_floor"],
        prob_out=config["composite"]["prob_out"],
        frame_step=config["train"]["frame_step"],
        decoding=DECODING,
        seed=config["seed"],
    log:
        "logs/model_choice/{model_set}.log",
    benchmark:
        "logs/benchmarks/model_choice/{model_set}.tsv"
    threads: 2
    resources:
        mem_mb=3000,
        runtime=60,
    shell:
        "{LSF} --threads {threads} model-choice --scaler {input.scaler} --coefficients {input.coefficients}"
        " --segments {input.segments} --actor-norm {input.actor_norm} --mode cv {params.grid}"
        " {params.cv} --covar-floor {params.covar_floor} --prob-out {params.prob_out}"
        " --frame-step {params.frame_step} {params.decoding} --seed {params.seed}"
        " --out {output.choice} --table {output.table} 2> {log}"


# HMM[emotion] and HMM[neutral_emotion] learn from the same IE takes: one job trains both.
rule train:
    input:
        unpack(class_train_inputs),
    output:
        peak="results/models/{model_set}/{emotion}.npz",
        neutral="results/models/{model_set}/neutral_{emotion}.npz",
    params:
        n_states=config["train"]["n_states"],
        n_mix=config["train"]["n_mix"],
        n_seeds=config["train"]["n_seeds"],
        n_iter=config["train"]["n_iter"],
        frame_step=config["train"]["frame_step"],
        covar_floor=config["train"]["covar_floor"],
        covariance=config["train"]["covariance"],
        choice=optional_input("model-choice", "choice"),
        seed=config["seed"],
    log:
        "logs/train/{model_set}/{emotion}.log",
    benchmark:
        "logs/benchmarks/train/{model_set}/{emotion}.tsv"
    resources:
        mem_mb=3000,
        runtime=60,
    threads: 1
    shell:
        "{LSF} --threads {threads} train --class {wildcards.emotion} neutral_{wildcards.emotion}"
        " --scaler {input.scaler} --coefficients {input.coefficients}"
        " --segments {input.segments} --actor-norm {input.actor_norm}"
        " --n-states {params.n_states} --n-mix {params.n_mix}"
        " --n-seeds {params.n_seeds} --n-iter {params.n_iter} --frame-step {params.frame_step}"
        " --covar-floor {params.covar_floor} --covariance {params.covariance} {params.choice}"
        " --seed {params.seed} --out {output.peak} {output.neutral} 2> {log}"


def composite_inputs(wildcards):
    """The class models, the scaler and the IE segmentations (label durations) of a set."""
    return {
        "models": expand(f"results/models/{wildcards.model_set}/{{cls}}.npz", cls=CLASSES),
        "scaler": f"results/models/{wildcards.model_set}/scaler.npz",
        "segments": train_inputs(wildcards)["segments"],
    }


rule composite:
    input:
        unpack(composite_inputs),
    output:
        "results/models/{model_set}/composite.npz",
    params:
        prob_out=config["composite"]["prob_out"],
        frame_step=config["train"]["frame_step"],
        decoding=DECODING,
    log:
        "logs/composite/{model_set}.log",
    benchmark:
        "logs/benchmarks/composite/{model_set}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} composite {input.models} --scaler {input.scaler} --prob-out {params.prob_out}"
        " --frame-step {params.frame_step} --segments {input.segments} {params.decoding}"
        " --out {output} 2> {log}"


rule discriminative:
    input:
        unpack(train_inputs),
    output:
        "results/models/{model_set}/discriminative.npz",
    params:
        prob_out=config["composite"]["prob_out"],
        frame_step=config["train"]["frame_step"],
        decoding=DECODING,
        seed=config["seed"],
    log:
        "logs/discriminative/{model_set}.log",
    benchmark:
        "logs/benchmarks/discriminative/{model_set}.tsv"
    threads: 1
    resources:
        mem_mb=3000,
        runtime=60,
    shell:
        "{LSF} --threads {threads} train-discriminative --scaler {input.scaler} --coefficients {input.coefficients}"
        " --segments {input.segments} --actor-norm {input.actor_norm} --prob-out {params.prob_out}"
        " --frame-step {params.frame_step} {params.decoding} --seed {params.seed}"
        " --out {output} 2> {log}"


def calibrate_inputs(wildcards):
    """A leave-one-actor-out set calibrates on its held-out actor's IE takes; the pooled set
    (no held-out take) averages those calibrations."""
    models = {
        "composite": f"results/models/{wildcards.model_set}/composite.npz",
        "discriminative": f"results/models/{wildcards.model_set}/discriminative.npz",
    }
    if wildcards.model_set == "pooled":
        others = [f"results/models/{m}/calibration.json" for m in MODEL_SETS if m != "pooled"]
        return {**models, "others": others}
    takes = takes_of(wildcards.model_set.removeprefix("loao-"), "IE")
    return {
        **models,
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
        "actor_norm": [f"results/features/{t.actor}.npz" for t in takes],
    }


def calibrate_args(wildcards, input):
    """The calibrate command's take arguments (held-out takes, or other sets' files)."""
    if wildcards.model_set == "pooled":
        return "--from " + " ".join(input.others) if input.others else ""
    return (f"--coefficients {' '.join(input.coefficients)} --segments {' '.join(input.segments)}"
            f" --actor-norm {' '.join(input.actor_norm)}")


rule calibrate:
    input:
        unpack(calibrate_inputs),
    output:
        "results/models/{model_set}/calibration.json",
    params:
        takes=calibrate_args,
        review=config["annotate"]["review_fraction"],
    log:
        "logs/calibrate/{model_set}.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} calibrate --composite {input.composite}"
        " --discriminative {input.discriminative} {params.takes} --review-fraction {params.review}"
        " --out {output} 2> {log}"


rule annotate:
    input:
        coefficients="results/solve/{actor}/{take}.parquet",
        composite=model_file("composite.npz"),
        discriminative=model_file("discriminative.npz"),
        calibration=model_file("calibration.json"),
        actor_norm="results/features/{actor}.npz",
        annotation=annotation_path,
    output:
        "results/annotate/{model_set}/{actor}/{take}.parquet",
    params:
        tier=config["annotation_tier"],
        labels=" ".join(EMOTIONS + ["neutral"]),
        annotation=optional_input("annotation", "annotation"),
    log:
        "logs/annotate/{model_set}/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/annotate/{model_set}/{actor}/{take}.tsv"
    threads: 1
    group: "label"
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} annotate {input.coefficients} --composite {input.composite}"
        " --discriminative {input.discriminative} {params.annotation} --tier {params.tier}"
        " --labels {params.labels} --actor-norm {input.actor_norm}"
        " --calibration {input.calibration} --out {output} 2> {log}"


def model_set_inputs(wildcards):
    """A model set's annotators and the solve tables of its training takes."""
    return {
        **{k: f"results/models/{wildcards.model_set}/{k}.{x}" for k, x in
           (("composite", "npz"), ("discriminative", "npz"), ("calibration", "json"))},
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet"
                         for t in training_takes(wildcards.model_set)],
    }


# What trained a model set, stored beside it for studies that label with it (models_from);
# the study's MANIFEST.json lists it, which ties the models to that corpus version.
rule model_set:
    input:
        unpack(model_set_inputs),
    output:
        "results/models/{model_set}/model_set.json",
    params:
        emotions=" ".join(EMOTIONS),
    log:
        "logs/model_set/{model_set}.log",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} model-set --name {wildcards.model_set}"
        " --coefficients {input.coefficients} --emotions {params.emotions} --out {output} 2> {log}"


def models_from_inputs(wildcards):
    """The borrowed model set's files, and its study's manifest when built (its version)."""
    from lsfcorpus.io.modelset import INFO, MODEL_FILES

    folder = Path(MODELS_FROM)
    files = [str(folder / f) for f in (*MODEL_FILES, INFO) if f in MODEL_FILES or (folder / f).is_file()]
    manifest = folder.parent.parent / "corpus" / "MANIFEST.json"
    return files + ([str(manifest)] if manifest.is_file() else [])


# models_from: where the labelling models came from (files, sha256, the corpus version of the
# study that trained them), for the report and this study's manifest.
rule models_from:
    input:
        models_from_inputs,
    output:
        "results/annotate/models_from.json",
    params:
        models=shlex.quote(str(config.get("models_from") or "")),
    log:
        "logs/models_from.log",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} models-from {params.models} --out {output} 2> {log}"


def evaluate_inputs(wildcards):
    """Annotations of every scored take, per model set, and the manual labels."""
    files = []
    for model_set in MODEL_SETS:
        files += [f"results/annotate/{model_set}/{t.actor}/{t.take}.parquet"
                  for t in scored_takes(model_set)]
    return {"annotations": files, "segments": [
        f"results/segment/{t.actor}/{t.take}.parquet" for t in takes_of(take_type="IE")]}


rule evaluate:
    input:
        unpack(evaluate_inputs),
    output:
        metrics=report("reports/metrics.json", caption="../report/metrics.rst", category="Annotation"),
        folder=directory("results/evaluation"),
    params:
        emotions=" ".join(EMOTIONS),
        review=config["annotate"]["review_confidence"],
    log:
        "logs/evaluate.log",
    benchmark:
        "logs/benchmarks/evaluate.tsv"
    threads: 1
    localrule: True
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} evaluate {input.annotations} --segments {input.segments}"
        " --emotions {params.emotions} --review-below {params.review}"
        " --out-dir {output.folder} --metrics {output.metrics} 2> {log}"
