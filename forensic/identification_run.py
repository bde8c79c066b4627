"""``forensic identify``: each follower's law from its logs, as a platoon model.

For every follower: its own and its predecessor's signals on the log's grid (the replay's
:func:`forensic.replay.trace_to_inputs`), the predecessor's control from the V2V payload
as the controller holds it (the last message received, for at most
:data:`forensic.identification.HOLD_S`; else recovered from its acceleration, ``u = a + Sigma
da/dt`` with the platoon model's ``Sigma``; the leader's ``u_0 = a_0``), cut into short
windows; outlier blocks rejected; the structure chosen by
held-out BIC; the chosen structure fitted on every kept block with Huber loss. The result is
a :class:`forensic.model.PlatoonModel` whose ``followers`` hold the identified laws (modes
the log never ran keep the base model's), plus an ``identification`` section.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from forensic import identification as idf
from forensic import identification_law as law
from forensic.errors import ConfigError, ModelError
from forensic.model import FollowerModel, PlatoonModel
from forensic.observer import BankInputs, recovered_control

#: Format name of the identification section.
IDENTIFICATION_FORMAT = "forensic.identification/1"


@dataclass
class LogSignals:
    """One log on its grid: the bank's inputs and a name for the report."""

    name: str
    inputs: BankInputs


def _follower_signals(x: Any, i: int) -> tuple[np.ndarray, ...]:
    """Follower ``i``'s logged signals of one log's bank inputs ``x``: ``(t, h, v, a, v_p,
    a_p, ok)`` (s, m, m/s, m/s^2, predecessor's m/s and m/s^2; ``ok`` where both vehicles'
    samples are valid and finite)."""
    t = np.asarray(x.t_s, dtype=float)
    h, v, a = x.gap_m[0, :, i], x.speed_mps[0, :, i], x.accel_mps2[0, :, i]
    vp, ap = x.speed_mps[0, :, i - 1], x.accel_mps2[0, :, i - 1]
    ok = x.valid[0, :, i] & x.valid[0, :, i - 1]
    ok &= np.isfinite(h) & np.isfinite(v) & np.isfinite(a) & np.isfinite(vp) & np.isfinite(ap)
    return t, h, v, a, vp, ap, ok


def _predecessor_control(x: Any, i: int, t: np.ndarray, ap: np.ndarray, ok: np.ndarray, base: PlatoonModel,
                         hold_s: float) -> np.ndarray:
    """(N,) the predecessor's control as follower ``i`` had it, m/s^2: the V2V payload held
    for ``hold_s`` s, else recovered from the predecessor's acceleration ``ap`` on ``ok``
    samples (the leader's acceleration itself for the first follower)."""
    if i == 1:
        up_rec = np.where(ok, ap, 0.0)
    else:
        up_rec = recovered_control(ap, t, base.for_follower(i - 1).engine_time_constant_s, ok)
    rx = held_payload(x.u_rx_mps2[0, :, i], t, hold_s)
    return np.where(np.isfinite(rx), rx, up_rec)


def follower_data(logs: Sequence[LogSignals], follower: int, base: PlatoonModel,
                  window_s: tuple[float, float] | None = None, gap_s: float = 1.0) -> idf.FitData:
    """The windows of follower ``follower`` (1-based) over every log.

    Raises:
        ModelError: the follower has no usable window.
    """
    steps = [float(np.median(np.diff(log.inputs.t_s))) for log in logs if log.inputs.t_s.size > 1]
    if not steps:
        raise ModelError(f"follower {follower}: the logs have fewer than two samples")
    spans = [float(log.inputs.t_s[-1] - log.inputs.t_s[0]) for log in logs if log.inputs.t_s.size > 1]
    window = window_length_s(sum(spans) if window_s is None else min(sum(spans), window_s[1] - window_s[0]))
    L = max(int(round(window / min(steps))) + 1, 3)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("y", "w", "start", "dt", "mode", "block", "t0", "t1", "log")}
    for li, log in enumerate(logs):
        x = log.inputs
        if x.gap_m.shape[2] <= follower:
            continue
        i = follower
        t, h, v, a, vp, ap, ok = _follower_signals(x, i)
        if window_s is not None:
            ok &= (t >= window_s[0]) & (t <= window_s[1])
        up = _predecessor_control(x, i, t, ap, ok, base, idf.HOLD_S)
        mode = np.asarray(x.mode)[0]
        start = ok.copy()
        start[1:] &= ~ok[:-1] | (np.diff(t) > gap_s) | (mode[1:] != mode[:-1])
        run = np.cumsum(start)
        span = float(t[ok][-1] - t[ok][0]) if ok.any() else 0.0
        half_width = start_half_width(a[ok])
        block_s = block_length_s(span)
        for r in np.unique(run[ok]):
            idx = np.flatnonzero(ok & (run == r))
            t_run0 = t[idx[0]]
            for k0 in range(0, idx.size - L + 1, L - 1):  # windows share their end samples
                sel = idx[k0:k0 + L]
                cols["y"].append(np.column_stack([h[sel], v[sel], a[sel]]))
                cols["w"].append(np.column_stack([vp[sel], ap[sel], up[sel], np.ones(L)]))
                cols["start"].append(local_start(t, (h, v, a), idx, k0, half_width)[None, :])
                cols["dt"].append(np.diff(t[sel]))
                cols["mode"].append(np.array([mode[sel[0]]]))
                cols["block"].append(np.array([[li, r, int((t[sel[0]] - t_run0) // block_s)]]))
                cols["t0"].append(np.array([t[sel[0]]]))
                cols["t1"].append(np.array([t[sel[-1]]]))
                cols["log"].append(np.array([li]))
    if not cols["y"]:
        raise ModelError(f"follower {follower}: no window of {idf.WINDOW_S:g} s with its own and its "
                         "predecessor's kinematics")
    dt = np.array(cols["dt"])
    dt_ms = np.round(dt * 1e3).astype(np.int64)  # step lengths tabulated to 1 ms
    uniq, dt_index = np.unique(dt_ms, return_inverse=True)
    _, block = np.unique(np.concatenate(cols["block"]), axis=0, return_inverse=True)  # (log, run, block)
    return idf.FitData(np.array(cols["y"]), np.array(cols["w"]), np.concatenate(cols["start"]),
                       dt_index.reshape(dt.shape), uniq / 1e3, np.concatenate(cols["mode"]).astype(np.int64),
                       block.reshape(-1).astype(np.int64), np.concatenate(cols["t0"]), np.concatenate(cols["t1"]),
                       np.concatenate(cols["log"]).astype(np.int64))


def law_data(logs: Sequence[LogSignals], follower: int, base: PlatoonModel,
             window_s: tuple[float, float] | None = None, gap_s: float = 1.0) -> law.LawData:
    """The logged signals of follower ``follower`` (1-based) over every log, for the law
    driven by them (:mod:`forensic.identification_law`): runs of contiguous samples in one
    mode, each counted after its burn-in, cut into blocks.

    Raises:
        ModelError: the follower has no run long enough.
    """
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("q", "rho", "dt", "start", "a", "use", "mode", "block",
                                                          "t", "log", "kin", "len")}
    for li, log in enumerate(logs):
        x = log.inputs
        if x.gap_m.shape[2] <= follower:
            continue
        i = follower
        t, h, v, a, vp, ap, ok = _follower_signals(x, i)
        # The controller holds the last message until the next one (a gap of any length): so
        # does the law here; only before the first message is the control recovered.
        up = _predecessor_control(x, i, t, ap, ok, base, math.inf)
        mode = np.asarray(x.mode)[0]
        inside = np.ones(t.size, dtype=bool) if window_s is None else (t >= window_s[0]) & (t <= window_s[1])
        ok &= inside
        start = ok.copy()
        start[1:] &= ~ok[:-1] | (np.diff(t) > gap_s) | (mode[1:] != mode[:-1])
        run = np.cumsum(start)
        smooth = start_half_width(a[ok]) > 0
        span = float(t[ok][-1] - t[ok][0]) if ok.any() else 0.0
        block_s = block_length_s(span)
        for r in np.unique(run[ok]):
            idx = np.flatnonzero(ok & (run == r))
            tt = t[idx]
            if idx.size < 3 or tt[-1] - tt[0] <= 2 * law.BURN_S:
                continue
            q = np.column_stack([h[idx], v[idx], a[idx], vp[idx], ap[idx], up[idx], np.ones(idx.size)])
            rho = law.step_changes(tt, q, smooth)
            cols["q"].append(q)
            cols["rho"].append(rho)
            cols["dt"].append(np.append(np.diff(tt), tt[1] - tt[0]))
            cols["start"].append(local_start(t, (h, v, a), idx, 0, idf.SMOOTH_S if smooth else 0.0)[None, 2:])
            cols["a"].append(a[idx])
            cols["use"].append(tt >= tt[0] + law.BURN_S)
            cols["mode"].append(np.full(idx.size, mode[idx[0]], dtype=np.int64))
            b = ((tt - tt[0]) // block_s).astype(np.int64)
            cols["block"].append(np.column_stack([np.full(idx.size, li), np.full(idx.size, r), b]))
            cols["t"].append(tt)
            cols["log"].append(np.full(idx.size, li, dtype=np.int64))
            cols["len"].append(np.array([idx.size]))
            for bb, est, se in zip(*law.kinematic_offsets(tt, v[idx], a[idx], b), strict=True):
                cols["kin"].append(np.array([[li, r, bb, est, 1.0 / se]]))
    if not cols["q"]:
        raise ModelError(f"follower {follower}: no run of more than {2 * law.BURN_S:g} s with its own and its "
                         "predecessor's kinematics")
    dt = np.concatenate(cols["dt"])
    uniq, dt_index = np.unique(np.round(dt * 1e3).astype(np.int64), return_inverse=True)  # tabulated to 1 ms
    triples = np.concatenate(cols["block"])
    kin = np.concatenate(cols["kin"]) if cols["kin"] else np.zeros((0, 5))
    if kin.shape[0] >= 3:
        # What the sensor noise does not explain (the process noise between speed and
        # acceleration, on a clean log all of it) shows as the blocks' spread.
        spread = idf.robust_scale(kin[:, 3])
        kin[:, 4] = np.minimum(kin[:, 4], 1.0 / spread)
    labels, block = np.unique(np.concatenate([triples, kin[:, :3].astype(np.int64)]), axis=0, return_inverse=True)
    block = block.reshape(-1)
    n = triples.shape[0]
    run0 = np.concatenate([[0], np.cumsum(np.concatenate(cols["len"]))[:-1]]).astype(np.int64)
    return law.LawData(np.concatenate(cols["q"]), np.concatenate(cols["rho"]), dt_index.reshape(-1).astype(np.int64),
                       uniq / 1e3, run0, np.concatenate(cols["start"]), np.concatenate(cols["a"]),
                       np.concatenate(cols["use"]), np.concatenate(cols["mode"]), block[:n].astype(np.int64),
                       np.concatenate(cols["t"]), np.concatenate(cols["log"]),
                       np.column_stack([block[n:], kin[:, 3], kin[:, 4]]) if kin.size else np.zeros((0, 3)))


def identification_grid(trace: Any) -> np.ndarray | None:
    """The log's nominal sample clock, when every vehicle samples on it: ``t0 + k P`` (ns)
    from a least-squares fit of every stamp against its sample count, if each stamp is
    within a quarter period of it; else None (the replay's grid). On a jittered log the
    replay's regular grid takes the median step as its period and drifts across the samples,
    so its values blend neighbouring readings; a controller acts on each reading."""
    frame = trace.frame.select("vehicle", "t_ns")
    stamps = [np.sort(rows["t_ns"].to_numpy()) for _, rows in frame.group_by("vehicle", maintain_order=True)]
    stamps = [s for s in stamps if s.size >= 3]
    if not stamps:
        return None
    P0 = float(np.median([np.median(np.diff(s)) for s in stamps]))
    if not P0 > 0:
        return None
    ref = min(int(s[0]) for s in stamps)
    ks = np.concatenate([np.round((s[0] - ref) / P0) + np.concatenate(
        [[0.0], np.cumsum(np.maximum(np.round(np.diff(s) / P0), 1.0))]) for s in stamps])
    tt = np.concatenate([(s - ref).astype(float) for s in stamps])
    P, c = np.polyfit(ks, tt, 1)
    if not (P > 0 and np.max(np.abs(tt - (P * ks + c))) <= 0.25 * P):
        return None
    return ref + np.round(c + np.arange(int(ks.max()) + 1) * P).astype(np.int64)


def held_payload(rx: np.ndarray, t: np.ndarray, hold_s: float) -> np.ndarray:
    """The V2V payload a controller uses: the last message received, held for at most
    ``hold_s`` (NaN where none was received within that time)."""
    have = np.isfinite(rx)
    last = np.maximum.accumulate(np.where(have, np.arange(rx.size), -1))
    out = np.where(last >= 0, rx[np.maximum(last, 0)], np.nan)
    stale = (last < 0) | (t - t[np.maximum(last, 0)] > hold_s + 1e-9)
    return np.where(stale, np.nan, out)


def start_half_width(accel: np.ndarray) -> float:
    """Half-width of the local fit of a window's start, s: :data:`SMOOTH_S
    <forensic.identification.SMOOTH_S>` when the acceleration carries white sensor noise
    (third differences' robust std / sqrt(20) above :data:`NOISY_ACCEL_MPS2
    <forensic.identification.NOISY_ACCEL_MPS2>`), else 0 (the raw sample and the central
    slope: on a clean log a wider fit only adds its own bias)."""
    if accel.size < 8:
        return 0.0
    noise = idf.robust_scale(np.diff(accel, 3)) / math.sqrt(20.0)
    return idf.SMOOTH_S if noise > idf.NOISY_ACCEL_MPS2 else 0.0


def local_start(t: np.ndarray, series: tuple[np.ndarray, ...], idx: np.ndarray, k0: int,
                half_width_s: float) -> np.ndarray:
    """``[h, v, a, da/dt]`` at sample ``idx[k0]`` from a local quadratic fit over the run's
    samples within ``half_width_s`` of it, and at least its two neighbours (sensor noise in
    the window's start biases the fit: errors in variables)."""
    j = idx[k0]
    reach = max(half_width_s, float(np.median(np.diff(t[idx]))) if idx.size > 1 else 0.0)
    near = idx[np.abs(t[idx] - t[j]) <= reach + 1e-9]
    dt = t[near] - t[j]
    X = np.column_stack([np.ones_like(dt), dt, dt**2]) if near.size >= 3 else np.column_stack([np.ones_like(dt), dt])
    if near.size < 2:
        return np.array([series[0][j], series[1][j], series[2][j], 0.0])
    coef = np.linalg.lstsq(X, np.column_stack([s[near] for s in series]), rcond=None)[0]
    return np.array([coef[0, 0], coef[0, 1], coef[0, 2], coef[1, 2]])


def window_length_s(span_s: float) -> float:
    """Windows of :data:`forensic.identification.WINDOW_S`, shorter on a short log (about
    24 windows, at least :data:`forensic.identification.MIN_WINDOW_S`)."""
    return min(idf.WINDOW_S, max(idf.MIN_WINDOW_S, span_s / 24))


def block_length_s(span_s: float) -> float:
    """Blocks of :data:`forensic.identification.BLOCK_S`, shorter on a short log (at
    least six blocks, each at least two windows long)."""
    return min(idf.BLOCK_S, max(2 * idf.WINDOW_S, span_s / 6))


def _blocks_report(data: Any, logs: Sequence[LogSignals], chosen: np.ndarray | None = None,
                   rms: dict[int, float] | None = None) -> list[dict[str, Any]]:
    out = []
    for b in np.unique(data.block if chosen is None else chosen):
        sel = data.block == b
        if not sel.any():
            continue
        row: dict[str, Any] = {"log": logs[int(data.log[sel][0])].name, "t0_s": round(float(data.t0_s[sel].min()), 3),
                               "t1_s": round(float(data.t1_s[sel].max()), 3), "windows": int(sel.sum())}
        if rms is not None:
            row["normalised_rms"] = round(rms[int(b)], 6)
        out.append(row)
    return out


def _interval(fit: idf.Fit, mode: int, name: str) -> dict[str, Any]:
    row = fit.interval(mode, name)
    return {"estimate": _r(row["estimate"]), "se": _r(row["se"]), "ci95": [_r(x) for x in row["ci95"]],
            "identified": row["identified"]}


def identify_follower(data: idf.FitData | law.LawData, logs: Sequence[LogSignals],
                      structures: Sequence[str] = idf.STRUCTURES) -> tuple[idf.Fit, dict[str, Any]]:
    """Rejection, structure choice and the final fit of one follower.

    Returns:
        ``(fit, report)``: the chosen structure's fit on the kept blocks and its JSON report.

    Raises:
        ModelError: too few windows.
    """
    by_law = isinstance(data, law.LawData)
    m: Any = law if by_law else idf
    scale: Any = law.channel_scale(data) if isinstance(data, law.LawData) else idf.channel_scales(data)
    huber = 1.345
    window = float(data.t1_s[0] - data.t0_s[0]) if data.n_windows else 0.0
    if np.unique(data.block).size >= 4:
        keep, rejected = m.reject_blocks(data, scale, huber)
    else:
        keep, rejected = np.ones(data.n_windows, dtype=bool), {}
    kept = data.subset(keep)
    scores: dict[str, dict[str, Any]] = {}
    fits: dict[str, idf.Fit] = {}
    for s in structures:
        try:
            fits[s] = m.fit_structure(kept, s, scale, huber, starts=2)
        except ModelError as err:
            scores[s] = {"bic": math.inf, "error": str(err)}
    held = True
    extra: dict[str, Any] = {}
    if by_law and fits:  # the errors' correlation time, from the fit with the most parameters
        widest = max(fits, key=lambda s: fits[s].k)
        extra["corr_samples"] = law.correlation_time(fits[widest].residual)
    for s in fits:
        try:
            scores[s] = m.heldout_bic(kept, s, scale, huber, fits[s].x, **extra)
        except ModelError:
            held = False  # a half too short for a structure: every structure on its own data
            break
    if not held:
        scores.update({s: m.insample_bic(kept, f) for s, f in fits.items()})
    best = min(structures, key=lambda s: (scores[s]["bic"], structures.index(s)))
    if not math.isfinite(scores[best]["bic"]):
        raise ModelError(f"no structure could be fitted on the held-out blocks: {scores[best].get('error')}")
    fit = fits[best]
    first = next(iter(fit.params))
    report = {
        "structure": best,
        "v2v_term": best in V2V_STRUCTURES,
        "law": LAW_KIND[best],
        "criterion": (f"BIC on held-out blocks (two-fold: even/odd blocks of up to {idf.BLOCK_S:g} s): "
                      "N log(RSS/n) + k log N, "
                      + ("n acceleration errors, N = n / their correlation time (samples), common to every structure"
                         if by_law else "N windows, n normalised residuals") + "; lowest wins") if held else
                     ("BIC in sample (the log is too short for two halves of every structure): "
                      "N log(RSS/n) + k log N, N windows, n normalised residuals; lowest wins"),
        "candidates": {s: {k: (_r(v) if isinstance(v, float) else v) for k, v in sc.items()}
                       for s, sc in scores.items()},
        "modes": {str(m): {k: _interval(fit, m, k) for k in p if k not in idf.SHARED and k != law.GAIN}
                  for m, p in fit.params.items()},
        "shared": {k: _interval(fit, first, k) for k in (*idf.SHARED, *((law.GAIN,) if by_law else ()))},
        "intervals": (f"95 %: estimate +- sqrt((t se)^2 + ({idf.SYSTEMATIC_REL:g} estimate)^2) (Student's t, "
                      f"{fit.clusters - 1} degrees of freedom; a systematic allowance of {idf.SYSTEMATIC_REL:.0%} of the "
                      "estimate), clipped to the search bounds; sandwich covariance of the Huber fit clustered by {idf.CLUSTER} "
                      f"({fit.clusters} clusters); identified: false where the interval is wider than "
                      f"+-{idf.IDENTIFIED_REL:g} x the estimate (and {idf.IDENTIFIED_RANGE:g} x the search range) "
                      "or the estimate sits at a bound"),
        "not_identified": not_identified(fit),
        "at_bound": at_bound(fit),
        "fit": _fit_quality(fit, kept, window, by_law),
        "segments_used": _blocks_report(kept, logs),
        "segments_rejected": _blocks_report(data, logs, np.array(sorted(rejected), dtype=np.int64), rejected),
    }
    return fit, report


def _fit_quality(fit: Any, kept: Any, window: float, by_law: bool) -> dict[str, Any]:
    """The report's ``fit``: residual std and scale, the units counted, whiteness."""
    if by_law:
        white = law.ljung_box(fit.residual)
        return {"residual_std": {"accel_mps2": _r(float(np.std(fit.residual)))},
                "free_run_std": {"accel_mps2": _r(float(np.std(law.free_run_error(fit, kept))))},
                "free_run_units": "measured acceleration minus the law's answer through the engine lag, the noise "
                                  "model's gain set to 0 (m/s^2): the fit error the judgement compares",
                "residual_scale": {"accel_mps2": _r(float(fit.scale))},
                "residual_units": "measured acceleration minus the engine lag's answer to the law's control, the law "
                                  "driven by the logged signals (m/s^2)",
                "windows": int(kept.n_windows), "units": "samples", "parameters": int(fit.k),
                "windows_per_mode": {str(m): int(np.sum(kept.mode[kept.use] == m)) for m in fit.params},
                "whiteness": {"test": "Ljung-Box on the acceleration error",
                              **{k: _r(v) if isinstance(v, float) else v for k, v in white.items()}}}
    return {"residual_std": {c: _r(float(np.std(fit.residual[..., j]))) for j, c in enumerate(idf.CHANNELS)},
            "residual_scale": {c: _r(float(fit.scale[j])) for j, c in enumerate(idf.CHANNELS)},
            "residual_units": "simulation error over a window from its measured start (m, m/s, m/s^2)",
            "windows": int(kept.n_windows), "window_s": round(window, 3), "parameters": int(fit.k),
            "windows_per_mode": {str(m): int(np.sum(kept.mode == m)) for m in fit.params},
            "whiteness": {"test": "Ljung-Box on the one-step increments of the acceleration error",
                          **{k: _r(v) if isinstance(v, float) else v
                             for k, v in idf.ljung_box(fit.residual[..., 2]).items()}}}


#: The identification methods, as the report states them.
METHODS = {
    "logged-inputs": "the law driven by the logged signals (own gap, speed and acceleration, the predecessor's speed "
                     "and acceleration, the V2V payload held), each run from its start with a burn-in of "
                     f"{law.BURN_S:g} s; its control through the engine lag against the measured acceleration; "
                     "accel_bias_mps2 pinned by the kinematics (mean acceleration against the change of speed, per block)",
    "output-error": "output error over short windows",
}
#: Structures whose law has a V2V term (the predecessor's control or acceleration, received).
V2V_STRUCTURES = ("cacc-u", "cacc-a")
#: What each structure's law is, as a report states it.
LAW_KIND = {"cacc-u": "a CACC law (V2V feed-forward of the predecessor's control)",
            "cacc-a": "a CACC law (V2V feed-forward of the predecessor's acceleration)",
            "acc": "not a CACC law: an ACC law, no V2V term",
            "human": "not a CACC law: linear car-following (a human driver), no V2V term"}


def not_identified(fit: idf.Fit) -> list[str]:
    """The parameters the report calls not identified (``"1.kdd"``; ``"standstill_m"``)."""
    first = next(iter(fit.params))
    return [name if name in idf.SHARED else f"{m}.{name}" for m, p in fit.params.items() for name in p
            if name != law.GAIN and not (name in idf.SHARED and m != first) and not fit.interval(m, name)["identified"]]


def at_bound(fit: idf.Fit) -> list[str]:
    """The parameters whose estimate sits at a bound of the search (``"1.T"``: mode 1's
    ``T``; ``"standstill_m"``: a shared one): not identified by the data, only limited."""
    out: list[str] = []
    first = next(iter(fit.params))
    for m, p in fit.params.items():
        for name, value in p.items():
            if name == law.GAIN or (name in idf.SHARED and m != first):
                continue
            lo, hi = idf.BOUNDS[name]
            if min(abs(value - lo), abs(value - hi)) <= 1e-6 * max(1.0, abs(hi - lo)):
                out.append(name if name in idf.SHARED else f"{m}.{name}")
    return out


def _r(x: float) -> float | None:
    """Rounded for a deterministic, readable JSON (None for a non-finite value)."""
    x = float(x)
    return round(x, 9) if math.isfinite(x) else None


def follower_model(fit: idf.Fit, base: PlatoonModel) -> FollowerModel:
    """The identified follower law (modes the fit did not see: ``base``'s, the follower's
    law before identification)."""
    modes = dict(base.modes)
    for m, p in fit.params.items():
        if m in modes:
            modes[m] = idf.driving_mode(fit.structure, m, p, modes[m].name)
    first = next(iter(fit.params.values()))
    return FollowerModel(modes, float(first["engine_time_constant_s"]), float(first["standstill_m"]))


def identify(logs: Sequence[LogSignals], base: PlatoonModel, followers: Sequence[int] | None = None,
             window_s: tuple[float, float] | None = None,
             structures: Sequence[str] = idf.STRUCTURES, method: str = "logged-inputs"
             ) -> tuple[PlatoonModel, dict[str, Any]]:
    """Identify the followers of a platoon from its logs.

    Args:
        logs: one or more logs of the same platoon (vehicles in the same order).
        base: the model whose laws are replaced (the logs' recorded model, or the paper's).
        followers: 1-based follower indices (default: every follower).
        window_s: only samples in ``[t0, t1]`` s from each log's first sample.
        structures: the candidate structures.
        method: ``logged-inputs`` (the law driven by the logged signals, its control through
            the engine lag compared with the measured acceleration:
            :mod:`forensic.identification_law`; right when the log holds what the
            controller read) or ``output-error`` (the law simulated over short windows
            from their measured start, driven by the predecessor only).

    Returns:
        ``(model, identification section)``.

    Raises:
        ConfigError: an unknown structure or follower; ModelError: a follower cannot be fitted.
    """
    if method not in METHODS:
        raise ConfigError(f"unknown identification method {method!r}; known: {', '.join(METHODS)}")
    unknown = sorted(set(structures) - set(idf.STRUCTURES))
    if unknown:
        raise ConfigError(f"unknown structure(s) {unknown}; known: {', '.join(idf.STRUCTURES)}")
    n = max(log.inputs.shape[2] for log in logs)
    wanted = list(range(1, n + 1)) if followers is None else sorted(set(followers))
    bad = [i for i in wanted if not 1 <= i <= n]
    if bad:
        raise ConfigError(f"follower(s) {bad} not in the platoon (followers 1..{n})")
    fitted: dict[int, FollowerModel] = dict(base.followers)
    reports: dict[str, Any] = {}
    for i in wanted:
        try:
            data = (law_data if method == "logged-inputs" else follower_data)(logs, i, base, window_s)
            fit, report = identify_follower(data, logs, structures)
        except ModelError as err:
            raise ModelError(f"follower {i}: {err}") from None
        fitted[i] = follower_model(fit, base.for_follower(i))
        reports[str(i)] = report
    model = replace(base, followers=fitted)
    section = {
        "format": IDENTIFICATION_FORMAT,
        "logs": [log.name for log in logs],
        "window_s": list(window_s) if window_s is not None else None,
        "method": METHODS[method] if method == "logged-inputs" else f"output error: the law simulated over windows of {idf.WINDOW_S:g} s (shorter on a short log) from their "
                  f"start (a local quadratic fit of the measurements over +-{idf.SMOOTH_S:g} s), driven by the measured "
                  "predecessor; [h, v, a] errors over their robust scales; accel_bias_mps2: the accelerometers' common "
                  "offset, which the law reads",
        "u_p": f"V2V payload as the controller holds it (the last message received, for at most {idf.HOLD_S:g} s), "
               "else recovered from the predecessor's acceleration "
               "(u = a + Sigma da/dt, the base model's Sigma; the leader: u_0 = a_0)",
        "robust": f"blocks (up to {idf.BLOCK_S:g} s, shorter on a short log) rejected at a robust z-score of the residual RMS > "
                  f"{idf.REJECT_Z:g} (and > 2x the median); Huber loss on the kept blocks",
        "structures": {"cacc-u": "CACC, u_p feed-forward, tau = T", "cacc-a": "CACC, a_p feed-forward, tau = T",
                       "acc": "ACC, no V2V term, kdd = 0, tau = T",
                       "human": f"linear car-following kp e + kd de/dt through the lag Sigma (tau = {idf.HUMAN_TAU_S:g} s)"},
        "followers": reports,
    }
    return model, section
