"""An identified law's model uncertainty, for the noise-aware detector (docs/identification.md,
"Judged at a stated sensitivity").

A law identified on a log predicts its follower only as well as its fit: a human driver
deviates from any linear law by about 1 m/s^2 RMS (NGSIM I-80). Rather than refuse to judge
such a follower, the detector can judge it at a lower, stated sensitivity: the law's
**equation error** on the segment it was identified on (the same statistic the
control-residual detector tests: the filtered equation error ``rho`` minus its lagged
baseline), beyond what the log's noise explains, enters the detector's thresholds as one more
noise term, with its own size and lag-one correlation
(:attr:`forensic.model.FollowerModel.model_error_mps2`). The follower's smallest detectable
deviation (its threshold) then says what an attack must exceed to be seen.

- :func:`measure`: that error, per follower, on the fit data.
- :func:`with_model_error`: the model with it stated per follower (``forensic identify``
  writes it into the model file, so every output's model sha256 covers it).
- :func:`model_uncertainty_terms`: what the detector adds to its modelled variance, lag-one
  covariance and CUSUM variance rate.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from forensic.model import PlatoonModel

#: The confidence of the stated model uncertainty: the upper bound of the error's standard
#: deviation given how many independent samples of it the fit segment holds.
CONFIDENCE = 0.95

#: The largest lag-one correlation taken from a fit segment (a nearly constant error is
#: the baseline's to remove, not a correlation to extrapolate).
MAX_LAG1 = 0.999


def model_uncertainty_terms(model: PlatoonModel, n: int, dt_s: float,
                            baseline_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per follower (n,): the model uncertainty's variance, lag-one covariance and the
    variance rate of its sums (what the CUSUM accumulates: ``(1 + c) / (1 - c)`` samples of
    correlation for a lag-one correlation ``c``, at most half the baseline's time constant,
    beyond which the lagged baseline takes it out). Zeros when the model states none."""
    var, cov, rate = np.zeros(n), np.zeros(n), np.zeros(n)
    cap = max(1.0, 0.5 * baseline_s / dt_s) if dt_s > 0 else 1.0
    for i in range(n):
        std, c = model.model_error(i + 1)
        if std > 0:
            var[i], cov[i] = std**2, std**2 * c
            rate[i] = std**2 * min((1.0 + c) / (1.0 - c), cap)
    return var, cov, rate


def _window(inputs: Any, window_s: tuple[float, float] | None) -> Any:
    if window_s is None:
        return inputs
    t = np.asarray(inputs.t_s, dtype=float) - float(inputs.t_s[0])
    idx = np.flatnonzero((t >= window_s[0]) & (t <= window_s[1]))
    return inputs.window(int(idx[0]), int(idx[-1]) + 1) if idx.size else inputs.window(0, 0)


def _tested(inputs: Any, model: PlatoonModel, opts: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """On one log: the detector's tested statistic (the filtered equation error minus its
    lagged baseline, as :func:`forensic.control_residual.control_residuals` tests it), the
    noise-modelled standard deviation per sample, and the tested mask, each (K, n); None on
    a log too short for a test."""
    from forensic.bank_types import BankConfig
    from forensic.control_residual import control_residuals

    B, K, n = inputs.shape
    if K < 3:
        return None
    tau = min(opts.taus)
    quiet = replace(opts, filter_tau_s=(tau,), scale_from_s=None, scale_to_residuals=False,
                    link=replace(opts.link, content=False, outage=False))
    res = control_residuals(inputs, BankConfig(variant="control-residual", model=model, noise=quiet))
    assert res.tested_mps2 is not None
    r_test = res.tested_mps2[:, 0, :]
    modes = np.asarray(inputs.mode)[0]
    sd = np.full((K, n), np.nan)
    noise = res.noise[0]["vehicles"]
    for m in sorted(model.modes):
        for i in range(n):
            sd[modes == m, i] = float(noise[i]["filters"][0]["modes"][str(m)]["sigma_rho_mps2"])
    ok = np.isfinite(r_test) & np.isfinite(sd)
    return r_test, sd, ok


def measure(logs: list[Any], model: PlatoonModel, followers: list[int] | None = None,
            window_s: tuple[float, float] | None = None, opts: Any = None,
            rejected: dict[int, list[dict[str, Any]]] | None = None) -> dict[int, dict[str, Any]]:
    """Each follower's equation error under ``model`` on the fit data, beyond the noise.

    Args:
        logs: ``(name, inputs)`` of the logs the law was fitted on
            (:class:`forensic.bank_types.BankInputs`; anything with ``name`` and ``inputs``
            attributes, like :class:`forensic.identification_run.LogSignals`, also does).
        model: the identified model (its stated model errors are ignored here).
        followers: the followers to measure (1-based; default every one).
        window_s: only this stretch of each log, s from its first sample (as identified).
        opts: :class:`forensic.control_law.NoiseOptions` (default: the detector's).
        rejected: follower -> the blocks its identification rejected (``segments_rejected``
            rows: ``log``, ``t0_s``, ``t1_s``): left out here too.

    Returns:
        follower -> ``std_mps2`` (the model uncertainty stated: the :data:`CONFIDENCE` upper
        bound, :func:`upper_factor`, of ``estimate_mps2 = sqrt(max(0, total^2 - noise^2))``
        on ``effective_samples = samples (1 - lag1) / (1 + lag1)``), ``lag1`` (the tested
        statistic's lag-one correlation), ``total_std_mps2`` (its RMS),
        ``noise_std_mps2`` (what the log's noise explains), ``samples`` (tested), ``tau_s``.
        A follower with no tested sample is left out.
    """
    from forensic.control_law import NoiseOptions

    opts = opts or NoiseOptions()
    clean = replace(model, followers={i: replace(f, model_error_mps2=None, model_error_lag1=0.0)
                                      for i, f in model.followers.items()})
    sums: dict[int, list[float]] = {}
    for item in logs:
        name, inputs = (item.name, item.inputs) if hasattr(item, "inputs") else item
        part = _window(inputs, window_s)
        got = _tested(part, clean, opts)
        if got is None:
            continue
        r, sd, ok = got
        t = np.asarray(part.t_s, dtype=float)
        for i in range(r.shape[1]):
            if followers is not None and i + 1 not in followers:
                continue
            k = ok[:, i].copy()
            for row in (rejected or {}).get(i + 1, []):
                if row.get("log") == name:
                    k &= ~((t >= float(row["t0_s"])) & (t <= float(row["t1_s"])))
            pair = k[1:] & k[:-1]
            acc = sums.setdefault(i + 1, [0.0] * 5)
            acc[0] += float(np.sum(r[k, i] ** 2))
            acc[1] += float(np.sum(sd[k, i] ** 2))
            acc[2] += float(k.sum())
            acc[3] += float(np.sum(r[1:, i][pair] * r[:-1, i][pair]))
            acc[4] += float(np.sum(r[:-1, i][pair] ** 2))
    out: dict[int, dict[str, Any]] = {}
    for i, (rr, ss, count, cross, lagged) in sorted(sums.items()):
        if count < 2:
            continue
        total, noise = rr / count, ss / count
        lag1 = float(np.clip(cross / lagged, 0.0, MAX_LAG1)) if lagged > 0 else 0.0
        estimate = float(np.sqrt(max(0.0, total - noise)))
        n_eff = max(1.0, count * (1.0 - lag1) / (1.0 + lag1))
        out[i] = {"std_mps2": _round(estimate * upper_factor(n_eff)), "estimate_mps2": _round(estimate),
                  "lag1": _round(lag1), "effective_samples": _round(n_eff), "confidence": CONFIDENCE,
                  "total_std_mps2": _round(np.sqrt(total)), "noise_std_mps2": _round(np.sqrt(noise)),
                  "samples": int(count), "tau_s": float(min(opts.taus))}
    return out


def upper_factor(n_eff: float) -> float:
    """The factor from a standard deviation estimated on ``n_eff`` independent samples to
    its one-sided :data:`CONFIDENCE` upper bound, ``sqrt(n / chi2_{1 - CONFIDENCE}(n))``: a
    fit segment shorter than the error's correlation time cannot establish how small the
    error is (20 s of a driver whose error stays correlated for 5 s: ``n`` about 4, a
    factor 2.1)."""
    from scipy.stats import chi2

    return float(np.sqrt(n_eff / chi2.ppf(1.0 - CONFIDENCE, n_eff)))


def _round(x: float) -> float:
    return float(f"{float(x):.6g}")


def with_model_error(model: PlatoonModel, measured: dict[int, dict[str, Any]]) -> PlatoonModel:
    """``model`` with each measured follower's model uncertainty stated (followers without
    their own law are left as they are)."""
    followers = dict(model.followers)
    for i, m in measured.items():
        if i in followers:
            followers[i] = replace(followers[i], model_error_mps2=float(m["std_mps2"]),
                                   model_error_lag1=min(float(m["lag1"]), MAX_LAG1))
    return replace(model, followers=followers)
