"""``forensic design``: Theorem 1 as printed, the sound LMI design, the gains file, the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from forensic.cli.app import EXIT_INPUT, app
from forensic.design import (
    DesignResult,
    design_gains,
    design_mode,
    evaluate_paper_gains,
    sensitivity_dc_gains,
)
from forensic.design_config import DesignConfig, DesignSettings, load_design_config
from forensic.errors import ConfigError, ModelError
from forensic.gains import GAINS_FORMAT, load_gains, read_gains_document, write_gains
from forensic.lmi import brl_lmi, frequency_response, lyapunov_lmi, uncertainty_input
from forensic.model import PlatoonModel, matrices_for
from forensic.paper import DEFAULT_C, J_DS, J_IS, PAPER_GAINS
from forensic.theorem1 import lambda2_literal


@pytest.fixture(scope="module")
def result() -> DesignResult:
    return design_gains(DesignConfig())


@pytest.fixture(scope="module")
def good_doc(result: DesignResult) -> dict[str, Any]:
    return json.loads(json.dumps(result.gains_document()))


# --- the paper's constants -------------------------------------------------------------


def test_paper_constants() -> None:
    assert PAPER_GAINS[1].shape == PAPER_GAINS[2].shape == (4, 2)
    assert PAPER_GAINS[1][:, 0].tolist() == [3.0, 0.2, 5.0, 0.9]
    assert PAPER_GAINS[2][:, 1].tolist() == [1.2, 0.2, 0.8, 0.2]
    assert DEFAULT_C.tolist() == [[0, 1, 0, 0], [0, 0, 1, 0]]
    assert (J_DS, J_IS) == (0.25, 0.75)


# --- Theorem 1 as printed --------------------------------------------------------------


def test_lambda2_change_of_variables_matches_the_printed_formula() -> None:
    """lambda2_literal(p, z = p L[0,:], c) equals Table tab:th1_var's Lambda_2 for any L, beta."""
    rng = np.random.default_rng(7)
    model, C = PlatoonModel(), DEFAULT_C
    e1 = np.eye(4)[:, :1]
    for index in (1, 2):
        F = matrices_for(model, index)
        for _ in range(5):
            L = rng.normal(size=(4, 2)) * 3
            p = float(rng.uniform(0.1, 10))
            betas = rng.uniform(0.5, 5, size=5)
            E = [F.D, np.eye(4), np.eye(4), np.eye(4), np.eye(4)]  # D, E_alpha, E_theta, E_theta_alpha, I
            frakN = p * (e1 @ e1.T)
            AL = F.A - L @ C
            printed = AL.T @ frakN + frakN @ AL
            printed = printed + sum((1 / b) * frakN @ X @ X.T @ frakN for b, X in zip(betas, E, strict=True))
            c = sum(p**2 * float(np.sum((X.T @ e1) ** 2)) / b for b, X in zip(betas, E, strict=True))
            ours = lambda2_literal(F.A, C, p, p * L[0, :], c)
            np.testing.assert_allclose(ours, printed, atol=1e-12)
            for v in np.eye(4)[:, 1:].T:  # null space of N: exactly zero, so never < 0
                assert v @ printed @ v == pytest.approx(0.0, abs=1e-12)


def test_literal_theorem1_is_infeasible_with_null_space_evidence(result: DesignResult) -> None:
    lit = result.literal_theorem1
    assert lit["feasible"] is False
    assert lit["constants"]["lambda_min_NtN"] == 0.0
    assert lit["constants"]["rank_frak_N"] == 1
    assert lit["constants"]["gamma_1"] is None
    for key in ("1", "2"):
        dss = lit["modes"][key]["dss"]
        assert dss["strict_status"] == "infeasible"
        assert dss["best_margin_status"] == "optimal"
        assert -1e-6 <= dss["best_margin"] <= 1e-7  # the best Lambda_2 <= -t I has t = 0
        assert dss["best_lambda2_max_eig"] >= -1e-9
        assert dss["best_vT_lambda2_v"] == [0.0, 0.0, 0.0]
        assert dss["null_space_basis"] == [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        cert = dss["farkas_certificate"]
        assert cert["Z_min_eig"] >= 0 and cert["max_abs_trace_Z_Fi"] == 0.0 and cert["trace_Z_F0"] == 0.0
        assert cert["trace_Z_margin"] > 0
        # the paper's own gains give an indefinite Lambda_1 (p = 1): one eigenvalue > 0
        assert max(dss["paper_gain_lambda1_eigenvalues_p1"]) > 0
        sens = lit["modes"][key]["sensitivity"]
        assert sens["feasible"] is False and sens["status"] == "infeasible"
        rob = lit["modes"][key]["robustness"]
        assert rob["depends_on_L"] is False
        for row in rob["min_rho_1_by_gamma_1_cap"]:
            assert row["status"] == "optimal"
            assert row["rho_1"] == pytest.approx(row["rho_1_expected"], rel=1e-3)
        assert all(pt["max_eig"] < 0 for pt in rob["feasible_points"])


# --- the sound design ------------------------------------------------------------------


def test_sound_design_is_feasible_and_rechecks_for_both_modes(result: DesignResult, good_doc: dict) -> None:
    cfg = result.config
    s = cfg.settings
    Bw, e1 = uncertainty_input(), np.eye(4)[:, :1]
    for index in (1, 2):
        entry = good_doc["modes"][str(index)]
        cert = entry["certificate"]
        assert cert["solver"] == "CLARABEL" and cert["status"] == "optimal"
        L, P = np.array(entry["L"]), np.array(cert["P"])
        assert entry["M"] == entry["L"]
        A = matrices_for(cfg.model, index).A
        AL = A - L @ cfg.C
        eig = np.linalg.eigvals(AL)
        assert eig.real.max() == pytest.approx(cert["max_real_eig"], abs=1e-9)
        assert eig.real.max() <= -s.decay_rate_per_s  # certified decay rate
        # re-assemble every LMI from the file's P and L (not the solver's word)
        PAL = P @ AL
        assert np.linalg.eigvalsh(P).min() >= s.lyapunov_min_eig * (1 - 1e-6)
        assert np.trace(P) <= s.trace_bound * (1 + 1e-6)
        assert np.linalg.norm(L, 2) <= s.gain_bound * (1 + 1e-6)
        assert np.linalg.eigvalsh(lyapunov_lmi(PAL, P, s.decay_rate_per_s)).max() < 0
        assert np.linalg.eigvalsh(brl_lmi(PAL, P, Bw, cert["gamma_w"], np.block)).max() < 0
        assert np.linalg.eigvalsh(brl_lmi(PAL, P, e1, cert["gamma_s"], np.block)).max() < 0
        assert cert["lmi_recheck"]["passed"] is True
        assert cert["rho1"] == pytest.approx(cert["gamma_w"] ** 2)
        # the bounds hold against an independent frequency sweep
        b = matrices_for(cfg.model, index).D[:, 3:4]
        w = np.logspace(-3, 3, 601)
        G = frequency_response(AL, np.hstack([Bw, b]), w)
        assert (np.linalg.norm(G[:, :3], axis=1) ** 2).max() <= cert["rho1"]
        assert (np.abs(G[w <= s.sensitivity_band_rad_s, 3]) ** 2).min() >= cert["rho2"]
        analysis = cert["analysis"]
        assert analysis["robustness"]["verified"] and analysis["sensitivity_gkyp"]["verified"]
        assert analysis["robustness"]["rho1"] <= cert["rho1"] * (1 + 1e-6)
        assert analysis["sensitivity_gkyp"]["rho2"] >= cert["rho2"]
        assert analysis["measured"]["hinf2_w_to_r"] == pytest.approx(analysis["robustness"]["rho1"], rel=1e-3)


def test_attack_dc_gain_identity() -> None:
    """G_f(s) = g0 (1 - s T_w1(s)) for any L when C does not measure h."""
    cfg = DesignConfig()
    rng = np.random.default_rng(3)
    for index in (1, 2):
        A, b = matrices_for(cfg.model, index).A, matrices_for(cfg.model, index).D[:, 3:4]
        g0 = sensitivity_dc_gains(cfg, index)["v2v"]
        assert g0 == pytest.approx(-1 / cfg.model.mode(index).gains[0])
        L = rng.normal(size=(4, 2))
        w = np.array([0.0, 0.1, 1.0, 10.0])
        G = frequency_response(A - L @ cfg.C, np.hstack([b, np.eye(4)[:, :1]]), w)
        np.testing.assert_allclose(G[:, 0], g0 * (1 - 1j * w * G[:, 1]), atol=1e-12)


def test_mu_trades_rho1_against_rho2() -> None:
    low, high = DesignConfig().with_mu(0.1), DesignConfig().with_mu(0.9)
    for index in (1, 2):
        a, b = design_mode(low, index).certificate, design_mode(high, index).certificate
        assert b["rho1"] < a["rho1"]  # more weight on robustness: smaller rho1
        assert b["rho2"] < a["rho2"]  # ... and a smaller certified sensitivity
        assert a["lmi_recheck"]["passed"] and b["lmi_recheck"]["passed"]


def test_paper_gains_are_evaluated(result: DesignResult) -> None:
    expected_max_re = {1: -0.12, 2: -0.16}  # PAPER_NOTES item 1
    for index in (1, 2):
        cert = result.modes[index].certificate
        pg = cert["paper_gains"]
        assert pg["applicable"] and pg["stable"]
        assert pg["max_real_eig"] == pytest.approx(expected_max_re[index], abs=0.005)
        assert pg["L"] == PAPER_GAINS[index].tolist()
        assert pg["decay"]["feasible"] is False  # 0.5 1/s > the paper gains' decay rate
        assert pg["robustness"]["verified"]
        assert pg["robustness"]["rho1"] == pytest.approx(pg["measured"]["hinf2_w_to_r"], rel=1e-3)
        assert pg["sensitivity_gkyp"]["rho2"] <= pg["measured"]["band_min_gain2_v2v"] * (1 + 1e-6)
        # the certified design beats the printed gains on both factors
        assert cert["analysis"]["robustness"]["rho1"] < pg["robustness"]["rho1"]
        assert cert["analysis"]["sensitivity_gkyp"]["rho2"] > pg["sensitivity_gkyp"]["rho2"]


def test_paper_gains_with_y_h_v_are_unstable_on_the_highway() -> None:
    cfg = DesignConfig(C=np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]]))
    pg = evaluate_paper_gains(cfg, 1)
    assert pg["stable"] is False
    assert pg["max_real_eig"] == pytest.approx(1.25, abs=0.01)
    with pytest.raises(ModelError, match="observer.C"):
        design_gains(cfg)


# --- gains file ------------------------------------------------------------------------


def test_gains_file_round_trip(tmp_path: Path, result: DesignResult) -> None:
    path = write_gains(tmp_path / "sub" / "gains.json", result.gains_document())
    gains, C = load_gains(path, model=PlatoonModel())
    np.testing.assert_array_equal(C, DEFAULT_C)
    assert sorted(gains) == [1, 2]
    for index in (1, 2):
        L, M = gains[index]
        np.testing.assert_array_equal(L, result.modes[index].L)
        np.testing.assert_array_equal(M, result.modes[index].L)
    doc = read_gains_document(path)
    assert doc["format"] == GAINS_FORMAT
    assert doc["modes"]["1"]["name"] == "highway"
    assert doc["modes"]["2"]["certificate"]["status"] == "optimal"
    assert path.read_text() == write_gains(tmp_path / "again.json", doc).read_text()


def _broken(doc: dict, edit: Any) -> dict:
    copy = json.loads(json.dumps(doc))
    edit(copy)
    return copy


BROKEN = [
    ("format", lambda d: d.update(format="forensic.gains/2")),
    ("tool_version", lambda d: d.pop("tool_version")),
    ("C", lambda d: d.update(C=[[0, 1, 0], [0, 0, 1]])),
    ("C[0][1]", lambda d: d["C"][0].__setitem__(1, "one")),
    ("modes", lambda d: d.update(modes={})),
    ("modes.x", lambda d: d["modes"].__setitem__("x", d["modes"]["1"])),
    ("modes.01", lambda d: d["modes"].__setitem__("01", d["modes"]["1"])),
    ("modes.0", lambda d: d["modes"].__setitem__("0", d["modes"]["1"])),
    ("modes.1.name", lambda d: d["modes"]["1"].pop("name")),
    ("modes.1.L", lambda d: d["modes"]["1"].update(L=d["modes"]["1"]["L"][:3])),
    ("modes.2.M", lambda d: d["modes"]["2"]["M"].__setitem__(0, [1.0])),
    ("modes.2.M[1][0]", lambda d: d["modes"]["2"]["M"][1].__setitem__(0, None)),
    ("modes.1.L[0][0]", lambda d: d["modes"]["1"]["L"][0].__setitem__(0, True)),
    ("modes.1.certificate", lambda d: d["modes"]["1"].update(certificate=[1])),
]


@pytest.mark.parametrize(("field", "edit"), BROKEN, ids=[b[0] for b in BROKEN])
def test_gains_file_validation_names_the_field(tmp_path: Path, good_doc: dict, field: str, edit: Any) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_broken(good_doc, edit)))
    with pytest.raises(ConfigError) as err:
        load_gains(path)
    assert f"{field}:" in str(err.value)
    assert str(path) in str(err.value)


def test_gains_file_rejects_non_json_and_non_finite(tmp_path: Path, good_doc: dict) -> None:
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="not JSON"):
        load_gains(path)
    text = json.dumps(good_doc).replace(json.dumps(good_doc["modes"]["1"]["L"][0][0]), "NaN", 1)
    path.write_text(text)
    with pytest.raises(ConfigError, match="non-finite"):
        load_gains(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_gains(tmp_path / "missing.json")


def test_gains_checked_against_the_model(tmp_path: Path, good_doc: dict) -> None:
    only_one = _broken(good_doc, lambda d: d["modes"].pop("2"))
    (tmp_path / "one.json").write_text(json.dumps(only_one))
    assert sorted(load_gains(tmp_path / "one.json").gains) == [1]
    with pytest.raises(ModelError, match="modes.2: missing"):
        load_gains(tmp_path / "one.json", model=PlatoonModel())
    unstable = _broken(good_doc, lambda d: d["modes"]["1"].update(M=[[0, 0], [0, 0], [0, 0], [-50, 0]]))
    (tmp_path / "unstable.json").write_text(json.dumps(unstable))
    with pytest.raises(ModelError, match="modes.1.M: observer not stable"):
        load_gains(tmp_path / "unstable.json", model=PlatoonModel())


# --- configuration ---------------------------------------------------------------------


def test_config_file(tmp_path: Path) -> None:
    path = tmp_path / "design.toml"
    path.write_text(
        "[model]\nengine_time_constant_s = 0.2\n"
        "[observer]\nC = [[0, 1, 0, 0], [0, 0, 1, 0]]\n"
        "[design]\nmu = 0.7\ndecay_rate_per_s = 0.3\nsolver = \"CLARABEL\"\n"
    )
    cfg = load_design_config(path)
    assert cfg.model.engine_time_constant_s == 0.2
    assert cfg.settings.mu == 0.7 and cfg.settings.decay_rate_per_s == 0.3
    assert cfg.with_mu(0.2).settings.mu == 0.2 and cfg.with_mu(None) is cfg
    assert load_design_config(None).settings == DesignSettings()


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[design]\nmu = 1.5\n", "design.mu"),
        ("[design]\nmu = true\n", "design.mu"),
        ("[design]\nspeed = 1\n", "design.speed"),
        ("[design]\nsolver = \"MOSEK\"\n", "design.solver"),
        ("[design]\ngain_bound = 0\n", "design.gain_bound"),
        ("[design]\nlyapunov_min_eig = 30\n", "design.lyapunov_min_eig"),
        ("[observer]\nC = [[0, 1, 0]]\n", "observer.C"),
        ("[observer]\nC = [[0, 1, 0, 0], [0, 2, 0, 0]]\n", "observer.C"),
        ("[observer]\nD = 1\n", "observer.D"),
        ("[model]\nengine_time_constant_s = -1\n", "model"),
        ("[[model.modes]]\nindex = 1\nname = \"x\"\n", "model.modes[0].gains"),
        ("[extra]\nx = 1\n", "extra"),
        ("[design\n", "not valid TOML"),
    ],
)
def test_config_errors_name_the_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        load_design_config(path)


# --- CLI -------------------------------------------------------------------------------


def test_cli_json_is_deterministic_and_writes_gains(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "gains.json"
    first = runner.invoke(app, ["design", "--json", "--out", str(out)])
    assert first.exit_code == 0, first.output
    second = runner.invoke(app, ["design", "--json", "--out", str(out)])
    assert first.stdout == second.stdout
    payload = json.loads(first.stdout)
    assert payload["out"] == str(out)
    assert payload["literal_theorem1"]["feasible"] is False
    assert sorted(payload["gains"]["modes"]) == ["1", "2"]
    assert list(payload) == sorted(payload)
    gains, _ = load_gains(out, model=PlatoonModel())
    np.testing.assert_array_equal(gains[1][0], np.array(payload["gains"]["modes"]["1"]["L"]))
    human = runner.invoke(app, ["design", "--mu", "0.3"])
    assert human.exit_code == 0, human.output
    assert human.stdout == ""
    assert "Theorem 1 as printed: INFEASIBLE" in human.output
    assert "mu = 0.3" in human.output


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    runner = CliRunner()
    bad = runner.invoke(app, ["design", "--mu", "1.5"])
    assert bad.exit_code == 2 and "--mu" in bad.output and "Traceback" not in bad.output  # usage: out of 0..1
    cfg = tmp_path / "h.toml"
    cfg.write_text("[observer]\nC = [[1, 0, 0, 0], [0, 1, 0, 0]]\n")
    bad = runner.invoke(app, ["design", "--config", str(cfg)])
    assert bad.exit_code == EXIT_INPUT and "observer.C" in bad.output
    assert "Traceback" not in bad.output


def test_a_law_no_follower_runs_is_not_certified(tmp_path: Path) -> None:
    """Every follower of the platoon has its own law: the platoon's own law, which none
    runs, is left out of the common-Lyapunov design (it made the OpenACC design infeasible:
    docs/identification.md); a follower beyond the listed ones keeps it in."""
    from forensic import identification as idf
    from forensic.design import certified_laws
    from forensic.observer import BankConfig

    rng = np.random.default_rng(4)
    model = PlatoonModel(followers={i: idf.random_follower_law("acc", rng)[0] for i in (1, 2)})
    assert list(certified_laws(model, 1)) == ["platoon", "follower 1", "follower 2"]
    assert list(certified_laws(model, 1, 2)) == ["follower 1", "follower 2"]
    assert list(certified_laws(model, 1, 3)) == ["platoon", "follower 1", "follower 2"]
    with pytest.raises(ConfigError, match="n_followers"):
        DesignConfig(model=model, n_followers=0)
    # A model file from `forensic identify` says how many followers its logs hold.
    model_file = tmp_path / "MODEL.json"
    model_file.write_text(json.dumps({**model.to_json(), "identification": {
        "followers": {}, "vehicle_ids": ["lead", "f1", "f2"]}}))
    gains = tmp_path / "gains.json"
    res = CliRunner().invoke(app, ["design", "--model", str(model_file), "--out", str(gains)])
    assert res.exit_code == 0, res.output
    doc = json.loads(gains.read_text())
    assert doc["model_source"]["n_followers"] == 2
    for mode in doc["modes"].values():
        cert = mode["certificate"]
        assert cert["laws"] == ["follower 1", "follower 2"] and cert["lmi_recheck"]["passed"]
        assert cert["max_real_eig_over_laws"] < 0
    loaded = load_gains(gains, model)
    cfg = BankConfig(variant="recovered-control", model=model, C=loaded.C,
                     detector_gains={m: g[0] for m, g in loaded.gains.items()},
                     isolator_gains={m: g[1] for m, g in loaded.gains.items()})
    for m in model.modes:
        for who in (1, 2):
            assert np.linalg.eigvals(matrices_for(model, m, who).A - cfg.detector_gains[m] @ loaded.C).real.max() < 0


def test_mode_settings_replace_the_common_ones_for_one_mode(tmp_path: Path) -> None:
    """``[design.modes.N]``: a mode with its own LMI options (the OpenACC platoon needs a
    larger gain bound in mode 1 than its mode 2 can be solved at); recorded in the gains."""
    cfg_file = tmp_path / "design.toml"
    cfg_file.write_text("[design]\ndecay_rate_per_s = 0.4\n[design.modes.2]\ngain_bound = 30.0\n")
    cfg = load_design_config(cfg_file)
    assert cfg.settings_for(1) == cfg.settings and cfg.settings.gain_bound == 20.0
    assert cfg.settings_for(2).gain_bound == 30.0 and cfg.settings_for(2).decay_rate_per_s == 0.4
    result = design_gains(cfg)
    doc = result.gains_document()
    assert doc["mode_settings"]["2"]["gain_bound"] == 30.0 and "1" not in doc["mode_settings"]
    assert result.modes[2].certificate["lmi_recheck"]["L_norm2"] <= 30.0 * (1 + 1e-6)
    assert result.modes[1].certificate["lmi_recheck"]["L_norm2"] <= 20.0 * (1 + 1e-6)
    for text, where in (("[design.modes.7]\ngain_bound = 3.0\n", "design.modes.7"),
                        ("[design.modes.2]\nbogus = 1.0\n", "design.modes.2"),
                        ("[design.modes.2]\ngain_bound = 'x'\n", "design.modes.2.gain_bound")):
        cfg_file.write_text(text)
        with pytest.raises(ConfigError, match=where.replace(".", r"\.")):
            load_design_config(cfg_file)
