"""Export the investigation as MCAP, to open in Foxglove beside the original log.

Channels (all JSON: schema encoding ``jsonschema``, message encoding ``json``, times as
``{"sec", "nsec"}``, log time = the sample's ``t_ns``):

- ``/forensic/residuals/vehicle_NN`` (schema ``forensic.Residual``): ``r_m``, ``r_c``,
  ``psi_m``, ``abs_psi_m``, the thresholds, ``valid`` and ``mode_ref`` per sample;
- ``/forensic/flags/vehicle_NN`` (schema ``forensic.Flags``): ``v2x_flag``, ``v2i_flag`` and
  the latched verdicts ``v2x_detected`` / ``v2i_isolated`` per sample;
- ``/forensic/incidents`` (schema ``foxglove.Log``): every timeline event, shown in
  Foxglove's Log panel.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from forensic import __version__
from forensic.events import FOXGLOVE_LEVELS
from forensic.findings import flagged_since, thresholds_of
from forensic.trace_values import NS_PER_S
from reports.sources import Bundle

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_NUM = {"type": ["number", "null"]}

RESIDUAL_SCHEMA = {
    "title": "forensic.Residual", "type": "object",
    "properties": {"timestamp": _TIME, "vehicle": {"type": "integer"}, "vehicle_id": {"type": "string"},
                   "r_m": _NUM, "r_c": _NUM, "psi_m": _NUM, "abs_psi_m": _NUM,
                   "J_DS": {"type": "number"}, "J_IS": {"type": "number"},
                   "valid": {"type": "boolean"}, "mode_ref": {"type": ["integer", "null"]}},
}
FLAGS_SCHEMA = {
    "title": "forensic.Flags", "type": "object",
    "properties": {"timestamp": _TIME, "vehicle": {"type": "integer"},
                   "v2x_flag": {"type": "boolean"}, "v2i_flag": {"type": "boolean"},
                   "v2x_detected": {"type": "boolean"}, "v2i_isolated": {"type": "boolean"}},
}
#: Foxglove's published schema of foxglove.Log (jsonschema flavour).
LOG_SCHEMA = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": "UNKNOWN", "const": 0}, {"title": "DEBUG", "const": 1},
                            {"title": "INFO", "const": 2}, {"title": "WARNING", "const": 3},
                            {"title": "ERROR", "const": 4}, {"title": "FATAL", "const": 5}]},
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
    },
}


def stamp(t_ns: int) -> dict[str, int]:
    """``{"sec", "nsec"}`` of a non-negative time in ns."""
    t = max(int(t_ns), 0)
    return {"sec": t // NS_PER_S, "nsec": t % NS_PER_S}


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _opt(x: float) -> float | None:
    return None if not np.isfinite(x) else float(round(float(x), 9))


def log_messages(incidents: dict[str, Any]) -> list[tuple[int, dict[str, Any]]]:
    """``(t_ns, foxglove.Log message)`` for every platoon and vehicle event, in time order."""
    out = []
    for ev in incidents["platoon"]["events"]:
        out.append((ev, "infrastructure"))
    for v in incidents["vehicles"]:
        for ev in v["events"]:
            out.append((ev, f"vehicle {v['index']} ({v['id']})"))
    msgs = []
    for ev, name in out:
        src = ev["source"]
        cols = ",".join(src.get("columns") or [])
        file = f"{src.get('file') or src.get('role')}#{cols}" if cols else str(src.get("file") or src.get("role"))
        msgs.append((ev["t_ns"], {
            "timestamp": stamp(ev["t_ns"]), "level": FOXGLOVE_LEVELS.get(ev["level"], 0),
            "message": f"[{ev['kind']}] {ev['message']}", "name": name, "file": file,
            "line": int(src["row"]) if src.get("row") is not None else 0,
        }))
    msgs.sort(key=lambda m: (m[0], m[1]["name"], m[1]["message"]))
    return msgs


def export_mcap(bundle: Bundle, incidents: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write the residual, flag and incident channels to an MCAP file.

    Raises:
        OSError: the file cannot be written.
    """
    from mcap.writer import CompressionType, Writer

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    j_ds, j_is = thresholds_of(incidents)
    ids = {v["index"]: v["id"] for v in incidents["vehicles"]}
    det = {v["index"]: v["detected_s"] for v in incidents["vehicles"]}
    iso = {v["index"]: v["isolated_s"] for v in incidents["vehicles"]}
    part_path = out.with_name(out.name + ".part")
    with open(part_path, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="", library=f"forensic/{__version__}")
        sid_res = writer.register_schema("forensic.Residual", "jsonschema", _dumps(RESIDUAL_SCHEMA))
        sid_flags = writer.register_schema("forensic.Flags", "jsonschema", _dumps(FLAGS_SCHEMA))
        sid_log = writer.register_schema("foxglove.Log", "jsonschema", _dumps(LOG_SCHEMA))
        log_ch = writer.register_channel("/forensic/incidents", "json", sid_log)
        records: list[tuple[int, int, bytes]] = []
        if bundle.residuals is not None:
            for part in bundle.residuals.sort(["vehicle", "t_ns"]).partition_by("vehicle", maintain_order=True):
                i = int(part["vehicle"][0])
                res_ch = writer.register_channel(f"/forensic/residuals/vehicle_{i:02d}", "json", sid_res)
                flag_ch = writer.register_channel(f"/forensic/flags/vehicle_{i:02d}", "json", sid_flags)
                t_ns = part["t_ns"].to_numpy()
                t_s = part["t_s"].to_numpy()
                r_m = part["r_m"].fill_null(np.nan).to_numpy() if "r_m" in part.columns else np.full(t_ns.size, np.nan)
                r_c = part["r_c"].fill_null(np.nan).to_numpy()
                psi = part["psi_m"].fill_null(np.nan).to_numpy()
                mode = part["mode_ref"].to_list()
                valid = part["valid"].to_list()
                fx, fi = part["v2x_flag"].to_list(), part["v2i_flag"].to_list()
                d_s, i_s = det.get(i), iso.get(i)
                for k in range(t_ns.size):
                    ts = stamp(int(t_ns[k]))
                    records.append((int(t_ns[k]), res_ch, _dumps({
                        "timestamp": ts, "vehicle": i, "vehicle_id": str(ids.get(i, i)),
                        "r_m": _opt(r_m[k]), "r_c": _opt(r_c[k]), "psi_m": _opt(psi[k]),
                        "abs_psi_m": _opt(abs(psi[k])), "J_DS": j_ds, "J_IS": j_is,
                        "valid": bool(valid[k]), "mode_ref": None if mode[k] is None else int(mode[k]),
                    })))
                    records.append((int(t_ns[k]), flag_ch, _dumps({
                        "timestamp": ts, "vehicle": i, "v2x_flag": bool(fx[k]), "v2i_flag": bool(fi[k]),
                        "v2x_detected": flagged_since(float(t_s[k]), d_s),
                        "v2i_isolated": flagged_since(float(t_s[k]), i_s),
                    })))
        for t_ns_ev, msg in log_messages(incidents):
            records.append((int(t_ns_ev), log_ch, _dumps(msg)))
        records.sort(key=lambda r: (r[0], r[1]))
        seq: dict[int, int] = {}
        for t, ch, data in records:
            seq[ch] = seq.get(ch, 0) + 1
            writer.add_message(ch, log_time=max(t, 0), data=data, publish_time=max(t, 0), sequence=seq[ch])
        s = incidents["summary"]
        writer.add_metadata("forensic.incidents", {
            "format": str(incidents["format"]), "tool_version": __version__,
            "headline": str(s["headline"]), "attacked": str(s["attacked"]).lower(),
            "findings": str(bundle.findings_path),
        })
        writer.finish()
    os.replace(part_path, out)
    return out
