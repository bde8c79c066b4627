"""Write the recorded V2X log samples (``samples/logs/``), deterministically.

Run from the repository root: ``python samples/generate_logs.py`` (``samples/generate.py``
calls it too). Each scenario is simulated and recorded as a platoon recorder would have
logged it (docs/v2x-log-convention.md), in three formats: MCAP with JSON channels, a ROS 2
bag (sqlite3 storage) and a ROS 1 bag, all in the recorder's ``compact`` variant (MCAP
without message indexes, ROS 2 database zstd-compressed as a file, bz2 ROS 1 chunks) so that
the samples stay small. Values are written at full precision: ingesting a sample gives the
simulated trace's contract columns exactly.

The paper scenarios are recorded over their first 35 s (the attacks start at 20-25 s and
the paper's detection and isolation windows end by 30 s); ``nominal-highway`` over 60 s.
``broken/`` holds small damaged logs built from a good one, for tests of the warnings.
"""

from __future__ import annotations

import io
import shutil
import sys
from pathlib import Path

from mcap.reader import make_reader

SAMPLES = Path(__file__).resolve().parent
sys.path.insert(0, str(SAMPLES.parent))

from forensic.profiles import builtin_profile  # noqa: E402
from forensic.scenarios import get_scenario, scenario_from_dict  # noqa: E402
from forensic.simulator import simulate  # noqa: E402
from forensic.trace import Trace  # noqa: E402
from ingest.record import record_trace  # noqa: E402

#: (scenario, duration in s) of each recorded sample.
LOG_SAMPLES: tuple[tuple[str, float], ...] = (
    ("paper-v2v-replay", 35.0),
    ("paper-v2i-fdi", 35.0),
    ("paper-v2x-mixed", 35.0),
    ("nominal-highway", 60.0),
)
#: (file name suffix, record format) of each sample format.
LOG_FORMATS: tuple[tuple[str, str], ...] = ((".mcap", "mcap"), (".ros2", "ros2"), (".bag", "ros1"))


def sample_trace(name: str, duration_s: float) -> Trace:
    """The simulated trace a sample records (built-in profile, the scenario's seed)."""
    sc = get_scenario(name).with_options(duration_s=duration_s)
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


def small_trace() -> Trace:
    """Three vehicles over 3 s: the source of the broken samples."""
    sc = scenario_from_dict({"name": "small", "vehicles": 3, "duration_s": 3.0})
    return simulate(sc, builtin_profile(sc.profile, sc.duration_s))


def _files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]


def _broken(folder: Path) -> list[Path]:
    """Damaged logs built byte by byte from good recordings of :func:`small_trace`."""
    folder.mkdir(parents=True)
    good = folder / "good.mcap"
    record_trace(small_trace(), good, chunk_size=2048)
    data = good.read_bytes()
    good.unlink()
    chunk1 = _chunk_offsets(data)[1]
    corrupt = bytearray(data)  # one flipped bit inside chunk 1's compressed data

    corrupt[chunk1 + 100] ^= 0x20
    paths = [folder / "corrupt-chunk.mcap", folder / "truncated.mcap", folder / "truncated.bag"]
    paths[0].write_bytes(bytes(corrupt))
    paths[1].write_bytes(data[: len(data) // 3])
    bag = folder / "good.bag"
    record_trace(small_trace(), bag)
    paths[2].write_bytes(bag.read_bytes()[:-200])
    bag.unlink()
    return paths


def _chunk_offsets(data: bytes) -> list[int]:
    """Start offsets of the chunk records of an MCAP file, from its summary."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes)


def generate_logs(out: Path) -> list[Path]:
    """Write the log samples into ``out/logs`` (replacing it); returns the files written."""
    folder = out / "logs"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    written: list[Path] = []
    for name, duration in LOG_SAMPLES:
        trace = sample_trace(name, duration)
        for suffix, fmt in LOG_FORMATS:
            path = folder / f"{name}{suffix}"
            record_trace(trace, path, fmt, chunk_size=1 << 20, compact=True)
            written += _files(path)
    written += _broken(folder / "broken")
    return written


def main(out: Path = SAMPLES) -> int:
    """Write the log samples and print each file with its size."""
    for path in generate_logs(Path(out)):
        print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else SAMPLES))
