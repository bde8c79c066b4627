"""Small inputs of the application-layer tests, built once per session in a temporary folder."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from forensic.cli.app import app

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
runner = CliRunner()


def cli(*args: str | Path) -> tuple[int, str, str]:
    """Run the CLI; ``(exit code, stdout, stderr)``."""
    res = runner.invoke(app, [str(a) for a in args])
    return res.exit_code, res.stdout, res.stderr


@dataclass(frozen=True)
class Inputs:
    """Files every command of the guard test can read."""

    root: Path
    trace: Path      # a simulated trace (5 s)
    nov2v: Path      # the same trace without any V2V message
    findings: Path   # its findings (residual series beside)
    gains: Path      # a gains file from `forensic design`
    mcap: Path       # a recorded log
    bag: Path        # a ROS 2 bag folder
    config: Path     # a design TOML


@pytest.fixture(scope="session")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Inputs:
    import polars as pl

    from forensic.trace import Trace, read_trace, write_trace

    root = tmp_path_factory.mktemp("app-inputs")
    trace = root / "t.parquet"
    code, _, err = cli("simulate", "paper-v2i-fdi", "--duration", "30", "--out", trace)
    assert code == 0, err
    t = read_trace(trace)
    frame = t.frame.with_columns(pl.lit(None, dtype=pl.Float64).alias("v2v_u_rx_mps2"))
    nov2v = write_trace(Trace(frame.drop([c for c in frame.columns if c.startswith("truth_")]), t.meta),
                        root / "nov2v.parquet")
    findings = root / "f.json"
    code, _, err = cli("replay", trace, "--out", findings)
    assert code == 0, err
    gains = root / "g.json"
    code, _, err = cli("design", "--out", gains)
    assert code == 0, err
    mcap = root / "log.mcap"
    shutil.copy(SAMPLES / "logs" / "paper-v2i-fdi.mcap", mcap)
    bag = root / "run.ros2"
    shutil.copytree(SAMPLES / "logs" / "paper-v2i-fdi.ros2", bag)
    config = root / "design.toml"
    config.write_text("[design]\nmu = 0.5\n", encoding="utf-8")
    return Inputs(root, trace, nov2v, findings, gains, mcap, bag, config)


def fingerprint(path: Path) -> dict[str, tuple[int, int, bytes]]:
    """size, mtime and bytes of every file under ``path`` (or of the file)."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {p.as_posix(): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes()) for p in files}
