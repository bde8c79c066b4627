"""The audit under hostile folders: link cycles, FIFOs, a log that hangs, signals, collisions.

Small and seeded: every case is built here from the committed samples and a simulated trace.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from forensic.app.discover import discover
from tests.app.conftest import SAMPLES, Inputs, cli, fingerprint


def hostile_folder(root: Path, inputs: Inputs) -> Path:
    """A good trace beside: a ROS 2 bag whose data file is a FIFO (reading it never returns),
    a self link, two links to ``.``, a looping link, a FIFO and a link to a file outside."""
    folder = root / "in"
    folder.mkdir(parents=True)
    shutil.copy(inputs.trace, folder / "good.parquet")
    bag = folder / "hang.ros2"
    shutil.copytree(SAMPLES / "logs" / "paper-v2i-fdi.ros2", bag)
    for f in bag.glob("*.db3*"):
        name = f.name
        f.unlink()
        os.mkfifo(bag / name)
    (folder / "self").symlink_to("self")
    (folder / "dot1").symlink_to(".")
    (folder / "dot2").symlink_to(".")
    (folder / "a").symlink_to("b")
    (folder / "b").symlink_to("a")
    os.mkfifo(folder / "pipe")
    outside = root / "outside.parquet"
    shutil.copy(inputs.trace, outside)
    (folder / "link.parquet").symlink_to(outside)
    return folder


def test_the_walk_follows_no_cycle_and_reads_regular_files_only(tmp_path: Path, inputs: Inputs) -> None:
    folder = hostile_folder(tmp_path, inputs)
    t0 = time.perf_counter()
    found, skipped = discover([folder], tmp_path / "out")
    assert time.perf_counter() - t0 < 10
    assert sorted(c.rel for c in found) == ["good.parquet", "hang.ros2", "link.parquet"]
    reasons = {Path(s.path).name: s.reason for s in skipped}
    assert reasons["dot1"] == reasons["dot2"] == "symbolic link to a folder (not followed)"
    assert reasons["self"].startswith("broken or looping symbolic link")
    assert reasons["a"].startswith("broken or looping") and reasons["b"].startswith("broken or looping")
    assert reasons["pipe"] == "not a regular file (a FIFO); never read"
    # The walk's entry limit: what is beyond it is listed, not searched.
    _, limited = discover([folder], tmp_path / "out", max_entries=3)
    assert any(s.reason.startswith("more than 3 entries") for s in limited)
    # Named on the command line, a FIFO is an error row, never opened.
    found, _ = discover([folder / "pipe"], tmp_path / "out")
    assert [(c.kind, c.reason) for c in found] == [("refused", "not a regular file (a FIFO); never read")]


def test_one_hostile_log_does_not_block_the_others(tmp_path: Path, inputs: Inputs) -> None:
    folder = hostile_folder(tmp_path, inputs)
    before = fingerprint(folder / "good.parquet")
    t0 = time.perf_counter()
    code, _, stderr = cli("audit", folder, "--out", tmp_path / "out", "--log-timeout", "6", "--workers", "2")
    assert time.perf_counter() - t0 < 90
    assert code == 0, stderr
    doc = json.loads((tmp_path / "out" / "summary.json").read_text())
    rows = {Path(r["source"]).name: r for r in doc["logs"]}
    assert rows["good.parquet"]["status"] == "ok" and rows["link.parquet"]["status"] == "ok"
    bad = rows["hang.ros2"]
    assert bad["status"] == "error" and "hang.ros2" in bad["error"] and "\n" not in bad["error"]
    assert (tmp_path / "out" / "index.html").is_file()
    assert fingerprint(folder / "good.parquet") == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary folder left
    for line in stderr.splitlines():
        assert not line.startswith("Traceback")


def _workers_in(folder: Path) -> list[int]:
    """Processes whose working folder is inside ``folder`` (the audit's workers run in its folder)."""
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cwd = os.readlink(proc / "cwd")
            except OSError:
                continue
            if cwd.startswith(str(folder)):
                out.append(int(proc.name))
    return out


#: Loaded by every Python process of the audit under test (the CLI, the fork server and so its
#: workers): a log named ``slow*`` takes two minutes, so that a signal finds its worker busy.
SLOW_HOOK = """
import time
import forensic.app.pipeline as pipeline
_run_log = pipeline.run_log
def run_log(path, *args, **kwargs):
    if path.name.startswith("slow"):
        time.sleep(120)
    return _run_log(path, *args, **kwargs)
pipeline.run_log = run_log
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_every_worker_and_leaves_nothing(tmp_path: Path, inputs: Inputs, signum: int) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for k in range(2):  # two logs that take minutes: both workers busy
        shutil.copy(inputs.trace, folder / f"slow{k}.parquet")
    shutil.copy(inputs.trace, folder / "good.parquet")
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SLOW_HOOK, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])}
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", "from forensic.cli import main; main()", "audit", str(folder),
                             "--out", str(out), "--workers", "2", "--log-timeout", "300"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    work = tmp_path / ".out.audit-"  # the audit's own folder; its workers run inside it
    deadline = time.monotonic() + 60
    while len(_workers_in(work)) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert len(_workers_in(work)) >= 2, "the workers did not start"
    time.sleep(1.0)
    proc.send_signal(signum)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("error")]
    assert lines == [f"error: interrupted by {signal.Signals(signum).name}: every worker stopped; nothing "
                     f"written to {out}"]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr
    time.sleep(1.0)
    assert _workers_in(work) == []
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hook", "in"]


def test_an_earlier_audit_and_its_neighbours_are_never_touched(tmp_path: Path, inputs: Inputs) -> None:
    folder = tmp_path / "in"
    (folder / "sub").mkdir(parents=True)
    shutil.copy(inputs.trace, folder / "a.parquet")
    shutil.copy(inputs.trace, folder / "sub" / "b.parquet")
    # --out is a subfolder that holds a log: that log is listed, not audited, and kept.
    code, _, stderr = cli("audit", folder, "--out", folder / "sub", "--workers", "1")
    assert code == 0, stderr
    doc = json.loads((folder / "sub" / "summary.json").read_text())
    assert [Path(r["source"]).name for r in doc["logs"]] == ["a.parquet"]
    assert [(Path(s["path"]).name, s["reason"].split(" (")[0]) for s in doc["skipped"]] == [
        ("b.parquet", "inside the --out folder")]
    snap = fingerprint(folder)
    code, _, stderr = cli("audit", folder, "--out", folder / "sub", "--workers", "1")
    assert code == 3 and "never overwrites" in stderr and stderr.count("\n") == 1
    assert fingerprint(folder) == snap


def test_two_logs_with_the_same_slug_get_their_own_folders(tmp_path: Path, inputs: Inputs) -> None:
    root = tmp_path / "in"
    (root / "a").mkdir(parents=True)
    shutil.copy(inputs.trace, root / "a" / "b.parquet")
    shutil.copy(inputs.nov2v, root / "a__b.parquet")
    code, _, stderr = cli("audit", root, "--out", tmp_path / "out", "--workers", "1")
    assert code == 0, stderr
    doc = json.loads((tmp_path / "out" / "summary.json").read_text())
    names = [r["name"] for r in doc["logs"]]
    assert len(set(names)) == 2 and all(n.startswith("a__b.parquet-") for n in names)
    for r in doc["logs"]:  # each row's report is its own log's
        incidents = json.loads((tmp_path / "out" / r["outputs"]["incidents"]).read_text())
        assert incidents["summary"]["headline"] == r["headline"]
        findings = json.loads((tmp_path / "out" / r["outputs"]["findings"]).read_text())
        assert findings["inputs"][0]["path"] == os.path.abspath(r["source"])


def test_a_log_over_the_memory_limit_is_an_error_row(tmp_path: Path, inputs: Inputs) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(inputs.trace, folder / "t.parquet")
    code, _, stderr = cli("audit", folder, "--out", tmp_path / "out", "--workers", "1", "--log-memory", "256")
    assert code == 3, stderr  # the only log could not be audited
    (row,) = json.loads((tmp_path / "out" / "summary.json").read_text())["logs"]
    assert row["status"] == "error" and "memory limit" in row["error"] and "t.parquet" in row["error"]
    assert "Traceback" not in stderr
    code, _, _ = cli("audit", folder, "--out", tmp_path / "o2", "--log-memory", "100")
    assert code == 2  # below the smallest limit: a usage error


def test_a_log_over_its_time_limit_is_stopped_and_the_others_finish(tmp_path: Path, inputs: Inputs) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(inputs.trace, folder / "slow.parquet")
    shutil.copy(inputs.trace, folder / "good.parquet")
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SLOW_HOOK, encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])}
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-c", "from forensic.cli import main; main()", "audit", str(folder),
                          "--out", str(tmp_path / "out"), "--workers", "2", "--log-timeout", "5"],
                         capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert time.perf_counter() - t0 < 60
    assert run.returncode == 0, run.stderr
    rows = {Path(r["source"]).name: r for r in json.loads((tmp_path / "out" / "summary.json").read_text())["logs"]}
    assert rows["good.parquet"]["status"] == "ok"
    assert rows["slow.parquet"]["status"] == "error"
    assert "exceeded the per-log time limit of 5 s" in rows["slow.parquet"]["error"]
    assert not (tmp_path / "out" / "logs" / rows["slow.parquet"]["name"]).exists()  # no partial outputs
    assert (tmp_path / "out" / "index.html").is_file()


#: Like SLOW_HOOK, and each log notes the worker process that audited it.
PID_HOOK = SLOW_HOOK + """
import os
_slow_run_log = pipeline.run_log
def run_log(path, *args, **kwargs):
    with open(os.environ["PID_NOTES"], "a", encoding="utf-8") as notes:
        notes.write(f"{path.name} {os.getpid()}\\n")
    return _slow_run_log(path, *args, **kwargs)
pipeline.run_log = run_log
"""


def test_one_worker_audits_log_after_log_and_a_fresh_one_follows_a_stopped_log(tmp_path: Path,
                                                                                inputs: Inputs) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("a.parquet", "b.parquet", "slow.parquet", "t.parquet"):  # audited in this order
        shutil.copy(inputs.trace, folder / name)
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(PID_HOOK, encoding="utf-8")
    notes = tmp_path / "pids.txt"
    env = {**os.environ, "PID_NOTES": str(notes),
           "PYTHONPATH": os.pathsep.join([str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])}
    run = subprocess.run([sys.executable, "-c", "from forensic.cli import main; main()", "audit", str(folder),
                          "--out", str(tmp_path / "out"), "--workers", "1", "--log-timeout", "8"],
                         capture_output=True, text=True, cwd=tmp_path, env=env, timeout=180)
    assert run.returncode == 0, run.stderr
    rows = {Path(r["source"]).name: r for r in json.loads((tmp_path / "out" / "summary.json").read_text())["logs"]}
    assert [rows[n]["status"] for n in ("a.parquet", "b.parquet", "slow.parquet", "t.parquet")] == [
        "ok", "ok", "error", "ok"]
    assert "exceeded the per-log time limit of 8 s" in rows["slow.parquet"]["error"]
    pid = dict(line.split() for line in notes.read_text().splitlines())
    assert pid["a.parquet"] == pid["b.parquet"] == pid["slow.parquet"]  # one process, log after log
    assert pid["t.parquet"] != pid["slow.parquet"]  # the stopped worker was replaced
