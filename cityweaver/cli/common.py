"""What every command shares: ``-q``, progress lines, library errors as one-line messages."""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import click

from cityweaver import log
from cityweaver.errors import InputError

EXIT_OK, EXIT_INVALID, EXIT_USAGE = 0, 1, 2
PROGRESS_EVERY = 10.0  # seconds between progress lines


class Progress:
    """A feature stream that prints a progress line on stderr at most every PROGRESS_EVERY s.

    A city takes minutes to import or generate and must not look stuck. ``count`` gives the
    buildings done so far (default: features passed on), ``extra`` more text for the line;
    every other attribute (``epsg``, ``metadata``, ``stats``…) is the wrapped stream's.
    """

    def __init__(self, stream: Any, label: str, count: Callable[[], int] | None = None,
                 extra: Callable[[], str] | None = None) -> None:
        self._stream, self._label = stream, label
        self._count, self._extra = count, extra
        self._seen = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)

    def __iter__(self) -> Iterator[Any]:
        start = last = time.perf_counter()
        for feature in self._stream:
            self._seen += 1
            yield feature
            now = time.perf_counter()
            if now - last >= PROGRESS_EVERY:
                last = now
                n = self._count() if self._count else self._seen
                more = self._extra() if self._extra else ""
                click.echo(f"{self._label}: {n} buildings so far, {n / (now - start):.1f} "
                           f"buildings/s{more}", err=True)


zoom_option = click.option(
    "--zoom", type=click.IntRange(0, 30), default=None,
    help="XYZ --images: the zoom level to read (default: the highest present).")


def check_zoom(zoom: int | None, images: str | None) -> None:
    """--zoom names a level of an --images folder: a usage error without one."""
    if zoom is not None and not images:
        raise click.UsageError("--zoom is for an XYZ --images folder; give --images")


def quiet_option(help_text: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``-q/--quiet``: the command's own summary off, and the library's warnings and progress
    lines too (:func:`cityweaver.log.set_quiet`, set before the command runs)."""
    def silence(ctx: click.Context, param: click.Parameter, value: bool) -> bool:
        log.set_quiet(value)
        return value

    return click.option("-q", "--quiet", is_flag=True, help=help_text, callback=silence)


def fail(message: str) -> None:
    """Print ``cityweaver: error: message`` on stderr (one line: libxml2's messages end in a
    newline, some span several) and exit with code 2."""
    one_line = "; ".join(part.strip() for part in str(message).splitlines() if part.strip())
    click.echo(f"cityweaver: error: {one_line}", err=True)
    sys.exit(EXIT_USAGE)


def handle_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Decorator: InputError / OSError → one line on stderr, exit 2; Ctrl-C → exit 130."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except InputError as e:
            fail(str(e))
        except BrokenPipeError:
            sys.stderr.close()
            sys.exit(EXIT_OK)
        except OSError as e:
            fail(f"{e.filename or ''}: {e.strerror or e}".lstrip(": "))
        except KeyboardInterrupt:
            click.echo("cityweaver: interrupted", err=True)
            sys.exit(130)
        finally:  # -q lasts one command (in-process callers go on with warnings shown)
            log.set_quiet(False)

    return wrapper
