"""The log-evidence rules on tiny hand-built traces, with exact counts and times."""

from __future__ import annotations

import numpy as np
import polars as pl

from forensic.evidence import EvidenceOptions, forward_fill, keyed_runs, log_evidence, runs
from forensic.trace import Trace, conform, new_metadata

K = 100  # samples at 10 Hz: 10 s
NAMES = {1: "highway", 2: "urban"}


def tiny(u: np.ndarray, seq: np.ndarray | None = None, mode_rx: np.ndarray | None = None,
         mode_ref: np.ndarray | None = None, sender: np.ndarray | None = None) -> Trace:
    """A leader and one follower; the follower's V2X columns as given (NaN / -1 = null)."""
    t = np.arange(K, dtype=np.int64) * 100_000_000
    rows = {
        "t_ns": np.concatenate([t, t]),
        "vehicle": np.repeat(np.array([0, 1], dtype=np.int16), K),
        "vehicle_id": ["lead"] * K + ["f1"] * K,
        "pos_m": np.concatenate([np.arange(K) * 2.0 + 20.0, np.arange(K) * 2.0]),
        "speed_mps": np.full(2 * K, 20.0),
        "accel_mps2": np.zeros(2 * K),
        "gap_m": np.concatenate([np.full(K, np.nan), np.full(K, 15.5)]),
        "v2v_u_rx_mps2": np.concatenate([np.full(K, np.nan), u]),
        "v2i_mode_rx": np.concatenate([np.full(K, -1), np.ones(K) if mode_rx is None else mode_rx]),
        "mode_ref": np.concatenate([np.ones(K) if mode_ref is None else mode_ref] * 2),
    }
    if seq is not None:
        rows["v2v_seq"] = np.concatenate([np.full(K, -1), seq])
    if sender is not None:
        rows["v2v_sender"] = np.concatenate([np.full(K, -1), sender])
    frame = pl.DataFrame(rows).with_columns(
        pl.col("gap_m").fill_nan(None), pl.col("v2v_u_rx_mps2").fill_nan(None),
        *[pl.when(pl.col(c) < 0).then(None).otherwise(pl.col(c)).alias(c)
          for c in ("v2i_mode_rx", "v2v_seq", "v2v_sender") if c in rows],
    )
    return Trace(conform(frame), new_metadata(["lead", "f1"], None, []))


def signal(seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 0.5, K)


def kinds(events: list[dict], kind: str) -> list[dict]:
    return [e for e in events if e["kind"] == kind]


def evidence(trace: Trace, **opts: int) -> tuple[list[dict], list[str]]:
    found, notes = log_evidence(trace, "tiny.parquet", NAMES, EvidenceOptions(**opts))
    assert found[0] == [] or all(e["vehicle"] == 0 for e in found[0])
    return found[1], notes


def test_helpers() -> None:
    assert runs(np.array([0, 1, 1, 0, 1], dtype=bool)) == [(1, 3), (4, 5)]
    assert keyed_runs(np.array([1, 1, 1, 0], dtype=bool), np.array([5, 5, 6, 6])) == [(0, 2), (2, 3)]
    ff = forward_fill(np.array([np.nan, 1.0, np.nan, 2.0, np.nan]))
    assert np.isnan(ff[0]) and ff[1:].tolist() == [1.0, 1.0, 2.0, 2.0]


def test_clean_follower_has_no_evidence() -> None:
    events, notes = evidence(tiny(signal(), seq=np.arange(K), sender=np.zeros(K)))
    assert events == [] and notes == []


def test_messages_stopped() -> None:
    u, seq = signal(), np.arange(K)
    u[40:60] = np.nan
    seq[40:60] = -1
    u[80:84] = np.nan  # 0.5 s of silence: under stop_min_s
    seq[80:84] = -1
    events, _ = evidence(tiny(u, seq))
    (stop,) = kinds(events, "v2v_stopped")
    assert (stop["t_s"], stop["end_s"]) == (4.0, 6.0)
    assert stop["evidence"]["missing_samples"] == 20
    assert stop["evidence"]["silence_s"] == 2.1
    assert stop["evidence"]["last_seq"] == 39
    assert stop["source"] == {"role": "trace", "file": "tiny.parquet", "columns": ["v2v_u_rx_mps2"],
                              "row": K + 40, "topic": None}
    assert "messages stopped" in stop["message"]
    assert len(events) == 1


def test_replayed_window_and_sequence_going_back() -> None:
    u, seq = signal(), np.arange(K)
    u[70:] = u[10:40]
    seq[70:] = seq[10:40]
    events, _ = evidence(tiny(u, seq))
    (rep,) = kinds(events, "v2v_repeat")
    assert rep["t_s"] == 7.0 and rep["end_s"] == 9.9
    assert rep["evidence"]["lag_s"] == 6.0 and rep["evidence"]["earlier_start_s"] == 1.0
    assert rep["evidence"]["repeated_messages"] == 30
    assert "repeat an earlier window" in rep["message"]
    (back,) = kinds(events, "v2v_seq_back")
    assert back["t_s"] == 7.0
    assert (back["evidence"]["from_seq"], back["evidence"]["to_seq"]) == (69, 10)
    assert back["evidence"]["first_received_s"] == 1.0
    assert len(events) == 2


def test_fresh_sequence_numbers_make_a_repeated_payload_no_replay() -> None:
    u = signal()
    u[70:] = u[10:40]
    events, notes = evidence(tiny(u, np.arange(K)))
    assert events == []
    assert notes and "new sequence numbers" in notes[0]


def test_sequence_jump() -> None:
    seq = np.arange(K)
    seq[30:] += 20
    events, _ = evidence(tiny(signal(), seq))
    (jump,) = kinds(events, "v2v_seq_jump")
    assert jump["t_s"] == 3.0
    assert (jump["evidence"]["from_seq"], jump["evidence"]["to_seq"]) == (29, 50)
    assert len(events) == 1


def test_stale_messages() -> None:
    u, seq = signal(), np.arange(K)
    u[50:80] = 0.3
    seq[50:80] = 50
    events, _ = evidence(tiny(u, seq))
    (st,) = kinds(events, "v2v_stale")
    assert (st["t_s"], st["end_s"]) == (5.1, 7.9)
    assert st["evidence"] == {"repeats": 29, "since_s": 5.0, "value": 0.3}
    # The same value with fresh sequence numbers is a steady predecessor, not a stale link.
    events, _ = evidence(tiny(u, np.arange(K)))
    assert kinds(events, "v2v_stale") == []
    # Without sequence numbers a constant non-zero value counts, a constant 0 does not.
    assert len(kinds(evidence(tiny(u))[0], "v2v_stale")) == 1
    u[50:80] = 0.0
    assert kinds(evidence(tiny(u))[0], "v2v_stale") == []


def test_mode_received_differs_from_mode_ref() -> None:
    rx = np.ones(K)
    rx[20:50] = 2
    rx[50:60] = -1  # no V2I message: the vehicle holds urban
    ref = np.ones(K)
    ref[80:] = 2
    events, _ = evidence(tiny(signal(), np.arange(K), mode_rx=rx, mode_ref=ref))
    first, second = kinds(events, "mode_rx_mismatch")
    assert (first["t_s"], first["end_s"]) == (2.0, 6.0)
    assert first["evidence"]["received_mode"] == 2 and first["evidence"]["mode_ref"] == 1
    assert (first["evidence"]["samples"], first["evidence"]["messages"]) == (40, 30)
    assert "mode received differs from mode_ref: received 2 (urban), authoritative 1 (highway)" in first["message"]
    assert (second["t_s"], second["end_s"]) == (8.0, None)
    assert second["evidence"]["ongoing"] is True
    (change,) = kinds(events, "mode_change")
    assert change["t_s"] == 8.0 and change["evidence"] == {"from_mode": 1, "to_mode": 2}


def test_sender_mismatch() -> None:
    sender = np.zeros(K)
    sender[10:15] = 5
    events, _ = evidence(tiny(signal(), np.arange(K), sender=sender))
    (ev,) = kinds(events, "v2v_sender_mismatch")
    assert (ev["t_s"], ev["end_s"]) == (1.0, 1.5)
    assert ev["evidence"] == {"expected_sender": 0, "samples": 5, "sender": 5}


def test_events_beyond_the_limit_are_counted() -> None:
    seq = np.arange(K) + 100
    seq[1::2] -= 10  # goes back at every other sample: 50 times
    events, _ = evidence(tiny(signal(), seq), max_events_per_kind=3)
    assert len(kinds(events, "v2v_seq_back")) == 3
    (trunc,) = kinds(events, "truncated")
    assert trunc["evidence"] == {"kind": "v2v_seq_back", "omitted": 47}


def test_notes_when_columns_are_absent() -> None:
    u = np.full(K, np.nan)
    _, notes = evidence(tiny(u, mode_rx=np.full(K, -1)))
    assert any("no V2V messages" in n for n in notes)
    assert any("no V2I messages" in n for n in notes)
    _, notes = evidence(tiny(signal()))
    assert any("no v2v_seq column" in n for n in notes)


def test_silences_judged_against_the_logs_own_bursty_loss() -> None:
    """Bursts of 2-6 lost messages are this log's normal; 1.2 s of silence is explained by
    them, 4 s is not."""
    u = signal(3)
    for s in (5, 17, 33, 41, 52, 77, 88):
        u[s:s + 2 + s % 5] = np.nan
    u[60:72] = np.nan  # 1.2 s: longer than stop_min_s, but such a burst is likely here
    events, notes = evidence(tiny(u))
    assert kinds(events, "v2v_stopped") == []
    assert any("v2v_stopped run(s) within tolerance" in n for n in notes)
    u[20:60] = np.nan  # 4 s
    (stop,) = kinds(evidence(tiny(u))[0], "v2v_stopped")
    assert stop["t_s"] == 1.7  # the burst at 1.7 s runs into it
    assert stop["evidence"]["expected_silences_this_long"] < 0.01
    assert 0 < stop["evidence"]["burst_continuation"] < 1


def test_mode_received_late_by_latency_is_not_evidence() -> None:
    ref = np.ones(K)
    ref[50:] = 2
    rx = np.ones(K)
    rx[51:] = 2  # one sample late: 100 ms of latency
    events, notes = evidence(tiny(signal(), mode_rx=rx, mode_ref=ref))
    assert kinds(events, "mode_rx_mismatch") == []
    assert any("mode_rx_mismatch run(s) within tolerance" in n for n in notes)
    rx[51:60] = 1  # the old mode kept for 1 s after the switch
    (mis,) = kinds(evidence(tiny(signal(), mode_rx=rx, mode_ref=ref))[0], "mode_rx_mismatch")
    assert (mis["t_s"], mis["evidence"]["duration_s"]) == (5.0, 1.0)


def test_quantised_honest_messages_do_not_repeat_by_chance() -> None:
    """A slow signal quantised to 0.01 m/s^2 (BSM resolution) repeats short windows of
    values; that is no replay. A replayed stretch of a quantised, changing signal is."""
    slow = np.round(0.05 * np.sin(np.arange(K) * 2 * np.pi / 25), 2)
    events, notes = evidence(tiny(slow, seq=np.arange(K)), repeat_min_s=0.5)
    assert kinds(events, "v2v_repeat") == []
    busy = np.round(signal(5), 2)
    busy[60:90] = busy[10:40]
    (rep,) = kinds(evidence(tiny(busy), repeat_min_s=0.5)[0], "v2v_repeat")
    assert rep["t_s"] == 6.0 and rep["evidence"]["resolution"] == 0.01
    assert rep["evidence"]["information_bits"] >= 24
