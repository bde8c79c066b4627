"""``forensic evaluate``: the seeded Monte Carlo attack campaign (the paper's 720 runs)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from forensic.app.guard import write_text_atomic
from forensic.calibration import load_cusum, load_thresholds
from forensic.cli.app import app, console_err, flag_errors, handle_errors, output_guard, write_stdout
from forensic.cli.calibrate import parse_list
from forensic.cli.replay_options import replay_options
from forensic.errors import UsageError
from forensic.evaluation import DEFAULT_VARIANTS, EvaluationSetup, evaluate, evaluate_grades
from forensic.impairments import IMPAIR_HELP, resolve
from forensic.model import PlatoonModel
from forensic.observer import VARIANTS
from forensic.provenance import dumps_deterministic
from reports.terminal import SafeConsole


def thresholds_by_variant(paths: list[Path]) -> dict[str | None, Path]:
    """Which thresholds file applies to which variant: the variant it was calibrated for
    (``config.bank.variant``), or every variant (key None) when the file does not say.

    Raises:
        ConfigError: an invalid file, or two files for one variant.
    """
    out: dict[str | None, Path] = {}
    for p in paths:
        load_thresholds(p)
        doc = json.loads(p.read_text(encoding="utf-8"))
        variant = ((doc.get("config") or {}).get("bank") or {}).get("variant")
        if variant in out:
            raise UsageError(f"--thresholds {p}: a second thresholds file for variant {variant!r}")
        out[variant] = p
    return out


#: Worker processes by default: the machine's cores, at most 2 (results do not depend on it).
DEFAULT_WORKERS = min(2, os.cpu_count() or 1)
#: The evaluation setup's settings -> this command's flags (library errors name settings).
EVALUATE_FLAGS = {"runs": "--runs", "duration_s": "--duration", "rate_hz": "--rate", "noise_std": "--noise-std",
                  "variants": "--variants", "grades": "--impairments"}


@app.command("evaluate")
@handle_errors
@flag_errors(EVALUATE_FLAGS)
def evaluate_command(
    runs: Annotated[int, typer.Option("--runs", help="Runs of the campaign (1/6 nominal).")] = 720,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the campaign generator.")] = 0,
    duration: Annotated[float, typer.Option("--duration", help="Run length, s.")] = 60.0,
    rate: Annotated[float, typer.Option("--rate", help="Sample rate, Hz.")] = 100.0,
    noise_std: Annotated[float, typer.Option("--noise-std", help="Uncertainty standard deviation.")] = 0.1,
    variants: Annotated[str, typer.Option("--variants", help=f"Bank variants to compare ({', '.join(VARIANTS)}).")] = ",".join(DEFAULT_VARIANTS),
    thresholds: Annotated[list[Path] | None, typer.Option("--thresholds", help="Thresholds file from `forensic calibrate` (repeatable: each applies to the variant it was calibrated for).")] = None,
    gains: Annotated[Path | None, typer.Option("--gains", help="Gains file from `forensic design`.")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Result file to write (RESULT.json).")] = None,
    html: Annotated[Path | None, typer.Option("--html", help="Self-contained HTML page to write.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result JSON on stdout.", metavar="")] = False,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes. Default: 2, or 1 on a one-core machine; results do not depend on it.")] = DEFAULT_WORKERS,
    chunk: Annotated[int, typer.Option("--chunk", help="Runs per chunk of the batched bank.")] = 120,
    impairments: Annotated[str | None, typer.Option("--impairments", help="Impairment grades, comma-separated (clean, low, mid, high): the same campaign under each, metrics per grade (docs/trace-format.md).")] = None,
    impair: Annotated[str | None, typer.Option("--impair", help=IMPAIR_HELP)] = None,
    threshold_policy: Annotated[str, typer.Option(
        "--threshold-policy", help="fixed: each variant's thresholds (or --thresholds); calibrated: thresholds "
        "derived for each impairment grade as `forensic replay` derives them per log (40 nominal drives of other "
        "seeds; --thresholds files are kept).")] = "fixed",
) -> None:
    """Run a seeded attack campaign; compare the bank's variants and a CUSUM baseline."""
    from reports.evaluation import render_html

    guard = output_guard([gains, *(thresholds or [])])
    guard.check_all([("--out", out), ("--html", html)])
    if out is not None and html is not None and os.path.abspath(out) == os.path.abspath(html):
        raise UsageError(f"--out and --html name the same file {out}")
    names = parse_list(variants, "--variants")
    for v in names:
        if v not in VARIANTS:
            raise UsageError(f"--variants: unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    setup = EvaluationSetup(runs=runs, duration_s=duration, rate_hz=rate, seed=seed, noise_std=noise_std,
                            chunk_runs=chunk, workers=workers)
    setup.validate()
    if threshold_policy not in ("fixed", "calibrated"):
        raise typer.BadParameter(f"{threshold_policy!r}: expected fixed or calibrated", param_hint="--threshold-policy")
    grades = resolve(impairments, impair, "--impairments", "--impair") if impairments is not None or impair is not None else None
    if grades is None and threshold_policy == "calibrated":
        grades = resolve("clean", None)
    by_variant = thresholds_by_variant(list(thresholds or []))
    base = replay_options(names[0], gains).bank_config(PlatoonModel())
    overrides = {}
    for v in names:
        path = by_variant.get(v, by_variant.get(None))
        if path is not None:
            overrides[v] = load_thresholds(path)
    cusum = None
    for path in by_variant.values():
        c = load_cusum(path)
        if c is not None and (cusum is None or c.source_variant == "recovered-control"):
            cusum = c
    source = ", ".join(f"{v or 'all variants'}: {p}" for v, p in sorted(by_variant.items(), key=lambda kv: str(kv[0]))) or None
    t0 = time.perf_counter()
    from forensic.cli.progress import progress

    with progress(f"evaluating {setup.runs} runs x {len(grades or [1])} grade(s)", quiet=as_json):
        if grades is None:
            doc = evaluate(setup, base, names, cusum, thresholds_source=source, thresholds=overrides)
        else:
            doc = evaluate_grades(setup, base, grades, names, cusum, thresholds_source=source,
                                  thresholds=overrides, calibrate_per_grade=threshold_policy == "calibrated")
    console_err.print(f"evaluated {setup.runs * len(grades or [1])} runs in {time.perf_counter() - t0:.1f} s "
                      f"({len(names)} variant(s) + cusum, {workers} worker(s))")
    text = dumps_deterministic(doc)
    for path, content in ((out, text), (html, render_html(doc) if html else None)):
        if path is not None and content is not None:
            write_text_atomic(path, content)
            console_err.print(f"wrote {path}", markup=False)
    if as_json:
        write_stdout(text)
    else:
        print_table(doc, SafeConsole())
        if "impairment_grades" in doc:
            print_grades(doc, SafeConsole())


def print_grades(doc: dict, console: Console) -> None:
    """One row per (impairment grade, detector)."""
    table = Table(title="by impairment grade (same runs)")
    for col in ("grade", "detector", "P_D", "P_FA runs", "P_FA vehicles", "false flags", "isolation acc.",
                "delay mean s"):
        table.add_column(col)
    f = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
    for g in doc["impairment_grades"]:
        for name, d in g["detectors"].items():
            iso = d.get("isolation_accuracy_vehicles", {}).get("p")
            table.add_row(g["label"], name, f(d["detection_probability"]["p"]), f(d["false_alarm_probability_runs"]["p"]),
                          f(d["false_alarm_probability_vehicles"]["p"]), f(d["false_flags_unattacked_vehicles"]["p"]),
                          f(iso), f(d["delay"]["mean_s"], 2))
    console.print(table)


def print_table(doc: dict, console: Console) -> None:
    """The evaluation table: one row per detector."""
    table = Table(title=f"evaluation: {doc['runs']['total']} runs ({doc['runs']['attacked']} attacked); "
                        f"paper: P_D {doc['paper']['detection_probability']:.2f}, mean delay <= "
                        f"{doc['paper']['mean_delay_s_at_most']:g} s")
    for col in ("detector", "P_D", "P_FA runs", "P_FA vehicles", "false flags", "isolation acc.",
                "delay mean s", "median s", "p90 s", "AUC"):
        table.add_column(col)
    f = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
    for name, d in doc["detectors"].items():
        iso = d.get("isolation_accuracy_vehicles", {}).get("p")
        table.add_row(name, f(d["detection_probability"]["p"]), f(d["false_alarm_probability_runs"]["p"]),
                      f(d["false_alarm_probability_vehicles"]["p"]), f(d["false_flags_unattacked_vehicles"]["p"]),
                      f(iso), f(d["delay"]["mean_s"], 2), f(d["delay"]["median_s"], 2), f(d["delay"]["p90_s"], 2),
                      f(d["auc"]))
    console.print(table)
