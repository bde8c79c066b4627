"""The Typer application object and the one place where errors become exit codes."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from forensic import __version__
from forensic.app.flags import tell
from forensic.app.guard import OutputGuard, refuse_irregular_inputs
from forensic.errors import ForensicError, UsageError
from reports.terminal import SafeConsole, strip_controls

#: Exit codes: 0 done, 1 findings (where asked), 2 usage, 3 input errors, 130 interrupted.
EXIT_FINDINGS = 1
EXIT_USAGE = 2
EXIT_INPUT = 3
EXIT_INTERRUPTED = 130

console_err = SafeConsole(stderr=True, highlight=False, soft_wrap=True)


def _flags_without_metavar() -> None:
    """Typer 0.26+ shows a ``<bool>`` type beside every flag, Typer's own ``--help`` and
    ``--install-completion`` included, which reads as if the flag took a value
    (``--fail-on-findings true`` then takes ``true`` as a path). Our flags say
    ``metavar=""``; this hides the type of Typer's own flags too."""
    core = getattr(typer, "core", None)
    option = getattr(core, "TyperOption", None)
    shown = getattr(option, "display_type_rich", None)
    if option is None or shown is None or getattr(shown, "_flag_free", False):
        return

    def display_type_rich(self: Any, ctx: Any) -> str | None:
        return "" if getattr(self, "is_flag", False) else shown(self, ctx)

    display_type_rich._flag_free = True  # type: ignore[attr-defined]
    option.display_type_rich = display_type_rich


_flags_without_metavar()

#: Each command and the module of this package that defines it (it registers itself on
#: import). A command's module is imported when the command is looked up, so ``forensic
#: replay`` does not import what the other commands need (cvxpy for ``design``, the
#: ingesters for ``audit`` and ``ingest``, scipy.stats for ``calibrate``...: about 1 s of a
#: replay's start); ``forensic --help`` and anything that lists the commands imports them all.
COMMAND_MODULES = {
    "audit": "audit", "calibrate": "calibrate", "design": "design", "evaluate": "evaluate",
    "identify": "identify", "ingest": "ingest", "inspect": "inspect", "replay": "replay",
    "report": "report", "scenarios": "simulate", "simulate": "simulate",
}


class _CommandTable(MutableMapping[str, Any]):
    """The Click commands of the application by name, each built the first time it is looked
    up (:data:`COMMAND_MODULES`); iterating lists every command, in the table's order."""

    def __init__(self, built: Mapping[str, Any]) -> None:
        self._built = dict(built)

    def _load(self, name: str) -> None:
        import importlib

        import typer.main

        importlib.import_module(f"forensic.cli.{COMMAND_MODULES[name]}")
        for info in app.registered_commands:
            assert info.callback is not None
            command_name = info.name or typer.main.get_command_name(info.callback.__name__)
            if command_name not in self._built:
                self._built[command_name] = typer.main.get_command_from_info(
                    info, pretty_exceptions_short=app.pretty_exceptions_short, rich_markup_mode=app.rich_markup_mode)

    def __getitem__(self, name: str) -> Any:
        if name not in self._built and name in COMMAND_MODULES:
            self._load(name)
        return self._built[name]

    def __setitem__(self, name: str, command: Any) -> None:
        self._built[name] = command

    def __delitem__(self, name: str) -> None:
        del self._built[name]

    def _names(self) -> list[str]:
        return [*COMMAND_MODULES, *(n for n in self._built if n not in COMMAND_MODULES)]

    def __iter__(self) -> Iterator[str]:
        names = self._names()
        for name in names:
            self.get(name)
        return iter([n for n in names if n in self._built])

    def __len__(self) -> int:
        return len(list(iter(self)))


class _Commands(typer.core.TyperGroup):
    """The application's group: its commands built when looked up (:class:`_CommandTable`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.commands = _CommandTable(self.commands)


app = typer.Typer(
    name="forensic",
    help="Offline log forensics for CAV platoons: was the platoon attacked, which vehicles, "
    "over which channel, since when, and how sure are we?",
    no_args_is_help=True,
    add_completion=True,
    rich_markup_mode="markdown",
    pretty_exceptions_enable=False,
    cls=_Commands,
)

F = TypeVar("F", bound=Callable[..., Any])

_skip_teardown = False


def skip_teardown() -> None:
    """Let the console script end this process without the interpreter's teardown once the
    command returns (:func:`forensic.cli.main`): a command calls it when everything it
    wrote is complete and no thread or child process of its is left (``forensic replay``)."""
    global _skip_teardown
    _skip_teardown = True


def skip_teardown_requested() -> bool:
    return _skip_teardown


def _version(value: bool) -> None:
    if value:
        typer.echo(f"forensic {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.", metavar=""),
    ] = False,
) -> None:
    """Offline log forensics for CAV platoons."""


def one_line(text: str) -> str:
    """A message on one line, safe for a terminal (control characters shown as ``\\xNN``)."""
    return strip_controls(" ".join(str(text).split()))


def fail(message: str) -> None:
    """Print ``error: MESSAGE`` as one line on stderr."""
    console_err.print(f"error: {one_line(message)}", markup=False, highlight=False)


def handle_errors(func: F) -> F:
    """Turn every error into one line on stderr: a bad option value (:class:`UsageError`)
    exits 2, project and OS errors 3, an interrupt 130, anything else (a bug) 3 with its type
    named; never a traceback. Typer's own usage errors (unknown option, bad type, a value
    out of an option's range) exit 2 before the command runs."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except UsageError as err:
            fail(str(err))
            raise typer.Exit(EXIT_USAGE) from None
        except ForensicError as err:
            fail(str(err))
            raise typer.Exit(EXIT_INPUT) from None
        except OSError as err:
            where = f"{err.filename}: " if err.filename else ""
            fail(f"{where}{err.strerror or err}")
            raise typer.Exit(EXIT_INPUT) from None
        except KeyboardInterrupt:
            fail("interrupted")
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except MemoryError:
            fail("out of memory")
            raise typer.Exit(EXIT_INPUT) from None
        except (typer.Exit, typer.Abort, click_exceptions()):
            raise
        except Exception as err:  # a bug: still one line, and the exit code of an error
            fail(f"internal error ({type(err).__name__}: {err}); please report it")
            raise typer.Exit(EXIT_INPUT) from None

    return wrapper  # type: ignore[return-value]


def flag_errors(flags: Mapping[str, str]) -> Callable[[F], F]:
    """A command's flags in the library's errors (:func:`forensic.app.flags.tell`): an error
    about a setting the command takes as a flag (``ForensicError.setting``, named at the start
    of its message) is told with the flag (``duration_s must be > 0`` -> ``--duration must be
    > 0``), and so is a setting the message names in backticks (``pass `mode``` -> ``pass
    --mode``); same type, same exit code.

    Args:
        flags: setting -> the command's flag (``{"duration_s": "--duration"}``).
    """

    def decorate(func: F) -> F:
        @functools.wraps(func)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            try:
                return func(*args, **kwargs)
            except ForensicError as err:
                told = tell(err, flags)
                if told is None:
                    raise
                raise told from None

        return wrapper  # type: ignore[return-value]

    return decorate


def click_exceptions() -> type[BaseException]:
    """The base class of Typer's usage errors (Typer vendors its own Click)."""
    from typer import BadParameter

    return next(c for c in BadParameter.__mro__ if c.__name__ == "ClickException")


def output_guard(inputs: list[Path | None]) -> OutputGuard:
    """The output guard of a command reading ``inputs`` (:mod:`forensic.app.guard`); an input
    that is a FIFO, device or socket is refused first (opening it could block for ever).

    Raises:
        OutputRefused: an input is not a regular file or folder.
    """
    refuse_irregular_inputs(inputs)
    return OutputGuard.reading(inputs)


def write_stdout(text: str) -> None:
    """Write machine output (JSON) to stdout, unbuffered by rich."""
    sys.stdout.write(text)
    sys.stdout.flush()
