"""``forensic audit``: discovery, per-log outputs, index, exit codes, determinism, Dask."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from forensic.app.discover import Candidate, discover, output_names, slug
from forensic.cli.app import EXIT_FINDINGS, EXIT_INPUT, EXIT_USAGE, app
from forensic.trace import Trace, read_trace, write_trace

runner = CliRunner()
STAMP = re.compile(r'("generated_at": ")[^"]*(")|(generated_at )\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ')


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory, paper_runs: dict[str, Path], nominal_run: Path) -> Path:
    """A folder with an attacked trace, a nominal trace, a garbage file and things to skip."""
    root = tmp_path_factory.mktemp("audit") / "inputs"
    (root / "good").mkdir(parents=True)
    shutil.copy(paper_runs["paper-v2x-mixed"].with_suffix(".parquet"), root / "good" / "mixed.parquet")
    shutil.copy(nominal_run.with_suffix(".parquet"), root / "nominal.parquet")
    (root / "garbage.bin").write_bytes(bytes(range(256)) * 20)
    (root / "README.md").write_text("# logs\n")
    shutil.copy(nominal_run.with_name(nominal_run.stem + ".residuals.parquet"), root / "old.residuals.parquet")
    (root / ".hidden").write_text("x")
    return root


def audit(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, ["audit", *args])
    return res.exit_code, res.stdout, res.stderr


def snapshot(folder: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.suffix in (".json", ".html"):
                data = STAMP.sub(lambda m: (m.group(1) or m.group(3)) + "T" + (m.group(2) or ""),
                                 data.decode()).encode()
            out[p.relative_to(folder).as_posix()] = data
    return out


@pytest.fixture(scope="module")
def first_run(inputs: Path) -> tuple[Path, int, str, str]:
    out = inputs.parent / "out"
    code, stdout, stderr = audit(str(inputs), "--out", str(out), "--workers", "1")
    return out, code, stdout, stderr


def test_summary_lists_errors_and_logs(first_run: tuple[Path, int, str, str], inputs: Path) -> None:
    out, code, stdout, stderr = first_run
    assert code == 0, stderr
    doc = json.loads((out / "summary.json").read_text())
    assert doc["format"] == "forensic.audit/1"
    assert doc["counts"] == {"found": 3, "audited": 2, "errors": 1, "attacked": 1, "model_departure": 0,
                             "damaged": 0, "skipped": 3}
    rows = {Path(r["source"]).name: r for r in doc["logs"]}
    assert rows["garbage.bin"]["status"] == "error" and "garbage.bin" in rows["garbage.bin"]["error"]
    assert rows["mixed.parquet"]["attacked"] and rows["mixed.parquet"]["v2i_isolated"] == [6]
    assert rows["nominal.parquet"]["status"] == "ok" and not rows["nominal.parquet"]["attacked"]
    assert set(rows["garbage.bin"]) == set(rows["mixed.parquet"])
    assert {Path(s["path"]).name for s in doc["skipped"]} == {"README.md", "old.residuals.parquet", ".hidden"}
    name = rows["mixed.parquet"]["name"]
    assert re.fullmatch(r"good__mixed\.parquet-[0-9a-f]{8}", name)
    assert rows["mixed.parquet"]["verdict"] == "attack" and rows["nominal.parquet"]["verdict"] == "none"
    for rel in rows["mixed.parquet"]["outputs"].values():
        assert (out / rel).is_file()
    assert set(rows["mixed.parquet"]["outputs"]) == {"findings", "residuals", "incidents", "html"}
    index = (out / "index.html").read_text()
    assert f'href="logs/{name}/report.html"' in index and "garbage.bin" in index
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith("name,source,kind,format,status,attacked") and len(csv) == 4
    assert "error: " in stderr and "garbage.bin" in stderr
    assert "audit (control-residual)" in stdout and "ok" in stdout and "error" in stdout


def test_fail_on_findings_and_clean_logs(first_run: tuple[Path, int, str, str], inputs: Path, tmp_path: Path) -> None:
    out = first_run[0]
    code, _, _ = audit(str(inputs / "good"), "--out", str(tmp_path / "a"), "--workers", "1", "--fail-on-findings")
    assert code == EXIT_FINDINGS
    code, _, _ = audit(str(inputs / "nominal.parquet"), "--out", str(tmp_path / "b"), "--workers", "1",
                       "--fail-on-findings")
    assert code == 0
    assert out.is_dir()


def test_nothing_found_or_nothing_audited_is_an_input_error(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.md").write_text("nothing")
    code, _, stderr = audit(str(empty), "--out", str(tmp_path / "o1"))
    assert code == EXIT_INPUT and "no logs or traces found" in stderr
    assert json.loads((tmp_path / "o1" / "summary.json").read_text())["counts"]["found"] == 0
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.bin").write_bytes(b"\x00" * 100)
    code, _, stderr = audit(str(bad), str(tmp_path / "missing"), "--out", str(tmp_path / "o2"), "--workers", "1")
    assert code == EXIT_INPUT and "none of the 2 input(s) could be audited" in stderr
    rows = json.loads((tmp_path / "o2" / "summary.json").read_text())["logs"]
    assert [r["status"] for r in rows] == ["error", "error"]
    assert any("no such file or folder" in r["error"] for r in rows)


def test_trace_without_mode_ref_is_listed_with_its_error(nominal_run: Path, tmp_path: Path) -> None:
    trace = read_trace(nominal_run.with_suffix(".parquet"))
    frame = trace.frame.with_columns(pl.lit(None, dtype=pl.Int8).alias("mode_ref"))
    write_trace(Trace(frame, trace.meta), tmp_path / "in" / "nomode.parquet")
    code, _, stderr = audit(str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--workers", "1")
    assert code == EXIT_INPUT
    (row,) = json.loads((tmp_path / "o" / "summary.json").read_text())["logs"]
    assert "no mode_ref" in row["error"] and "nomode.parquet" in row["error"]


def test_rerun_in_parallel_is_byte_identical(first_run: tuple[Path, int, str, str], inputs: Path,
                                             tmp_path: Path) -> None:
    out = first_run[0]
    before = snapshot(out)
    code, _, stderr = audit(str(inputs), "--out", str(out))  # an earlier audit is never overwritten
    assert code == EXIT_INPUT and "never overwrites" in stderr and snapshot(out) == before
    code, _, _ = audit(str(inputs), "--out", str(tmp_path / "again"))  # default: 2 local processes
    assert code == 0
    assert snapshot(tmp_path / "again") == before


def test_dask_cluster_gives_the_same_summary(first_run: tuple[Path, int, str, str], inputs: Path,
                                             tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(host="127.0.0.1", dashboard_address="127.0.0.1:0", n_workers=1,
                                  processes=False, threads_per_worker=1, protocol="tcp") as cluster:
        code, _, stderr = audit(str(inputs), "--out", str(tmp_path / "dask"), "--scheduler",
                                cluster.scheduler_address)
    assert code == 0, stderr
    assert "Dask scheduler" in stderr
    assert snapshot(tmp_path / "dask")["summary.json"] == snapshot(first_run[0])["summary.json"]


def test_usage_errors(inputs: Path, tmp_path: Path) -> None:
    assert audit(str(inputs), "--out", str(tmp_path), "--workers", "0")[0] == EXIT_USAGE
    assert audit(str(inputs), "--out", str(tmp_path), "--variant", "nope")[0] == EXIT_USAGE
    assert audit(str(inputs), "--out", str(tmp_path), "--workers", "1", "--scheduler", "tcp://h:1")[0] == EXIT_USAGE
    assert audit(str(inputs), "--out", str(tmp_path), "--scheduler", "h:1")[0] == EXIT_USAGE
    assert audit("--out", str(tmp_path))[0] == EXIT_USAGE
    code, _, stderr = audit(str(inputs), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:9")
    assert code == EXIT_INPUT and "cannot connect" in stderr


def test_names_are_deterministic_and_collision_safe() -> None:
    assert slug("a/b c.mcap") == "a__b_c.mcap"
    assert slug("../x/.y") == "___x__y"
    cands = [Candidate(Path(p), p, rel, "log") for p, rel in
             [("r1/x.mcap", "x.mcap"), ("r2/x.mcap", "x.mcap"), ("r1/X.MCAP", "X.MCAP"), ("r1/y.mcap", "y.mcap")]]
    names = output_names(cands)
    assert re.fullmatch(r"y\.mcap-[0-9a-f]{8}", names[3])
    assert len({n.lower() for n in names}) == 4
    assert all(re.fullmatch(r"[xX]\.(mcap|MCAP)-[0-9a-f]{8}", n) for n in names[:3])
    assert output_names(cands) == names
    long = [Candidate(Path("z"), "z", "d/" * 60 + "f.bag", "log")]
    assert len(output_names(long)[0]) == 80 + 9
    # A file literally named like another's slug still gets its own folder (different resolved path).
    twins = [Candidate(Path("r/a/b.mcap"), "r/a/b.mcap", "a/b.mcap", "log"),
             Candidate(Path("r/a__b.mcap"), "r/a__b.mcap", "a__b.mcap", "log")]
    a, b = output_names(twins)
    assert a != b and a.split("-")[0] == b.split("-")[0] == "a__b.mcap"


def test_discovery(tmp_path: Path, nominal_run: Path) -> None:
    root = tmp_path / "in"
    bag = root / "run1_ros2"
    bag.mkdir(parents=True)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (bag / "run1_ros2_0.db3").write_bytes(b"x")
    shutil.copy(nominal_run.with_suffix(".parquet"), root / "t.parquet")
    out = root / "out"
    (out / "logs").mkdir(parents=True)
    shutil.copy(nominal_run.with_suffix(".parquet"), out / "logs" / "old.parquet")
    found, skipped = discover([root, root / "t.parquet"], out)
    assert [(c.rel, c.kind) for c in found] == [("run1_ros2", "log"), ("t.parquet", "trace")]
    assert [(s.path, s.reason.split(" (")[0]) for s in skipped] == [
        ((out / "logs" / "old.parquet").as_posix(), "inside the --out folder")]
