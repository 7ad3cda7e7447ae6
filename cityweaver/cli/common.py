"""What every command shares: turning library errors into one-line messages and exit codes."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

import click

from cityweaver.errors import InputError

EXIT_OK, EXIT_INVALID, EXIT_USAGE = 0, 1, 2


def fail(message: str) -> None:
    """Print ``cityweaver: error: message`` on stderr and exit with code 2."""
    click.echo(f"cityweaver: error: {message}", err=True)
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

    return wrapper
