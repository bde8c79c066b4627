"""``forensic replay``: run the observer bank over a trace and write findings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from forensic.cli.app import app, console_err, handle_errors, refuse_overwriting_inputs, write_stdout
from forensic.errors import ConfigError
from forensic.observer import DEFAULT_VARIANT, VARIANTS, BankConfig
from forensic.provenance import dumps_deterministic
from forensic.replay import model_of, replay
from forensic.trace import read_trace


def bank_config(trace_model, variant: str, gains: Path | None, thresholds: Path | None,
                j_ds: float | None, j_is: float | None, gap_s: float,
                isolator_start: str | None = None, v2v_loss: str | None = None) -> BankConfig:
    """Build the bank configuration from CLI options.

    Raises:
        ConfigError: unknown variant or an invalid gains/thresholds file.
    """
    if variant not in VARIANTS:
        raise ConfigError(f"--variant {variant!r}: known variants: {', '.join(VARIANTS)}")
    kwargs: dict = {"variant": variant, "model": trace_model, "gap_s": gap_s,
                    "isolator_start": isolator_start, "v2v_loss": v2v_loss}
    if gains is not None:
        from forensic.gains import load_gains

        loaded = load_gains(gains, trace_model)
        kwargs["C"] = loaded.C
        kwargs["detector_gains"] = {m: lm[0] for m, lm in loaded.gains.items()}
        kwargs["isolator_gains"] = {m: lm[1] for m, lm in loaded.gains.items()}
    if thresholds is not None:
        from forensic.calibration import load_thresholds

        j = load_thresholds(thresholds)
        kwargs["J_DS"], kwargs["J_IS"] = j["J_DS"], j["J_IS"]
    if j_ds is not None:
        kwargs["J_DS"] = j_ds
    if j_is is not None:
        kwargs["J_IS"] = j_is
    return BankConfig(**kwargs)


@app.command("replay")
@handle_errors
def replay_command(
    trace_path: Annotated[Path, typer.Argument(metavar="TRACE", help="A trace file (.parquet).")],
    out: Annotated[Path, typer.Option("--out", help="Findings file to write (FINDINGS.json); the residual series goes beside it.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the findings JSON on stdout.")] = False,
    variant: Annotated[str, typer.Option("--variant", help=f"Scheme variant: {', '.join(VARIANTS)}.")] = DEFAULT_VARIANT,
    gains: Annotated[Path | None, typer.Option("--gains", help="Gains file from `forensic design`.")] = None,
    thresholds: Annotated[Path | None, typer.Option("--thresholds", help="Thresholds file from `forensic calibrate`.")] = None,
    j_ds: Annotated[float | None, typer.Option("--j-ds", help="V2X detection threshold on r_c, m^2 (default 0.25).")] = None,
    j_is: Annotated[float | None, typer.Option("--j-is", help="V2I isolation threshold on |psi|, m (default 0.75).")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="Mode (name or index) where the trace has no mode_ref.")] = None,
    gap_s: Annotated[float, typer.Option("--gap", help="Longest step between samples that is not a data gap, s.")] = 1.0,
    isolator_start: Annotated[
        str | None,
        typer.Option("--isolator-start", help="Isolator state at the V2X flag: detector (as printed) or measured "
                     "(default: detector for the paper variants, measured otherwise)."),
    ] = None,
    v2v_loss: Annotated[
        str | None,
        typer.Option("--v2v-loss", help="What a vehicle does while V2V messages are lost: hold (the last one), "
                     "drop (the feed-forward) or either (default: hold for the paper variants, either otherwise)."),
    ] = None,
) -> None:
    """Run the V2X detectors and V2I isolators over a trace; write findings and residuals."""
    from forensic.findings import residuals_path_for, write_findings

    refuse_overwriting_inputs([trace_path, gains, thresholds],
                              [("--out", out), ("--out (residual series)", residuals_path_for(out))])
    trace = read_trace(trace_path)
    model = model_of(trace)
    config = bank_config(model, variant, gains, thresholds, j_ds, j_is, gap_s, isolator_start, v2v_loss)
    default_mode = model.mode_by_name(mode).index if mode is not None else None
    result = replay(trace, config, default_mode)
    doc = write_findings(result, trace, trace_path, out,
                         extra_inputs=[("gains", gains), ("thresholds", thresholds)])
    if as_json:
        write_stdout(dumps_deterministic(doc))
    else:
        print_verdicts(doc, Console())
    s = doc["summary"]
    console_err.print(
        f"wrote {out}: {len(s['v2x_detected'])} vehicle(s) detected, {len(s['v2i_isolated'])} isolated "
        f"(variant {config.variant})"
    )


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
