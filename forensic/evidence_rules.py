"""The log-evidence rules (:mod:`forensic.evidence` lists them): each reads one vehicle's rows
and returns its events, counting on the context the runs it tolerated.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from forensic.events import fmt_s, fmt_v, make_event, round_s
from forensic.evidence_context import RuleContext, VehicleRows, forward_fill, keyed_runs, runs
from forensic.trace_values import NS_PER_S


def mode_changes(ctx: RuleContext, veh: VehicleRows) -> list[dict[str, Any]]:
    """``mode_change`` at each change of the authoritative ``mode_ref`` in the vehicle's rows."""
    ref = veh.cols["mode_ref"]
    k = np.nonzero(~np.isnan(ref))[0]
    if k.size < 2:
        return []
    vals = ref[k]
    change = np.nonzero(vals[1:] != vals[:-1])[0] + 1
    out = []
    for j in change.tolist():
        row = k[j]
        out.append(make_event(
            "mode_change", veh.t_ns[row], ctx.t0, veh.index,
            f"infrastructure mode changed from {ctx.mode(vals[j - 1])} to {ctx.mode(vals[j])}",
            ctx.src(["mode_ref"], int(veh.row[row]), veh.index),
            {"from_mode": int(vals[j - 1]), "to_mode": int(vals[j])}))
    return out


def mode_mismatch(ctx: RuleContext, veh: VehicleRows) -> list[dict[str, Any]]:
    """``mode_rx_mismatch`` runs: the mode held from the last V2I message != ``mode_ref``."""
    rx = veh.cols["v2i_mode_rx"]
    ref = forward_fill(veh.cols["mode_ref"])
    held = forward_fill(rx)
    ok = ~np.isnan(held) & ~np.isnan(ref)
    mism = ok & (np.nan_to_num(held) != np.nan_to_num(ref))
    key = np.nan_to_num(held) * 1000 + np.nan_to_num(ref)
    out = []
    t = veh.t_ns
    step_ns = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    for s, e in keyed_runs(mism, key):
        msgs = int((~np.isnan(rx[s:e])).sum())
        end_ns = ctx.end(veh, e)
        duration_ns = (end_ns if end_ns is not None else t[-1] + step_ns) - t[s]
        if duration_ns < ctx.options.mismatch_min_s * NS_PER_S:
            ctx.tolerate("mode_rx_mismatch")
            continue
        last = int(np.nonzero(~np.isnan(rx[: s + 1]))[0][-1])
        until = f"to {fmt_s((end_ns - ctx.t0) / NS_PER_S)}" if end_ns is not None else "to the end of the log"
        held_note = "" if last == s else f" (held from the message at {fmt_s((veh.t_ns[last] - ctx.t0) / NS_PER_S)})"
        out.append(make_event(
            "mode_rx_mismatch", veh.t_ns[s], ctx.t0, veh.index,
            f"mode received differs from mode_ref: received {ctx.mode(held[s])}{held_note}, authoritative "
            f"{ctx.mode(ref[s])}, from {fmt_s((veh.t_ns[s] - ctx.t0) / NS_PER_S)} {until} ({msgs} messages)",
            ctx.src(["v2i_mode_rx", "mode_ref"], int(veh.row[s]), veh.index),
            {"received_mode": int(held[s]), "mode_ref": int(ref[s]), "samples": e - s, "messages": msgs,
             "held_from_s": round_s((veh.t_ns[last] - ctx.t0) / NS_PER_S), "ongoing": end_ns is None,
             "duration_s": round_s(duration_ns / NS_PER_S)},
            end_ns))
    return out


def stopped(ctx: RuleContext, veh: VehicleRows, column: str, kind: str) -> list[dict[str, Any]]:
    """Silences after the first message longer than the stop rule (``v2v_stopped``, ``v2i_stopped``)."""
    x = veh.cols[column]
    present = ~np.isnan(x)
    if not present.any():
        return []
    t = veh.t_ns
    first = int(np.argmax(present))
    intervals = np.diff(t[present])
    median_ns = float(np.median(intervals)) if intervals.size else 0.0
    min_ns = max(ctx.options.stop_min_s * NS_PER_S, ctx.options.stop_interval_factor * median_ns)
    what = "V2V" if kind == "v2v_stopped" else "V2I"
    silences = [(s, e, (t[e] if e < t.size else t[-1]) - t[s - 1]) for s, e in runs(~present) if s > first]
    # Messages missed in each silence, in the sender's usual interval.
    missed = [max(0, int(round(sil / median_ns)) - 1) if median_ns > 0 else 0 for _, _, sil in silences]
    loss_runs = [m for m in missed if m > 0]
    out = []
    for (s, e, silence), m in zip(silences, missed, strict=True):
        if silence < min_ns:
            continue
        # The log's own loss process, without this silence: the chance that a lost message
        # is followed by another lost one (Gilbert-Elliott bad state), with a uniform prior.
        others = list(loss_runs)
        if m in others:  # a silence after a single message has no usual interval: m = 0
            others.remove(m)
        continuation = (sum(others) - len(others) + 1) / (sum(others) + 2)
        expected = (len(others) + 1) * continuation ** max(m - 1, 0)
        if expected >= ctx.options.stop_false_rate:
            ctx.tolerate(kind)
            continue
        resumed = e < t.size
        t_s = (t[s] - ctx.t0) / NS_PER_S
        until = f"until {fmt_s((t[e] - ctx.t0) / NS_PER_S)}" if resumed else "to the end of the log"
        ev: dict[str, Any] = {
            "last_message_s": round_s((t[s - 1] - ctx.t0) / NS_PER_S),
            "last_value": round_s(float(x[s - 1])),
            "missing_samples": e - s, "silence_s": round_s(silence / NS_PER_S), "ongoing": not resumed,
            "median_interval_s": round_s(median_ns / NS_PER_S), "missed_messages": m,
            "loss_runs_elsewhere": len(others), "burst_continuation": round_s(continuation),
            "expected_silences_this_long": float(f"{expected:.3g}"),
        }
        if kind == "v2v_stopped" and "v2v_seq" in veh.cols and not np.isnan(veh.cols["v2v_seq"][s - 1]):
            ev["last_seq"] = int(veh.cols["v2v_seq"][s - 1])
        out.append(make_event(
            kind, t[s], ctx.t0, veh.index,
            f"{what} messages stopped: no {column} from {fmt_s(t_s)} {until} ({e - s} samples, "
            f"{silence / NS_PER_S:.2f} s of silence); last message at {fmt_s(ev['last_message_s'])} "
            f"with {fmt_v(ev['last_value'])}",
            ctx.src([column], int(veh.row[s]), veh.index), ev, t[e] if resumed else None))
    return out


def stale(ctx: RuleContext, veh: VehicleRows, has_seq: bool) -> list[dict[str, Any]]:
    """``v2v_stale``: the same message (value and sequence number) received again and again.

    Without a sequence number, an unchanged value counts only when it is not exactly 0
    (a predecessor at standstill keeps sending 0).
    """
    x = veh.cols[ctx.v2v]
    p = np.nonzero(~np.isnan(x))[0]
    if p.size < 2:
        return []
    vals = x[p]
    same = vals[1:] == vals[:-1]
    if has_seq:
        seq = veh.cols["v2v_seq"][p]
        known = ~np.isnan(seq[1:]) & ~np.isnan(seq[:-1])
        same &= np.where(known, seq[1:] == seq[:-1], vals[1:] != 0.0)
    else:
        same &= vals[1:] != 0.0
    t = veh.t_ns
    out = []
    for a, b in runs(same):
        since, last = p[a], p[b]
        if t[last] - t[since] < ctx.options.stale_min_s * NS_PER_S:
            continue
        first_rep = p[a + 1]
        out.append(make_event(
            "v2v_stale", t[first_rep], ctx.t0, veh.index,
            f"V2V messages stopped updating: the message of {fmt_s((t[since] - ctx.t0) / NS_PER_S)} "
            f"(value {fmt_v(float(vals[a]))}) received again {b - a} times until "
            f"{fmt_s((t[last] - ctx.t0) / NS_PER_S)}",
            ctx.src([ctx.v2v, "v2v_seq"] if has_seq else [ctx.v2v], int(veh.row[first_rep]),
                    veh.index),
            {"value": round_s(float(vals[a])), "since_s": round_s((t[since] - ctx.t0) / NS_PER_S),
             "repeats": b - a}, t[last]))
    return out


def repeats(ctx: RuleContext, veh: VehicleRows) -> tuple[list[dict[str, Any]], int]:
    """``v2v_repeat``: runs of received V2V values that repeat an earlier run bit for bit.

    Every window of ``w`` consecutive messages (``w`` = ``repeat_min_s`` worth, at least 5)
    with at least ``repeat_min_distinct`` distinct values is looked up among the earlier
    windows; consecutive windows found earlier form one run. A run whose sequence numbers
    are all new (above every number received before it) carries fresh messages whose
    payload happens to repeat (a leader profile with a repeating pattern): it is counted
    in ``skipped`` and not reported.

    Returns:
        ``(events, skipped)``.
    """
    x = veh.cols[ctx.v2v]
    p = np.nonzero(~np.isnan(x))[0]
    t = veh.t_ns
    if p.size < 6:
        return [], 0
    dt = float(np.median(np.diff(t[p])))
    w = max(5, int(round(ctx.options.repeat_min_s * NS_PER_S / dt))) if dt > 0 else 5
    vals = np.ascontiguousarray(x[p])
    if vals.size <= w:
        return [], 0
    steps = np.abs(np.diff(vals))
    positive = steps[steps > 0]
    resolution = max(ctx.options.repeat_resolution, float(positive.min()) if positive.size else 0.0)
    win = np.lib.stride_tricks.sliding_window_view(vals, w)
    srt = np.sort(win, axis=1)
    distinct = 1 + (np.diff(srt, axis=1) > 0.5 * resolution).sum(axis=1)
    bits_per_step = np.log2(1.0 + steps / resolution)
    keys = np.ascontiguousarray(win).view(np.dtype((np.void, 8 * w))).ravel()
    _, first_idx, inverse = np.unique(keys, return_index=True, return_inverse=True)
    first_of = first_idx[inverse.ravel()]
    rep = (first_of < np.arange(first_of.size)) & (distinct >= ctx.options.repeat_min_distinct)
    seq = veh.cols.get("v2v_seq")
    out = []
    skipped = 0
    for a, b in runs(rep):
        start, last = p[a], p[b - 1 + w - 1]
        src0 = p[first_of[a]]
        bits = float(bits_per_step[a: b - 1 + w - 1].sum())
        if bits < ctx.options.repeat_min_bits:
            ctx.tolerate("v2v_repeat")
            continue
        if seq is not None:
            before, inside = seq[: start], seq[start: last + 1]
            known = before[~np.isnan(before)]
            if known.size and not np.isnan(inside).any() and inside.min() > known.max():
                skipped += 1
                continue
        lag_ns = int(t[start] - t[src0])
        run_ns = int(t[last] - t[start])
        earlier_end = min(int(t[start]), int(t[src0]) + run_ns)
        s_s = (t[start] - ctx.t0) / NS_PER_S
        out.append(make_event(
            "v2v_repeat", t[start], ctx.t0, veh.index,
            f"V2V messages repeat an earlier window: the {b - a + w - 1} values received "
            f"{fmt_s(s_s)} to {fmt_s((t[last] - ctx.t0) / NS_PER_S)} repeat those first received from "
            f"{fmt_s((t[src0] - ctx.t0) / NS_PER_S)} (lag {lag_ns / NS_PER_S:.2f} s)",
            ctx.src([ctx.v2v], int(veh.row[start]), veh.index),
            {"repeated_messages": b - a + w - 1, "window_messages": w, "lag_s": round_s(lag_ns / NS_PER_S),
             "earlier_start_s": round_s((t[src0] - ctx.t0) / NS_PER_S),
             "earlier_end_s": round_s((earlier_end - ctx.t0) / NS_PER_S),
             "earlier_row": int(veh.row[src0]), "resolution": float(f"{resolution:.6g}"),
             "information_bits": round(bits, 1)}, t[last]))
    return out, skipped


def sequence(ctx: RuleContext, veh: VehicleRows) -> list[dict[str, Any]]:
    """``v2v_seq_back`` where ``v2v_seq`` decreases; ``v2v_seq_jump`` where it leaps ahead."""
    seq = veh.cols["v2v_seq"]
    q = np.nonzero(~np.isnan(seq) & ~np.isnan(veh.cols[ctx.v2v]))[0]
    if q.size < 2:
        return []
    s = seq[q].astype(np.int64)
    t = veh.t_ns[q]
    d = np.diff(s)
    dt_s = np.diff(t) / NS_PER_S
    fwd = (d > 0) & (dt_s > 0)
    rate = float(np.median(d[fwd] / dt_s[fwd])) if fwd.any() else 0.0
    out = []
    for j in np.nonzero(d < 0)[0].tolist():
        k = q[j + 1]
        seen = np.nonzero(s[: j + 1] == s[j + 1])[0]
        when = (f"first received at {fmt_s((t[seen[0]] - ctx.t0) / NS_PER_S)}: the message repeats an earlier window"
                if seen.size else "not received before")
        out.append(make_event(
            "v2v_seq_back", veh.t_ns[k], ctx.t0, veh.index,
            f"V2V sequence number went back from {s[j]} to {s[j + 1]} ({when})",
            ctx.src(["v2v_seq"], int(veh.row[k]), veh.index),
            {"from_seq": int(s[j]), "to_seq": int(s[j + 1]),
             "first_received_s": round_s((t[seen[0]] - ctx.t0) / NS_PER_S) if seen.size else None}))
    tol = ctx.options.seq_jump_tolerance
    for j in np.nonzero(d > 0)[0].tolist():
        expected = rate * dt_s[j]
        if d[j] - expected <= tol:
            continue
        k = q[j + 1]
        out.append(make_event(
            "v2v_seq_jump", veh.t_ns[k], ctx.t0, veh.index,
            f"V2V sequence number jumped from {s[j]} to {s[j + 1]} (+{d[j]}) in {dt_s[j]:.2f} s; "
            f"the sender's usual rate predicts +{expected:.0f}",
            ctx.src(["v2v_seq"], int(veh.row[k]), veh.index),
            {"from_seq": int(s[j]), "to_seq": int(s[j + 1]), "expected_step": round_s(expected),
             "usual_rate_per_s": round_s(rate)}))
    return out


def sender_mismatch(ctx: RuleContext, veh: VehicleRows) -> list[dict[str, Any]]:
    """``v2v_sender_mismatch`` runs: V2V messages whose sender is not the predecessor."""
    snd = veh.cols["v2v_sender"]
    bad = ~np.isnan(snd) & (np.nan_to_num(snd, nan=-1.0) != veh.index - 1)
    out = []
    for s, e in keyed_runs(bad, np.nan_to_num(snd)):
        end_ns = ctx.end(veh, e)
        out.append(make_event(
            "v2v_sender_mismatch", veh.t_ns[s], ctx.t0, veh.index,
            f"V2V messages from vehicle {int(snd[s])}, not the predecessor {veh.index - 1}, "
            f"{e - s} samples from {fmt_s((veh.t_ns[s] - ctx.t0) / NS_PER_S)}",
            ctx.src(["v2v_sender"], int(veh.row[s]), veh.index),
            {"sender": int(snd[s]), "expected_sender": veh.index - 1, "samples": e - s}, end_ns))
    return out
