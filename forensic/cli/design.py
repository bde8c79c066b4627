"""``forensic design``: certified detector/isolator gains and the verdict on Theorem 1."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from forensic.cli.app import app, console_err, handle_errors, output_guard, write_stdout
from forensic.design import DesignResult, design_gains
from forensic.design_config import load_design_config
from forensic.gains import write_gains
from forensic.provenance import dumps_deterministic


@app.command("design")
@handle_errors
def design_command(
    config: Annotated[
        Path | None,
        typer.Option("--config", help="Design TOML file (tables model, observer with C, design); default: the paper's."),
    ] = None,
    mu: Annotated[
        float | None,
        typer.Option("--mu", min=0.0, max=1.0, help="Weight between 0 and 1: 1 = all on robustness, 0 = all on sensitivity (default 0.5)."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Gains file to write (forensic.gains/1 JSON).")] = None,
    model: Annotated[Path | None, typer.Option("--model", help="Platoon model file (MODEL.json from `forensic identify`): replaces the config's [model]; one gain per mode for every follower law. Hashed into the gains file.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the gains and the verdict as JSON on stdout.", metavar="")] = False,
) -> None:
    """Design certified observer gains per driving mode and check Theorem 1 as printed."""
    output_guard([config, model]).check("--out", out)
    cfg = load_design_config(config).with_mu(mu)
    model_info = None
    if model is not None:
        from dataclasses import replace

        from forensic.model import load_model_file

        loaded, model_info = load_model_file(model)
        cfg = replace(cfg, model=loaded, n_followers=model_info.get("n_followers"))
    result = design_gains(cfg)
    document = result.gains_document()
    if model_info is not None:
        document["model_source"] = model_info
    if out is not None:
        write_gains(out, document)
    if as_json:
        payload = result.to_json()
        payload["gains"] = document
        payload["out"] = str(out) if out is not None else None
        write_stdout(dumps_deterministic(payload))
        return
    _print_human(result, out)


def _fmt(value: Any, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def _print_human(result: DesignResult, out: Path | None) -> None:
    s = result.config.settings
    console_err.print(
        f"design: mu = {s.mu:g}, decay rate {s.decay_rate_per_s:g} 1/s, band {s.sensitivity_band_rad_s:g} rad/s, "
        f"||L|| <= {s.gain_bound:g}, trace(P) <= {s.trace_bound:g}, solver {s.solver}"
    )
    console_err.print(
        "rho1: w -> r energy gain (bound from the synthesis; exact: analysis of the fixed gain); "
        "rho2: V2V attack -> r energy gain in the band (certified lower bound; exact: generalized KYP)",
        markup=False,
    )
    for k, d in result.modes.items():
        c, a = d.certificate, d.certificate["analysis"]
        console_err.print(
            f"mode {k} {d.name}: {c['solver']} {c['status']} in {result.solve_times_s.get(k, 0.0) * 1e3:.0f} ms; "
            f"max Re eig {_fmt(c['max_real_eig'])}; ||L|| {_fmt(c['lmi_recheck']['L_norm2'])}; "
            f"rho1 {_fmt(c['rho1'])} (exact {_fmt(a.get('robustness', {}).get('rho1'))}); "
            f"rho2 {_fmt(c['rho2'])} (exact {_fmt(a.get('sensitivity_gkyp', {}).get('rho2'))}); "
            f"LMI re-check {'passed' if c['lmi_recheck']['passed'] else 'FAILED'}",
            markup=False,
        )
        pg = c["paper_gains"]
        if pg.get("applicable"):
            console_err.print(
                f"  paper's gain: max Re eig {_fmt(pg['max_real_eig'])} ({'stable' if pg['stable'] else 'UNSTABLE'}); "
                f"decay rate {s.decay_rate_per_s:g} {'met' if pg.get('decay', {}).get('feasible') else 'not met'}; "
                f"rho1 {_fmt(pg.get('robustness', {}).get('rho1'))}; "
                f"rho2 {_fmt(pg.get('sensitivity_gkyp', {}).get('rho2'))}",
                markup=False,
            )
        else:
            console_err.print(f"  paper's gain: not applicable ({pg.get('reason')})", markup=False)
    lit = result.literal_theorem1
    console_err.print(f"Theorem 1 as printed: {'feasible' if lit['feasible'] else 'INFEASIBLE'}")
    for k, m in lit["modes"].items():
        dss = m["dss"]
        console_err.print(
            f"  mode {k}: Lambda_2 < 0 -> {dss['strict_status']}; best margin {_fmt(dss['best_margin'], 3)} "
            f"({dss['best_margin_status']}); v^T Lambda_2 v on null(N) = {dss.get('best_vT_lambda2_v')}; "
            f"G_2 - B_2 >= 0 -> {m['sensitivity']['status']}",
            markup=False,
        )
    for reason in lit["reasons"]:
        console_err.print(f"  - {reason}", markup=False)
    if out is not None:
        console_err.print(f"wrote {out}", markup=False)
