"""The import contract between the project's top-level packages, read from the source with ``ast``.

- ``oneshot/`` is the robot-agnostic core: it imports none of ``robots/``, ``train/``, ``eval/``, ``scripts/``.
- ``robots/`` (the iCub, the examiner, the scene) imports none of ``train/``, ``eval/``, ``scripts/``.
- No cycle between top-level packages: if ``eval`` imports ``train``, nothing in ``train`` imports ``eval``.

Every import counts: ``import x``, ``from x import y``, imports inside functions (deferred imports
are still dependencies), relative imports (resolved against the importing module), and
``importlib.import_module("x")`` / ``__import__("x")`` with a literal name.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("oneshot", "robots", "train", "eval", "scripts")
FORBIDDEN = {
    "oneshot": ("robots", "train", "eval", "scripts"),
    "robots": ("train", "eval", "scripts"),
}
"""Importer -> the packages it must not import."""


@dataclasses.dataclass(frozen=True)
class Import:
    """One import statement: the importing file (relative to the root), its line, the absolute module."""

    file: str
    line: int
    module: str

    @property
    def target(self) -> str:
        return self.module.split(".")[0]

    def __str__(self) -> str:
        return f"{self.file}:{self.line} imports {self.module}"


def module_name(root: Path, path: Path) -> str:
    """Dotted name of a source file under ``root`` (a package's ``__init__.py`` names the package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(root: Path, path: Path, node: ast.ImportFrom) -> str:
    """The absolute module of ``from <node.module> import ...``, relative levels resolved."""
    if node.level == 0:
        return node.module or ""
    package = module_name(root, path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    if node.level - 1 > len(package) - 1:
        raise ValueError(f"{path.relative_to(root)}:{node.lineno}: relative import beyond the top-level package")
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _literal_import(node: ast.Call) -> str | None:
    """The module of ``importlib.import_module("m")`` or ``__import__("m")``, when it is a literal."""
    f = node.func
    named = (isinstance(f, ast.Name) and f.id in ("__import__", "import_module")) or (
        isinstance(f, ast.Attribute) and f.attr == "import_module"
    )
    if named and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
        return node.args[0].value
    return None


def imports_of(root: Path, path: Path) -> list[Import]:
    """Every import in one file, anywhere in it (module level, functions, classes, branches)."""
    rel = path.relative_to(root).as_posix()
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [Import(rel, node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(root, path, node)
            if node.module is None:  # from . import a, b: the names are submodules of the package
                found += [Import(rel, node.lineno, f"{module}.{alias.name}") for alias in node.names]
            else:
                found.append(Import(rel, node.lineno, module))
        elif isinstance(node, ast.Call) and (module := _literal_import(node)):
            found.append(Import(rel, node.lineno, module))
    return sorted(found, key=lambda i: (i.file, i.line, i.module))


def project_imports(root: Path, packages=PACKAGES) -> list[Import]:
    """The imports of every module of ``packages`` under ``root`` between those packages."""
    found = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            found += [i for i in imports_of(root, path) if i.target in packages]
    return found


def layer_violations(imports: list[Import], forbidden=FORBIDDEN) -> list[str]:
    """One line per import that crosses a forbidden boundary."""
    out = []
    for i in imports:
        importer = i.file.split("/")[0]
        if i.target in forbidden.get(importer, ()):
            out.append(f"{i} ({importer}/ must not import {i.target}/)")
    return out


def package_cycles(imports: list[Import]) -> list[str]:
    """Cycles of the graph between top-level packages, each with one import per edge as its witness."""
    witness: dict[tuple[str, str], Import] = {}
    for i in imports:
        edge = (i.file.split("/")[0], i.target)
        if edge[0] != edge[1]:
            witness.setdefault(edge, i)
    graph: dict[str, list[str]] = {}
    for a, b in sorted(witness):
        graph.setdefault(a, []).append(b)
    cycles, seen = [], set()

    def walk(node: str, path: list[str]) -> None:
        for nxt in graph.get(node, []):
            if nxt in path:
                loop = path[path.index(nxt) :] + [nxt]
                key = frozenset(zip(loop, loop[1:]))
                if key not in seen:
                    seen.add(key)
                    edges = "; ".join(str(witness[e]) for e in zip(loop, loop[1:]))
                    cycles.append(f"cycle {' -> '.join(loop)}: {edges}")
            else:
                walk(nxt, path + [nxt])

    for start in sorted(graph):
        walk(start, [start])
    return cycles


# ---------------------------------------------------------------------------------------------
# The project's tree


def test_the_core_and_the_robots_import_no_layer_above_them():
    imports = project_imports(REPO)
    assert len({i.file for i in imports}) > 50  # the tree was read (a broken glob would pass vacuously)
    violations = layer_violations(imports)
    assert not violations, "forbidden imports:\n" + "\n".join(violations)


def test_no_cycle_between_top_level_packages():
    cycles = package_cycles(project_imports(REPO))
    assert not cycles, "import cycles between packages:\n" + "\n".join(cycles)


# ---------------------------------------------------------------------------------------------
# The checker itself


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_checker_names_file_line_and_module_of_a_forbidden_import(tmp_path):
    root = _tree(tmp_path, {
        "oneshot/__init__.py": "",
        "oneshot/x.py": "import numpy as np\n\n\ndef f():\n    from robots.icub import constants\n",
        "oneshot/sub/__init__.py": "",
        "oneshot/sub/y.py": "from .. import x\nfrom ..x import f\n",
        "robots/__init__.py": "import oneshot.x\n",
        "robots/z.py": "__import__('eval.game')\n",
        "eval/__init__.py": "",
    })
    imports = project_imports(root, ("oneshot", "robots", "eval"))
    assert [str(i) for i in imports if i.file == "oneshot/sub/y.py"] == [
        "oneshot/sub/y.py:1 imports oneshot.x", "oneshot/sub/y.py:2 imports oneshot.x"]
    assert "numpy" not in {i.module for i in imports}
    assert layer_violations(imports) == [
        "oneshot/x.py:5 imports robots.icub (oneshot/ must not import robots/)",
        "robots/z.py:1 imports eval.game (robots/ must not import eval/)",
    ]


def test_checker_finds_a_cycle_between_packages(tmp_path):
    root = _tree(tmp_path, {
        "a/__init__.py": "",
        "a/x.py": "import b.y\n",
        "b/__init__.py": "",
        "b/y.py": "\n\ndef g():\n    from a import x\n",
        "c/__init__.py": "import a\n",
    })
    imports = project_imports(root, ("a", "b", "c"))
    assert package_cycles(imports) == ["cycle a -> b -> a: a/x.py:1 imports b.y; b/y.py:4 imports a"]
    assert layer_violations(imports, {"a": ("b",)}) == ["a/x.py:1 imports b.y (a/ must not import b/)"]
    (root / "b/y.py").write_text("import c\n")
    assert package_cycles(project_imports(root, ("a", "b", "c"))) == [
        "cycle a -> b -> c -> a: a/x.py:1 imports b.y; b/y.py:1 imports c; c/__init__.py:1 imports a"]


def test_relative_import_beyond_the_top_level_package_is_refused(tmp_path):
    root = _tree(tmp_path, {"a/__init__.py": "", "a/x.py": "from ...q import r\n"})
    with pytest.raises(ValueError, match=r"a/x.py:1: relative import beyond the top-level package"):
        project_imports(root, ("a",))
