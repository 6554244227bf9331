"""The layers hold: the import contracts of pyproject.toml (import-linter, the dev extra), and
no function too long to read."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept(capsys) -> None:
    from importlinter.cli import lint_imports  # a missing dev extra fails here, loudly

    code = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True,
                        no_logo=True)
    out = capsys.readouterr().out
    assert code == 0, out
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
