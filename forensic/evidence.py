"""Corroborating evidence read directly from a trace's recorded columns.

Not the observer bank's analysis: plain facts about what each vehicle recorded, which an
investigator can check by reading the cited rows (docs/reports.md lists the rules):

- ``mode_rx_mismatch``: the mode received (``v2i_mode_rx``, held between messages) differs
  from the infrastructure's authoritative ``mode_ref``;
- ``v2v_repeat``: a run of received V2V values (``v2v_u_rx_mps2``) repeats, bit for bit, a
  run received earlier;
- ``v2v_seq_back`` / ``v2v_seq_jump``: the V2V sequence number (``v2v_seq``) goes back, or
  jumps ahead of the sender's usual rate;
- ``v2v_stopped`` / ``v2i_stopped``: messages stop arriving (null runs after the first
  message);
- ``v2v_stale``: messages keep arriving but stop updating (the same message again);
- ``v2v_sender_mismatch``: the V2V sender (``v2v_sender``) is not the predecessor;
- ``mode_change``: the authoritative ``mode_ref`` changes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from forensic.events import fmt_s, make_event
from forensic.evidence_context import (
    COLUMN_TOPIC_KIND,
    EvidenceOptions,
    RuleContext,
    VehicleRows,
    forward_fill,
    keyed_runs,
    runs,
    vehicle_rows,
)
from forensic.evidence_rules import (
    mode_changes,
    mode_mismatch,
    repeats,
    sender_mismatch,
    sequence,
    stale,
    stopped,
)
from forensic.trace import Trace

__all__ = [
    "COLUMN_TOPIC_KIND", "EvidenceOptions", "forward_fill", "keyed_runs", "log_evidence", "mode_changes",
    "mode_mismatch", "repeats", "runs", "sender_mismatch", "sequence", "stale", "stopped",
]


def log_evidence(trace: Trace, file: str | None, mode_names: dict[int, str],
                 options: EvidenceOptions | None = None) -> tuple[dict[int, list[dict[str, Any]]], list[str]]:
    """Corroborating events per vehicle, and notes on checks that could not run.

    Args:
        trace: the trace the findings were computed from.
        file: its path, cited in each event's source.
        mode_names: mode index -> name (from the model).
        options: rule thresholds.

    Returns:
        ``({vehicle index: [event, ...]}, [note, ...])``; events are not yet sorted.
    """
    ctx = RuleContext(trace, file, mode_names, options or EvidenceOptions())
    vehicles = vehicle_rows(trace, ctx.v2v)
    notes = []
    has_seq = "v2v_seq" in trace.frame.columns
    has_sender = "v2v_sender" in trace.frame.columns
    followers = [v for v in vehicles if v.index > 0]
    if not any((~np.isnan(v.cols[ctx.v2v])).any() for v in followers):
        notes.append(f"no V2V messages ({ctx.v2v}) recorded: V2V checks not run")
    elif not has_seq:
        notes.append("no v2v_seq column in the trace: V2V sequence checks not run; "
                     "stale messages judged on values alone")
    if not any((~np.isnan(v.cols["v2i_mode_rx"])).any() for v in vehicles):
        notes.append("no V2I messages (v2i_mode_rx) recorded: mode-received checks not run")
    out: dict[int, list[dict[str, Any]]] = {}
    skipped_repeats = 0
    for veh in vehicles:
        events = mode_changes(ctx, veh) + mode_mismatch(ctx, veh) + stopped(ctx, veh, "v2i_mode_rx", "v2i_stopped")
        if veh.index > 0:
            events += stopped(ctx, veh, ctx.v2v, "v2v_stopped")
            events += stale(ctx, veh, has_seq)
            found, fresh = repeats(ctx, veh)
            events += found
            skipped_repeats += fresh
            if has_seq:
                events += sequence(ctx, veh)
            if has_sender:
                events += sender_mismatch(ctx, veh)
        out[veh.index] = _truncate(ctx, veh, events)
    reasons = {"mode_rx_mismatch": f"shorter than {ctx.options.mismatch_min_s:g} s (latency)",
               "v2v_stopped": "as long as the log's own message loss explains",
               "v2i_stopped": "as long as the log's own message loss explains",
               "v2v_repeat": f"carrying less than {ctx.options.repeat_min_bits:g} bits at the messages' "
                             "resolution (a chance repeat of a quantised signal)"}
    for rule, count in sorted(ctx.tolerated.items()):
        notes.append(f"{count} {rule} run(s) within tolerance, not reported: {reasons[rule]}")
    if skipped_repeats:
        notes.append(f"{skipped_repeats} runs of repeated V2V values carried new sequence numbers "
                     "(fresh messages with a repeating payload) and are not reported as repeats")
    return out, notes


def _truncate(ctx: RuleContext, veh: VehicleRows, events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    limit = ctx.options.max_events_per_kind
    kept: list[dict[str, Any]] = []
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for ev in events:
        by_kind.setdefault(ev["kind"], []).append(ev)
    for kind, evs in sorted(by_kind.items()):
        evs.sort(key=lambda e: e["t_ns"])
        kept.extend(evs[:limit])
        if len(evs) > limit:
            first = evs[limit]
            kept.append(make_event(
                "truncated", first["t_ns"], ctx.t0, veh.index,
                f"{len(evs) - limit} more {kind} events from {fmt_s(first['t_s'])} omitted (limit {limit})",
                first["source"], {"kind": kind, "omitted": len(evs) - limit}))
    return kept
