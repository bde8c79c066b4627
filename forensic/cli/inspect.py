"""``forensic inspect``: what a trace holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from forensic.cli.app import app, handle_errors, write_stdout
from forensic.provenance import dumps_deterministic
from forensic.trace import read_trace, summarize
from forensic.trace_values import Warning as TraceWarning
from reports.terminal import SafeConsole


@app.command("inspect")
@handle_errors
def inspect_command(
    trace_path: Annotated[Path, typer.Argument(metavar="TRACE", help="A trace file (.parquet).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.", metavar="")] = False,
) -> None:
    """Show vehicles, duration, sample rate, provenance and warnings of a trace."""
    summary = summarize(read_trace(trace_path))
    if as_json:
        write_stdout(dumps_deterministic(summary))
        return
    out = SafeConsole()
    rate = summary["sample_rate_hz"]
    out.print(
        f"{summary['path']}: {summary['format']} v{summary['version']}, {summary['rows']} rows, "
        f"{summary['n_vehicles']} vehicles, {summary['duration_s']:.2f} s"
        + (f", {rate:.3g} Hz" if rate else "")
    )
    table = Table(title="vehicles")
    for col in ("index", "id", "samples", "start s", "end s", "max speed m/s", "min gap m", "V2V msgs"):
        table.add_column(col)
    for v in summary["vehicles"]:
        gap = "-" if v["gap_min_m"] is None else f"{v['gap_min_m']:.2f}"
        table.add_row(str(v["index"]), v["id"], str(v["samples"]), f"{v['start_s']:.2f}",
                      f"{v['end_s']:.2f}", f"{v['speed_max_mps']:.2f}", gap, str(v["v2v_messages"]))
    out.print(table)
    out.print("provenance:")
    for p in summary["provenance"]:
        out.print(f"  {p.get('producer')} {p.get('producer_version')}: {p.get('path') or '(generated)'}"
                  + (f" sha256 {p['sha256']}" if p.get("sha256") else ""), markup=False)
    warnings = summary["warnings"]
    out.print(f"warnings: {len(warnings)}")
    for w in warnings[:20]:
        out.print(f"  {TraceWarning.from_json(w).line()}", markup=False)
    if summary["truth_attack_onsets"]:
        out.print("ground truth (simulated):")
        for a in summary["truth_attack_onsets"]:
            out.print(f"  vehicle {a['vehicle']}: {a['channel']} attack from {a['from_s']:.2f} s")
