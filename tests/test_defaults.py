"""Defaults are written once, in the config schema: the CLI's options, the parameter
dataclasses and the workflow's rules all read them from there (issue 15 §2)."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import pytest

from lsfcorpus import config
from lsfcorpus.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
RULES = sorted((ROOT / "workflow" / "rules").glob("*.smk"))
#: Option defaults that are not config values: paths, names and switches of the stage itself.
NOT_CONFIG = {None, "", False, True, ".", "{}", "results", "reports/metrics.json",
              argparse.SUPPRESS}


def _stages() -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _options(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in p._actions for s in a.option_strings}


@pytest.fixture(scope="module")
def workflow_commands(tmp_path_factory) -> list[tuple[str, str, list[str]]]:
    """(job, stage, arguments) of every stage command the workflow runs on a small study
    with every optional job on (model choice, previews), from its dry run: the batch jobs'
    stage commands one by one."""
    import shlex

    import studykit
    from lsfcorpus.cli.batch import split_commands

    cfg = {**studykit.TINY, "train": {**studykit.TINY["train"], "model_choice": {"mode": "cv"}},
           "elan": {"preview": {"enabled": True}}}
    work = studykit.make_study(tmp_path_factory.mktemp("defaults") / "s", cfg)
    out = studykit.snakemake(work, "-n", "-p", check=True).stdout
    commands = []
    for line in out.splitlines():
        if " -m lsfcorpus " not in line:
            continue
        words = shlex.split(line.split(" -m lsfcorpus ", 1)[1].split(" 2> ")[0])
        while words and words[0] in ("--threads", "--usage-out"):
            words = words[2:]
        job = words[0]
        for argv in split_commands(words[1:]) if job == "batch" else [words]:
            commands.append((job, argv[0], argv[1:]))
    return commands


def test_every_config_option_defaults_to_the_schema():
    tagged = 0
    for stage, p in _stages().items():
        for a in p._actions:
            key = getattr(a, "config_key", None)
            if key is None:
                continue
            tagged += 1
            want = config.default(key)
            assert a.default == want, f"{stage} {a.option_strings[0]}: {a.default!r} != {key}"
            values = want if isinstance(want, list) else [want]
            if a.choices is not None:
                assert set(values) <= set(a.choices), f"{stage} {a.option_strings[0]}"
            if a.type is not None:  # the schema's value survives the option's own parsing
                assert [a.type(str(v)) for v in values] == values, f"{stage} {a.dest}"
    assert tagged > 80


@pytest.mark.slow
def test_every_option_a_rule_passes_with_a_default_takes_it_from_the_schema(workflow_commands):
    """A rule that passes ``--x`` fills it from the config, so the option's own default must be
    the schema's (tagged), or a by-hand run differs from the workflow's with an empty config."""
    stages = _stages()
    untagged, unknown = [], []
    run = {stage for _, stage, _ in workflow_commands}
    assert run >= {"head-frame", "stabilise", "neutral", "thinshell", "retarget", "strengths",
                   "solve", "gate", "export", "quality", "segment", "actor-norm", "features",
                   "model-choice", "train", "composite", "train-discriminative", "model-set",
                   "calibrate", "annotate", "elan", "preview", "evaluate", "corpus",
                   "quality-table", "manifest", "report"}, sorted(run)
    for where, stage, argv in workflow_commands:
        options = _options(stages[stage])
        for flag in sorted({w for w in argv if re.fullmatch(r"--[a-z][a-z0-9-]+", w)}):
            a = options.get(flag)
            if a is None:
                unknown.append(f"{where}: {stage} has no option {flag}")
            elif getattr(a, "config_key", None) is None and a.default != [] \
                    and a.default not in NOT_CONFIG:
                untagged.append(f"{where}: {stage} {flag} defaults to {a.default!r}")
    assert not unknown, "\n".join(unknown)
    assert not untagged, "\n".join(untagged)


def test_a_by_hand_stage_does_what_the_workflow_does_with_an_empty_config():
    cfg = config.validate_config({})
    args = build_parser().parse_args(["segment", "t.parquet", "--emotion", "joy", "--out", "x"])
    assert args.peaks == cfg["segment"]["peaks"] == "repetitions"
    args = build_parser().parse_args(["composite", "m.npz", "--scaler", "s", "--out", "x"])
    assert args.frame_step == cfg["train"]["frame_step"]
    assert args.decoding == cfg["composite"]["decoding"]
    args = build_parser().parse_args(["strengths", "r.parquet", "--rig", "r", "--marker-map",
                                      "m", "--out", "x"])
    assert (args.seed, args.folds) == (cfg["seed"], cfg["solve"]["cv_folds"])


@pytest.mark.parametrize("cls, section, skip", [
    ("lsfcorpus.synthesis.solve:SolveParams", "solve", {"tikhonov", "l1", "temporal_s"}),
    ("lsfcorpus.synthesis.gates:GateThresholds", "quality_gates", set()),
])
def test_parameter_dataclasses_take_the_schema_defaults(cls, section, skip):
    import importlib

    module, name = cls.split(":")
    obj = getattr(importlib.import_module(module), name)()
    keys = config.key_schema(section)["properties"]
    shared = [f.name for f in dataclasses.fields(obj) if f.name in keys and f.name not in skip]
    assert len(shared) >= 6
    for field in shared:
        assert getattr(obj, field) == config.default(f"{section}.{field}"), field
    for field in skip:  # 'auto' in the schema: cross-validated per actor, a number here
        assert config.default(f"{section}.{field}") == "auto"


def test_model_choice_settings_prob_out_and_rigid_spread_come_from_the_schema():
    from lsfcorpus.annotation.composite import PROB_OUT, check_prob_out
    from lsfcorpus.annotation.modelchoice import CVSettings
    from lsfcorpus.synthesis.headframe import RIGID_SPREAD_MM

    cv = CVSettings()
    mc = "train.model_choice"
    assert (cv.folds, cv.frame_step, cv.n_iter, cv.criterion) == tuple(
        config.default(f"{mc}.{k}") for k in ("folds", "frame_step", "n_iter", "criterion"))
    assert (cv.seed, cv.prob_out, cv.decoding) == (
        config.default("seed"), config.default("composite.prob_out"),
        config.default("composite.decoding"))
    assert PROB_OUT == config.default("composite.prob_out")
    assert RIGID_SPREAD_MM == config.default("stabilise.rigid_spread_mm")
    bounds = config.key_schema("composite.prob_out")
    for bad in (bounds["exclusiveMinimum"], bounds["exclusiveMaximum"]):
        with pytest.raises(ValueError, match=r"composite\.prob_out"):
            check_prob_out(bad)


def test_the_solve_modes_are_the_schemas():
    from lsfcorpus.cli.synthesis import SOLVE_MODES
    from lsfcorpus.synthesis.solve import MODES

    enum = config.key_schema("solve.mode")["enum"]
    assert SOLVE_MODES == enum
    assert set(MODES) | {"both"} == set(enum)


def test_an_unknown_key_is_named():
    with pytest.raises(KeyError, match=r"solve\.nope"):
        config.default("solve.nope")
