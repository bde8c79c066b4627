"""Findings: verdicts, events and residual series from a replay (docs/findings-format.md)."""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from forensic import __version__
from forensic.bank_types import NOISE_AWARE_VARIANTS
from forensic.model_judgement import judge, no_test
from forensic.prefetch import prefetched
from forensic.provenance import dumps_deterministic, sha256_file
from forensic.replay import ReplayResult, excursions
from forensic.residual_file import (  # noqa: F401 - re-exported: the residual file's writer
    NON_NULL_COLUMNS,
    RESIDUALS_KEY,
    ROW_GROUP_ROWS,
    SORTED_BY,
    _residual_pieces,
    _series,
    residual_frame,
    residual_tables,
    write_residual_pieces,
    write_residuals,
)
from forensic.trace import SPEED_COMMAND_TIME_S, Trace, payload_of, summarize
from forensic.trace_values import Warning as TraceWarning
from forensic.trace_values import ns_to_s
from forensic.verdict import NO_MODE_CODE, NO_V2V_CODE, decide

FINDINGS_FORMAT = "forensic.findings/1"
RESIDUALS_FORMAT = "forensic.residuals/1"


#: Tolerance of "at or after the flag time" (times in findings are rounded to 1 us), s.
FLAG_TIME_TOL_S = 1e-9


def thresholds_of(doc: dict[str, Any]) -> tuple[float, float]:
    """``(J_DS, J_IS)`` a findings or incidents document was replayed with (its
    ``config.thresholds``); the paper's values for a document that does not say."""
    from forensic import paper

    thr = (doc.get("config") or {}).get("thresholds") or {}
    j_ds, j_is = thr.get("J_DS"), thr.get("J_IS")
    return (float(j_ds) if isinstance(j_ds, int | float) else paper.J_DS,
            float(j_is) if isinstance(j_is, int | float) else paper.J_IS)


def flagged_since(t_s: float, since_s: float | None) -> bool:
    """Whether a vehicle flagged at ``since_s`` (None: never) is flagged at ``t_s`` (a flag,
    once raised, stays raised: the bank latches detections and isolations)."""
    return since_s is not None and t_s >= since_s - FLAG_TIME_TOL_S


def residuals_path_for(findings_path: str | os.PathLike[str]) -> Path:
    """``X.json`` -> ``X.residuals.parquet`` beside it."""
    p = Path(findings_path)
    return p.with_name(p.stem + ".residuals.parquet")


def _round(x: float | None, digits: int = 6) -> float | None:
    if x is None or not np.isfinite(x):
        return None
    return float(round(float(x), digits))


def truth_onsets(trace: Trace) -> list[dict[str, Any]] | None:
    """True attack onsets per vehicle and channel of a simulated trace (None without truth)."""
    if not trace.has_truth():
        return None
    out = []
    t0 = trace.t0_ns
    for col, channel in (("truth_v2v", "v2v"), ("truth_v2i", "v2i")):
        hit = trace.frame.filter(pl.col(col)).group_by("vehicle").agg(pl.col("t_ns").min()).sort("vehicle")
        for r in hit.iter_rows(named=True):
            out.append({"vehicle": int(r["vehicle"]), "channel": channel,
                        "from_s": _round(ns_to_s(r["t_ns"] - t0))})
    return sorted(out, key=lambda d: (d["vehicle"], d["channel"]))


@dataclass(frozen=True)
class TraceFacts:
    """What the findings read from the replayed trace besides the replay itself: from a
    :class:`~forensic.trace.Trace` (:meth:`of`), or gathered vehicle by vehicle by a streamed
    replay (:mod:`forensic.replay_stream`).

    Attributes:
        path: where the trace was read from.
        meta: its metadata document.
        sample_rate_hz: :func:`forensic.trace.summarize`'s ``sample_rate_hz``.
        model_warnings: :func:`_model_warnings`.
        truth: :func:`truth_onsets`.
    """

    path: Path | None
    meta: dict[str, Any]
    sample_rate_hz: float | None
    model_warnings: list[dict[str, Any]]
    truth: list[dict[str, Any]] | None

    @classmethod
    def of(cls, trace: Trace) -> TraceFacts:
        return cls(trace.path, trace.meta, summarize(trace)["sample_rate_hz"], _model_warnings(trace),
                   truth_onsets(trace))


def build_findings(result: ReplayResult, trace: Trace | TraceFacts, trace_path: str | os.PathLike[str] | None,
                   residuals_file: Path | None = None, trace_sha256: str | None = None) -> dict[str, Any]:
    """The findings document of one replay (B = 1).

    Args:
        result: the replay.
        trace: the replayed trace, or what the findings read of it (:class:`TraceFacts`).
        trace_path: where the trace was read from (hashed into ``inputs``).
        residuals_file: the residual series written beside the findings, if any.
        trace_sha256: the sha256 of ``trace_path`` when already computed (else it is).
    """
    facts = trace if isinstance(trace, TraceFacts) else TraceFacts.of(trace)
    out = result.outputs
    cfg = result.config
    t_s = result.inputs.t_s
    r_c_all, psi_all = _series(result)
    n = r_c_all.shape[2]
    vehicles: list[dict[str, Any]] = [{
        "index": 0, "id": result.vehicle_ids[0], "monitored": False, "verdict": "nominal",
        "v2x_detected_s": None, "v2i_isolated_s": None, "events": [],
    }]
    detected, isolated = [], []
    valid_all = result.inputs.valid
    end_s = float(t_s[-1])
    for j in range(n):
        i = j + 1
        k_det = int(out.detected_k[0, j])
        k_iso = int(out.isolated_k[0, j])
        det_s = _round(t_s[k_det]) if k_det >= 0 else None
        iso_s = _round(t_s[k_iso]) if k_iso >= 0 else None
        verdict = "v2i" if iso_s is not None else ("v2v" if det_s is not None else "nominal")
        events: list[dict[str, Any]] = []
        for ex in excursions(t_s, r_c_all[0, :, j], cfg.j_ds):
            events.append({"type": "v2x_excursion", "residual": "r_c", "threshold": cfg.j_ds, **_rounded(ex)})
        for ex in excursions(t_s, np.abs(psi_all[0, :, j]), cfg.j_is):
            events.append({"type": "v2i_excursion", "residual": "psi", "threshold": cfg.j_is, **_rounded(ex)})
        events.extend(_gap_events(t_s, out.valid[0, :, j], out.gap_starts[0, :, j]))
        own = valid_all[0, :, i]
        left = False
        if own.any() and not own[-1]:
            last = int(np.nonzero(own)[0][-1])
            if end_s - t_s[last] > cfg.gap_s:
                left = True
                events.append({"type": "left_platoon", "start_s": _round(t_s[last]), "end_s": None,
                               "column": "t_ns"})
        events.extend(_not_evaluated_events(t_s, out.valid[0, :, j], own, valid_all[0, :, i - 1],
                                            np.isfinite(result.inputs.gap_m[0, :, i]), left, i))
        events.sort(key=lambda e: (e["start_s"] if e["start_s"] is not None else -1.0, e["type"]))
        r_c = r_c_all[0, :, j]
        psi = psi_all[0, :, j]
        # The noise-aware variant tests the control discrepancy (its r_c is a statistic, 0 until
        # the first test); the observers test r_c.
        tested = out.deviation_mps2[0, :, j] if cfg.variant in NOISE_AWARE_VARIANTS and \
            out.deviation_mps2 is not None else r_c
        untested = no_test(tested, det_s is not None)
        vehicles.append({
            "index": i, "id": result.vehicle_ids[i], "monitored": True, "verdict": verdict,
            "v2x_detected_s": det_s, "v2i_isolated_s": iso_s,
            "peak_r_c": _round(np.nanmax(r_c)) if np.isfinite(r_c).any() else None,
            "peak_psi": _round(np.nanmax(np.abs(psi))) if np.isfinite(psi).any() else None,
            "evaluated_fraction": _round(float(out.valid[0, :, j].mean()), 4),
            "events": events,
            **({"noise": out.noise[0]["vehicles"][j]} if out.noise else {}),
            **({"not_evaluated": untested} if untested else {}),
        })
        if det_s is not None:
            detected.append(i)
        if iso_s is not None:
            isolated.append(i)
    firsts = [v["v2x_detected_s"] for v in vehicles if v["v2x_detected_s"] is not None]
    model_warnings = facts.model_warnings
    verdict = decide(detected, sum(1 for v in vehicles if v.get("evaluated_fraction")),
                     not any(w["code"] == NO_V2V_CODE for w in model_warnings))
    inputs = []
    if trace_path is not None:
        p = Path(trace_path)
        inputs.append({"path": str(p), "sha256": trace_sha256 or sha256_file(p), "size_bytes": p.stat().st_size,
                       "role": "trace"})
    doc: dict[str, Any] = {
        "format": FINDINGS_FORMAT,
        "tool_version": __version__,
        "generated_at": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "inputs": inputs,
        "trace": {
            "t0_ns": int(result.t_ns[0]),
            "duration_s": _round(end_s),
            "sample_rate_hz": _round(facts.sample_rate_hz) if facts.sample_rate_hz else None,
            "n_vehicles": len(result.vehicle_ids),
            "vehicle_ids": result.vehicle_ids,
            "warnings": len(facts.meta.get("warnings") or []),
            "ingest_warnings": list(facts.meta.get("warnings") or []),
            "source_provenance": facts.meta.get("provenance", []),
            "attacks_recorded": facts.meta.get("attacks"),
        },
        "config": {**cfg.to_json(), **({"thresholds_source": result.thresholds_source}
                                         if result.thresholds_source else {})},
        "residuals": None,
        "summary": {
            "attacked": verdict.attacked,
            "verdict": str(verdict),
            "v2x_detected": detected,
            "v2i_isolated": isolated,
            "v2v_only": [i for i in detected if i not in isolated],
            "first_detection_s": min(firsts) if firsts else None,
        },
        "vehicles": vehicles,
        "truth": facts.truth,
        "warnings": model_warnings + _noise_warnings(facts, out.noise) + _calibration_warnings(facts, result),
    }
    if out.noise:
        doc["noise"] = {"leader": out.noise[0]["leader"], "sample_period_s": out.noise[0]["sample_period_s"],
                        "limits_detection": [v["index"] for v in out.noise[0]["vehicles"]
                                             if smallest_detectable_mps2(v) > NOISE_LIMIT_MPS2],
                        **{k: out.noise[0][k] for k in ("disturbance_mps2", "disturbance_source", "noise_scale",
                                                        "sequential", "link", "segments", "segment_reported")
                           if k in out.noise[0]}}
    if residuals_file is not None:
        doc["residuals"] = {"path": residuals_file.name, "sha256": sha256_file(residuals_file)}
    return judge(doc, None)


def payload_column(meta: dict[str, Any], columns: Iterable[str]) -> str:
    """The column holding the V2V payload the findings' warnings speak of."""
    payload = payload_of(meta)
    return payload["column"] if payload["column"] in columns else "v2v_u_rx_mps2"


def _model_warnings(trace: Trace) -> list[dict[str, Any]]:
    """What limits the reading of the verdicts, from what the trace did not record."""
    frame = trace.frame
    column = payload_column(trace.meta, frame.columns)
    followers = frame.select("vehicle", column).filter(pl.col("vehicle") > 0)  # only what is read
    return model_warnings(trace.path, trace.meta, column,
                          bool(followers.height) and followers[column].null_count() == followers.height,
                          frame["mode_ref"].null_count() == frame.height)


def model_warnings(path: Path | None, meta: dict[str, Any], column: str, no_v2v: bool,
                   no_mode: bool) -> list[dict[str, Any]]:
    """:func:`_model_warnings` from what was counted: ``no_v2v``, the followers' ``column``
    is all null (and they have rows); ``no_mode``, ``mode_ref`` is all null."""
    src = str(path or "trace")
    out = []
    payload = payload_of(meta)
    if payload["kind"] != "control":
        how = (f"(CMDSPEED - SPEED) / {SPEED_COMMAND_TIME_S:g} s from {column} and v2v_speed_rx_mps"
               if payload["kind"] == "speed_command" else column)
        out.append(TraceWarning(
            "v2v_payload", src, f"metadata v2v_payload ({payload['kind']})",
            f"the V2V messages carry {payload['kind']}, not the predecessor's control u_(i-1): the observer "
            f"bank and the isolator used {how} as the feed-forward input; verdicts hold as far as the "
            "followers' controllers use that value").to_json())
    if no_v2v:
        out.append(TraceWarning(
            NO_V2V_CODE, src, f"column {column}",
            "no V2V message recorded: the platoon may not run CACC (human drivers or ACC); a flag then "
            "measures a departure from the paper's CACC model, not necessarily an attack").to_json())
    if no_mode:
        out.append(TraceWarning(
            NO_MODE_CODE, src, "column mode_ref",
            "no infrastructure mode recorded: the bank ran in the default mode given to the replay").to_json())
    return out


#: A vehicle whose log's noise hides control discrepancies of this size (m/s^2, the smallest
#: FDI bias the noise-aware detector is specified to catch) gets a warning.
NOISE_LIMIT_MPS2 = 0.2


def smallest_detectable_mps2(vehicle_noise: dict[str, Any]) -> float:
    """The smallest control discrepancy the noise-aware detector can flag on a vehicle, m/s^2:
    the lowest threshold over its filters and modes."""
    return min(m["threshold_mps2"] for f in vehicle_noise["filters"] for m in f["modes"].values())


def _noise_warnings(trace: TraceFacts, noise: list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    """A warning per vehicle whose log is too noisy for the detector's specified sensitivity."""
    if not noise:
        return []
    out = []
    content = (noise[0].get("link") or {}).get("content")
    for j, v in enumerate(noise[0]["vehicles"]):
        limit = smallest_detectable_mps2(v)
        if limit > NOISE_LIMIT_MPS2:
            link = ""
            if content and j < len(content["threshold_mps2"]) and content["threshold_mps2"][j] is not None:
                link = (f"; V2V messages that differ from the sender's own log by more than "
                        f"{content['threshold_mps2'][j]:.2f} m/s^2 are still seen")
            out.append(TraceWarning(
                "noise_limits_detection", str(trace.path or "trace"), f"vehicle {v['index']}",
                f"the log's noise limits what can be detected on vehicle {v['index']}: "
                f"control discrepancies under {limit:.2f} m/s^2 are not distinguishable "
                f"from noise (estimated noise: gap {v['sigma_gap_m']:.3g} m, speed "
                f"{v['sigma_speed_mps']:.3g} m/s, acceleration {v['sigma_accel_mps2']:.3g} m/s^2){link}").to_json())
    return out


def _calibration_warnings(trace: TraceFacts, result: ReplayResult) -> list[dict[str, Any]]:
    """Where the thresholds were derived for the log's noise: what that costs in sensitivity."""
    src = result.thresholds_source or {}
    if src.get("applied") != "calibrated":
        return []
    cal = src["calibration"]
    est = cal["impairments"]["estimated"]
    observer = not (result.config.to_json().get("residual_units"))
    size = (f"headway deviations under about {cal['J_DS'] ** 0.5:.2f} m (J_DS = {cal['J_DS']:.3g} m^2)" if observer
            else f"control discrepancies under {cal['J_DS']:.3g} times each vehicle's noise threshold")
    return [TraceWarning(
        "noise_limits_detection", str(trace.path or "trace"), "thresholds",
        f"the log's noise limits what can be detected: thresholds derived for this log "
        f"(estimated noise gap {est['noise_gap_m']:.3g} m, speed {est['noise_speed_mps']:.3g} m/s, "
        f"acceleration {est['noise_accel_mps2']:.3g} m/s^2) hold false alarms at "
        f"{cal['false_alarms_per_vehicle_hour']:g} per vehicle-hour; {size} are not told apart from noise").to_json()]


def _rounded(ex: dict[str, Any]) -> dict[str, Any]:
    return {k: _round(v) if isinstance(v, float) else v for k, v in ex.items()}


def _gap_events(t_s: np.ndarray, valid: np.ndarray, restarts: np.ndarray) -> list[dict[str, Any]]:
    """Data gaps: runs of invalid samples between valid ones, and long steps (restarts)."""
    events = []
    for k in np.nonzero(restarts)[0]:
        prev_valid = np.nonzero(valid[:k])[0]
        start = t_s[prev_valid[-1]] if prev_valid.size else t_s[0]
        events.append({"type": "data_gap", "start_s": _round(start), "end_s": _round(t_s[k]),
                       "column": "t_ns"})
    return events


def _not_evaluated_events(t_s: np.ndarray, valid: np.ndarray, own: np.ndarray, pred: np.ndarray,
                          has_gap: np.ndarray, left: bool, index: int) -> list[dict[str, Any]]:
    """Stretches where a follower's residuals could not be evaluated and no data-gap event
    says so already: at the start of the trace, or to its end (unless the vehicle left).

    Each says why: no samples of the vehicle, none of its predecessor, or no headway.
    """
    events: list[dict[str, Any]] = []
    bad = ~valid
    if not bad.any():
        return events
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    for s, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
        at_start, at_end = s == 0, e == t_s.size
        if not (at_start or at_end) or (at_end and left and not at_start):
            continue  # a data_gap (middle) or left_platoon (end) event covers it
        k = int(s)
        if not own[k:e].any():
            reason, column = "no samples of this vehicle", "t_ns"
        elif not pred[k:e].any():
            reason, column = f"no samples of its predecessor (vehicle {index - 1})", "t_ns"
        elif not has_gap[k:e].any():
            reason, column = "no headway measurement", "gap_m"
        elif own[k:e].all() and pred[k:e].all() and has_gap[k:e].all():
            reason, column = "the residual filter is settling after the start (noise-aware detector)", "t_ns"
        else:
            reason, column = "own, predecessor or headway data missing", "t_ns"
        events.append({"type": "not_evaluated", "start_s": _round(t_s[k]),
                       "end_s": None if at_end else _round(t_s[e]), "reason": reason, "column": column})
    return events


def write_findings(result: ReplayResult, trace: Trace | TraceFacts, trace_path: str | os.PathLike[str] | None,
                   out_path: str | os.PathLike[str],
                   extra_inputs: list[tuple[str, str | os.PathLike[str] | None]] | None = None,
                   trace_sha256: str | None = None,
                   model_info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``FINDINGS.json`` and the residual series beside it; return the findings.

    The residual series' metadata records ``inputs`` (the trace's path as given, sha256 and
    size), so the series can be tied to its trace without the findings.

    Args:
        extra_inputs: ``(role, path)`` of other files the replay read (gains, thresholds,
            model); each is hashed into ``inputs``. None paths are skipped.
        trace_sha256: the sha256 of ``trace_path`` when already computed (the trace is
            then hashed not at all here, else once).
        model_info: where the platoon model comes from (``source``: ``file``, ``trace`` or
            ``default``; a file's path and sha256): the findings' ``model``.
    """
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    res_path = residuals_path_for(out)
    inputs = []
    if trace_path is not None:
        tp = Path(trace_path)
        trace_sha256 = trace_sha256 or sha256_file(tp)
        inputs.append({"path": str(tp), "role": "trace", "sha256": trace_sha256, "size_bytes": tp.stat().st_size})
    meta = {"format": RESIDUALS_FORMAT, "thresholds": {"J_DS": result.config.j_ds, "J_IS": result.config.j_is},
            "variant": result.config.variant, "tool_version": __version__, "inputs": inputs,
            "sorted_by": list(SORTED_BY), "vehicle_ids": [str(v) for v in result.vehicle_ids]}
    # The residual file is written (pyarrow, outside the interpreter lock) while the findings
    # are built from the same arrays, each row group's arrays made on a third thread while
    # the one before is encoded; its hash is taken once it is complete.
    with ThreadPoolExecutor(max_workers=1) as writer:
        written = writer.submit(write_residual_pieces, prefetched(residual_tables(result)), res_path, meta)
        doc = build_findings(result, trace, trace_path, None, trace_sha256=trace_sha256)
        written.result()
    doc["residuals"] = {"path": res_path.name, "sha256": sha256_file(res_path)}
    for role, path in extra_inputs or []:
        if path is not None:
            p = Path(path)
            doc["inputs"].append({"path": str(p), "sha256": sha256_file(p), "size_bytes": p.stat().st_size,
                                  "role": role})
    if model_info is not None:
        doc["model"] = model_info
        judge(doc, model_info)
    out.write_text(dumps_deterministic(doc), encoding="utf-8")
    return doc
