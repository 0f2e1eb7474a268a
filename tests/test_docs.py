"""The documentation: the site builds without a warning and has no broken link; the README
is a short front door whose links all lead somewhere.

The site is built the way `make docs` builds it (`mkdocs build --strict`, mkdocs.yml at the
repository root, the CLI reference page generated from the argument parser by
docs/hooks/cli_reference.py), but into a temporary directory. Then a link checker of our
own walks the built HTML: every local href and src must name a file of the site, and every
#fragment an id in the page it points to.
"""

from __future__ import annotations

import importlib.util
import os
import posixpath
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_LINES = 250

needs_mkdocs = pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None,
    reason="mkdocs-material (the dev extra) is not installed: the documentation site cannot be built",
)


class _Page(HTMLParser):
    """The ids a page defines and the local links it makes (tag, attribute, value)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[tuple[str, str, str]] = []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if value is None:
                continue
            if name in ("id", "name") and (name == "id" or tag == "a"):
                self.ids.add(value)
            if name in ("href", "src"):
                self.links.append((tag, name, value))


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8", errors="replace"))
    return page


def _is_external(url: str) -> bool:
    parts = urlsplit(url)
    return bool(parts.scheme) or url.startswith("//")  # http(s), mailto, data, javascript, ...


def broken_links(site: Path) -> list[str]:
    """Every local link of the built site that leads nowhere, as 'page: link (why)'."""
    pages = {p: _parse(p) for p in site.rglob("*.html")}
    problems = []
    for page, parsed in sorted(pages.items()):
        rel_page = page.relative_to(site).as_posix()
        for tag, attr, url in parsed.links:
            if _is_external(url) or not url.strip():
                continue
            parts = urlsplit(url)
            path, fragment = unquote(parts.path), unquote(parts.fragment)
            if path:
                # a path from the root (only the 404 page has them: it is served at any depth)
                base = "" if path.startswith("/") else posixpath.dirname(rel_page)
                target_rel = posixpath.normpath(posixpath.join(base, path.lstrip("/")))
                if target_rel.startswith("../") or target_rel == "..":
                    problems.append(f"{rel_page}: {url} (leaves the site)")
                    continue
                target = site / target_rel
                if target.is_dir():
                    target = target / "index.html"
                if not target.is_file():
                    problems.append(f"{rel_page}: {url} (no such file)")
                    continue
            else:
                target = page
            if fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if fragment not in ids:
                    problems.append(f"{rel_page}: {url} (no id {fragment!r} in {target.relative_to(site).as_posix()})")
    return problems


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
         "--site-dir", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed ({proc.returncode}):\n{output}"
    warnings = [line for line in output.splitlines() if re.match(r"\s*(\x1b\[[0-9;]*m)*WARNING\b", line)]
    assert not warnings, "mkdocs warned:\n" + "\n".join(warnings)
    return out


@needs_mkdocs
def test_the_site_builds_strict_with_every_page(site):
    for page in ("index.html", "getting-started.html", "safety.html", "reference/mission.html",
                 "reference/machine.html", "reference/cli.html", "reference/wire.html", "results/table41.html"):
        assert (site / page).is_file(), page
    assert (site / "results" / "swap-polygon-30" / "paths.png").is_file()  # the plots are in the site


@needs_mkdocs
def test_the_cli_reference_is_generated_from_the_parser(site):
    import argparse

    from agentd.cli import build_parser

    assert not (ROOT / "docs" / "reference" / "cli.md").exists()  # generated into the build only
    html = (site / "reference" / "cli.html").read_text()
    ids = _parse(site / "reference" / "cli.html").ids

    def walk(parser, path=()):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield path + (name,), sub
                    yield from walk(sub, path + (name,))

    commands = list(walk(build_parser()))
    assert len(commands) >= 10
    for path, sub in commands:
        assert "-".join(("agentd", *path)) in ids, path  # a section per command
        for action in sub._actions:  # with every option of its --help
            for flag in action.option_strings:
                assert flag in html, (path, flag)


@needs_mkdocs
def test_no_broken_links_in_the_site(site):
    problems = broken_links(site)
    assert not problems, f"{len(problems)} broken links:\n" + "\n".join(problems)


def test_the_link_checker_finds_what_is_broken(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "index.html").write_text(
        '<h1 id="top">x</h1><a href="a/page.html#here">ok</a><a href="#top">ok</a>'
        '<a href="https://example.org/x">external</a><a href="mailto:x@y">mail</a>'
        '<a href="missing.html">1</a><a href="a/page.html#nowhere">2</a><img src="a/gone.png"><a href="#none">3</a>'
    )
    (tmp_path / "a" / "page.html").write_text(
        '<p id="here"></p><a href="../index.html#top">ok</a><a href="/a/page.html#here">ok</a><a href="../../x.html">4</a>'
    )
    problems = broken_links(tmp_path)
    assert len(problems) == 5, problems
    assert any("missing.html" in p for p in problems) and any("'nowhere'" in p for p in problems)
    assert any("gone.png" in p for p in problems) and any("'none'" in p for p in problems)
    assert any("leaves the site" in p for p in problems)


def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES}): move the detail into docs/"


def test_readme_links_lead_to_files():
    text = README.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold commands, not links
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        if _is_external(link) or link.startswith("#"):
            continue
        path = unquote(link.split("#", 1)[0])
        assert (ROOT / path).exists(), f"README.md links to {link}: no {path}"


def test_readme_keeps_the_quick_start_that_ci_runs():
    text = README.read_text()
    assert "make test" in text and "make demo" in text
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_a_key_table_marker_naming_no_table_fails_the_build_with_its_name():
    from agentd.config.reference import expand_markers

    assert "| `T` |" in expand_markers("mission", "<!-- keys: controller -->\n")
    with pytest.raises(ValueError, match="controlr"):
        expand_markers("mission", "<!-- keys: controlr -->\n")
