# One run per study folder (issue 13 §7): a second run on the same folder stops at once and
# names the first (pid, host, start time). The profile's `nolock` turns Snakemake's own lock
# off, because it blocks after a SIGKILL; this one is a flock that dies with its run.
# Dry runs (-n) do not call these handlers. Library: lsfcorpus.io.runlock.
from lsfcorpus.errors import InputError as _InputError
from lsfcorpus.io.runlock import acquire_run_lock as _acquire, release_run_lock as _release


onstart:
    try:
        _acquire(".")
    except _InputError as exc:
        raise SystemExit(f"lsfcorpus workflow: error: {exc}")


onsuccess:
    _release(".")


onerror:
    _release(".")
