"""A griffe extension for the documentation build: Sphinx roles in docstrings become cross-references.

The docstrings are Google style but name other objects with Sphinx roles (``:class:`FormationEnv```,
``:func:`~formation_env.runner.run_episode```), which Markdown would show verbatim. Each role becomes an
mkdocstrings cross-reference, ``[`run_episode`][formation_env.runner.run_episode]``, when its target is an
importable public object of this project (tried relative to the documented object first, as Sphinx does);
anything else (another project's object, a name that is not an object) becomes inline code. A cross-reference
whose page is missing is an autorefs warning, so the strict build checks these names too.
"""

from __future__ import annotations

import importlib
import inspect
import re
from functools import lru_cache

import griffe

ROLE = re.compile(r":(?:py:)?(class|func|mod|meth|attr|data|exc|obj|const):`(~?)([^`<>]+?)`")
PACKAGES = ("formation_env", "sldmpc_agents", "baselines")


@lru_cache(maxsize=None)
def _resolve(path: str) -> str | None:
    """The canonical path of the public object of this project that ``path`` names, or None.

    Canonical: where the object is defined (``formation_env.env.FormationEnv`` for ``formation_env.FormationEnv``),
    since that is the page that documents it; a module's own attribute that is another module does not count.
    """
    parts = path.split(".")
    if parts[0] not in PACKAGES or any(p.startswith("_") for p in parts):
        return None
    for cut in range(len(parts), 0, -1):          # the longest importable module prefix, then attributes
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        owner, rest = obj.__name__, []
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                return None
            obj = getattr(obj, attr)
            if inspect.ismodule(obj):             # ``module.other_module``: an import, not a member
                return None
            rest.append(attr)
        obj = getattr(obj, "fget", None) or getattr(obj, "func", None) or obj    # a property: its getter
        qualname = getattr(obj, "__qualname__", None)
        module = getattr(obj, "__module__", None)
        if rest and module and qualname and not inspect.ismodule(obj) and "<" not in qualname:
            canonical = f"{module}.{qualname}"
            if canonical.split(".")[0] in PACKAGES and not any(p.startswith("_") for p in canonical.split(".")):
                return canonical
            return None
        return ".".join([owner, *rest])
    return None


def _candidates(obj: griffe.Object, name: str) -> list[str]:
    name = name.lstrip(".")
    if name.split(".")[0] in PACKAGES:
        return [name]
    scopes = []
    scope = obj
    while scope is not None:                      # the object itself, its class, its module, the packages above
        scopes.append(scope.path)
        scope = scope.parent
    return [f"{s}.{name}" for s in scopes]


def _rewrite(obj: griffe.Object, text: str) -> str:
    def repl(match: re.Match) -> str:
        short, target = match.group(2), match.group(3).strip()
        label = target.rsplit(".", 1)[-1] if short else target.lstrip(".")
        for path in _candidates(obj, target):
            canonical = _resolve(path)
            if canonical:
                return f"[`{label}`][{canonical}]"
        return f"`{label}`"
    return ROLE.sub(repl, text)


class SphinxRoles(griffe.Extension):
    """Rewrites the Sphinx roles of every loaded docstring (see the module docstring)."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:  # noqa: D102 - griffe's hook
        if obj.docstring is not None and not obj.is_alias:
            obj.docstring.value = _rewrite(obj, obj.docstring.value)
