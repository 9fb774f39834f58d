"""House rules of the package, checked from its source: downward imports (no cycles, counting imports inside
functions), short functions, modest modules, narrow signatures, no print in library code, and no pointer to
documents outside the repository."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import pkgutil
import subprocess
from pathlib import Path

import pytest

import sdeoc_torch

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "sdeoc_torch"
MAX_PARAMS = 12
MAX_FUNCTION_LINES = 100
MAX_MODULE_LINES = 700


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Package modules imported anywhere in the file (module level or inside functions)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = base[: len(base) - (node.level - 1)]
                mod = ".".join(pkg + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):  # a package's own parents are not edges
                found.add(t)
    return found


def test_no_import_cycles() -> None:
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(u: str) -> None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                cycles.append([*stack[stack.index(v):], v])
            elif v not in state:
                visit(v)
        stack.pop()
        state[u] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name)
    assert not cycles, f"import cycles: {cycles}"


def _functions() -> list[tuple[str, int, str, ast.AST]]:
    out = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((name, node.lineno, node.name, node))
    return out


def test_functions_fit_on_a_screen() -> None:
    long = [(m, line, f, n.end_lineno - n.lineno + 1) for m, line, f, n in _functions()
            if n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"


def test_modules_are_modest() -> None:
    sizes = {name: len(path.read_text().splitlines()) for name, path in _modules().items()}
    big = {name: n for name, n in sizes.items() if n > MAX_MODULE_LINES}
    assert not big, f"modules over {MAX_MODULE_LINES} lines: {big}"


def _public_callables() -> list[tuple[str, object]]:
    seen: set[int] = set()
    out: list[tuple[str, object]] = []
    for info in pkgutil.walk_packages(sdeoc_torch.__path__, "sdeoc_torch."):
        mod = importlib.import_module(info.name)
        for attr, obj in vars(mod).items():
            if attr.startswith("_") or getattr(obj, "__module__", "").split(".")[0] != "sdeoc_torch":
                continue
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if inspect.isclass(obj):
                out.append((f"{obj.__module__}.{obj.__qualname__}", obj.__init__))
                out += [(f"{obj.__module__}.{obj.__qualname__}.{k}", v) for k, v in vars(obj).items()
                        if not k.startswith("_") and inspect.isfunction(v)]
            elif inspect.isfunction(obj):
                out.append((f"{obj.__module__}.{obj.__qualname__}", obj))
    return out


def test_no_public_signature_over_twelve_parameters() -> None:
    """Every public function, method and constructor, dataclasses' generated ``__init__`` included."""
    wide = []
    checked = 0
    for name, fn in _public_callables():
        try:
            params = [p for p in inspect.signature(fn).parameters.values() if p.name not in ("self", "cls")]
        except (TypeError, ValueError):
            continue
        checked += 1
        if len(params) > MAX_PARAMS:
            wide.append((name, len(params)))
    assert checked > 100, f"only {checked} signatures found: the enumeration is broken"
    assert not wide, f"signatures over {MAX_PARAMS} parameters: {wide}"


def test_options_are_frozen_dataclasses() -> None:
    from sdeoc_torch import options

    for name in options.__all__:
        obj = getattr(options, name)
        if inspect.isclass(obj):
            assert dataclasses.is_dataclass(obj) and obj.__dataclass_params__.frozen, name


def test_no_print_in_library_code() -> None:
    calls = [(m, line) for m, path in _modules().items() for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print"
             for line in [node.lineno]]
    assert not calls, f"print() in library code: {calls}"


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_nothing_points_outside_the_repository() -> None:
    """Users do not have the project's private specification: no file in the repository may cite it."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    word = "SP" + "EC"  # spelled so that this file does not match itself
    hits = [f for f in files if (ROOT / f).is_file() and (ROOT / f).suffix in {".py", ".md", ".yaml", ".toml", ""}
            and word in (ROOT / f).read_text(errors="ignore")]
    assert not hits, f"files citing {word}: {hits}"
