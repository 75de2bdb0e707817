"""profiles/slurm holds cluster settings only; the rules declare every job's threads, memory and
run time; the executor plugin is pinned; the test cluster never overwrites a real SLURM setup.
(The profile on a running scheduler: tests/test_slurm.py, ``make test-slurm``.)"""

from __future__ import annotations

import re
import tomllib

import pytest
import yaml

import slurmkit
import studykit
from studykit import REPO, TINY

PROFILE = yaml.safe_load((REPO / "profiles" / "slurm" / "config.yaml").read_text())


def test_profile_holds_cluster_settings_only():
    # 'squeue' answers with and without accounting; 'sacct' hangs a cluster without it.
    assert PROFILE["slurm-status-command"] == "squeue"
    assert not {"set-resources", "set-threads", "cores", "resources"} & set(PROFILE)
    assert set(PROFILE["default-resources"]) == {"slurm_partition", "slurm_account"}


def test_every_cluster_job_declares_memory_and_run_time(tmp_path):
    work = studykit.make_study(tmp_path / "s", TINY)
    proc = studykit.snakemake(work, "-n", check=True)
    # Grouped jobs are listed indented under their group.
    jobs = re.findall(r"^ *(?:local)?rule (\w+):\n(?: +\w.*\n)*? +resources: (.*)$",
                      proc.stdout, re.M)
    rules = {name for name, _ in jobs}
    assert {"synthesis_actor01", "train_pooled", "label_actor02", "corpus", "manifest"} <= rules
    for name, resources in jobs:
        if name != "all":
            assert re.search(r"\bmem_mb=\d+", resources), (name, resources)
            assert re.search(r"\bruntime=\d+", resources), (name, resources)


def test_group_components_name_groups_of_the_rules():
    text = "".join(p.read_text() for p in (REPO / "workflow" / "rules").glob("*.smk"))
    groups = set(re.findall(r'^ +group: "(\w+)"$', text, re.M))
    assert groups == set(PROFILE.get("group-components") or {})


def test_the_executor_plugin_is_pinned_in_both_places():
    extra = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]["slurm"]
    pins = dict(re.findall(r"^(snakemake-executor-plugin-slurm[\w-]*)==(\S+)$",
                           (REPO / "constraints.txt").read_text(), re.M))
    assert extra == [f"snakemake-executor-plugin-slurm=={pins['snakemake-executor-plugin-slurm']}"]
    assert "snakemake-executor-plugin-slurm-jobstep" in pins


def test_a_foreign_slurm_conf_is_refused_not_overwritten(tmp_path, monkeypatch):
    conf = tmp_path / "etc" / "slurm.conf"
    conf.parent.mkdir()
    conf.write_text("ClusterName=production\n")
    monkeypatch.setattr(slurmkit, "CONF", conf)
    with pytest.raises(slurmkit.SlurmUnavailable, match="was not written by this test"):
        slurmkit.start(tmp_path / "root")
    assert conf.read_text() == "ClusterName=production\n"
    assert not (tmp_path / "root").exists()
