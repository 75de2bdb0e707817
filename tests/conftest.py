"""Fixtures shared by every wing's tests."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/studykit.py, shared by workflow tests

#: The shared data folder (ICT rig, real captures), beside the repository.
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"

#: Seed of every test RNG; override with LSFCORPUS_SEED.
SEED = int(os.environ.get("LSFCORPUS_SEED", "20160601"))


def pytest_report_header(config: pytest.Config) -> str:
    """Print the seed so a failing run can be repeated."""
    return f"lsfcorpus test seed: {SEED} (set LSFCORPUS_SEED to change)"


@pytest.fixture
def shared_dir() -> Path:
    """The /work/shared folder (resolved), or skip the test when it is absent."""
    path = SHARED.resolve()
    if not (path / "data").is_dir():
        pytest.skip(f"shared data folder not found at {path}")
    return path


@pytest.fixture(scope="session")
def study(tmp_path_factory) -> Path:
    """The tiny demo study built once per test session by the README's own-captures command,
    typed as a user would (no venv on PATH). Shared read-only by the workflow and fault
    tests: each test copies what it changes (one build instead of one per module)."""
    import fcntl

    import studykit

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        work = studykit.make_study(tmp_path_factory.mktemp("study") / "study")
        studykit.snakemake_as_readme(work)
        return work
    # pytest-xdist: the workers share one build (the first to arrive builds it under a lock,
    # the others wait for it) in the run's common temporary folder.
    shared = tmp_path_factory.getbasetemp().parent / "study-shared"
    shared.mkdir(exist_ok=True)
    work, done = shared / "study", shared / "built"
    with open(shared / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            if work.exists():  # a worker died mid-build: start again
                import shutil

                shutil.rmtree(work)
            studykit.make_study(work)
            studykit.snakemake_as_readme(work)
            done.touch()
    return work


@pytest.fixture(scope="session", autouse=True)
def user_cache(tmp_path_factory) -> Iterator[Path]:
    """The user cache of parsed rigs and Gram matrices (``$LSFCORPUS_CACHE``) of this test run,
    shared by its pytest-xdist workers and the workflow builds they start: never the tester's
    ~/.cache."""
    base = tmp_path_factory.getbasetemp()
    path = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "user-cache"
    old = os.environ.get("LSFCORPUS_CACHE")
    os.environ["LSFCORPUS_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("LSFCORPUS_CACHE", None)
    else:
        os.environ["LSFCORPUS_CACHE"] = old


@pytest.fixture(autouse=True)
def _own_working_folder(tmp_path_factory, monkeypatch) -> None:
    """Every test runs in a fresh folder of its own (issue 13 §8): a command's default
    outputs never land in the repository, where a
    study may be running beside the tests. Tests name repository files by absolute path."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))


@pytest.fixture
def rng() -> np.random.Generator:
    """A freshly seeded random generator."""
    return np.random.default_rng(SEED)
