# Workflow profile: Snakemake reads this file on every run of this workflow (it looks for
# profiles/default/ beside the Snakefile); `--workflow-profile none` switches it off.
#
# Both settings make a run that was killed (SIGKILL, power cut, OOM killer, cluster time
# limit) resume with a plain `snakemake --cores 2`:
#
# - rerun-incomplete: the jobs that were running keep Snakemake's "incomplete" mark on their
#   outputs, and Snakemake would stop with IncompleteFilesException. lsfcorpus writes every
#   output atomically (to a hidden temporary beside it, renamed when complete), so a file
#   that exists is never half-written, but a killed job may have written only some of its
#   outputs: re-running it is always correct.
# - nolock: a killed run leaves its lock in .snakemake/locks and the next run would stop
#   with LockException until `snakemake --unlock`. In its place workflow/rules/runlock.smk
#   takes lsfcorpus's own lock (an flock on .snakemake/lsfcorpus-run.lock, held by the
#   Snakemake process, so the kernel drops it when a run dies): a second run on the same
#   study folder stops at once and names the first (pid, host, start time).
rerun-incomplete: true
nolock: true
