"""A small demo study and the workflow runner, shared by the workflow and fault tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

#: The smallest demo the schema allows (2 actors, 2 emotions, short takes, small models).
TINY = {
    "captures": "demo/captures",
    "rig": "demo/rig",
    "marker_map": "demo/marker_map.csv",
    "emotions": ["joy", "anger"],
    "seed": 11,
    "demo": {"out": "demo", "n_actors": 2, "duration_scale": 0.15},
    # The takes are 0.15 x the demo's: expression holds of 0.15-0.27 s, not 1-1.8 s.
    "segment": {"n_mix": 3, "n_iter": 15, "peak_min_hold_s": 0.05},
    # Every 2nd frame: with the temporal solve, the IE segmentation of these very short takes
    # (0.15 x the demo) left 'joy' of a leave-one-actor-out set 9 training frames at the
    # default step of 4, below the 10 a class needs (a clear TrainingError, measured).
    # The model size is fixed: these takes are too short for the model choice's held-out
    # folds to train any candidate (it would fall back to this size with a warning); the
    # cross-validated choice is tested in tests/annotation/test_modelchoice.py and built by
    # `make run`.
    "train": {"n_mix": 3, "n_seeds": 1, "n_iter": 15, "frame_step": 2,
              "model_choice": {"mode": "fixed"}},
    # A smaller strengths search (the product default is 10 folds, 600 + 1000 frames), and
    # temporal_s fixed at the value this study's search chose (0.02): the temporal_s search
    # was ~85 % of every strengths job, and each new actor of the fault tests runs one. The
    # search itself is tested by tests/synthesis/test_chain.py and test_strengths.py.
    "solve": {"cv_folds": 5, "cv_frames": 200, "cv_temporal_frames": 300, "temporal_s": 0.02},
}
CAPTURES = "demo/captures"


def env(work: Path) -> dict[str, str]:
    """The environment of a workflow run as a user's fresh shell has it: the venv is *not*
    on PATH (the README's commands call ``.venv/bin/snakemake`` by path and nothing else may
    depend on activation), HOME in the study."""
    path = [p for p in os.environ.get("PATH", "").split(os.pathsep)
            if p and Path(p).resolve() != BIN.resolve()]
    return {**os.environ, "PATH": os.pathsep.join(path or ["/usr/bin", "/bin"]), "HOME": str(work)}


def snakemake_cmd(work: Path, *extra: str) -> list[str]:
    """The repository's workflow on study ``work`` with its my.yaml, run from another folder."""
    return [
        str(BIN / "snakemake"),
        "--snakefile",
        str(REPO / "Snakefile"),
        "--directory",
        str(work),
        "--configfile",
        str(work / "my.yaml"),
        "--cores",
        "2",
        *extra,
    ]


def snakemake(work: Path, *extra: str, check: bool = False,
              timeout: float = 1800) -> subprocess.CompletedProcess:
    """Run the workflow to the end; with ``check`` a failure raises with its output.

    ``timeout`` only guards against a hang: it is far above a build's time on a quiet
    machine (1–3 min), since a 2-core machine shared with other builds runs 5–10× slower."""
    proc = subprocess.run(
        snakemake_cmd(work, *extra), cwd=REPO.parent, capture_output=True, text=True,
        env=env(work), timeout=timeout,
    )
    if check and proc.returncode:
        raise AssertionError(f"snakemake failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def readme_run_command() -> list[str]:
    """The README's own-captures run command, word for word (it names the study ``my-study``)."""
    import re
    import shlex

    text = (REPO / "README.md").read_text()
    found = re.findall(r"^(\.venv/bin/snakemake --cores 2 --directory my-study .*)$", text, re.M)
    assert found, "README: the own-captures run command is gone"
    return shlex.split(found[0])


def snakemake_as_readme(work: Path) -> subprocess.CompletedProcess:
    """Run the README's command literally from the repository, ``my-study`` being ``work``,
    in a shell environment without the venv on PATH."""
    cmd = [str(work) if w == "my-study" else w.replace("my-study/", f"{work}/")
           for w in readme_run_command()]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env(work),
                          timeout=1800)
    if proc.returncode:
        raise AssertionError(f"README command {cmd} failed:\n{proc.stdout[-3000:]}\n"
                             f"{proc.stderr[-6000:]}")
    return proc


def make_study(work: Path, config: dict = TINY) -> Path:
    """A study folder: the tiny demo and its config (my.yaml)."""
    work.mkdir(parents=True, exist_ok=True)
    (work / "my.yaml").write_text(yaml.safe_dump(config))
    subprocess.run(
        [str(BIN / "lsfcorpus"), "demo", "--config", "my.yaml"], cwd=work, check=True,
        capture_output=True, env=env(work),
    )
    return work
