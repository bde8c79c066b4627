"""Value conversion for decoded V2X messages: times to integer ns, integers, floats, lists.

Each converter raises :class:`Malformed` (what was expected, and what the message held) for
:class:`ingest.v2x_common.Collector` to reject the message with a located warning.
"""

from __future__ import annotations

import math
from typing import Any

from forensic.trace_values import NS_PER_S, s_to_ns

#: A field the message does not have (distinct from a null value).
MISSING = object()
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _short(value: Any) -> str:
    """A value for a message, at most 40 characters."""
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return f"<{type(value).__name__} too long to print>"
    return text if len(text) <= 40 else text[:37] + "..."


class Malformed(ValueError):
    """A message lacks a required field or holds a value of the wrong type."""


def get_path(obj: Any, parts: tuple[str, ...]) -> Any:
    for part in parts:
        if isinstance(obj, dict):
            obj = obj.get(part, MISSING)
        else:
            obj = getattr(obj, part, MISSING)
        if obj is MISSING:
            return MISSING
    return obj


def stamp_ns(value: Any) -> int:
    """A time value in integer ns: ``{sec, nsec|nanosec}`` (dict or object), int ns, or float s.

    Raises:
        Malformed: anything else.
    """
    if type(value) is dict and "sec" in value:
        sec, nsec = value["sec"], value.get("nsec", value.get("nanosec", MISSING))
        if type(sec) is int and type(nsec) is int and 0 <= sec < 9_000_000_000 and 0 <= nsec < NS_PER_S:
            return sec * NS_PER_S + nsec
    if isinstance(value, bool):
        raise Malformed(f"a time, got {value!r}")
    if isinstance(value, int):
        return as_int(value)
    if isinstance(value, float):
        if not math.isfinite(value) or abs(value) > 9.2e9:
            raise Malformed(f"a finite time in s, got {value!r}")
        return s_to_ns(value)
    if isinstance(value, dict):
        sec, nsec = value.get("sec", MISSING), value.get("nsec", value.get("nanosec", MISSING))
    else:
        sec, nsec = getattr(value, "sec", MISSING), getattr(value, "nanosec", getattr(value, "nsec", MISSING))
    if sec is MISSING or nsec is MISSING:
        raise Malformed(f"a time {{sec, nsec}}, got {type(value).__name__}")
    total = as_int(sec) * NS_PER_S + as_int(nsec)
    if not _INT64_MIN <= total <= _INT64_MAX:
        raise Malformed(f"a time in the int64 ns range, got sec={_short(sec)}")
    return total


def as_int(value: Any) -> int:
    """An integer value (Python or numpy integer, or an integral float).

    Raises:
        Malformed: a bool, non-integral or non-numeric value.
    """
    if type(value) is int and _INT64_MIN <= value <= _INT64_MAX:
        return value
    if isinstance(value, bool) or value is None:
        raise Malformed(f"an integer, got {value!r}")
    integral_float = isinstance(value, float) and value.is_integer()
    if integral_float or (hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and value.dtype.kind in "iu"):
        value = int(value)
    if not isinstance(value, int):
        raise Malformed(f"an integer, got {_short(value)}")
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise Malformed(f"an integer in the int64 range, got {_short(value)}")
    return value


def as_float(value: Any) -> float | None:
    """A float value or None (null); NaN is kept (rejected later, and counted).

    Raises:
        Malformed: a bool or a non-numeric value.
    """
    if type(value) is float:
        return value
    if value is None:
        return None
    if isinstance(value, bool):
        raise Malformed(f"a number, got {value!r}")
    if isinstance(value, (int, float)) or (
        hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and value.dtype.kind in "iuf"
    ):
        try:
            return float(value)
        except OverflowError:
            raise Malformed(f"a number in the float64 range, got {_short(value)}") from None
    raise Malformed(f"a number, got {_short(value)}")


def _as_list(value: Any) -> list[Any]:
    if hasattr(value, "tolist"):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise Malformed(f"a list, got {type(value).__name__}")
    return list(value)


CONVERT = {
    "stamp": stamp_ns, "vehicle": as_int, "receiver": as_int, "sender": as_int, "seq": as_int,
    "mode": as_int, "pos_m": as_float, "speed_mps": as_float, "accel_mps2": as_float,
    "gap_m": as_float, "u_mps2": as_float, "vehicle_id": lambda v: None if v is None else str(v),
    "vehicle_ids": lambda v: [str(x) for x in _as_list(v)],
    "mode_index": lambda v: [as_int(x) for x in _as_list(v)],
    "mode_name": lambda v: [str(x) for x in _as_list(v)],
    "mode_gains": lambda v: [as_float(x) for x in _as_list(v)],
    "mode_time_headway_s": lambda v: [as_float(x) for x in _as_list(v)],
    "engine_time_constant_s": as_float, "standstill_m": as_float, "vehicle_length_m": as_float,
    "v2v_loss_policy": lambda v: None if v is None else str(v),
}
