"""The layers hold: the import contracts of pyproject.toml (import-linter, the dev extra), and
no function too long to read."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept() -> None:
    import subprocess
    import sys

    import importlinter  # noqa: F401  (a missing dev extra fails here, loudly)

    # In its own process: lint_imports calls logging.config.dictConfig, whose default disables
    # every logger that exists, so a later test on this worker would capture no warnings.
    run = subprocess.run(
        [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; "
         f"sys.exit(lint_imports(config_filename={str(ROOT / 'pyproject.toml')!r}, "
         "no_cache=True, no_logo=True))"],
        capture_output=True, text=True, timeout=300)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out
    assert "3 kept, 0 broken" in out, out


def test_no_function_runs_over_80_lines_unless_its_docstring_says_why() -> None:
    # A long function is split at its stages; one that may stay long says so in its
    # docstring with the words "long because".
    import ast

    long = []
    for path in sorted((ROOT / "retnav").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > 80 and "long because" not in (ast.get_docstring(node) or ""):
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
