"""Thresholds from data: Monte Carlo nominal runs -> J_DS, J_IS (paper Section "V2X attack
decision", PAPER_NOTES item 7), with confidence intervals, and the thresholds file.

Method (docs/design-and-calibration.md, "Calibration and evaluation"):

1. Seeded nominal runs (no attack, the uncertainty of the scenarios), alternating the leader
   profiles, each a window of the built-in drive at a random offset, a third of them with
   an infrastructure mode switch, all on the grid of the evaluation (duration, rate).
2. Per run and follower, the maximum over the run of ``r_c`` and of ``|psi|``. The isolator
   only runs after a V2X flag, so in a nominal run ``psi`` is what it *would* show if
   activated: the bank is run with ``J_DS`` at the smallest positive float, which activates
   every isolator at the first sample with ``r_c > 0`` (the second sample for the variants
   whose ``r_c = r^2``), i.e. from the start of the run.
3. The unit of a false alarm is the *run* by default: a nominal run of this duration raises
   a flag on some vehicle. Runs are independent, so the Clopper-Pearson interval on the
   achieved false-alarm probability is exact. ``unit="vehicle"`` uses every (run, follower)
   maximum, the paper's per-residual ``P(r_c,i > J_DS)``; followers of one platoon are
   correlated, so that interval is optimistic.
4. ``J`` is the order statistic ``m_(N - a)`` of the N maxima with ``a = floor(pfa N)``: at
   most ``a`` of them exceed it. Its distribution-free confidence interval is the pair of
   order statistics that brackets the ``(1 - pfa)`` quantile with the stated confidence
   (binomial ranks).
5. ``J_IS`` separates V2I attacks from everything else, so its null hypothesis is "no V2I
   attack", which includes V2V attacks. An isolator starts from the detector's state at the
   V2X flag (eq. chihat2), so it inherits the detector error ``|r| > sqrt(J_DS)`` of that
   moment; isolators started at the first sample of nominal runs never see that. By
   default (``is_null="v2v"``) ``J_IS`` is therefore calibrated on nominal runs *and* as
   many V2V-only attacked runs (the evaluation's V2V attack recipe), the bank run with the
   calibrated ``J_DS``: per run the maximum of ``|psi|`` over its activated isolators.
   ``is_null="nominal"`` is the paper's recipe (nominal runs only).
"""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from forensic import __version__, paper
from forensic.baselines import CusumConfig, cusum_statistic
from forensic.batch import BatchSimulation, map_chunks
from forensic.calibration_file import THRESHOLDS_FORMAT, load_cusum, load_thresholds
from forensic.calibration_runs import (
    IS_NULLS,
    SOURCE_DRIVE_S,
    UNITS,
    CalibrationSetup,
    base_scenario,
    nominal_runs,
    profile_spec,
    profile_window,
    random_v2v_attack,
    random_vehicles,
    random_window,
    setup_json,
    v2v_runs,
)
from forensic.calibration_stats import clopper_pearson, exceedance, quantile_ci, threshold_for, unit_maxima
from forensic.observer import BankConfig, BankOutputs
from forensic.profiles import BUILTIN_PROFILES
from forensic.provenance import sha256_file

__all__ = [
    "IS_NULLS", "SOURCE_DRIVE_S", "THRESHOLDS_FORMAT", "UNITS", "CalibrationSetup", "base_scenario", "calibrate",
    "clopper_pearson", "exceedance", "load_cusum", "load_thresholds", "nominal_maxima", "nominal_runs",
    "profile_spec", "profile_window", "quantile_ci", "random_v2v_attack", "random_vehicles", "random_window",
    "setup_json", "threshold_for", "thresholds_document", "unit_maxima", "v2v_psi_maxima", "v2v_runs",
]


def _activated_psi(sim: BatchSimulation, outputs: dict[str, BankOutputs]) -> dict[str, np.ndarray]:
    """Per run and follower: max ``|psi|`` over the activated samples (0: never activated)."""
    out = next(iter(outputs.values()))
    return {"psi": np.nan_to_num(np.abs(out.psi_m), nan=0.0).max(axis=1), "activation_k": out.detected_k}


def _nominal_maxima(sim: BatchSimulation, outputs: dict[str, BankOutputs], cusum_drift_m: float,
                    cusum_source: str) -> dict[str, np.ndarray]:
    """Per run and follower maxima of one chunk: each (C, n)."""
    out = next(iter(outputs.values()))
    g = cusum_statistic(outputs[cusum_source].r_m, sim.inputs.t_s, cusum_drift_m)
    with np.errstate(all="ignore"):
        return {
            "r_c": np.nanmax(np.nan_to_num(out.r_c, nan=0.0), axis=1),
            "psi": np.nanmax(np.nan_to_num(np.abs(out.psi_m), nan=0.0), axis=1),
            "cusum": np.nanmax(np.nan_to_num(g, nan=0.0), axis=1),
            "activation_k": out.detected_k,
        }



# ----------------------------------------------------------------------------- calibrate


def calibrate(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig | None = None,
              gains_source: str | None = None, model_source: str | None = None) -> dict[str, Any]:
    """Run the nominal Monte Carlo and derive the thresholds.

    Args:
        setup: runs, grid, target.
        config: the bank configuration (variant, C, gains, model); its thresholds are ignored.
        cusum: CUSUM baseline parameters (its ``h`` is calibrated too); default
            :class:`CusumConfig`.
        gains_source: where the gains came from (recorded in the document).
        model_source: the platoon model file the runs simulate (``config.model``), hashed
            into the document's inputs.

    Returns:
        The thresholds document (``forensic.thresholds/1``), deterministic for a setup.

    Raises:
        ConfigError, ModelError: an invalid setup or configuration.
    """
    setup.validate()
    cusum = cusum or CusumConfig.for_variant(config.variant)
    maxima = nominal_maxima(setup, config, cusum)
    if setup.is_null == "v2v":
        j_ds = max(threshold_for(unit_maxima(maxima["r_c"], setup.unit), setup.pfa), float(np.nextafter(0.0, 1.0)))
        maxima["psi_v2v"] = v2v_psi_maxima(setup, config, j_ds)
    doc = thresholds_document(setup, config, cusum, maxima, gains_source)
    if model_source is not None and Path(model_source).is_file():
        path = Path(model_source)
        doc["inputs"].append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                              "role": "model"})
    return doc


def v2v_psi_maxima(setup: CalibrationSetup, config: BankConfig, J_DS: float) -> np.ndarray:
    """Max ``|psi|`` of the activated isolators of V2V-only attacked runs (:func:`v2v_runs`).

    The campaign generator is seeded with ``seed + 1`` (the nominal runs use ``seed``).

    Args:
        setup: runs, grid.
        config: the bank configuration.
        J_DS: the detection threshold that activates the isolators, m^2.

    Returns:
        (runs, n) maxima in m (0 where an isolator never started).
    """
    scenarios, profiles = v2v_runs(setup, np.random.default_rng(setup.seed + 1))
    scenarios = [replace(sc, model=config.model) for sc in scenarios]  # the platoon the bank models
    cfg = replace(config, J_DS=J_DS, J_IS=float(np.finfo(float).max))
    parts = map_chunks(scenarios, profiles, {config.variant: cfg}, _activated_psi, setup.chunk_runs, setup.workers)
    return np.concatenate([p["psi"] for p in parts])


def nominal_maxima(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig | None = None
                   ) -> dict[str, np.ndarray]:
    """Simulate the nominal runs of a setup and keep the per-run, per-follower maxima.

    Args:
        setup: runs, grid (validated here).
        config: the bank configuration; its thresholds are ignored.
        cusum: the CUSUM baseline whose statistic is also maximised.

    Returns:
        ``{"r_c": m^2, "psi": m, "cusum": m s}`` maxima, each (runs, n), and
        ``"activation_k"`` (runs, n), the sample where each isolator started (-1: never).

    Raises:
        ConfigError, ModelError: an invalid setup or configuration.
    """
    setup.validate()
    cusum = cusum or CusumConfig.for_variant(config.variant)
    cusum.validate()
    rng = np.random.default_rng(setup.seed)
    scenarios, profiles = nominal_runs(setup, rng)
    scenarios = [replace(sc, model=config.model) for sc in scenarios]  # the platoon the bank models
    # J_DS at the smallest positive float: every isolator starts at the first r_c > 0.
    cfg_open = replace(config, J_DS=float(np.nextafter(0.0, 1.0)), J_IS=float(np.finfo(float).max))
    configs = {config.variant: cfg_open}
    if cusum.source_variant != config.variant:
        configs[cusum.source_variant] = replace(cfg_open, variant=cusum.source_variant)
    reducer = functools.partial(_nominal_maxima, cusum_drift_m=cusum.drift_m, cusum_source=cusum.source_variant)
    parts = map_chunks(scenarios, profiles, configs, reducer, setup.chunk_runs, setup.workers)
    return {key: np.concatenate([p[key] for p in parts]) for key in ("r_c", "psi", "cusum", "activation_k")}


def thresholds_document(setup: CalibrationSetup, config: BankConfig, cusum: CusumConfig,
                        maxima: dict[str, np.ndarray], gains_source: str | None) -> dict[str, Any]:
    """The thresholds document from per-run, per-follower maxima (each (runs, n))."""
    q = 1.0 - setup.pfa
    result: dict[str, Any] = {}
    units = {key: unit_maxima(maxima[key], setup.unit) for key in ("r_c", "psi", "cusum")}
    if "psi_v2v" in maxima:
        # No V2I attack: nominal runs (isolators from the start) and V2V-only attacked runs.
        units["psi_null"] = np.concatenate([units["psi"], unit_maxima(maxima["psi_v2v"], setup.unit)])
    else:
        units["psi_null"] = units["psi"]
    for name, key in (("J_DS", "r_c"), ("J_IS", "psi_null"), ("cusum_h_m_s", "cusum")):
        u = units[key]
        # A residual that never leaves 0 in nominal runs (a CUSUM whose drift is above every
        # nominal |r|) gives 0: keep the smallest positive threshold, "any excursion flags".
        j = max(threshold_for(u, setup.pfa), float(np.nextafter(0.0, 1.0)))
        lo, hi = quantile_ci(u, q, setup.confidence)
        result[name] = {
            "value": j,
            "threshold_ci": [lo, hi],
            "achieved": exceedance(u, j, setup.confidence),
            "maxima_quantiles": {f"{p:g}": float(np.quantile(u, p)) for p in (0.5, 0.9, 0.99, 1.0)},
        }
    paper_rows = {
        "J_DS": exceedance(unit_maxima(maxima["r_c"], setup.unit), paper.J_DS, setup.confidence),
        "J_IS": exceedance(units["psi_null"], paper.J_IS, setup.confidence),
        "cusum_default_h_m_s": exceedance(unit_maxima(maxima["cusum"], setup.unit), CusumConfig().h_m_s,
                                          setup.confidence),
    }
    act = maxima["activation_k"]
    started = act[act >= 0]
    inputs = []
    for entry in setup.profiles:
        name = profile_spec(entry)[0]
        if name not in BUILTIN_PROFILES:
            path = Path(name)
            inputs.append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                           "role": "leader profile"})
    if gains_source is not None and Path(gains_source).is_file():
        path = Path(gains_source)
        inputs.append({"path": str(path), "sha256": sha256_file(path), "size_bytes": path.stat().st_size,
                       "role": "gains"})
    return {
        "format": THRESHOLDS_FORMAT,
        "tool_version": __version__,
        "inputs": inputs,
        "J_DS": result["J_DS"]["value"],
        "J_IS": result["J_IS"]["value"],
        "pfa_target": setup.pfa,
        "unit": setup.unit,
        "runs": setup.runs,
        "ci": {
            "confidence": setup.confidence,
            "method": {"pfa": "Clopper-Pearson (exact binomial)",
                       "threshold": "order statistics bracketing the (1 - pfa) quantile (binomial ranks)"},
            "J_DS": {k: v for k, v in result["J_DS"].items() if k != "value"},
            "J_IS": {**{k: v for k, v in result["J_IS"].items() if k != "value"},
                     "null": "nominal runs and V2V-only attacked runs" if setup.is_null == "v2v"
                     else "nominal runs"},
        },
        "baselines": {"cusum": {**replace(cusum, h_m_s=result["cusum_h_m_s"]["value"]).to_json(),
                                "ci": {k: v for k, v in result["cusum_h_m_s"].items() if k != "value"}}},
        "paper_thresholds": {"J_DS": paper.J_DS, "J_IS": paper.J_IS, "false_alarms": paper_rows},
        "isolator_activation": {
            "rule": "J_DS = smallest positive float: isolator i starts at the first sample with r_c,i > 0",
            "activated_fraction": float(started.size / act.size) if act.size else 0.0,
            "median_activation_s": float(np.median(started) / setup.rate_hz) if started.size else None,
        },
        "config": {"setup": setup.to_json(), "bank": _bank_json(config), "gains_source": gains_source},
    }


def _bank_json(config: BankConfig) -> dict[str, Any]:
    d = config.to_json()
    d.pop("thresholds", None)
    return d
