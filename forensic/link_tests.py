"""The V2V link tests: each message received against what its sender did, and silences.

The equation error of :mod:`forensic.control_residual` weighs a follower's own acceleration
by ``c = 1 + T k_dd / Sigma`` (11 on the highway), so on a noisy log its noise is of the size
of a small V2V anomaly (0.16 m/s^2 per sample at the ``mid`` grade). A V2V attack has a
second, much quieter witness: the sender's own log. Two tests use it (issue 9):

- **Content** (``link_residual``): the control a follower received, ``u_rx``, against the
  control its predecessor applied, ``u_{i-1} = a_{i-1} + Sigma_{i-1} a_{i-1}'`` (the leader's
  ``u_0 = a_0``, paper), both through the same state-variable filter, so no derivative is
  taken numerically: ``l_i(t) = F[u_rx](t) - (F[a_{i-1}] + Sigma F'[a_{i-1}])(t - L)``
  (causal: an anomaly in what arrives shows when it arrives, never before).
  ``L`` is the latency (what the message's transport and the recorder's sampling add),
  estimated from the log: per link the shift in ``[0, max_latency_s]`` that makes ``l_i``
  least spread, and the median over the run's links for all of them. Honest messages give measurement noise of one accelerometer (no ``c``) and
  the slow disturbance; an FDI offset ``delta`` gives ``delta``; a replayed or forged
  message gives its difference to what the sender did. Missing messages are filled with the
  sender's recovered control (raw, ``a + Sigma da/dt``: it adds noise, not a bias; linear
  interpolation across a burst of losses bends the filtered signal by 0.1-0.2 m/s^2 at the
  ``mid`` grade); between messages of the link's own period (a 10 Hz link on a denser
  grid) the last one holds; silences longer than ``max_fill_s`` are not tested for content.
- **Outage**: the time since the link's last message, against the longest silence the
  log's own loss process makes possible at the false-alarm rate: the bursts of lost
  messages are geometric in length (Gilbert-Elliott), their tail (bursts of two or more
  messages: single losses also come from messages merged on one grid point) and rate
  estimated from the log's own short silences (under ``estimate_below_s``), the mean length
  at its upper 2-sigma bound, so a silence of ``m*`` messages has probability
  ``q^(m* - 2)`` per burst of two or more.

Both flag the vehicle that received the messages, on the V2V channel (an honest sender
under a V2I attack still sends what it does, so the content test stays quiet for a wrong
mode).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from forensic.link_kernel import latency_spreads, median_of, nan_to_num, since_last, spreads_of
from forensic.noise_estimation import json_float, nanmedian, upcrossing_threshold
from forensic.state_filter import StateVariableFilter

__all__ = ["LinkOptions", "LinkResult", "link_tests", "outage_threshold_messages"]


@dataclass(frozen=True)
class LinkOptions:
    """Settings of the V2V link tests.

    Attributes:
        content: run the content test (a share of the false-alarm rate).
        outage: run the outage test (a share of the false-alarm rate).
        max_latency_s: the largest link latency searched, s.
        latency_step_s: the latency search's resolution, s.
        max_fill_s: missing messages are filled with the sender's recovered control over
            silences up to this long; longer ones are not tested for content, s.
        min_deviation_mps2: the least content deviation called an attack, m/s^2 (on clean
            simulated drives the largest is 0.015 m/s^2; at ``mid`` 0.10-0.14).
        min_outage_s: the shortest silence called an attack, whatever the log's loss, s.
        estimate_below_s: silences up to this long estimate the log's loss process, s
            (longer ones are outages, not bursts).
    """

    content: bool = True
    outage: bool = True
    max_latency_s: float = 0.3
    latency_step_s: float = 0.01
    max_fill_s: float = 1.0
    min_deviation_mps2: float = 0.1
    min_outage_s: float = 1.0
    estimate_below_s: float = 5.0

    @property
    def tests(self) -> int:
        """How many tests run (each takes an equal share of the false-alarm rate)."""
        return int(self.content) + int(self.outage)

    def validate(self) -> list[str]:
        """Problems with the settings, as messages (empty when valid)."""
        bad = []
        for name in ("max_latency_s", "min_deviation_mps2", "min_outage_s", "max_fill_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad.append(f"link {name} must be >= 0, got {v!r}")
        for name in ("latency_step_s", "estimate_below_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad.append(f"link {name} must be > 0, got {v!r}")
        return bad

    def to_json(self) -> dict[str, Any]:
        return {"content": self.content, "outage": self.outage, "max_latency_s": self.max_latency_s,
                "latency_step_s": self.latency_step_s, "max_fill_s": self.max_fill_s,
                "min_deviation_mps2": self.min_deviation_mps2, "min_outage_s": self.min_outage_s,
                "estimate_below_s": self.estimate_below_s,
                "content_test": "F[u_rx](t) - F[a + Sigma a'](t - L) of the sender, over its threshold",
                "outage_test": "time since the last message over the log's longest likely burst of losses"}


@dataclass
class LinkResult:
    """The link tests of every follower, time first.

    Attributes:
        content_ratio: (K, B, n) ``|l| / j`` (NaN where not tested), or None (test off).
        outage_ratio: (K, B, n) silence over its threshold (NaN where not tested), or None.
        deviation_mps2: (K, B, n) ``l`` (NaN where not tested), or None.
        report: per run, the latencies, noise and thresholds (JSON-ready).
    """

    content_ratio: np.ndarray | None
    outage_ratio: np.ndarray | None
    deviation_mps2: np.ndarray | None
    report: list[dict[str, Any]]


def _shifted(x: np.ndarray, t: np.ndarray, lag_s: float) -> np.ndarray:
    """``x(t + lag_s)`` for (K, ...) series on the grid ``t``, linear between samples (NaN
    outside the grid)."""
    if lag_s == 0.0:
        return x
    q = t + lag_s
    j = np.searchsorted(t, q, side="right")
    inside = (j < t.size) & (q >= t[0])
    np.clip(j, 1, t.size - 1, out=j)
    before = j - 1
    t_before = t[before]
    w = ((q - t_before) / (t[j] - t_before))[:, None]
    rows = x.reshape(t.size, -1)
    out = np.take(rows, before, axis=0)  # x[j - 1] (1 - w) + x[j] w, in place
    out *= 1.0 - w
    after = np.take(rows, j, axis=0)
    after *= w
    out += after
    out[~inside] = np.nan
    return out.reshape(x.shape)


def _robust_scale(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """1.4826 MAD about the median along ``axis``, ignoring NaN (NaN when empty)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN
        xt = np.ascontiguousarray(np.moveaxis(x, axis, -1))  # each slice contiguous, once for both medians
        med = nanmedian(xt, axis=-1, keepdims=True)
        return 1.4826 * nanmedian(np.abs(xt - med), axis=-1)


def _nanmedian(x: np.ndarray, axis: int) -> np.ndarray:
    """``np.nanmedian`` that gives NaN for all-NaN slices without a warning (and without a
    filter of warnings: safe in threads)."""
    return nanmedian(x, axis=axis)


def _since_last(t: np.ndarray, event: np.ndarray) -> np.ndarray:
    """(K, B, n) time since the last True of ``event`` (inclusive), inf before the first
    (compiled: :func:`forensic.link_kernel.since_last`)."""
    return since_last(t, event)


def outage_threshold_messages(mean_burst_messages: float, bursts_per_h: float, rate_per_h: float,
                              shortest: int = 1) -> float:
    """The silence, in lost messages, that geometric bursts exceed ``rate_per_h`` times an
    hour: ``bursts_per_h`` of them an hour at least ``shortest`` messages long, whose length
    beyond ``shortest - 1`` has mean ``mean_burst_messages``:
    ``bursts_per_h q^(m - shortest) = rate_per_h``, ``q = 1 - 1 / mean``."""
    if bursts_per_h <= rate_per_h or mean_burst_messages <= 1.0:
        return float(shortest)
    q = 1.0 - 1.0 / mean_burst_messages
    return shortest + math.log(rate_per_h / bursts_per_h) / math.log(q)


def link_tests(t: np.ndarray, received: np.ndarray, sender_accel: np.ndarray, sender_control: np.ndarray,
               sender_engine_s: np.ndarray, sender_accel_noise: np.ndarray, present: np.ndarray,
               restart: np.ndarray, tau_s: float, settle_s: float, rate_per_h: float, margin: float,
               opts: LinkOptions, all_present: bool | None = None) -> LinkResult:
    """Content and outage tests of every follower's V2V link.

    Args:
        t: (K,) grid times, s.
        received: (B, K, n) V2V control received by follower ``i + 1`` (NaN: no message).
        sender_accel: (B, K, n) its sender's acceleration, bias removed, m/s^2 (0 where absent).
        sender_control: (B, K, n) the sender's recovered control ``a + Sigma da/dt`` (raw).
        sender_engine_s: (n,) the sender's engine lag ``Sigma`` (0 for the leader: ``u_0 = a_0``).
        sender_accel_noise: (B, n) the sender's accelerometer noise std, m/s^2.
        present: (B, K, n) own and sender data present.
        restart: (B, K, n) the filter restarts here (data gaps).
        tau_s: the state-variable filter's time constant, s.
        settle_s: time a filter needs after a (re)start, s.
        rate_per_h: each test's share of the false-alarm rate per vehicle-hour.
        margin: factor on noise-derived thresholds (:class:`forensic.control_law.NoiseOptions`).
        opts: the settings.
        all_present: whether ``present`` holds everywhere in the whole batch, when these
            are a block of its runs (default: ``present.all()``).
    """
    B, K, n = received.shape
    tm = np.swapaxes
    have = np.isfinite(received) & present
    pres_t, have_t = tm(present, 0, 1), tm(have, 0, 1)  # (K, B, n)
    seen = np.logical_or.accumulate(have_t, axis=0)
    since_msg = _since_last(t, have_t)
    steps = np.diff(t)
    dt = median_of(steps) if K > 1 else 0.1
    report: list[dict[str, Any]] = [{} for _ in range(B)]
    content = deviation = outage = None

    if opts.content and K > 1:
        # Between two messages of the link's own period (a 10 Hz link on a denser grid) the
        # last one holds, as a controller holds it; a message that did not come (a silence
        # of a period, less half a grid step) is filled with the sender's recovered control.
        link_period = np.full((B, n), np.inf)
        for b in range(B):
            for i in range(n):
                tk = t[have[b, :, i]]
                if tk.size >= 2:
                    link_period[b, i] = median_of(np.diff(tk))
        last = np.where(have, np.arange(K)[None, :, None], -1)
        np.maximum.accumulate(last, axis=1, out=last)
        held = np.take_along_axis(nan_to_num(received), np.maximum(last, 0), axis=1)
        on_time = (last >= 0) & (tm(since_msg, 0, 1) <= link_period[:, None, :] - 0.5 * dt + 1e-9)
        fill = np.where(have, received, np.where(on_time, held, nan_to_num(sender_control)))
        svf = StateVariableFilter(tau_s)
        rs = tm(restart, 0, 1).reshape(K, B * n)
        W = np.concatenate([tm(fill, 0, 1).reshape(K, B * n), tm(sender_accel, 0, 1).reshape(K, B * n)], axis=1)
        uniform = bool(np.max(np.abs(steps - steps[0])) <= 1e-6 * steps[0]) and (
            bool(present.all()) if all_present is None else all_present)
        X = (svf.run_uniform(W, float(steps[0]), first_order=True) if uniform
             else svf.run_compiled(W, t, np.tile(rs, (1, 2)), first_order=True)).reshape(K, 3, 2, B, n)
        f_rx = X[:, 0, 0]
        f_u = X[:, 0, 1] + sender_engine_s * X[:, 1, 1]
        # Tested: after the first message and a settled filter, not within a long silence
        # (nor for a settling time after it), not within a settling time of a data gap.
        long_silence = np.isfinite(since_msg) & (since_msg > opts.max_fill_s + 1e-9)
        quiet = _since_last(t, long_silence | tm(restart, 0, 1) | ~pres_t) >= settle_s - 1e-9
        seen_before = np.zeros_like(seen)
        seen_before[1:] = seen[:-1]
        since_first = _since_last(t, have_t & ~seen_before)
        tested = pres_t & seen & quiet & ~long_silence & (since_first >= settle_s - 1e-9)
        # The latency: per link, the shift that makes the 2 s differences of ``l`` least
        # spread (a step attack moves only the differences across it); the run's median
        # over its links is used for every link (the radio's and recorder's latency is the
        # platoon's, and an attacked link's own best shift is whatever fits the attack).
        lags = np.arange(0.0, opts.max_latency_s + 1e-12, opts.latency_step_s)
        stride = max(1, K // 20000)
        lag_k = max(1, int(round(2.0 / dt)))

        # The spread of each link's 2 s differences at every shift, in one compiled pass
        # (:mod:`forensic.link_kernel`: the numpy code's values, :func:`spreads_reference`).
        spreads = latency_spreads(t, f_rx, f_u, tested, lags, lag_k, stride)  # (L, B, n)
        best_scale = np.full((B, n), np.inf)
        best_lag = np.full((B, n), np.nan)
        for lag, sc in zip(lags, spreads, strict=True):
            better = np.isfinite(sc) & (sc < best_scale - 1e-12)
            best_scale = np.where(better, sc, best_scale)
            best_lag = np.where(better, lag, best_lag)
        run_lag = _nanmedian(best_lag, axis=1)  # (B,)
        run_lag = np.round(np.where(np.isfinite(run_lag), run_lag, 0.0) / opts.latency_step_s) * opts.latency_step_s
        ell = np.full((K, B, n), np.nan)
        for lag in np.unique(run_lag):
            sel = (run_lag == lag)[None, :, None]
            ell = np.where(sel, f_rx - _shifted(f_u, t, -float(lag)), ell)
        ell = np.where(tested, ell, np.nan)
        # Noise: the sender's accelerometer through the filter (modelled), and what the
        # platoon's links show beyond it (latency error, fills, disturbance): the robust
        # spread of 2 s differences (a step attack moves only the differences across it),
        # the median over the run's links (a minority of attacked links cannot raise it).
        P, L1 = svf.stationary(dt, first_order=True)
        w = np.stack([np.ones(n), sender_engine_s, np.zeros(n)])  # (3, n)
        v0 = sender_accel_noise**2 * np.einsum("jn,jk,kn->n", w, P, w)[None, :]
        v1 = sender_accel_noise**2 * np.einsum("jn,jk,kn->n", w, L1, w)[None, :]
        s_link = spreads_of(ell, lag_k, stride)
        s_platoon = _nanmedian(np.where(np.isfinite(s_link), s_link, np.nan), axis=1)  # (B,)
        s_platoon = np.where(np.isfinite(s_platoon), s_platoon, 0.0)
        sigma = np.maximum(np.sqrt(v0), s_platoon[:, None])
        corr = np.where(v0 > 0, v1 / np.where(v0 > 0, v0, 1.0), 0.0)
        gamma = np.vectorize(lambda c: upcrossing_threshold(rate_per_h, dt, c))(corr)
        j = np.maximum(margin * gamma * sigma, opts.min_deviation_mps2)
        content = np.abs(ell) / j[None]
        deviation = ell
        for b in range(B):
            report[b]["content"] = {
                "latency_s": json_float(run_lag[b]), "link_latency_s": [json_float(x) for x in best_lag[b]],
                "sigma_mps2": [json_float(x) for x in sigma[b]],
                "platoon_sigma_mps2": json_float(s_platoon[b]), "gamma": [json_float(x) for x in gamma[b]],
                "threshold_mps2": [json_float(x) for x in j[b]], "tau_s": tau_s,
                "false_alarm_rate_per_h": json_float(rate_per_h)}

    if opts.outage:
        # The log's loss process, per run over every link: the message period (median
        # interval), and the silences shorter than ``estimate_below_s`` as bursts.
        outage = np.full((K, B, n), np.nan)
        for b in range(B):
            gaps: list[np.ndarray] = []
            hours = 0.0
            for i in range(n):
                tk = t[have[b, :, i]]
                if tk.size < 2:
                    continue
                gaps.append(np.diff(tk))
                hours += float(tk[-1] - tk[0]) / 3600.0
            if not gaps:
                report[b]["outage"] = None
                continue
            g = np.concatenate(gaps)
            period = median_of(g)
            lost = np.round(g / period) - 1.0  # messages lost in each interval
            bursts = lost[(lost >= 1) & (g <= opts.estimate_below_s)]
            mean_burst = float(bursts.mean()) if bursts.size else 1.0
            # The tail from bursts of two or more: single losses also come from two messages
            # landing on one grid point (jitter, latency), which would shorten the mean and
            # thin the tail (measured: mean 2.35 for a true 3, and outages at 2.2 s on an
            # honest 25-minute drive). The mean length is taken at its upper 2-sigma bound
            # (a one-minute log holds a few dozen bursts).
            shortest = 2 if int((bursts >= 2).sum()) >= 5 else 1
            tail = bursts[bursts >= shortest]
            excess = tail - (shortest - 1)
            mean_excess = float(excess.mean() * (1.0 + 2.0 / math.sqrt(tail.size))) if tail.size else 1.0
            per_h = float(tail.size) / hours if hours > 0 else 0.0
            m_star = outage_threshold_messages(mean_excess, per_h, rate_per_h, shortest)
            limit = max(period * (1.0 + m_star), opts.min_outage_s)
            # A silence counts while both vehicles' data are present, after a first message
            # (after a data gap it counts from the data's return).
            sil = _since_last(t, have_t[:, b:b + 1] | ~pres_t[:, b:b + 1])[:, 0]
            outage[:, b] = np.where(pres_t[:, b] & seen[:, b], sil / limit, np.nan)
            report[b]["outage"] = {"message_period_s": json_float(period), "mean_burst_messages": json_float(mean_burst),
                                   "bursts_per_h": json_float(float(bursts.size) / hours if hours > 0 else 0.0),
                                   "tail_from_messages": shortest, "tail_mean_messages": json_float(mean_excess),
                                   "tail_bursts_per_h": json_float(per_h), "threshold_s": json_float(limit),
                                   "false_alarm_rate_per_h": json_float(rate_per_h)}
    return LinkResult(content, outage, deviation, report)
