"""The streamed replay of the noise-aware variants (``control-residual``, ``combined``)
against the whole-log replay, on logs cut into segments (a small ``NoiseOptions.segment_s``):
the same findings (JSON apart from ``generated_at`` and the residual file's name) and the
same residual series, with lost V2V messages, a data gap and a headway dropout across
segment edges, a mode change, a jittered heterogeneous platoon; and the dispatch."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from forensic.app.options import ReplayOptions
from forensic.app.pipeline import replay_trace
from forensic.findings import write_findings
from forensic.observer import BankConfig
from forensic.replay import model_from_meta, replay
from forensic.replay_stream import replay_streamed, stream_reason
from forensic.replay_stream_aware import _Flags
from forensic.trace import read_metadata, read_trace
from tests.forensic.test_replay_stream import _same, _trace


def _config(path: Path, options: ReplayOptions, **noise: float) -> tuple[BankConfig, dict]:
    meta = read_metadata(path)
    model, info = options.platoon_model(model_from_meta(meta, path), bool((meta.get("platoon") or {}).get("model")))
    config = options.bank_config(model)
    return replace(config, noise=replace(config.noise, **noise)), info


def _both(path: Path, options: ReplayOptions, out: Path, chunk: int = 64, **noise: float) -> dict:
    """The whole-log and the streamed replay with these noise options; the whole-log findings."""
    config, info = _config(path, options, **noise)
    trace = read_trace(path)
    model = config.model
    result = replay(trace, config, options.default_mode(model), calibration=options.calibration())
    whole = out / "whole" / "f.json"
    write_findings(result, trace, path, whole, extra_inputs=[], model_info=info)
    streamed = out / "streamed" / "f.json"
    doc = replay_streamed(path, read_metadata(path), config, options.default_mode(model), options.calibration(),
                          streamed, extra_inputs=[], model_info=info, chunk_samples=chunk, batch_rows=97)
    assert doc is not None
    _same(whole, streamed)
    assert not list(streamed.parent.glob(".forensic-replay-*"))  # the spool is removed
    return json.loads(whole.read_text())


SEGMENTS = {"segment_s": 16.0, "segment_overlap_s": 6.0, "scale_from_s": 10.0}


@pytest.mark.parametrize("variant", ["control-residual", "combined"])
def test_a_segmented_log_streamed_equals_the_whole_log(tmp_path: Path, variant: str) -> None:
    """Segment edges at 16, 32 and 48 s: the first inside vehicle 3's data gap (15-18 s), the
    second at the end of vehicle 5's headway dropout (30-32 s); the mode changes at 10 s."""
    doc = _both(_trace(tmp_path), ReplayOptions.parse(variant=variant), tmp_path, **SEGMENTS)
    assert [s["start_s"] for s in doc["noise"]["segments"]] == [0.0, 16.0, 32.0, 48.0]
    assert doc["noise"]["segments"][1]["processed_from_s"] == 10.0
    kinds = {e["type"] for v in doc["vehicles"] for e in v["events"]}
    assert "data_gap" in kinds and doc["summary"]["v2x_detected"]  # the cases the fixture is for


def test_a_segment_edge_at_the_mode_change(tmp_path: Path) -> None:
    """Segments of 10 s: an edge at the mode change (10 s), and the warm-up of the segment
    from 20 s starting (16 s) within vehicle 3's data gap (15-18 s)."""
    doc = _both(_trace(tmp_path), ReplayOptions.parse(variant="control-residual"), tmp_path, chunk=13,
                segment_s=10.0, segment_overlap_s=4.0, scale_from_s=8.0)
    assert [s["start_s"] for s in doc["noise"]["segments"]][:3] == [0.0, 10.0, 20.0]


@pytest.mark.parametrize("loss", ["either", "drop"])
def test_segmented_streamed_replay_under_each_loss_policy(tmp_path: Path, loss: str) -> None:
    options = ReplayOptions.parse(variant="control-residual", v2v_loss=loss)
    doc = _both(_trace(tmp_path), options, tmp_path, segment_s=25.0, segment_overlap_s=10.0, scale_from_s=10.0)
    assert len(doc["noise"]["segments"]) == 2  # 60 s in 25 s segments: the last takes the rest


@pytest.mark.parametrize("variant", ["control-residual", "combined"])
def test_an_unsegmented_log_streamed_equals_the_whole_log(tmp_path: Path, variant: str) -> None:
    doc = _both(_trace(tmp_path), ReplayOptions.parse(variant=variant), tmp_path, chunk=7)
    assert "segments" not in doc["noise"]


def test_a_segmented_jittered_heterogeneous_platoon_streamed(tmp_path: Path) -> None:
    """The regular grid of a jittered log, a follower law per vehicle, a late and a leaving vehicle."""

    from forensic.trace import write_trace
    from tests.forensic.test_replay_stream import jittered_heterogeneous_trace

    path = write_trace(jittered_heterogeneous_trace(), tmp_path / "het.parquet")
    doc = _both(path, ReplayOptions.parse(variant="control-residual"), tmp_path, **SEGMENTS)
    assert doc["config"]["thresholds_source"]["grid"]["kind"] == "regular"
    assert len(doc["noise"]["segments"]) >= 2


@pytest.mark.parametrize("cores", [1, 2])
def test_the_link_tests_beside_the_detector_or_after_it_give_the_whole_logs_findings(
        tmp_path: Path, cores: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each segment's link tests on a thread of their own (two cores) or after its detector
    (one core): the whole log's findings and series either way."""
    import forensic.replay_stream_aware as rsa

    pools: list[object] = []
    real = rsa.control_residuals

    def spy(inputs, config, flags=None, link_pool=None):  # type: ignore[no-untyped-def]
        pools.append(link_pool)
        return real(inputs, config, flags, link_pool=link_pool)

    monkeypatch.setattr(rsa, "_cores", lambda: cores)
    monkeypatch.setattr(rsa, "control_residuals", spy)
    doc = _both(_trace(tmp_path), ReplayOptions.parse(variant="control-residual"), tmp_path, **SEGMENTS)
    assert len(doc["noise"]["segments"]) == 4 and len(pools) == 4
    assert all((p is not None) == (cores > 1) for p in pools)


def test_the_flags_folded_block_by_block_are_the_whole_logs() -> None:
    """Detection at the first crossing, the isolator from there on, peaks and data gaps, over
    blocks of 1 to 50 samples, against one block of the whole series."""
    rng = np.random.default_rng(4)
    K, n = 200, 5
    stat = np.where(rng.random((K, 1, n)) < 0.1, np.nan, rng.random((K, 1, n)) * 1.2)
    evaluated = rng.random((K, 1, n)) < 0.9
    iso = rng.normal(size=(K, 1, n))
    j_iso = np.full((K, 1, n), 0.8)
    present = rng.random((K, 1, n)) < 0.8
    present[:20, 0, 2] = False  # a late vehicle
    restart = rng.random((K, 1, n)) < 0.05
    whole = _Flags(n, 1.0, 1.0)
    psi_w, gaps_w = whole.block(0, stat, evaluated, iso, j_iso, present, restart)
    assert (whole.detected >= 0).any() and (whole.isolated >= 0).any() and gaps_w.any()
    for size in (1, 7, 50):
        f = _Flags(n, 1.0, 1.0)
        parts = [f.block(k0, *(x[k0:k0 + size] for x in (stat, evaluated, iso, j_iso, present, restart)))
                 for k0 in range(0, K, size)]
        np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), psi_w)
        np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), gaps_w)
        for name in ("detected", "isolated", "peak_rc", "peak_psi"):
            np.testing.assert_array_equal(getattr(f, name), getattr(whole, name))


def test_forensic_replay_streams_the_noise_aware_variants_unless_calibrated(tmp_path: Path) -> None:
    path = _trace(tmp_path)
    for variant in ("control-residual", "combined"):
        options = ReplayOptions.parse(variant=variant)
        config, _ = _config(path, options)
        assert stream_reason(config, options.calibration()) is None
        whole = tmp_path / f"{variant}-whole.json"
        replay_trace(path, options, whole, trace=read_trace(path))
        cli = tmp_path / f"{variant}-cli.json"
        replay_trace(path, options, cli)  # what `forensic replay` runs: streamed
        _same(whole, cli)
        assert json.loads(cli.read_text())["config"]["thresholds_source"]["applied"] == (
            "derived" if variant == "control-residual" else "fixed")
    calibrated = ReplayOptions.parse(variant="control-residual", threshold_policy="calibrated")
    config, _ = _config(path, calibrated)
    assert stream_reason(config, calibrated.calibration()) is not None


def test_threshold_policies_of_the_noise_aware_variants(tmp_path: Path) -> None:
    """``fixed``: streamed, equal to the whole log; ``combined`` under ``auto`` on a log the
    estimate finds noisy (``mid``): its thresholds are calibrated on the log, so it takes
    the whole-log path, and `forensic replay` gives the whole-log findings."""
    from forensic.impairments import GRADES
    from forensic.profiles import builtin_profile
    from forensic.scenarios import BUILTIN_SCENARIOS
    from forensic.simulator import simulate
    from forensic.trace import write_trace

    sc = replace(BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=60.0, rate_hz=10.0),
                 impairments=GRADES["mid"])
    path = write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s), seed=5), tmp_path / "mid.parquet")
    for variant in ("control-residual", "combined"):
        doc = _both(path, ReplayOptions.parse(variant=variant, threshold_policy="fixed"), tmp_path / variant, **SEGMENTS)
        assert doc["config"]["thresholds_source"]["applied"] == "fixed"
    options = ReplayOptions.parse(variant="combined")
    config, info = _config(path, options)
    assert replay_streamed(path, read_metadata(path), config, options.default_mode(config.model), options.calibration(),
                           tmp_path / "s" / "f.json", extra_inputs=[], model_info=info) is None
    whole, cli = tmp_path / "whole.json", tmp_path / "cli.json"
    replay_trace(path, options, whole, trace=read_trace(path))
    replay_trace(path, options, cli)
    _same(whole, cli)
    assert json.loads(whole.read_text())["config"]["thresholds_source"]["applied"] == "calibrated"
