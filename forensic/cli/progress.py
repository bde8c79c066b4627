"""Progress on stderr for the long commands: a bar over the simulated runs (``evaluate``,
``calibrate``, a self-calibrating ``replay``) or a spinner with the elapsed time and the
current step (``ingest``, ``replay``). Drawn only when stderr is a terminal, and never under
``--json``; machine output on stdout is untouched.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from forensic import progress as core_progress
from forensic.cli.app import console_err


class Steps:
    """What the command is doing now: ``step(text)`` names the current step."""

    def __init__(self, bar: Progress, task: TaskID):
        self._bar, self._task = bar, task

    def step(self, text: str) -> None:
        """Show ``text`` as the current step."""
        self._bar.update(self._task, description=text, refresh=True)


@contextmanager
def progress(description: str, quiet: bool = False) -> Iterator[Steps]:
    """Draw progress on stderr while the block runs (see the module docstring).

    Args:
        description: the command's first step.
        quiet: no drawing at all (``--json``).
    """
    disabled = quiet or not console_err.is_terminal
    bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), console=console_err, disable=disabled, transient=True)
    task = bar.add_task(description, total=None)

    def listener(event: str, n: int) -> None:
        if event == "start":
            bar.update(task, total=n, completed=0, refresh=True)
        else:
            bar.advance(task, n)

    with bar, core_progress.listening(listener):
        bar.refresh()
        yield Steps(bar, task)
