"""Sent-versus-received evidence: what a follower received against what its predecessor's log sent.

Only a recording of several per-vehicle logs gives this (``ingest.v2x_platoon`` writes, per
received message, the copy the sender's log shows as sent: ``v2v_sent_*`` columns). Four
rules, each over the messages a follower received from its predecessor (docs/reports.md):

- ``v2v_content_differs``: the sender's log holds the same message (same identity: BSM
  TemporaryID + msgCnt + secMark, STATUS sender + timestamp, CAM station + generation time)
  with other content (payload or claimed speed);
- ``v2v_not_sent``: no log holds the message as sent, although the sender's log covers the time;
- ``v2v_replayed``: the message was sent more than ``max_age_s`` before it was received, or
  its identity was received before (a repeat of an old message);
- ``v2v_claim_contradicts``: the message's claimed speed (or acceleration, for an
  acceleration payload) differs from the sender's own recorded state at the time it was sent
  by more than the noise of that difference over the drive (``k_mad`` robust standard
  deviations, at least ``floor_speed_mps`` / ``floor_accel_mps2``).

Consecutive messages breaking one rule form one event, citing the first message in both logs
and counting the rest. Computed from the trace alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from forensic.trace import PAYLOAD_COLUMNS, Trace, payload_of
from forensic.trace_values import NS_PER_S

#: Rules and their one-line titles.
RULES: dict[str, str] = {
    "v2v_content_differs": "V2V message received with other content than sent",
    "v2v_not_sent": "V2V message received that no log shows as sent",
    "v2v_replayed": "V2V message received long after it was sent (replay)",
    "v2v_claim_contradicts": "V2V message contradicts the sender's own recorded state",
}


@dataclass(frozen=True)
class SentReceivedOptions:
    """Thresholds (docstring of the module). ``gap_s``: messages further apart start a new event."""

    max_age_s: float = 1.0
    content_tolerance: float = 1e-6
    k_mad: float = 6.0
    floor_speed_mps: float = 0.3
    floor_accel_mps2: float = 0.3
    gap_s: float = 0.5

    def to_json(self) -> dict[str, float]:
        return {"max_age_s": self.max_age_s, "content_tolerance": self.content_tolerance, "k_mad": self.k_mad,
                "floor_speed_mps": self.floor_speed_mps, "floor_accel_mps2": self.floor_accel_mps2,
                "gap_s": self.gap_s}


def available(trace: Trace) -> bool:
    """Whether the trace carries sent copies (a multi-log recording)."""
    return "v2v_sent_found" in trace.frame.columns and trace.frame["v2v_sent_found"].is_not_null().any()


def _interp(t: np.ndarray, v: np.ndarray, at: np.ndarray) -> np.ndarray:
    out = np.interp(at.astype(float), t.astype(float), v)
    out[(at < t[0]) | (at > t[-1])] = np.nan
    return out


def _tolerance(diff: np.ndarray, floor: float, k: float) -> float:
    d = diff[np.isfinite(diff)]
    if d.size < 5:
        return floor
    mad = float(np.median(np.abs(d - np.median(d)))) * 1.4826
    return max(floor, k * mad)


def _runs(mask: np.ndarray, t_ns: np.ndarray, gap_ns: int) -> list[tuple[int, int]]:
    """(first, last) row positions of runs of ``mask`` whose rows are at most ``gap_ns`` apart."""
    idx = np.nonzero(mask)[0]
    runs: list[tuple[int, int]] = []
    for i in idx:
        if runs and t_ns[i] - t_ns[runs[-1][1]] <= gap_ns:
            runs[-1] = (runs[-1][0], int(i))
        else:
            runs.append((int(i), int(i)))
    return runs


def sent_received_events(trace: Trace, options: SentReceivedOptions | None = None) -> dict[int, list[dict[str, Any]]]:
    """Evidence events per follower (empty without sent copies).

    Returns:
        ``{vehicle: [{"rule", "t_ns", "end_ns", "row", "count", "message", "received", "sent",
        "evidence"}]}`` with ``received``/``sent`` the citations (file, topic, message, log time).
    """
    opt = options or SentReceivedOptions()
    out: dict[int, list[dict[str, Any]]] = {}
    if not available(trace):
        return out
    kind = payload_of(trace.meta)["kind"]
    col = PAYLOAD_COLUMNS[kind]
    frame = trace.frame.with_row_index("row")
    by_vehicle = {int(r["vehicle"][0]): r for r in frame.partition_by("vehicle", maintain_order=True)}
    for veh, rows in sorted(by_vehicle.items()):
        if veh == 0 or veh - 1 not in by_vehicle:
            continue
        rx = rows.filter(pl.col("v2v_msg_key").is_not_null())
        if rx.height == 0:
            continue
        out[veh] = _vehicle_events(rx, by_vehicle[veh - 1], kind, col, opt, trace.t0_ns)
    return out


def _f(rows: pl.DataFrame, name: str) -> np.ndarray:
    if name not in rows.columns:
        return np.full(rows.height, np.nan)
    return rows[name].cast(pl.Float64).fill_null(np.nan).to_numpy()


def _vehicle_events(rx: pl.DataFrame, pred: pl.DataFrame, kind: str, col: str, opt: SentReceivedOptions,
                    t0_ns: int) -> list[dict[str, Any]]:
    t = rx["t_ns"].to_numpy()
    found = rx["v2v_sent_found"].to_list()
    sent_t = rx["v2v_sent_t_ns"].cast(pl.Float64).fill_null(np.nan).to_numpy()
    val, sval = _f(rx, col), _f(rx, "v2v_sent_value")
    spd, sspd = _f(rx, "v2v_speed_rx_mps"), _f(rx, "v2v_sent_speed_mps")
    keys = rx["v2v_msg_key"].to_list()
    is_found = np.array([f is True for f in found])
    not_sent = np.array([f is False for f in found])

    def differs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        both = np.isfinite(a) & np.isfinite(b)
        return (both & (np.abs(a - b) > opt.content_tolerance)) | (np.isfinite(a) != np.isfinite(b))

    content = is_found & (differs(val, sval) | differs(spd, sspd))
    seen: set[str] = set()
    repeat = np.zeros(t.size, dtype=bool)
    for i, key in enumerate(keys):
        repeat[i] = key in seen
        seen.add(key)
    age = (t - sent_t) / NS_PER_S
    replay = (is_found & (age > opt.max_age_s)) | repeat
    # Claims against the sender's own state at the send time (the receive time when unknown).
    when = np.where(is_found & ~replay, sent_t, t.astype(float))
    pt = pred["t_ns"].to_numpy()
    own_speed = _interp(pt, pred["speed_mps"].to_numpy(), when)
    d_speed = spd - own_speed
    tol_speed = _tolerance(d_speed[is_found & ~replay & ~content], opt.floor_speed_mps, opt.k_mad)
    claim = np.isfinite(d_speed) & (np.abs(d_speed) > tol_speed)
    tol_accel = None
    if kind in ("acceleration", "control"):
        own_accel = _interp(pt, pred["accel_mps2"].to_numpy(), when)
        d_accel = val - own_accel
        tol_accel = _tolerance(d_accel[is_found & ~replay & ~content], opt.floor_accel_mps2, opt.k_mad)
        claim |= np.isfinite(d_accel) & (np.abs(d_accel) > tol_accel)
    else:
        d_accel = np.full(t.size, np.nan)
    masks = {"v2v_content_differs": content, "v2v_not_sent": not_sent, "v2v_replayed": replay,
             "v2v_claim_contradicts": claim}
    events = []
    for rule, mask in masks.items():
        for a, b in _runs(mask, t, int(opt.gap_s * NS_PER_S)):
            n = int(mask[a:b + 1].sum())
            first = rx.row(a, named=True)
            ev: dict[str, Any] = {"count": n, "payload": kind, "message_key": keys[a]}
            if rule == "v2v_content_differs":
                ev.update(received_value=_num(val[a]), sent_value=_num(sval[a]), received_speed_mps=_num(spd[a]),
                          sent_speed_mps=_num(sspd[a]))
                text = (f"{kind} {_fmt(val[a])} received, {_fmt(sval[a])} sent (speed {_fmt(spd[a])} vs "
                        f"{_fmt(sspd[a])} m/s)")
            elif rule == "v2v_not_sent":
                text = f"{kind} {_fmt(val[a])} claimed; the sender's log holds no such message"
                ev.update(received_value=_num(val[a]))
            elif rule == "v2v_replayed":
                ev.update(age_s=_num(age[a]), repeated_identity=bool(repeat[a]))
                text = (f"sent {age[a]:.2f} s before it was received" if np.isfinite(age[a]) else
                        "its identity was received before")
            else:
                ev.update(speed_difference_mps=_num(d_speed[a]), speed_tolerance_mps=_num(tol_speed),
                          accel_difference_mps2=_num(d_accel[a]),
                          accel_tolerance_mps2=None if tol_accel is None else _num(tol_accel))
                text = (f"claimed speed differs from the sender's own by {_fmt(d_speed[a])} m/s (tolerance "
                        f"{tol_speed:.3g})" + ("" if tol_accel is None else
                                               f", acceleration by {_fmt(d_accel[a])} m/s^2 (tolerance {tol_accel:.3g})"))
            rx_ref, sent_ref = first["v2v_rx_ref"], first["v2v_sent_ref"]
            message = (f"{RULES[rule]}: {n} message(s) from {(t[a] - t0_ns) / NS_PER_S:.2f} s; first: {text}. "
                       f"Received: {rx_ref}." + (f" Sent: {sent_ref}." if sent_ref else ""))
            events.append({"rule": rule, "t_ns": int(t[a]), "end_ns": int(t[b]), "row": int(first["row"]),
                           "count": n, "message": message, "received": rx_ref, "sent": sent_ref, "evidence": ev})
    return events


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else float(round(float(x), 6))


def _fmt(x: float) -> str:
    return "unavailable" if not np.isfinite(x) else f"{x:.4g}"
