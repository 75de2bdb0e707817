"""The cluster path on a real scheduler: a single-node SLURM without accounting builds a small
study through profiles/slurm to the corpus version of a local build (``make test-slurm``)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path

import pytest

import slurmkit
import studykit
from studykit import REPO, TINY

pytestmark = [
    pytest.mark.slurm,
    pytest.mark.skipif(os.environ.get("LSF_TEST_SLURM") != "1",
                       reason="starts SLURM daemons: run by make test-slurm"),
]

#: TINY with a smaller strengths search: the comparison needs only the same study twice.
STUDY = {**TINY, "solve": {**TINY["solve"], "cv_folds": 3, "cv_frames": 100,
                           "cv_temporal_frames": 100}}
PROFILE = REPO / "profiles" / "slurm"
LOCAL_RULES = {"calibrate", "quality_table", "evaluate", "manifest", "report"}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    try:
        c = slurmkit.start(tmp_path_factory.mktemp("slurm"))
    except slurmkit.SlurmUnavailable as err:
        pytest.fail(f"SLURM could not start: {err}", pytrace=False)
    yield c
    c.stop()


def corpus_version(work: Path) -> str:
    return json.loads((work / "results/corpus/MANIFEST.json").read_text())["corpus_version"]


def test_profile_builds_the_local_corpus_version(cluster, tmp_path, capsys):
    local = studykit.make_study(tmp_path / "local", STUDY)
    remote = studykit.make_study(tmp_path / "slurm", STUDY)

    # The README's cluster command; --cores caps group jobs at the node's size; the executor's
    # first status check after 5 s instead of 40 s (a polite default on a shared cluster).
    cmd = studykit.snakemake_cmd(
        remote, "--profile", str(PROFILE), "--slurm-init-seconds-before-status-checks", "5",
        "--slurm-keep-successful-logs")
    cmd[cmd.index("--cores") + 1] = str(os.cpu_count() or 1)
    env = {k: v for k, v in studykit.env(remote).items() if k != "SLURM_CONF"}
    # One after the other: side by side on 2 cores the local build ran past 10 minutes.
    t0 = time.monotonic()
    studykit.snakemake(local, check=True, timeout=1500)
    t_local = time.monotonic() - t0
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO.parent, capture_output=True, text=True, env=env,
                          timeout=1800)
    t_slurm = time.monotonic() - t0
    code, stderr = proc.returncode, proc.stderr
    assert code == 0, f"SLURM run failed:\n{stderr[-6000:]}\n{cluster.logs()}"

    assert corpus_version(remote) == corpus_version(local)

    # One cluster job per workflow job (they are few and large: no group jobs); the tiny
    # final rules never reached the cluster.
    kinds = [p.name for p in (remote / ".snakemake" / "slurm_logs").iterdir()]
    assert not [k for k in kinds if k.startswith("group_")]
    alone = {k.removeprefix("rule_") for k in kinds if k.startswith("rule_")}
    assert not alone & LOCAL_RULES
    assert {"synthesis_actor01", "synthesis_actor02", "train_pooled"} <= alone
    submitted = re.findall(r"_slurm_rpc_submit_batch_job: JobId=(\d+)",
                           (cluster.root / "log" / "slurmctld.log").read_text())
    steps = int(re.findall(r"(\d+) of \1 steps \(100%\) done", stderr)[-1])
    assert len(submitted) == steps - len(LOCAL_RULES) - 1  # and 'all'
    with capsys.disabled():
        print(f"\nslurm: {steps} jobs, {len(submitted)} of them cluster jobs; local build "
              f"{t_local:.0f} s, SLURM build {t_slurm:.0f} s ({t_slurm / t_local:.2f}x the "
              f"local); corpus {corpus_version(remote)}")
