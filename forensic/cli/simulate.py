"""``forensic scenarios`` and ``forensic simulate``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from forensic.app.flags import RECORD_FLAGS
from forensic.cli.app import app, console_err, flag_errors, handle_errors, output_guard, write_stdout
from forensic.errors import ConfigError
from forensic.impairments import IMPAIR_HELP, one_impairment
from forensic.profiles import builtin_profile, profile_from_trace
from forensic.provenance import dumps_deterministic, input_record
from forensic.scenarios import BUILTIN_SCENARIOS, get_scenario
from forensic.simulator import simulate
from forensic.trace import read_trace, write_trace
from forensic.trace_values import Warning as TraceWarning
from ingest.record import record_format_for, record_trace
from reports.terminal import SafeConsole


@app.command("scenarios")
@handle_errors
def scenarios_command(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.", metavar="")] = False,
) -> None:
    """List the built-in attack scenarios."""
    if as_json:
        write_stdout(dumps_deterministic([s.to_json() for s in BUILTIN_SCENARIOS.values()]))
        return
    table = Table(title="built-in scenarios")
    for col in ("name", "profile", "duration s", "attacks", "paper's result"):
        table.add_column(col)
    for s in BUILTIN_SCENARIOS.values():
        attacks = "; ".join(
            f"{a.channel}/{a.kind} on {','.join(map(str, a.vehicles))} from {a.start_s:g} s"
            for a in s.attacks
        ) or "none"
        table.add_row(s.name, s.profile, f"{s.duration_s:g}", attacks, s.paper_claim)
    SafeConsole().print(table)


#: A scenario's settings and the recording's -> this command's flags (library errors name settings).
SIMULATE_FLAGS = {"duration_s": "--duration", "rate_hz": "--rate", "seed": "--seed",
                  "duration_s x rate_hz": "--duration x --rate", **RECORD_FLAGS}


@app.command("simulate")
@handle_errors
@flag_errors(SIMULATE_FLAGS)
def simulate_command(
    scenario: Annotated[str, typer.Argument(help="Built-in scenario name or a scenario .toml file.")],
    out: Annotated[Path, typer.Option("--out", help="Trace file to write (.parquet).")],
    profile: Annotated[
        Path | None,
        typer.Option("--profile", help="Leader drive: a trace (its vehicle 0), e.g. an ingested UDDS or NGSIM leader."),
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the uncertainty.")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Simulated time in s.")] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="Sample rate in Hz (default 10).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON summary on stdout.", metavar="")] = False,
    record: Annotated[
        Path | None,
        typer.Option("--record", help="Also write what a platoon recorder would log, no truth: LOG.mcap (MCAP, "
                     "JSON), LOG.bag (ROS 1) or a LOG.ros2 / LOG_ros2 folder (ROS 2, sqlite3); "
                     "see docs/v2x-log-convention.md."),
    ] = None,
    impairments: Annotated[str | None, typer.Option("--impairments", help="Impairment grade of the recording: clean, low, mid, high (replaces the scenario's [impairments]; docs/trace-format.md).")] = None,
    impair: Annotated[str | None, typer.Option("--impair", help=IMPAIR_HELP)] = None,
) -> None:
    """Simulate a scenario and write a trace with ground truth."""
    sc = get_scenario(scenario)
    if impairments is not None or impair is not None:
        sc = sc.with_options(impairments=one_impairment(sc.impairments, impairments, impair, "--impairments", "--impair"))
    provenance = []
    if profile is not None:
        leader_trace = read_trace(profile)
        leader = profile_from_trace(leader_trace)
        provenance.append(input_record(profile, "forensic.profile", {"vehicle": 0}))
        if duration is None:
            duration = leader.duration_s
    else:
        leader = None
    sc = sc.with_options(duration_s=duration, seed=seed, rate_hz=rate)
    if leader is None:
        leader = builtin_profile(sc.profile, sc.duration_s)
    scenario_file = Path(scenario) if scenario.endswith(".toml") else None
    guard = output_guard([profile, scenario_file])
    guard.check("--out", out)
    if record is not None:  # refuse before writing anything
        record_format_for(record)
        guard.check("--record", record, folder=record.is_dir())
        if os.path.lexists(record):
            raise ConfigError(f"--record {record}: exists already; a recording is never overwritten")
    trace = simulate(sc, leader, provenance=provenance)
    for w in trace.meta["warnings"]:
        console_err.print(f"warning: {TraceWarning.from_json(w).line()}", markup=False, highlight=False)
    write_trace(trace, out)
    if record is not None:
        record_trace(trace, record)
    summary = {
        "out": str(out),
        "scenario": sc.name,
        "rows": trace.frame.height,
        "n_vehicles": sc.n_vehicles,
        "duration_s": sc.duration_s,
        "rate_hz": sc.rate_hz,
        "seed": sc.seed,
        "attacks": [a.to_json() for a in sc.attacks],
    }
    if not sc.impairments.is_clean:
        summary["impairments"] = sc.impairments.to_json()
    if as_json:
        write_stdout(dumps_deterministic(summary))
    console_err.print(
        f"wrote {out}: {sc.name}, {sc.n_vehicles} vehicles, {sc.duration_s:g} s at "
        f"{sc.rate_hz:g} Hz, {len(sc.attacks)} attack(s), seed {sc.seed}"
    )
