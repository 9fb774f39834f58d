"""Griffe extension (mkdocs.yml, mkdocstrings ``extensions:``): two conventions of the package's docstrings.

* Grouped entries: parameters that share a meaning are documented together, ``T, dt: horizon and step`` or
  ``seed / generator: the noise source``. Griffe reads such an entry as one parameter named ``"T, dt"``, which does
  not exist, and warns (a strict build fails). The entry is rewritten, before the docstring is parsed, into one
  entry per name with the shared description, so each parameter is documented under its own name.
* Sphinx roles, ``:class:`~sdeoc_torch.data.OneStepSampler``` (read in editors and by ``help()``), would show
  verbatim in Markdown: they become code, ``OneStepSampler`` (the last component after a ``~``). Not links: many
  name objects outside the package or relative to the module, which a strict build could not resolve.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_HEADER = re.compile(r"^(\s*)(Args|Arguments|Parameters|Attributes|Keyword Args|Other Parameters):\s*$")
_GROUPED = re.compile(r"^(\s*)([\w*]+(?:\s*[,/]\s*[\w*]+)+)(\s*\([^)]*\))?:(\s.*|)$")
_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj|const):`(~?)([^`]+)`")


def roles_to_code(text: str) -> str:
    """``text`` with each Sphinx role as inline code (``~`` keeps the last dotted component)."""
    return _ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)


def split_grouped_entries(text: str) -> str:
    """``text`` with each grouped entry of its parameter/attribute sections repeated once per name."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        header = _HEADER.match(lines[i])
        out.append(lines[i])
        i += 1
        if header is None:
            continue
        base = len(header.group(1))
        while i < len(lines):
            line = lines[i]
            indent = len(line) - len(line.lstrip())
            if line.strip() and indent <= base:
                break
            m = _GROUPED.match(line)
            if m is None:
                out.append(line)
                i += 1
                continue
            j = i + 1  # the entry's continuation lines are indented deeper
            while j < len(lines) and lines[j].strip() and len(lines[j]) - len(lines[j].lstrip()) > indent:
                j += 1
            for name in re.split(r"\s*[,/]\s*", m.group(2)):
                out.append(f"{m.group(1)}{name}{m.group(3) or ''}:{m.group(4)}")
                out.extend(lines[i + 1:j])
            i = j
    return "\n".join(out)


class HouseDocstrings(griffe.Extension):
    """Applies :func:`split_grouped_entries` and :func:`roles_to_code` to every docstring griffe loads."""

    def on_instance(self, *, node: Any, obj: griffe.Object, agent: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = roles_to_code(split_grouped_entries(obj.docstring.value))
