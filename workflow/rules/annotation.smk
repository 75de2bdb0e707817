# Annotation (paper 2.3): segment IE takes -> per-class GMM-HMMs -> composite (eqs. 7-9) -> labels.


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


def train_inputs(wildcards):
    """Coefficients and IE segmentations of every take training a model set, and its scaler."""
    takes = training_takes(wildcards.model_set)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
        "scaler": f"results/models/{wildcards.model_set}/scaler.npz",
    }


def scaler_inputs(wildcards):
    """Coefficients of every IE take training a model set."""
    takes = training_takes(wildcards.model_set)
    return [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes]


rule features:
    input:
        scaler_inputs,
    output:
        "results/models/{model_set}/scaler.npz",
    log:
        "logs/features/{model_set}.log",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} features --coefficients {input} --out {output} 2> {log}"


def class_train_inputs(wildcards):
    """Coefficients and IE segmentations of the takes of one emotion in a model set (the only
    data its two class models see), and the model set's scaler."""
    takes = training_takes(wildcards.model_set, wildcards.emotion)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "segments": [f"results/segment/{t.actor}/{t.take}.parquet" for t in takes],
        "scaler": f"results/models/{wildcards.model_set}/scaler.npz",
    }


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
        smooth_s=config["train"]["smooth_s"],
        covar_floor=config["train"]["covar_floor"],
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
        " --segments {input.segments} --n-states {params.n_states} --n-mix {params.n_mix}"
        " --n-seeds {params.n_seeds} --n-iter {params.n_iter} --frame-step {params.frame_step}"
        " --smooth-s {params.smooth_s} --covar-floor {params.covar_floor}"
        " --seed {params.seed} --out {output.peak} {output.neutral} 2> {log}"


rule composite:
    input:
        models=expand("results/models/{{model_set}}/{cls}.npz", cls=CLASSES),
        scaler="results/models/{model_set}/scaler.npz",
    output:
        "results/models/{model_set}/composite.npz",
    params:
        prob_out=config["composite"]["prob_out"],
        frame_step=config["train"]["frame_step"],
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
        " --frame-step {params.frame_step} --out {output} 2> {log}"


rule discriminative:
    input:
        unpack(train_inputs),
    output:
        "results/models/{model_set}/discriminative.npz",
    params:
        prob_out=config["composite"]["prob_out"],
        frame_step=config["train"]["frame_step"],
        smooth_s=config["train"]["smooth_s"],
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
        " --segments {input.segments} --prob-out {params.prob_out}"
        " --frame-step {params.frame_step} --smooth-s {params.smooth_s} --seed {params.seed}"
        " --out {output} 2> {log}"


rule annotate:
    input:
        coefficients="results/solve/{actor}/{take}.parquet",
        composite="results/models/{model_set}/composite.npz",
        discriminative="results/models/{model_set}/discriminative.npz",
        annotation=annotation_path,
    output:
        "results/annotate/{model_set}/{actor}/{take}.parquet",
    params:
        tier=config["annotation_tier"],
        labels=" ".join(EMOTIONS + ["neutral"]),
        annotation=optional_input("annotation", "annotation"),
        smooth_s=config["train"]["smooth_s"],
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
        " --labels {params.labels} --smooth-s {params.smooth_s} --out {output} 2> {log}"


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
        " --emotions {params.emotions}"
        " --out-dir {output.folder} --metrics {output.metrics} 2> {log}"
