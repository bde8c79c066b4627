"""JRC OpenACC platoon CSV -> platoon trace (``--format openacc``).

Layout (facts in ``docs/ingest.md``): metadata lines (``Date,8,10,2019``,
``Vehicle_order,NAME1,...``, ``Number_of_vehicles,9``, ``ACC,1``, ``Distance_setting,S``),
then a header ``Time,Speed1,E1,N1,Lon1,Lat1,Alt1,...,SpeedK,...,AltK,IVS1..IVS{K-1}`` and one
row per 0.1 s: time s (the recording's own clock), speed m/s, local east/north m, WGS84
lon/lat deg, altitude m per vehicle, and the inter-vehicle spacing ``IVS{i}`` m between
vehicle ``i`` and ``i+1``. Vehicle 1 is the leader.

Mapping: trace vehicle ``j`` = file vehicle ``j+1``; ``t_ns = round(Time * 1e9)`` (the
recording's relative clock, not an epoch); ``speed_mps`` as given; ``accel_mps2`` by central
differences of speed (one-sided at the ends, over the real time steps); ``pos_m`` of each
vehicle by trapezoidal integration of its own speed, the leader from 0 m and each follower
from an initial place behind its predecessor (``IVS`` plus the pair's GNSS offset, below);
``gap_m = IVS{j}``. Checked against the GNSS positions: ``|P_i - P_{i+1}| - IVS_i`` is a
constant per pair (3.3..5.0 m, the antenna-to-bumper lengths), so IVS is bumper to bumper
like the trace's ``gap_m``; the ingester measures this on every file and records it.

Rows: a row with a missing (empty) or ``NaN`` used cell (Time, Speed, IVS) is rejected as
``nan``, an unparsable one as ``bad_cell``, a wrong number of fields as ``bad_cell``, an
infinite or out-of-range value as ``impossible_value``, a repeated time as ``duplicate``, a
time going back as ``non_monotonic``. E/N are only used for the checks.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace, conform, new_metadata
from ingest import units
from ingest.accounting import RowAccount
from ingest.epa import derive
from ingest.files import check_lines_in, read_small_file
from ingest.registry import Ingester, IngestOptions, register

PRODUCER = "ingest.openacc"
#: OpenACC segments are small; larger files are refused.
MAX_BYTES = 256 * 1024 * 1024
#: Lines looked at for the header.
MAX_PREAMBLE_LINES = 20
#: The header's first columns.
HEADER_START: tuple[str, ...] = ("Time", "Speed1", "E1", "N1", "Lon1", "Lat1", "Alt1")
#: Plausible ranges: speed m/s, spacing m.
SPEED_RANGE = (0.0, 100.0)
IVS_RANGE = (0.0, 20000.0)
#: GNSS check: a pair whose ``distance - IVS`` varies by more than this (m) is reported.
OFFSET_TOLERANCE_M = 0.05

_SPEED = re.compile(r"^Speed(\d+)$")


def _header_fields(line: str) -> list[str]:
    return [f.strip() for f in line.strip().lstrip("\ufeff").split(",")]


def is_header(fields: list[str]) -> bool:
    """Whether CSV fields are an OpenACC header (``Time,Speed1,E1,N1,Lon1,Lat1,Alt1,...,IVS1``)."""
    return tuple(fields[:len(HEADER_START)]) == HEADER_START and "IVS1" in fields


def sniff_openacc(head: bytes) -> bool:
    """Whether one of the first lines of ``head`` is an OpenACC header."""
    for raw in head.split(b"\n")[:MAX_PREAMBLE_LINES]:
        if raw.lstrip(b"\xef\xbb\xbf").startswith(b"Time,") and is_header(
                _header_fields(raw.decode("utf-8", errors="replace"))):
            return True
    return False


def _read(path: Path, max_line_bytes: int) -> bytes:
    """The whole file (small by nature), read-only, with no line over ``max_line_bytes``.

    Raises:
        IngestError: missing, a folder, not a regular file, unreadable, too large, or a
            line too long.
    """
    data = read_small_file(path, MAX_BYTES, "an OpenACC CSV")
    check_lines_in(data, path, max_line_bytes)
    return data


def _csv_rows(text: str) -> list[list[str]]:
    """The CSV rows of ``text``, one per line (row ``i`` is line ``i + 1``).

    A line the csv module refuses (a stray carriage return or quote inside a field) becomes
    a one-field row, which the row checks count as a ``bad_cell``, never an exception.
    """
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    rows: list[list[str]] = []
    for line in lines:
        line = line[:-1] if line.endswith("\r") else line
        try:
            rows.append(next(csv.reader([line]), []))
        except csv.Error:
            rows.append([line])
    return rows


class _Columns:
    """Column indices of an OpenACC header with ``k`` vehicles.

    Raises:
        IngestError: a vehicle's Speed/E/N or a spacing column is missing.
    """

    def __init__(self, path: Path, line_no: int, fields: list[str]) -> None:
        index = {name: i for i, name in enumerate(fields)}
        ks = sorted(int(m.group(1)) for f in fields if (m := _SPEED.match(f)))
        self.k = ks[-1] if ks else 0
        need = ["Time"] + [f"{c}{i}" for i in range(1, self.k + 1) for c in ("Speed", "E", "N")]
        need += [f"IVS{i}" for i in range(1, self.k)]
        missing = [c for c in need if c not in index]
        if self.k < 2 or missing:
            raise IngestError(f"{path}: line {line_no}: OpenACC header lacks {missing or ['Speed2']} "
                              "(expected Time, SpeedI, EI, NI per vehicle and IVS1..IVS(K-1))")
        self.width = len(fields)
        self.names = fields
        self.time = index["Time"]
        self.speed = [index[f"Speed{i}"] for i in range(1, self.k + 1)]
        self.east = [index[f"E{i}"] for i in range(1, self.k + 1)]
        self.north = [index[f"N{i}"] for i in range(1, self.k + 1)]
        self.ivs = [index[f"IVS{i}"] for i in range(1, self.k)]


def _cell(text: str) -> float | None:
    """A cell as a float; NaN for empty or ``NaN``; None when it does not parse."""
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return None


class OpenAccIngester(Ingester):
    """JRC OpenACC car-following campaign CSV (Time, per-vehicle Speed/E/N/..., IVS)."""

    name = "openacc"
    description = "JRC OpenACC platoon CSV (Time, SpeedI, EI, NI, LonI, LatI, AltI, IVS1..)"

    def sniff(self, path: Path, head: bytes) -> bool:
        return bool(head) and sniff_openacc(head)

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read one OpenACC CSV into a platoon trace (vehicle 0 = file vehicle 1, the leader).

        Raises:
            IngestError: unreadable, no header, fewer than two valid rows, or damage under ``strict``.
        """
        if len(paths) != 1:
            raise IngestError(f"openacc: ingest one file at a time (got {len(paths)})")
        options.refuse_selection("openacc: the file is one platoon")
        path = Path(paths[0])
        text = _read(path, options.limits.max_line_bytes).decode("utf-8", errors="replace")
        rows = _csv_rows(text)
        head_at = next((i for i, r in enumerate(rows[:MAX_PREAMBLE_LINES])
                        if is_header([f.strip().lstrip("\ufeff") for f in r])), None)
        if head_at is None:
            raise IngestError(f"{path}: line 1: not OpenACC (expected a header line "
                              f"{','.join(HEADER_START)},...,IVS1 within the first {MAX_PREAMBLE_LINES} lines)")
        cols = _Columns(path, head_at + 1, [f.strip().lstrip("\ufeff") for f in rows[head_at]])
        preamble = {r[0].strip(): [x.strip() for x in r[1:] if x.strip()] for r in rows[:head_at] if r}
        account = RowAccount(str(path))
        t, speed, ivs, east, north, lines = self._parse(path, rows, head_at, cols, account)
        if len(t) < 2:
            raise IngestError(f"{path}: line {head_at + 2}: {len(t)} valid rows, a drive needs at least 2 "
                              f"({account.read} read, rejected {dict(account.rejected)})")
        t_s = np.asarray(t)
        v = np.asarray(speed)          # (rows, k)
        gaps = np.asarray(ivs)         # (rows, k-1)
        check = _gnss_check(np.asarray(east), np.asarray(north), gaps, account, lines)
        ids = _vehicle_ids(preamble, cols.k)
        t_ns = np.round(t_s * units.NS_PER_S).astype(np.int64)
        parts = []
        start = 0.0
        drift: list[float] = []
        prev_pos = np.zeros(len(t_s))
        for j in range(cols.k):
            accel, pos = derive(t_s, v[:, j])
            if j > 0:
                start = start - check["offsets_m"][j - 1] - gaps[0, j - 1]
            pos = pos + start
            if j > 0:
                implied = prev_pos - pos - check["offsets_m"][j - 1]
                drift.append(float(np.max(np.abs(implied - gaps[:, j - 1]))))
            prev_pos = pos
            parts.append(pl.DataFrame({
                "t_ns": t_ns, "vehicle": np.full(len(t_s), j, dtype=np.int16),
                "vehicle_id": [ids[j]] * len(t_s), "pos_m": pos, "speed_mps": v[:, j],
                "accel_mps2": accel, "gap_m": gaps[:, j - 1] if j > 0 else np.full(len(t_s), np.nan),
            }).with_columns(pl.col("gap_m").fill_nan(None)))
        frame = conform(pl.concat(parts))
        account.kept = len(t_s)
        account.check(options.strict, options.name("strict"))
        record = input_record(path, PRODUCER, options.to_json())
        record["rows"] = account.rows_json()
        record["rows_unit"] = f"CSV data rows (one row = one 0.1 s sample of all {cols.k} vehicles)"
        record["preamble"] = preamble
        record["platoon"] = {
            "vehicles": cols.k, "leader": "file vehicle 1 (trace vehicle 0)",
            "time_origin": "the recording's own clock (Time column, s), not an epoch",
            "t_first_s": float(t_s[0]), "t_last_s": float(t_s[-1]),
            "accel_method": "central differences of speed, one-sided at the ends",
            "position_method": "trapezoidal integration of each vehicle's speed; followers start IVS + GNSS "
                               "offset behind their predecessor",
            "gap_source": "IVS as given (bumper to bumper, see gnss_check)",
            "pos_vs_ivs_max_drift_m": drift,
        }
        record["gnss_check"] = check
        record["integrity"] = ["OpenACC CSVs carry no checksums; the sha256 is of the file as ingested"]
        meta = new_metadata(ids, None, [record], account.warnings)
        return Trace(frame, meta)

    @staticmethod
    def _parse(path: Path, rows: list[list[str]], head_at: int, cols: _Columns, account: RowAccount
               ) -> tuple[list[float], list[list[float]], list[list[float]], list[list[float]],
                          list[list[float]], list[int]]:
        """Validate the data rows in order; count each rejected row under one reason."""
        t: list[float] = []
        speed: list[list[float]] = []
        ivs: list[list[float]] = []
        east: list[list[float]] = []
        north: list[list[float]] = []
        lines: list[int] = []
        seen: dict[str, tuple[int, int, str]] = {}

        def reject(reason: str, line_no: int, message: str) -> None:
            first = seen.get(reason)
            seen[reason] = (first[0], first[1] + 1, first[2]) if first else (line_no, 1, message)

        for offset, row in enumerate(rows[head_at + 1:]):
            line_no = head_at + 2 + offset
            if not row or not "".join(row).strip():
                continue
            account.read += 1
            if len(row) != cols.width:
                reject("bad_cell", line_no, f"{len(row)} fields, expected {cols.width} as in the header")
                continue
            used = [cols.time] + cols.speed + cols.ivs
            values = [_cell(row[i]) for i in used]
            if any(x is None for x in values):
                i = used[values.index(None)]
                reject("bad_cell", line_no, f"bad cell {row[i][:30]!r} in column {cols.names[i]} (expected a number)")
                continue
            nums = [float(x) for x in values if x is not None]
            if any(math.isnan(x) for x in nums):
                i = used[next(n for n, x in enumerate(nums) if math.isnan(x))]
                reject("nan", line_no, f"missing or NaN cell in column {cols.names[i]} (a vehicle without a fix)")
                continue
            time, sp, gp = nums[0], nums[1:1 + cols.k], nums[1 + cols.k:]
            if (not all(math.isfinite(x) for x in nums) or time < 0
                    or not all(SPEED_RANGE[0] <= x <= SPEED_RANGE[1] for x in sp)
                    or not all(IVS_RANGE[0] < x <= IVS_RANGE[1] for x in gp)):
                reject("impossible_value", line_no, "impossible value (expected time >= 0 s, speed 0..100 m/s, "
                                                    "spacing 0..20000 m)")
                continue
            if t and time == t[-1]:
                reject("duplicate", line_no, f"duplicate time {time:g} s (kept the first)")
                continue
            if t and time < t[-1]:
                reject("non_monotonic", line_no, f"time {time:g} s goes back (previous {t[-1]:g} s)")
                continue
            t.append(time)
            speed.append(sp)
            ivs.append(gp)
            east.append([_num(row[i]) for i in cols.east])
            north.append([_num(row[i]) for i in cols.north])
            lines.append(line_no)
        for reason, (line_no, count, message) in sorted(seen.items(), key=lambda kv: kv[1][0]):
            account.reject(reason, count, f"line {line_no}", message)
        return t, speed, ivs, east, north, lines


def _num(text: str) -> float:
    value = _cell(text)
    return math.nan if value is None else value


def _vehicle_ids(preamble: dict[str, list[str]], k: int) -> list[str]:
    """Names from ``Vehicle_order`` when it names ``k`` distinct vehicles, else ``veh1..vehK``."""
    names = preamble.get("Vehicle_order", [])
    if len(names) == k and len(set(names)) == k:
        return list(names)
    return [f"veh{i}" for i in range(1, k + 1)]


def _gnss_check(east: np.ndarray, north: np.ndarray, gaps: np.ndarray, account: RowAccount,
                lines: list[int]) -> dict[str, Any]:
    """Compare IVS with the GNSS distance of each pair and check who is ahead.

    Returns per pair ``i`` (vehicle i+1 behind vehicle i, 1-based): the median offset
    ``|P_i - P_{i+1}| - IVS_i`` (m; 0 when no fixes), its spread (max - min, m), and the
    fraction of samples where vehicle ``i`` is ahead of ``i+1`` along ``i+1``'s heading.
    """
    offsets, spreads, ahead = [], [], []
    for i in range(gaps.shape[1]):
        de, dn = east[:, i] - east[:, i + 1], north[:, i] - north[:, i + 1]
        dist = np.hypot(de, dn)
        ok = np.isfinite(dist)
        if ok.sum() < 3:
            offsets.append(0.0)
            spreads.append(None)
            ahead.append(None)
            account.warn(1, f"IVS{i + 1}", "no GNSS fixes to check the spacing; follower placed IVS behind")
            continue
        off = dist[ok] - gaps[ok, i]
        offsets.append(float(np.median(off)))
        spread = float(off.max() - off.min())
        spreads.append(spread)
        he, hn = np.gradient(east[ok, i + 1]), np.gradient(north[ok, i + 1])
        frac = float(np.mean(de[ok] * he + dn[ok] * hn > 0))
        ahead.append(frac)
        if spread > OFFSET_TOLERANCE_M:
            account.warn(int(ok.sum()), f"IVS{i + 1} (line {lines[0]})",
                         f"GNSS distance - IVS varies by {spread:.3f} m (expected a constant antenna offset)")
        if frac < 0.95:
            account.warn(int(ok.sum()), f"E{i + 1},N{i + 1} (line {lines[0]})",
                         f"vehicle {i + 1} is ahead of vehicle {i + 2} in only {frac:.0%} of the GNSS "
                         "samples (expected vehicle 1 to lead)")
    return {"offsets_m": offsets, "offset_spread_m": spreads, "ahead_fraction": ahead,
            "finding": "IVS = GNSS antenna distance - a constant per pair: bumper to bumper"
            if all(s is not None and s <= OFFSET_TOLERANCE_M for s in spreads) else "see warnings"}


register(OpenAccIngester())
