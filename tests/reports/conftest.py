"""Fixtures of the reporter tests: the paper's scenarios simulated, replayed and on disk."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from forensic.findings import write_findings
from forensic.observer import BankConfig
from forensic.profiles import builtin_profile
from forensic.replay import model_of, replay
from forensic.scenarios import get_scenario
from forensic.simulator import simulate
from forensic.trace import Trace, read_trace, write_trace

PAPER = ("paper-v2v-replay", "paper-v2i-fdi", "paper-v2x-mixed")


def simulate_trace(name: str, path: Path, duration_s: float | None = None) -> Path:
    """Simulate a built-in scenario into a trace file."""
    sc = get_scenario(name).with_options(duration_s=duration_s)
    return write_trace(simulate(sc, builtin_profile(sc.profile, sc.duration_s)), path)


def replay_to(trace_path: Path, findings_path: Path) -> Path:
    """Replay a trace with the default bank (as `forensic replay`) and write the findings."""
    trace = read_trace(trace_path)
    result = replay(trace, BankConfig(model=model_of(trace)))
    write_findings(result, trace, trace_path, findings_path)
    return findings_path


def write_modified(trace: Trace, path: Path, edit: Callable[[Trace], Trace]) -> Path:
    """Write an edited copy of a trace."""
    return write_trace(edit(trace), path)


@pytest.fixture(scope="session")
def paper_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """scenario name -> findings path (trace and residual series beside it)."""
    root = tmp_path_factory.mktemp("paper")
    out = {}
    for name in PAPER:
        trace = simulate_trace(name, root / f"{name}.parquet")
        out[name] = replay_to(trace, root / f"{name}.json")
    return out


@pytest.fixture(scope="session")
def nominal_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60 s nominal highway drive, replayed."""
    root = tmp_path_factory.mktemp("nominal")
    trace = simulate_trace("nominal-highway", root / "nominal.parquet", duration_s=60.0)
    return replay_to(trace, root / "nominal.json")


#: A log string that would run if the report did not escape it (it sets the page title).
PAYLOAD = ('cav-06"><script>document.title="PWNED"</script>'
           '<img src=x onerror="document.title=\'PWNED\'">')


def plant(trace: Trace, vehicle: int, payload: str) -> Trace:
    """A copy of the trace whose vehicle has ``payload`` as id (also in the provenance)."""
    import polars as pl

    ids = list(trace.vehicle_ids)
    ids[vehicle] = payload
    frame = trace.frame.with_columns(
        pl.when(pl.col("vehicle") == vehicle).then(pl.lit(payload)).otherwise(pl.col("vehicle_id"))
        .alias("vehicle_id"))
    meta = dict(trace.meta)
    meta["platoon"] = dict(meta["platoon"], vehicle_ids=ids)
    meta["provenance"] = [dict(p, path=payload) for p in meta.get("provenance") or []]
    meta["warnings"] = [{"source": payload, "location": "row 1", "message": payload, "count": 1}]
    return Trace(frame, meta, None)


@pytest.fixture(scope="session")
def payload_run(tmp_path_factory: pytest.TempPathFactory, paper_runs: dict[str, Path]) -> Path:
    """The mixed scenario with a script payload as vehicle 6's id, replayed."""
    root = tmp_path_factory.mktemp("payload")
    src = read_trace(paper_runs["paper-v2x-mixed"].with_suffix(".parquet"))
    trace = write_trace(plant(src, 6, PAYLOAD), root / "payload.parquet")
    return replay_to(trace, root / "payload.json")
