"""The documentation stands alone and agrees with the repository.

* every relative markdown link in README.md and docs/*.md points to an existing file (and, for a link into a
  markdown file, to an existing heading);
* every ``#correction-N`` anchor used anywhere in the tree (*.py, *.md, *.yaml) exists in docs/THEORY.md;
* configs/default.yaml and configs/scalar_pf.yaml resolve to the same config;
* the README config table states the basis size and the data size (N x R) that the YAML files hold.
"""

from __future__ import annotations

import importlib
import math
import os
import re
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from sdeoc_torch.basis_factories import MonomialBasis
from sdeoc_torch.control.kpi import KPI_DESIGN_SIZE, KPI_POINTWISE_SIZE
from sdeoc_torch.options import DESIGN_SIZE
from sdeoc_torch.pipelines import KPIControl
from sdeoc_torch.pipelines.pf import _default_basis as pf_default_basis

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted([REPO / "README.md", *(REPO / "docs").glob("*.md")])
THEORY = REPO / "docs" / "THEORY.md"
SKIP_DIRS = {"__pycache__", "runs", "build", "dist", "lightning_logs", "out"}

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
_INLINE_CODE = re.compile(r"`[^`\n]*`")
_CORRECTION = re.compile(r"#correction-(\d+)\b")


# ------------------------------------------------------------------------------------------------- markdown helpers
def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code spans (links there are code, not links)."""
    return _INLINE_CODE.sub("", _FENCE.sub("", text))


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (``-`` and ``_`` kept), spaces -> ``-``."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    out: set[str] = set()
    seen: dict[str, int] = {}
    for line in _FENCE.sub("", path.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        s = _slug(m.group(1))
        k = seen.get(s, 0)
        seen[s] = k + 1
        out.add(s if k == 0 else f"{s}-{k}")
    return out


def _links(path: Path) -> list[str]:
    return [m.group(1) for m in _LINK.finditer(_prose(path.read_text(encoding="utf-8")))]


def _is_external(target: str) -> bool:
    return bool(re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I))  # http:, https:, mailto:, ...


def _tree_files(suffixes: tuple[str, ...]) -> list[Path]:
    files = []
    for root, dirs, names in os.walk(REPO):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d not in SKIP_DIRS and not d.endswith(".egg-info")]
        files += [Path(root) / n for n in names if n.endswith(suffixes)]
    return sorted(files)


# --------------------------------------------------------------------------------------------------------- links
def test_docs_pages_exist():
    for name in ("README.md", "THEORY.md", "BENCHMARKS.md", "JUDGING.md", "BAD_INPUT.md"):
        assert (REPO / "docs" / name).is_file(), name


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page: Path):
    bad = []
    for target in _links(page):
        if _is_external(target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = page if not file_part else (page.parent / file_part).resolve()
        if not dest.exists():
            bad.append(f"{target}: no file {dest}")
            continue
        if REPO not in dest.parents and dest != REPO:
            bad.append(f"{target}: points outside the repository")
            continue
        if anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.relative_to(REPO)}")
    assert not bad, f"{page.relative_to(REPO)}:\n" + "\n".join(bad)


def test_theory_has_the_ten_corrections():
    anchors = _anchors(THEORY)
    assert {f"correction-{i}" for i in range(1, 11)} <= anchors
    assert {"corrections-to-the-paper", "measured-facts-that-shaped-the-design", "conventions"} <= anchors


def test_correction_anchors_used_in_the_tree_exist():
    anchors = _anchors(THEORY)
    used: dict[str, list[str]] = {}
    for f in _tree_files((".py", ".md", ".yaml")):
        for m in _CORRECTION.finditer(f.read_text(encoding="utf-8", errors="replace")):
            used.setdefault(f"correction-{m.group(1)}", []).append(str(f.relative_to(REPO)))
    assert used, "no #correction-N anchor found in the tree (the docs link them)"
    missing = {a: sorted(set(fs)) for a, fs in used.items() if a not in anchors}
    assert not missing, f"anchors used but not in docs/THEORY.md: {missing}"


# ------------------------------------------------------------------------------------------------------- configs
def test_default_config_is_scalar_pf(train_module):
    parser = train_module.build_parser()
    dumps = []
    for name in ("default.yaml", "scalar_pf.yaml"):
        cfg = parser.parse_args(["--config", str(REPO / "configs" / name)])
        for key in ("config", "out"):
            cfg.pop(key, None)
        dumps.append(parser.dump(cfg, skip_validation=True))
    assert dumps[0] == dumps[1]


def _readme_config_rows() -> list[dict[str, str]]:
    """Rows of the first table in the README section "Configs and the training script", as header -> cell."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    m = re.search(r"^## Configs and the training script\s*$(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README has no section 'Configs and the training script'"
    lines = [ln.strip() for ln in m.group(1).splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    table = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        table.append([c.strip() for c in ln.strip("|").split("|")])
    header, rows = table[0], table[2:]
    assert set(re.fullmatch(r":?-+:?", c) is not None for c in table[1]) == {True}, "malformed table"
    return [dict(zip(header, row, strict=True)) for row in rows]


def _import(path: str) -> Any:
    module, _, name = path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def _design_value(init_args: dict[str, Any], key: str, default: Any) -> Any:
    """``method.init_args.design.<key>`` (nested layout; ``design`` may itself be ``class_path``/``init_args``),
    falling back to the flat ``method.init_args.<key>``, then to the method's default."""
    design = init_args.get("design")
    if isinstance(design, dict):
        inner = design.get("init_args", design)
        if isinstance(inner, dict) and key in inner:
            return inner[key]
    return init_args.get(key, default)


def _closed_loop(args: dict[str, Any], n: int) -> str:
    """The KPI closed loop a config runs: its own, else the default of the basis it names (or leaves out)."""
    given = (args.get("policy_iteration") or {}).get("closed_loop")
    if given is not None:
        return str(given)
    named = MonomialBasis(degree=(1, 2)) if "basis" in args else None  # any named basis: its default differs
    return KPIControl(basis=named).resolve(n).options.closed_loop


def _config_facts(path: Path) -> dict[str, Any]:
    """Problem name, basis size K, N and R of a config, read from the YAML (system and basis built by class path)."""
    cfg = yaml.safe_load(path.read_text(encoding="utf-8"))
    system = _import(cfg["system"]["class_path"])(**(cfg["system"].get("init_args") or {}))
    args = cfg["method"].get("init_args") or {}
    kpi = cfg["method"]["class_path"].endswith("KPIControl")
    if "basis" in args:  # else the method's default basis and data size (a config naming only system and method)
        spec = args["basis"]
        factory = _import(spec["class_path"])(**(spec.get("init_args") or {}))
    else:
        factory = KPIControl().resolve(system.n).basis if kpi else pf_default_basis()
    basis = factory.build(system)
    K = int(basis(torch.zeros(1, system.n, dtype=torch.float64)).shape[-1])
    pointwise = kpi and _closed_loop(args, system.n) == "pointwise"
    N, R = (KPI_POINTWISE_SIZE if pointwise else KPI_DESIGN_SIZE) if kpi else DESIGN_SIZE
    return {"problem": system.name, "K": K, "N": int(_design_value(args, "n_states", N)),
            "R": int(_design_value(args, "n_realizations", R))}


def _column(row: dict[str, str], prefix: str) -> str:
    keys = [k for k in row if k.lower().startswith(prefix)]
    assert len(keys) == 1, f"the README config table needs one column starting with {prefix!r}, has {list(row)}"
    return row[keys[0]]


def test_readme_config_table_matches_the_configs():
    rows = _readme_config_rows()
    assert rows, "the README config table is empty"
    named: list[str] = []
    bad: list[str] = []
    for row in rows:
        files = re.findall(r"`([\w.-]+\.yaml)`", _column(row, "config"))
        assert files, f"row names no config file: {row}"
        named += files
        k_match = re.search(r"(\d+) (?:RBF|monomials|functions)", _column(row, "basis"))
        assert k_match, f"basis cell states no size (e.g. '96 RBF', '14 monomials'): {row}"
        sizes = re.findall(r"(\d+(?:\.\d+)?(?:e\d+)?) x (\d+(?:\.\d+)?(?:e\d+)?)", _column(row, "data"))
        logged = all("data" in yaml.safe_load((REPO / "configs" / f).read_text(encoding="utf-8")) for f in files)
        if logged and not sizes:  # a config that reads a log (top-level data:): its size is the log's
            sizes = [("nan", "nan")]
        assert len(sizes) in (1, len(files)), f"data cell must give one N x R or one per config file: {row}"
        if len(sizes) == 1:
            sizes = sizes * len(files)
        for name, (n_txt, r_txt) in zip(files, sizes, strict=True):
            facts = _config_facts(REPO / "configs" / name)
            stated = {"problem": _column(row, "problem"), "K": int(k_match.group(1)),
                      "N": float(n_txt), "R": float(r_txt)}
            for key, value in stated.items():
                actual = facts[key]
                if isinstance(value, float) and math.isnan(value):
                    continue
                same = value == actual if isinstance(value, str) else math.isclose(value, actual)
                if not same:
                    bad.append(f"{name}: README says {key} = {value}, the YAML gives {actual}")
    assert not bad, "\n".join(bad)
    assert len(named) == len(set(named)), f"a config appears in two rows: {named}"
    on_disk = {p.name for p in (REPO / "configs").glob("*.yaml")}
    assert set(named) == on_disk, f"configs not in the README table: {sorted(on_disk - set(named))}"
