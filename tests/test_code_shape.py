"""The house rules of the library code (oneshot/ robots/ train/ eval/): no function longer than 60
lines, and no module longer than 400 lines unless its docstring says which one concept it holds."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("oneshot", "robots", "train", "eval")
MAX_FUNCTION, MAX_MODULE = 60, 400


def _modules():
    for pkg in PACKAGES:
        yield from sorted((ROOT / pkg).rglob("*.py"))


def long_functions(source: str) -> list[tuple[str, int, int]]:
    """(name, first line, length) of every function longer than MAX_FUNCTION lines."""
    return [(n.name, n.lineno, n.end_lineno - n.lineno + 1) for n in ast.walk(ast.parse(source))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION]


def oversized(source: str) -> bool:
    doc = ast.get_docstring(ast.parse(source)) or ""
    return source.count("\n") > MAX_MODULE and "one concept" not in doc.lower()


def test_no_function_over_60_lines():
    bad = [f"{f.relative_to(ROOT)}:{line} {name} ({n} lines)" for f in _modules()
           for name, line, n in long_functions(f.read_text())]
    assert not bad, "functions over 60 lines:\n" + "\n".join(bad)


def test_no_module_over_400_lines_unless_one_concept():
    bad = [str(f.relative_to(ROOT)) for f in _modules() if oversized(f.read_text())]
    assert not bad, "modules over 400 lines without a 'One concept' docstring:\n" + "\n".join(bad)


def test_the_checks_catch_what_they_look_for():
    body = "\n".join(f"    x{i} = {i}" for i in range(61))
    assert long_functions(f"def f():\n{body}\n") == [("f", 1, 62)]
    assert not long_functions("def g():\n    return 1\n")
    filler = "\n" * 401
    assert oversized(f'"""Many things."""\n{filler}')
    assert not oversized(f'"""One concept: the world."""\n{filler}')
