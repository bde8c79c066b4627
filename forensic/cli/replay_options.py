"""The replay options, declared once: ``forensic replay`` and ``forensic audit`` take the same."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from forensic.app.options import DEFAULT_GAP_S, ReplayOptions
from forensic.errors import ConfigError
from forensic.kinds import IsolatorStart, LossPolicy
from forensic.observer import DEFAULT_VARIANT, VARIANTS


def _positive(value: float | None) -> float | None:
    """An option value that must be a finite number > 0 (a usage error, exit 2, otherwise)."""
    if value is not None and not (value > 0 and value < float("inf")):
        raise typer.BadParameter(f"expected a finite number > 0, got {value}")
    return value


ModelOpt = Annotated[Path | None, typer.Option(
    "--model", help="Platoon model file (MODEL.json from `forensic identify`, or any platoon model JSON); "
    "default: the trace's recorded model, else the paper's (said so in the headline). Hashed into the findings.")]
VariantOpt = Annotated[str, typer.Option("--variant", help=f"Scheme variant: {', '.join(VARIANTS)}.")]
GainsOpt = Annotated[Path | None, typer.Option("--gains", help="Gains file from `forensic design`.")]
ThresholdsOpt = Annotated[Path | None, typer.Option("--thresholds", help="Thresholds file from `forensic calibrate`.")]
JdsOpt = Annotated[float | None, typer.Option("--j-ds", callback=_positive, help="V2X detection threshold on r_c, m^2 (default 0.25).")]
JisOpt = Annotated[float | None, typer.Option("--j-is", callback=_positive, help="V2I isolation threshold on |psi|, m (default 0.75).")]
ModeOpt = Annotated[str | None, typer.Option("--mode", help="Mode (name or index) where the trace has no mode_ref.")]
GapOpt = Annotated[float, typer.Option("--gap", callback=_positive, help="Longest step between samples that is not a data gap, s.")]
IsolatorStartOpt = Annotated[str | None, typer.Option(
    "--isolator-start", help=f"Isolator state at the V2X flag: {' or '.join(IsolatorStart)} (detector: as printed; "
    "default: detector for the paper variants, measured otherwise).")]
V2vLossOpt = Annotated[str | None, typer.Option(
    "--v2v-loss", help=f"What a vehicle does while V2V messages are lost: {', '.join(LossPolicy)} (hold the last "
    "one, drop the feed-forward, or either; default: hold for the paper variants, either otherwise).")]

ThresholdPolicyOpt = Annotated[str, typer.Option(
    "--threshold-policy", help="auto: thresholds derived for a noisy log from its own estimated noise "
    "(nominal drives of its platoon simulated with it), the variant's on a clean one; calibrated: always "
    "derived; fixed: never. Thresholds given with --j-ds, --j-is or --thresholds are always kept.")]
FalseAlarmsOpt = Annotated[float, typer.Option(
    "--false-alarms-per-hour", help="Target of the derived thresholds: false alarms per vehicle-hour.")]

#: Option names, in the order the commands declare them (the audit test walks these).
REPLAY_OPTION_NAMES = ("--variant", "--gains", "--thresholds", "--j-ds", "--j-is", "--mode", "--gap",
                       "--isolator-start", "--v2v-loss", "--threshold-policy", "--false-alarms-per-hour")


def replay_options(variant: str = DEFAULT_VARIANT, gains: Path | None = None, thresholds: Path | None = None,
                   j_ds: float | None = None, j_is: float | None = None, mode: str | None = None,
                   gap_s: float = DEFAULT_GAP_S, isolator_start: str | None = None,
                   v2v_loss: str | None = None, threshold_policy: str = "auto",
                   false_alarms_per_hour: float = 0.3, model: Path | None = None) -> ReplayOptions:
    """Typed options from the command line; an unknown value is a usage error (exit 2).

    Raises:
        typer.BadParameter: an unknown variant, isolator start or loss policy, or a bad gap.
    """
    try:
        return ReplayOptions.parse(variant, gains, thresholds, j_ds, j_is, mode, gap_s, isolator_start, v2v_loss,
                                   threshold_policy, false_alarms_per_hour, model)
    except ConfigError as err:
        text = str(err)
        hint = ("--variant" if text.startswith("variant") else "--isolator-start" if text.startswith("isolator")
                else "--v2v-loss" if text.startswith("V2V") else "--threshold-policy" if text.startswith("threshold")
                else "--false-alarms-per-hour" if text.startswith("false alarms") else "--gap")
        raise typer.BadParameter(text, param_hint=hint) from None
