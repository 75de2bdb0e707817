# Snakemake profile for a SLURM cluster (snakemake-executor-plugin-slurm).
# Install: .venv/bin/pip install -e '.[slurm]'
# Run:     .venv/bin/snakemake --profile profiles/slurm --directory my-study --configfile my-study/my.yaml
# Every per-take stage is an independent job; models and the corpus wait for their inputs.
executor: slurm
jobs: 100                 # jobs in the queue at once
latency-wait: 60          # shared file systems show outputs late
retries: 1
rerun-incomplete: true
printshellcmds: true
default-resources:
  slurm_partition: ""     # set your partition, or leave empty for the cluster default
  slurm_account: ""       # set your account if the cluster requires one
  runtime: 30             # minutes
  mem_mb: 2000
  cpus_per_task: 1
set-resources:
  train:
    runtime: 60
    mem_mb: 4000
  corpus:
    mem_mb: 8000
  thinshell:
    mem_mb: 8000
