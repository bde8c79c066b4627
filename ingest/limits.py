"""Resource limits of the ingesters: every bound on memory, time and temporary space.

A hostile or damaged input must not make an ingest allocate, inflate or wait without bound.
Each limit here is a setting with a documented default (docs/ingest.md, "Limits"), an
option of ``forensic ingest`` (``max_line_bytes`` is ``--max-line-bytes``: the CLI's table,
:data:`forensic.app.flags.LIMIT_FLAGS`). Hitting a limit is either a located one-line
:class:`~forensic.errors.IngestError` (exit 3) or, where the rest of the input can still be
read (one oversized chunk among many), a counted, located warning. Both name the limit by
its setting in single backticks (``over `max_chunk_bytes` 268435456``): a command tells its
own flag in its errors, and a warning recorded in a trace names the setting, whichever
caller (``forensic ingest``, the audit, a library user) ran the ingest.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from forensic.errors import ConfigError

KiB = 1024
MiB = 1024 * KiB
GiB = 1024 * MiB


@dataclass(frozen=True)
class Limits:
    """Bounds applied while reading inputs.

    Attributes:
        max_line_bytes: longest line of a table input (NGSIM, EPA, OpenACC), bytes.
        max_chunk_bytes: largest decompressed size of one chunk or record (MCAP, ROS 1), bytes.
        max_inflation: largest ratio of decompressed to stored size of one chunk or one
            compressed file (MCAP and ROS 1 chunks, ROS 2 ``.zstd`` files).
        max_decompressed_bytes: budget of bytes decompressed per ingest (all inputs, all
            chunks and compressed files together; ROS 2 file compression is inflated into a
            temporary folder within this budget).
        max_schema_bytes: largest message definition (MCAP schema, ROS connection or bag
            definition) that is parsed, bytes.
        max_schema_fields: most field lines in one message definition (all its types).
    """

    max_line_bytes: int = 1 * MiB
    max_chunk_bytes: int = 256 * MiB
    max_inflation: int = 1024
    max_decompressed_bytes: int = 8 * GiB
    max_schema_bytes: int = 1 * MiB
    max_schema_fields: int = 10_000

    def validate(self) -> None:
        """Raises ConfigError: a limit that is not a positive integer (its setting first)."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{f.name}: expected a positive integer, got {value!r}", setting=f.name)

    def to_json(self) -> dict[str, int]:
        return dict(sorted(asdict(self).items()))


#: Help texts, by setting (the CLI's options for the limits show these).
HELP: dict[str, str] = {
    "max_line_bytes": "Longest line of a table input (NGSIM, EPA, OpenACC), bytes.",
    "max_chunk_bytes": "Largest decompressed chunk or record of an MCAP or ROS 1 log, bytes.",
    "max_inflation": "Largest decompressed/stored ratio of a chunk or compressed bag file.",
    "max_decompressed_bytes": "Bytes decompressed per ingest, all chunks and files together.",
    "max_schema_bytes": "Largest message definition (schema) parsed, bytes.",
    "max_schema_fields": "Most field lines in one message definition.",
}


def limits_from(values: dict[str, Any]) -> Limits:
    """Limits from option values (None = default).

    Raises:
        ConfigError: a value is not a positive integer.
    """
    given = {k: v for k, v in values.items() if v is not None}
    unknown = sorted(set(given) - {f.name for f in fields(Limits)})
    if unknown:
        raise ConfigError(f"unknown limit {unknown[0]!r}")
    limits = Limits(**given)
    limits.validate()
    return limits


class Budget:
    """The decompression budget of one ingest, shared by every input and chunk."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.used = 0

    @property
    def left(self) -> int:
        return max(self.limits.max_decompressed_bytes - self.used, 0)

    def chunk_cap(self, stored: int, declared: int | None = None) -> int:
        """Most bytes one chunk of ``stored`` compressed bytes may inflate to.

        The smallest of the chunk's declared size (when given), the per-chunk limit, the
        inflation limit and what is left of the budget.
        """
        cap = min(self.limits.max_chunk_bytes, max(stored, 1) * self.limits.max_inflation, self.left)
        return cap if declared is None else min(cap, declared)

    def spend(self, n: int) -> None:
        self.used += n


__all__ = ["GiB", "HELP", "KiB", "Budget", "Limits", "MiB", "limits_from"]
