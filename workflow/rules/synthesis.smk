# Synthesis (paper 2.2): read -> head frame per actor -> stabilise -> neutral per actor
# -> retarget (eq. 1) -> solve (eqs. 2-6).


rule head_frame:
    input:
        captures=actor_captures,
        marker_map=marker_map_path,
    output:
        "results/headframe/{actor}.json",
    params:
        n_rigid=config["stabilise"]["n_rigid"],
        spread=config["stabilise"]["rigid_spread_mm"],
        frames=config["stabilise"]["head_frame_frames"],
        csv_units=config["markers"]["csv_units"],
    log:
        "logs/headframe/{actor}.log",
    benchmark:
        "logs/benchmarks/headframe/{actor}.tsv"
    resources:
        mem_mb=2000,
        runtime=20,
    threads: 1
    shell:
        "{LSF} --threads {threads} head-frame {input.captures} --marker-map {input.marker_map} --out {output}"
        " --n-rigid {params.n_rigid} --rigid-spread-mm {params.spread}"
        " --max-frames {params.frames} --csv-units {params.csv_units} 2> {log}"


rule stabilise:
    input:
        capture=capture_path,
        marker_map=marker_map_path,
        head_frame="results/headframe/{actor}.json",
    output:
        "results/stabilise/{actor}/{take}.parquet",
    params:
        max_gap_s=config["stabilise"]["max_gap_s"],
        lowpass_hz=config["stabilise"]["lowpass_hz"],
        order=config["stabilise"]["filter_order"],
        n_rigid=config["stabilise"]["n_rigid"],
        csv_units=config["markers"]["csv_units"],
    log:
        "logs/stabilise/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/stabilise/{actor}/{take}.tsv"
    resources:
        mem_mb=2000,
        runtime=20,
    threads: 1
    group: "stabilise"
    shell:
        "{LSF} --threads {threads} stabilise {input.capture} --marker-map {input.marker_map} --out {output}"
        " --head-frame {input.head_frame} --max-gap-s {params.max_gap_s} --lowpass-hz {params.lowpass_hz}"
        " --filter-order {params.order} --n-rigid {params.n_rigid} --csv-units {params.csv_units}"
        " 2> {log}"


def neutral_inputs(wildcards):
    """Every stabilised take of the actor, with the annotations that exist."""
    takes = takes_of(wildcards.actor)
    return {
        "takes": [f"results/stabilise/{t.actor}/{t.take}.parquet" for t in takes],
        "annotations": [str(t.annotation) for t in takes if t.annotation],
    }


rule neutral:
    input:
        unpack(neutral_inputs),
    output:
        "results/neutral/{actor}.json",
    params:
        take=config["neutral"]["take"],
        quiet=config["neutral"]["quiet_fraction"],
        tier=config["annotation_tier"],
        specs=neutral_specs,
        labels=" ".join(EMOTIONS + ["neutral"]),
    log:
        "logs/neutral/{actor}.log",
    benchmark:
        "logs/benchmarks/neutral/{actor}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} neutral {input.takes} --specs {params.specs} --neutral-take {params.take}"
        " --quiet-fraction {params.quiet} --tier {params.tier} --labels {params.labels}"
        " --out {output} 2> {log}"


rule thinshell:
    input:
        rig=RIG_FILES,
        marker_map=marker_map_path,
    output:
        "results/rig/{actor}/thinshell.npz",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        k_s=config["solve"]["k_s"],
        k_b=config["solve"]["k_b"],
    log:
        "logs/thinshell/{actor}.log",
    benchmark:
        "logs/benchmarks/thinshell/{actor}.tsv"
    resources:
        mem_mb=4000,
        runtime=30,
    threads: 1
    shell:
        "{LSF} --threads {threads} thinshell --rig {params.rig} --rig-neutral {params.neutral}"
        " --rig-units {params.units} --marker-map {input.marker_map} --k-s {params.k_s}"
        " --k-b {params.k_b} --out {output} 2> {log}"


rule retarget:
    input:
        stabilised="results/stabilise/{actor}/{take}.parquet",
        neutral="results/neutral/{actor}.json",
        rig=RIG_FILES,
        marker_map=marker_map_path,
    output:
        "results/retarget/{actor}/{take}.parquet",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        kernel=config["retarget"]["kernel"],
    log:
        "logs/retarget/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/retarget/{actor}/{take}.tsv"
    threads: 1
    group: "retarget"
    resources:
        mem_mb=2000,
        runtime=20,
    shell:
        "{LSF} --threads {threads} retarget {input.stabilised} --neutral {input.neutral} --rig {params.rig}"
        " --rig-neutral {params.neutral} --rig-units {params.units}"
        " --marker-map {input.marker_map} --kernel {params.kernel} --out {output} 2> {log}"


SOLVE_ARGS = (
    "--l-inf {l_inf} --l-sup {l_sup} --s {s} --alpha-bounds {alpha_bounds}"
    " --alpha-thinshell {alpha_thinshell} --min-visible {min_visible}"
    " --tikhonov {tikhonov} --l1 {l1} --temporal-s {temporal_s}"
).format(**config["solve"])


def strengths_inputs(wildcards):
    """Every retargeted take of the actor."""
    return [f"results/retarget/{t.actor}/{t.take}.parquet" for t in takes_of(wildcards.actor)]


rule strengths:
    input:
        takes=strengths_inputs,
        rig=RIG_FILES,
        marker_map=marker_map_path,
    output:
        "results/strengths/{actor}.json",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        mode=config["solve"]["mode"],
        args=SOLVE_ARGS,
        folds=config["solve"]["cv_folds"],
        rule=config["solve"]["cv_rule"],
        frames=config["solve"]["cv_frames"],
        tframes=config["solve"]["cv_temporal_frames"],
        seed=config["seed"],
    log:
        "logs/strengths/{actor}.log",
    benchmark:
        "logs/benchmarks/strengths/{actor}.tsv"
    resources:
        mem_mb=3000,
        runtime=60,
    threads: 2
    shell:
        "{LSF} --threads {threads} strengths {input.takes} --rig {params.rig} --rig-neutral {params.neutral}"
        " --rig-units {params.units} --marker-map {input.marker_map} --mode {params.mode}"
        " {params.args} --folds {params.folds} --cv-rule {params.rule} --frames {params.frames}"
        " --temporal-frames {params.tframes} --seed {params.seed} --out {output} 2> {log}"


rule solve:
    input:
        retargeted="results/retarget/{actor}/{take}.parquet",
        strengths="results/strengths/{actor}.json",
        gram="results/rig/{actor}/thinshell.npz",
        rig=RIG_FILES,
        marker_map=marker_map_path,
    output:
        "results/solve/{actor}/{take}.parquet",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        mode=config["solve"]["mode"],
        args=SOLVE_ARGS,
    log:
        "logs/solve/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/solve/{actor}/{take}.tsv"
    resources:
        mem_mb=2000,
        runtime=30,
    threads: 1
    group: "take"
    shell:
        "{LSF} --threads {threads} solve {input.retargeted} --gram {input.gram} --rig {params.rig}"
        " --rig-neutral {params.neutral} --rig-units {params.units}"
        " --marker-map {input.marker_map} --mode {params.mode} {params.args}"
        " --strengths {input.strengths} --out {output} 2> {log}"


rule quality:
    input:
        retargeted="results/retarget/{actor}/{take}.parquet",
        stabilised="results/stabilise/{actor}/{take}.parquet",
        neutral_pose="results/neutral/{actor}.json",
        solve="results/solve/{actor}/{take}.parquet",
        gram="results/rig/{actor}/thinshell.npz",
        truth=truth_path,
        annotation=annotation_path,
        rig=RIG_FILES,
        marker_map=marker_map_path,
    output:
        table="results/quality/{actor}/{take}.csv",
        peak="results/quality/{actor}/{take}.peak.json",
        markers="results/quality/{actor}/{take}.markers.csv",
    params:
        rig=config["rig"],
        neutral=config["rig_neutral"],
        units=config["rig_units"],
        args=SOLVE_ARGS,
        truth=optional_input("truth", "truth"),
        annotation=optional_input("annotation", "annotation"),
        neutral_take=config["neutral"]["take"],
        tier=config["annotation_tier"],
        labels=" ".join(EMOTIONS + ["neutral"]),
    log:
        "logs/quality/{actor}/{take}.log",
    benchmark:
        "logs/benchmarks/quality/{actor}/{take}.tsv"
    threads: 1
    group: "take"
    resources:
        mem_mb=2000,
        runtime=30,
    shell:
        "{LSF} --threads {threads} quality {input.retargeted} --gram {input.gram} --rig {params.rig}"
        " --rig-neutral {params.neutral} --rig-units {params.units} --marker-map {input.marker_map}"
        " {params.truth} --solve {input.solve} {params.annotation} --tier {params.tier}"
        " --labels {params.labels} --neutral-take {params.neutral_take}"
        " --stabilised {input.stabilised} --neutral-pose {input.neutral_pose}"
        " {params.args} --out {output.table} --peak-out {output.peak}"
        " --markers-out {output.markers} 2> {log}"


def gate_inputs(wildcards):
    """Every solved take of the actor, with the annotations that exist."""
    takes = takes_of(wildcards.actor)
    return {
        "coefficients": [f"results/solve/{t.actor}/{t.take}.parquet" for t in takes],
        "annotations": [str(t.annotation) for t in takes if t.annotation],
    }


rule gate:
    input:
        unpack(gate_inputs),
    output:
        "results/gates/{actor}.csv",
    params:
        specs=neutral_specs,
        neutral_take=config["neutral"]["take"],
        tier=config["annotation_tier"],
        labels=" ".join(EMOTIONS + ["neutral"]),
        args=GATE_ARGS,
    log:
        "logs/gate/{actor}.log",
    threads: 1
    localrule: True
    resources:
        mem_mb=1000,
        runtime=10,
    shell:
        "{LSF} --threads {threads} gate {input.coefficients} --specs {params.specs} --actor {wildcards.actor}"
        " --neutral-take {params.neutral_take} --tier {params.tier} --labels {params.labels}"
        " {params.args} --out {output} 2> {log}"
