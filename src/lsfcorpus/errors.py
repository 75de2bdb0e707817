"""Errors shared by every wing: bad user input, and a model that cannot be trained.

They live here, apart from the modules that raise them, so that the CLI can name them
without importing the heavy numerical stack of every stage."""

from __future__ import annotations

import errno
import math
import os
from pathlib import Path

#: Longest message field (file, field, problem, fix) in characters: a 5 MB label quoted
#: in a problem must not become a 10 MB line on stderr.
FIELD_LIMIT = 500

_CONTROL = {c: f"\\x{c:02x}" for c in range(32)} | {0x7F: "\\x7f"}


def cap(text: str, limit: int = FIELD_LIMIT) -> str:
    """``text`` on one line and at most ``limit`` characters: control characters escaped,
    the middle of a longer text replaced by an ellipsis that says how long it was.

    Examples
    --------
    >>> cap("a\\nb")
    'a\\\\x0ab'
    >>> cap("x" * 5_000_000, 60)
    'xxxxxxxxxxxxxxxxxxxxx … (5,000,000 characters) … xxxxxxxxxxx'
    """
    text = str(text)
    if len(text) <= limit and text.isprintable():
        return text
    escaped = text[: 2 * limit].translate(_CONTROL)  # escaping only lengthens
    if len(text) <= 2 * limit and len(escaped) <= limit:
        return escaped
    note = f" … ({len(text):,} characters) … "
    room = max(limit - len(note), 2)
    head = escaped[: room * 2 // 3]
    tail = text[-limit:].translate(_CONTROL)[-(room - len(head)):]
    return head + note + tail


def parse_number(text: object, path: str | Path | None, field: str, *,
                 integer: bool = False, fix: str | None = None) -> float | int:
    """Parse a header number; anything that is not a finite number (garbage, ``inf``,
    ``nan``, a value beyond float64 or a 400-digit integer) is an :class:`InputError`.

    Examples
    --------
    >>> parse_number(" 120 ", None, "DataRate")
    120.0
    >>> try:
    ...     parse_number("1e400", None, "NumFrames", integer=True)
    ... except InputError as exc:
    ...     print(exc)
    <input>: NumFrames: non-finite value '1e400'. Fix: write a plain decimal number
    """
    fix = fix or "write a plain decimal number"
    try:
        value = float(text)  # type: ignore[arg-type]
    except (ValueError, TypeError, OverflowError):
        raise InputError(path, field, f"non-numeric value {cap(repr(text), 60)}", fix) from None
    if not math.isfinite(value):
        raise InputError(path, field, f"non-finite value {cap(repr(text), 60)}", fix)
    if integer:
        if value != int(value) or abs(value) > 2**53:
            raise InputError(path, field, f"value {cap(repr(text), 60)} is not an integer "
                             "below 2^53", fix)
        return int(value)
    return value


class InputError(ValueError):
    """Bad user input. The message names the file, the field and the fix.

    The CLI turns it into one line on stderr and exit code 2.
    """

    def __init__(self, path: str | Path | None, field: str | None, problem: str, fix: str):
        self.path = None if path is None else cap(str(path), 2 * FIELD_LIMIT)
        self.field = None if field is None else cap(field)
        self.problem = cap(problem)
        self.fix = cap(fix)
        where = self.path or "<input>"
        if self.field:
            where = f"{where}: {self.field}"
        super().__init__(f"{where}: {self.problem}. Fix: {self.fix}")


class TrainingError(ValueError):
    """A class model could not be trained at any size; the message names the class and fix.

    The CLI turns it into one line on stderr and exit code 3.
    """


#: What to do when an output cannot be written, by errno name.
_OUTPUT_FIXES = {
    "ENOSPC": "free space on that disk, or put the study (results/) on one with room",
    "EDQUOT": "free space within your disk quota, or put the study on another disk",
    "EFBIG": "put the study on a file system that allows larger files",
    "EROFS": "the file system is read-only: run the study from a writable folder",
    "EACCES": "give yourself write permission on that folder (or run the study elsewhere)",
    "EPERM": "give yourself write permission on that folder (or run the study elsewhere)",
    "EIO": "check the disk (input/output error), then run again",
}
#: The errno values an output write is reported for (other OSErrors stay what they are).
OUTPUT_ERRNOS = frozenset(getattr(errno, name) for name in _OUTPUT_FIXES
                          if hasattr(errno, name))


class OutputError(OSError):
    """An output could not be written (disk full, read-only, no permission).

    The message names the file and what to do; the CLI prints it on one line and exits 4.
    Nothing half-written is left: :func:`lsfcorpus.io.atomic.atomic_path` removes its
    temporary.
    """

    def __init__(self, path: str | Path, code: int | None, detail: str = ""):
        name = errno.errorcode.get(code, "") if code else ""
        reason = os.strerror(code) if code else detail or "unknown error"
        self.path = cap(str(path), 2 * FIELD_LIMIT)
        self.field = "output"
        self.problem = cap(f"cannot write the file ({reason})")
        self.fix = _OUTPUT_FIXES.get(name, "check the folder and the disk, then run again")
        super().__init__(code, f"{self.path}: output: {self.problem}. Fix: {self.fix}")

    def __str__(self) -> str:
        return str(self.args[1])


def output_errno(error: BaseException) -> int | None:
    """The errno of an OSError raised while writing, also when a library (pyarrow) puts it
    only in the message ("[errno 28] ..."); None when it is no output failure."""
    if not isinstance(error, OSError) or isinstance(error, OutputError):
        return None
    code = error.errno
    if code is None:
        import re

        found = re.search(r"\[errno (\d+)\]", str(error), re.I)
        code = int(found.group(1)) if found else None
    return code if code in OUTPUT_ERRNOS else None
