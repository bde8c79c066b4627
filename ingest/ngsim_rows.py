"""NGSIM rows: layouts, lazy all-string scans, cell validation, ordering and de-duplication.

The reading side of :mod:`ingest.ngsim`. Cells are read as strings with an explicit schema
(so no cell is ever silently nulled by the CSV reader) and parsed here, where each failure is
counted by reason with the line it was first seen on. Only the columns a trace uses are
parsed; the other columns are not checked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from forensic.errors import IngestError
from ingest import units
from ingest.accounting import RowAccount
from ingest.files import is_number
from ingest.ngsim_chains import TRAJECTORY_GAP_MS

#: The 25 columns of the current NGSIM CSV, in order and spelling.
CSV_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "O_Zone", "D_Zone",
    "Int_ID", "Section_ID", "Direction", "Movement", "Preceding", "Following", "Space_Headway",
    "Time_Headway", "Location",
)
#: The 18 columns of the legacy per-site text files (no header).
TEXT_COLUMNS: tuple[str, ...] = tuple(
    c for c in CSV_COLUMNS
    if c not in ("O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement", "Location")
)

_EXTRA = "__extra"
_TEXT = "__text"
_TOKENS = "__tokens"
_THOUSANDS = r"^[+-]?\d{1,3}(,\d{3})+(\.\d*)?$"
#: Latest plausible Global_Time (2100-01-01, ms); keeps t_ns inside int64.
_MAX_GLOBAL_TIME_MS = 4_102_444_800_000


@dataclass(frozen=True)
class Check:
    """How one used column is parsed and checked.

    Attributes:
        column: NGSIM column name.
        out: the parsed column's name (SI, unit suffix).
        integer: the cell must be an integer.
        convert: source unit -> SI (from :mod:`ingest.units`), or ``None``.
        low, high: the possible range after conversion (inclusive), in ``unit``.
        unit: SI unit of ``out`` for messages.
    """

    column: str
    out: str
    integer: bool
    convert: Callable[[pl.Expr], pl.Expr] | None
    low: float
    high: float
    unit: str


CHECKS: tuple[Check, ...] = (
    Check("Vehicle_ID", "vid", True, None, 1, 2**31 - 1, ""),
    Check("Frame_ID", "frame", True, None, 0, 2**31 - 1, ""),
    Check("Global_Time", "t_ms", True, None, 1, _MAX_GLOBAL_TIME_MS, "ms"),
    Check("Local_Y", "pos_m", False, units.ft_to_m, -1e5, 1e5, "m"),
    Check("v_length", "length_m", False, units.ft_to_m, 0.1, 100.0, "m"),
    Check("v_Vel", "speed_mps", False, units.ftps_to_mps, 0.0, 100.0, "m/s"),
    Check("v_Acc", "accel_mps2", False, units.ftps2_to_mps2, -50.0, 50.0, "m/s^2"),
    Check("Lane_ID", "lane", True, None, 0, 1000, ""),
    Check("Preceding", "pred", True, None, 0, 2**31 - 1, ""),
    Check("Space_Headway", "headway_m", False, units.ft_to_m, 0.0, 20000.0, "m"),
)
USED_COLUMNS: tuple[str, ...] = tuple(c.column for c in CHECKS)
#: Vehicle id columns: decimal digits only (``1e3`` is not vehicle 1000, ``1.5`` not 1).
ID_COLUMNS: tuple[str, ...] = ("Vehicle_ID", "Preceding")
_DIGITS = r"^\+?[0-9]+$"
#: Parsed value columns compared to tell identical from conflicting duplicates.
VALUE_COLUMNS: tuple[str, ...] = tuple(c.out for c in CHECKS if c.out not in ("vid", "t_ms"))


@dataclass(frozen=True)
class Layout:
    """An NGSIM file layout.

    Attributes:
        name: ``csv-25`` (or ``csv-N`` for a header with N columns) or ``text-18``.
        kind: ``csv`` or ``text``.
        columns: column names by position (unknown CSV columns named ``__cK``).
        has_location: the ``Location`` column exists.
    """

    name: str
    kind: str
    columns: tuple[str, ...]
    has_location: bool


def _header_layout(line: str) -> Layout | None:
    names = [n.strip().strip('"').strip() for n in line.lstrip("\ufeff").split(",")]
    canonical = {c.lower(): c for c in CSV_COLUMNS}
    columns: list[str] = []
    for i, n in enumerate(names):
        c = canonical.get(n.lower())
        columns.append(c if c is not None and c not in columns else f"__c{i}")
    if not all(c in columns for c in USED_COLUMNS):
        return None
    return Layout(f"csv-{len(columns)}", "csv", tuple(columns), "Location" in columns)


def layout_from_head(head: bytes, complete: bool) -> Layout | None:
    """The layout the first bytes of a file show, or ``None`` when they are not NGSIM.

    Args:
        head: the first bytes of the file.
        complete: ``head`` is the whole file (its last line is not cut).
    """
    text = head.decode("utf-8", errors="replace")
    lines = text.split("\n")
    if not complete:
        lines = lines[:-1]
    lines = [ln.rstrip("\r") for ln in lines]
    if lines and "," in lines[0]:
        return _header_layout(lines[0])
    data = [ln.split() for ln in lines if ln.strip()][:5]
    if data and all(len(t) == len(TEXT_COLUMNS) and all(is_number(x) for x in t) for t in data):
        return Layout(f"text-{len(TEXT_COLUMNS)}", "text", TEXT_COLUMNS, False)
    return None


class Cells:
    """Expressions for the raw cells of a scanned layout."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout

    def raw(self, name: str) -> pl.Expr:
        """The raw cell of column ``name`` as a stripped string (null when absent)."""
        if self.layout.kind == "csv":
            return pl.col(name).str.strip_chars()
        idx = self.layout.columns.index(name)
        return pl.col(_TOKENS).list.get(idx, null_on_oob=True)

    def number(self, name: str) -> pl.Expr:
        """The cell as Float64 (thousands separators removed; null where it does not parse)."""
        cell = self.raw(name)
        if self.layout.kind == "csv":
            cell = cell.str.replace_all(",", "", literal=True)
        return cell.cast(pl.Float64, strict=False)

    def ident(self, name: str) -> pl.Expr:
        """A vehicle id cell (``Vehicle_ID``, ``Preceding``) as Int64: decimal digits only
        (thousands separators allowed in the CSV); null for anything else (``1e3``, ``1.5``,
        ``NaN``, ``abc``), which is counted as a bad cell, never read as another id."""
        cell = self.raw(name)
        if self.layout.kind == "csv":
            cell = cell.str.replace_all(",", "", literal=True)
        return pl.when(cell.str.contains(_DIGITS)).then(cell.cast(pl.Int64, strict=False)).otherwise(None)

    def location(self) -> pl.Expr:
        """``Location`` as a stripped string: null when empty, ``""`` for layouts without it."""
        if self.layout.has_location:
            loc = pl.col("Location").str.strip_chars()
            return pl.when(loc == "").then(pl.lit(None, pl.String)).otherwise(loc)
        return pl.lit("", pl.String)

    def field_problem(self) -> pl.Expr:
        """A description of a wrong number of fields, null when the line is well-formed."""
        n = len(self.layout.columns)
        if self.layout.kind == "csv":
            last = self.layout.columns[-1]
            return (pl.when(pl.col(_EXTRA).is_not_null())
                    .then(pl.lit(f"line has more fields than the header's {n}"))
                    .when(pl.col(last).is_null())
                    .then(pl.lit(f"line has fewer fields than the header's {n} (or an empty last cell)"))
                    .otherwise(pl.lit(None, pl.String)))
        count = pl.col(_TOKENS).list.len()
        return (pl.when(pl.col(_EXTRA).is_not_null())
                .then(pl.lit("line contains the control byte 0x1F"))
                .when(count != n)
                .then(pl.concat_str([pl.lit("line has "), count.cast(pl.String), pl.lit(f" fields, expected {n}")]))
                .otherwise(pl.lit(None, pl.String)))


def scan_raw(path: Path, layout: Layout) -> tuple[pl.LazyFrame, Cells, pl.Expr]:
    """A lazy all-string scan of the file with a ``line`` column (1-based line number).

    Returns:
        The lazy frame, the cell expressions, and an expression true on blank lines.
    """
    if layout.kind == "csv":
        schema = dict.fromkeys(layout.columns, pl.String) | {_EXTRA: pl.String}
        lf = pl.scan_csv(path, has_header=False, skip_rows=1, schema=schema, truncate_ragged_lines=True,
                         missing_columns="insert", encoding="utf8-lossy", row_index_name="line",
                         row_index_offset=2)
        blank = pl.col("Vehicle_ID").is_null() & pl.col(layout.columns[-1]).is_null()
    else:
        lf = pl.scan_csv(path, has_header=False, schema={_TEXT: pl.String, _EXTRA: pl.String},
                         separator="\x1f", quote_char=None, truncate_ragged_lines=True,
                         missing_columns="insert", encoding="utf8-lossy", row_index_name="line",
                         row_index_offset=1)
        lf = lf.with_columns(pl.col(_TEXT).str.extract_all(r"\S+").alias(_TOKENS))
        blank = pl.col(_TOKENS).list.len().fill_null(0) == 0
    return lf, Cells(layout), blank


def locate_quote_problem(path: Path) -> str | None:
    """Where a CSV quote opens and is not closed on its line (line and byte offset), if anywhere.

    NGSIM cells never span lines, so a line with an odd number of ``"`` is the culprit.
    """
    offset = 0
    with open(path, "rb") as handle:
        for line_no, raw in enumerate(handle, start=1):
            if raw.count(b'"') % 2 == 1:
                return f"line {line_no} (byte offset {offset})"
            offset += len(raw)
    return None


def run_lazy(lf: pl.LazyFrame, path: Path, quoted: bool) -> pl.DataFrame:
    """Collect a scan with the streaming engine, turning reader failures into IngestError.

    Raises:
        IngestError: the reader failed (names the file and, for a broken quote, the place).
    """
    try:
        return lf.collect(engine="streaming")
    except (pl.exceptions.PolarsError, pl.exceptions.PanicException) as err:
        text = str(err).split("\n")[0]
        where = locate_quote_problem(path) if quoted else None
        if where is not None:
            raise IngestError(f"{path}: {where}: a quoted cell is never closed (expected a matching '\"' "
                              "on the same line)") from None
        raise IngestError(f"{path}: cannot read as NGSIM ({type(err).__name__}: {text})") from None


def collect_selected(path: Path, layout: Layout, vehicle_ids: list[int], location: str | None) -> pl.DataFrame:
    """Stream the file and collect the raw cells of the selected vehicles only.

    Rows whose ``Vehicle_ID`` does not parse are collected too (they are counted as bad cells:
    they may belong to a selected vehicle).

    Returns:
        Columns ``line``, ``loc``, ``__fields`` and each used column as a raw string.

    Raises:
        IngestError: the file cannot be read.
    """
    lf, cells, blank = scan_raw(path, layout)
    vid = cells.ident("Vehicle_ID")
    cond = ~blank & (vid.is_in(list(vehicle_ids)) | vid.is_null())
    if location is not None and layout.has_location:
        loc = cells.location()
        cond = cond & ((loc == location) | loc.is_null() | vid.is_null())
    selected = lf.filter(cond).select(
        pl.col("line").cast(pl.Int64),
        cells.location().alias("loc"),
        cells.field_problem().alias("__fields"),
        *[cells.raw(c).alias(c) for c in USED_COLUMNS],
    )
    return run_lazy(selected, path, layout.kind == "csv")


def validate_rows(raw: pl.DataFrame, layout: Layout, account: RowAccount) -> pl.DataFrame:
    """Parse and check every used cell; count rejected rows by reason.

    A row takes the first reason that applies: ``bad_cell`` (wrong field count, empty cell,
    not a number, not an integer, malformed thousands separator), then ``nan``, then
    ``impossible_value`` (infinite, or outside :data:`CHECKS`' ranges).

    Returns:
        The valid rows: ``line``, ``loc`` and the parsed columns named in :data:`CHECKS`.
    """
    account.read += raw.height
    thousands = layout.kind == "csv"
    flags: list[pl.Expr] = []
    for c in CHECKS:
        cell = pl.col(c.column)
        missing = cell.is_null() | (cell == "")
        clean = cell.str.replace_all(",", "", literal=True) if thousands else cell
        value = clean.cast(pl.Float64, strict=False)
        bad = missing | value.is_null()
        if thousands:
            bad = bad | (cell.str.contains(",", literal=True) & ~cell.str.contains(_THOUSANDS))
        if c.integer:
            bad = bad | (value.is_finite() & (value != value.floor()))
        if c.column in ID_COLUMNS:
            bad = bad | ~clean.str.contains(_DIGITS).fill_null(False)
        si = c.convert(value) if c.convert else value
        flags += [
            bad.fill_null(True).alias(f"__bad_{c.column}"),
            value.is_nan().fill_null(False).alias(f"__nan_{c.column}"),
            (~si.is_finite() | (si < c.low) | (si > c.high)).fill_null(False).alias(f"__imp_{c.column}"),
            (si.cast(pl.Int64, strict=False) if c.integer else si).alias(c.out),
        ]
    if layout.has_location:
        loc_bad = pl.col("loc").is_null()
    else:
        loc_bad = pl.lit(False)
    df = raw.with_columns(*flags, loc_bad.alias("__bad_Location"))
    cols = list(USED_COLUMNS) + (["Location"] if layout.has_location else [])

    def first(kind: str, names: list[str]) -> pl.Expr:
        return pl.coalesce([pl.when(pl.col(f"__{kind}_{n}")).then(pl.lit(n)) for n in names])

    any_bad = pl.col("__fields").is_not_null() | pl.any_horizontal([pl.col(f"__bad_{n}") for n in cols])
    any_nan = pl.any_horizontal([pl.col(f"__nan_{n}") for n in USED_COLUMNS])
    any_imp = pl.any_horizontal([pl.col(f"__imp_{n}") for n in USED_COLUMNS])
    df = df.with_columns(
        pl.when(any_bad).then(pl.lit("bad_cell")).when(any_nan).then(pl.lit("nan"))
        .when(any_imp).then(pl.lit("impossible_value")).otherwise(pl.lit(None, pl.String)).alias("__reason"),
        pl.when(pl.col("__fields").is_not_null()).then(pl.lit("(fields)"))
        .when(any_bad).then(first("bad", cols))
        .when(any_nan).then(first("nan", list(USED_COLUMNS)))
        .when(any_imp).then(first("imp", list(USED_COLUMNS))).alias("__column"),
    )
    rejected = df.filter(pl.col("__reason").is_not_null())
    if rejected.height:
        groups = (rejected.sort("line").group_by(["__reason", "__column", "__fields"], maintain_order=True)
                  .agg(pl.len().alias("n"), pl.all().first()))
        for row in groups.sort("line").iter_rows(named=True):
            account.reject(row["__reason"], row["n"], f"line {row['line']}", _message(row))
    return df.filter(pl.col("__reason").is_null()).select(
        "line", "loc", *[c.out for c in CHECKS])


def _message(row: dict[str, object]) -> str:
    """What was wrong with the first rejected row of a (reason, column) group."""
    reason, column = row["__reason"], str(row["__column"])
    if column == "(fields)":
        return f"bad cell: {row['__fields']}"
    if column == "Location":
        return "bad cell: Location is empty (expected a site name such as i-80)"
    check = next(c for c in CHECKS if c.column == column)
    raw = row[column]
    if reason == "bad_cell":
        if raw is None or raw == "":
            return f"bad cell: {column} is empty (expected {'an integer' if check.integer else 'a number'})"
        want = "an integer" if check.integer else "a number"
        if "," in str(raw):
            want += " (thousands separators as in 1,234.5)"
        return f"bad cell: {column} = {raw!r} is not {want}"
    if reason == "nan":
        return f"NaN: {column} = {raw!r} (expected a number)"
    value = row[check.out]
    unit = f" {check.unit}" if check.unit else ""
    return (f"impossible value: {column} = {raw!r} ({value}{unit} in SI), expected "
            f"{check.low:g}..{check.high:g}{unit}")


def order_rows(valid: pl.DataFrame, account: RowAccount) -> pl.DataFrame:
    """Sort, split ids into trajectories, drop duplicates and non-monotonic frames.

    Rows sort by (location, vehicle, Global_Time, line). A vehicle id seen again after more
    than :data:`TRAJECTORY_GAP_MS` starts another trajectory (``seg``). A second row of a
    trajectory at the same Global_Time is a ``duplicate`` (the first in the file is kept;
    duplicates with different values are reported as conflicting). A row whose Frame_ID
    does not exceed the previous sample's is ``non_monotonic``.

    Returns:
        The kept rows with a ``seg`` column, sorted.
    """
    keys = ["loc", "vid", "seg"]
    df = valid.sort(["loc", "vid", "t_ms", "line"]).with_columns(
        (pl.col("t_ms").diff() > TRAJECTORY_GAP_MS).fill_null(False).cast(pl.Int32).cum_sum()
        .over(["loc", "vid"]).alias("seg")
    )
    same_t = [*keys, "t_ms"]
    df = df.with_columns(
        (pl.col("t_ms") == pl.col("t_ms").shift(1)).fill_null(False).over(keys).alias("__dup"),
        pl.col("line").first().over(same_t).alias("__orig"),
        pl.any_horizontal([pl.col(c) != pl.col(c).first().over(same_t) for c in VALUE_COLUMNS])
        .alias("__conflict"),
    )
    dups = df.filter(pl.col("__dup"))
    for conflict, group in ((False, dups.filter(~pl.col("__conflict"))), (True, dups.filter(pl.col("__conflict")))):
        if group.height:
            r = group.sort("line").row(0, named=True)
            what = ("conflicting duplicate: differs from" if conflict else "duplicate row: repeats")
            account.reject("duplicate", group.height, f"line {r['line']}",
                           f"{what} line {r['__orig']} (vehicle {r['vid']}, Global_Time {r['t_ms']} ms); "
                           "kept the first in the file")
    df = df.filter(~pl.col("__dup")).with_columns(
        pl.col("frame").shift(1).over(keys).alias("__prev_frame"))
    bad = df.filter(pl.col("frame") <= pl.col("__prev_frame"))
    if bad.height:
        r = bad.sort("line").row(0, named=True)
        account.reject("non_monotonic", bad.height, f"line {r['line']}",
                       f"Frame_ID {r['frame']} at Global_Time {r['t_ms']} ms does not exceed the previous "
                       f"sample's Frame_ID {r['__prev_frame']} (vehicle {r['vid']}); expected frames "
                       "increasing with time")
    return df.filter(~(pl.col("frame") <= pl.col("__prev_frame")).fill_null(False)).drop(
        "__dup", "__orig", "__conflict", "__prev_frame")
