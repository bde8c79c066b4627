"""Sent-versus-received evidence (:mod:`forensic.sent_received`) as timeline events of the reports."""

from __future__ import annotations

from typing import Any

from forensic.events import make_event, source
from forensic.sent_received import sent_received_events
from forensic.trace import PAYLOAD_COLUMNS, Trace, payload_of


def sent_received(trace: Trace) -> dict[int, list[dict[str, Any]]]:
    """Per follower, one event per run of messages breaking a sent-versus-received rule.

    Each event's message cites the received message (file, topic, number, log time) and the
    copy the sender's log shows as sent; ``source`` is the trace row; ``evidence`` holds both
    citations and the numbers.
    """
    file = str(trace.path) if trace.path else None
    column = PAYLOAD_COLUMNS[payload_of(trace.meta)["kind"]]
    out: dict[int, list[dict[str, Any]]] = {}
    for vehicle, events in sent_received_events(trace).items():
        for ev in events:
            evidence = {**ev["evidence"], "received_at": ev["received"], "sent_at": ev["sent"]}
            src = source("trace", file, [column, "v2v_msg_key", "v2v_rx_ref", "v2v_sent_ref"], ev["row"])
            out.setdefault(vehicle, []).append(make_event(ev["rule"], ev["t_ns"], trace.t0_ns, vehicle, ev["message"],
                                                          src, evidence, ev["end_ns"]))
    return out
