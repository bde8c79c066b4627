"""The ``forensic`` command line.

Each command is a thin function in a module of this package that calls one library
function; library code never prints or exits. Errors of the project's own type become one
line on stderr and exit code 3 (input errors) in :func:`main`; usage errors exit 2.
"""

from __future__ import annotations

import os
import sys

# One BLAS thread per process, set before numpy loads OpenBLAS (a user's setting is kept).
# The commands parallelise over processes (audit, evaluate and calibrate workers); on a
# loaded machine OpenBLAS's own threads wait for cores and made each small matrix function
# slow: `scipy.linalg.expm` of an 81x81 platoon system took 20-180 ms instead of 0.3 ms,
# 2.6 s of a 120-run batch simulation (forensic/memory.py has the other process tuning).
# The results are the same bits (gemm splits over threads by output blocks).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Each command's module is imported when the command is looked up (forensic.cli.app.COMMAND_MODULES).
from forensic.cli.app import app, console_err  # noqa: F401  (re-exported)


def main() -> None:
    """Console-script entry point."""
    from forensic.errors import ForensicError
    from forensic.memory import reuse_freed_memory

    reuse_freed_memory()

    try:
        app(standalone_mode=True)
    except ForensicError as err:  # pragma: no cover - app already handles these
        console_err.print(f"error: {err}", markup=False, highlight=False)
        sys.exit(3)
