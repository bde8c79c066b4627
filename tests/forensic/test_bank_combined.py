"""The combined variant: the default detector and the noise-aware one on the same log."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from forensic.bank_combined import combine_outputs
from forensic.errors import ConfigError
from forensic.observer import VARIANTS, BankConfig, BankOutputs, run_bank, run_bank_reference
from forensic.profiles import builtin_profile
from forensic.replay import trace_to_inputs
from forensic.scenarios import get_scenario
from forensic.simulator import simulate


def _outputs(detected: list[int], isolated: list[int], rc: float, psi: float) -> BankOutputs:
    K, n = 4, len(detected)
    r_c = np.full((1, K, n), rc)
    psi_m = np.full((1, K, n), psi)
    return BankOutputs(r_m=None, r_c=r_c, psi_m=psi_m, valid=np.ones((1, K, n), dtype=bool),
                       detected_k=np.array([detected]), isolated_k=np.array([isolated]),
                       gap_starts=np.zeros((1, K, n), dtype=bool), peak_r_c=np.full((1, n), rc),
                       peak_psi=np.full((1, n), abs(psi)))


def test_flags_are_the_earlier_of_the_parts_and_series_in_the_fixed_units() -> None:
    fixed = _outputs([-1, 3, 1], [-1, -1, 2], rc=0.1, psi=0.3)
    aware = _outputs([2, 1, -1], [2, -1, -1], rc=2.0, psi=-0.5)
    out = combine_outputs(fixed, aware, j_ds=0.25, j_is=0.75)
    assert out.detected_k.tolist() == [[2, 1, 1]]
    assert out.isolated_k.tolist() == [[2, -1, 2]]
    assert out.r_c is not None and np.allclose(out.r_c, 0.5)  # 2 thresholds of the aware part = 2 J_DS
    assert out.psi_m is not None and np.allclose(out.psi_m, -0.375)  # ratios 0.3 / 0.75 = 0.4 < 0.5: the aware part
    assert np.allclose(out.peak_r_c, 0.5) and np.allclose(out.peak_psi, 0.375)


def test_psi_takes_the_part_with_the_larger_ratio() -> None:
    fixed = _outputs([1], [1], rc=0.3, psi=0.6)  # 0.8 of J_IS
    aware = _outputs([1], [-1], rc=0.5, psi=-0.4)  # 0.4 of its threshold
    out = combine_outputs(fixed, aware, 0.25, 0.75)
    assert out.psi_m is not None and np.allclose(out.psi_m, 0.6)
    aware = _outputs([1], [1], rc=0.5, psi=-1.2)
    out = combine_outputs(fixed, aware, 0.25, 0.75)
    assert out.psi_m is not None and np.allclose(out.psi_m, -0.9)


@pytest.mark.parametrize("name, detected, isolated", [
    ("paper-v2v-replay", [3], []),
    ("paper-v2i-fdi", [8], [8]),
    ("paper-v2x-mixed", [5, 6, 7], [6]),
])
def test_paper_case_studies_keep_their_verdicts(name: str, detected: list[int], isolated: list[int]) -> None:
    sc = get_scenario(name)
    tr = simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=1)
    _, inp = trace_to_inputs(tr, 1.0)
    out = run_bank(inp, BankConfig(variant="combined"))
    assert [i + 1 for i, k in enumerate(out.detected_k[0]) if k >= 0] == detected
    assert [i + 1 for i, k in enumerate(out.isolated_k[0]) if k >= 0] == isolated
    start = {"paper-v2v-replay": 25.0, "paper-v2i-fdi": 20.0, "paper-v2x-mixed": 25.0}[name]
    first = min(inp.t_s[out.detected_k[0][i - 1]] for i in detected)
    assert start <= first <= start + 5.0
    # never later than either part alone
    for part in ("recovered-control", "control-residual"):
        alone = run_bank(inp, BankConfig(variant=part), series=False)
        for i in detected:
            if alone.detected_k[0][i - 1] >= 0:
                assert out.detected_k[0][i - 1] <= alone.detected_k[0][i - 1]
    assert out.noise is not None and out.r_c is not None


def test_thresholds_apply_to_the_fixed_part_and_calibration_calibrates_it() -> None:
    from forensic.impairments import GRADES
    from forensic.self_calibration import thresholds_for_impairments

    assert "combined" in VARIANTS
    assert BankConfig(variant="combined").j_ds == pytest.approx(0.25)
    base = BankConfig(variant="combined")
    j = thresholds_for_impairments(base, GRADES["low"], n_vehicles=4, duration_s=20.0, runs=5)
    j_rc = thresholds_for_impairments(replace(base, variant="recovered-control"), GRADES["low"], n_vehicles=4,
                                      duration_s=20.0, runs=5)
    assert j == j_rc
    with pytest.raises(ConfigError, match="reference path"):
        sc = get_scenario("nominal-highway").with_options(duration_s=5.0)
        _, inp = trace_to_inputs(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), 1.0)
        run_bank_reference(inp, base)
