# Annotation (paper 2.3): per actor, segment its IE takes and normalise it; per model set,
# train (scaler, model choice, the per-class GMM-HMMs, composite of eqs. 7-9, discriminative)
# and, for a set that holds actors out, calibrate on their IE takes and label their SE takes;
# per actor, label every take with the pooled models (or models_from) and write its ELAN
# files. Each job runs its stage commands in one process ('lsfcorpus batch').

SEG = config["segment"]
TRAIN = config["train"]
MODEL_CHOICE = TRAIN["model_choice"]
SEGMENT_ARGS = (
    "--n-states", SEG["n_states"], "--n-mix", SEG["n_mix"], "--n-iter", SEG["n_iter"],
    "--seed", config["seed"], "--smooth-s", SEG["smooth_s"],
    "--min-duration-s", SEG["min_duration_s"], "--dwell-s", SEG["dwell_s"],
    "--dwell-prior-s", SEG["dwell_prior_s"],
    "--boundary-tolerance-s", SEG["boundary_tolerance_s"], "--peaks", SEG["peaks"],
    "--peak-fraction", SEG["peak_fraction"], "--peak-min-height", SEG["peak_min_height"],
    "--peak-min-hold-s", SEG["peak_min_hold_s"],
)
NORMALISATION = ("--normalise", TRAIN["normalise"], "--range-quantile", TRAIN["range_quantile"],
                 "--range-floor", TRAIN["range_floor"])
if MODELS_FROM:
    # A new study's actors are normalised as the borrowed models' features were (their stored
    # definition), from their own IE takes; the config's train block is not used.
    from lsfcorpus.io.modelset import read_model_source

    NORMALISATION = tuple(shlex.split(read_model_source(config["models_from"]).normalisation_args()))
DECODING = ("--decoding", config["composite"]["decoding"],
            "--min-duration-fraction", config["composite"]["min_duration_fraction"])


def segment_commands(actor):
    """Segment each IE take of the actor, then its normalisation (from those takes; an actor
    without IE takes gets one of its solve tables and no segmentation: the identity)."""
    ies = takes_of(actor, "IE")
    cmds = [stage("segment", take_file("solve", t), "--emotion", t.emotion,
                  *(("--annotation", t.annotation) if t.annotation else ()),
                  "--tier", config["annotation_tier"], *SEGMENT_ARGS, *LABELS,
                  "--out", take_file("segment", t)) for t in ies]
    coefficients = [take_file("solve", t) for t in (ies or takes_of(actor)[:1])]
    cmds.append(stage("actor-norm", "--coefficients", *coefficients,
                      "--segments", *(take_file("segment", t) for t in ies), "--actor", actor,
                      *NORMALISATION, "--out", f"results/features/{actor}.npz"))
    return batch(cmds)


def segment_outputs(actor):
    """The IE segmentations and the normalisation of an actor."""
    return [take_file("segment", t) for t in takes_of(actor, "IE")] + [
        f"results/features/{actor}.npz"]


def annotate_command(t, model_set):
    """Label one take with a model set (both annotators)."""
    return stage("annotate", take_file("solve", t),
                 "--composite", model_file(model_set, "composite.npz"),
                 "--discriminative", model_file(model_set, "discriminative.npz"),
                 *(("--annotation", t.annotation) if t.annotation else ()),
                 "--tier", config["annotation_tier"], *LABELS,
                 "--actor-norm", f"results/features/{t.actor}.npz",
                 "--calibration", model_file(model_set, "calibration.json"),
                 "--out", annotate_file(model_set, t))


def training_files(takes):
    """--coefficients, --segments and --actor-norm of a list of IE takes."""
    return ("--coefficients", *(take_file("solve", t) for t in takes),
            "--segments", *(take_file("segment", t) for t in takes),
            "--actor-norm", *(f"results/features/{t.actor}.npz" for t in takes))


def train_commands(model_set):
    """Train a model set: scaler, model choice, the class models, composite, discriminative;
    then the pooled set's provenance, or a held-out set's calibration and labels."""
    d = f"results/models/{model_set}"
    scaler = f"{d}/scaler.npz"
    takes = training_takes(model_set)
    cv = MODEL_CHOICE["mode"] == "cv"
    cmds = [stage("features", "--coefficients", *(take_file("solve", t) for t in takes),
                  "--actor-norm", *(f"results/features/{t.actor}.npz" for t in takes),
                  "--smooth-s", TRAIN["smooth_s"], *NORMALISATION, "--out", scaler)]
    if cv:
        cmds.append(stage(
            "model-choice", "--scaler", scaler, *training_files(takes), "--mode", "cv",
            "--states", *MODEL_CHOICE["states"], "--mixtures", *MODEL_CHOICE["mixtures"],
            "--covariances", *MODEL_CHOICE["covariance"],
            "--criterion", MODEL_CHOICE["criterion"], "--folds", MODEL_CHOICE["folds"],
            "--cv-frame-step", MODEL_CHOICE["frame_step"], "--cv-n-iter", MODEL_CHOICE["n_iter"],
            "--covar-floor", TRAIN["covar_floor"], "--prob-out", config["composite"]["prob_out"],
            "--frame-step", TRAIN["frame_step"], *DECODING, "--seed", config["seed"],
            "--out", f"{d}/model_choice.json", "--table", f"{d}/model_choice.csv"))
    for e in EMOTIONS:
        cmds.append(stage(
            "train", "--class", e, f"neutral_{e}", "--scaler", scaler,
            *training_files(training_takes(model_set, e)),
            "--n-states", TRAIN["n_states"], "--n-mix", TRAIN["n_mix"],
            "--n-seeds", TRAIN["n_seeds"], "--n-iter", TRAIN["n_iter"],
            "--frame-step", TRAIN["frame_step"], "--covar-floor", TRAIN["covar_floor"],
            "--covariance", TRAIN["covariance"],
            *(("--model-choice", f"{d}/model_choice.json") if cv else ()),
            "--seed", config["seed"], "--out", f"{d}/{e}.npz", f"{d}/neutral_{e}.npz"))
    segments = [take_file("segment", t) for t in takes]
    cmds.append(stage("composite", *(f"{d}/{c}.npz" for c in CLASSES), "--scaler", scaler,
                      "--prob-out", config["composite"]["prob_out"],
                      "--frame-step", TRAIN["frame_step"], "--segments", *segments, *DECODING,
                      "--out", f"{d}/composite.npz"))
    cmds.append(stage("train-discriminative", "--scaler", scaler, *training_files(takes),
                      "--prob-out", config["composite"]["prob_out"],
                      "--frame-step", TRAIN["frame_step"], *DECODING, "--seed", config["seed"],
                      "--out", f"{d}/discriminative.npz"))
    if model_set == "pooled":
        cmds.append(stage("model-set", "--name", model_set,
                          "--coefficients", *(take_file("solve", t) for t in takes),
                          "--emotions", *EMOTIONS, "--out", f"{d}/model_set.json"))
        return batch(cmds)
    held = [t for a in held_out_actors(model_set) for t in takes_of(a, "IE")]
    cmds.append(stage("calibrate", "--composite", f"{d}/composite.npz",
                      "--discriminative", f"{d}/discriminative.npz", *training_files(held),
                      "--review-fraction", config["annotate"]["review_fraction"],
                      "--out", f"{d}/calibration.json"))
    cmds += [annotate_command(t, model_set) for t in scored_takes(model_set)]
    return batch(cmds)


def train_outputs(model_set):
    """The model files of a set; a held-out set's calibration and labels too."""
    d = f"results/models/{model_set}"
    out = [f"{d}/{f}" for f in ("scaler.npz", "composite.npz", "discriminative.npz")]
    out += [f"{d}/{c}.npz" for c in CLASSES]
    if MODEL_CHOICE["mode"] == "cv":
        out += [f"{d}/model_choice.json", f"{d}/model_choice.csv"]
    if model_set == "pooled":
        return out + [f"{d}/model_set.json"]
    return out + [f"{d}/calibration.json"] + [annotate_file(model_set, t)
                                              for t in scored_takes(model_set)]


def train_inputs(model_set):
    """What a set's training reads: its training actors' IE takes (solve tables,
    segmentations, actor normalisations); for a held-out set also its held-out actors' IE
    takes (the calibration) and SE takes (the labels). A new actor without IE takes changes
    no set's inputs."""
    takes = training_takes(model_set)
    held = [t for a in held_out_actors(model_set) for t in takes_of(a, "IE")]
    scored = scored_takes(model_set) if model_set != "pooled" else []
    files = {take_file("solve", t) for t in takes + held + scored}
    files |= {take_file("segment", t) for t in takes + held}
    files |= {f"results/features/{t.actor}.npz" for t in takes + held + scored}
    return sorted(files)


def label_commands(actor):
    """Label every take of the actor with the pooled models (or models_from), then write
    each take's ELAN file."""
    cmds = [annotate_command(t, "pooled") for t in takes_of(actor)]
    for t in takes_of(actor):
        cmds.append(stage(
            "elan", annotate_file("pooled", t),
            *(("--segments", take_file("segment", t)) if t.take_type == "IE" else ()),
            "--capture", t.path, *(("--preview", preview_file(t)) if PREVIEW["enabled"] else ()),
            "--tier", config["annotation_tier"], *LABELS,
            "--review-below", config["annotate"]["review_confidence"],
            "--participant", actor, "--out", f"results/elan/{actor}/{t.take}.eaf"))
    return batch(cmds)


if ANNOTATE:
    for _actor in ACTORS:

        rule:
            name:
                f"segment_{_actor}"
            input:
                [take_file("solve", t) for t in takes_of(_actor)],
                annotations=[str(t.annotation) for t in takes_of(_actor, "IE") if t.annotation],
            output:
                segment_outputs(_actor),
            params:
                commands=segment_commands(_actor),
            log:
                stderr=f"logs/segment/{_actor}.log",
                usage=f"logs/usage/segment/{_actor}.json",
            benchmark:
                f"logs/benchmarks/segment/{_actor}.tsv"
            resources:
                mem_mb=2000,
                runtime=60,
            threads: 1
            shell:
                "{LSF} --threads {threads} --usage-out {log.usage} batch {params.commands}"
                " 2> {log.stderr}"

        rule:
            name:
                f"label_{_actor}"
            input:
                [take_file("solve", t) for t in takes_of(_actor)],
                segment_outputs(_actor),
                [model_file("pooled", f) for f in
                 ("composite.npz", "discriminative.npz", "calibration.json")],
                annotations=[str(t.annotation) for t in takes_of(_actor) if t.annotation],
                captures=[str(t.path) for t in takes_of(_actor)],
                previews=[preview_file(t) for t in takes_of(_actor)] if PREVIEW["enabled"] else [],
            output:
                [annotate_file("pooled", t) for t in takes_of(_actor)],
                [f"results/elan/{_actor}/{t.take}.eaf" for t in takes_of(_actor)],
            params:
                commands=label_commands(_actor),
            log:
                stderr=f"logs/label/{_actor}.log",
                usage=f"logs/usage/label/{_actor}.json",
            benchmark:
                f"logs/benchmarks/label/{_actor}.tsv"
            resources:
                mem_mb=2000,
                runtime=60,
            threads: 1
            shell:
                "{LSF} --threads {threads} --usage-out {log.usage} batch {params.commands}"
                " 2> {log.stderr}"


if ANNOTATE and not MODELS_FROM:
    for _set in MODEL_SETS:

        rule:
            name:
                f"train_{_set}"
            input:
                train_inputs(_set),
                annotations=[str(t.annotation) for a in held_out_actors(_set)
                             for t in takes_of(a) if t.annotation],
            output:
                train_outputs(_set),
            params:
                commands=train_commands(_set),
            log:
                stderr=f"logs/train/{_set}.log",
                usage=f"logs/usage/train/{_set}.json",
            benchmark:
                f"logs/benchmarks/train/{_set}.tsv"
            resources:
                mem_mb=4000,
                runtime=120,
            threads: 1
            shell:
                "{LSF} --threads {threads} --usage-out {log.usage} batch {params.commands}"
                " 2> {log.stderr}"

    # The pooled set has no held-out actor: its review calibration is the mean of the
    # held-out sets' (none in a one-actor study).
    rule calibrate:
        input:
            composite="results/models/pooled/composite.npz",
            discriminative="results/models/pooled/discriminative.npz",
            others=[f"results/models/{m}/calibration.json" for m in MODEL_SETS if m != "pooled"],
        output:
            "results/models/pooled/calibration.json",
        params:
            others=lambda wildcards, input: ("--from " + " ".join(input.others)
                                             if input.others else ""),
            review=config["annotate"]["review_fraction"],
        log:
            stderr="logs/calibrate/pooled.log",
            usage="logs/usage/calibrate/pooled.json",
        threads: 1
        localrule: True
        resources:
            mem_mb=2000,
            runtime=20,
        shell:
            "{LSF} --threads {threads} --usage-out {log.usage} calibrate --composite {input.composite}"
            " --discriminative {input.discriminative} {params.others}"
            " --review-fraction {params.review} --out {output} 2> {log.stderr}"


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
        stderr="logs/models_from.log",
        usage="logs/usage/models_from.json",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} models-from {params.models}"
        " --out {output} 2> {log.stderr}"


def evaluate_inputs(wildcards):
    """Annotations of every scored take, per model set, and the IE segmentations."""
    files = [annotate_file(m, t) for m in MODEL_SETS for t in scored_takes(m)]
    return {"annotations": files,
            "segments": [take_file("segment", t) for t in takes_of(take_type="IE")]}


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
        stderr="logs/evaluate.log",
        usage="logs/usage/evaluate.json",
    benchmark:
        "logs/benchmarks/evaluate.tsv"
    threads: 1
    localrule: True
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} evaluate {input.annotations}"
        " --segments {input.segments} --emotions {params.emotions} --review-below {params.review}"
        " --out-dir {output.folder} --metrics {output.metrics} 2> {log.stderr}"
