"""Pages generated at build time by mkdocs-gen-files: the API reference and the CLI reference.

Nothing here is copied into ``docs/``: every page exists only in the build, so it cannot go stale.

* ``reference/api/...``: one page per public module of ``formation_env``, ``sldmpc_agents`` and ``baselines``,
  found by walking the packages (:func:`public_modules`), so a module added later appears without editing
  anything; ``reference/api/SUMMARY.md`` is its navigation (mkdocs-literate-nav).
* ``reference/cli.md``: ``format_help()`` of the ``sldmpc`` parser and of every subcommand
  (:func:`cli_help_sections`), at a fixed width of :data:`HELP_COLUMNS` columns.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
from contextlib import contextmanager
from functools import lru_cache

PACKAGES = ("formation_env", "sldmpc_agents", "baselines")
"""The packages whose public modules the API reference documents."""

HELP_COLUMNS = 100
"""argparse wraps help text to the terminal width (``COLUMNS``); fixed here so the page does not depend on it."""


def public_modules(packages: tuple[str, ...] = PACKAGES) -> list[str]:
    """Every public module of ``packages``, the packages themselves included, in walk order.

    A module is public when no part of its dotted name starts with ``_``.

    Args:
        packages: top-level package names (importable).

    Returns:
        Dotted module names, e.g. ``["formation_env", "formation_env.constraints", ...]``.
    """
    names = []
    for top in packages:
        package = importlib.import_module(top)
        names.append(top)
        for info in pkgutil.walk_packages(package.__path__, prefix=top + "."):
            if not any(part.startswith("_") for part in info.name.split(".")):
                names.append(info.name)
    return names


@contextmanager
def _columns(width: int):
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def cli_help_sections(width: int = HELP_COLUMNS) -> list[tuple[str, str]]:
    """``format_help()`` of ``sldmpc`` and of each subcommand, as the console script prints them.

    Args:
        width: the terminal width argparse wraps to.

    Returns:
        ``[("sldmpc", text), ("sldmpc run", text), ...]`` in the parser's order.
    """
    from baselines.cli import build_parser

    with _columns(width):
        parser = build_parser()
        sections = [(parser.prog, parser.format_help())]
        for action in parser._actions:                      # argparse keeps subparsers in a private action
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    sections.append((f"{parser.prog} {name}", sub.format_help()))
    return sections


def own_members(package: str) -> list[str]:
    """The public members a package's ``__init__`` defines itself, not those it re-exports from its modules.

    A package page documents these; a re-exported class is documented on its module's page (once), and the
    package docstring says what is re-exported.
    """
    import griffe

    top, _, rest = package.partition(".")
    # a top-level package alone (a submodule would hide a function of the same name, e.g. formation_env.env);
    # a subpackage through its loaded parent
    loaded = _griffe_package(top).get_member(rest) if rest else griffe.load(top, submodules=False)
    return [name for name, member in loaded.members.items()
            if not member.is_alias and not member.is_module and not name.startswith("_")]


@lru_cache(maxsize=None)
def _griffe_package(top: str):
    import griffe

    return griffe.load(top)          # static analysis of the whole package, submodules included


def _api_pages(gen) -> None:
    summary = []
    for name in public_modules():
        parts = name.split(".")
        is_package = hasattr(importlib.import_module(name), "__path__")
        path = "/".join(parts + ["index.md"]) if is_package else "/".join(parts) + ".md"
        with gen.open(f"reference/api/{path}", "w") as page:
            page.write(f"::: {name}\n")
            if is_package:
                members = own_members(name)
                page.write(f"    options:\n      members: {members if members else 'false'}\n")
        gen.set_edit_path(f"reference/api/{path}", "/".join(parts) + ("/__init__.py" if is_package else ".py"))
        summary.append("    " * (len(parts) - 1) + f"* [{parts[-1]}]({path})\n")
    with gen.open("reference/api/SUMMARY.md", "w") as nav:
        nav.writelines(summary)


def _cli_page(gen) -> None:
    with gen.open("reference/cli.md", "w") as page:
        page.write("# Command line: `sldmpc`\n\n"
                   "Generated at build time from the parser itself (`baselines.cli.build_parser()`, "
                   f"`format_help()` at {HELP_COLUMNS} columns) by `docs/_gen/gen_pages.py`: this is exactly "
                   "what `sldmpc --help` and `sldmpc COMMAND --help` print. The controller names and their "
                   "modes come from the registry (`safe_formation.controllers` entry points), so a controller "
                   "installed later shows up here.\n\n")
        for title, text in cli_help_sections():
            page.write(f"## `{title}`\n\n```text\n{text.rstrip()}\n```\n\n")


def main() -> None:
    """Write the generated pages (called by mkdocs-gen-files, which runs this file as a script)."""
    import mkdocs_gen_files

    _api_pages(mkdocs_gen_files)
    _cli_page(mkdocs_gen_files)


if __name__ in ("__main__", "<run_path>"):
    main()
