"""Numba's disk cache for the solver kernels: filled in a child process, checked once.

Numba optimises code compiled in the running process differently from the same code loaded
from its cache (numba issue #10617), so :func:`ensure_disk_cache` compiles the kernels of
:mod:`lsfcorpus.synthesis.kernels` and :mod:`lsfcorpus.synthesis.temporal` in a child
process when the cache lacks them, and every process then loads the same machine code.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lsfcorpus.synthesis import kernels, temporal

__all__ = ["WARMING", "ensure_disk_cache", "index_file", "stale_entries", "warm_up"]

_CACHE_CHECKED = False
#: Set in the child that fills the cache (it must not start another child).
WARMING = "LSFCORPUS_NUMBA_WARM_UP"
#: The kernels solve_frames calls from Python (their callees are cached with them).
KERNELS = (kernels._solve_smooth, kernels._solve_box, temporal._band_factor,
           temporal._band_solve, temporal._frame_grad, temporal._box_step, kernels._residuals,
           kernels._box_grid)


def index_file(kernel) -> Path:
    """The index file of ``kernel`` in numba's disk cache
    (``<module file stem>.<name>-<line>.pyXY.nbi``)."""
    f = kernel.py_func
    code = f.__code__
    v = f"py{sys.version_info.major}{sys.version_info.minor}"
    return Path(kernel.stats.cache_path) / (
        f"{Path(code.co_filename).stem}.{f.__qualname__}-{code.co_firstlineno}.{v}.nbi")


def stale_entries(entries: list[tuple[Path, Path]]) -> list[Path]:
    """The index files of ``(source file, index file)`` pairs that are missing or older than
    their own source: numba rewrites a kernel's entry only when the kernel's own module
    changed, so comparing with the newest of all the modules (as this once did) called a
    valid cache stale after any edit of another module, and every solve job then paid a
    warm-up child (1.7 s) forever."""
    return [index for source, index in entries
            if not (index.is_file() and index.stat().st_mtime >= source.stat().st_mtime)]


@contextlib.contextmanager
def _warm_up_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` in the cache folder while the cache is filled: the jobs of
    a fresh build start side by side, and without it each compiled every kernel (35 CPU-s
    per synthesis job on the demo) where one compile serves them all. Where the folder is
    not writable or ``flock`` is not supported, no lock (each process compiles)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / "lsfcorpus-warm-up.lock", os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)  # closing drops the lock


def ensure_disk_cache() -> None:
    """Compile the kernels in a child process when numba's disk cache lacks them.

    Numba optimises code compiled in the running process differently from the same code
    loaded from its cache (numba issue #10617); with fast-math reassociation the results
    differ in the last bits (measured on a demo take: residuals by 4e-16, and the corpus
    version changed). Compiling in a child and then loading from the cache makes every
    process run the same machine code, so a corpus does not depend on whether the cache
    existed when a job started. If the cache cannot be written, numba compiles here.
    """
    global _CACHE_CHECKED
    if _CACHE_CHECKED or os.environ.get(WARMING):
        return
    _CACHE_CHECKED = True
    index = [index_file(k) for k in KERNELS]
    entries = [(Path(k.py_func.__code__.co_filename), p)
               for k, p in zip(KERNELS, index, strict=True)]
    if not stale_entries(entries):
        return
    with _warm_up_lock(index[0].parent):
        if stale_entries(entries):  # another process may have filled it while we waited
            code = "from lsfcorpus.synthesis.jit import warm_up; warm_up()"
            subprocess.run([sys.executable, "-c", code], env={**os.environ, WARMING: "1"},
                           capture_output=True, check=False)
    if not all(p.is_file() for p in index):
        print(f"lsfcorpus: warning: numba could not write its cache in {index[0].parent}; "
              "the solver is compiled in every process and its results may differ in the "
              "last bits from a cached run (set NUMBA_CACHE_DIR to a writable folder)",
              file=sys.stderr)


def warm_up() -> None:
    """Compile every kernel, with the argument types of real use, on a tiny problem."""
    from lsfcorpus.synthesis.solve import SolveParams, solve_frames  # solve imports this module
    from lsfcorpus.synthesis.strengths import held_out_grid_sums

    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 4, 3))
    rest = np.zeros((4, 3))
    X = rng.uniform(size=(8, 3))
    targets = rest + (X @ basis.reshape(3, 12)).reshape(8, 4, 3)
    for mode in ("paper", "box", "temporal"):
        solve_frames(targets, rest, basis, np.eye(3), SolveParams(mode=mode), rate=100.0)
    held_out_grid_sums(targets, rest, basis, SolveParams(mode="sparse"), [[0, 1], [2, 3]],
                       (0.01, 0.1), (0.0, 0.01))
