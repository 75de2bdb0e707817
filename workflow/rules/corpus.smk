# Corpus (frames + segments Parquet), synthesis quality table, manifest and the HTML report.


def corpus_inputs(wildcards):
    """Per-take coefficients and pooled annotations, in one order."""
    takes = takes_of()
    return {
        "coefficients": [take_file("solve", t) for t in takes],
        "annotations": annotated(*(annotate_file("pooled", t) for t in takes)),
        "gates": [f"results/gates/{a}.csv" for a in ACTORS],
    }


rule corpus:
    input:
        unpack(corpus_inputs),
        rig=RIG_FILES,
    output:
        frames=directory("results/corpus/frames"),
        segments="results/corpus/segments.parquet",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        specs=corpus_specs,
        skipped=annotation_skipped(),
    log:
        stderr="logs/corpus.log",
        usage="logs/usage/corpus.json",
    benchmark:
        "logs/benchmarks/corpus.tsv"
    resources:
        mem_mb=4000,
        runtime=30,
    threads: 1
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} corpus --coefficients {input.coefficients}"
        " --annotations {input.annotations} --gates {input.gates} --specs {params.specs}"
        " --rig {params.rig} --rig-neutral {params.neutral} --rig-units {params.units}"
        " {params.skipped} --frames {output.frames} --segments {output.segments} 2> {log.stderr}"


rule preview:
    input:
        coefficients="results/solve/{actor}/{take}.parquet",
        rig=RIG_FILES,
    output:
        "results/preview/{actor}/{take}.mp4",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        fps=PREVIEW["fps"],
        size=PREVIEW["size"],
    log:
        stderr="logs/preview/{actor}/{take}.log",
        usage="logs/usage/preview/{actor}/{take}.json",
    benchmark:
        "logs/benchmarks/preview/{actor}/{take}.tsv"
    threads: 2
    resources:
        mem_mb=1500,
        runtime=10,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} preview {input.coefficients}"
        " --rig {params.rig} --rig-neutral {params.neutral} --rig-units {params.units}"
        " --fps {params.fps} --size {params.size} --out {output} 2> {log.stderr}"


rule quality_table:
    input:
        tables=[f"results/quality/{t.actor}/{t.take}.csv" for t in TAKES.values()],
        peaks=[f"results/quality/{t.actor}/{t.take}.peak.json" for t in TAKES.values()],
        markers=[f"results/quality/{t.actor}/{t.take}.markers.csv" for t in TAKES.values()],
        rig=RIG_FILES,
    output:
        table=report(
            "results/quality/synthesis_quality.csv",
            caption="../report/quality.rst",
            category="Synthesis",
        ),
        figure=report(
            "results/quality/modes.png", caption="../report/modes.rst", category="Synthesis"
        ),
        markers="results/quality/marker_residuals.csv",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
    log:
        stderr="logs/quality_table.log",
        usage="logs/usage/quality_table.json",
    threads: 1
    localrule: True
    resources:
        mem_mb=3000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} quality-table {input.tables}"
        " --peaks {input.peaks} --rig {params.rig} --rig-neutral {params.neutral}"
        " --rig-units {params.units} --out {output.table} --figure {output.figure}"
        " --markers {input.markers} --markers-out {output.markers} 2> {log.stderr}"


rule report:
    input:
        frames="results/corpus/frames",
        segments="results/corpus/segments.parquet",
        metrics=scored("reports/metrics.json"),
        evaluation=scored("results/evaluation"),
        models=model_provenance()["models"][:1] if MODELS_FROM else [],
        quality="results/quality/synthesis_quality.csv",
        modes="results/quality/modes.png",
        markers="results/quality/marker_residuals.csv",
        gates=[f"results/gates/{a}.csv" for a in ACTORS],
        strengths=[f"results/strengths/{a}.json" for a in ACTORS],
        manifest="results/corpus/MANIFEST.json",
    output:
        report("reports/evaluation.html", caption="../report/evaluation.rst", category="Report"),
    log:
        stderr="logs/report.log",
        usage="logs/usage/report.json",
    threads: 1
    localrule: True
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} report --results results --out {output}"
        " 2> {log.stderr}"


rule manifest:
    input:
        frames="results/corpus/frames",
        segments="results/corpus/segments.parquet",
        metrics=scored("reports/metrics.json"),
        quality="results/quality/synthesis_quality.csv",
        markers="results/quality/marker_residuals.csv",
        gates=[f"results/gates/{a}.csv" for a in ACTORS],
        models=model_provenance()["models"],
        borrowed=model_provenance()["borrowed"],
        captures=[str(t.path) for t in TAKES.values()],
        annotations=[str(t.annotation) for t in TAKES.values() if t.annotation],
        marker_maps=sorted({marker_map_for(config["captures"], a, config["marker_map"])
                            for a in ACTORS}),
        rig=RIG_FILES,
        elan=annotated(*(f"results/elan/{t.actor}/{t.take}.eaf" for t in TAKES.values())),
        animation=[f"results/animation/{t.actor}/{t.take}.glb" for t in TAKES.values()],
        previews=[preview_file(t) for t in TAKES.values()] if PREVIEW["enabled"] else [],
    output:
        "results/corpus/MANIFEST.json",
    params:
        config_json=config_json,
        usage=" ".join(USAGE_FILES),
    log:
        stderr="logs/manifest.log",
        usage="logs/usage/manifest.json",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} --usage-out {log.usage} manifest --corpus results/corpus"
        " --inputs {input.captures} {input.annotations} {input.marker_maps} {input.rig} {input.borrowed}"
        " --outputs {input.metrics} {input.quality} {input.markers} {input.gates} {input.elan} {input.animation} {input.previews}"
        " {input.models}"
        " --gates {input.gates} --study . --config-json {params.config_json}"
        " --usage {params.usage} --out {output} 2> {log.stderr}"
