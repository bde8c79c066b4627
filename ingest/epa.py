"""EPA drive schedules (UDDS, HWFET, US06, SC03, LA92, NYCC, ...) -> leader-only trace.

Layouts seen in the wild, all handled without depending on the header text: an optional
title line (``UDDS.TXT<TAB>Urban Dynamometer Driving Schedule``), an optional header line
(``Test Time, secs  Target Speed, mph``, ``TestTimesecs TargetSpeedmph``, ``time_s,speed_mph``),
``#`` comment lines, then one ``seconds speed`` pair per line separated by a tab, spaces, a
comma or a semicolon; CRLF or LF; with or without a final newline.

Speed is in mph unless the preamble names km/h or m/s. Derivation (``docs/ingest.md``):
acceleration by central differences ``a_i = (v_{i+1} - v_{i-1}) / (t_{i+1} - t_{i-1})``
(one-sided at both ends), position by the trapezoidal rule
``x_i = x_{i-1} + (v_{i-1} + v_i) (t_i - t_{i-1}) / 2`` from ``x_0 = 0``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace, new_metadata
from ingest import units
from ingest.accounting import RowAccount
from ingest.files import check_lines_in, is_number, read_small_file
from ingest.registry import SNIFF_BYTES, Ingester, IngestOptions, register

PRODUCER = "ingest.epa"
#: Drive schedules are a few thousand lines; larger files are not schedules.
MAX_BYTES = 16 * 1024 * 1024
#: Lines before the first data line that may be title or header.
MAX_PREAMBLE_LINES = 3
#: Highest plausible schedule speed, m/s (the trace contract's limit).
MAX_SPEED_MPS = 100.0

_SPLIT = re.compile(r"[\s,;]+")
_NAME_TOKEN = re.compile(r"^([A-Z0-9][A-Z0-9_-]*)(\.[A-Za-z0-9]{1,4})?$")
_NAME_PAREN = re.compile(r"\(([A-Z0-9][A-Z0-9_-]{1,15})\)")
_NUMBER_START = re.compile(r"^[+-]?(\d|\.\d)")


@dataclass(frozen=True)
class Line:
    """One physical line: 1-based number, byte offset of its start, text without line end."""

    number: int
    offset: int
    text: str


def _lines(data: bytes) -> list[Line]:
    """Split bytes into lines (LF or CRLF; a missing final newline is fine)."""
    out, offset = [], 0
    for number, raw in enumerate(data.split(b"\n"), start=1):
        text = raw[:-1] if raw.endswith(b"\r") else raw
        out.append(Line(number, offset, text.decode("utf-8", errors="replace")))
        offset += len(raw) + 1
    if out and out[-1].text == "" and data.endswith(b"\n"):
        out.pop()
    return out


def _tokens(text: str) -> list[str]:
    return [t for t in _SPLIT.split(text.strip()) if t]


def _skippable(text: str) -> bool:
    stripped = text.strip()
    return not stripped or stripped.startswith("#")


def _split_preamble(lines: list[Line]) -> tuple[list[Line], list[Line], list[Line]]:
    """(comments, preamble, body): the body starts at the first line beginning with a number."""
    comments, preamble = [], []
    for i, line in enumerate(lines):
        if _skippable(line.text):
            if line.text.strip():
                comments.append(line)
            continue
        if _NUMBER_START.match(line.text.strip()):
            return comments, preamble, lines[i:]
        preamble.append(line)
    return comments, preamble, []


def sniff_schedule(head: bytes, complete: bool) -> bool:
    """Whether the first bytes look like a drive schedule.

    At most :data:`MAX_PREAMBLE_LINES` title/header lines, then data lines of which (among
    the first 20 complete ones) at least two and three quarters hold exactly two numbers.
    """
    lines = _lines(head)
    if not complete and lines:
        lines = lines[:-1]
    _, preamble, body = _split_preamble(lines)
    if len(preamble) > MAX_PREAMBLE_LINES:
        return False
    data = [_tokens(ln.text) for ln in body if not _skippable(ln.text)][:20]
    good = [t for t in data if len(t) == 2 and all(is_number(x) for x in t)]
    return len(good) >= 2 and 4 * len(good) >= 3 * len(data)


def _speed_unit(preamble: list[Line]) -> tuple[str, float]:
    """The speed unit the preamble names (mph by default) and its factor to m/s."""
    text = " ".join(ln.text.lower() for ln in preamble)
    if "mph" in text or "mile" in text:
        return "mph", units.mph_to_mps(1.0)
    if re.search(r"km/h|kph|kmh|km_h", text):
        return "km/h", units.kph_to_mps(1.0)
    if re.search(r"m/s|mps|m_s\b", text):
        return "m/s", 1.0
    return "mph", units.mph_to_mps(1.0)


def _schedule_name(path: Path, comments: list[Line], preamble: list[Line]) -> str:
    """The schedule's name: title line's first token, a ``(NAME)`` in comments, or the file stem."""
    for line in preamble:
        if re.search(r"speed|mph|km/h|secs|time", line.text, re.IGNORECASE):
            continue
        tokens = line.text.split()
        if tokens and (m := _NAME_TOKEN.match(tokens[0])):
            return m.group(1)
    for line in comments:
        if m := _NAME_PAREN.search(line.text):
            return m.group(1)
    return path.stem.upper()


def derive(t_s: np.ndarray, speed_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and position of a speed record.

    Args:
        t_s: (k,) strictly increasing sample times in s, k >= 2.
        speed_mps: (k,) speed in m/s.

    Returns:
        ``accel_mps2`` (k,) by central differences (one-sided at the ends) and ``pos_m`` (k,)
        by trapezoidal integration from 0.
    """
    accel = np.empty_like(speed_mps)
    accel[1:-1] = (speed_mps[2:] - speed_mps[:-2]) / (t_s[2:] - t_s[:-2])
    accel[0] = (speed_mps[1] - speed_mps[0]) / (t_s[1] - t_s[0])
    accel[-1] = (speed_mps[-1] - speed_mps[-2]) / (t_s[-1] - t_s[-2])
    pos = np.concatenate([[0.0], np.cumsum(0.5 * (speed_mps[1:] + speed_mps[:-1]) * np.diff(t_s))])
    return accel, pos


def _parse_body(body: list[Line], to_mps: float, account: RowAccount) -> tuple[list[float], list[float]]:
    """Validate the data lines in order; count each rejected line under one reason.

    Returns:
        The kept sample times (s) and speeds (m/s).
    """
    times: list[float] = []
    speeds: list[float] = []
    seen: dict[tuple[str, str], tuple[Line, int, str]] = {}

    def reject(reason: str, line: Line, message: str, kind: str = "") -> None:
        first = seen.get((reason, kind))
        seen[(reason, kind)] = (first[0], first[1] + 1, first[2]) if first else (line, 1, message)
    for line in body:
        if _skippable(line.text):
            continue
        account.read += 1
        tokens = _tokens(line.text)
        if len(tokens) != 2:
            reject("bad_cell", line, f"bad cell: {len(tokens)} fields in {line.text.strip()[:40]!r}, "
                                     "expected 2 (time s, speed)", "fields")
            continue
        if not all(is_number(x) for x in tokens):
            reject("bad_cell", line, f"bad cell: {line.text.strip()[:40]!r} is not two numbers (time s, speed)")
            continue
        t, v = float(tokens[0]), float(tokens[1])
        if math.isnan(t) or math.isnan(v):
            reject("nan", line, f"NaN in {line.text.strip()[:40]!r} (expected numbers)")
            continue
        v_mps = v * to_mps
        if not (math.isfinite(t) and math.isfinite(v)) or t < 0 or t > 1e7 or not 0 <= v_mps <= MAX_SPEED_MPS:
            reject("impossible_value", line, f"impossible value {line.text.strip()[:40]!r} (expected time "
                                             f">= 0 s and speed 0..{MAX_SPEED_MPS:g} m/s)")
            continue
        if times and t == times[-1]:
            reject("duplicate", line, f"duplicate time {t:g} s (kept the first)")
            continue
        if times and t < times[-1]:
            reject("non_monotonic", line, f"time {t:g} s goes back (previous {times[-1]:g} s); "
                                          "expected increasing times")
            continue
        times.append(t)
        speeds.append(v_mps)
    for (reason, _), (line, count, message) in sorted(seen.items(), key=lambda kv: kv[1][0].number):
        account.reject(reason, count, f"line {line.number} (byte offset {line.offset})", message)
    return times, speeds


class EpaIngester(Ingester):
    """EPA dynamometer drive schedules (time s, speed mph)."""

    name = "epa"
    description = "EPA drive schedules: UDDS, HWFET, US06, ... (time s, speed mph)"

    def sniff(self, path: Path, head: bytes) -> bool:
        return bool(head) and sniff_schedule(head, complete=len(head) < SNIFF_BYTES)

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read one schedule into a leader-only trace (vehicle 0, id = schedule name).

        Raises:
            IngestError: unreadable, not a schedule, fewer than two valid samples, or damage
                under ``strict``.
        """
        if len(paths) != 1:
            raise IngestError(f"epa: ingest one drive schedule at a time (got {len(paths)})")
        options.refuse_selection("epa: a drive schedule is one leader")
        path = Path(paths[0])
        data = _read(path, options.limits.max_line_bytes)
        lines = _lines(data)
        comments, preamble, body = _split_preamble(lines)
        if not body:
            raise IngestError(f"{path}: line {len(lines)}: no data lines (expected lines of 'seconds speed' "
                              "after at most a title and a header)")
        if len(preamble) > MAX_PREAMBLE_LINES:
            line = preamble[MAX_PREAMBLE_LINES]
            raise IngestError(f"{path}: line {line.number} (byte offset {line.offset}): {len(preamble)} "
                              f"text lines before the data, expected at most {MAX_PREAMBLE_LINES} (title, header)")
        unit, to_mps = _speed_unit(preamble)
        account = RowAccount(str(path))
        times, speeds = _parse_body(body, to_mps, account)
        if len(times) < 2:
            raise IngestError(f"{path}: line {body[0].number}: {len(times)} valid samples, a drive needs at "
                              f"least 2 ({account.read} rows read, rejected {dict(account.rejected)})")
        t_s = np.asarray(times)
        v = np.asarray(speeds)
        accel, pos = derive(t_s, v)
        name = _schedule_name(path, comments, preamble)
        frame = pl.DataFrame({
            "t_ns": np.round(t_s * units.NS_PER_S).astype(np.int64),
            "vehicle": np.zeros(len(t_s), dtype=np.int16),
            "vehicle_id": [name] * len(t_s),
            "pos_m": pos, "speed_mps": v, "accel_mps2": accel,
        }).with_columns(pl.lit(None, pl.Float64).alias("gap_m"))
        account.kept = frame.height
        account.check(options.strict, options.name("strict"))
        record = input_record(path, PRODUCER, options.to_json())
        record["rows"] = account.rows_json()
        record["schedule"] = {
            "name": name, "speed_unit": unit, "duration_s": float(t_s[-1] - t_s[0]),
            "distance_m": float(pos[-1]), "distance_mi": float(units.m_to_mi(pos[-1])),
            "speed_max_mps": float(v.max()), "speed_max_mph": float(units.mps_to_mph(v.max())),
            "accel_method": "central differences, one-sided at the ends",
            "position_method": "trapezoidal integration from 0 m",
        }
        record["integrity"] = ["drive schedules carry no checksums; the sha256 is of the file as ingested"]
        meta = new_metadata([name], None, [record], account.warnings)
        return Trace(frame, meta)


def _read(path: Path, max_line_bytes: int) -> bytes:
    """The whole file (small by nature), read-only, with no line over ``max_line_bytes``.

    Raises:
        IngestError: missing, a folder, not a regular file, unreadable, too large, or a
            line too long.
    """
    data = read_small_file(path, MAX_BYTES, "a drive schedule")
    check_lines_in(data, path, max_line_bytes)
    return data


register(EpaIngester())
