"""The Typer application object and the one place where errors become exit codes."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console

from forensic import __version__
from forensic.errors import ForensicError

#: Exit codes: 0 done, 1 findings (where asked), 2 usage, 3 input errors.
EXIT_FINDINGS = 1
EXIT_USAGE = 2
EXIT_INPUT = 3

console_err = Console(stderr=True, highlight=False, soft_wrap=True)

app = typer.Typer(
    name="forensic",
    help="Offline log forensics for CAV platoons: was the platoon attacked, which vehicles, "
    "over which channel, since when, and how sure are we?",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])


def _version(value: bool) -> None:
    if value:
        typer.echo(f"forensic {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit."),
    ] = False,
) -> None:
    """Offline log forensics for CAV platoons."""


def handle_errors(func: F) -> F:
    """Turn project errors into one clear line on stderr and exit code 3."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except ForensicError as err:
            console_err.print(f"error: {err}", markup=False, highlight=False)
            raise typer.Exit(EXIT_INPUT) from None
        except OSError as err:
            console_err.print(f"error: {err.filename or ''}: {err.strerror or err}", markup=False)
            raise typer.Exit(EXIT_INPUT) from None

    return wrapper  # type: ignore[return-value]


def write_stdout(text: str) -> None:
    """Write machine output (JSON) to stdout, unbuffered by rich."""
    sys.stdout.write(text)
    sys.stdout.flush()
