# Synthesis (paper 2.2), one job per actor: head frame -> stabilise -> neutral -> thin-shell G
# -> retarget (eq. 1) -> strengths -> solve (eqs. 2-6) -> animation exports. The job runs the
# stage commands in one process ('lsfcorpus batch'), each as a user would type it and writing
# its own files (results/<stage>/...); then, per actor, the quality gates and the report's
# comparison of the solve modes (quality). Rules are made per actor because an actor's
# outputs are named by its takes.

STAB = config["stabilise"]
RIG_ARGS = ("--rig", config["rig"], "--rig-neutral", config["rig_neutral"],
            "--rig-units", config["rig_units"])
SOLVE_ARGS = tuple(w for key in ("l_inf", "l_sup", "s", "alpha_bounds", "alpha_thinshell",
                                 "min_visible", "tikhonov", "l1", "temporal_s")
                   for w in (f"--{key.replace('_', '-')}", config["solve"][key]))
LABELS = ("--labels", *EMOTIONS, "neutral")
QUALITY = config["quality"]
# An actor's synthesis job runs numba kernels (solve, strengths) on its threads: with fewer
# actors than cores the cores left over speed them up; otherwise one each (least CPU).
SYNTHESIS_THREADS = max(1, workflow.cores // max(1, len(ACTORS))) if workflow.cores else 1


def synthesis_commands(actor):
    """The stage commands of an actor's synthesis job, in the order they run."""
    takes = takes_of(actor)
    mm = marker_map_for(config["captures"], actor, config["marker_map"])
    head = f"results/headframe/{actor}.json"
    neutral = f"results/neutral/{actor}.json"
    gram = f"results/rig/{actor}/thinshell.npz"
    strengths = f"results/strengths/{actor}.json"
    specs = [f"{t.take}:{t.take_type}:{t.annotation or ''}" for t in takes]
    cmds = [stage("head-frame", *(t.path for t in takes), "--marker-map", mm, "--out", head,
                  "--n-rigid", STAB["n_rigid"], "--rigid-spread-mm", STAB["rigid_spread_mm"],
                  "--max-frames", STAB["head_frame_frames"],
                  "--csv-units", config["markers"]["csv_units"])]
    cmds += [stage("stabilise", t.path, "--marker-map", mm, "--out", take_file("stabilise", t),
                   "--head-frame", head, "--max-gap-s", STAB["max_gap_s"],
                   "--lowpass-hz", STAB["lowpass_hz"], "--filter-order", STAB["filter_order"],
                   "--n-rigid", STAB["n_rigid"], "--csv-units", config["markers"]["csv_units"])
             for t in takes]
    cmds.append(stage("neutral", *(take_file("stabilise", t) for t in takes), "--specs", *specs,
                      "--neutral-take", config["neutral"]["take"],
                      "--quiet-fraction", config["neutral"]["quiet_fraction"],
                      "--tier", config["annotation_tier"], *LABELS, "--out", neutral))
    cmds.append(stage("thinshell", *RIG_ARGS, "--marker-map", mm, "--k-s", config["solve"]["k_s"],
                      "--k-b", config["solve"]["k_b"], "--out", gram))
    cmds += [stage("retarget", take_file("stabilise", t), "--neutral", neutral, *RIG_ARGS,
                   "--marker-map", mm, "--kernel", config["retarget"]["kernel"],
                   "--out", take_file("retarget", t)) for t in takes]
    cmds.append(stage("strengths", *(take_file("retarget", t) for t in takes), *RIG_ARGS,
                      "--marker-map", mm, "--mode", config["solve"]["mode"], *SOLVE_ARGS,
                      "--folds", config["solve"]["cv_folds"], "--cv-rule", config["solve"]["cv_rule"],
                      "--frames", config["solve"]["cv_frames"],
                      "--temporal-frames", config["solve"]["cv_temporal_frames"],
                      "--seed", config["seed"], "--out", strengths))
    cmds += [stage("solve", take_file("retarget", t), "--gram", gram, *RIG_ARGS, "--marker-map", mm,
                   "--mode", config["solve"]["mode"], *SOLVE_ARGS, "--strengths", strengths,
                   "--out", take_file("solve", t)) for t in takes]
    cmds += [stage("export", take_file("solve", t), *RIG_ARGS,
                   "--glb", f"results/animation/{actor}/{t.take}.glb",
                   "--csv", f"results/animation/{actor}/{t.take}.arkit.csv",
                   "--stabilised", take_file("stabilise", t), "--marker-map", mm) for t in takes]
    return batch(cmds)


def synthesis_outputs(actor):
    """Every file an actor's synthesis job writes."""
    out = [f"results/headframe/{actor}.json", f"results/neutral/{actor}.json",
           f"results/rig/{actor}/thinshell.npz", f"results/strengths/{actor}.json"]
    for t in takes_of(actor):
        out += [take_file(s, t) for s in ("stabilise", "retarget", "solve")]
        out += [f"results/animation/{actor}/{t.take}{x}" for x in (".glb", ".arkit.csv")]
    return out


def quality_commands(actor):
    """The actor's quality gates (a take over a limit stops the run here, before the corpus,
    or is flagged), then one 'quality' command per take: the solve modes compared (the
    report). Apart from the synthesis job, so a new limit reruns only this job."""
    mm = marker_map_for(config["captures"], actor, config["marker_map"])
    takes = takes_of(actor)
    specs = [f"{t.take}:{t.take_type}:{t.annotation or ''}" for t in takes]
    cmds = [stage("gate", *(take_file("solve", t) for t in takes), "--specs", *specs,
                  "--actor", actor, "--neutral-take", config["neutral"]["take"],
                  "--tier", config["annotation_tier"], *LABELS, *GATE_ARGS,
                  "--out", f"results/gates/{actor}.csv")]
    for t in takes:
        truth = t.path.with_suffix(".truth.parquet")
        cmds.append(stage(
            "quality", take_file("retarget", t), "--gram", f"results/rig/{actor}/thinshell.npz",
            *RIG_ARGS, "--marker-map", mm,
            *(("--truth", truth) if truth.is_file() else ()), "--solve", take_file("solve", t),
            *(("--annotation", t.annotation) if t.annotation else ()),
            "--tier", config["annotation_tier"], *LABELS,
            "--neutral-take", config["neutral"]["take"],
            "--stabilised", take_file("stabilise", t),
            "--neutral-pose", f"results/neutral/{actor}.json",
            "--window-s", "all" if QUALITY["window_s"] is None else QUALITY["window_s"],
            *SOLVE_ARGS,
            "--out", f"results/quality/{actor}/{t.take}.csv",
            "--peak-out", f"results/quality/{actor}/{t.take}.peak.json",
            "--markers-out", f"results/quality/{actor}/{t.take}.markers.csv"))
    return batch(cmds)


def quality_outputs(actor):
    """The gate table and the per-take quality tables, peak frames and marker residuals of an
    actor."""
    return [f"results/gates/{actor}.csv"] + [f"results/quality/{actor}/{t.take}{x}"
                                             for t in takes_of(actor)
                                             for x in (".csv", ".peak.json", ".markers.csv")]


for _actor in ACTORS:

    rule:
        name:
            f"synthesis_{_actor}"
        input:
            captures=[str(t.path) for t in takes_of(_actor)],
            annotations=[str(t.annotation) for t in takes_of(_actor) if t.annotation],
            marker_map=marker_map_for(config["captures"], _actor, config["marker_map"]),
            rig=RIG_FILES,
        output:
            synthesis_outputs(_actor),
        params:
            commands=synthesis_commands(_actor),
        log:
            stderr=f"logs/synthesis/{_actor}.log",
            usage=f"logs/usage/synthesis/{_actor}.json",
        benchmark:
            f"logs/benchmarks/synthesis/{_actor}.tsv"
        resources:
            mem_mb=4000,
            runtime=120,
        threads: SYNTHESIS_THREADS
        shell:
            "{LSF} --threads {threads} --usage-out {log.usage} batch {params.commands}"
            " 2> {log.stderr}"

    rule:
        name:
            f"quality_{_actor}"
        input:
            synthesis_outputs(_actor),
            truth=[str(t.path.with_suffix(".truth.parquet")) for t in takes_of(_actor)
                   if t.path.with_suffix(".truth.parquet").is_file()],
            annotations=[str(t.annotation) for t in takes_of(_actor) if t.annotation],
        output:
            quality_outputs(_actor),
        params:
            commands=quality_commands(_actor),
        log:
            stderr=f"logs/quality/{_actor}.log",
            usage=f"logs/usage/quality/{_actor}.json",
        benchmark:
            f"logs/benchmarks/quality/{_actor}.tsv"
        resources:
            mem_mb=3000,
            runtime=60,
        threads: 1
        shell:
            "{LSF} --threads {threads} --usage-out {log.usage} batch {params.commands}"
            " 2> {log.stderr}"
