"""NGSIM vehicle trajectories -> common trace (``--format ngsim``).

Two layouts (facts in ``docs/ingest.md``): the current 25-column CSV with a header (numbers
possibly written with thousands separators) and the legacy 18-column whitespace text files
without header. Both are read lazily with an explicit all-string schema, filtered by vehicle
id first, and only the selected vehicles' rows are collected, so memory stays bounded by the
selection, not by the file. Every used cell is parsed and checked here: a cell that does not
parse is counted as ``bad_cell``, never turned into null.

Selection: ``--vehicle ID`` gives a leader-only trace; ``--platoon ID [--length N]`` a leader
and its chain of followers through ``Preceding`` in one lane, over the longest run of frames
where the whole chain is present. Gaps follow the trace convention (bumper to bumper):
``gap = Space_Headway - v_length of the predecessor``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace, new_metadata
from ingest import units
from ingest.accounting import RowAccount
from ingest.files import check_line_lengths
from ingest.limits import Limits
from ingest.ngsim_chains import MIN_PLATOON_S, Chain, FollowGraph, format_ref
from ingest.ngsim_rows import (
    CSV_COLUMNS,
    TEXT_COLUMNS,
    Layout,
    collect_selected,
    layout_from_head,
    order_rows,
    run_lazy,
    scan_raw,
    validate_rows,
)
from ingest.registry import SNIFF_BYTES, Ingester, IngestOptions, read_head, register

PRODUCER = "ingest.ngsim"
#: NGSIM samples every 0.1 s; a larger step between two common frames ends a run.
FRAME_MS = 100

_REF = re.compile(r"^(?:(?P<loc>[^:@\s]+):)?(?P<vid>\d+)(?:@(?P<t>\d+))?$")


@dataclass(frozen=True)
class VehicleRef:
    """A ``--vehicle``/``--platoon`` value: ``[LOCATION:]ID[@T_MS]``.

    Attributes:
        vehicle: NGSIM ``Vehicle_ID``.
        location: NGSIM ``Location`` (``None``: any).
        t_ms: a ``Global_Time`` (ms) inside the wanted trajectory (``None``: any).
    """

    vehicle: int
    location: str | None = None
    t_ms: int | None = None


def parse_ref(text: str, option: str) -> VehicleRef:
    """Parse a vehicle reference.

    Raises:
        IngestError: not of the form ``ID``, ``LOCATION:ID`` or ``LOCATION:ID@T_MS``.
    """
    m = _REF.match(text.strip())
    if not m:
        raise IngestError(
            f"{option} {text!r}: expected an NGSIM Vehicle_ID such as 1067, i-80:1067 or "
            "i-80:1067@1113433136100 (location and first Global_Time in ms qualify a reused id)"
        )
    return VehicleRef(int(m["vid"]), m["loc"], int(m["t"]) if m["t"] else None)


def read_layout(path: Path) -> Layout:
    """The layout of an NGSIM file, from its first bytes.

    Raises:
        IngestError: neither the 25-column CSV header nor 18 numeric whitespace fields.
    """
    head = read_head(path)
    layout = layout_from_head(head, complete=len(head) < SNIFF_BYTES)
    if layout is None:
        raise IngestError(
            f"{path}: line 1: not NGSIM (expected a CSV header naming {', '.join(CSV_COLUMNS[:4])}, ... "
            f"or {len(TEXT_COLUMNS)} whitespace-separated numbers)"
        )
    return layout


def scan_follow_graph(path: Path, layout: Layout) -> FollowGraph:
    """Reduce the whole file (streaming) to its follow graph.

    Raises:
        IngestError: the file cannot be read as CSV (names the place where possible).
    """
    lf, cells, blank = scan_raw(path, layout)

    def num(name: str) -> pl.Expr:
        return cells.number(name).cast(pl.Int64, strict=False)

    keyed = lf.filter(~blank).select(
        cells.location().alias("loc"),
        cells.ident("Vehicle_ID").alias("vid"),
        num("Lane_ID").alias("lane"),
        cells.ident("Preceding").alias("pred"),
        num("Global_Time").alias("t"),
    )
    buckets = (
        keyed.with_columns((pl.col("t") // 60_000).alias("minute"))
        .group_by(["loc", "vid", "lane", "pred", "minute"])
        .agg(pl.len().alias("n"), pl.col("t").min().alias("t_min"), pl.col("t").max().alias("t_max"))
    )
    df = run_lazy(buckets, path, layout.kind == "csv")
    file_rows = int(df["n"].sum()) if df.height else 0
    return FollowGraph.from_buckets(df.with_columns(pl.col("n").cast(pl.Int64)), file_rows)


def list_platoons(path: Path, top: int = 10, min_duration_s: float = MIN_PLATOON_S,
                  max_line_bytes: int = Limits.max_line_bytes) -> list[Chain]:
    """The longest platoon chains of an NGSIM file (what ``--list-platoons`` prints).

    Raises:
        IngestError: not an NGSIM file, unreadable, or a line over ``max_line_bytes``.
    """
    path = Path(path)
    layout = read_layout(path)
    check_line_lengths(path, max_line_bytes)
    return scan_follow_graph(path, layout).longest_chains(top, min_duration_s)


class NgsimIngester(Ingester):
    """NGSIM trajectories: 25-column CSV or legacy 18-column text."""

    name = "ngsim"
    description = "NGSIM vehicle trajectories (25-column CSV or legacy 18-column text)"

    def sniff(self, path: Path, head: bytes) -> bool:
        return bool(head) and layout_from_head(head, complete=len(head) < SNIFF_BYTES) is not None

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Ingest one NGSIM file with a ``vehicle`` or ``platoon`` selection.

        Raises:
            IngestError: no or conflicting selection (the error lists the longest chains),
                unknown vehicle, unreadable file, or damage under ``strict``.
        """
        if len(paths) != 1:
            raise IngestError(f"ngsim: ingest one file at a time (got {len(paths)})")
        path = Path(paths[0])
        layout = read_layout(path)
        check_line_lengths(path, options.limits.max_line_bytes)
        if options.vehicle is not None and options.platoon is not None:
            raise IngestError(f"ngsim: give either {options.name('vehicle')} or {options.name('platoon')}, not both")
        if options.length is not None and options.platoon is None:
            raise IngestError(f"ngsim: {options.name('length')} needs {options.name('platoon')} LEADER")
        if options.vehicle is not None:
            return _ingest_vehicle(path, layout, options)
        if options.platoon is not None:
            return _ingest_platoon(path, layout, options)
        chains = list_platoons(path, top=5)
        listing = "; ".join(c.describe(options.name("platoon")) for c in chains) or "none found"
        raise IngestError(
            f"{path}: NGSIM holds many vehicles; choose {options.name('vehicle')} ID (one leader drive) or "
            f"{options.name('platoon')} LEADER [{options.name('length')} N]. Longest chains: {listing}"
        )


def _ingest_vehicle(path: Path, layout: Layout, options: IngestOptions) -> Trace:
    """One vehicle as a leader-only trace (vehicle index 0, no gap)."""
    ref = parse_ref(str(options.vehicle), options.name("vehicle"))
    account = RowAccount(str(path))
    raw = collect_selected(path, layout, [ref.vehicle], ref.location)
    rows = order_rows(validate_rows(raw, layout, account), account)
    traj = _pick_trajectory(path, rows, ref, account, options.name("vehicle"))
    kept = rows.filter(_in_traj(traj))
    _reject_other_trajectories(rows, [traj], account)
    frame = kept.select(
        units.ms_to_ns(pl.col("t_ms")).alias("t_ns"),
        pl.lit(0, pl.Int16).alias("vehicle"),
        pl.col("vid").cast(pl.String).alias("vehicle_id"),
        "pos_m", "speed_mps", "accel_mps2",
        pl.lit(None, pl.Float64).alias("gap_m"),
    )
    selection = {"mode": "vehicle", "location": traj["loc"], "lane_ids": sorted(kept["lane"].unique().to_list()),
                 "vehicle_ids": [traj["vid"]], "trajectory": format_ref(traj["loc"], traj["vid"], traj["t_first"])}
    return _finish(path, layout, options, account, frame, [str(traj["vid"])], selection)


def _ingest_platoon(path: Path, layout: Layout, options: IngestOptions) -> Trace:
    """A leader and its chain of followers over the longest run of common frames."""
    ref = parse_ref(str(options.platoon), options.name("platoon"))
    if options.length is not None and options.length < 2:
        raise IngestError(f"{options.name('length')} {options.length}: a platoon has at least 2 vehicles "
                          f"(use {options.name('vehicle')} for one)")
    graph = scan_follow_graph(path, layout)
    chain = _choose_chain(path, graph, ref, options)
    account = RowAccount(str(path))
    raw = collect_selected(path, layout, list(chain.vehicle_ids), chain.location)
    rows = order_rows(validate_rows(raw, layout, account), account)
    trajs = []
    for vid in chain.vehicle_ids:
        trajs.append(_overlapping_trajectory(path, rows, chain, vid))
    _reject_other_trajectories(rows, trajs, account)
    member_rows = [rows.filter(_in_traj(t)) for t in trajs]
    present = []
    for i, r in enumerate(member_rows):
        ok = pl.col("lane") == chain.lane
        if i > 0:
            ok = ok & (pl.col("pred") == chain.vehicle_ids[i - 1])
        present.append(r.filter(ok).select("t_ms"))
    common = present[0]
    for p in present[1:]:
        common = common.join(p, on="t_ms", how="inner")
    common = common.sort("t_ms")
    if common.height == 0:
        raise IngestError(
            f"{path}: platoon {chain.leader_ref}: the chain {list(chain.vehicle_ids)} is never all present "
            f"in lane {chain.lane} with each follower behind its predecessor (after rejecting damaged rows)"
        )
    runs = common.with_columns(
        (pl.col("t_ms").diff() > FRAME_MS * 3 // 2).fill_null(False).cast(pl.Int32).cum_sum().alias("run")
    )
    sizes = runs.group_by("run").agg(pl.len().alias("n"), pl.col("t_ms").min().alias("t0")).sort(
        ["n", "t0"], descending=[True, False])
    run_t = runs.filter(pl.col("run") == sizes["run"][0]).select("t_ms")
    t_lo, t_hi = int(run_t["t_ms"].min()), int(run_t["t_ms"].max())
    frames = []
    for i, r in enumerate(member_rows):
        inside = r.join(run_t, on="t_ms", how="semi")
        outside = r.join(run_t, on="t_ms", how="anti")
        if outside.height:
            account.reject(
                "outside_platoon_frames", outside.height, f"line {int(outside['line'].min())}",
                f"vehicle {chain.vehicle_ids[i]}: sample outside the platoon's common frames "
                f"(Global_Time {t_lo}..{t_hi} ms, lane {chain.lane})",
            )
        frames.append(inside.with_columns(pl.lit(i, pl.Int16).alias("vehicle")))
    frame = _with_gaps(frames, account)
    if sizes.height > 1:
        account.warn(int(common.height - run_t.height), f"Global_Time {int(common['t_ms'].min())} ms",
                     f"the chain is present in {sizes.height} separate runs of frames; kept the longest "
                     f"({run_t.height} frames from {t_lo} ms)")
    selection = {
        "mode": "platoon", "location": chain.location, "lane_ids": [chain.lane],
        "vehicle_ids": list(chain.vehicle_ids), "leader": chain.leader_ref,
        "t_first_ms": t_lo, "t_last_ms": t_hi, "frames": run_t.height,
    }
    return _finish(path, layout, options, account, frame, [str(v) for v in chain.vehicle_ids], selection)


def _with_gaps(frames: list[pl.DataFrame], account: RowAccount) -> pl.DataFrame:
    """Trace rows with the bumper-to-bumper gap: ``Space_Headway - v_length`` of the predecessor."""
    out = []
    for i, f in enumerate(frames):
        if i == 0:
            gap = f.with_columns(pl.lit(None, pl.Float64).alias("gap_m"))
        else:
            pred = frames[i - 1].select("t_ms", pl.col("length_m").alias("pred_length_m"))
            gap = f.join(pred, on="t_ms", how="left").with_columns(
                (pl.col("headway_m") - pl.col("pred_length_m")).alias("gap_m"))
            neg = gap.filter(pl.col("gap_m") < 0)
            if neg.height:
                account.warn(neg.height, f"line {int(neg['line'].min())}",
                             f"vehicle {int(neg['vid'][0])}: Space_Headway shorter than the predecessor's "
                             "v_length (negative bumper-to-bumper gap, kept as recorded)")
        out.append(gap.select(
            units.ms_to_ns(pl.col("t_ms")).alias("t_ns"), "vehicle",
            pl.col("vid").cast(pl.String).alias("vehicle_id"),
            "pos_m", "speed_mps", "accel_mps2", "gap_m",
        ))
    return pl.concat(out)


def _choose_chain(path: Path, graph: FollowGraph, ref: VehicleRef, options: IngestOptions) -> Chain:
    """The chain a ``platoon`` reference names (at least ``options.length`` vehicles).

    Raises:
        IngestError: unknown or ambiguous leader, no follower, or a chain shorter than ``length``.
    """
    length, platoon = options.length, options.name("platoon")
    spans = graph.leader_spans(ref.vehicle, ref.location, ref.t_ms)
    if not spans:
        raise IngestError(f"{path}: {platoon} {format_ref(ref.location or '', ref.vehicle, ref.t_ms)}: "
                          f"no such vehicle in the file ({graph.file_rows} rows)")
    if len(spans) > 1:
        listing = "; ".join(
            f"{format_ref(s.location, s.vehicle, s.t_first_ms)}"
            + (f" ({c.length} vehicles)" if (c := graph.best_chain(s)) else " (no followers)")
            for s in spans)
        raise IngestError(f"{path}: {platoon} {ref.vehicle} names {len(spans)} trajectories "
                          f"(NGSIM reuses ids across sites and periods); qualify it: {listing}")
    chain = graph.best_chain(spans[0], length)
    if chain is None:
        raise IngestError(f"{path}: {platoon} {ref.vehicle}: no vehicle follows it in its lane for "
                          f"{MIN_PLATOON_S:g} s or more")
    if length is not None and chain.length < length:
        longest = graph.best_chain(spans[0])
        raise IngestError(f"{path}: {platoon} {ref.vehicle} {options.name('length')} {length}: the longest chain "
                          f"is {longest.length if longest else chain.length} vehicles ({chain.describe(platoon)})")
    return chain


def _trajectories(rows: pl.DataFrame) -> pl.DataFrame:
    return (rows.group_by(["loc", "vid", "seg"])
            .agg(pl.col("t_ms").min().alias("t_first"), pl.col("t_ms").max().alias("t_last"),
                 pl.len().alias("n"))
            .sort(["loc", "vid", "t_first"]))


def _pick_trajectory(path: Path, rows: pl.DataFrame, ref: VehicleRef, account: RowAccount,
                     option: str) -> dict[str, Any]:
    """The one trajectory a reference names.

    Raises:
        IngestError: none (unknown id or all rows rejected) or several (lists qualified ids).
    """
    trajs = _trajectories(rows).filter(pl.col("vid") == ref.vehicle)
    if ref.t_ms is not None:
        trajs = trajs.filter((pl.col("t_first") <= ref.t_ms) & (pl.col("t_last") >= ref.t_ms))
    name = format_ref(ref.location or "", ref.vehicle, ref.t_ms)
    if trajs.height == 0:
        if account.read == 0:
            raise IngestError(f"{path}: {option} {name}: no such vehicle in the file")
        raise IngestError(
            f"{path}: {option} {name}: no valid rows ({account.read} rows read, rejected "
            f"{dict(account.rejected)}; first: {account.warnings[0]['location'] if account.warnings else '-'})")
    if trajs.height > 1:
        listing = ", ".join(format_ref(t["loc"], t["vid"], t["t_first"]) + f" ({t['n']} rows)"
                            for t in trajs.iter_rows(named=True))
        raise IngestError(f"{path}: {option} {name} names {trajs.height} trajectories (NGSIM reuses ids "
                          f"across sites and periods); qualify it: {listing}")
    return trajs.row(0, named=True)


def _overlapping_trajectory(path: Path, rows: pl.DataFrame, chain: Chain, vid: int) -> dict[str, Any]:
    """The trajectory of ``vid`` that overlaps the chain's window most.

    Raises:
        IngestError: all rows of the vehicle were rejected.
    """
    trajs = _trajectories(rows).filter(pl.col("vid") == vid).with_columns(
        (pl.min_horizontal(pl.col("t_last"), chain.t_last_ms)
         - pl.max_horizontal(pl.col("t_first"), chain.t_first_ms)).alias("overlap")
    ).sort(["overlap", "t_first"], descending=[True, False])
    if trajs.height == 0 or trajs["overlap"][0] < 0:
        raise IngestError(f"{path}: platoon {chain.leader_ref}: vehicle {vid} has no valid rows in the "
                          f"chain's window ({chain.t_first_ms}..{chain.t_last_ms} ms)")
    return trajs.row(0, named=True)


def _in_traj(traj: dict[str, Any]) -> pl.Expr:
    return (pl.col("loc") == traj["loc"]) & (pl.col("vid") == traj["vid"]) & (pl.col("seg") == traj["seg"])


def _reject_other_trajectories(rows: pl.DataFrame, chosen: list[dict[str, Any]], account: RowAccount) -> None:
    """Count valid rows of the selected ids that belong to other trajectories."""
    keep = pl.lit(False)
    for t in chosen:
        keep = keep | _in_traj(t)
    other = rows.filter(~keep)
    for (loc, vid), group in other.group_by(["loc", "vid"], maintain_order=True):
        first = group.sort("line").row(0, named=True)
        account.reject("other_trajectory", group.height, f"line {first['line']}",
                       f"vehicle {format_ref(str(loc), int(vid))}: rows of another trajectory with the same "
                       f"id (from Global_Time {int(group['t_ms'].min())} ms); not the selected one")


def _finish(path: Path, layout: Layout, options: IngestOptions, account: RowAccount,
            frame: pl.DataFrame, vehicle_ids: list[str], selection: dict[str, Any]) -> Trace:
    """Account, build metadata and return the trace.

    Raises:
        IngestError: strict mode and damaged rows.
    """
    frame = frame.sort(["vehicle", "t_ns"])
    account.kept = frame.height
    account.check(options.strict, options.name("strict"))
    record = input_record(path, PRODUCER, options.to_json())
    record["rows"] = account.rows_json()
    record["layout"] = layout.name
    record["selection"] = selection
    record["integrity"] = ["NGSIM tables carry no checksums; the sha256 is of the file as ingested"]
    meta = new_metadata(vehicle_ids, None, [record], account.warnings)
    return Trace(frame, meta)


register(NgsimIngester())
