"""Row accounting of one input: rows read, kept and rejected by reason, with located warnings.

Every row an ingester reads is either kept or rejected under exactly one reason, so that
``read = kept + sum(rejected)`` holds (``docs/ingest.md``). Each rejection or recoverable
oddity also becomes a warning record naming the file, the first place it happened, what was
expected, and how many rows it concerned; warnings are data, carried in the trace metadata.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from forensic.errors import IngestError
from forensic.trace_values import Warning as TraceWarning

#: Reasons a row fails validation (damage; ``--strict`` turns any of them into an error).
VALIDATION_REASONS: tuple[str, ...] = ("bad_cell", "nan", "impossible_value", "duplicate", "non_monotonic")
#: Reasons a valid row is left out by the selection (not damage).
SELECTION_REASONS: tuple[str, ...] = ("other_trajectory", "outside_platoon_frames")
REJECTION_REASONS: tuple[str, ...] = VALIDATION_REASONS + SELECTION_REASONS


@dataclass
class RowAccount:
    """Counts and warnings of one input file.

    Attributes:
        source: the input path as given.
        read: rows read (data rows examined; blank lines and comments are not rows).
        kept: rows that became trace samples.
        rejected: rows left out, by reason (one reason per row).
        warnings: located warning records (:class:`forensic.trace_values.Warning` records plus
            the row-rejection ``reason``, None for an oddity), in the order they were found.
    """

    source: str
    read: int = 0
    kept: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    warnings: list[dict[str, Any]] = field(default_factory=list)

    def reject(self, reason: str, count: int, location: str, message: str) -> None:
        """Record ``count`` rows rejected for ``reason``, first at ``location``.

        Raises:
            ValueError: unknown reason (a programming error, not an input error).
        """
        if reason not in REJECTION_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        if count <= 0:
            return
        self.rejected[reason] += count
        self.warnings.append(
            {**TraceWarning(reason, self.source, location, message, count).to_json(), "reason": reason})

    def warn(self, count: int, location: str, message: str, code: str = "oddity") -> None:
        """Record an oddity that does not reject rows (``count`` rows concerned)."""
        if count > 0:
            self.warnings.append(
                {**TraceWarning(code, self.source, location, message, count).to_json(), "reason": None})

    @property
    def damaged(self) -> int:
        """Rows rejected for a validation reason."""
        return sum(self.rejected[r] for r in VALIDATION_REASONS)

    def first_damage(self) -> dict[str, Any] | None:
        """The first warning of a validation rejection, if any."""
        for w in self.warnings:
            if w["reason"] in VALIDATION_REASONS:
                return w
        return None

    def rows_json(self) -> dict[str, Any]:
        """``{"read", "kept", "rejected": {reason: n}}`` with reasons sorted, zeros left out."""
        return {
            "read": self.read,
            "kept": self.kept,
            "rejected": {r: self.rejected[r] for r in sorted(self.rejected) if self.rejected[r]},
        }

    def check(self, strict: bool, strict_name: str = "strict") -> None:
        """Check ``read = kept + sum(rejected)``; under ``strict`` refuse any damage.

        Raises:
            IngestError: strict mode and a row was rejected for damage (names the first place).
            RuntimeError: the counts do not add up (a bug of the ingester, never input).
        """
        total = self.kept + sum(self.rejected.values())
        if total != self.read:
            raise RuntimeError(
                f"{self.source}: row accounting broken: read {self.read} != kept {self.kept} "
                f"+ rejected {dict(self.rejected)}"
            )
        first = self.first_damage()
        if strict and first is not None:
            raise IngestError(
                f"{self.source}: {first['location']}: {first['message']} "
                f"({self.damaged} damaged rows; {strict_name} refuses damaged input)"
            )
