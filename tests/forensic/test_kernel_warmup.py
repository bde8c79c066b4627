"""forensic/kernel_warmup.py: the warm-up runs the replay's kernels with the argument types
of the replay's own calls (a log without losses), so the replay finds them loaded."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from forensic.kernel_warmup import start

_PROBE = """
import json, sys
from pathlib import Path
from forensic import bank_kernel, grid_kernel, kernel_warmup, recovered_kernel
kernel_warmup.start(sys.argv[3]).wait()
def signatures():
    return {name: [str(s) for s in k.signatures] for name, k in
            (("bank", bank_kernel._KERNEL), ("recovered", recovered_kernel._KERNEL), ("grid", grid_kernel._KERNEL))
            if k is not None}
warm = signatures()
from forensic.app.options import ReplayOptions
from forensic.app.pipeline import replay_trace
replay_trace(Path(sys.argv[1]), ReplayOptions.parse(variant=sys.argv[3]), Path(sys.argv[2]))
print(json.dumps({"warm": warm, "after": signatures()}))
"""


def test_the_replay_finds_its_kernels_loaded(tmp_path: Path) -> None:
    from dataclasses import replace

    from forensic.profiles import builtin_profile
    from forensic.scenarios import BUILTIN_SCENARIOS
    from forensic.simulator import simulate
    from forensic.trace import write_trace

    sc = BUILTIN_SCENARIOS["paper-v2x-mixed"].with_options(duration_s=20.0, rate_hz=10.0)
    profile = builtin_profile(sc.profile, sc.duration_s)
    path = write_trace(simulate(sc, profile, seed=1), tmp_path / "t.parquet")
    jittered = replace(sc, impairments=replace(sc.impairments, jitter_s=0.005))  # on the regular grid
    jittered_path = write_trace(simulate(jittered, profile, seed=1), tmp_path / "j.parquet")
    for trace, variant in ((path, "recovered-control"), (path, "paper"), (jittered_path, "recovered-control")):
        run = subprocess.run([sys.executable, "-c", _PROBE, str(trace), str(tmp_path / f"{variant}.json"), variant],
                             check=True, capture_output=True, text=True)
        got = json.loads(run.stdout.splitlines()[-1])
        assert set(got["warm"]) == {"bank", "recovered", "grid"}
        assert got["after"] == got["warm"], (trace.name, variant)  # no new specialisation loaded or compiled


def test_a_failing_warmup_is_silent() -> None:
    start("no-such-variant").wait()  # BankConfig refuses it; the replay's own call would say so
