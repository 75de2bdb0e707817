"""Every CLI argument explains itself, and ``lsfcorpus --help`` reads as the pipeline runs
(issue 12 §7)."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

import pytest

from lsfcorpus.cli import PIPELINE_ORDER, build_parser

LSF = [sys.executable, "-m", "lsfcorpus"]


def _stages() -> dict[str, argparse.ArgumentParser]:
    """The registered stages and their parsers."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_argument_of_every_stage_has_a_help_line() -> None:
    offenders = [
        f"{name} {'/'.join(a.option_strings) or a.dest}"
        for name, sp in _stages().items()
        for a in sp._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()
    ]
    assert not offenders, "arguments without help: " + ", ".join(offenders)


def test_top_level_help_lists_the_stages_in_pipeline_order() -> None:
    registered = set(_stages())
    assert registered <= set(PIPELINE_ORDER), (
        f"stages missing from PIPELINE_ORDER: {sorted(registered - set(PIPELINE_ORDER))}"
    )
    assert set(PIPELINE_ORDER) <= registered, (
        f"PIPELINE_ORDER names unknown stages: {sorted(set(PIPELINE_ORDER) - registered)}"
    )
    run = subprocess.run([*LSF, "--help"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    section = run.stdout.split("stages, in pipeline order:", 1)[1]
    # Each stage opens its own line, indented by four spaces, before its help text.
    listed = re.findall(r"^ {4}(\S+)", section, flags=re.MULTILINE)
    assert listed == list(PIPELINE_ORDER)


@pytest.mark.parametrize("stage", PIPELINE_ORDER)
def test_stage_help_exits_0_and_shows_every_option(stage: str) -> None:
    run = subprocess.run([*LSF, stage, "--help"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(f"usage: lsfcorpus {stage}")
    assert run.stderr == ""
    options = [
        s for a in _stages()[stage]._actions for s in a.option_strings if s.startswith("--")
    ]
    hidden = [o for o in options if o not in run.stdout]
    assert not hidden, f"{stage} --help does not show {hidden}"
