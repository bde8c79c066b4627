"""The observer bank's values: its variants, its configuration, its inputs and outputs.

:mod:`forensic.observer` runs the bank on them (and re-exports every name here).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from forensic import paper
from forensic.control_law import NoiseOptions
from forensic.errors import ConfigError, ModelError
from forensic.model import PlatoonModel, matrices_for

#: The variants of the scheme (docs/observer-bank.md has the measurements behind the default).
VARIANTS: dict[str, str] = {
    "paper": "as printed: detector i is driven by detector i-1's estimate (leader measured); "
    "r_c = max(0, r^2 - ||e_{i-1}||^2) with the measured part of e_{i-1} (h, v, a); "
    "isolator i by isolator i-1's estimate (or detector i-1's while inactive) and the received u",
    "paper-truth": "as 'paper' but ||e_{i-1}||^2 includes the true control error (simulated traces only)",
    "measured-inputs": "detector driven by the predecessor's measured v, a and its estimated u "
    "(PAPER_NOTES item 6, 'a first idea'); r_c = r^2",
    "recovered-control": "detector driven by the predecessor's measured v, a and the control it "
    "really applied, recovered from its measured acceleration through the engine lag "
    "(u = a + Sigma da/dt); isolator by the same kinematics and the received u; r_c = r^2",
}
VARIANTS["control-residual"] = (
    "noise-aware: the CACC law's equation error (the control applied beyond what the law "
    "predicts from the predecessor's measured kinematics), state-variable filtered, against a "
    "threshold derived from the log's own estimated noise and a false-alarm rate; isolator: the "
    "same with the received u; plus the V2V link tests, each message received against the sender's own "
    "log and silences against the log's own loss process (forensic/control_residual.py, "
    "forensic/link_tests.py); the default")
VARIANTS["combined"] = (
    "both detectors on the same log, each at its own thresholds: 'recovered-control' (J_DS, J_IS, "
    "calibrated per log like it) and 'control-residual' (its derived thresholds); a follower is "
    "flagged at the first flag of either, isolated when either isolator fires; r_c and psi in "
    "the units of the recovered-control part (forensic/observer.py, docs/observer-bank.md)")
#: Variants whose thresholds are derived per log from its estimated noise.
NOISE_AWARE_VARIANTS = ("control-residual",)
#: The parts of the ``combined`` variant: the one whose thresholds J_DS, J_IS are (and are
#: calibrated like), and the noise-aware one at its derived thresholds.
COMBINED_PARTS = ("recovered-control", "control-residual")
#: The tool's default variant (the commands and the per-log pipeline): the noise-aware
#: detector, measured better than ``recovered-control`` (the default until 2026-12-20) on
#: clean and impaired logs (docs/observer-bank.md, "The V2V link tests").
DEFAULT_VARIANT = "control-residual"
#: The observer bank's own default (:class:`BankConfig`): the measured-input variant of the
#: paper's observer scheme, the reference path's (``run_bank_reference``) and the baselines'.
REFERENCE_VARIANT = "recovered-control"


@dataclass(frozen=True)
class BankConfig:
    """Configuration of the observer bank.

    Attributes:
        variant: one of :data:`VARIANTS`.
        C: (q, 4) output matrix; the last column (u) must be zero (u is not measured).
        detector_gains: mode index -> L (4, q).
        isolator_gains: mode index -> M (4, q).
        J_DS: V2X detection threshold on ``r_c`` (m^2 for the observer variants; for
            ``control-residual`` a multiple of each vehicle's derived threshold); None: the
            variant's default (:attr:`j_ds`).
        J_IS: V2I isolation threshold on ``|psi|`` (m; for ``control-residual`` a multiple
            of each vehicle's derived threshold); None: the variant's default (:attr:`j_is`).
        model: the platoon model (mode table, Sigma, standstill distance).
        gap_s: a step between samples longer than this is a data gap (re-initialise).
        v2v_loss: what the isolator assumes a vehicle does while no V2V message arrives:
            ``hold`` the last one (the paper's DoS), ``drop`` the feed-forward term
            (``theta = 0``), or ``either`` (two isolators; a V2I flag needs both to miss);
            None: ``hold`` for the literal variants, ``either`` for the others.
        isolator_start: the isolator's state at the V2X flag: ``detector`` (the detector's
            state, as printed: ``hat xi_i(t0) = hat zeta_i(t0)``) or ``measured`` (the
            measurements at t0, ``[h, v, a, u recovered]``); None: ``detector`` for the
            literal variants, ``measured`` for the others.
    """

    variant: str = REFERENCE_VARIANT
    C: np.ndarray = field(default_factory=lambda: paper.DEFAULT_C.copy())
    detector_gains: dict[int, np.ndarray] = field(default_factory=lambda: dict(paper.PAPER_GAINS))
    isolator_gains: dict[int, np.ndarray] = field(default_factory=lambda: dict(paper.PAPER_GAINS))
    J_DS: float | None = None
    J_IS: float | None = None
    model: PlatoonModel = field(default_factory=PlatoonModel)
    gap_s: float = 1.0
    isolator_start: str | None = None
    v2v_loss: str | None = None
    noise: NoiseOptions = field(default_factory=NoiseOptions)

    @property
    def j_ds(self) -> float:
        """The detection threshold: ``J_DS``, else the paper's 0.25 m^2 (observer variants)
        or 1 (``control-residual``: exactly the derived threshold)."""
        if self.J_DS is not None:
            return float(self.J_DS)
        return 1.0 if self.variant in NOISE_AWARE_VARIANTS else paper.J_DS

    @property
    def j_is(self) -> float:
        """The isolation threshold: ``J_IS``, else the paper's 0.75 m or 1 (``control-residual``)."""
        if self.J_IS is not None:
            return float(self.J_IS)
        return 1.0 if self.variant in NOISE_AWARE_VARIANTS else paper.J_IS

    @property
    def v2v_loss_resolved(self) -> str:
        """``v2v_loss``, defaulting to ``hold`` for the literal variants (the paper's DoS) and
        ``either`` for the others."""
        if self.v2v_loss is not None:
            return self.v2v_loss
        return "hold" if self.variant in ("paper", "paper-truth") else "either"

    @property
    def isolator_start_resolved(self) -> str:
        """``isolator_start``, defaulting to ``detector`` for the literal variants (as printed)
        and ``measured`` for the others (docs/observer-bank.md has the measurement)."""
        if self.isolator_start is not None:
            return self.isolator_start
        return "detector" if self.variant in ("paper", "paper-truth") else "measured"

    def validate(self) -> None:
        """Check shapes, thresholds and stability of every observer in every mode.

        Raises:
            ConfigError: unknown variant, bad shapes or thresholds, a mode without gains.
            ModelError: ``A_a - L_a C`` (or ``- M_a C``) not Hurwitz in some mode.
        """
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown variant {self.variant!r}; known: {', '.join(VARIANTS)}")
        C = np.asarray(self.C, dtype=float)
        if C.ndim != 2 or C.shape[1] != 4 or not 1 <= C.shape[0] <= 3:
            raise ConfigError(f"C must be q x 4 with 1 <= q <= 3, got shape {C.shape}")
        if np.any(C[:, 3] != 0):
            raise ConfigError("C: the last column (the control u) must be zero: u is not measured")
        if not (np.isfinite(self.j_ds) and np.isfinite(self.j_is) and self.j_ds > 0 and self.j_is > 0):
            raise ConfigError(f"thresholds must be finite and > 0, got J_DS={self.j_ds}, J_IS={self.j_is}")
        if not self.gap_s > 0:
            raise ConfigError(f"gap_s must be > 0, got {self.gap_s}")
        if self.v2v_loss not in (None, "hold", "drop", "either"):
            raise ConfigError(f"v2v_loss must be 'hold', 'drop' or 'either', got {self.v2v_loss!r}")
        if self.isolator_start not in (None, "detector", "measured"):
            raise ConfigError(f"isolator_start must be 'detector' or 'measured', got {self.isolator_start!r}")
        problems = self.noise.validate()
        if problems:
            raise ConfigError("noise-aware detector: " + "; ".join(problems))
        if self.variant in NOISE_AWARE_VARIANTS:
            return  # no observer gains: the equation error needs no stability check
        for label, gains in (("detector", self.detector_gains), ("isolator", self.isolator_gains)):
            for mode in self.model.modes:
                if mode not in gains:
                    raise ConfigError(f"{label} gains: no gain for mode {mode}")
                Lg = np.asarray(gains[mode], dtype=float)
                if Lg.shape != (4, C.shape[0]):
                    raise ConfigError(
                        f"{label} gain of mode {mode}: shape {Lg.shape}, expected (4, {C.shape[0]})"
                    )
                for who in (None, *sorted(self.model.followers)):
                    eig = np.linalg.eigvals(matrices_for(self.model, mode, who).A - Lg @ C)
                    if np.max(eig.real) >= 0:
                        whose = "" if who is None else f" for follower {who}"
                        raise ModelError(
                            f"{label} of mode {mode} ({self.model.mode(mode).name}){whose} is not stable with "
                            f"C={C.tolist()}: largest real part of eig(A - L C) is {np.max(eig.real):+.3f}"
                        )

    def to_json(self) -> dict[str, Any]:
        return {
            "variant": self.variant,
            "C": np.asarray(self.C).tolist(),
            "gains": {
                str(m): {"L": np.asarray(self.detector_gains[m]).tolist(),
                         "M": np.asarray(self.isolator_gains[m]).tolist()}
                for m in sorted(self.model.modes)
            },
            "thresholds": {"J_DS": self.j_ds, "J_IS": self.j_is},
            "model": self.model.to_json(),
            "gap_s": self.gap_s,
            "isolator_start": self.isolator_start_resolved,
            "v2v_loss": self.v2v_loss_resolved,
            "input_hold": {"v_p, a_p, y": "first-order", "u_p": "zero-order"},
            **({"noise": self.noise.to_json(),
                "residual_units": {"r_c": "|rho| / threshold", "psi": "rho_iso / threshold",
                                   "u_dev_mps2": "m/s^2"}}
               if self.variant in NOISE_AWARE_VARIANTS else {}),
            **({"noise": self.noise.to_json(),
                "combined": {"parts": list(COMBINED_PARTS), "thresholds_of": COMBINED_PARTS[0],
                             "residual_units": {"r_c": "m^2: max(r_c of recovered-control, J_DS |rho| / threshold)",
                                                "psi": "m: the isolator residual with the larger ratio to its "
                                                       "threshold, in units of J_IS", "u_dev_mps2": "m/s^2"}}}
               if self.variant == "combined" else {}),
        }


@dataclass
class BankInputs:
    """Measured signals of a batch of platoon runs on a common time grid.

    Attributes:
        t_s: (K,) sample times in s (strictly increasing).
        gap_m: (B, K, n+1) headway of each vehicle (column 0, the leader, unused).
        speed_mps: (B, K, n+1).
        accel_mps2: (B, K, n+1).
        u_rx_mps2: (B, K, n+1) V2V control received (NaN: no message).
        mode: (B, K) the infrastructure's mode index.
        valid: (B, K, n+1) a sample of this vehicle exists at this time.
        truth_u_mps2: (B, K, n+1) true applied control, only for ``paper-truth``.
        payload_kind: what ``u_rx_mps2`` was made from (``forensic.trace.PAYLOAD_COLUMNS``):
            ``control``, ``acceleration`` (the sender's acceleration in its place) or
            ``speed_command``; the V2V link tests compare it with the matching part of the
            sender's log.
    """

    t_s: np.ndarray
    gap_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    u_rx_mps2: np.ndarray
    mode: np.ndarray
    valid: np.ndarray
    truth_u_mps2: np.ndarray | None = None
    payload_kind: str = "control"

    @property
    def shape(self) -> tuple[int, int, int]:
        B, K, n1 = self.speed_mps.shape
        return B, K, n1 - 1

    def window(self, lo: int, hi: int) -> BankInputs:
        """The inputs between grid samples ``lo`` and ``hi`` (exclusive), every run."""
        truth = self.truth_u_mps2[:, lo:hi] if self.truth_u_mps2 is not None else None
        return replace(self, t_s=self.t_s[lo:hi], gap_m=self.gap_m[:, lo:hi], speed_mps=self.speed_mps[:, lo:hi],
                       accel_mps2=self.accel_mps2[:, lo:hi], u_rx_mps2=self.u_rx_mps2[:, lo:hi],
                       mode=self.mode[:, lo:hi], valid=self.valid[:, lo:hi], truth_u_mps2=truth)


@dataclass
class BankOutputs:
    """Residuals and flags for followers 1..n.

    Attributes:
        r_m: (B, K, n) ``h - hat h`` of the detectors, m (NaN where not evaluated); None
            when the bank ran with ``series=False``.
        r_c: (B, K, n) V2X DS residual, m^2; None without series.
        psi_m: (B, K, n) ``h - hat H`` of the isolators, m (NaN before activation); None
            without series.
        valid: (B, K, n) residuals evaluated (own and predecessor data present, no gap).
        detected_k: (B, n) first sample index with ``r_c > J_DS`` (-1: never).
        isolated_k: (B, n) first sample index with ``|psi| > J_IS`` (-1: never).
        gap_starts: (B, K, n) a data gap ends at this sample (observer re-initialised);
            a vehicle's first sample initialises without being a gap.
        peak_r_c: (B, n) largest ``r_c`` over the run (0 if never evaluated), m^2.
        peak_psi: (B, n) largest ``|psi|`` while the isolator was active (0 if never), m.
        deviation_mps2: (B, K, n) control discrepancy ``rho`` of the noise-aware variant,
            m/s^2 (None for the others or without series).
        noise: per run, the noise-aware variant's estimated noise and thresholds.
    """

    r_m: np.ndarray | None
    r_c: np.ndarray | None
    psi_m: np.ndarray | None
    valid: np.ndarray
    detected_k: np.ndarray
    isolated_k: np.ndarray
    gap_starts: np.ndarray
    peak_r_c: np.ndarray
    peak_psi: np.ndarray
    deviation_mps2: np.ndarray | None = None
    noise: list[dict[str, Any]] | None = None
