"""Hostile-input campaign of the ingesters (issue 15): seeded truncations and byte flips per format.

    python bench/hostile.py [--cases N] [--seed S] [--timeout S] [--memory-mb M] [--formats a,b]

Each case is one damaged copy of a small good input (built here: a recorded tiny platoon as
MCAP, ROS 1 bag and ROS 2 sqlite bag; the committed NGSIM and EPA samples; a synthetic
OpenACC CSV), half truncations at a random byte, half 1-3 random bit flips, plus the fixed
hostile classes of the issue (bombs, hostile lengths, FIFOs, long lines, ...). Each case
runs ``forensic ingest CASE --out T --json`` in its own child process, forked from a parent
that has imported the tool once (a fork costs milliseconds, an interpreter start a second),
with a wall-clock limit (a hang is killed) and an address-space limit; the parent reads
the child's peak resident memory from ``os.wait4``.

Per format it prints: cases, tracebacks (an exception escaping, exit code not 0 or 3),
hangs, multi-line errors, clean errors (exit 3, one line), traces written, peak RSS,
uncounted losses, losses stated as unknown, and input files modified. A loss is
*uncounted* when a log's trace accounts for fewer messages (read on mapped topics + on other
topics + ``messages_lost_to_damage``) than the good file holds while its provenance claims
the count is exact (``messages_lost_exact``); a truncated file that says how much it could not
read is *stated unknown*, not uncounted. For the tables (no message count to compare) a loss
is uncounted when ``read != kept + sum(rejected)``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import os
import random
import resource
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FORMATS = ("mcap", "ros1", "ros2", "ngsim", "epa", "openacc")


@dataclass
class Case:
    """One hostile input: a path (file or folder) and how to ingest it."""

    fmt: str
    kind: str
    path: Path
    args: list[str] = field(default_factory=list)


@dataclass
class Result:
    case: Case
    code: int | None  # exit code; None = killed (hang)
    seconds: float
    rss_mb: float
    stderr: str
    detail: dict[str, Any]
    modified: bool


# --- inputs ------------------------------------------------------------------------------


def _openacc_csv(path: Path, vehicles: int = 3, seconds: float = 20.0) -> None:
    """A synthetic OpenACC CSV: ``vehicles`` cars eastwards at 10 Hz, 4 m per car length."""
    rng = random.Random(11)
    head = ["Time"] + [f"{c}{k}" for k in range(1, vehicles + 1) for c in ("Speed", "E", "N", "Lon", "Lat", "Alt")]
    head += [f"IVS{k}" for k in range(1, vehicles)]
    lines = ["Date,8,10,2019", "Vehicle_order," + ",".join(f"CAR_{k}" for k in range(vehicles)) + ",",
             f"Number_of_vehicles,{vehicles}", "ACC,1", "Distance_setting,S", ",".join(head)]
    pos = [100.0 - 25.0 * k for k in range(vehicles)]
    for step in range(int(seconds * 10)):
        t = 400.0 + step / 10
        speeds = [10.0 + 0.5 * math.sin(step / 30 + k) + rng.uniform(-0.01, 0.01) for k in range(vehicles)]
        row = [f"{t:.1f}"]
        for k in range(vehicles):
            pos[k] += speeds[k] * 0.1
            row += [repr(speeds[k]), repr(pos[k]), "-140.0", repr(16.84 + pos[k] * 1e-5), "46.89", "243.1"]
        row += [repr(pos[k - 1] - pos[k] - 4.0) for k in range(1, vehicles)]
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")


def build_inputs(root: Path) -> dict[str, tuple[Path, list[str], int | None]]:
    """Good inputs: format -> (path, extra ingest args, messages in the file or None)."""
    from tests.ingest import _hostile as h
    from tests.ingest._v2x import message_count, tiny_trace

    logs = h.good_logs()
    (root / "good.mcap").write_bytes(logs["mcap"])  # type: ignore[arg-type]
    (root / "good.bag").write_bytes(logs["bag"])  # type: ignore[arg-type]
    h.write_folder(logs["ros2"], root / "good.ros2")  # type: ignore[arg-type]
    shutil.copyfile(ROOT / "samples" / "ngsim" / "trajectories-excerpt.csv", root / "good-ngsim.csv")
    shutil.copyfile(ROOT / "samples" / "epa" / "synurb.txt", root / "good-epa.txt")
    _openacc_csv(root / "good-openacc.csv")
    n = message_count(tiny_trace())
    return {
        "mcap": (root / "good.mcap", ["--format", "mcap"], n),
        "ros1": (root / "good.bag", ["--format", "ros1bag"], n),
        "ros2": (root / "good.ros2", ["--format", "ros2bag"], n),
        "ngsim": (root / "good-ngsim.csv", ["--format", "ngsim", "--vehicle", "130"], None),
        "epa": (root / "good-epa.txt", ["--format", "epa"], None),
        "openacc": (root / "good-openacc.csv", ["--format", "openacc"], None),
    }


def _damaged_copy(src: Path, dest: Path, rng: random.Random, kind: str) -> None:
    """A truncated or bit-flipped copy of a file, or of the largest file of a bag folder."""
    if src.is_dir():
        shutil.copytree(src, dest)
        target = max((p for p in dest.iterdir() if p.name != "metadata.yaml"), key=lambda p: p.stat().st_size)
    else:
        shutil.copyfile(src, dest)
        target = dest
    data = bytearray(target.read_bytes())
    if kind == "truncate":
        del data[rng.randrange(len(data)):]
    else:
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    target.write_bytes(bytes(data))


def fixed_cases(root: Path, good: dict[str, tuple[Path, list[str], int | None]]) -> list[Case]:
    """The hostile classes of the issue, one case each."""
    import struct

    from tests.ingest import _hostile as h

    out: list[Case] = []
    mcap = (good["mcap"][0]).read_bytes()
    bag = (good["ros1"][0]).read_bytes()

    def put(name: str, data: bytes) -> Path:
        p = root / "fixed" / name
        p.parent.mkdir(exist_ok=True)
        p.write_bytes(data)
        return p

    out.append(Case("mcap", "zstd-bomb", put("zstd-bomb.mcap", h.mcap_replace_chunk(
        mcap, 2, "zstd", h.zstd_bomb(h.GiB), 1000)), ["--format", "mcap"]))
    out.append(Case("mcap", "lz4-bomb", put("lz4-bomb.mcap", h.mcap_replace_chunk(
        mcap, 1, "lz4", h.lz4_bomb(h.GiB), h.GiB)), ["--format", "mcap"]))
    eof = bytearray(mcap)
    off, _ = h.mcap_chunks(mcap)[1]
    struct.pack_into("<Q", eof, off + 1, len(eof) - off - 9)
    out.append(Case("mcap", "chunk-length-eof", put("eof.mcap", bytes(eof)), ["--format", "mcap"]))
    schema = root / "fixed" / "schema.mcap"
    h.ros2msg_schema_mcap(schema, 200_000)
    out.append(Case("mcap", "schema-200k-fields", schema, ["--format", "mcap"]))
    v2v, mode = h.bag_conn_of(bag, "/platoon/v2v_rx"), h.bag_conn_of(bag, "/infrastructure/mode")
    out.append(Case("ros1", "index-conn-edit", put("index.bag", h.bag_edit_index_conn(bag, v2v, mode)),
                    ["--format", "ros1bag"]))
    for which in ("header", "data"):
        out.append(Case("ros1", f"huge-{which}-length", put(f"len-{which}.bag", h.bag_huge_length(bag, which)),
                        ["--format", "ros1bag"]))
    z = root / "fixed" / "bomb.ros2"
    files = dict(h.good_logs()["ros2z"])  # type: ignore[arg-type]
    (name,) = [n for n in files if n.endswith(".zstd")]
    files[name] = h.zstd_bomb(2 * h.GiB)
    h.write_folder(files, z)
    out.append(Case("ros2", "zstd-file-bomb", z, ["--format", "ros2bag"]))
    link = root / "fixed" / "link.ros2"
    shutil.copytree(good["ros2"][0], link)
    sparse = root / "fixed" / "sparse.bin"
    with open(sparse, "wb") as handle:
        handle.truncate(200 << 30)  # 200 GiB sparse, outside the folder
    (link / "big.db3").symlink_to(sparse)
    out.append(Case("ros2", "link-out-of-folder", link, ["--format", "ros2bag"]))
    fifo_bag = root / "fixed" / "fifo.ros2"
    shutil.copytree(good["ros2"][0], fifo_bag)
    os.mkfifo(fifo_bag / "x.db3")
    out.append(Case("ros2", "fifo-in-folder", fifo_bag, ["--format", "ros2bag"]))
    for fmt, (_, args, _) in good.items():
        fifo = root / "fixed" / f"fifo-{fmt}"
        os.mkfifo(fifo)
        out.append(Case(fmt, "fifo-input", fifo, args))
    for fmt in ("epa", "openacc", "ngsim"):
        out.append(Case(fmt, "dev-zero", Path("/dev/zero"), good[fmt][1]))
    long_line = root / "fixed" / "long.csv"
    with open(long_line, "wb") as handle:  # the header, then one 2 GiB line (sparse: no disk used)
        handle.write((good["ngsim"][0]).read_bytes()[:4000].split(b"\n", 1)[0] + b"\n")
        handle.truncate(handle.tell() + (2 << 30))
    out.append(Case("ngsim", "2gb-line", long_line, good["ngsim"][1]))
    ids = (good["ngsim"][0]).read_text().splitlines()
    rows = [k for k, line in enumerate(ids) if line.startswith("130,")]
    for k, bad in zip(rows[3:6], ["NaN", "1.5", "1e3"], strict=True):
        ids[k] = bad + ids[k][3:]
    out.append(Case("ngsim", "bad-vehicle-ids", put("ids.csv", ("\n".join(ids) + "\n").encode()), good["ngsim"][1]))
    return out


def random_cases(root: Path, good: dict[str, tuple[Path, list[str], int | None]], per_format: int,
                 seed: int, formats: list[str]) -> list[Case]:
    """``per_format`` damaged copies per format, half truncations, half flips, seeded."""
    out = []
    for fmt in formats:
        rng = random.Random(f"{seed}:{fmt}")
        src, args, _ = good[fmt]
        for n in range(per_format):
            kind = "truncate" if n % 2 == 0 else "flip"
            dest = root / fmt / f"{n:05d}{''.join(src.suffixes) or ''}"
            dest.parent.mkdir(exist_ok=True)
            _damaged_copy(src, dest, rng, kind)
            out.append(Case(fmt, kind, dest, args))
    return out


# --- running -----------------------------------------------------------------------------


def _snapshot(path: Path) -> list[tuple[str, int, int, str]] | None:
    """Names, sizes, mtimes and hashes of a case's input files (not devices, FIFOs or links)."""
    if not path.exists() or str(path).startswith("/dev/"):
        return None
    files = sorted(p for p in path.rglob("*")) if path.is_dir() else [path]
    out = []
    for p in files:
        if p.is_symlink() or not p.is_file():
            out.append((str(p), -1, -1, "special"))
            continue
        st = p.stat()
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if st.st_size < (64 << 20) else "large"
        out.append((str(p), st.st_size, st.st_mtime_ns, digest))
    return out


def _child(case: Case, out_dir: Path, memory_mb: int, timeout: float) -> None:
    """Run one ingest in this (forked) process and exit with its code; never returns."""
    try:
        soft = memory_mb << 20
        vm = _vm_bytes()
        resource.setrlimit(resource.RLIMIT_AS, (vm + soft, vm + soft))
        signal.alarm(int(timeout) + 5)
        err = open(out_dir / "stderr", "w")  # noqa: SIM115 - the process exits below
        os.dup2(err.fileno(), 2)
        sys.stderr = err
        if os.environ.get("HOSTILE_DEBUG"):
            import faulthandler

            faulthandler.dump_traceback_later(4, file=err)
        sys.stdout = io.StringIO()
        from forensic.cli import app

        trace = out_dir / "t.parquet"
        code = 0
        try:
            app([*["ingest", str(case.path)], *case.args, "--out", str(trace), "--json"], prog_name="forensic")
        except SystemExit as stop:
            code = int(stop.code or 0) if not isinstance(stop.code, str) else 1
        except BaseException:  # a traceback: what the campaign counts
            traceback.print_exc()
            code = 99
        if code == 0 and trace.exists():
            import pyarrow.parquet as pq

            meta = json.loads(pq.read_metadata(trace).metadata[b"forensic.trace"])
            (prov,) = meta["provenance"]
            (out_dir / "detail.json").write_text(json.dumps({
                "rows": prov.get("rows"), "other": sum((prov.get("messages_other_topics") or {}).values()),
                "lost": prov.get("messages_lost_to_damage"), "exact": prov.get("messages_lost_exact"),
                "unread": len(prov.get("unread") or []), "warnings": len(meta.get("warnings") or []),
            }))
        err.flush()
        os._exit(code)
    except BaseException:
        os._exit(98)


def _vm_bytes() -> int:
    """This process's virtual size (the address-space limit is set above it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _fork_one(case: Case, out_dir: Path, memory_mb: int, timeout: float) -> dict[str, Any]:
    """Fork, run the case in the child, wait (kill on timeout); the child's outcome."""
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:
        _child(case, out_dir, memory_mb, timeout)
    code: int | None = None
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            code = os.waitstatus_to_exitcode(status)
            break
        if time.monotonic() - t0 > timeout:
            os.kill(pid, signal.SIGKILL)
            _, _, usage = os.wait4(pid, 0)
            break
        time.sleep(0.002)
    seconds = time.monotonic() - t0
    stderr = (out_dir / "stderr").read_text(errors="replace") if (out_dir / "stderr").exists() else ""
    detail = json.loads((out_dir / "detail.json").read_text()) if (out_dir / "detail.json").exists() else {}
    return {"code": code, "seconds": seconds, "rss_mb": usage.ru_maxrss / 1024, "stderr": stderr[-4000:],
            "detail": detail}


def serve() -> None:
    """The fork server: a fresh interpreter that imports the tool but never runs polars (a
    fork after polars has started its thread pool deadlocks), then forks one child per case
    read from stdin (one JSON line each) and answers with one JSON line."""
    os.environ.setdefault("POLARS_MAX_THREADS", "1")
    import forensic.cli  # noqa: F401 - imported once, before the forks
    from ingest.registry import load_all
    from ingest.ros_types import fallback_typestore

    load_all()
    fallback_typestore(None)
    for line in sys.stdin:
        job = json.loads(line)
        case = Case(job["fmt"], job["kind"], Path(job["path"]), job["args"])
        out_dir = Path(job["out_dir"])
        out_dir.mkdir(parents=True, exist_ok=True)
        answer = _fork_one(case, out_dir, job["memory_mb"], job["timeout"])
        shutil.rmtree(out_dir, ignore_errors=True)
        sys.stdout.write(json.dumps(answer) + "\n")
        sys.stdout.flush()


class Server:
    """A running fork server (see :func:`serve`)."""

    def __init__(self) -> None:
        import subprocess

        env = dict(os.environ, POLARS_MAX_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--serve"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env, cwd=str(ROOT))

    def run(self, case: Case, work: Path, memory_mb: int, timeout: float) -> Result:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        before = _snapshot(case.path)
        job = {"fmt": case.fmt, "kind": case.kind, "path": str(case.path), "args": case.args,
               "out_dir": str(work / "case"), "memory_mb": memory_mb, "timeout": timeout}
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        answer = json.loads(self.proc.stdout.readline())
        modified = before is not None and _snapshot(case.path) != before
        return Result(case, answer["code"], answer["seconds"], answer["rss_mb"], answer["stderr"],
                      answer["detail"], modified)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def judge(r: Result, expected: int | None) -> dict[str, bool]:
    """Outcome flags of one case."""
    hang = r.code is None
    tb = not hang and (r.code not in (0, 3) or "Traceback" in r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    multi = r.code == 3 and not tb and len(lines) > 1
    uncounted = unknown = False
    if r.code == 0 and r.detail:
        rows = r.detail["rows"] or {}
        if expected is None:
            uncounted = rows.get("read") != rows.get("kept", 0) + sum((rows.get("rejected") or {}).values())
        else:
            accounted = (rows.get("read") or 0) + (r.detail.get("other") or 0) + (r.detail.get("lost") or 0)
            if accounted < expected:
                if r.detail.get("exact") is False and r.detail.get("unread", 0) + r.detail.get("warnings", 0) > 0:
                    unknown = True
                else:
                    uncounted = True
    return {"hang": hang, "traceback": tb, "multiline": multi, "error": r.code == 3 and not tb,
            "trace": r.code == 0 and not tb, "uncounted": uncounted, "unknown": unknown, "modified": r.modified}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=2000, help="random cases per format (default 2000)")
    ap.add_argument("--seed", type=int, default=15)
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds per case (default 20)")
    ap.add_argument("--memory-mb", type=int, default=2048, help="address space a case may add (default 2048)")
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--no-fixed", action="store_true", help="skip the fixed hostile classes")
    ap.add_argument("--show", type=int, default=3, help="failures shown per format and flag")
    ap.add_argument("--jobs", type=int, default=1, help="fork servers run side by side (default 1)")
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.serve:
        serve()
        return 0
    formats = [f for f in ns.formats.split(",") if f]
    with tempfile.TemporaryDirectory(prefix="forensic-hostile-") as tmp:
        root = Path(tmp)
        good = build_inputs(root)
        cases = [] if ns.no_fixed else [c for c in fixed_cases(root, good) if c.fmt in formats]
        cases += random_cases(root, good, ns.cases, ns.seed, formats)
        stats: dict[str, Counter[str]] = {f: Counter() for f in formats}
        peak: dict[str, float] = dict.fromkeys(formats, 0.0)
        shown: Counter[tuple[str, str]] = Counter()
        lock = threading.Lock()
        done = [0]
        t0 = time.monotonic()

        def record(case: Case, r: Result) -> None:
            flags = judge(r, good[case.fmt][2])
            with lock:
                s = stats[case.fmt]
                s["cases"] += 1
                for name, on in flags.items():
                    s[name] += int(on)
                peak[case.fmt] = max(peak[case.fmt], r.rss_mb)
                for name in ("hang", "traceback", "multiline", "uncounted", "modified"):
                    if flags[name] and shown[(case.fmt, name)] < ns.show:
                        shown[(case.fmt, name)] += 1
                        tail = r.stderr.strip().splitlines()[-3:] if r.stderr.strip() else []
                        print(f"  [{case.fmt} {case.kind} {name}] {case.path.name}: code {r.code}, "
                              f"{r.seconds:.1f} s, {r.detail} {' | '.join(tail)[:400]}", file=sys.stderr)
                if case.kind not in ("truncate", "flip"):
                    print(f"  fixed {case.fmt:7s} {case.kind:20s} exit {r.code}  {r.seconds:5.2f} s  "
                          f"{r.rss_mb:6.0f} MiB  {(r.stderr.strip().splitlines() or [''])[-1][:150]}", file=sys.stderr)
                done[0] += 1
                if done[0] % 500 == 0:
                    print(f"  {done[0]}/{len(cases)} cases, {time.monotonic() - t0:.0f} s", file=sys.stderr)

        def worker(k: int) -> None:
            server = Server()
            work = root / f"work{k}"
            work.mkdir()
            try:
                for case in cases[k::ns.jobs]:
                    record(case, server.run(case, work, ns.memory_mb, ns.timeout))
            finally:
                server.close()

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(max(ns.jobs, 1))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
    print("| format | cases | tracebacks | hangs | multi-line errors | clean errors | traces | peak RSS MiB "
          "| uncounted losses | stated unknown | files modified |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    total: Counter[str] = Counter()
    for f in formats:
        s = stats[f]
        total.update(s)
        print(f"| {f} | {s['cases']} | {s['traceback']} | {s['hang']} | {s['multiline']} | {s['error']} | "
              f"{s['trace']} | {peak[f]:.0f} | {s['uncounted']} | {s['unknown']} | {s['modified']} |")
    print(f"| all | {total['cases']} | {total['traceback']} | {total['hang']} | {total['multiline']} | "
          f"{total['error']} | {total['trace']} | {max(peak.values()):.0f} | {total['uncounted']} | "
          f"{total['unknown']} | {total['modified']} |")
    print(f"\n{total['cases']} cases in {wall:.0f} s (seed {ns.seed}, {ns.cases} random cases per format, "
          f"timeout {ns.timeout:g} s, address space +{ns.memory_mb} MiB)")
    bad = sum(total[c] for c in ("traceback", "hang", "multiline", "uncounted", "modified"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Case", "Result", "build_inputs", "fixed_cases", "judge", "main", "random_cases", "serve"]
