"""Per-vehicle incident timelines (``forensic.incidents/1``, docs/reports.md).

Built from what the replay wrote (findings and residual series) and from the trace's
recorded columns (corroborating evidence, :mod:`forensic.evidence`). Nothing here reruns the
observer bank: detections and isolations are the findings' excursions, annotated with the
residual values at those times.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from forensic import __version__
from forensic.events import fmt_s, fmt_v, make_event, residual_units, round_s, sort_key, source
from forensic.evidence import EvidenceOptions, forward_fill, log_evidence
from forensic.findings import thresholds_of
from forensic.integrity import trace_integrity, verdict_phrase
from forensic.provenance import dumps_deterministic
from forensic.trace_values import NS_PER_S, s_to_ns, warning_records
from forensic.verdict import Verdict, findings_verdict
from reports.sent_received import sent_received
from reports.sources import Bundle

INCIDENTS_FORMAT = "forensic.incidents/1"

#: A V2X excursion "began" after the last sample at or below this fraction of J_DS.
ONSET_FRACTION = 0.1


def utc_now() -> str:
    """The current UTC time as ``YYYY-MM-DDTHH:MM:SSZ`` (the one ``generated_at``)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def mode_names(findings: dict[str, Any]) -> dict[int, str]:
    """Mode index -> name from the findings' model (empty if not recorded)."""
    model = (findings.get("config") or {}).get("model") or {}
    return {int(m["index"]): str(m["name"]) for m in model.get("modes") or [] if "index" in m and "name" in m}


class _Series:
    """One follower's residual series as arrays."""

    def __init__(self, rows: pl.DataFrame):
        self.t_ns = rows["t_ns"].to_numpy()
        self.t_s = rows["t_s"].to_numpy()
        self.r_c = rows["r_c"].fill_null(np.nan).to_numpy()
        self.psi = np.abs(rows["psi_m"].fill_null(np.nan).to_numpy())
        self.row = rows["row"].to_numpy()

    def at(self, t_s: float) -> int | None:
        k = int(np.searchsorted(self.t_s, t_s - 1e-6))
        return k if k < self.t_s.size and abs(self.t_s[k] - t_s) < 1e-5 else None


def _series_by_vehicle(residuals: pl.DataFrame | None) -> dict[int, _Series]:
    if residuals is None:
        return {}
    frame = residuals.with_row_index("row")
    return {int(part["vehicle"][0]): _Series(part) for part in frame.partition_by("vehicle", maintain_order=True)}


def _t_ns(t0: int, t_s: float | None, series: _Series | None, k: int | None) -> int:
    if series is not None and k is not None:
        return int(series.t_ns[k])
    return t0 + s_to_ns(t_s or 0.0)


def _end_ns(t0: int, end_s: float | None) -> int | None:
    return None if end_s is None else t0 + s_to_ns(end_s)


def _residual_events(bundle: Bundle, vrec: dict[str, Any], series: _Series | None) -> list[dict[str, Any]]:
    """Detection, isolation and data events of one vehicle, from its findings events."""
    t0 = int(bundle.findings["trace"]["t0_ns"])
    res_src = bundle.source("residuals")
    res_file = res_src.path if res_src else None
    fnd_file = str(bundle.findings_path)
    i = int(vrec["index"])
    out = []
    seen = {"v2x_excursion": 0, "v2i_excursion": 0}
    for ev in vrec.get("events") or []:
        typ = ev.get("type")
        start, end = ev.get("start_s"), ev.get("end_s")
        if typ in seen:
            first = seen[typ] == 0
            seen[typ] += 1
            k = series.at(start) if series is not None and start is not None else None
            if ev.get("threshold") is None:
                j_ds, j_is = thresholds_of(bundle.findings)
                ev = dict(ev, threshold=j_ds if typ == "v2x_excursion" else j_is)
            out.append(_excursion_event(t0, i, typ, first, ev, series, k, res_file,
                                        residual_units(bundle.findings)))
        elif typ in ("data_gap", "left_platoon"):
            col = ev.get("column") or "t_ns"
            if typ == "data_gap":
                msg = (f"data gap from {fmt_s(start)} to {fmt_s(end)}: no samples for "
                       f"{(end or 0) - (start or 0):.2f} s; the observer restarts after it (not an attack)")
            else:
                msg = f"samples end at {fmt_s(start)}, before the end of the log (left the platoon or stopped recording)"
            out.append(make_event(typ, t0 + s_to_ns(start or 0.0), t0, i, msg,
                                  source("findings", fnd_file, [col]),
                                  {"start_s": start, "end_s": end}, _end_ns(t0, end)))
    return out


def _excursion_event(t0: int, i: int, typ: str, first: bool, ev: dict[str, Any], series: _Series | None,
                     k: int | None, res_file: str | None,
                     units: tuple[str, str] = (" m^2", " m")) -> dict[str, Any]:
    start, end = ev.get("start_s"), ev.get("end_s")
    thr = float(ev["threshold"])
    v2x = typ == "v2x_excursion"
    evidence: dict[str, Any] = {"residual": "r_c" if v2x else "|psi|", "threshold": thr,
                                "peak": ev.get("peak"), "peak_s": ev.get("peak_s"), "end_s": end,
                                "ongoing": end is None}
    value = None
    row = None
    extra = ""
    if series is not None and k is not None:
        row = int(series.row[k])
        vals = series.r_c if v2x else series.psi
        value = round_s(float(vals[k]))
        if v2x:
            below = ~(np.nan_to_num(vals[:k], nan=-np.inf) > ONSET_FRACTION * thr)
            idx = np.nonzero(below)[0]
            k0 = int(idx[-1]) + 1 if idx.size else 0
            began = round_s(float(series.t_s[k0]))
            evidence["excursion_began_s"] = began
            evidence["since_excursion_began_s"] = round_s(float(series.t_s[k]) - float(series.t_s[k0]))
            extra = (f"; the excursion began at {fmt_s(began)} ({evidence['since_excursion_began_s']:.2f} s "
                     f"earlier, r_c over {ONSET_FRACTION:g} J_DS)")
        else:
            inactive = np.nonzero(np.isnan(vals[:k]))[0]
            k0 = int(inactive[-1]) + 1 if inactive.size else 0
            active = round_s(float(series.t_s[k0]))
            evidence["isolator_active_s"] = active
            evidence["since_isolator_active_s"] = round_s(float(series.t_s[k]) - float(series.t_s[k0]))
            extra = f", {evidence['since_isolator_active_s']:.2f} s after the isolator started at {fmt_s(active)}"
    evidence["value"] = value
    name, sym, unit = ("r_c", "J_DS", units[0]) if v2x else ("|psi|", "J_IS", units[1])
    head = ("V2X attack detected" if v2x else "V2I attack isolated") if first else \
        ("V2X residual over J_DS again" if v2x else "V2I residual over J_IS again")
    shown = f"{name} = {fmt_v(value)}{unit} > " if value is not None else f"{name} > "
    tail = f"back under at {fmt_s(end)}" if end is not None else "still over at the end of the log"
    msg = (f"{head}: {shown}{sym} = {fmt_v(thr)}{extra}; peak {fmt_v(ev.get('peak'))} at "
           f"{fmt_s(ev.get('peak_s'))}, {tail}")
    kind = ("v2x_detection" if first else "v2x_excursion") if v2x else ("v2i_isolation" if first else "v2i_excursion")
    cols = ["r_c", "v2x_flag"] if v2x else ["psi_m", "v2i_flag"]
    return make_event(kind, _t_ns(t0, start, series, k), t0, i, msg, source("residuals", res_file, cols, row),
                      evidence, _end_ns(t0, end))


def _platoon_modes(bundle: Bundle, names: dict[int, str]) -> tuple[int | None, list[dict[str, Any]]]:
    """Initial mode and platoon-wide ``mode_change`` events (the grid the replayer ran on)."""
    t0 = int(bundle.findings["trace"]["t0_ns"])
    if bundle.trace is not None:
        frame = bundle.trace.frame.filter(pl.col("mode_ref").is_not_null())
        role, file = "trace", str(bundle.trace.path) if bundle.trace.path else None
    elif bundle.residuals is not None:
        frame = bundle.residuals.filter(pl.col("vehicle") == pl.col("vehicle").min())
        res_src = bundle.source("residuals")
        role, file = "residuals", (res_src.path if res_src is not None else None)
    else:
        return None, []
    grid = frame.group_by("t_ns").agg(pl.col("mode_ref").first()).sort("t_ns")
    if grid.height == 0:
        return None, []
    t = grid["t_ns"].to_numpy()
    m = forward_fill(grid["mode_ref"].cast(pl.Float64).to_numpy())
    out = []
    for j in (np.nonzero(m[1:] != m[:-1])[0] + 1).tolist():
        a, b = int(m[j - 1]), int(m[j])
        fa, fb = (f"{x} ({names[x]})" if x in names else str(x) for x in (a, b))
        out.append(make_event("mode_change", int(t[j]), t0, None,
                              f"infrastructure mode changed from {fa} to {fb} (platoon-wide)",
                              source(role, file, ["mode_ref"]), {"from_mode": a, "to_mode": b}))
    return int(m[0]), out


def build_incidents(bundle: Bundle, options: EvidenceOptions | None = None,
                    generated_at: str | None = None) -> dict[str, Any]:
    """The incidents document of one replay.

    Args:
        bundle: findings, residual series and trace (:func:`reports.sources.load_bundle`).
        options: thresholds of the log-evidence rules.
        generated_at: the one wall-clock field (default: now).
    """
    options = options or EvidenceOptions()
    fnd = bundle.findings
    names = mode_names(fnd)
    series = _series_by_vehicle(bundle.residuals)
    notes: list[str] = []
    log_events: dict[int, list[dict[str, Any]]] = {}
    if bundle.trace is not None:
        log_events, notes = log_evidence(bundle.trace, str(bundle.trace.path) if bundle.trace.path else None,
                                         names, options)
        for i, evs in sent_received(bundle.trace).items():
            log_events.setdefault(i, []).extend(evs)
    else:
        notes.append("no trace: corroborating evidence from the log columns not available")
    vehicles = []
    counts: dict[str, int] = {}
    for vrec in sorted(fnd["vehicles"], key=lambda v: int(v["index"])):
        i = int(vrec["index"])
        events = _residual_events(bundle, vrec, series.get(i)) + log_events.get(i, [])
        events.sort(key=sort_key)
        for ev in events:
            counts[ev["kind"]] = counts.get(ev["kind"], 0) + 1
        verdict = vrec.get("verdict", "nominal")
        vehicles.append({
            "index": i, "id": str(vrec.get("id")), "monitored": bool(vrec.get("monitored")),
            "verdict": verdict, "channel": verdict if verdict in ("v2v", "v2i") else None,
            **({"not_evaluated": vrec["not_evaluated"]} if isinstance(vrec.get("not_evaluated"), dict) else {}),
            **({"sensitivity": vrec["sensitivity"]} if isinstance(vrec.get("sensitivity"), dict) else {}),
            "detected_s": vrec.get("v2x_detected_s"), "isolated_s": vrec.get("v2i_isolated_s"),
            "peak_r_c": vrec.get("peak_r_c"), "peak_psi": vrec.get("peak_psi"),
            "corroboration": sorted({e["kind"] for e in events if e["category"] == "corroboration"}),
            "events": events,
        })
    initial, platoon_events = _platoon_modes(bundle, names)
    integrity = _integrity(bundle)
    return {
        "format": INCIDENTS_FORMAT,
        "tool_version": __version__,
        "generated_at": generated_at or utc_now(),
        "sources": [s.to_json() for s in bundle.sources],
        "findings": {"format": fnd.get("format"), "tool_version": fnd.get("tool_version"),
                     "variant": (fnd.get("config") or {}).get("variant"),
                     "thresholds": (fnd.get("config") or {}).get("thresholds")},
        "trace": {k: fnd["trace"].get(k) for k in ("t0_ns", "duration_s", "sample_rate_hz", "n_vehicles",
                                                   "vehicle_ids", "warnings")},
        "config": fnd.get("config"),
        "evidence_options": options.to_json(),
        "identity": evidence_identity(bundle),
        "integrity": integrity,
        "summary": _summary(fnd, vehicles, counts, names, initial, integrity),
        "platoon": {"initial_mode": initial, "initial_mode_name": names.get(initial) if initial else None,
                    "events": platoon_events},
        "vehicles": vehicles,
        "truth": fnd.get("truth"),
        "notes": notes,
        "warnings": list(bundle.warnings) + warning_records(
            [w for w in (fnd.get("warnings") or []) if isinstance(w, dict)], "findings"),
    }


def _integrity(bundle: Bundle) -> dict[str, Any]:
    """The evidence's integrity from the findings' copy of the trace metadata (or the trace's)."""
    tr = bundle.findings["trace"]
    warnings = tr.get("ingest_warnings")
    if warnings is None:  # findings written before ingest_warnings was recorded
        warnings = (bundle.trace.meta.get("warnings") or []) if bundle.trace is not None else []
    return trace_integrity(tr.get("source_provenance") or [], [w for w in warnings if isinstance(w, dict)])


def _utc(t_ns: int) -> str:
    return _dt.datetime.fromtimestamp(t_ns // NS_PER_S, _dt.UTC).strftime("%Y-%m-%dT%H:%M:%S") + \
        f".{(t_ns % NS_PER_S) // 1_000_000:03d}Z"


#: A trace whose t0 is after this (1980-01-01 in ns since 1970) has an absolute clock.
EPOCH_FLOOR_NS = 315_532_800 * NS_PER_S


def evidence_identity(bundle: Bundle) -> dict[str, Any]:
    """What the report is about: the original log(s) (path as given at ingest, sha256, size,
    format), the time span of the trace and the tool version.

    ``logs`` come from the trace's provenance; a trace without recorded inputs (a simulation)
    names its scenario, or the trace file itself.
    """
    tr = bundle.findings["trace"]
    recs = [p for p in tr.get("source_provenance") or [] if isinstance(p, dict)]
    logs = [{"path": str(p["path"]), "sha256": p.get("sha256"), "size_bytes": p.get("size_bytes"),
             "format": p.get("producer")} for p in recs if p.get("path")]
    sim = next((p for p in recs if p.get("producer") == "forensic.simulator"), None)
    if sim is not None:
        name = ((sim.get("options") or {}).get("scenario") or {}).get("name") or "?"
        logs.insert(0, {"path": f"scenario {name} (simulated)", "sha256": None, "size_bytes": None,
                        "format": "forensic.simulator"})
    src = bundle.source("trace")
    if not logs and src is not None and src.path:
        logs = [{"path": os.path.basename(src.path), "sha256": src.sha256, "size_bytes": None,
                 "format": "forensic.trace"}]
    t0 = int(tr["t0_ns"])
    dur = float(tr.get("duration_s") or 0.0)
    absolute = t0 >= EPOCH_FLOOR_NS
    paths = [str(lg["path"]) for lg in logs]
    names = [os.path.basename(p.rstrip("/")) or p for p in paths]
    if sim is not None:
        label = paths[0]
    elif len(names) > 1:
        parent = os.path.basename(os.path.commonpath(paths).rstrip("/"))
        label = f"{parent or names[0]} ({len(names)} logs)"
    else:
        label = names[0] if names else "trace"
    return {
        "label": label,
        "logs": logs,
        "t0_ns": t0,
        "t_end_ns": t0 + s_to_ns(dur),
        "duration_s": dur,
        "clock": "absolute" if absolute else "relative",
        "start_utc": _utc(t0) if absolute else None,
        "end_utc": _utc(t0 + s_to_ns(dur)) if absolute else None,
        "tool_version": __version__,
        "findings_tool_version": bundle.findings.get("tool_version"),
    }


def identified_model_phrase(info: dict[str, Any]) -> str:
    """" Model: identified ..." for a findings file replayed with an identified model: which
    followers' laws are not CACC laws, and the size of the fit's acceleration error."""
    followers = info.get("followers") or {}
    if not followers:
        return " Model: identified."
    other = sorted(int(k) for k, f in followers.items() if not f.get("cacc_law"))
    errors = [f["residual_std"]["accel_mps2"] for f in followers.values()
              if isinstance(f.get("residual_std"), dict) and f["residual_std"].get("accel_mps2") is not None]
    text = " Model: identified"
    if other:
        kinds = sorted({str(followers[str(i)].get("structure")) for i in other})
        text += (f"; the law of follower{'s' if len(other) > 1 else ''} {', '.join(map(str, other))} "
                 f"({' or '.join(kinds)}) has no V2V term, not a CACC law")
    if errors:
        lo, hi = min(errors), max(errors)
        text += f"; fit error in acceleration {lo:.2f}" + (f"-{hi:.2f}" if hi - lo >= 0.005 else "") + " m/s^2"
    return text + "."


def not_evaluated_phrase(skipped: list[dict[str, Any]]) -> str:
    """" Not evaluated: ..." for the followers the findings did not judge, by reason: the
    identified law does not predict them (fit error against the smallest deviation to
    detect), or no test was made."""
    text = ""
    model = [v for v in skipped if (v.get("not_evaluated") or {}).get("code") == "model_does_not_predict"]
    if model:
        errs = [v["not_evaluated"]["fit_error_mps2"] for v in model]
        lims = [v["not_evaluated"]["smallest_detectable_mps2"] for v in model]
        one = len(model) == 1
        text += (f" {_list([v['index'] for v in model]).capitalize()} not evaluated: {'its' if one else 'their'} "
                 f"identified law does not predict {'it' if one else 'them'} (fit error {_span(errs)} m/s^2 against "
                 f"{_span(lims)} m/s^2, the smallest deviation to detect), so the detector's flags are not judged.")
    weak = [v for v in skipped if (v.get("not_evaluated") or {}).get("code") == "sensitivity_too_low"]
    if weak:
        lims = [v["not_evaluated"]["smallest_detectable_mps2"] for v in weak]
        bound = weak[0]["not_evaluated"].get("max_smallest_detectable_mps2")
        text += (f" {_list([v['index'] for v in weak]).capitalize()} not evaluated: with the identified law's model "
                 f"uncertainty the smallest detectable deviation is {_span(lims)} m/s^2, above {bound:g} m/s^2.")
    rest = [v["index"] for v in skipped if v not in model and v not in weak]
    if rest:
        text += f" {_list(rest).capitalize()} not evaluated: no test was made."
    return text


def sensitivity_phrase(vehicles: list[dict[str, Any]]) -> str:
    """" Judged at a stated sensitivity: ..." for the followers judged with their identified
    law's model uncertainty (``sensitivity``, forensic/model_judgement.py)."""
    judged = [v for v in vehicles if v.get("monitored") and v.get("verdict") != "not_evaluated"
              and isinstance(v.get("sensitivity"), dict)]
    if not judged:
        return ""
    lims = [v["sensitivity"]["smallest_detectable_mps2"] for v in judged]
    return (f" {_list([v['index'] for v in judged]).capitalize()} judged at a stated sensitivity: smallest detectable "
            f"deviation {_span(lims)} m/s^2, with the identified law's model uncertainty.")


def _span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.2f}" + (f"-{hi:.2f}" if hi - lo >= 0.005 else "")


def _list(ix: list[int]) -> str:
    return ("vehicle " if len(ix) == 1 else "vehicles ") + ", ".join(str(i) for i in ix)


def _summary(fnd: dict[str, Any], vehicles: list[dict[str, Any]], counts: dict[str, int],
             names: dict[int, str], initial: int | None, integrity: dict[str, Any]) -> dict[str, Any]:
    v2i = [v["index"] for v in vehicles if v["verdict"] == "v2i"]
    v2v = [v["index"] for v in vehicles if v["verdict"] == "v2v"]
    attacked = sorted(v2i + v2v)
    corroborated = [v["index"] for v in vehicles if v["index"] in attacked and v["corroboration"]]
    unexplained = [v["index"] for v in vehicles if v["index"] not in attacked and v["corroboration"]]
    first = fnd["summary"].get("first_detection_s")
    evid = [e["t_s"] for v in vehicles if v["index"] in attacked for e in v["events"]
            if e["category"] == "corroboration"]
    monitored = sum(1 for v in vehicles if v["monitored"])
    skipped = [v for v in vehicles if v["monitored"] and v["verdict"] == "not_evaluated"]
    verdict = findings_verdict(fnd)
    model_info = fnd.get("model") or {}
    if verdict is Verdict.MODEL_DEPARTURE:
        which = "the identified model" if model_info.get("identified") else "the CACC model"
        headline = (f"Departures from {which} on {_list(attacked)} (first at {fmt_s(first)}); "
                    "no V2X message was recorded, so the platoon may not run CACC: not evidence of an "
                    "attack by itself.")
    elif verdict is Verdict.ATTACK:
        parts = []
        if v2i:
            iso = min(v["isolated_s"] for v in vehicles if v["index"] in v2i)
            parts.append(f"V2I attack on {_list(v2i)} (first isolated at {fmt_s(iso)})")
        if v2v:
            parts.append(f"V2V attack on {_list(v2v)}")
        headline = f"The platoon was attacked: {'; '.join(parts)}; first detection at {fmt_s(first)}."
    elif verdict is Verdict.NOT_EVALUATED and skipped:
        headline = f"Not evaluated: none of the {monitored} monitored vehicles was judged."
    elif verdict is Verdict.NOT_EVALUATED:
        headline = (f"Not evaluated: none of the {monitored} monitored vehicles had a sample the observers "
                    "could evaluate.")
    elif integrity["status"] == "damaged":
        phrase = verdict_phrase(integrity)
        headline = f"{phrase[0].upper()}{phrase[1:]} on the {monitored} monitored vehicles."
    else:
        judged = f"{monitored - len(skipped)} of the {monitored}" if skipped else f"the {monitored}"
        headline = f"No attack detected on {judged} monitored vehicles."
    headline += not_evaluated_phrase(skipped) + sensitivity_phrase(vehicles)
    if unexplained:
        headline += f" Log evidence without a detection on {_list(unexplained)}."
    if model_info.get("source") == "default":
        headline += " Model: the paper's default, not identified."
    elif model_info.get("identified"):
        headline += identified_model_phrase(model_info)
    damaged = integrity["status"] == "damaged"
    if verdict.flagged and damaged:
        pct = integrity["readable_percent"]
        headline += (f" The log is damaged: only {pct:.1f} % of the recording could be read." if pct is not None
                     else " The log is damaged.")
    return {
        "attacked": verdict.attacked,
        "verdict": str(verdict),
        "headline": headline,
        "verdict_text": ("attacked" if verdict.attacked else
                         verdict_phrase(integrity) if verdict is Verdict.NONE else str(verdict).replace("_", " ")),
        "integrity": integrity["status"],
        "readable_percent": integrity["readable_percent"],
        "attacked_vehicles": attacked,
        "not_evaluated": [v["index"] for v in skipped],
        "v2i": v2i,
        "v2v": v2v,
        "first_detection_s": first,
        "earliest_evidence_s": min(evid) if evid else None,
        "corroborated": corroborated,
        "evidence_without_detection": unexplained,
        "monitored": monitored,
        "initial_mode": initial,
        "initial_mode_name": names.get(initial) if initial else None,
        "event_counts": dict(sorted(counts.items())),
    }


def write_incidents(doc: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write the incidents document as deterministic JSON."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(dumps_deterministic(doc), encoding="utf-8")
    return out
