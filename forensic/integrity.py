"""Integrity of the evidence behind a trace: what could be read, what was lost, and where.

Built from what the ingesters recorded in the trace metadata (docs/ingest.md): each input's
provenance record (``rows`` read/kept/rejected by reason, ``messages_lost_to_damage``,
``size_bytes``) and the located warning records. Nothing here reads the evidence again.

The *readable share* of the recording, in percent, is the smaller of two measures:

- messages: ``usable / (read + lost)``, where ``read`` counts the rows (messages) the
  ingester examined, ``lost`` the messages known to exist (from the log's own indexes) but
  lost to damage, and ``usable`` the rows read minus those rejected as damaged (a
  duplicate or a superseded message is not a loss: its content is kept in another row);
- bytes: the share of the file's bytes not left unread, from the warnings that name an
  unread range (``byte A ... skipped to the next intact chunk at byte B``: ``[A, B)``;
  ``byte A ... the rest of the file is unread``: ``[A, size)``).

A truncated file holds no trace of what followed the cut: the share is that of the file
as found, and the report says the file is truncated.
"""

from __future__ import annotations

import math
import re
from typing import Any

#: Rejection reasons whose rows are lost to damage (their content is not used anywhere).
#: Duplicates and superseded messages are kept in another row; selections are not damage.
DAMAGE_REASONS = frozenset({"bad_cell", "nan", "impossible_value", "non_monotonic", "non_monotonic_time",
                            "unknown_vehicle", "vehicle_id_mismatch"})

_BYTE = re.compile(r"\bbyte (\d+)")
_NEXT = re.compile(r"skipped to the next intact chunk at byte (\d+)")
_LOST = re.compile(r"(\d+) messages (?:lost|on a channel whose definition was lost)")


def _lost_in(warning: dict[str, Any]) -> int:
    """Messages (or damaged rows) a warning reports as lost."""
    text = str(warning.get("message", ""))
    m = _LOST.search(text)
    if m:
        return int(m.group(1))
    if warning.get("reason") in DAMAGE_REASONS:
        return int(warning.get("count") or 0)
    return 0


def _unread_range(warning: dict[str, Any], size: int | None) -> tuple[int, int] | None:
    """The byte range ``[a, b)`` a warning says was left unread, if it says so."""
    text = str(warning.get("message", ""))
    at = _BYTE.search(str(warning.get("location", "")))
    if at is None:
        return None
    a = int(at.group(1))
    nxt = _NEXT.search(text)
    if nxt:
        return a, int(nxt.group(1))
    if "rest of the file is unread" in text and size is not None:
        return a, size
    return None


def _merge(ranges: list[tuple[int, int]]) -> int:
    total, end = 0, -1
    for a, b in sorted(ranges):
        a = max(a, end)
        if b > a:
            total += b - a
            end = b
    return total


def _floor1(x: float) -> float:
    return math.floor(x * 10 + 1e-9) / 10


def input_integrity(record: dict[str, Any], warnings: list[dict[str, Any]]) -> dict[str, Any]:
    """Integrity of one input from its provenance record and its warnings.

    Returns:
        ``path``, ``sha256``, ``size_bytes``, ``format`` (the producer), ``rows_read``,
        ``rows_kept``, ``rows_damaged``, ``messages_lost``, ``unread_bytes``, ``truncated``,
        ``readable_percent`` (None when nothing was counted), ``damaged`` (bool).
    """
    rows = record.get("rows") or {}
    read = int(rows.get("read") or 0)
    rejected = rows.get("rejected") or {}
    damaged_rows = sum(int(n) for r, n in rejected.items() if r in DAMAGE_REASONS)
    lost = int(record.get("messages_lost_to_damage") or 0)
    size = record.get("size_bytes")
    size = int(size) if isinstance(size, int | float) else None
    ranges = [r for r in (_unread_range(w, size) for w in warnings) if r is not None]
    unread = _merge(ranges)
    truncated = any("truncated" in str(w.get("message", "")) for w in warnings)
    shares = []
    if read + lost > 0:
        shares.append(100.0 * (read - damaged_rows) / (read + lost))
    if size:
        shares.append(100.0 * (size - min(unread, size)) / size)
    damaged = bool(lost or damaged_rows or unread or truncated)
    pct = _floor1(min(shares)) if shares else None
    if pct is not None and damaged and pct >= 100.0:
        pct = 99.9  # something was lost: never print a damaged log as 100 %
    return {"path": record.get("path"), "sha256": record.get("sha256"), "size_bytes": size,
            "format": record.get("producer"), "rows_read": read, "rows_kept": rows.get("kept"),
            "rows_damaged": damaged_rows, "messages_lost": lost, "unread_bytes": unread,
            "truncated": truncated, "readable_percent": pct, "damaged": damaged}


def trace_integrity(provenance: list[dict[str, Any]], warnings: list[dict[str, Any]]) -> dict[str, Any]:
    """Integrity of all inputs of a trace, and its warnings with the messages each lost.

    Args:
        provenance: the trace metadata's ``provenance`` records.
        warnings: the trace metadata's ``warnings`` records (``source``, ``location``,
            ``message``, ``count``, optional ``reason``).

    Returns:
        ``status`` (``intact``, ``damaged``, or ``unknown`` when the inputs carry no
        accounting), ``readable_percent`` (the smallest over the inputs, None if unknown),
        ``messages_lost``, ``rows_damaged``, ``unread_bytes``, ``truncated``, ``inputs``
        (per input, :func:`input_integrity`) and ``warnings`` (each with ``messages_lost``).
    """
    recs = [p for p in provenance if isinstance(p, dict)]
    per = []
    for p in recs:
        own = [w for w in warnings if str(w.get("source")) == str(p.get("path"))]
        per.append(input_integrity(p, own))
    counted = [r for r in per if r["readable_percent"] is not None]
    listed = [{"source": str(w.get("source", "")), "location": str(w.get("location", "")),
               "message": str(w.get("message", "")), "count": w.get("count"),
               "reason": w.get("reason"), "messages_lost": _lost_in(w)}
              for w in warnings if isinstance(w, dict)]
    damaged = any(r["damaged"] for r in per)
    return {
        "status": "damaged" if damaged else ("intact" if counted else "unknown"),
        "readable_percent": min(r["readable_percent"] for r in counted) if counted else None,
        "messages_lost": sum(r["messages_lost"] for r in per),
        "rows_damaged": sum(r["rows_damaged"] for r in per),
        "unread_bytes": sum(r["unread_bytes"] for r in per),
        "truncated": any(r["truncated"] for r in per),
        "inputs": per,
        "warnings": listed,
    }


def verdict_phrase(integrity: dict[str, Any]) -> str:
    """``no attack detected in the part that could be read (N % of the recording)``, or
    ``no attack detected`` for an intact recording."""
    if integrity.get("status") != "damaged":
        return "no attack detected"
    pct = integrity.get("readable_percent")
    share = f"{pct:.1f} % of the recording" if pct is not None else "share unknown"
    return f"no attack detected in the part that could be read ({share})"
