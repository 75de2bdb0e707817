"""Start-up cost: the workflow starts one process per job, so what a stage imports is paid
~200 times per demo build. Stages must not import the heavy stacks they do not use."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("sklearn", "hmmlearn.hmm", "hmmlearn.base", "numba", "scipy.stats")

#: What each kind of stage imports to do its work, beside the CLI itself.
STAGES = {
    "stabilise": ["lsfcorpus.io.markers", "lsfcorpus.synthesis.stabilise", "lsfcorpus.io.tables",
                  "lsfcorpus.synthesis.headframe"],
    "corpus": ["lsfcorpus.corpus.dataset", "lsfcorpus.corpus.elan", "lsfcorpus.corpus.manifest"],
}  # annotate: tests/annotation/test_persist.py runs a real annotation in a fresh process


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_a_stage_imports_no_heavy_stack_it_does_not_use(stage):
    code = "\n".join([
        "import importlib, sys",
        "from lsfcorpus.cli import build_parser, naming",
        "build_parser()",
        "with naming('x'):",
        "    pass",
        *[f"importlib.import_module({m!r})" for m in STAGES[stage]],
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]", f"{stage} imports {out.strip()}"
