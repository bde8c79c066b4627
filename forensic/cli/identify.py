"""``forensic identify``: each follower's control law from its logs, as a platoon model file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forensic.app.guard import write_text_atomic
from forensic.cli.app import app, console_err, handle_errors, output_guard, write_stdout
from forensic.errors import ConfigError
from forensic.model_judgement import DEFAULT_MAX_FIT_ERROR_RATIO, DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2
from forensic.provenance import dumps_deterministic


def parse_window(text: str | None) -> tuple[float, float] | None:
    """``T0:T1`` (s from each log's first sample) -> ``(t0, t1)``.

    Raises:
        typer.BadParameter: not two numbers with t0 < t1.
    """
    if text is None:
        return None
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        t0, t1 = float(parts[0]), float(parts[1])
    except ValueError:
        raise typer.BadParameter(f"{text!r}: expected T0:T1 in seconds, e.g. 0:300", param_hint="--window") from None
    if not (t0 < t1) or t0 != t0 or t1 != t1:
        raise typer.BadParameter(f"{text!r}: T0 must be below T1", param_hint="--window")
    return t0, t1


def parse_vehicles(text: str | None, ids: list[str]) -> list[int] | None:
    """Comma-separated follower indices (1-based) or vehicle ids -> follower indices.

    Raises:
        typer.BadParameter: an unknown vehicle or the leader.
    """
    if text is None:
        return None
    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        if item in ids:
            index = ids.index(item)
        elif item.isdigit():
            index = int(item)
        else:
            raise typer.BadParameter(f"{item!r}: not a follower index nor a vehicle id ({', '.join(ids)})",
                                     param_hint="--vehicles")
        if not 1 <= index < len(ids):
            raise typer.BadParameter(f"{item!r}: followers are 1..{len(ids) - 1} (0 is the leader)",
                                     param_hint="--vehicles")
        out.append(index)
    return out


@app.command("identify")
@handle_errors
def identify_command(
    traces: Annotated[list[Path], typer.Argument(metavar="TRACE...", help="Trace files (.parquet) of one platoon (the same vehicles in the same order).")],
    out: Annotated[Path, typer.Option("--out", help="Model file to write (MODEL.json: a platoon model, readable by --model, with an identification section).")],
    vehicles: Annotated[str | None, typer.Option("--vehicles", help="Followers to identify: indices (1 = first follower) or vehicle ids, comma-separated; default all.")] = None,
    window: Annotated[str | None, typer.Option("--window", help="Fit only on T0:T1 (s from each log's first sample): a window known to be nominal.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the model file's JSON on stdout.", metavar="")] = False,
    max_fit_error_ratio: Annotated[float, typer.Option(
        "--max-fit-error-ratio", help="Replays with this model do not judge a follower whose fit error in acceleration "
        "exceeds this ratio times the smallest deviation to detect (0.2 m/s^2, or the log's noise-derived one): its "
        "verdict is 'not evaluated' (written to the model file's judgement).")] = DEFAULT_MAX_FIT_ERROR_RATIO,
    model_uncertainty: Annotated[bool, typer.Option(
        "--model-uncertainty/--no-model-uncertainty", help="State each law's equation error on the fit data beyond the "
        "log's noise as its model uncertainty (followers.N.model_error): the control-residual detector then judges the "
        "follower at that lower, stated sensitivity instead of flagging the law's own error.")] = True,
    max_smallest_detectable: Annotated[float, typer.Option(
        "--max-smallest-detectable", help="Replays with this model do not judge a follower whose smallest detectable "
        "deviation, with its model uncertainty, exceeds this (m/s^2; written to the model file's judgement).",
        metavar="MPS2")] = DEFAULT_MAX_SMALLEST_DETECTABLE_MPS2,
) -> None:
    """Identify each follower's control law (structure, gains, time headway, engine lag,
    standstill distance, V2V feed-forward) with intervals and fit quality."""
    from forensic.identification_run import LogSignals, identification_grid, identify
    from forensic.replay import model_of, trace_to_inputs
    from forensic.trace import read_trace

    window_s = parse_window(window)
    for value, flag in ((max_fit_error_ratio, "--max-fit-error-ratio"), (max_smallest_detectable, "--max-smallest-detectable")):
        if not 0 < value < float("inf"):
            raise typer.BadParameter(f"expected a finite number > 0, got {value}", param_hint=flag)
    output_guard(list(traces)).check("--out", out)
    logs, base, ids = [], None, None
    for path in traces:
        trace = read_trace(path)
        model = model_of(trace)
        base = model if base is None else base
        ids = ids or list(trace.meta.get("platoon", {}).get("vehicle_ids") or [str(i) for i in range(trace.n_vehicles)])
        try:
            inputs = trace_to_inputs(trace, 1.0, default_mode=None if trace.frame["mode_ref"].null_count()
                                     < trace.frame.height else min(model.modes), grid=identification_grid(trace))[1]
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
        logs.append(LogSignals(str(path), inputs))
    assert base is not None and ids is not None
    followers = parse_vehicles(vehicles, ids)
    from forensic.cli.progress import progress

    with progress(f"identifying {len(followers) if followers else len(ids) - 1} followers", quiet=as_json):
        model, section = identify(logs, base, followers, window_s)
        if model_uncertainty:
            from forensic.model_uncertainty import measure, with_model_error

            measured = measure(logs, model, followers, window_s,
                               rejected={int(i): r["segments_rejected"] for i, r in section["followers"].items()})
            model = with_model_error(model, measured)
            for i, m in measured.items():
                if str(i) in section["followers"]:
                    section["followers"][str(i)]["fit"]["equation_error"] = m
    section["vehicle_ids"] = ids
    judgement: dict[str, float] = {"max_fit_error_ratio": max_fit_error_ratio}
    if model_uncertainty:
        judgement["max_smallest_detectable_mps2"] = max_smallest_detectable
    doc = {**model.to_json(), "identification": section, "judgement": judgement}
    text = dumps_deterministic(doc)
    write_text_atomic(out, text)
    if as_json:
        write_stdout(text)
        return
    for i, rep in section["followers"].items():
        p = rep["shared"]
        modes = "; ".join(
            f"mode {m}: " + ", ".join(f"{k} {v['estimate']:.3g} [{v['ci95'][0]:.3g}, {v['ci95'][1]:.3g}]"
                                      for k, v in params.items() if v["estimate"] is not None)
            for m, params in rep["modes"].items())
        console_err.print(
            f"follower {i} ({ids[int(i)]}): {rep['structure']}; standstill {p['standstill_m']['estimate']:.3g} m, "
            f"engine lag {p['engine_time_constant_s']['estimate']:.3g} s; {modes}; "
            f"{rep['fit']['windows']} windows, {len(rep['segments_rejected'])} blocks rejected; "
            f"fit error {rep['fit']['residual_std']['accel_mps2']:.3g} m/s^2 in acceleration"
            + (f"; at a bound of the search (not identified): {', '.join(rep['at_bound'])}" if rep["at_bound"] else "")
            + ("" if rep["v2v_term"] else "; no V2V term: not a CACC law")
            + (f"; model uncertainty {rep['fit']['equation_error']['std_mps2']:.3g} m/s^2 (equation error beyond the "
               "noise, taken into the control-residual thresholds)" if "equation_error" in rep["fit"] else ""),
            markup=False)
    console_err.print(f"wrote {out}", markup=False)
