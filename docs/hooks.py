"""mkdocs hooks (mkdocs.yml ``hooks:``): the repository's other markdown pages join the site, and links follow.

The narrative pages in docs/ link to ``../README.md``, ``../CHANGELOG.md`` and ``../benchmarks/*.md``, and those
pages link back into docs/ -- links that work on GitHub and in a checkout. mkdocs only knows ``docs_dir``, so in a
strict build every such link would be a warning. Instead of copying the pages (two copies to keep in step) they
are read where they are, as site pages under ``repository/`` (``repository/`` itself is the README), listed in the
navigation, and every relative link in every page is mapped from the repository path it points to to that file's
place on the site. A link to a repository file that is on neither (a script, a config) is left as it is, so the
strict build reports it.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files
from mkdocs.structure.pages import Page

REPO = Path(__file__).resolve().parents[1]
PREFIX = "repository"
EXTRA = ("README.md", "CHANGELOG.md", "benchmarks/*.md")

_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"(!?\[[^\]]*\]\()([^)\s]+)((?:\s+\"[^\"]*\")?\))")


def _extra_paths() -> list[str]:
    out: list[str] = []
    for pattern in EXTRA:
        out += sorted(p.relative_to(REPO).as_posix() for p in REPO.glob(pattern) if p.is_file())
    return out


def on_files(files: Files, config: Any) -> Files:
    for rel in _extra_paths():
        files.append(File.generated(config, f"{PREFIX}/{rel}", abs_src_path=str(REPO / rel)))
    return files


def on_config(config: Any) -> Any:
    """The repository pages as a "Repository" section at the end of the navigation."""
    titles = {"README.md": "README", "CHANGELOG.md": "Changelog"}
    pages = [{titles.get(rel, rel.removeprefix("benchmarks/")): f"{PREFIX}/{rel}"} for rel in _extra_paths()]
    if config.get("nav") is not None:
        config["nav"].append({"Repository": pages})
    return config


def _repository_path(src_uri: str) -> str:
    """Where a site page lives in the repository."""
    if src_uri.startswith(PREFIX + "/"):
        return src_uri[len(PREFIX) + 1:]
    return f"docs/{src_uri}"


def _site_path(repo_path: str, extra: set[str]) -> str | None:
    """The site's name for a repository file (None: not on the site)."""
    if repo_path.startswith("docs/"):
        return repo_path[len("docs/"):]
    if repo_path in extra:
        return f"{PREFIX}/{repo_path}"
    return None


def _rewrite(text: str, page_uri: str, extra: set[str]) -> str:
    here = posixpath.dirname(_repository_path(page_uri))

    def link(m: re.Match[str]) -> str:
        target = m.group(2)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith(("#", "/")):
            return m.group(0)
        path, _, anchor = target.partition("#")
        site = _site_path(posixpath.normpath(posixpath.join(here, path)), extra)
        if site is None:
            return m.group(0)
        new = posixpath.relpath(site, posixpath.dirname(page_uri) or ".")
        return m.group(1) + new + (f"#{anchor}" if anchor else "") + m.group(3)

    return _LINK.sub(link, text)


def on_page_markdown(markdown: str, page: Page, config: Any, files: Files) -> str:
    extra = set(_extra_paths())
    out, last = [], 0
    # links inside code (fenced blocks, inline spans) are code, not links
    for m in re.finditer(f"{_FENCE.pattern}|{_CODE.pattern}", markdown, re.S | re.M):
        out.append(_rewrite(markdown[last:m.start()], page.file.src_uri, extra))
        out.append(m.group(0))
        last = m.end()
    out.append(_rewrite(markdown[last:], page.file.src_uri, extra))
    return "".join(out)
