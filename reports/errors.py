"""The reporter's error type."""

from __future__ import annotations

from forensic.errors import ForensicError


class ReportError(ForensicError, ValueError):
    """Findings cannot be reported on, or an audit cannot run (names the file or option)."""
