"""The one route for what the library tells the user on stderr: warnings and progress lines.

Library code never prints. It calls :func:`warn` (``cityweaver: warning: ...``) or
:func:`info` (progress, summaries of long runs), and the command line decides with
:func:`set_quiet` whether they are shown: ``-q`` silences both, so a quiet command writes
nothing but its errors. Both go through the standard :mod:`logging` logger ``cityweaver``, so
a program using the library can attach its own handlers instead.

The handler writes to whatever ``sys.stderr`` is at the time of the call (click's test runner
and pytest replace it), not the stream that was there at import.
"""

from __future__ import annotations

import logging
import sys

LOGGER = logging.getLogger("cityweaver")
WARNING_PREFIX = "cityweaver: warning: "


class _StderrHandler(logging.Handler):
    """One line per record on the current ``sys.stderr``, flushed (a pipe reader sees it)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            prefix = WARNING_PREFIX if record.levelno >= logging.WARNING else ""
            end = getattr(record, "end", "\n")
            sys.stderr.write(prefix + record.getMessage() + end)
            sys.stderr.flush()
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


if not any(isinstance(h, _StderrHandler) for h in LOGGER.handlers):
    LOGGER.addHandler(_StderrHandler())
LOGGER.propagate = False
LOGGER.setLevel(logging.INFO)


def warn(message: str) -> None:
    """Tell the user something went wrong but the run goes on (a skipped file, a fallback)."""
    LOGGER.warning(message)


def info(message: str, end: str = "\n") -> None:
    """A progress or summary line of a long run (``end="\\r"``-style lines keep their end)."""
    LOGGER.info(message, extra={"end": end})


def set_quiet(quiet: bool) -> None:
    """Silence (``True``) or show (``False``) warnings and progress from here on."""
    LOGGER.setLevel(logging.ERROR if quiet else logging.INFO)


def is_quiet() -> bool:
    """Whether :func:`warn` and :func:`info` are silenced (passed on to worker processes)."""
    return LOGGER.level >= logging.ERROR
