"""Errors shared by every wing: bad user input, and a model that cannot be trained.

They live here, apart from the modules that raise them, so that the CLI can name them
without importing the heavy numerical stack of every stage."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input. The message names the file, the field and the fix.

    The CLI turns it into one line on stderr and exit code 2.
    """

    def __init__(self, path: str | Path | None, field: str | None, problem: str, fix: str):
        self.path = None if path is None else str(path)
        self.field = field
        self.problem = problem
        self.fix = fix
        where = self.path or "<input>"
        if field:
            where = f"{where}: {field}"
        super().__init__(f"{where}: {problem}. Fix: {fix}")


class TrainingError(ValueError):
    """A class model could not be trained at any size; the message names the class and fix.

    The CLI turns it into one line on stderr and exit code 3.
    """
