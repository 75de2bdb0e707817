# lsfcorpus workflow: marker captures -> blendshape coefficients -> HMM labels -> corpus + report.
# Run from any folder: snakemake --cores 2 --directory W --configfile W/my.yaml
import os

if os.path.exists("config.yaml"):

    configfile: "config.yaml"


report: "workflow/report/workflow.rst"


include: "workflow/rules/runlock.smk"  # first: before anything reads the study
include: "workflow/rules/common.smk"
include: "workflow/rules/synthesis.smk"
include: "workflow/rules/annotation.smk"
include: "workflow/rules/corpus.smk"


rule all:
    default_target: True
    input:
        get_final_output(),
