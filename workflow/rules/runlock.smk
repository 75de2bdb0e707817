# One run per study folder (issue 13 §7): a second run on the same folder stops at once and
# names the first (pid, host, start time). The profile's `nolock` turns Snakemake's own lock
# off, because it blocks after a SIGKILL; this one is a flock that dies with its run.
# The lock is taken while the Snakefile is read, before Snakemake builds the job graph: a
# second run must not look at the first run's half-built outputs (it would stop with
# Snakemake's ProtectedOutputException instead of this message). Only the main process takes
# it (cluster jobs re-read the Snakefile); dry runs and --lint take it too, for the moments
# they run, and so refuse while a real run is going. Library: lsfcorpus.io.runlock.
from lsfcorpus.errors import InputError as _InputError
from lsfcorpus.io.runlock import acquire_run_lock as _acquire, release_run_lock as _release


if workflow.is_main_process:
    try:
        _acquire(".")
    except _InputError as _exc:
        raise SystemExit(f"lsfcorpus workflow: error: {_exc}")


onsuccess:
    _release(".")


onerror:
    _release(".")
