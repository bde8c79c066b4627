"""``forensic ingest``: source files (NGSIM, EPA schedules, recorded logs) -> common trace."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from forensic.app.flags import INGEST_FLAGS, told
from forensic.app.guard import refuse_irregular_inputs
from forensic.cli.app import app, console_err, flag_errors, handle_errors, output_guard, write_stdout
from forensic.errors import IngestError
from forensic.provenance import dumps_deterministic
from forensic.trace import Trace, write_trace
from ingest.limits import HELP, Limits, limits_from
from ingest.registry import IngestOptions, detect_format, ingest_sources
from reports.terminal import SafeConsole


def _summary(trace: Trace, out: Path, fmt: str) -> dict[str, Any]:
    """The JSON summary of an ingest (what ``--json`` prints)."""
    frame = trace.frame
    inputs = [
        {"path": p.get("path"), "sha256": p.get("sha256"), "producer": p.get("producer"), "rows": p.get("rows")}
        for p in trace.meta.get("provenance", [])
    ]
    warnings = trace.meta.get("warnings", [])
    return {
        "out": str(out),
        "format": fmt,
        "rows": frame.height,
        "n_vehicles": trace.n_vehicles,
        "vehicle_ids": trace.vehicle_ids,
        "t0_ns": trace.t0_ns,
        "duration_s": trace.duration_s,
        "inputs": inputs,
        "warnings": len(warnings),
        "first_warnings": warnings[:10],
    }


def _list_platoons(sources: list[Path], fmt: str, as_json: bool, limits: Limits) -> None:
    """Print the longest chains of NGSIM sources."""
    from ingest.ngsim import list_platoons

    listing: list[dict[str, Any]] = []
    for src in sources:
        found = fmt if fmt != "auto" else detect_format(src)
        if found != "ngsim":
            raise IngestError(f"{src}: --list-platoons reads NGSIM trajectories; this input is {found!r}")
        listing.append({"path": str(src), "chains": [c.to_json() for c in list_platoons(src, max_line_bytes=limits.max_line_bytes)]})
    if as_json:
        write_stdout(dumps_deterministic(listing))
        return
    out = SafeConsole()
    for item in listing:
        table = Table(title=f"longest platoon chains in {item['path']}")
        for col in ("--platoon", "vehicles", "ids (leader first)", "lane", "about s"):
            table.add_column(col)
        for c in item["chains"]:
            table.add_row(c["leader"], str(c["length"]), " ".join(map(str, c["vehicle_ids"])),
                          str(c["lane"]), f"{c['duration_s']:.1f}")
        out.print(table)
        if not item["chains"]:
            out.print("no chain of two or more vehicles found")


#: The ingest options' settings -> this command's flags (ingesters' messages name
#: the settings the way the options say).
SELECTION_FLAGS = {"vehicle": "--vehicle", "platoon": "--platoon", "length": "--length", "strict": "--strict"}


@app.command("ingest")
@handle_errors
@flag_errors(INGEST_FLAGS)
def ingest_command(
    sources: Annotated[list[Path], typer.Argument(metavar="SOURCE...", help="Input files (or ROS 2 bag folders).")],
    out: Annotated[Path | None, typer.Option("--out", help="Trace file to write (.parquet). [required] (except with --list-platoons)")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Input format: auto (sniffed by content) or a name.")] = "auto",
    vehicle: Annotated[str | None, typer.Option(
        "--vehicle", help="NGSIM: one vehicle as a leader-only trace: ID, LOCATION:ID or LOCATION:ID@T_MS.")] = None,
    platoon: Annotated[str | None, typer.Option(
        "--platoon", help="NGSIM: the leader of a chain of followers (same forms as --vehicle).")] = None,
    length: Annotated[int | None, typer.Option(
        "--length", help="NGSIM: vehicles in the platoon, leader included (default: the longest chain).")] = None,
    list_platoons: Annotated[bool, typer.Option(
        "--list-platoons", help="NGSIM: list the longest chains and exit.", metavar="")] = False,
    topic_map: Annotated[Path | None, typer.Option(
        "--topic-map", help="Recorded logs: TOML mapping your topics and fields to the convention.")] = None,
    msg_dir: Annotated[Path | None, typer.Option(
        "--msg-dir", help="ROS logs: a folder of .msg definitions.")] = None,
    mode_map: Annotated[Path | None, typer.Option(
        "--mode-map", help="Per-vehicle V2X logs: TOML mapping geofence/speed-limit messages to modes.")] = None,
    vehicle_length: Annotated[float | None, typer.Option(
        "--vehicle-length", help="Per-vehicle V2X logs: vehicle length in m for gaps from positions (default 5).")] = None,
    payload: Annotated[str | None, typer.Option(
        "--payload", help="Per-vehicle V2X logs: the V2V payload followers use: acceleration or speed_command.")] = None,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Damaged input is an error instead of salvage with warnings.", metavar="")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON summary on stdout.", metavar="")] = False,
    max_line_bytes: Annotated[int | None, typer.Option(
        "--max-line-bytes", help=f"{HELP['max_line_bytes']} Default {Limits.max_line_bytes}.")] = None,
    max_chunk_bytes: Annotated[int | None, typer.Option(
        "--max-chunk-bytes", help=f"{HELP['max_chunk_bytes']} Default {Limits.max_chunk_bytes}.")] = None,
    max_inflation: Annotated[int | None, typer.Option(
        "--max-inflation", help=f"{HELP['max_inflation']} Default {Limits.max_inflation}.")] = None,
    max_decompressed_bytes: Annotated[int | None, typer.Option(
        "--max-decompressed-bytes",
        help=f"{HELP['max_decompressed_bytes']} Default {Limits.max_decompressed_bytes}.")] = None,
    max_schema_bytes: Annotated[int | None, typer.Option(
        "--max-schema-bytes", help=f"{HELP['max_schema_bytes']} Default {Limits.max_schema_bytes}.")] = None,
    max_schema_fields: Annotated[int | None, typer.Option(
        "--max-schema-fields", help=f"{HELP['max_schema_fields']} Default {Limits.max_schema_fields}.")] = None,
) -> None:
    """Read sources into one trace (SI units, provenance, row accounting, warnings)."""
    refuse_irregular_inputs([*sources, topic_map, mode_map])
    limits = limits_from({"max_line_bytes": max_line_bytes, "max_chunk_bytes": max_chunk_bytes,
                          "max_inflation": max_inflation, "max_decompressed_bytes": max_decompressed_bytes,
                          "max_schema_bytes": max_schema_bytes, "max_schema_fields": max_schema_fields})
    if fmt != "auto":
        from ingest.registry import load_all

        known = sorted(load_all())
        if fmt not in known:
            raise typer.BadParameter(f"unknown format {fmt!r}; known: auto, {', '.join(known)}", param_hint="--format")
    if list_platoons:
        _list_platoons(sources, fmt, as_json, limits)
        return
    if out is None:
        raise typer.BadParameter("--out TRACE.parquet is required (unless --list-platoons)", param_hint="--out")
    output_guard([*sources, topic_map, msg_dir, mode_map]).check("--out", out)
    extra: dict[str, Any] = {}
    if mode_map is not None:
        extra["mode_map"] = str(mode_map)
    if vehicle_length is not None:
        if not 0 <= vehicle_length <= 30:
            raise typer.BadParameter(f"expected 0..30 m, got {vehicle_length}", param_hint="--vehicle-length")
        extra["vehicle_length_m"] = vehicle_length
    if payload is not None:
        extra["payload"] = payload
    options = IngestOptions(vehicle=vehicle, platoon=platoon, length=length, topic_map=topic_map,
                            msg_dir=msg_dir, strict=strict, extra=extra, limits=limits, names=SELECTION_FLAGS)
    from forensic.cli.progress import progress

    with progress(f"ingesting {len(sources)} input(s)", quiet=as_json) as steps:
        trace = ingest_sources(sources, fmt, options)
        steps.step(f"writing {out.name}")
        write_trace(trace, out)
    summary = _summary(trace, out, fmt if fmt != "auto" else detect_format(sources[0]))
    if as_json:
        write_stdout(dumps_deterministic(summary))
    for item in summary["inputs"]:
        rows = item["rows"] or {}
        rejected = ", ".join(f"{k} {v}" for k, v in (rows.get("rejected") or {}).items()) or "none"
        console_err.print(f"{item['path']}: read {rows.get('read')} rows, kept {rows.get('kept')}, "
                          f"rejected: {rejected}", markup=False)
    console_err.print(
        f"wrote {out}: {summary['format']}, {summary['n_vehicles']} vehicle(s) "
        f"[{', '.join(summary['vehicle_ids'])}], {summary['rows']} rows, {summary['duration_s']:.2f} s, "
        f"{summary['warnings']} warning(s)", markup=False)
    for w in summary["first_warnings"][:5]:  # the trace names settings; the terminal, this command's flags
        console_err.print(f"  warning: {w.get('location')}: {told(str(w.get('message')), INGEST_FLAGS)} "
                          f"(x{w.get('count')})", markup=False)
