"""Errors that the CLI turns into one-line messages and exit code 2."""

from __future__ import annotations


class InputError(Exception):
    """Unreadable or unsupported input. The message names the file (and line when known)."""

    def __init__(self, message: str, path: str | None = None, line: int | None = None):
        self.path = path
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line else f"{path}: "
        super().__init__(f"{where}{message}")
