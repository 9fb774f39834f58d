"""The API reference covers the package, and the docs tooling (docs/hooks.py, docs/griffe_docstrings.py) does what the
strict build relies on. The build itself is ``make docs`` (``mkdocs build --strict``)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
API = REPO / "docs" / "api"


def _load(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _public_modules() -> set[str]:
    out = set()
    for path in (REPO / "sdeoc_torch").rglob("*.py"):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1 and not any(p.startswith("_") for p in parts):
            out.add(".".join(parts))
    return out


def test_every_public_module_has_a_place_in_the_api_reference():
    documented = {m for page in API.glob("*.md") for m in re.findall(r"^::: (sdeoc_torch[\w.]*)", page.read_text(),
                                                                       re.M)}
    missing = sorted(_public_modules() - documented)
    assert not missing, f"modules without a '::: module' block in docs/api/*.md: {missing}"
    assert not documented - _public_modules(), "docs/api names modules that do not exist"


def test_every_api_page_is_in_the_navigation():
    nav = (REPO / "mkdocs.yml").read_text()
    pages = {f"api/{p.name}" for p in API.glob("*.md")}
    assert {p for p in pages if p not in nav} == set()


def test_grouped_entries_are_split_one_per_name():
    pytest.importorskip("griffe")  # the [docs] extra
    mod = _load(REPO / "docs" / "griffe_docstrings.py")
    text = ("Simulate.\n\nArgs:\n    T, dt: horizon and step;\n        in seconds.\n    seed / generator: the noise."
            "\n    x0: states.\n\nReturns:\n    a, b: not a parameter section, left alone.")
    assert mod.split_grouped_entries(text) == (
        "Simulate.\n\nArgs:\n    T: horizon and step;\n        in seconds.\n    dt: horizon and step;\n"
        "        in seconds.\n    seed: the noise.\n    generator: the noise.\n    x0: states.\n\nReturns:\n"
        "    a, b: not a parameter section, left alone.")
    assert mod.roles_to_code("a :class:`~sdeoc_torch.data.OneStepSampler` and :func:`fit_basis`.") == \
        "a `OneStepSampler` and `fit_basis`."


def test_repository_links_map_to_site_pages():
    pytest.importorskip("mkdocs")  # the [docs] extra
    hooks = _load(REPO / "docs" / "hooks.py")
    extra = {"README.md", "benchmarks/RESULTS.md"}
    # from a docs page out to the repository, from a repository page back into docs/, an image, a config file
    assert hooks._rewrite("[r](../benchmarks/RESULTS.md#top)", "THEORY.md", extra) == \
        "[r](repository/benchmarks/RESULTS.md#top)"
    assert hooks._rewrite("[t](../docs/THEORY.md#correction-1)", "repository/benchmarks/RESULTS.md", extra) == \
        "[t](../../THEORY.md#correction-1)"
    assert hooks._rewrite("![f](docs/figures/a.png)", "repository/README.md", extra) == "![f](../figures/a.png)"
    assert hooks._rewrite("[c](configs/default.yaml) [w](https://x.org/a.md)", "repository/README.md", extra) == \
        "[c](configs/default.yaml) [w](https://x.org/a.md)"
