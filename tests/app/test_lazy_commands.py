"""The command line imports a command's modules only when the command is looked up
(forensic/cli/app.py ``COMMAND_MODULES``): ``forensic replay`` starts without cvxpy,
scipy.signal, scipy.stats, jinja2 or the ingesters; ``forensic --help`` lists every command."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from forensic.cli.app import COMMAND_MODULES

#: Modules a replay of an observer variant does not need (each costs 0.1-0.9 s to import).
HEAVY = ("cvxpy", "scipy.linalg", "scipy.signal", "scipy.stats", "scipy.integrate", "scipy.optimize", "jinja2",
         "ingest.registry", "forensic.calibration", "forensic.design", "forensic.simulator")

_PROBE = """
import json, sys
import typer.main
from forensic.cli import app
group = typer.main.get_command(app)
command = group.get_command(None, sys.argv[1])
print(json.dumps({"name": command.name, "loaded": sorted(m for m in sys.argv[2:] if m in sys.modules)}))
"""


def _probe(command: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE, command, *HEAVY], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def test_replay_imports_none_of_the_other_commands_modules() -> None:
    assert _probe("replay") == {"name": "replay", "loaded": []}


def test_a_command_is_loaded_when_looked_up() -> None:
    loaded = _probe("design")["loaded"]
    assert {"cvxpy", "forensic.design"} <= set(loaded) and "ingest.registry" not in loaded


def test_help_lists_every_command() -> None:
    from forensic.cli import app

    result = CliRunner().invoke(app, ["--help"], terminal_width=200)
    assert result.exit_code == 0
    listed = [line.split()[1] for line in result.output.splitlines()
              if line.startswith("│ ") and len(line.split()) > 2 and line.split()[1] in COMMAND_MODULES]
    assert listed == list(COMMAND_MODULES)


def test_an_unknown_command_is_a_usage_error() -> None:
    from forensic.cli import app

    result = CliRunner().invoke(app, ["replya"])
    assert result.exit_code == 2
    assert "replya" in result.output
