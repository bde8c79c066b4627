"""One vehicle's trace rows from its log, on the leader's clock (used by :mod:`ingest.v2x_platoon`).

Rows are the vehicle's own speed samples where an acceleration and a position can be had
(interpolated between their own samples at most 0.5 s apart); others are dropped and
counted in the provenance's ``samples``. A received message belongs to the receiver's first
sample at or after it (``(t_{k-1}, t_k]``); when several fall into one sample the last is
used and the others are counted ``superseded``. An unavailable value stays null.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl

from forensic.errors import IngestError
from forensic.trace_values import NS_PER_S
from ingest.mode_map import ModeMap
from ingest.v2x_clock import ClockSolution
from ingest.v2x_common import WarningLog
from ingest.v2x_platoon import PAYLOAD_MESSAGES, _series, interp
from ingest.v2x_vehicle import V2VRecord, VehicleLog


def payload_kind(logs: list[VehicleLog], order: list[int], owner: dict[str, int], requested: str | None) -> str:
    """The payload kind followers use: ``requested``, else speed_command if STATUS is received, else acceleration.

    Raises:
        IngestError: a requested kind the logs do not carry.
    """
    have: set[str] = set()
    for r in range(1, len(order)):
        pred = order[r - 1]
        for rec in logs[order[r]].received:
            if owner.get(rec.sender) == pred:
                for kind, kinds in PAYLOAD_MESSAGES.items():
                    if rec.kind in kinds:
                        have.add(kind)
    if requested is not None:
        if requested not in PAYLOAD_MESSAGES:
            raise IngestError(f"`payload` {requested!r}: expected one of {', '.join(PAYLOAD_MESSAGES)} "
                              "(no real V2X format carries the predecessor's control)")
        if requested not in have:
            raise IngestError(f"`payload` {requested}: no follower received such a message from its predecessor "
                              f"(found: {', '.join(sorted(have)) or 'none'})")
        return requested
    return "speed_command" if "speed_command" in have else "acceleration"


def _assign(t_rows: np.ndarray, recs: list[V2VRecord]) -> tuple[dict[int, V2VRecord], int, int]:
    """Row index -> last message in its interval; (assigned, superseded, after the last sample)."""
    out: dict[int, V2VRecord] = {}
    superseded = after = 0
    for rec in sorted(recs, key=lambda r: (r.t_ns, r.index)):
        k = int(np.searchsorted(t_rows, rec.t_ns, side="left"))
        if k >= t_rows.size:
            after += 1
            continue
        if k in out:
            superseded += 1
        out[k] = rec
    return out, superseded, after


def _payload_value(rec: V2VRecord, kind: str) -> float | None:
    return rec.accel_mps2 if kind == "acceleration" else rec.cmd_speed_mps


def vehicle_rows(logs: list[VehicleLog], li: int, r: int, order: list[int], ids: list[str], owner: dict[str, int],
                 sol: ClockSolution, pos: list[tuple[np.ndarray, np.ndarray]], vlen: float, kind: str,
                 mode_map: ModeMap | None, warnings: WarningLog, rank: dict[int, int]) -> tuple[pl.DataFrame, dict[str, Any]]:
    """The rows of the vehicle at platoon index ``r`` (log ``li``), and its sample counts."""
    log = logs[li]
    off = sol.offsets_ns[li]
    ts, vs = _series(log.speed.t_ns, log.speed.values)
    ta, va = _series(log.accel.t_ns, log.accel.values)
    tp, vp = pos[li]
    accel = interp(ta, va, ts)
    p = interp(tp, vp, ts)
    ok = np.isfinite(accel) & np.isfinite(p)
    stats: dict[str, Any] = {"speed_samples": int(ts.size), "rows": int(ok.sum()),
                             "dropped_no_acceleration": int((~np.isfinite(accel)).sum()),
                             "dropped_no_position": int((np.isfinite(accel) & ~np.isfinite(p)).sum())}
    if stats["dropped_no_acceleration"] or stats["dropped_no_position"]:
        warnings.add(str(log.path), f"topic {log.speed.topic}", f"{int((~ok).sum())} own speed samples have no "
                     "acceleration or position within 0.5 s: no trace row", code="sample_dropped")
    t_local = ts[ok]
    if t_local.size == 0:
        raise IngestError(f"{log.path}: no own speed sample with an acceleration and a position")
    n = t_local.size
    cols: dict[str, Any] = {
        "t_ns": t_local - off, "vehicle": np.full(n, r), "vehicle_id": [ids[li]] * n,
        "pos_m": p[ok], "speed_mps": vs[ok], "accel_mps2": accel[ok],
    }
    if r > 0:
        pj = order[r - 1]
        tpp, vpp = pos[pj]
        cols["gap_m"] = interp(tpp - sol.offsets_ns[pj], vpp, t_local - off) - p[ok] - vlen
        cols["gap_m"] = [None if not np.isfinite(g) else float(g) for g in cols["gap_m"]]
        _v2v(cols, logs, li, pj, t_local, kind, sol, r, stats, owner)
    _v2i(cols, log, t_local, mode_map, warnings, stats)
    if mode_map is not None and mode_map.reference_mode is not None:
        cols["mode_ref"] = np.full(n, mode_map.reference_mode)
    return pl.DataFrame(cols, strict=False), stats


def _v2v(cols: dict[str, Any], logs: list[VehicleLog], li: int, pj: int, t_local: np.ndarray, kind: str,
         sol: ClockSolution, r: int, stats: dict[str, Any], owner: dict[str, int]) -> None:
    """Received-message columns of one follower (messages from its predecessor ``pj``)."""
    from ingest.v2x_platoon import PAYLOAD_COLUMNS

    log, pred = logs[li], logs[pj]
    n = t_local.size
    from_pred = [rec for rec in log.received if owner.get(rec.sender) == pj]
    stats["received_from_predecessor"] = len(from_pred)
    stats["received_from_others"] = sum(1 for rec in log.received if owner.get(rec.sender, -1) not in (pj, -1))
    stats["received_unknown_sender"] = sum(1 for rec in log.received if rec.sender not in owner)
    for k, kinds in PAYLOAD_MESSAGES.items():
        recs = [rec for rec in from_pred if rec.kind in kinds]
        if not recs:
            continue
        rows, superseded, after = _assign(t_local, recs)
        stats[f"{k}_superseded"] = superseded
        stats[f"{k}_after_last_sample"] = after
        col: list[float | None] = [None] * n
        for i, rec in rows.items():
            col[i] = _payload_value(rec, k)
        cols[PAYLOAD_COLUMNS[k]] = col
        if k != kind:
            continue
        sent: dict[tuple[Any, ...], V2VRecord] = {}
        span = [s.t_ns for s in pred.sent if s.kind in kinds]
        for s in pred.sent:
            if s.kind in kinds:
                sent.setdefault(s.key, s)
        off_r, off_s = sol.offsets_ns[li], sol.offsets_ns[pj]
        lo, hi = (min(span) - off_s, max(span) - off_s) if span else (None, None)
        names = ("v2v_speed_rx_mps", "v2v_seq", "v2v_sender", "v2v_kind", "v2v_msg_key", "v2v_rx_ref",
                 "v2v_sent_found", "v2v_sent_t_ns", "v2v_sent_value", "v2v_sent_speed_mps", "v2v_sent_ref")
        out: dict[str, list[Any]] = {name: [None] * n for name in names}
        for i, rec in rows.items():
            out["v2v_speed_rx_mps"][i] = rec.speed_mps
            out["v2v_seq"][i] = rec.seq
            out["v2v_sender"][i] = r - 1
            out["v2v_kind"][i] = rec.kind
            out["v2v_msg_key"][i] = "|".join("" if x is None else str(x) for x in rec.key)
            out["v2v_rx_ref"][i] = rec.where(str(log.path))
            match = sent.get(rec.key)
            t_rx = rec.t_ns - off_r
            if match is not None:
                out["v2v_sent_found"][i] = True
                out["v2v_sent_t_ns"][i] = match.t_ns - off_s
                out["v2v_sent_value"][i] = _payload_value(match, k)
                out["v2v_sent_speed_mps"][i] = match.speed_mps
                out["v2v_sent_ref"][i] = match.where(str(pred.path))
            elif lo is not None and hi is not None and lo <= t_rx <= hi + NS_PER_S:
                out["v2v_sent_found"][i] = False
        cols.update(out)


def _v2i(cols: dict[str, Any], log: VehicleLog, t_local: np.ndarray, mode_map: ModeMap | None,
         warnings: WarningLog, stats: dict[str, Any]) -> None:
    if not log.limits:
        return
    stats["regime_messages"] = len(log.limits)
    if mode_map is None:
        warnings.add(str(log.path), f"topic {log.limits[0].topic}", f"{len(log.limits)} regime messages "
                     "(geofence speed/headway limits) received; no --mode-map given: v2i_mode_rx stays null",
                     code="no_mode_map")
        return
    col: list[Any] = [None] * t_local.size
    unmatched = 0
    for lim in sorted(log.limits, key=lambda x: (x.t_ns, x.index)):
        mode = mode_map.mode_of(lim.source, lim.value)
        if mode is None:
            unmatched += 1
            warnings.add(str(log.path), f"topic {lim.topic}, message {lim.index}", f"{lim.source} = {lim.value:g}: "
                         f"no rule of {mode_map.path} matches; no mode", key=f"{lim.topic}|no_rule", code="no_rule")
            continue
        k = int(np.searchsorted(t_local, lim.t_ns, side="left"))
        if k < t_local.size:
            col[k] = mode
    stats["regime_messages_unmatched"] = unmatched
    cols["v2i_mode_rx"] = col
