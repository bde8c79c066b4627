"""``forensic replay``: run the observer bank over a trace and write findings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from forensic.app.flags import REPLAY_FLAGS
from forensic.app.options import DEFAULT_GAP_S
from forensic.cli.app import (
    app,
    console_err,
    flag_errors,
    handle_errors,
    output_guard,
    skip_teardown,
    write_stdout,
)
from forensic.cli.replay_options import (
    FalseAlarmsOpt,
    GainsOpt,
    GapOpt,
    IsolatorStartOpt,
    JdsOpt,
    JisOpt,
    ModelOpt,
    ModeOpt,
    ThresholdPolicyOpt,
    ThresholdsOpt,
    V2vLossOpt,
    VariantOpt,
    replay_options,
)
from forensic.observer import DEFAULT_VARIANT
from forensic.provenance import dumps_deterministic
from reports.terminal import SafeConsole


@app.command("replay")
@handle_errors
@flag_errors(REPLAY_FLAGS)
def replay_command(
    trace_path: Annotated[Path, typer.Argument(metavar="TRACE", help="A trace file (.parquet).")],
    out: Annotated[Path, typer.Option("--out", help="Findings file to write (FINDINGS.json); the residual series goes beside it.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the findings JSON on stdout.", metavar="")] = False,
    variant: VariantOpt = DEFAULT_VARIANT,
    gains: GainsOpt = None,
    thresholds: ThresholdsOpt = None,
    j_ds: JdsOpt = None,
    j_is: JisOpt = None,
    mode: ModeOpt = None,
    gap_s: GapOpt = DEFAULT_GAP_S,
    isolator_start: IsolatorStartOpt = None,
    v2v_loss: V2vLossOpt = None,
    threshold_policy: ThresholdPolicyOpt = "auto",
    false_alarms_per_hour: FalseAlarmsOpt = 0.3,
    model: ModelOpt = None,
) -> None:
    """Run the V2X detectors and V2I isolators over a trace; write findings and residuals."""
    from forensic.app.pipeline import replay_trace
    from forensic.findings import residuals_path_for

    options = replay_options(variant, gains, thresholds, j_ds, j_is, mode, gap_s, isolator_start, v2v_loss,
                             threshold_policy, false_alarms_per_hour, model)
    output_guard([trace_path, gains, thresholds, model]).check_all(
        [("--out", out), ("--out (residual series)", residuals_path_for(out))])
    from forensic.cli.progress import progress

    with progress(f"replaying {trace_path.name}", quiet=as_json):
        replayed = replay_trace(trace_path, options, out)
    doc = replayed.findings
    if as_json:
        write_stdout(dumps_deterministic(doc))
    else:
        print_verdicts(doc, SafeConsole())
    s = doc["summary"]
    console_err.print(
        f"wrote {out}: {len(s['v2x_detected'])} vehicle(s) detected, {len(s['v2i_isolated'])} isolated "
        f"(variant {replayed.config.variant}; verdict {replayed.verdict})", markup=False
    )
    skip_teardown()  # the findings and residual file are closed; the replay's threads are joined


def print_verdicts(doc: dict, console: Console) -> None:
    """A summary table of the findings' verdicts."""
    table = Table(title=f"findings ({doc['config']['variant']})")
    for col in ("vehicle", "id", "verdict", "V2X detected s", "V2I isolated s", "peak r_c", "peak |psi|"):
        table.add_column(col)
    for v in doc["vehicles"]:
        if not v["monitored"]:
            continue
        fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        table.add_row(str(v["index"]), v["id"], v["verdict"], fmt(v["v2x_detected_s"]),
                      fmt(v["v2i_isolated_s"]), fmt(v.get("peak_r_c")), fmt(v.get("peak_psi")))
    console.print(table)
