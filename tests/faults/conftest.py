"""Fixtures of the fault tests. The tiny study itself (``study``, one workflow run per test
session, read only) is in tests/conftest.py, shared with tests/test_workflow.py; each test
copies what it needs and never writes into it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from lsfcorpus.cli import main


@pytest.fixture(scope="session")
def corpus_version(study) -> str:
    """``corpus_version`` of the uninterrupted build."""
    return json.loads((study / "results/corpus/MANIFEST.json").read_text())["corpus_version"]


@pytest.fixture
def cli(capsys, monkeypatch):
    """Run ``lsfcorpus <argv>`` in-process from a folder; return (exit code, stderr)."""

    def run(*argv: str, cwd: Path | None = None) -> tuple[int, str]:
        if cwd is not None:
            monkeypatch.chdir(cwd)
        capsys.readouterr()
        code = main([str(a) for a in argv])
        return code, capsys.readouterr().err

    return run
