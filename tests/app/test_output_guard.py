"""No command writes over any of its inputs: one parametrised test across every writing command.

Each case names an input as an output (directly, through a symbolic link, as a hard link,
or inside a ROS 2 bag folder); the command must refuse with one line, exit 3, and leave
every byte, size and mtime of the evidence unchanged.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from forensic.app.guard import OutputGuard, OutputRefused
from tests.app.conftest import Inputs, cli, fingerprint

Case = Callable[[Inputs, Path], tuple[list[str | Path], Path]]


def _copy(src: Path, tmp: Path) -> Path:
    dst = tmp / src.name
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copy2(src, dst)
    return dst


def _hardlink(src: Path, tmp: Path, name: str) -> Path:
    link = tmp / name
    os.link(src, link)
    return link


def _symlink(src: Path, tmp: Path, name: str) -> Path:
    link = tmp / name
    link.symlink_to(src)
    return link


def ingest_over_source(i: Inputs, tmp: Path):
    src = _copy(i.mcap, tmp)
    return ["ingest", src, "--out", src], src


def ingest_into_bag(i: Inputs, tmp: Path):
    bag = _copy(i.bag, tmp)
    db3 = next(bag.glob("*.db3*"))
    return ["ingest", bag, "--out", db3], bag


def ingest_new_file_inside_bag(i: Inputs, tmp: Path):
    bag = _copy(i.bag, tmp)
    return ["ingest", bag, "--out", bag / "x.parquet"], bag


def ingest_bag_file_named(i: Inputs, tmp: Path):
    bag = _copy(i.bag, tmp)
    db3 = next(bag.glob("*.db3*"))
    return ["ingest", db3, "--out", bag / "metadata.yaml"], bag


def ingest_hard_link(i: Inputs, tmp: Path):
    src = _copy(i.mcap, tmp)
    return ["ingest", src, "--out", _hardlink(src, tmp, "link.parquet")], src


def ingest_hard_link_inside_bag(i: Inputs, tmp: Path):
    bag = _copy(i.bag, tmp)
    db3 = next(bag.glob("*.db3*"))
    return ["ingest", bag, "--out", _hardlink(db3, tmp, "out.parquet")], bag


def ingest_symlink(i: Inputs, tmp: Path):
    src = _copy(i.mcap, tmp)
    return ["ingest", src, "--out", _symlink(src, tmp, "link.parquet")], src


def simulate_over_profile(i: Inputs, tmp: Path):
    prof = _copy(i.trace, tmp)
    return ["simulate", "paper-v2i-fdi", "--profile", prof, "--out", prof], prof


def simulate_record_over_profile(i: Inputs, tmp: Path):
    prof = _copy(i.trace, tmp)
    return ["simulate", "paper-v2i-fdi", "--profile", prof, "--out", tmp / "o.parquet",
            "--record", _hardlink(prof, tmp, "rec.mcap")], prof


def replay_over_trace(i: Inputs, tmp: Path):
    t = _copy(i.trace, tmp)
    return ["replay", t, "--out", t], t


def replay_residuals_over_trace(i: Inputs, tmp: Path):
    t = _copy(i.trace, tmp)
    os.replace(t, tmp / "x.residuals.parquet")
    t = tmp / "x.residuals.parquet"
    return ["replay", t, "--out", tmp / "x.json"], t


def replay_over_gains(i: Inputs, tmp: Path):
    g = _copy(i.gains, tmp)
    return ["replay", i.trace, "--gains", g, "--out", g], g


def replay_over_gains_symlink(i: Inputs, tmp: Path):
    g = _copy(i.gains, tmp)
    return ["replay", i.trace, "--gains", g, "--out", _symlink(g, tmp, "out.json")], g


def report_over_findings(i: Inputs, tmp: Path):
    f = _copy(i.findings, tmp)
    return ["report", f, "--html", f], f


def report_over_its_trace(i: Inputs, tmp: Path):
    return ["report", i.findings, "--json", _hardlink(i.trace, tmp, "inc.json")], i.trace


def report_mcap_over_override(i: Inputs, tmp: Path):
    t = _copy(i.trace, tmp)
    return ["report", i.findings, "--trace", t, "--mcap", t], t


def audit_into_a_bag(i: Inputs, tmp: Path):
    bag = _copy(i.bag, tmp)
    return ["audit", bag, "--out", bag / "audit"], bag


def audit_over_a_log(i: Inputs, tmp: Path):
    src = _copy(i.mcap, tmp)
    return ["audit", tmp, "--out", src], src


def design_over_config(i: Inputs, tmp: Path):
    c = _copy(i.config, tmp)
    return ["design", "--config", c, "--out", c], c


def calibrate_over_gains(i: Inputs, tmp: Path):
    g = _copy(i.gains, tmp)
    return ["calibrate", "--runs", "6", "--duration", "2", "--gains", g, "--out", g], g


def calibrate_over_profile_trace(i: Inputs, tmp: Path):
    t = _copy(i.trace, tmp)
    return ["calibrate", "--runs", "6", "--duration", "2", "--profiles", f"{t}:highway", "--out", t], t


def evaluate_over_gains(i: Inputs, tmp: Path):
    g = _copy(i.gains, tmp)
    return ["evaluate", "--runs", "6", "--duration", "2", "--gains", g, "--out", g], g


def evaluate_html_over_thresholds(i: Inputs, tmp: Path):
    t = _copy(i.gains, tmp)  # any file named as --thresholds is an input, valid or not
    return ["evaluate", "--runs", "6", "--duration", "2", "--thresholds", t, "--html", t], t


def identify_over_its_trace(i: Inputs, tmp: Path):
    t = _copy(i.trace, tmp)
    return ["identify", t, "--out", t], t


CASES: list[Case] = [
    ingest_over_source, ingest_into_bag, ingest_new_file_inside_bag, ingest_bag_file_named, ingest_hard_link,
    ingest_hard_link_inside_bag, ingest_symlink, simulate_over_profile, simulate_record_over_profile,
    replay_over_trace, replay_residuals_over_trace, replay_over_gains, replay_over_gains_symlink,
    report_over_findings, report_over_its_trace, report_mcap_over_override, audit_into_a_bag, audit_over_a_log,
    design_over_config, calibrate_over_gains, calibrate_over_profile_trace, evaluate_over_gains,
    evaluate_html_over_thresholds, identify_over_its_trace,
]

#: Options that name a file or folder a command writes.
OUTPUT_OPTIONS = {"--out", "--html", "--mcap", "--record"}


def writing_commands() -> set[str]:
    """Every command of the CLI with an output option (read from the application itself)."""
    import typer.main

    from forensic.cli.app import app

    group = typer.main.get_command(app)
    return {name for name, cmd in group.commands.items()  # type: ignore[attr-defined]
            if any(opt in OUTPUT_OPTIONS for p in cmd.params for opt in p.opts)}


def test_every_writing_command_is_covered() -> None:
    """Every command that writes appears in at least one case."""
    assert {"ingest", "simulate", "replay", "report", "audit", "design", "calibrate", "evaluate",
            "identify"} <= writing_commands()
    assert {c.__name__.split("_")[0] for c in CASES} == writing_commands()


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.__name__)
def test_no_command_writes_over_an_input(case: Case, inputs: Inputs, tmp_path: Path) -> None:
    args, protected = case(inputs, tmp_path)
    before = fingerprint(protected)
    listing = sorted(p.name for p in tmp_path.iterdir())
    code, stdout, stderr = cli(*args)
    assert code == 3, (stdout, stderr)
    assert stderr.count("\n") == 1 and stderr.startswith("error: "), stderr
    assert "input" in stderr, stderr
    assert "Traceback" not in stderr + stdout
    assert fingerprint(protected) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == listing  # nothing new beside the evidence


def test_guard_api(tmp_path: Path) -> None:
    data = tmp_path / "in.bin"
    data.write_bytes(b"evidence")
    guard = OutputGuard.reading([data, None, tmp_path / "missing"])
    guard.check("out", tmp_path / "new.json")
    guard.check("out", None)
    with pytest.raises(OutputRefused, match="is an input"):
        guard.check("out", data)
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(OutputRefused, match="not a regular file"):
        guard.check("out", tmp_path / "fifo")
    with pytest.raises(OutputRefused, match="not a folder"):
        guard.check("out", tmp_path / "fifo", folder=True)
    with pytest.raises(OutputRefused, match="is not a folder"):
        guard.check("out", data / "x.json")  # a parent that is a file
    with pytest.raises(OutputRefused, match="hard link"):
        os.link(data, tmp_path / "twin.bin")
        guard.check("out", tmp_path / "twin.bin")


@pytest.mark.parametrize("fmt", ["auto", "epa", "openacc", "ngsim", "mcap"])
def test_a_fifo_as_input_is_refused_before_it_is_opened(tmp_path: Path, fmt: str) -> None:
    fifo = tmp_path / "in.fifo"
    os.mkfifo(fifo)
    code, stdout, stderr = cli("ingest", fifo, "--format", fmt, "--out", tmp_path / "t.parquet")
    assert code == 3 and "not a regular file" in stderr and stderr.count("\n") == 1
    assert not (tmp_path / "t.parquet").exists()
