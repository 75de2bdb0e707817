"""Atomic file writes: write beside the target, then rename, so no reader ever sees half a file.

Every output of lsfcorpus goes through :func:`atomic_path`. The temporary file (or folder)
is hidden and named ``.<target name>.part-<host>-<pid>-<random><suffix>``; it is flushed to
disk (``fsync``) and renamed onto the target only when the writer succeeded, so the target
is either the old complete file, absent, or the new complete file, even after a SIGKILL or
a power cut.

A process killed while writing leaves its hidden temporary behind. Nothing trusts it: the
workflow never names it, the corpus manifest skips hidden files. The next successful write
of the same target removes the temporaries of that target left by dead processes of this
host (:func:`stale_temporaries`); temporaries of live processes (a concurrent writer) and of
other hosts (a shared file system) are left alone.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

from lsfcorpus.errors import OutputError, output_errno

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "stale_temporaries"]

_HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:24] or "host"


def _prefix(target: Path) -> str:
    return f".{target.name}.part-"


def _pid_alive(pid: int) -> bool:
    """True when process ``pid`` exists on this host and is not a zombie (a killed writer
    stays a zombie until its parent, or init, reaps it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    except OverflowError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # no /proc (not Linux), or it just exited
        return True
    return stat[stat.rindex(")") + 2 :][:1] not in ("Z", "X")


def stale_temporaries(target: str | Path) -> list[Path]:
    """Temporaries of ``target`` left by dead writers on this host.

    Parameters
    ----------
    target : str or Path
        The final path whose leftovers are looked for (in its folder).

    Returns
    -------
    list of Path
        ``.<name>.part-<host>-<pid>-*`` entries whose host is this host and whose process
        no longer exists, sorted. Temporaries of live processes or other hosts are never
        listed.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> stale_temporaries(d / "x.txt")
    []
    """
    target = Path(target)
    pattern = re.compile(re.escape(_prefix(target)) + r"(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)-")
    try:
        entries = list(os.scandir(target.parent))
    except FileNotFoundError:
        return []
    out = []
    for entry in entries:
        m = pattern.match(entry.name)
        if m and m["host"] == _HOST and not _pid_alive(int(m["pid"])):
            out.append(Path(entry.path))
    return sorted(out)


def _raise_output_error(target: Path, exc: BaseException) -> None:
    """Raise :class:`OutputError` naming ``target`` when ``exc`` is a failed write (disk
    full, read-only file system, no permission); otherwise return (the caller re-raises)."""
    code = output_errno(exc)
    if code is not None:
        raise OutputError(target, code, str(exc)) from None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _fsync(path: Path, recursive: bool = True) -> None:
    """Flush a written file, or every file of a written folder and the folder, to disk.

    With ``recursive=False`` a folder is flushed alone (its entries, after a rename into it),
    not the files below it.
    """
    paths = [path]
    if recursive and path.is_dir():
        paths = [Path(root) / name for root, _, files in os.walk(path) for name in files]
        paths += [Path(root) for root, _, _ in os.walk(path)]
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue
        try:
            os.fsync(fd)
        except OSError:  # some file systems cannot fsync a folder
            pass
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(target: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it onto ``target``.

    The temporary path keeps the target's suffix (so libraries that choose a format from
    the extension still work) and does not exist yet (many writers refuse to overwrite).
    The writer may create a file or a folder there. On success it is flushed to disk and
    renamed onto ``target`` (a folder target is replaced whole), then temporaries of the
    same target left by killed writers are removed. On any exception the temporary is
    removed and the target is left as it was; an ``OSError`` that means the disk refused
    the write (ENOSPC, EDQUOT, EROFS, EACCES, EPERM, EFBIG, EIO), from this function or from
    the writer inside, becomes :class:`~lsfcorpus.errors.OutputError` naming ``target``.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "x.txt") as tmp:
    ...     _ = tmp.write_text("hello")
    >>> (d / "x.txt").read_text(), sorted(p.name for p in d.iterdir())
    ('hello', ['x.txt'])
    """
    target = Path(target)
    suffix = "".join(target.suffixes) if suffix is None else suffix
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(
            prefix=f"{_prefix(target)}{_HOST}-{os.getpid()}-", suffix=suffix, dir=target.parent
        )
        os.close(fd)
    except OSError as exc:
        _raise_output_error(target, exc)
        raise
    tmp = Path(name)
    tmp.unlink()
    try:
        yield tmp
        _fsync(tmp)
        if tmp.is_dir() and (target.exists() or target.is_symlink()):
            _remove(target)
        os.replace(tmp, target)
        _fsync(target.parent, recursive=False)
    except BaseException as exc:
        _remove(tmp)
        _raise_output_error(target, exc)
        raise
    for leftover in stale_temporaries(target):
        _remove(leftover)


def atomic_write_bytes(target: str | Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(target: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding=encoding)
