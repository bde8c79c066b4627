"""The project's exception hierarchy.

Every error the tool raises on bad input derives from :class:`ForensicError`; the CLI turns
it into one clear line and a non-zero exit code. Subclasses also derive from ``ValueError``
so that library callers can catch them naturally.
"""

from __future__ import annotations


class ForensicError(Exception):
    """Base class of every error of the project."""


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
