"""Per-vehicle logs -> one platoon trace: identity, clocks, order, gaps, V2V payload, modes.

1. **Identity.** A log's vehicle is the static id on its own outgoing messages (CARMA
   MobilityHeader ``sender_id``, CAM ``station_id``, ...), else the file name up to its first
   dot (a BSM TemporaryID rotates, so it cannot name the vehicle). Every sender id is mapped to the log that sent it: the
   static id, and each TemporaryID of the log's own BSMs (they rotate every 5 min).
2. **Clocks.** :mod:`ingest.v2x_clock` estimates each log's offset from messages seen sent
   in one log and received in another; trace times are on the leader's clock.
3. **Order.** By mean down-track position over the common time (front first). Formats with
   lat/lon only are projected onto the straight line fitted through all positions.
4. **Gaps.** ``gap_m = pos(predecessor) - pos(own) - vehicle_length_m`` at the follower's
   samples (predecessor position interpolated, at most :data:`MAX_INTERP_NS` between samples).
5. **V2V payload.** Messages a follower received from its predecessor fill the columns of
   each payload kind the log has (docs/trace-format.md, version 2); the trace metadata's
   ``v2v_payload`` says which one the vehicle's controller uses. Each received message is
   matched with the copy the sender's log shows as sent, for :mod:`forensic.sent_received`.
6. **Modes.** Regime messages -> ``v2i_mode_rx`` through ``--mode-map``; ``mode_ref`` is the
   map's ``reference_mode`` (a vehicle log holds no authoritative mode).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from forensic.errors import ForensicError, IngestError
from forensic.provenance import input_record
from forensic.trace import PAYLOAD_COLUMNS, Trace, conform, new_metadata, validate_frame
from ingest import units
from ingest.mode_map import FOLDER_FILE, ModeMap, load_mode_map
from ingest.registry import IngestOptions
from ingest.v2x_clock import ClockSolution, solve
from ingest.v2x_common import WarningLog
from ingest.v2x_vehicle import PAYLOAD_KINDS, VehicleLog

#: Default vehicle length for gaps, m (CARMA platooning's ``vehicleLength``).
DEFAULT_VEHICLE_LENGTH_M = 5.0
#: Longest step between two samples of a series that is interpolated over, ns.
MAX_INTERP_NS = 500_000_000
#: Message kinds carrying each payload kind.
PAYLOAD_MESSAGES: dict[str, tuple[str, ...]] = {"acceleration": ("bsm", "cam"), "speed_command": ("status",)}


def _mode_map(options: IngestOptions, given: list[Path]) -> ModeMap | None:
    path = options.extra.get("mode_map")
    if path:
        return load_mode_map(Path(path))
    for p in given:
        candidate = Path(p) / FOLDER_FILE
        if Path(p).is_dir() and candidate.is_file():
            return load_mode_map(candidate, found_in_folder=True)
    return None


def _identities(logs: list[VehicleLog]) -> list[str]:
    ids = []
    for log in logs:
        ident = log.identity()  # a static id; BSM TemporaryIDs rotate, so the file names the vehicle
        ids.append(ident or log.path.name.split(".")[0])
    seen: dict[str, int] = {}
    for i, ident in enumerate(ids):
        if ident in seen:
            raise IngestError(f"{logs[i].path}: the same vehicle {ident!r} as {logs[seen[ident]].path}: "
                              "give one log per vehicle")
        seen[ident] = i
    return ids


def _owners(logs: list[VehicleLog], ids: list[str]) -> dict[str, int]:
    """Sender id (static id or TemporaryID) -> the log that sent it.

    Raises:
        IngestError: two logs send under one id.
    """
    owner: dict[str, int] = {}
    for i, log in enumerate(logs):
        for key in [ids[i], *log.static_ids, *log.own_bsm_ids]:
            if key in owner and owner[key] != i:
                raise IngestError(f"{log.path}: sends as {key!r} like {logs[owner[key]].path}: the same vehicle "
                                  "twice, or two vehicles with one id; give one log per vehicle")
            owner.setdefault(key, i)
    return owner


def _series(t: list[int], v: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Times sorted, repeated times dropped (first kept): ((k,) int64 ns, (k,) float)."""
    if not t:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    ta = np.asarray(t, dtype=np.int64)
    va = np.asarray(v, dtype=float)
    order = np.argsort(ta, kind="stable")
    ta, va = ta[order], va[order]
    keep = np.concatenate([[True], np.diff(ta) > 0])
    return ta[keep], va[keep]


def interp(ts: np.ndarray, vs: np.ndarray, t: np.ndarray, max_step_ns: int = MAX_INTERP_NS) -> np.ndarray:
    """Linear interpolation of a series at ``t`` (ns); NaN outside it or across a longer step."""
    out = np.full(t.shape, np.nan)
    if ts.size == 0:
        return out
    pos = np.searchsorted(ts, t)
    exact = (pos < ts.size) & (ts[np.minimum(pos, ts.size - 1)] == t)
    lo, hi = np.clip(pos - 1, 0, ts.size - 1), np.clip(pos, 0, ts.size - 1)
    inside = (pos > 0) & (pos < ts.size) & ((ts[hi] - ts[lo]) <= max_step_ns)
    vals = np.interp(t.astype(float), ts.astype(float), vs)
    out[exact | inside] = vals[exact | inside]
    return out


def _positions(logs: list[VehicleLog], warnings: WarningLog) -> tuple[list[tuple[np.ndarray, np.ndarray]], dict[str, Any]]:
    """Per log (local clock): down-track series, from ``pos`` or projected lat/lon."""
    if all(log.pos.t_ns for log in logs):
        return [_series(log.pos.t_ns, log.pos.values) for log in logs], {"method": "down-track as recorded",
                                                                         "topic": logs[0].pos.topic}
    points = []
    for log in logs:
        if not log.lat.t_ns:
            raise IngestError(f"{log.path}: no own position (down-track or lat/lon) recorded")
    lat0, lon0 = logs[0].lat.values[0], logs[0].lon.values[0]
    per_log = []
    for log in logs:
        en = np.array([units.latlon_to_local_m(a, o, lat0, lon0) for a, o in zip(log.lat.values, log.lon.values,
                                                                                 strict=True)])
        per_log.append(en)
        points.append(en)
    allp = np.concatenate(points)
    centre = allp.mean(axis=0)
    _, _, vt = np.linalg.svd(allp - centre, full_matrices=False)
    axis = vt[0]
    proj = [(en - centre) @ axis for en in per_log]
    drift = sum(float(p[-1] - p[0]) for p in proj)
    if drift < 0:
        axis, proj = -axis, [-p for p in proj]
    cross = max(float(np.abs((en - centre) @ np.array([-axis[1], axis[0]])).max()) for en in per_log)
    if cross > 5.0:
        warnings.add(str(logs[0].path), "own positions", f"positions leave the fitted straight road by up to "
                     f"{cross:.1f} m: along-road positions and gaps are approximate", code="road_projection")
    out = [_series(log.lat.t_ns, list(p)) for log, p in zip(logs, proj, strict=True)]
    return out, {"method": "lat/lon projected onto the straight line fitted through all positions (WGS84 "
                           "tangent plane)", "origin_deg": [lat0, lon0], "max_cross_track_m": round(cross, 3)}


def _order(pos: list[tuple[np.ndarray, np.ndarray]], sol: ClockSolution, logs: list[VehicleLog]) -> list[int]:
    """Log indices front first, by mean position over the common (aligned) time."""
    starts = [int(t[0]) - sol.offsets_ns[i] for i, (t, _) in enumerate(pos) if t.size]
    ends = [int(t[-1]) - sol.offsets_ns[i] for i, (t, _) in enumerate(pos) if t.size]
    if len(starts) != len(logs):
        raise IngestError(f"{logs[[t.size for t, _ in pos].index(0)].path}: no own position recorded")
    lo, hi = max(starts), min(ends)
    grid = np.linspace(lo, hi, 50).astype(np.int64) if hi > lo else np.array([lo], dtype=np.int64)
    means = []
    for i, (t, v) in enumerate(pos):
        vals = interp(t - sol.offsets_ns[i], v, grid, max_step_ns=10**12)
        means.append(float(np.nanmean(vals)) if np.isfinite(vals).any() else float(v.mean()))
    return sorted(range(len(logs)), key=lambda i: (-means[i], i))


def build_platoon_trace(fmt: str, logs: list[VehicleLog], warnings: WarningLog, options: IngestOptions,
                        given: list[Path]) -> Trace:
    """Merge per-vehicle logs into one validated trace (module docstring).

    Raises:
        IngestError: no log, one vehicle in two logs, no own state, or a trace that does not validate.
    """
    from ingest.v2x_rows import payload_kind, vehicle_rows

    if not logs:
        raise IngestError("no vehicle log given")
    vlen = float(options.extra.get("vehicle_length_m", DEFAULT_VEHICLE_LENGTH_M))
    mode_map = _mode_map(options, given)
    ids = _identities(logs)
    owner = _owners(logs, ids)
    pos, pos_method = _positions(logs, warnings)
    order = _order(pos, solve(logs, 0), logs)
    sol = solve(logs, order[0])  # chained from the leader: independent of the order the logs were given in
    for i, log in enumerate(logs):
        if sol.paths[i] is None and len(logs) > 1:
            warnings.add(str(log.path), "clock alignment", "no message of this log was matched with another log's: "
                         "its clock is taken as the leader's (offset 0, unknown uncertainty)", code="clock_unaligned")
    rank = {li: r for r, li in enumerate(order)}
    kind = payload_kind(logs, order, owner, options.extra.get("payload"))
    frames, samples = [], []
    for r, li in enumerate(order):
        frame, stats = vehicle_rows(logs, li, r, order, ids, owner, sol, pos, vlen, kind, mode_map, warnings, rank)
        frames.append(frame)
        samples.append(stats)
    frame = conform(pl.concat(frames, how="diagonal_relaxed"))
    where = ", ".join(str(log.path) for log in logs)
    try:
        validate_frame(frame, where)
    except ForensicError as err:
        raise IngestError(f"assembled trace does not validate: {err}") from None
    provenance = [_record(fmt, logs[li], options, ids[li], r, sol, li, samples[r]) for r, li in enumerate(order)]
    for rec in provenance:
        rec["mode_map"] = None if mode_map is None else mode_map.to_json()
    available = [k for k in PAYLOAD_KINDS if PAYLOAD_COLUMNS[k] in frame.columns
                 and frame[PAYLOAD_COLUMNS[k]].is_not_null().any()]
    extra = {
        "v2v_payload": {"kind": kind, "column": PAYLOAD_COLUMNS[kind], "available": available,
                        "note": _PAYLOAD_NOTES[kind]},
        "clock_alignment": {
            "reference": ids[order[0]], "method": "NTP-style: half the difference of the smallest receive-minus-"
            "send times in both directions; bound = half the smallest round trip (one direction only: no bound)",
            "pairs": [{**p.to_json(), "from": ids[p.a], "to": ids[p.b]} for p in sol.pairs],
            "offsets": [{"vehicle": ids[li], "offset_ns": sol.offsets_ns[li], "bound_ns": sol.bounds_ns[li],
                         "via": _via(sol.paths[li], ids)} for li in order]},
        "positions": {**pos_method, "gap": f"predecessor position - own position - vehicle_length_m "
                      f"({vlen} m, stated with --vehicle-length)", "vehicle_length_m": vlen},
        "mode_map": None if mode_map is None else mode_map.to_json(),
    }
    meta = new_metadata([ids[li] for li in order], None, provenance, warnings=warnings.items, attacks=None, extra=extra)
    return Trace(frame, meta)


def _via(path: list[int] | None, ids: list[str]) -> list[str] | None:
    return None if path is None else [ids[k] for k in path]


_PAYLOAD_NOTES = {
    "control": "the predecessor's control u_{i-1}, as the paper's CACC uses it",
    "acceleration": "the predecessor's measured longitudinal acceleration (BSM accelSet.long / CAM "
                    "longitudinalAcceleration); not its control u_{i-1}",
    "speed_command": "the predecessor's commanded speed (CARMA STATUS CMDSPEED, m/s) with its measured "
                     "speed (SPEED); not an acceleration",
}


def _record(fmt: str, log: VehicleLog, options: IngestOptions, ident: str, rank: int, sol: ClockSolution,
            li: int, stats: dict[str, Any]) -> dict[str, Any]:
    from ingest.rosbag_log import folder_record

    opts = {"format": fmt, **options.to_json()}
    try:
        base = folder_record(log.path, log.producer, opts) if log.path.is_dir() else input_record(
            log.path, log.producer, opts)
    except OSError as err:
        raise IngestError(f"{log.path}: cannot hash ({err.strerror or err})") from None
    rec = log.file
    base["rows"] = {"read": rec.read, "kept": log.kept, "rejected": dict(sorted(rec.rejected.items()))}
    if rec.read != log.kept + sum(rec.rejected.values()):
        raise RuntimeError(f"{log.path}: row accounting broken: {base['rows']}")
    base["integrity"] = list(rec.integrity)
    base["messages_other_topics"] = dict(sorted(rec.other_topics.items()))
    base["messages_lost_to_damage"] = rec.lost
    base["unavailable"] = dict(sorted(log.unavailable.items()))
    base["representations"] = dict(sorted(log.representations.items()))
    base["vehicle"] = {"id": ident, "index": rank, "static_ids": sorted(log.static_ids),
                       "own_bsm_ids": sorted(log.own_bsm_ids), "sent": len(log.sent), "received": len(log.received)}
    base["clock"] = {"offset_ns": sol.offsets_ns[li], "bound_ns": sol.bounds_ns[li]}
    base["samples"] = stats
    return base


__all__ = ["DEFAULT_VEHICLE_LENGTH_M", "PAYLOAD_COLUMNS", "build_platoon_trace", "interp"]
