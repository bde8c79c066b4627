"""``forensic calibrate``: thresholds J_DS, J_IS from seeded nominal Monte Carlo runs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from forensic.app.guard import write_text_atomic
from forensic.calibration import UNITS, CalibrationSetup, calibrate
from forensic.cli.app import app, console_err, flag_errors, handle_errors, output_guard, write_stdout
from forensic.cli.replay_options import replay_options
from forensic.errors import ConfigError
from forensic.impairments import CLEAN, IMPAIR_HELP, one_impairment
from forensic.model import PlatoonModel
from forensic.observer import DEFAULT_VARIANT, VARIANTS
from forensic.provenance import dumps_deterministic
from reports.terminal import SafeConsole


def parse_list(text: str, option: str) -> tuple[str, ...]:
    """``a,b`` -> ``("a", "b")``.

    Raises:
        ConfigError: an empty list.
    """
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    if not items:
        raise ConfigError(f"{option}: expected a comma-separated list, got {text!r}")
    return items


#: Worker processes by default: the machine's cores, at most 2 (results do not depend on it).
DEFAULT_WORKERS = min(2, os.cpu_count() or 1)
#: The calibration setup's settings -> this command's flags (library errors name settings).
CALIBRATE_FLAGS = {"runs": "--runs", "profiles": "--profiles", "duration_s": "--duration", "rate_hz": "--rate",
                   "noise_std": "--noise-std", "pfa": "--pfa", "unit": "--unit", "is_null": "--is-null"}


@app.command("calibrate")
@handle_errors
@flag_errors(CALIBRATE_FLAGS)
def calibrate_command(
    runs: Annotated[int, typer.Option("--runs", help="Nominal Monte Carlo runs.")] = 400,
    profiles: Annotated[str, typer.Option("--profiles", help="Leader drives, used in turn: highway, urban, or TRACE.parquet[:MODE] (a trace's vehicle 0, e.g. an ingested UDDS, in mode highway or urban).")] = "highway,urban",
    duration: Annotated[float, typer.Option("--duration", help="Run length, s.")] = 60.0,
    rate: Annotated[float, typer.Option("--rate", help="Sample rate, Hz.")] = 100.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the campaign generator.")] = 0,
    noise_std: Annotated[float, typer.Option("--noise-std", help="Uncertainty standard deviation.")] = 0.1,
    pfa: Annotated[float, typer.Option("--pfa", help="Target false-alarm probability per unit.")] = 0.01,
    unit: Annotated[str, typer.Option("--unit", help=f"Unit of a false alarm: {', '.join(UNITS)}.")] = "run",
    is_null: Annotated[str, typer.Option("--is-null", help="Runs J_IS is calibrated on: v2v (nominal and V2V-only attacked runs) or nominal.")] = "v2v",
    variant: Annotated[str, typer.Option("--variant", help=f"Scheme variant: {', '.join(VARIANTS)}.")] = DEFAULT_VARIANT,
    gains: Annotated[Path | None, typer.Option("--gains", help="Gains file from `forensic design`.")] = None,
    model: Annotated[Path | None, typer.Option("--model", help="Platoon model file (MODEL.json from `forensic identify`): the nominal runs simulate it and the bank models it. Hashed into the thresholds file.")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Thresholds file to write (THRESHOLDS.json).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the thresholds document on stdout.", metavar="")] = False,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes. Default: 2, or 1 on a one-core machine; results do not depend on it.")] = DEFAULT_WORKERS,
    chunk: Annotated[int, typer.Option("--chunk", help="Runs per chunk of the batched bank.")] = 120,
    impairments: Annotated[str | None, typer.Option("--impairments", help="Impairment grade of the simulated recordings: clean (default), low, mid, high (docs/trace-format.md).")] = None,
    impair: Annotated[str | None, typer.Option("--impair", help=IMPAIR_HELP)] = None,
) -> None:
    """Derive J_DS and J_IS for a target false-alarm probability from nominal runs."""
    profile_list = parse_list(profiles, "--profiles")
    trace_profiles = [Path(p.rsplit(":", 1)[0] if p.rsplit(":", 1)[-1] in ("highway", "urban") else p)
                      for p in profile_list if p.endswith(".parquet") or ".parquet:" in p]
    output_guard([gains, model, *trace_profiles]).check("--out", out)
    setup = CalibrationSetup(runs=runs, profiles=profile_list, duration_s=duration,
                             rate_hz=rate, seed=seed, noise_std=noise_std, pfa=pfa, unit=unit,
                             chunk_runs=chunk, workers=workers, is_null=is_null,
                             impairments=one_impairment(CLEAN, impairments, impair, "--impairments", "--impair"))
    setup.validate()
    platoon = PlatoonModel()
    if model is not None:
        from forensic.model import load_model_file

        platoon = load_model_file(model)[0]
    config = replay_options(variant, gains).bank_config(platoon)
    from forensic.cli.progress import progress

    with progress(f"calibrating on {setup.runs} nominal runs", quiet=as_json):
        doc = calibrate(setup, config, gains_source=str(gains) if gains else None,
                        model_source=str(model) if model else None)
    text = dumps_deterministic(doc)
    if out is not None:
        write_text_atomic(out, text)
        console_err.print(f"wrote {out}", markup=False)
    if as_json:
        write_stdout(text)
    else:
        print_thresholds(doc, SafeConsole())


def print_thresholds(doc: dict, console: Console) -> None:
    """A summary table of a thresholds document."""
    table = Table(title=f"thresholds ({doc['config']['bank']['variant']}, {doc['runs']} runs, "
                        f"pfa {doc['pfa_target']:g} per {doc['unit']})")
    for col in ("threshold", "value", "CI of threshold", "false alarms", "achieved pfa [CI]",
                "paper's value", "its pfa [CI]"):
        table.add_column(col)
    paper = doc["paper_thresholds"]
    for name in ("J_DS", "J_IS"):
        ci = doc["ci"][name]
        lo, hi = ci["threshold_ci"]
        ach = ci["achieved"]
        pp = paper["false_alarms"][name]
        f = lambda x: "-" if x is None else f"{x:.4g}"  # noqa: E731
        table.add_row(name, f"{doc[name]:.4g}", f"[{f(lo)}, {f(hi)}]", f"{ach['alarms']}/{ach['units']}",
                      f"{ach['pfa']:.4f} [{ach['pfa_ci'][0]:.4f}, {ach['pfa_ci'][1]:.4f}]",
                      f"{paper[name]:g}", f"{pp['pfa']:.4f} [{pp['pfa_ci'][0]:.4f}, {pp['pfa_ci'][1]:.4f}]")
    console.print(table)
