"""The project's exception hierarchy.

Every error the tool raises on bad input derives from :class:`ForensicError`; the CLI turns
it into one clear line and a non-zero exit code. Subclasses also derive from ``ValueError``
so that library callers can catch them naturally.
"""

from __future__ import annotations


class ForensicError(Exception):
    """Base class of every error of the project.

    Attributes:
        setting: the setting the error is about (a field of a setup or an argument, for
            example ``duration_s``), named at the start of the message, or None. Library
            messages name settings, never command-line flags; a setting named inside a
            message is written in single backticks (``pass `mode` to say ...``). The CLI
            tells its own flag for both (:func:`forensic.cli.app.flag_errors`,
            :mod:`forensic.app.flags`).
    """

    def __init__(self, *args: object, setting: str | None = None) -> None:
        super().__init__(*args)
        self.setting = setting

    def __reduce__(self) -> tuple[object, ...]:
        return _rebuild, (type(self), self.args, self.setting)


def _rebuild(cls: type[ForensicError], args: tuple[object, ...], setting: str | None) -> ForensicError:
    """An error back from a worker process, with its setting."""
    return cls(*args, setting=setting)


class ConfigError(ForensicError, ValueError):
    """A configuration, scenario or option is invalid (names the field)."""


class UsageError(ConfigError):
    """An option value given on the command line is invalid (names the option): the CLI
    exits 2 (usage), not 3 (input)."""


class ModelError(ForensicError, ValueError):
    """A model or observer configuration is invalid (for example unstable)."""


class TraceFormatError(ForensicError, ValueError):
    """A trace file does not follow the common trace format (names file and place)."""


class IngestError(ForensicError, ValueError):
    """An input file cannot be ingested (names the file and the place)."""
