"""The documentation site: it builds with no warning, its links resolve, and its generated references are whole.

One strict build (``mkdocs build --strict``, as ``make docs`` runs it) into a temporary folder is shared by
the tests of this module; the build takes about 20 s (mkdocstrings imports the three packages).
"""

from __future__ import annotations

import html
import importlib
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("formation_env", "sldmpc_agents", "baselines")
HELP_COLUMNS = 100          # the width docs/_gen/gen_pages.py formats the CLI help at


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "DISABLE_MKDOCS_2_WARNING": "true"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    log = done.stdout + done.stderr
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{log[-5000:]}"
    warnings = [line for line in log.splitlines() if line.startswith("WARNING")]
    assert not warnings, "\n".join(warnings)
    return out


def _public_modules() -> list[str]:
    names = []
    for top in PACKAGES:
        names.append(top)
        package = importlib.import_module(top)
        names += [m.name for m in pkgutil.walk_packages(package.__path__, prefix=top + ".")
                  if not any(part.startswith("_") for part in m.name.split("."))]
    return names


def test_every_public_module_has_an_api_page(site):
    modules = _public_modules()
    assert len(modules) > 40                      # the walk found the packages' modules, not nothing
    missing = []
    for name in modules:
        page = site / "reference" / "api" / Path(*name.split(".")) / "index.html"
        if not page.is_file() or f'id="{name}"' not in page.read_text(encoding="utf-8"):
            missing.append(name)
    assert not missing, f"modules without an API reference page: {missing}"


def test_api_pages_render_docstrings(site):
    page = (site / "reference/api/formation_env/env/index.html").read_text(encoding="utf-8")
    assert 'id="formation_env.env.FormationEnv"' in page
    assert "Version History" in page              # a section of the class docstring made it to the page
    assert ":class:`" not in page                 # Sphinx roles became links or code


def _code_blocks(page: str) -> list[str]:
    blocks = re.findall(r"<code[^>]*>(.*?)</code>", page, flags=re.S)
    return [html.unescape(re.sub(r"<[^>]+>", "", b)) for b in blocks]


def _normalise(text: str) -> str:
    return "\n".join(line.rstrip() for line in text.strip().splitlines())


def test_cli_reference_is_the_parsers_help(site, capsys, monkeypatch):
    from baselines.cli import build_parser, main

    monkeypatch.setenv("COLUMNS", str(HELP_COLUMNS))
    blocks = {_normalise(b) for b in _code_blocks((site / "reference/cli/index.html").read_text(encoding="utf-8"))}
    commands = [[]] + [[name] for name in build_parser()._subparsers._group_actions[0].choices]
    assert len(commands) >= 7
    for command in commands:
        assert main([*command, "--help"]) == 0
        text = _normalise(capsys.readouterr().out)
        assert text.startswith("usage: sldmpc")
        assert text in blocks, f"`sldmpc {' '.join(command)} --help` differs from the CLI reference page"


def _resolve_site_link(page: Path, link: str, site: Path) -> tuple[Path, str]:
    parts = urlsplit(link)
    base = site if parts.path.startswith("/") else page.parent
    target = (base / unquote(parts.path).lstrip("/")).resolve() if parts.path else page
    if target.is_dir():
        target = target / "index.html"
    return target, parts.fragment


def test_every_internal_link_of_the_site_resolves(site):
    broken, ids = [], {}
    pages = sorted(p for p in site.rglob("*.html") if p.name != "404.html")   # 404.html: absolute links
    assert len(pages) > 60
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for link in re.findall(r'(?:href|src)="([^"]+)"', text):
            if urlsplit(link).scheme or link.startswith(("mailto:", "//", "javascript:")):
                continue
            target, fragment = _resolve_site_link(page, html.unescape(link), site)
            if not target.exists():
                broken.append(f"{page.relative_to(site)} -> {link}")
            elif fragment and target.suffix == ".html":
                if target not in ids:
                    ids[target] = set(re.findall(r'id="([^"]+)"', target.read_text(encoding="utf-8")))
                if unquote(fragment) not in ids[target]:
                    broken.append(f"{page.relative_to(site)} -> {link} (no such anchor)")
    assert not broken, "\n".join(broken[:50])


def test_every_relative_link_of_the_readme_resolves():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    broken = [link for link in links
              if not urlsplit(link).scheme and not link.startswith("#")
              and not (ROOT / unquote(urlsplit(link).path)).exists()]
    assert not broken, f"README links to missing files: {broken}"


def test_readme_is_the_front_door():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200
    first_block = "\n".join(lines[:8])
    assert "make demo" in first_block and "make test" in first_block


def test_every_figure_names_the_command_that_made_it():
    uncaptioned = []
    for page in sorted((ROOT / "docs").glob("*.md")):
        lines = [line.strip() for line in page.read_text(encoding="utf-8").splitlines() if line.strip()]
        for i, line in enumerate(lines):
            if line.startswith("!["):
                after = next((x for x in lines[i + 1:] if not x.startswith("![")), "")
                if not (after.startswith("*Made by") and "`" in after):
                    uncaptioned.append(f"{page.name}: {line}")
    assert not uncaptioned, "figures without a '*Made by `command`*' line: " + "; ".join(uncaptioned)
