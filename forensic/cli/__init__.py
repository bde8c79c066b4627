"""The ``forensic`` command line.

Each command is a thin function in a module of this package that calls one library
function; library code never prints or exits. Errors of the project's own type become one
line on stderr and exit code 3 (input errors) in :func:`main`; usage errors exit 2.
"""

from __future__ import annotations

import contextlib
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
from forensic.cli.app import app, console_err, skip_teardown_requested  # noqa: F401  (re-exported)


def main() -> None:
    """Console-script entry point."""
    from forensic.errors import ForensicError
    from forensic.memory import reuse_freed_memory

    reuse_freed_memory()

    try:
        app(standalone_mode=True)
    except SystemExit as done:
        if skip_teardown_requested():
            _exit_now(done.code)
        raise
    except ForensicError as err:  # pragma: no cover - app already handles these
        console_err.print(f"error: {err}", markup=False, highlight=False)
        sys.exit(3)


def _exit_now(code: object) -> None:
    """End the process with ``code`` (as ``sys.exit`` takes it) without the interpreter's
    teardown: the command's outputs are complete (files closed, threads joined, temporary
    folders removed), stdout and stderr are flushed here. The teardown of a process that
    loaded numba and LLVM (their objects and modules freed one by one) took 0.3-0.6 s."""
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe: nothing more to say
            stream.flush()
    os._exit(code or 0)
