"""The Typer application object and the one place where errors become exit codes."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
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
            where = f"{err.filename}: " if err.filename else ""
            console_err.print(f"error: {where}{err.strerror or err}", markup=False, highlight=False)
            raise typer.Exit(EXIT_INPUT) from None

    return wrapper  # type: ignore[return-value]


def refuse_overwriting_inputs(inputs: list[Path | None], outputs: list[tuple[str, Path | None]]) -> None:
    """Evidence is never written to: refuse an output that is an input, or a folder.

    Args:
        inputs: the files the command reads (None entries are ignored).
        outputs: ``(option name, path)`` of each file the command would write.

    Raises:
        ConfigError: an output path is one of the inputs or an existing folder.
    """
    from forensic.errors import ConfigError

    resolved = {p.resolve() for p in inputs if p is not None and p.exists()}
    for option, out in outputs:
        if out is None:
            continue
        if out.exists() and out.is_dir():
            raise ConfigError(f"{option} {out}: is a directory; give a file name")
        if out.exists() and out.resolve() in resolved:
            raise ConfigError(f"{option} {out}: is an input; inputs are never written to")


def write_stdout(text: str) -> None:
    """Write machine output (JSON) to stdout, unbuffered by rich."""
    sys.stdout.write(text)
    sys.stdout.flush()
