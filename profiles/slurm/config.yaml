# Snakemake profile for a SLURM cluster (snakemake-executor-plugin-slurm, pinned in the
# 'slurm' extra). Cluster settings only: threads, mem_mb and runtime of every rule are declared
# by the rules themselves (workflow/rules/*.smk); override one with --set-resources RULE:mem_mb=N.
# Install: .venv/bin/pip install -c constraints.txt -e '.[slurm]'
# Run:     .venv/bin/snakemake --profile profiles/slurm --directory my-study --configfile my-study/my.yaml
executor: slurm
jobs: 100                 # cluster jobs in the queue at once
latency-wait: 60          # shared file systems show outputs late
retries: 1
rerun-incomplete: true
printshellcmds: true
# 'squeue' works with and without accounting (slurmdbd). Without accounting 'sacct' only answers
# "accounting storage is disabled" and the run waits forever; with accounting and a MinJobAge
# below 120 s the plugin itself falls back to 'sacct'.
slurm-status-command: squeue
default-resources:
  slurm_partition: ""     # your partition, or empty for the cluster's default partition
  slurm_account: ""       # your account where the cluster requires one; empty without accounting
# The workflow's jobs are already few and large (one per actor and stage wing, one per model
# set: issue 27), so no group components: each job is one cluster job; the tiny final ones
# (calibrate, evaluate, quality_table, manifest, report, models_from) run locally.
