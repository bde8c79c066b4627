"""What the log-evidence rules (:mod:`forensic.evidence`) share: their thresholds, a vehicle's
rows as arrays, the context every rule reads (file, trace start, topics, mode names), and the
run helpers (maximal runs of a mask, runs of one key, forward fill).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from forensic.events import source
from forensic.trace import Trace, payload_of

#: Trace column -> message kind of the V2X log convention (for citing the original topic).
COLUMN_TOPIC_KIND = {
    "v2v_u_rx_mps2": "v2v_rx", "v2v_seq": "v2v_rx", "v2v_sender": "v2v_rx",
    "v2i_mode_rx": "v2i_rx", "mode_ref": "mode",
}


@dataclass(frozen=True)
class EvidenceOptions:
    """Thresholds of the log-evidence rules.

    Attributes:
        repeat_min_s: shortest repeated run of V2V values, s (at least 5 messages).
        repeat_min_distinct: fewest distinct values in a repeated run (a constant is no
            evidence of a replay).
        repeat_resolution: values closer than this count as one value, m/s^2 (rounding
            noise around 0 repeats in any simulation at standstill). The resolution used
            is the larger of this and the message's own quantum (the smallest change
            between consecutive received values).
        repeat_min_bits: a repeated run must carry at least this much information,
            ``sum log2(1 + |change| / resolution)`` over its consecutive values, bits: a
            quantised, slowly changing honest signal repeats short windows by chance
            (about ``2**-bits`` per comparison), a replay of a recorded stretch does not.
        stop_min_s: shortest silence that counts as messages stopped, s.
        stop_interval_factor: the silence must also exceed this many median intervals
            between the vehicle's messages.
        stop_false_rate: a silence is evidence only if a loss process like the one the
            log shows elsewhere (bursty, Gilbert-Elliott: the chance that a lost sample is
            followed by another lost one, estimated from the vehicle's other silences)
            would produce a silence that long fewer than this many times in the log.
        mismatch_min_s: shortest run of a received mode differing from ``mode_ref`` that
            is evidence, s (a mode command reaches a vehicle with some latency: a shorter
            run is counted as tolerated, not reported).
        stale_min_s: shortest run of one unchanged message, s.
        seq_jump_tolerance: a sequence step larger than the sender's usual rate predicts
            by more than this many numbers is a jump.
        max_events_per_kind: per vehicle and kind; the rest are counted in one
            ``truncated`` event.
    """

    repeat_min_s: float = 1.0
    repeat_min_distinct: int = 3
    repeat_resolution: float = 1e-6
    repeat_min_bits: float = 24.0
    stop_min_s: float = 1.0
    stop_interval_factor: float = 3.0
    stop_false_rate: float = 0.01
    mismatch_min_s: float = 0.5
    stale_min_s: float = 2.0
    seq_jump_tolerance: int = 5
    max_events_per_kind: int = 50

    def to_json(self) -> dict[str, Any]:
        return {
            "repeat_min_s": self.repeat_min_s, "repeat_min_distinct": self.repeat_min_distinct,
            "repeat_resolution": self.repeat_resolution, "repeat_min_bits": self.repeat_min_bits,
            "stop_min_s": self.stop_min_s, "stop_interval_factor": self.stop_interval_factor,
            "stop_false_rate": self.stop_false_rate, "mismatch_min_s": self.mismatch_min_s,
            "stale_min_s": self.stale_min_s, "seq_jump_tolerance": self.seq_jump_tolerance,
            "max_events_per_kind": self.max_events_per_kind,
        }


@dataclass
class VehicleRows:
    """One vehicle's rows as arrays (nulls as NaN), in time order."""

    index: int
    t_ns: np.ndarray
    row: np.ndarray
    cols: dict[str, np.ndarray]


class RuleContext:
    """What every rule needs: file, trace start, topics, mode names, options."""

    def __init__(self, trace: Trace, file: str | None, mode_names: dict[int, str], options: EvidenceOptions):
        self.file = file
        self.t0 = trace.t0_ns
        self.mode_names = mode_names
        self.options = options
        #: rule -> runs below its tolerance (latency, the log's own loss, chance repeats).
        self.tolerated: dict[str, int] = {}
        payload = payload_of(trace.meta)
        #: The received V2V value the rules read: the control ``v2v_u_rx_mps2``, or the column of
        #: the payload the log carries (acceleration, speed command).
        self.v2v = payload["column"] if payload["column"] in trace.frame.columns else "v2v_u_rx_mps2"
        self.topics: dict[str, str] = {}
        for rec in trace.meta.get("provenance") or []:
            tm = rec.get("topic_map") if isinstance(rec, dict) else None
            if isinstance(tm, dict) and isinstance(tm.get("topics"), dict):
                self.topics = {str(k): str(v) for k, v in tm["topics"].items()}
                break

    def src(self, columns: list[str], row: int | None, vehicle: int | None) -> dict[str, Any]:
        kind = COLUMN_TOPIC_KIND.get(columns[0], "v2v_rx" if columns[0] == self.v2v else None)
        topic = self.topics.get(kind or "") or None
        if topic and "{index}" in topic:
            topic = topic.replace("{index}", str(vehicle)) if vehicle is not None else None
        return source("trace", self.file, columns, row, topic)

    def mode(self, m: float) -> str:
        k = int(m)
        name = self.mode_names.get(k)
        return f"{k} ({name})" if name else str(k)

    def end(self, veh: VehicleRows, e: int) -> int | None:
        return int(veh.t_ns[e]) if e < veh.t_ns.size else None

    def tolerate(self, rule: str) -> None:
        """Count one run that stayed below ``rule``'s tolerance."""
        self.tolerated[rule] = self.tolerated.get(rule, 0) + 1


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True as ``[(start, end_exclusive)]``."""
    if mask.size == 0 or not mask.any():
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist(), strict=True))


def keyed_runs(mask: np.ndarray, key: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True over which ``key`` stays the same."""
    out: list[tuple[int, int]] = []
    for s, e in runs(mask):
        cut = np.nonzero(key[s + 1:e] != key[s:e - 1])[0] + s + 1
        bounds = [s, *cut.tolist(), e]
        out.extend(zip(bounds[:-1], bounds[1:], strict=True))
    return out


def forward_fill(x: np.ndarray) -> np.ndarray:
    """NaN replaced by the last non-NaN value before it (NaN before the first)."""
    ok = ~np.isnan(x)
    idx = np.where(ok, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    out[: int(np.argmax(ok)) if ok.any() else x.size] = np.nan
    return out


def vehicle_rows(trace: Trace, v2v_column: str = "v2v_u_rx_mps2") -> list[VehicleRows]:
    names = [v2v_column, "v2i_mode_rx", "mode_ref", "v2v_seq", "v2v_sender"]
    present = [c for c in names if c in trace.frame.columns]
    frame = trace.frame.select("vehicle", "t_ns", *present).with_row_index("row")  # only what is read
    out = []
    for rows in frame.partition_by("vehicle", maintain_order=True):
        cols = {c: rows[c].cast(pl.Float64).fill_null(np.nan).to_numpy() for c in present}
        out.append(VehicleRows(int(rows["vehicle"][0]), rows["t_ns"].to_numpy(), rows["row"].to_numpy(), cols))
    return sorted(out, key=lambda v: v.index)
