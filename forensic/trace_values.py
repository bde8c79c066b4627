"""Value types of the trace contract: located warnings and time conversions.

Times in a trace are integer nanoseconds (``t_ns``); seconds appear only in derived
documents (findings, incidents) and in messages. Every conversion goes through
:func:`ns_to_s` / :func:`s_to_ns` so that the factor and the rounding live in one place.

A :class:`Warning` is recoverable damage or an oddity of an input, located (file and
place) and counted; every producer (ingesters, simulator, replay, reports) builds one and
carries it as its JSON record (``docs/trace-format.md``, "warnings").
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

#: Nanoseconds per second.
NS_PER_S = 1_000_000_000


def ns_to_s(t_ns: int | float) -> float:
    """A time or duration in integer nanoseconds -> float seconds."""
    return float(t_ns) / NS_PER_S


def s_to_ns(t_s: float) -> int:
    """A time or duration in seconds -> integer nanoseconds, rounded to the nearest ns."""
    return int(round(float(t_s) * NS_PER_S))


def ns_array_to_s(t_ns: npt.ArrayLike, t0_ns: int = 0) -> npt.NDArray[np.float64]:
    """Integer ns, shape (k,) -> float s from ``t0_ns``, shape (k,) (the subtraction in int64 first)."""
    return (np.asarray(t_ns, dtype=np.int64) - np.int64(t0_ns)).astype(np.float64) / NS_PER_S


def scalar_int(value: object) -> int:
    """A column aggregate (``frame["t_ns"].max()``) as an int.

    Raises:
        ValueError: the aggregate is null (an empty column) or not a whole number.
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"expected a whole number, got {value!r}")
    return int(value)


def scalar_float(value: object) -> float:
    """A column aggregate as a float.

    Raises:
        ValueError: the aggregate is null or not a number.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"expected a number, got {value!r}")
    return float(value)


#: Keys of a warning record, in the order documented.
WARNING_KEYS = ("code", "source", "location", "message", "count")


@dataclass(frozen=True)
class Warning:  # noqa: A001 - the contract's name; import it as ``TraceWarning`` where builtins matter
    """One located, counted warning.

    Attributes:
        code: a short machine name of what was wrong (``bad_cell``, ``malformed``,
            ``damage``, ``no_v2v_recorded``, ...).
        source: the input it concerns (a path as given, ``scenario NAME``, ``trace``).
        location: where in the input (``line 12``, ``topic /x``, ``byte offset 4096``,
            ``column v2v_u_rx_mps2``).
        message: one human sentence: what was found and what was expected.
        count: rows or messages it concerns (>= 1).
    """

    code: str
    source: str
    location: str
    message: str
    count: int = 1

    def to_json(self) -> dict[str, Any]:
        """The record as carried in trace metadata, findings and reports."""
        return {"code": self.code, "source": self.source, "location": self.location,
                "message": self.message, "count": int(self.count)}

    def plus(self, count: int) -> Warning:
        """The same warning concerning ``count`` more rows."""
        return replace(self, count=self.count + int(count))

    def line(self) -> str:
        """One line for a terminal: ``source: location: message (xN)``."""
        suffix = f" (x{self.count})" if self.count != 1 else ""
        return f"{self.source}: {self.location}: {self.message}{suffix}"

    @classmethod
    def from_json(cls, doc: object, default_source: str = "trace") -> Warning:
        """Read a record, tolerating the older key sets (``reason`` for ``code``; no code;
        no count; a bare string); never raises on a malformed record (it becomes a warning
        that says so)."""
        if isinstance(doc, str):
            return cls("unspecified", default_source, "", doc)
        if not isinstance(doc, dict):
            return cls("malformed_warning", default_source, "", f"warning record is a JSON {type(doc).__name__}")
        code = doc.get("code") or doc.get("reason") or "unspecified"
        count = doc.get("count", 1)
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            count = 1
        return cls(str(code), str(doc.get("source") or default_source), str(doc.get("location") or ""),
                   str(doc.get("message") or ""), count)


def warning_records(items: Iterable[object], default_source: str = "trace") -> list[dict[str, Any]]:
    """Normalise warning records of any producer to the contract's keys; a record's extra keys
    (``reason`` of the row accounting) are kept."""
    out = []
    for item in items:
        w = item if isinstance(item, Warning) else Warning.from_json(item, default_source)
        rec = w.to_json()
        if isinstance(item, dict):
            rec.update({k: v for k, v in item.items() if k not in rec})
        out.append(rec)
    return out
