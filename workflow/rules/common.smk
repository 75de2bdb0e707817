# Validation, discovery of actors and takes, and input functions. No rule bodies here.
import shlex
import sys
from pathlib import Path

from snakemake.utils import validate

from lsfcorpus.cli.batch import SEPARATOR as BATCH_SEPARATOR
from lsfcorpus.config import check_config_file
from lsfcorpus.errors import InputError
from lsfcorpus.io.study import check_study, marker_map_for, plan_study


try:  # before the schema: no YAML aliases or keys given twice, no NaN (it passes any bound)
    check_config_file(config, workflow.configfiles[-1] if workflow.configfiles else None)
except InputError as _exc:
    print(f"lsfcorpus check-config: error: {_exc}", file=sys.stderr)
    sys.exit(2)
validate(config, schema="../schemas/config.schema.yaml", set_default=True)

# Every rule calls the package through the interpreter running Snakemake, so a rule never
# depends on PATH (no venv activation needed; cluster jobs run the same interpreter).
LSF = f"{shlex.quote(sys.executable)} -m lsfcorpus"


def keep_going_asked(argv):
    """Whether the command line asks for --keep-going (-k): then single bad files do not stop
    the run before it starts; their takes' jobs fail and the others are built."""
    return any(a == "--keep-going" or (a[:1] == "-" and a[1:2].isalpha() and "k" in a[1:]
                                       and a[1:].isalpha()) for a in argv)


def study_plan():
    """The study check, the workflow's first step (the same as 'lsfcorpus check-study').

    The main process reads every take's header, marker map and annotation, prints the summary
    once on stderr and stops with one line on what cannot work; cluster and sub-job processes
    only plan from the file listing (the same plan, no output)."""
    try:
        if not workflow.is_main_process:
            return plan_study(config)
        config_path = workflow.configfiles[-1] if workflow.configfiles else None
        result = check_study(config, config_path)
    except InputError as exc:
        print(f"lsfcorpus check-study: error: {exc}", file=sys.stderr)
        sys.exit(2)
    print("\n".join(f"[check-study] {line}" for line in result.summary()), file=sys.stderr)
    if result.problems and not keep_going_asked(sys.argv):
        print(f"lsfcorpus check-study: error: {result.problems[0]}", file=sys.stderr)
        sys.exit(2)
    return result.plan


PLAN = study_plan()
EMOTIONS = list(config["emotions"])
CLASSES = EMOTIONS + [f"neutral_{e}" for e in EMOTIONS]
TAKES = {(t.actor, t.take): t for t in PLAN.takes}
ACTORS = PLAN.actors
# Frames are labelled (segment, train, annotate, evaluate, ELAN) only in an annotated study;
# PLAN.reason says why (or why not), in the summary, the corpus metadata and the report.
ANNOTATE = PLAN.annotate
# Model sets: 'pooled' trains on every actor's IE takes; 'loao-<actor>' leaves that actor out.
MODEL_SETS = list(PLAN.model_sets) or ["pooled"]
# models_from: the takes are labelled with a model set trained in another study (nothing is
# trained here, results/models is not written); SCORED: an annotated SE take scores the labels.
MODELS_FROM = PLAN.models_from
SCORED = PLAN.scored
RIG = Path(config["rig"])
RIG_FILES = sorted(str(p) for p in RIG.glob("*.obj")) if RIG.is_dir() else []


wildcard_constraints:
    actor="|".join(ACTORS),
    take="[A-Za-z0-9][A-Za-z0-9_.-]*",
    model_set="|".join(MODEL_SETS),
    emotion="|".join(EMOTIONS),


def takes_of(actor=None, take_type=None, emotion=None):
    """Takes filtered by actor, take type and emotion, sorted."""
    return [
        t
        for (a, _), t in sorted(TAKES.items())
        if (actor is None or a == actor)
        and (take_type is None or t.take_type == take_type)
        and (emotion is None or t.emotion == emotion)
    ]


def take_file(stage, t):
    """The per-take table a stage writes: results/<stage>/<actor>/<take>.parquet."""
    return f"results/{stage}/{t.actor}/{t.take}.parquet"


def annotate_file(model_set, t):
    """A take's labels by a model set."""
    return f"results/annotate/{model_set}/{t.actor}/{t.take}.parquet"


def model_file(model_set, name):
    """A file of a model set (the borrowed set's with ``models_from``)."""
    return f"{MODELS_FROM}/{name}" if MODELS_FROM else f"results/models/{model_set}/{name}"


PREVIEW = config["elan"]["preview"]


def preview_file(t):
    """The preview video of a take (elan.preview.enabled)."""
    return f"results/preview/{t.actor}/{t.take}.mp4"


def stage(*words):
    """One stage command of a batch job, quoted for the shell."""
    return shlex.join(str(w) for w in words)


def batch(commands):
    """Stage commands as the arguments of one 'lsfcorpus batch' (lsfcorpus.cli.batch)."""
    return f" {BATCH_SEPARATOR} ".join(commands)


def held_out_actors(model_set):
    """Actors a model set never sees (none for 'pooled')."""
    return list(PLAN.held_out.get(model_set, ()))


def training_actors(model_set):
    """Actors whose IE takes train a model set."""
    held = set(held_out_actors(model_set))
    return [a for a in ACTORS if a not in held]


def training_takes(model_set, emotion=None):
    """IE takes training a model set (all emotions, or one)."""
    return [t for a in training_actors(model_set) for t in takes_of(a, "IE", emotion)]


def scored_takes(model_set):
    """Takes a model set annotates: every take for 'pooled', its held-out actors' SE takes
    otherwise."""
    if model_set == "pooled":
        return takes_of()
    return [t for a in held_out_actors(model_set) for t in takes_of(a, "SE")]


def corpus_specs(wildcards):
    """actor:take:type:emotion for every take, in the order of corpus_inputs."""
    return " ".join(f"{t.actor}:{t.take}:{t.take_type}:{t.emotion or ''}" for t in takes_of())


def gate_args():
    """The quality_gates block as 'lsfcorpus gate' options (null -> off)."""
    gates = config["quality_gates"]
    opts = ["--on-fail", gates["on_fail"]]
    for key, value in gates.items():
        if key != "on_fail":
            opts += [f"--{key.replace('_', '-')}", "off" if value is None else value]
    return tuple(opts)


GATE_ARGS = gate_args()


def config_json(wildcards):
    """The resolved config as compact JSON, shell-quoted, recorded in the manifest."""
    import json
    import shlex

    return shlex.quote(json.dumps(config, sort_keys=True, separators=(",", ":")))


def get_final_output():
    """Everything 'rule all' builds."""
    out = ["results/corpus/MANIFEST.json", "reports/evaluation.html"]
    out += ["reports/metrics.json"] if SCORED else []
    for t in takes_of():
        out += [f"results/animation/{t.actor}/{t.take}.glb"]
        out += [f"results/elan/{t.actor}/{t.take}.eaf"] if ANNOTATE else []
    return out


def annotated(*paths):
    """``paths`` in an annotated study, nothing in a synthesis-only one."""
    return list(paths) if ANNOTATE else []


def scored(*paths):
    """``paths`` when the labels are scored (an annotated SE take), else nothing."""
    return list(paths) if SCORED else []


def model_provenance():
    """What the manifest records of the models: the pooled set with its provenance when
    trained here; the provenance of the borrowed set (its files are inputs) with models_from."""
    if not ANNOTATE:
        return {"models": [], "borrowed": []}
    if MODELS_FROM:
        from lsfcorpus.io.modelset import MODEL_FILES

        return {"models": ["results/annotate/models_from.json"],
                "borrowed": [f"{MODELS_FROM}/{f}" for f in MODEL_FILES]}
    files = ["composite.npz", "discriminative.npz", "calibration.json", "model_set.json"]
    return {"models": [f"results/models/pooled/{f}" for f in files], "borrowed": []}


def annotation_skipped():
    """'--annotation-skipped <why>' for the corpus of a synthesis-only study."""
    return "" if ANNOTATE else f"--annotation-skipped {shlex.quote(PLAN.reason)}"


def usage_files():
    """The usage record of every job before the manifest (lsfcorpus.io.usage): what the
    manifest and the report say the build cost."""
    files = [f"logs/usage/{kind}/{a}.json" for a in ACTORS for kind in ("synthesis", "quality")]
    files.append("logs/usage/quality_table.json")
    if ANNOTATE:
        files += [f"logs/usage/{kind}/{a}.json" for a in ACTORS for kind in ("segment", "label")]
        if MODELS_FROM:
            files.append("logs/usage/models_from.json")
        else:
            files += [f"logs/usage/train/{m}.json" for m in MODEL_SETS]
            files.append("logs/usage/calibrate/pooled.json")
    files += ["logs/usage/evaluate.json"] if SCORED else []
    files += [f"logs/usage/preview/{t.actor}/{t.take}.json" for t in takes_of()
              if PREVIEW["enabled"]]
    return files + ["logs/usage/corpus.json"]


USAGE_FILES = usage_files()
