"""One workflow run per study folder: a second run refuses at once, naming the first.

The workflow profile turns Snakemake's own lock off (``nolock``: a SIGKILLed run would leave
it blocking until ``snakemake --unlock``), so without this two runs on one study delete each
other's outputs and fail minutes later. The Snakefile calls :func:`acquire_run_lock` while
it is read (before the job graph is built), which takes an exclusive ``flock`` on
``.snakemake/lsfcorpus-run.lock`` and writes who holds it (pid, host, start time, command).
The lock belongs to the Snakemake process: the kernel drops it when that process ends in
any way, SIGKILL included, so a killed run never leaves it blocking. Where ``flock`` is not
supported the lock file is created exclusively instead, and a lock whose process (on this
host) is gone is taken over.
"""

from __future__ import annotations

import atexit
import contextlib
import datetime as dt
import errno
import fcntl
import json
import os
import socket
import sys
from pathlib import Path

from lsfcorpus.errors import InputError
from lsfcorpus.io.atomic import _pid_alive

__all__ = ["LOCK_NAME", "acquire_run_lock", "release_run_lock", "run_lock_holder"]

#: The lock file, relative to the study folder (the workflow's working directory).
LOCK_NAME = ".snakemake/lsfcorpus-run.lock"

_held: dict[str, int] = {}  # lock path -> open descriptor, for the life of this process


def _start_ticks(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (tells a reused pid apart)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2 :].split()[19]


def run_lock_holder(folder: str | Path) -> dict | None:
    """Who the lock file of study ``folder`` names (pid, host, started, command), or None."""
    try:
        text = (Path(folder) / LOCK_NAME).read_text()
        holder = json.loads(text) if text.strip() else None
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) and holder.get("pid") else None


def _alive(holder: dict) -> bool:
    """The holder is a live process: on another host we cannot tell, so assume it is."""
    if holder.get("host") != socket.gethostname():
        return True
    pid = int(holder.get("pid", 0))
    ticks = holder.get("start_ticks")
    return _pid_alive(pid) and (ticks is None or _start_ticks(pid) in (None, ticks))


def _refuse(folder: Path, holder: dict | None) -> InputError:
    who = (f"pid {holder.get('pid')} on {holder.get('host')}, started "
           f"{holder.get('started')}: {holder.get('command', '?')}" if holder
           else "a process that has not written its name yet")
    return InputError(
        folder, "study folder", f"another workflow run is using it ({who})",
        "wait for that run to finish, or stop it; a run that was killed releases the folder "
        "by itself")


def acquire_run_lock(folder: str | Path = ".", command: list[str] | None = None) -> Path:
    """Take the run lock of study ``folder`` for this process; return the lock file.

    Raises
    ------
    InputError
        Another live run holds it; the message names its pid, host, start time and command.
    """
    folder = Path(folder).resolve()
    path = folder / LOCK_NAME
    if str(path) in _held:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "started": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
          "start_ticks": _start_ticks(os.getpid()),
          "command": " ".join(command if command is not None else sys.argv)[:300]}
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise _refuse(folder, run_lock_holder(folder)) from None
    except OSError as exc:  # no flock on this file system: exclusive creation instead
        os.close(fd)
        if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            raise
        return _acquire_by_creation(folder, path, me)
    os.ftruncate(fd, 0)
    os.write(fd, json.dumps(me).encode())
    os.fsync(fd)
    _held[str(path)] = fd
    atexit.register(release_run_lock, folder)  # a normal exit (dry run, error) empties it
    return path


def _acquire_by_creation(folder: Path, path: Path, me: dict) -> Path:
    """The lock without flock: the file's existence is the lock; a dead holder's is stale."""
    for _ in range(3):
        holder = run_lock_holder(folder)
        if holder is not None and _alive(holder):
            raise _refuse(folder, holder)
        if holder is not None or path.exists():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # stale: its run was killed
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue  # another run took it meanwhile: look again
        os.write(fd, json.dumps(me).encode())
        os.close(fd)
        _held[str(path)] = -1
        atexit.register(release_run_lock, folder)
        return path
    raise _refuse(folder, run_lock_holder(folder))


def release_run_lock(folder: str | Path = ".") -> None:
    """Give the run lock of study ``folder`` back (a no-op when this process has none)."""
    path = Path(folder).resolve() / LOCK_NAME
    fd = _held.pop(str(path), None)
    if fd is None:
        return
    if fd < 0:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        return
    os.ftruncate(fd, 0)  # the file stays (unlinking a flocked file races with a new run)
    os.close(fd)
