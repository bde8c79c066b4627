"""Collected V2X log messages -> one common trace (docs/v2x-log-convention.md, "Mapping").

Each vehicle state message becomes one row. A received V2V or V2I message belongs to the
receiver's first sample at or after its stamp (the interval ``(t_{k-1}, t_k]``); when several
fall in one interval the last one is the row's value and the others are counted
``superseded``. ``mode_ref`` is the infrastructure's latest mode at or before the sample.
Every message read is either kept or rejected with a counted reason and a located warning,
so that ``read = kept + sum(rejected)`` holds per input.
"""

from __future__ import annotations

from typing import Any

import polars as pl

from forensic.errors import ForensicError, IngestError
from forensic.model import PlatoonModel
from forensic.trace import PLAUSIBLE_RANGES, Trace, conform, new_metadata, validate_frame
from forensic.trace_values import scalar_int
from ingest.v2x_common import FIELDS, Collector

_RANGES = {name: (low, high, unit) for name, low, high, unit in PLAUSIBLE_RANGES}
_INT16 = (-32768, 32767)
_MESSAGES = {
    "nan": "NaN or null value",
    "impossible_value": "impossible value",
    "unknown_vehicle": "vehicle not in the platoon",
    "vehicle_id_mismatch": "vehicle id differs from the platoon's",
    "non_monotonic_time": "stamp earlier than the vehicle's previous sample",
    "duplicate": "duplicate of a message already kept",
    "superseded": "a later message in the same sample is used",
    "outside_samples": "after the receiver's last state sample",
}
Check = tuple[str, pl.Expr, pl.Expr]


def _frame(col: Collector, kind: str) -> pl.DataFrame:
    """The collected rows of one kind with explicit dtypes and an arrival ``order``."""
    rows = col.rows[kind]
    dtypes: dict[str, pl.DataType] = {
        "stamp": pl.Int64(), "vehicle": pl.Int64(), "receiver": pl.Int64(), "sender": pl.Int64(),
        "seq": pl.Int64(), "mode": pl.Int64(), "vehicle_id": pl.String(), "file": pl.Int64(),
        "msg": pl.Int64(), "topic": pl.String(), "where": pl.String(),
    }
    data = {}
    for name, values in rows.items():
        data[name] = pl.Series(name, values, dtype=dtypes.get(name, pl.Float64()))
    return pl.DataFrame(data).with_row_index("order").rename({"stamp": "t_ns"})


def _range(name: str, column: str | None = None) -> Check:
    low, high, unit = _RANGES[name]
    c = pl.col(column or name)
    return ("impossible_value", c.is_infinite() | (c < low) | (c > high),
            pl.format(f"{column or name} = {{}} is outside the plausible range [{low:g}, {high:g}] {unit}", c))


def _nan(name: str, when: pl.Expr | None = None) -> Check:
    c = pl.col(name)
    bad = c.is_null() | c.is_nan()
    return ("nan", bad if when is None else when & bad, pl.lit(f"{name} is NaN or null"))


def _null(name: str) -> Check:
    return ("nan", pl.col(name).is_null(), pl.lit(f"{name} is null"))


def _int16(name: str, allow_null: bool = False) -> Check:
    c = pl.col(name)
    bad = (c < _INT16[0]) | (c > _INT16[1])
    return ("impossible_value", bad & c.is_not_null() if allow_null else bad,
            pl.format(f"{name} = {{}} does not fit int16", c))


def _stamp() -> Check:
    return ("impossible_value", pl.col("t_ns") < 0, pl.format("stamp {} ns is negative", pl.col("t_ns")))


def _apply(df: pl.DataFrame, checks: list[Check]) -> pl.DataFrame:
    """Add ``reason`` and ``detail`` (null when kept) from the first failing check."""
    if not checks or df.height == 0:
        return df.with_columns(pl.lit(None, pl.String).alias("reason"), pl.lit(None, pl.String).alias("detail"))
    reason: Any = pl.when(checks[0][1]).then(pl.lit(checks[0][0]))
    detail: Any = pl.when(checks[0][1]).then(checks[0][2])
    for r, bad, d in checks[1:]:
        reason = reason.when(bad).then(pl.lit(r))
        detail = detail.when(bad).then(d)
    return df.with_columns(reason.otherwise(None).alias("reason"), detail.otherwise(None).alias("detail"))


class _Accounts:
    """Rejected rows per file and reason, with warnings; kept counts per file."""

    def __init__(self, col: Collector) -> None:
        self.col = col
        self.kept = [0] * len(col.files)

    def reject(self, df: pl.DataFrame) -> None:
        """Count rows whose ``reason`` is set, and warn once per (file, topic, reason)."""
        bad = df.filter(pl.col("reason").is_not_null())
        if bad.height == 0:
            return
        groups = bad.sort("order").group_by(["file", "topic", "reason"], maintain_order=True).agg(
            pl.len().alias("n"), pl.col("msg").first(), pl.col("where").first(), pl.col("detail").first()
        )
        for g in groups.iter_rows(named=True):
            rec = self.col.files[g["file"]]
            rec.rejected[g["reason"]] += g["n"]
            loc = f"topic {g['topic']}, message {g['msg']}" + (f", {g['where']}" if g["where"] else "")
            text = f"{_MESSAGES[g['reason']]}: {g['detail'] or g['reason']}; message rejected"
            if g["n"] > 1:
                text += f" (first of {g['n']})"
            self.col.warnings.add(str(rec.path), loc, text, key=f"{g['topic']}|{g['reason']}", count=g["n"])

    def keep(self, df: pl.DataFrame) -> None:
        for file, n in df.group_by("file").len().iter_rows():
            self.kept[file] += n


def _meta(col: Collector, acc: _Accounts) -> tuple[list[str] | None, dict[str, Any] | None, str | None]:
    """The platoon description: the first valid ``/platoon/meta`` message.

    Returns:
        ``(vehicle ids, model JSON, V2V loss policy)``; each None when not given.
    """
    rows = col.rows["meta"]
    n = len(rows["file"])
    chosen: tuple[list[str] | None, dict[str, Any] | None, str | None] | None = None
    chosen_raw: tuple[Any, ...] | None = None
    for k in range(n):
        file, topic, msg, where = rows["file"][k], rows["topic"][k], rows["msg"][k], rows["where"][k]
        path = str(col.files[file].path)
        loc = f"topic {topic}, message {msg}" + (f", {where}" if where else "")
        raw = tuple(rows[name][k] for name in FIELDS["meta"])
        if chosen is not None:
            reason = "duplicate" if raw == chosen_raw else "superseded"
            col.files[file].rejected[reason] += 1
            if reason == "superseded":
                col.warnings.add(path, loc, "platoon description differs from the first one; the first is used",
                                 key=f"{topic}|superseded")
            continue
        values = dict(zip(FIELDS["meta"], raw, strict=True))
        ids, model, problem = _parse_meta(values)
        policy = _loss_policy(values.get("v2v_loss_policy"), col, path, loc)
        if problem and ids is None and model is None and policy is None:
            col.files[file].rejected["impossible_value"] += 1
            col.warnings.add(path, loc, f"platoon description rejected: {problem}", key=f"{topic}|impossible_value")
            continue
        if problem:
            col.warnings.add(path, loc, f"platoon description: {problem}")
        chosen, chosen_raw = (ids, model, policy), raw
        acc.kept[file] += 1
    return chosen if chosen is not None else (None, None, None)


#: V2V loss policies a controller may follow (docs/trace-format.md); others are kept as recorded.
KNOWN_LOSS_POLICIES = ("hold", "drop")


def _loss_policy(value: Any, col: Collector, path: str, loc: str) -> str | None:
    """The log's ``v2v_loss_policy``, kept as recorded (None when absent or empty)."""
    if value is None or not str(value).strip():
        return None
    text = str(value).strip()
    if len(text) > 64:
        col.warnings.add(path, loc, f"v2v_loss_policy of {len(text)} characters ignored (not a policy name)")
        return None
    if text not in KNOWN_LOSS_POLICIES:
        col.warnings.add(path, loc, f"v2v_loss_policy {text!r} is not one of {', '.join(KNOWN_LOSS_POLICIES)}; "
                                    "kept as recorded")
    return text


def _parse_meta(m: dict[str, Any]) -> tuple[list[str] | None, dict[str, Any] | None, str]:
    """``(vehicle ids, model JSON, problem)`` from the meta values; parts may be None."""
    ids = m["vehicle_ids"] or None
    problem = ""
    if ids is not None and len(set(ids)) != len(ids):
        ids, problem = None, "vehicle_ids are not unique; ignored"
    index = m["mode_index"] or []
    if not index:
        return ids, None, problem or ""
    names, gains, headway = m["mode_name"] or [], m["mode_gains"] or [], m["mode_time_headway_s"] or []
    scalars = [m["engine_time_constant_s"], m["standstill_m"], m["vehicle_length_m"]]
    if len(names) != len(index) or len(headway) != len(index) or len(gains) != 3 * len(index):
        return ids, None, problem + "mode table arrays have inconsistent lengths; model ignored"
    if any(v is None or v != v for v in scalars):
        return ids, None, problem + "model parameters are not known (NaN); model ignored"
    model = {
        "modes": [{"index": index[j], "name": names[j], "gains": gains[3 * j:3 * j + 3],
                   "time_headway_s": headway[j]} for j in range(len(index))],
        "engine_time_constant_s": scalars[0], "standstill_m": scalars[1], "vehicle_length_m": scalars[2],
    }
    try:
        return ids, PlatoonModel.from_json(model).to_json(), problem
    except (ForensicError, TypeError, ValueError) as err:
        return ids, None, problem + f"invalid model ({err}); ignored"


def _file_rank(st: pl.DataFrame, n_files: int) -> pl.DataFrame:
    """Files ordered by their first state stamp (split recordings given in any order)."""
    first = st.group_by("file").agg(pl.col("t_ns").min().alias("t_first"))
    order = first.join(pl.DataFrame({"file": list(range(n_files))}, schema={"file": pl.Int64}), on="file", how="right")
    order = order.sort(["t_first", "file"], nulls_last=True).with_row_index("rank")
    return order.select("file", pl.col("rank").cast(pl.Int64))


def _states(col: Collector, acc: _Accounts, meta_ids: list[str] | None) -> tuple[pl.DataFrame, list[str]]:
    st = _frame(col, "state")
    st = st.with_columns(pl.when(pl.col("vehicle") == 0).then(None).otherwise(pl.col("gap_m")).alias("gap_m"))
    follower = pl.col("vehicle") > 0
    checks: list[Check] = [
        _null("vehicle"), _nan("pos_m"), _nan("speed_mps"), _nan("accel_mps2"), _nan("gap_m", follower),
        _stamp(), _int16("vehicle"),
        ("impossible_value", pl.col("vehicle") < 0, pl.format("vehicle index {} is negative", pl.col("vehicle"))),
        ("impossible_value", pl.col("pos_m").is_infinite(), pl.lit("pos_m is infinite")),
        _range("speed_mps"), _range("accel_mps2"),
    ]
    low, high, unit = _RANGES["gap_m"]
    gap = pl.col("gap_m")
    checks.append(("impossible_value", follower & (gap.is_infinite() | (gap < low) | (gap > high)),
                   pl.format(f"gap_m = {{}} is outside the plausible range [{low:g}, {high:g}] {unit}", gap)))
    if meta_ids is not None:
        ids = pl.DataFrame({"vehicle": list(range(len(meta_ids))), "meta_id": meta_ids},
                           schema={"vehicle": pl.Int64, "meta_id": pl.String})
        st = st.join(ids, on="vehicle", how="left", maintain_order="left")
        checks.append(("unknown_vehicle", pl.col("meta_id").is_null(),
                       pl.format(f"vehicle index {{}} is not among the {len(meta_ids)} vehicles of the platoon "
                                 "description", pl.col("vehicle"))))
        checks.append(("vehicle_id_mismatch", pl.col("vehicle_id").is_not_null() & (pl.col("vehicle_id") != pl.col("meta_id")),
                       pl.format("vehicle {} has id {}, the platoon description says {}", pl.col("vehicle"),
                                 pl.col("vehicle_id"), pl.col("meta_id"))))
        st = _apply(st, checks).with_columns(pl.col("vehicle_id").fill_null(pl.col("meta_id"))).drop("meta_id")
    else:
        st = _apply(st, checks)
        first = (st.filter(pl.col("reason").is_null() & pl.col("vehicle_id").is_not_null()).sort("order")
                 .group_by("vehicle").agg(pl.col("vehicle_id").first().alias("first_id")))
        st = st.join(first, on="vehicle", how="left", maintain_order="left")
        mismatch = pl.col("reason").is_null() & pl.col("vehicle_id").is_not_null() & (pl.col("vehicle_id") != pl.col("first_id"))
        st = st.with_columns(
            pl.when(mismatch).then(pl.lit("vehicle_id_mismatch")).otherwise(pl.col("reason")).alias("reason"),
            pl.when(mismatch).then(pl.format("vehicle {} has id {}, earlier messages say {}", pl.col("vehicle"),
                                             pl.col("vehicle_id"), pl.col("first_id"))).otherwise(pl.col("detail")).alias("detail"),
            pl.col("vehicle_id").fill_null(pl.col("first_id")).fill_null(pl.col("vehicle").cast(pl.String)),
        ).drop("first_id")
    ranks = _file_rank(st.filter(pl.col("reason").is_null()), len(col.files))
    st = st.join(ranks, on="file", how="left").sort(["vehicle", "t_ns", "rank", "order"], nulls_last=True)
    # States are put in stamp order whatever the file order (a recorder may write in arrival
    # order; split files may be given in any order): the stamp rules, not the position. A
    # second state of a vehicle at the same stamp is a duplicate (the first file, then the
    # first in the file, is kept).
    ok = st.filter(pl.col("reason").is_null())
    copy = pl.int_range(pl.len()).over(["vehicle", "t_ns"])
    first_file = pl.col("file").first().over(["vehicle", "t_ns"])
    ok = ok.with_columns(
        pl.when(copy > 0).then(pl.lit("duplicate")).otherwise(None).alias("reason"),
        pl.when(copy > 0).then(
            pl.when(pl.col("file") == first_file).then(pl.format("second message at stamp {} ns", pl.col("t_ns")))
            .otherwise(pl.format("second message at stamp {} ns (another file)", pl.col("t_ns"))))
        .otherwise(None).alias("detail"),
    )
    acc.reject(st.filter(pl.col("reason").is_not_null()))
    acc.reject(ok)
    kept = ok.filter(pl.col("reason").is_null())
    acc.keep(kept)
    if kept.height == 0:
        raise IngestError(_nothing_kept(col))
    vehicles = kept["vehicle"].unique().sort().to_list()
    if vehicles != list(range(len(vehicles))):
        holes = sorted(set(range(max(vehicles) + 1)) - set(vehicles))
        raise IngestError(
            f"{_sources(col)}: no vehicle state kept for platoon index(es) {holes} (indices with states: "
            f"{vehicles}); the trace needs vehicles 0..n without holes"
        )
    ids_by_vehicle = kept.group_by("vehicle").agg(pl.col("vehicle_id").first()).sort("vehicle")["vehicle_id"].to_list()
    return kept.drop("reason", "detail"), ids_by_vehicle


def _sources(col: Collector) -> str:
    return ", ".join(str(f.path) for f in col.files)


def _nothing_kept(col: Collector) -> str:
    tm = col.topic_map
    decoded = len(col.rows["state"]["file"])
    reasons: dict[str, int] = {}
    for f in col.files:
        for r, n in f.rejected.items():
            reasons[r] = reasons.get(r, 0) + n
    first = "; ".join(f"{w['location']}: {w['message']}" for w in col.warnings.items[:3])
    others = sorted({t for f in col.files for t in f.other_topics})
    hint = f" Topics in the log: {', '.join(others[:12])}; map them with `topic_map`." if others else ""
    return (
        f"{_sources(col)}: no vehicle state kept from topic {tm.topics['state']!r} "
        f"({decoded} state messages decoded; rejected: {reasons or 'none'})."
        + (f" First problems: {first}." if first else "") + hint
    )


def _first_copies(df: pl.DataFrame, key: list[str]) -> pl.DataFrame:
    """Mark rows identical in ``key`` to an earlier one (file rank, then order) ``duplicate``."""
    df = df.sort(["rank", "order"]).with_columns(pl.int_range(pl.len()).over(key).alias("copy"))
    return df.with_columns(
        pl.when(pl.col("copy") > 0).then(pl.lit("duplicate")).otherwise(pl.col("reason")).alias("reason"),
        pl.when(pl.col("copy") > 0).then(pl.lit("same stamp and values as an earlier message"))
        .otherwise(pl.col("detail")).alias("detail"),
    ).drop("copy")


def _assign(rx: pl.DataFrame, samples: pl.DataFrame, key: list[str]) -> pl.DataFrame:
    """Give each received message its sample (``sample_t``), mark outside/duplicate/superseded.

    Identical copies (same receiver and ``key``) are ``duplicate`` (the first is kept); of
    the rest, the last message of each (receiver, sample) is kept, the others ``superseded``.
    """
    ok = _first_copies(rx.filter(pl.col("reason").is_null()), ["receiver", *key])
    copies = ok.filter(pl.col("reason").is_not_null())
    ok = ok.filter(pl.col("reason").is_null()).sort("t_ns")
    if ok.height == 0:
        return pl.concat([copies, ok], how="diagonal_relaxed").with_columns(pl.lit(None, pl.Int64).alias("sample_t"))
    ok = ok.join_asof(samples.sort("sample_t"), left_on="t_ns", right_on="sample_t", by_left="receiver",
                      by_right="vehicle", strategy="forward", check_sortedness=False)
    ok = ok.with_columns(
        pl.when(pl.col("sample_t").is_null()).then(pl.lit("outside_samples")).otherwise(None).alias("reason"),
        pl.when(pl.col("sample_t").is_null())
        .then(pl.format("received by vehicle {} at {} ns", pl.col("receiver"), pl.col("t_ns"))).otherwise(None).alias("detail"),
    )
    inside = ok.filter(pl.col("sample_t").is_not_null()).sort(["receiver", "sample_t", "t_ns", "rank", "order"])
    winners = inside.group_by(["receiver", "sample_t"]).agg(pl.col("order").last()).select("order", pl.lit(True).alias("win"))
    inside = inside.join(winners, on="order", how="left").with_columns(
        pl.when(pl.col("win")).then(None).otherwise(pl.lit("superseded")).alias("reason"),
        pl.when(pl.col("win")).then(None)
        .otherwise(pl.format("for vehicle {}'s sample at {} ns", pl.col("receiver"), pl.col("sample_t"))).alias("detail"),
    ).drop("win")
    return pl.concat([copies, ok.filter(pl.col("sample_t").is_null()), inside], how="diagonal_relaxed")


def _received(col: Collector, acc: _Accounts, kind: str, kept: pl.DataFrame, ranks: pl.DataFrame,
              modes: set[int] | None) -> pl.DataFrame:
    """Kept V2V or V2I receptions, one per (receiver, sample), with ``sample_t``."""
    rx = _frame(col, kind).join(ranks, on="file", how="left")
    vehicles = kept["vehicle"].unique().to_list()
    receiver = pl.col("receiver")
    checks: list[Check] = [_null("receiver"), _stamp(), _int16("receiver")]
    if kind == "v2v_rx":
        checks += [_nan("u_mps2"), _range("v2v_u_rx_mps2", "u_mps2"), _int16("sender", allow_null=True),
                   ("impossible_value", pl.col("sender") < 0, pl.format("sender index {} is negative", pl.col("sender"))),
                   ("unknown_vehicle", receiver == 0, pl.lit("receiver 0 is the leader, which has no predecessor"))]
        key = ["t_ns", "sender", "seq", "u_mps2"]
        rx = rx.with_columns(pl.when(pl.col("seq") < 0).then(None).otherwise(pl.col("seq")).alias("seq"))
    else:
        checks += [_null("mode"), _mode_check(modes)]
        key = ["t_ns", "mode"]
    checks.append(("unknown_vehicle", ~receiver.is_in(vehicles),
                   pl.format(f"receiver {{}} has no state messages (vehicles 0..{max(vehicles)})", receiver)))
    rx = _apply(rx, checks)
    samples = kept.select("vehicle", pl.col("t_ns").alias("sample_t"))
    assigned = _assign(rx, samples, key)
    acc.reject(rx)
    acc.reject(assigned)
    out = assigned.filter(pl.col("reason").is_null())
    acc.keep(out)
    return out


def _mode_check(modes: set[int] | None) -> Check:
    c = pl.col("mode")
    if modes:
        return ("impossible_value", ~c.is_in(sorted(modes)),
                pl.format(f"mode {{}} is not in the mode table {sorted(modes)} (possibly itself evidence)", c))
    return ("impossible_value", (c < 1) | (c > 127), pl.format("mode {} is not a mode index 1..127", c))


def _mode_ref(col: Collector, acc: _Accounts, kept: pl.DataFrame, ranks: pl.DataFrame,
              modes: set[int] | None) -> pl.DataFrame:
    """``mode_ref`` per state row: the infrastructure's latest mode at or before the sample.

    Null before the first broadcast (nothing is back-filled). Mode broadcasts are a state
    repeated by the infrastructure, so a repetition in one file is not a duplicate (the same
    broadcast in another file of an overlapping recording is). A broadcast is kept
    when a sample reads it or when it repeats the mode the next sample reads. It is
    ``superseded`` when another mode is broadcast at the same stamp (the last, in file
    order, wins) or when it announces a mode that a later broadcast replaced before any
    sample could read it (a change the trace cannot show: the warning says so), and
    ``outside_samples`` after the last sample.
    """
    md = _apply(_frame(col, "mode").join(ranks, on="file", how="left"), [_stamp(), _null("mode"), _mode_check(modes)])
    acc.reject(md)
    ok = md.filter(pl.col("reason").is_null()).sort(["t_ns", "rank", "order"])
    # The same broadcast in another file (overlapping recordings) is a duplicate; repeated
    # within one file it is the infrastructure repeating its state.
    other_file = pl.col("file") != pl.col("file").first().over(["t_ns", "mode"])
    ok = ok.with_columns(pl.when(other_file).then(pl.lit("duplicate")).otherwise(None).alias("reason"),
                         pl.when(other_file).then(pl.lit("same stamp and mode as a broadcast in another file"))
                         .otherwise(None).alias("detail"))
    acc.reject(ok)
    ok = ok.filter(pl.col("reason").is_null())
    last = ok.group_by("t_ns", maintain_order=True).agg(pl.col("order").last().alias("win"),
                                                        pl.col("mode").last().alias("win_mode"))
    ok = ok.join(last, on="t_ns", how="left")
    t_end = scalar_int(kept["t_ns"].max())
    rows = kept.select("vehicle", "t_ns").sort("t_ns")
    winners = ok.filter(pl.col("order") == pl.col("win")).select(pl.col("t_ns").alias("mode_t"), "order", "mode")
    rows = rows.join_asof(winners, left_on="t_ns", right_on="mode_t", strategy="backward", check_sortedness=False)
    used = set(rows["order"].drop_nulls().to_list())
    samples = rows.select(pl.col("t_ns").alias("sample_t"), pl.col("mode").alias("next_mode")).unique("sample_t").sort(
        "sample_t")
    ok = ok.sort("t_ns").join_asof(samples, left_on="t_ns", right_on="sample_t", strategy="forward",
                                   check_sortedness=False)
    ok = ok.with_columns(
        pl.when(pl.col("order").is_in(sorted(used))).then(None)
        .when(pl.col("mode") != pl.col("win_mode")).then(pl.lit("superseded"))
        .when(pl.col("t_ns") > t_end).then(pl.lit("outside_samples"))
        .when(pl.col("mode") == pl.col("next_mode")).then(None)
        .otherwise(pl.lit("superseded")).alias("reason"),
        pl.when(pl.col("mode") != pl.col("win_mode"))
        .then(pl.format("mode {} at {} ns conflicts with mode {} broadcast at the same stamp", pl.col("mode"),
                        pl.col("t_ns"), pl.col("win_mode")))
        .when(pl.col("t_ns") > t_end).then(pl.format("mode {} at {} ns", pl.col("mode"), pl.col("t_ns")))
        .otherwise(pl.format("mode {} at {} ns was replaced by mode {} before the next sample at {} ns: a change no "
                             "sample shows", pl.col("mode"), pl.col("t_ns"), pl.col("next_mode"),
                             pl.col("sample_t"))).alias("detail"),
    )
    acc.reject(ok)
    acc.keep(ok.filter(pl.col("reason").is_null()))
    return rows.select("vehicle", "t_ns", pl.col("mode").alias("mode_ref"))


def build_trace(col: Collector, records: list[dict[str, Any]]) -> Trace:
    """Assemble the collected messages into a validated trace.

    Args:
        col: the collector after every input was read.
        records: one provenance record per input (path, size, sha256, producer, options);
            rows, integrity and counts are added here.

    Raises:
        IngestError: no vehicle state kept, holes in the platoon numbering, or a trace that
            does not validate (names the inputs).
    """
    acc = _Accounts(col)
    meta_ids, model, policy = _meta(col, acc)
    modes = {m["index"] for m in model["modes"]} if model else None
    kept, ids = _states(col, acc, meta_ids)
    ranks = kept.select("file", "rank").unique()
    ranks = pl.DataFrame({"file": list(range(len(col.files)))}, schema={"file": pl.Int64}).join(
        ranks, on="file", how="left").with_columns(pl.col("rank").fill_null(len(col.files)))
    v2v = _received(col, acc, "v2v_rx", kept, ranks, modes)
    v2i = _received(col, acc, "v2i_rx", kept, ranks, modes)
    ref = _mode_ref(col, acc, kept, ranks, modes)
    frame = kept.select("t_ns", "vehicle", "vehicle_id", "pos_m", "speed_mps", "accel_mps2", "gap_m")
    frame = frame.join(
        v2v.select(pl.col("receiver").alias("vehicle"), pl.col("sample_t").alias("t_ns"),
                   pl.col("u_mps2").alias("v2v_u_rx_mps2"), pl.col("seq").alias("v2v_seq"),
                   pl.col("sender").alias("v2v_sender")),
        on=["vehicle", "t_ns"], how="left",
    ).join(
        v2i.select(pl.col("receiver").alias("vehicle"), pl.col("sample_t").alias("t_ns"),
                   pl.col("mode").alias("v2i_mode_rx")),
        on=["vehicle", "t_ns"], how="left",
    ).join(ref, on=["vehicle", "t_ns"], how="left")
    frame = conform(frame)
    where = _sources(col)
    try:
        validate_frame(frame, where)
    except ForensicError as err:
        raise IngestError(f"assembled trace does not validate: {err}") from None
    if meta_ids is not None and len(meta_ids) > len(ids):
        col.warnings.add(where, "topic " + col.topic_map.topics["meta"],
                         f"the platoon description lists {len(meta_ids)} vehicles, states were kept for {len(ids)}")
    provenance = []
    for k, (rec, base) in enumerate(zip(col.files, records, strict=True)):
        rejected = dict(sorted(rec.rejected.items()))
        entry = dict(base)
        entry["rows"] = {"read": rec.read, "kept": acc.kept[k], "rejected": rejected}
        entry["integrity"] = list(rec.integrity)
        entry["messages_other_topics"] = dict(sorted(rec.other_topics.items()))
        entry["messages_lost_to_damage"] = rec.lost
        entry["messages_lost_exact"] = rec.lost_exact
        entry["unread"] = list(rec.unread)
        entry["topic_map"] = col.topic_map.to_json()
        provenance.append(entry)
    meta = new_metadata(ids, model, provenance, warnings=col.warnings.items, attacks=None)
    meta["platoon"]["v2v_loss_policy"] = policy or "hold"
    meta["platoon"]["v2v_loss_policy_source"] = "log" if policy else "default: the log does not say"
    return Trace(frame, meta)
