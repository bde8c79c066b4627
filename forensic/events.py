"""Timeline events of ``forensic.incidents/1``: the kinds, and one constructor.

Every event has the same keys (docs/reports.md): ``kind``, ``title``, ``category``,
``level``, ``vehicle``, ``t_s``, ``t_ns``, ``end_s``, ``message``, ``source`` and
``evidence``. Times are seconds from the trace start (``t_s``, rounded to 1 us) and
absolute integer nanoseconds (``t_ns``, as in the trace).
"""

from __future__ import annotations

import math
from typing import Any

from forensic.trace_values import ns_to_s

#: kind -> (category, level, title). Levels map to foxglove.Log levels in the MCAP export.
KINDS: dict[str, tuple[str, str, str]] = {
    "v2x_detection": ("detection", "error", "V2X attack detected"),
    "v2x_excursion": ("detection", "warning", "V2X residual over J_DS again"),
    "v2i_isolation": ("isolation", "error", "V2I attack isolated"),
    "v2i_excursion": ("isolation", "warning", "V2I residual over J_IS again"),
    "data_gap": ("data", "warning", "data gap"),
    "left_platoon": ("data", "warning", "samples end early"),
    "mode_change": ("infrastructure", "info", "infrastructure mode change"),
    "mode_rx_mismatch": ("corroboration", "warning", "mode received differs from mode_ref"),
    "v2i_stopped": ("corroboration", "warning", "V2I messages stopped"),
    "v2v_repeat": ("corroboration", "warning", "V2V messages repeat an earlier window"),
    "v2v_seq_back": ("corroboration", "warning", "V2V sequence number went back"),
    "v2v_seq_jump": ("corroboration", "warning", "V2V sequence number jumped"),
    "v2v_stopped": ("corroboration", "warning", "V2V messages stopped"),
    "v2v_stale": ("corroboration", "warning", "V2V messages stopped updating"),
    "v2v_sender_mismatch": ("corroboration", "warning", "V2V message from another sender"),
    "v2v_content_differs": ("corroboration", "error", "V2V message received with other content than sent"),
    "v2v_not_sent": ("corroboration", "error", "V2V message received that no log shows as sent"),
    "v2v_replayed": ("corroboration", "error", "V2V message received long after it was sent"),
    "v2v_claim_contradicts": ("corroboration", "warning", "V2V claim contradicts the sender's recorded state"),
    "truncated": ("data", "info", "more events of this kind omitted"),
}

#: Order of categories at equal times (what explains what comes first).
CATEGORY_ORDER = {"infrastructure": 0, "data": 1, "corroboration": 2, "detection": 3, "isolation": 4}

#: foxglove.Log level numbers.
FOXGLOVE_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}


def round_s(x: float | None) -> float | None:
    """A time or value rounded to 6 decimals (None for None and non-finite)."""
    if x is None or not math.isfinite(float(x)):
        return None
    return float(round(float(x), 6))


def source(role: str, file: str | None, columns: list[str], row: int | None = None,
           topic: str | None = None) -> dict[str, Any]:
    """Where an event's evidence is: file role and path, columns, row, original topic."""
    return {"role": role, "file": file, "columns": list(columns), "row": row, "topic": topic}


def make_event(kind: str, t_ns: int, t0_ns: int, vehicle: int | None, message: str, src: dict[str, Any],
               evidence: dict[str, Any] | None = None, end_ns: int | None = None) -> dict[str, Any]:
    """Build one event.

    Args:
        kind: a key of :data:`KINDS`.
        t_ns: absolute time of the event, ns.
        t0_ns: the trace start, ns.
        vehicle: platoon index, or None for platoon-wide events.
        message: one deterministic human sentence.
        src: from :func:`source`.
        evidence: kind-specific numbers (times in s from the trace start).
        end_ns: when it ended (None: an instant, or still going at the end of the log;
            ``evidence`` says which).

    Raises:
        KeyError: unknown kind.
    """
    category, level, title = KINDS[kind]
    return {
        "kind": kind,
        "title": title,
        "category": category,
        "level": level,
        "vehicle": vehicle,
        "t_ns": int(t_ns),
        "t_s": round_s(ns_to_s(int(t_ns) - t0_ns)),
        "end_s": None if end_ns is None else round_s(ns_to_s(int(end_ns) - t0_ns)),
        "message": message,
        "source": src,
        "evidence": dict(sorted((evidence or {}).items())),
    }


def sort_key(event: dict[str, Any]) -> tuple[Any, ...]:
    """Time order; at equal times by category, kind, vehicle and message."""
    v = event["vehicle"]
    return (event["t_ns"], CATEGORY_ORDER[event["category"]], event["kind"], -1 if v is None else v,
            event["message"])


def fmt_s(x: float | None) -> str:
    """A time in s for messages: ``27.30 s``; ``-`` for None."""
    return "-" if x is None else f"{x:.2f} s"


def fmt_v(x: float | None) -> str:
    """A value for messages, 3 significant digits; ``-`` for None."""
    return "-" if x is None else f"{x:.3g}"


def residual_units(findings: dict[str, Any]) -> tuple[str, str]:
    """Units of ``r_c`` and ``|psi|`` as printed after a value: `` m^2`` and `` m`` for the
    observer variants; none for the noise-aware variant, whose statistics are ratios to each
    vehicle's derived threshold (its findings ``config.residual_units``)."""
    if (findings.get("config") or {}).get("residual_units"):
        return "", ""
    return " m^2", " m"
