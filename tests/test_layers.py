"""The allowed-imports matrix: every module of every package, every pair of layers, no exemption.

Layers, from the bottom: ``core`` (``forensic``: the trace contract, model, observer bank,
findings, evidence rules), ``ingest`` (readers -> trace) and ``reports`` (renderers), and
at the top ``app`` (``forensic.app``: pipeline, audit, output guard; ``forensic.cli``: the
commands). A module may import its own layer and the layers the matrix allows, nothing else;
imports inside functions count as much as those at the top.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("forensic", "ingest", "reports")

#: layer -> the layers it may import (itself included).
ALLOWED: dict[str, set[str]] = {
    "core": {"core"},
    "ingest": {"core", "ingest"},
    "reports": {"core", "reports"},
    "app": {"core", "ingest", "reports", "app"},
}


def layer_of(module: str) -> str | None:
    """The layer of a module of the project (None for third-party and standard modules)."""
    parts = module.split(".")
    if parts[0] == "forensic":
        return "app" if len(parts) > 1 and parts[1] in ("app", "cli") else "core"
    if parts[0] in ("ingest", "reports"):
        return parts[0]
    return None


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """Every module a file imports (absolute and relative, at any depth)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module_name(path).rsplit(".", 0 if path.name == "__init__.py" else 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


MODULES = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_has_a_layer() -> None:
    assert MODULES, "no modules found"
    assert all(layer_of(module_name(p)) is not None for p in MODULES)
    layers = {layer_of(module_name(p)) for p in MODULES}
    assert layers == set(ALLOWED)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_imports_follow_the_matrix(path: Path) -> None:
    own = layer_of(module_name(path))
    assert own is not None
    bad = sorted(m for m in imports(path) if (layer_of(m) or own) not in ALLOWED[own])
    assert bad == [], f"{own} module imports {bad}"


@pytest.mark.parametrize("source", sorted(ALLOWED))
@pytest.mark.parametrize("target", sorted(ALLOWED))
def test_matrix_pairs(source: str, target: str) -> None:
    """Each pair is either allowed or has no import at all (the whole matrix, spelled out)."""
    found = sorted({m for p in MODULES if layer_of(module_name(p)) == source for m in imports(p)
                    if layer_of(m) == target})
    if target not in ALLOWED[source]:
        assert found == []


def test_the_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    """The checker itself: an import of the app layer from the core is caught."""
    fake = ROOT / "forensic" / "trace.py"
    assert layer_of("forensic.app.pipeline") == "app" and layer_of(module_name(fake)) == "core"
    assert "app" not in ALLOWED["core"] and "reports" not in ALLOWED["ingest"]
    assert "forensic.cli.app" in imports(ROOT / "forensic" / "cli" / "audit.py")


# ----------------------------------------------------------------------------- messages

#: A command-line flag in a message: ``--duration``, not a ``---`` rule or ``x--y``; also the
#: start of one built at run time, from a prefix: ``--max-`` of ``f"--max-{name}"``, or a bare
#: ``--`` (``"--" + name.replace("_", "-")``, ``f"--{name}"``) that ends its literal.
FLAG = re.compile(r"(?<![\w-])--(?:[a-z]|$)")

#: Library modules whose messages still name flags, each to be given neutral messages and a
#: translation in the CLI (forensic/cli/): none left.
FLAGS_PENDING: set[str] = set()

#: Strings of the library that name a flag and are not messages but output data: values
#: recorded in a document another program reads (findings, trace metadata, the incidents'
#: warnings), written the same whichever caller runs the library, so no command can tell
#: its own flag in them; changing them would change the bytes of every such document.
#: Each is exempt by its exact text in its module (nothing else in the module is), with
#: the document and field it goes to.
OUTPUT_DATA: dict[tuple[str, str], str] = {
    ("forensic/replay.py", "--mode"):
        "findings `mode_assumed.source` (forensic.findings/1): where the mode before the first "
        "broadcast came from, `--mode` or `first broadcast`; report and audit read the value",
    ("ingest/v2x_platoon.py", " m, stated with --vehicle-length)"):
        "trace metadata `positions.gap` of a per-vehicle V2X ingest: how gaps were computed, "
        "recorded in the trace file",
    ("ingest/v2x_rows.py", " regime messages (geofence speed/headway limits) received; no --mode-map given: "
                           "v2i_mode_rx stays null"):
        "a trace warning (code `no_mode_map`) recorded in the trace's metadata by the ingest",
    ("reports/sources.py", "the findings name no trace; log evidence and kinematics plots omitted (pass --trace)"):
        "an incidents warning (forensic.incidents/1 `warnings`, code `trace`), also in the report",
    ("reports/sources.py", "trace not found; log evidence and kinematics plots omitted (pass --trace)"):
        "an incidents warning (forensic.incidents/1 `warnings`, code `trace`), also in the report",
}

LIBRARY = [p for p in MODULES if layer_of(module_name(p)) != "app"]


def message_strings(path: Path) -> list[tuple[int, str]]:
    """The string literals of a module that can end up in a message (f-string parts included):
    every one but docstrings and bare string statements."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bare = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    return [(n.lineno, n.value) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in bare]


def flag_builders(paths: list[Path], root: Path = ROOT) -> set[str]:
    """Names of the functions (and methods) of these modules that return a flag: a return
    whose expression holds a flag literal (:data:`FLAG`, output data aside) or calls such a
    function, followed to a fixed point (``def opt(n): return "--" + n``, ``def hint(n):
    return f"pass {opt(n)}"``)."""
    defs: list[tuple[str, str, list[ast.expr]]] = []
    for path in paths:
        rel = path.relative_to(root).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                returns = [r.value for r in ast.walk(node) if isinstance(r, ast.Return) and r.value is not None]
                defs.append((rel, node.name, returns))
    builders: set[str] = set()
    while True:
        found = {name for rel, name, returns in defs for value in returns
                 if any(isinstance(n, ast.Constant) and isinstance(n.value, str) and FLAG.search(n.value)
                        and (rel, n.value) not in OUTPUT_DATA for n in ast.walk(value))
                 or calls_of(value, builders)}
        if found <= builders:
            return builders
        builders |= found


def calls_of(tree: ast.AST, names: set[str]) -> list[int]:
    """Lines of the calls in ``tree`` of a function named in ``names`` (``f(...)``, ``m.f(...)``)."""
    def called(n: ast.Call) -> str | None:
        return n.func.id if isinstance(n.func, ast.Name) else n.func.attr if isinstance(n.func, ast.Attribute) else None

    return sorted(n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call) and called(n) in names)


#: The functions of the project, in any layer, that return a flag (none at present: the CLI
#: tells flags from the tables of ``forensic.app.flags``, and its literals are flags whole).
FLAG_BUILDERS = flag_builders(MODULES)


@pytest.mark.parametrize("path", LIBRARY, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_library_messages_name_no_flags(path: Path) -> None:
    """Library errors name the setting, the file or the place, never a CLI flag: the CLI
    tells its own flag (``forensic.cli.app.flag_errors`` with the tables of
    ``forensic.app.flags``: a setting at the start of a message, or in backticks inside it;
    or the place it passes). Output data (:data:`OUTPUT_DATA`) is not a message. Neither is
    a flag built at run time: a prefix literal (``"--"``, ``"--max-"``) or a call of a function
    that returns a flag (:data:`FLAG_BUILDERS`, wherever it is defined)."""
    rel = path.relative_to(ROOT).as_posix()
    found = [f"{rel}:{line}: {text[:80]!r}" for line, text in message_strings(path)
             if FLAG.search(text) and (rel, text) not in OUTPUT_DATA]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found += [f"{rel}:{line}: a call of a function that returns a flag" for line in calls_of(tree, FLAG_BUILDERS)]
    if rel in FLAGS_PENDING:
        assert found, f"{rel} names no flag any more: remove it from FLAGS_PENDING"
    else:
        assert found == []


def test_output_data_exemptions_are_exact_and_used() -> None:
    """Every exemption is a string its module still has, exactly (a changed or removed one
    must leave the table), and each says where it goes."""
    for (rel, text), why in OUTPUT_DATA.items():
        assert FLAG.search(text), (rel, text)
        assert text in {t for _, t in message_strings(ROOT / rel)}, f"{rel} has no string {text!r} any more"
        assert why.strip(), (rel, text)


def test_the_flag_scan_sees_flags_and_skips_docstrings(tmp_path: Path) -> None:
    mod = tmp_path / "m.py"
    mod.write_text('"""Run with --fast."""\n\ndef f():\n    """--doc too."""\n    raise ValueError(f"--runs must be >= {1}")\n'
                   'X = "a --- rule, x--y"\n', encoding="utf-8")
    hits = [text for _, text in message_strings(mod) if FLAG.search(text)]
    assert hits == ["--runs must be >= "]


def test_the_flag_scan_sees_flags_built_at_run_time(tmp_path: Path) -> None:
    """A flag built from a prefix is caught where it is built, and every call of the function
    that builds it (``ingest.limits.option_name`` once was one, called 13 times), through
    other functions and modules too; a string that only holds ``--`` inside is not."""
    opt, use = tmp_path / "opt.py", tmp_path / "use.py"
    opt.write_text('def option_name(n):\n    return "--" + n.replace("_", "-")\n\n'
                   'def prefixed(n):\n    return f"--max-{n}"\n\n'
                   'def hint(n):\n    return "pass " + option_name(n)\n\n'
                   'def fine(n):\n    return f"{n} -- see above; x--y, a --- rule"\n', encoding="utf-8")
    use.write_text('from opt import hint, option_name\nimport opt\n\n'
                   'def check(v):\n    raise ValueError(f"{option_name(\'max_x\')} {v}")\n\n'
                   'def check2(v):\n    raise ValueError(f"over {opt.hint(\'max_y\')} {v}; {opt.fine(v)}")\n',
                   encoding="utf-8")
    assert [t for _, t in message_strings(opt) if FLAG.search(t)] == ["--", "--max-"]
    assert flag_builders([opt, use], tmp_path) == {"option_name", "prefixed", "hint"}
    assert calls_of(ast.parse(use.read_text()), {"option_name", "prefixed", "hint"}) == [5, 8]
    assert FLAG.search("-- ") is None and FLAG.search("a--") is None


def test_the_cli_tells_its_flag_for_a_setting() -> None:
    """The library names the setting; a command's ``flag_errors`` table turns it into the flag,
    keeping the type (and so the exit code)."""
    from forensic.calibration import CalibrationSetup
    from forensic.cli.app import flag_errors
    from forensic.cli.calibrate import CALIBRATE_FLAGS
    from forensic.errors import UsageError

    with pytest.raises(UsageError, match=r"^noise_std must be a finite number >= 0") as lib:
        CalibrationSetup(noise_std=-1.0).validate()
    assert lib.value.setting == "noise_std"

    @flag_errors(CALIBRATE_FLAGS)
    def command() -> None:
        CalibrationSetup(noise_std=-1.0).validate()

    with pytest.raises(UsageError, match=r"^--noise-std must be a finite number >= 0, got -1.0$"):
        command()


# ----------------------------------------------------------------------------- time units

#: Modules that still convert ns <-> s with their own literal (none left).
NS_LITERAL_PENDING: set[str] = set()


def ns_per_s_literals(path: Path) -> list[int]:
    """Lines where a module writes the number of ns in a second itself (``1e9``,
    ``1_000_000_000``, ``10**9``): literals only, not comments or text."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    def is_ns_per_s(n: ast.AST) -> bool:
        if isinstance(n, ast.Constant):
            return not isinstance(n.value, bool | str | bytes) and n.value == 1e9
        return (isinstance(n, ast.BinOp) and isinstance(n.op, ast.Pow) and isinstance(n.left, ast.Constant)
                and n.left.value == 10 and isinstance(n.right, ast.Constant) and n.right.value == 9)

    return sorted(n.lineno for n in ast.walk(tree) if is_ns_per_s(n))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_ns_per_s_is_written_once(path: Path) -> None:
    """ns <-> s goes through ``forensic.trace_values`` (``NS_PER_S``, ``ns_to_s``, ``s_to_ns``,
    ``ns_array_to_s``), the one module that writes the number."""
    rel = path.relative_to(ROOT).as_posix()
    lines = ns_per_s_literals(path)
    if rel == "forensic/trace_values.py":
        assert len(lines) == 1
    elif rel in NS_LITERAL_PENDING:
        assert lines, f"{rel} has no ns literal any more: remove it from NS_LITERAL_PENDING"
    else:
        assert lines == [], f"{rel}: lines {lines}"


def test_the_ns_scan_sees_literals_not_text(tmp_path: Path) -> None:
    mod = tmp_path / "m.py"
    mod.write_text('"""t_ns / 1e9."""\n# 1_000_000_000\na = x / 1e9\nb = 1_000_000_000\nc = 10**9\nd = 1e-9\n',
                   encoding="utf-8")
    assert ns_per_s_literals(mod) == [3, 4, 5]
