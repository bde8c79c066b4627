"""The CACC law's equation error on filtered states, and the noise-aware detector's settings.

:func:`law_coefficients` writes paper eq. single_aug (row ``u``) in the controller's own form
as weights on the state-variable filter's states; :class:`NoiseOptions` holds the settings
of :mod:`forensic.control_residual` (filters, false-alarm rate, floor, sequential test).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from forensic.link_tests import LinkOptions
from forensic.model import PlatoonModel
from forensic.sequential_test import SequentialOptions

__all__ = ["LawCoefficients", "NoiseOptions", "law_coefficients"]


@dataclass(frozen=True)
class NoiseOptions:
    """Settings of the noise-aware detector (``control-residual`` variant).

    Attributes:
        filter_tau_s: time constant(s) of the state-variable filter, s (the residual's
            averaging time: longer is less noisy and slower). Several make a bank of
            filters: a short one for abrupt, large anomalies, a long one for small,
            persistent ones; each has its own threshold at an equal share of the rate.
        false_alarm_rate_per_h: target false alarms per vehicle-hour under the log's
            estimated noise; the threshold follows from it.
        min_deviation_mps2: smallest control discrepancy called an attack, m/s^2 (model
            error and disturbances that noise does not explain; on clean simulated drives
            the largest nominal equation error is 0.13 m/s^2, from the simulator holding the
            leader's acceleration constant over a step, docs/observer-bank.md).
        threshold_margin: factor on the noise-derived threshold ``gamma sigma``: the noise
            levels are themselves estimated from one finite log (their sampling error
            reaches 20-30 % for the slow filter on a one-minute drive).
        settle_s: a filter's residual is not evaluated for this long after a start, a data
            gap or a change of ``mode_ref`` (its transient), s; None: ``6 tau`` per filter
            after a start or a gap (a third-order filter's initial error is down to 6 % by
            then), ``10 tau`` after a change of mode (:meth:`settle_after_mode_change`).
        bias_correction: remove accelerometer and relative speed biases estimated from
            kinematic consistency.
        noise_in_loop: the recorded values are what the controllers acted on (a vehicle's
            own sensors, the usual log), so measurement noise entered the dynamics and
            cancels in the equation error except through the estimates of the true
            accelerations; False: the noise is the recorder's alone (a separate logger).
        min_kinematic_disturbance_mps2: the least disturbance of the speed dynamics
            (``v' = a + w``, white per sample) assumed however clean a log's speed looks,
            m/s^2: wheel slip, grade and unmodelled dynamics break ``v' = a``, and a
            residual that leans on the speed's derivative must allow for it. Measured with
            accelerometer noise alone (0.1 m/s^2, clean speed): 5.5 % of nominal followers
            flagged without it, 0 % with 0.05 m/s^2, detection unchanged at ``mid``.
        scale_to_residuals: raise every threshold by how much noisier than modelled the
            followers' residuals are (the median over the followers of each one's robust
            standard deviation of ``rho / sigma``, never below 1). Off by default: measured,
            it costs 3-6 points of detection at ``mid`` for a small gain in false alarms
            where the noise model is short (docs/observer-bank.md).
        scale_from_s: on a log at least this long (s of grid) the noise scale is applied
            even without ``scale_to_residuals``: a long log shows whether its residuals are
            noisier than modelled, where a one-minute drive's estimate is too noisy to act
            on (measured: an 800 s ``mid`` drive had 4 of 11 honest followers cross by
            0-1 %; with the scale, none). None: never.
        sequential: the CUSUM on the shortest filter's equation error against a lagged
            baseline (:mod:`forensic.sequential_test`), for small persistent anomalies;
            it takes an equal share of the false-alarm rate.
        link: the V2V link tests (:mod:`forensic.link_tests`): each message received
            against the sender's own recorded acceleration, and silences against the log's
            own loss process; each takes an equal share of the false-alarm rate.
        segment_s: a log longer than 1.5 times this is processed in segments of this
            length, s, each with its own noise estimates (memory bounded by a segment; a
            day's sensors, loss and roads change); None: always the whole log
            (:mod:`forensic.control_segments`).
        segment_overlap_s: data before each segment that its filters, baseline and noise
            estimates start on (not tested), s.
    """

    filter_tau_s: float | tuple[float, ...] = (0.5,)
    false_alarm_rate_per_h: float = 0.1
    min_deviation_mps2: float = 0.15
    threshold_margin: float = 1.25
    settle_s: float | None = None
    bias_correction: bool = True
    noise_in_loop: bool = True
    sequential: SequentialOptions = SequentialOptions()
    scale_to_residuals: bool = False
    scale_from_s: float | None = 300.0
    min_kinematic_disturbance_mps2: float = 0.05
    link: LinkOptions = LinkOptions()
    segment_s: float | None = 3600.0
    segment_overlap_s: float = 120.0

    @property
    def taus(self) -> tuple[float, ...]:
        """The filter time constants, s."""
        tau = self.filter_tau_s
        return tuple(float(x) for x in tau) if isinstance(tau, (tuple, list)) else (float(tau),)

    def settle_for(self, tau_s: float) -> float:
        """Settling time of the filter with time constant ``tau_s``, s."""
        return 6.0 * tau_s if self.settle_s is None else float(self.settle_s)

    def settle_after_mode_change(self, tau_s: float) -> float:
        """Blind time after a change of ``mode_ref``, s: ``10 tau`` (or ``settle_s``). The
        filter's memory still holds the old law, and a switch changes the law's terms by
        metres per second squared (the time headway times the speed); after ``6 tau`` 6 %
        of that is left, after ``10 tau`` 0.3 %."""
        return 10.0 * tau_s if self.settle_s is None else float(self.settle_s)

    def validate(self) -> list[str]:
        """Problems with the settings, as messages (empty when valid)."""
        bad = []
        try:
            taus = self.taus
        except (TypeError, ValueError):
            taus = ()
        if not taus or not all(np.isfinite(x) and x > 0 for x in taus):
            bad.append(f"filter_tau_s must be one or more times > 0, got {self.filter_tau_s}")
        if not (np.isfinite(self.false_alarm_rate_per_h) and self.false_alarm_rate_per_h > 0):
            bad.append(f"false_alarm_rate_per_h must be > 0, got {self.false_alarm_rate_per_h}")
        if not (np.isfinite(self.threshold_margin) and self.threshold_margin > 0):
            bad.append(f"threshold_margin must be > 0, got {self.threshold_margin}")
        if not (np.isfinite(self.min_deviation_mps2) and self.min_deviation_mps2 >= 0):
            bad.append(f"min_deviation_mps2 must be >= 0, got {self.min_deviation_mps2}")
        if not (np.isfinite(self.min_kinematic_disturbance_mps2) and self.min_kinematic_disturbance_mps2 >= 0):
            bad.append(f"min_kinematic_disturbance_mps2 must be >= 0, got {self.min_kinematic_disturbance_mps2}")
        if self.scale_from_s is not None and not (np.isfinite(self.scale_from_s) and self.scale_from_s >= 0):
            bad.append(f"scale_from_s must be >= 0 or None, got {self.scale_from_s}")
        if self.segment_s is not None and not (np.isfinite(self.segment_s) and self.segment_s > 0):
            bad.append(f"segment_s must be > 0 or None, got {self.segment_s}")
        if not (np.isfinite(self.segment_overlap_s) and self.segment_overlap_s >= 0):
            bad.append(f"segment_overlap_s must be >= 0, got {self.segment_overlap_s}")
        if self.settle_s is not None and not (np.isfinite(self.settle_s) and self.settle_s >= 0):
            bad.append(f"settle_s must be >= 0, got {self.settle_s}")
        return bad + self.sequential.validate() + self.link.validate()

    def to_json(self) -> dict[str, Any]:
        return {"filter_tau_s": list(self.taus), "false_alarm_rate_per_h": self.false_alarm_rate_per_h,
                "min_deviation_mps2": self.min_deviation_mps2, "threshold_margin": self.threshold_margin,
                "settle_s": [self.settle_for(x) for x in self.taus], "bias_correction": self.bias_correction, "noise_in_loop": self.noise_in_loop,
                "speed_acceleration_blend": "noise-optimal", "sequential": self.sequential.to_json(),
                "scale_to_residuals": self.scale_to_residuals, "scale_from_s": self.scale_from_s,
                "min_kinematic_disturbance_mps2": self.min_kinematic_disturbance_mps2, "link": self.link.to_json(),
                "segment_s": self.segment_s, "segment_overlap_s": self.segment_overlap_s}


@dataclass(frozen=True)
class LawCoefficients:
    """Coefficients of the equation error on the filtered states, one mode.

    Each is the weight of ``[x_f, x_f', x_f'']`` of one signal (3,), plus the constant. The
    law is written in the controller's own form (paper eq. single_aug, row ``u``)::

        T u' + c u = k_p (h - s - T v) + k_d (v_p - v - T a) + k_dd (a_p + (T/Sigma - 1) a) + u_p,
        c = 1 + T k_dd / Sigma

    where ``h, v, a, v_p, a_p`` are what the controller **measured** (``measured_*``) and
    ``u = a + Sigma a'`` (``u_p`` likewise) is what the engine **did** (``engine_*``: the
    true acceleration, best estimated from both the accelerometer and the speed).
    """

    engine_own: np.ndarray  # on the own true acceleration: T u' + c u, u = a + Sigma a'
    measured_own_accel: np.ndarray
    gap: np.ndarray
    own_speed: np.ndarray
    pred_speed: np.ndarray
    engine_pred: np.ndarray  # on the predecessor's true acceleration: - (a_p + Sigma a_p')
    measured_pred_accel: np.ndarray
    constant: float
    ff_u: float = 1.0  # weight of the V2V control received (the isolator's input)

    @property
    def own_accel(self) -> np.ndarray:
        """Both own-acceleration terms on one signal (the recording is the truth)."""
        return self.engine_own + self.measured_own_accel


def law_coefficients(model: PlatoonModel, mode: int, leader_predecessor: bool = False, follower: int | None = None,
                     predecessor_engine_s: float | None = None) -> LawCoefficients:
    """``rho = tau u' + c u - [the controller's right-hand side]`` on the filtered states.

    The law of follower ``follower`` (its own modes, engine lag and standstill distance,
    :meth:`PlatoonModel.for_follower`; the platoon's when None) in the controller's form::

        tau u' + c u = k_p (h - s - T v) + k_d (v_p - v - T a) + k_dd (a_p + (T/Sigma - 1) a)
                       + ff_u u_p + ff_a a_p,      c = 1 + T k_dd / Sigma

    (``tau = T`` and ``ff_u = 1``, ``ff_a = 0`` for the paper's CACC; ``ff_u = 0`` for an ACC).

    Args:
        model: the platoon model.
        mode: the mode index.
        leader_predecessor: the predecessor is the leader, whose control is ``u_0 = a_0``
            (the paper's convention), not ``a_0 + Sigma a_0'``.
        follower: the follower's index (1-based), for a platoon with per-follower laws.
        predecessor_engine_s: the predecessor's engine lag, s (its control is recovered
            through it); None: the follower's own.
    """
    own = model.for_follower(follower) if follower is not None else model
    m = own.mode(mode)
    kp, kd, kdd = m.gains
    T, tau, sig = m.time_headway_s, m.law_tau_s, own.engine_time_constant_s
    sig_p = sig if predecessor_engine_s is None else float(predecessor_engine_s)
    c = 1.0 + T * kdd / sig
    return LawCoefficients(
        engine_own=np.array([c, tau + c * sig, tau * sig]),
        measured_own_accel=np.array([kd * T - kdd * (T / sig - 1.0), 0.0, 0.0]),
        gap=np.array([-kp, 0.0, 0.0]), own_speed=np.array([kp * T + kd, 0.0, 0.0]),
        pred_speed=np.array([-kd, 0.0, 0.0]),
        engine_pred=-m.ff_u * np.array([1.0, 0.0 if leader_predecessor else sig_p, 0.0]),
        measured_pred_accel=np.array([-(kdd + m.ff_a), 0.0, 0.0]), constant=kp * own.standstill_m,
        ff_u=m.ff_u)
