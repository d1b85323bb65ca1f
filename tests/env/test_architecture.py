"""Architecture: data flows one way (style.md), checked on the source code's AST.

Rules:

1. Layers import one way: ``formation_env`` <- ``sldmpc_agents`` <- ``baselines`` (the top layer, which holds the
   ``sldmpc`` command line). A package imports nothing from a layer above it (``import`` / ``from`` statements
   and ``importlib.import_module("...")`` / ``__import__("...")`` calls with a literal name), checked for every
   (lower, higher) pair. Controllers reach the command line only through the registry's entry points
   (``[project.entry-points."safe_formation.controllers"]``), each in the package that owns the controller.
2. ``sldmpc_agents`` and ``baselines`` use ``formation_env`` only through its public API:

   * ``from formation_env import X``: every X is in ``formation_env.__all__`` (or is a public module);
   * ``from formation_env.M import X`` / ``import formation_env.M``: M is a public module (``evaluation``,
     ``metrics``, ``plotting``, ``formation``), or, for ``from``, every X is a name of ``formation_env.__all__``
     that is the very object the package exports (a public name imported from the module defining it);
   * ``formation_env.X`` (attribute of the imported package or an alias of it): X is in ``__all__`` or a public
     module; never a name starting with ``_``.
3. No private access to the env or model from a controller: an attribute ``._x`` (one leading underscore,
   not a dunder) is forbidden when it is taken on an expression that names an env or a model, i.e. a name or
   attribute whose identifier, leading underscores stripped, is ``env``/``model``/``unwrapped`` or ends in
   ``_env``/``_model`` (``env._q``, ``self.env._k``, ``self._model._lqr_cache``, ``par_env.unwrapped._rng``).

The checker itself is tested on small snippets, so the test keeps its meaning while the packages grow.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import formation_env

ROOT = Path(formation_env.__file__).resolve().parent.parent
CONTROLLER_PACKAGES = ("sldmpc_agents", "baselines")
LAYERS = ("formation_env", "sldmpc_agents", "baselines")          # lowest first
# ``kernels``: pure compiled functions of arrays (no env state) and the one kernel decorator, which the
# controllers' kernels share so that every cache is stamped the same way
PUBLIC_MODULES = {"evaluation", "families", "metrics", "plotting", "formation", "registry", "runner", "report",
                  "randomization", "kernels"}
PUBLIC_NAMES = set(formation_env.__all__)


def _py_files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _literal_import_calls(tree: ast.AST):
    """Module names given as literals to importlib.import_module(...) or __import__(...)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else fn.id if isinstance(fn, ast.Name) else ""
            if name in ("import_module", "__import__"):
                yield node, node.args[0].value


def imported_modules(tree: ast.AST):
    """(line, absolute module name) for every import in a module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
    for node, name in _literal_import_calls(tree):
        yield node.lineno, name


def upward_imports(source: str, package: str) -> list[str]:
    """Rule 1 for one module of ``package``: imports of any layer above it."""
    above = LAYERS[LAYERS.index(package) + 1:]
    return [f"line {line}: imports {mod}" for line, mod in imported_modules(ast.parse(source))
            if mod.split(".")[0] in above]


def env_package_violations(source: str) -> list[str]:
    """Rule 1 for one formation_env module."""
    return upward_imports(source, "formation_env")


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _names_env_or_model(node: ast.AST) -> bool:
    ident = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
    if ident is None:
        return False
    core = ident.lstrip("_")
    return core in ("env", "model", "unwrapped") or core.endswith("_env") or core.endswith("_model")


def controller_violations(source: str) -> list[str]:
    """Rules 2 and 3 for one sldmpc_agents / baselines module."""
    tree = ast.parse(source)
    out = []
    aliases = set()                                          # local names bound to the formation_env package
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] != "formation_env":
                    continue
                if len(parts) == 1:
                    aliases.add(alias.asname or "formation_env")
                elif parts[1] not in PUBLIC_MODULES or len(parts) > 2:
                    out.append(f"line {node.lineno}: import {alias.name} (not a public module)")
                elif alias.asname is None:
                    aliases.add("formation_env")
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.split(".")[0] == "formation_env":
            parts = node.module.split(".")
            names = [a.name for a in node.names]
            if len(parts) == 1:
                bad = [n for n in names if n not in PUBLIC_NAMES and n not in PUBLIC_MODULES]
                if bad:
                    out.append(f"line {node.lineno}: from formation_env import {', '.join(bad)} (not in __all__)")
            elif len(parts) == 2 and parts[1] in PUBLIC_MODULES:
                bad = [n for n in names if _is_private(n) or n == "*"]
                if bad:
                    out.append(f"line {node.lineno}: from {node.module} import {', '.join(bad)} (private)")
            else:
                bad = [n for n in names if n not in PUBLIC_NAMES or _is_private(n)]
                if not bad and len(parts) == 2:
                    # a public name imported from its defining module must be the exported object itself
                    import importlib
                    try:
                        mod = importlib.import_module(node.module)
                        bad = [n for n in names if getattr(mod, n, None) is not getattr(formation_env, n)]
                    except ImportError:
                        bad = names
                if bad or len(parts) > 2:
                    out.append(f"line {node.lineno}: from {node.module} import {', '.join(names)} "
                               "(not a public module; import these names from formation_env)")
    for node, name in _literal_import_calls(tree):
        parts = name.split(".")
        if parts[0] == "formation_env" and len(parts) > 1 and parts[1] not in PUBLIC_MODULES:
            out.append(f"line {node.lineno}: import_module({name!r}) (not a public module)")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        if isinstance(node.value, ast.Name) and node.value.id in aliases:
            if node.attr not in PUBLIC_NAMES and node.attr not in PUBLIC_MODULES:
                out.append(f"line {node.lineno}: formation_env.{node.attr} (not in __all__)")
        elif _is_private(node.attr) and _names_env_or_model(node.value):
            out.append(f"line {node.lineno}: private access {ast.unparse(node)}")
    return out


# ---------------------------------------------------------------------------------------------- the real code

def test_formation_env_is_self_contained():
    files = _py_files("formation_env")
    assert len(files) >= 8
    problems = {str(p.relative_to(ROOT)): v for p in files if (v := env_package_violations(p.read_text()))}
    assert not problems, problems


@pytest.mark.parametrize("lower, higher", [(lo, hi) for i, lo in enumerate(LAYERS) for hi in LAYERS[i + 1:]])
def test_layers_import_one_way(lower, higher):
    files = _py_files(lower)
    assert files
    problems = {str(p.relative_to(ROOT)): v for p in files
                if (v := [x for x in upward_imports(p.read_text(), lower) if f"imports {higher}" in x])}
    assert not problems, f"{lower} must not import {higher}: {problems}"


def _declared_entry_points() -> dict[str, str]:
    try:
        import tomllib
    except ModuleNotFoundError:          # Python 3.10
        import tomli as tomllib
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return data["project"]["entry-points"]["safe_formation.controllers"]


def test_controllers_register_through_entry_points_of_their_own_package():
    from formation_env import registry

    declared = _declared_entry_points()
    owners = {"sldmpc_agents": {"sldmpc", "sldmpc-deployed"},
              "baselines": {"lqr", "dmpc", "dmpc-p3", "cbf", "ppo", "shaped-ac"}}
    for package, names in owners.items():
        for name in names:
            assert declared[name].split(".")[0] == package, (name, declared[name])
    # the installed metadata is the declared one (a stale editable install misses new controllers)
    installed = {ep.name: ep.value for ep in registry._entry_points()}
    assert installed == declared, "reinstall the project (`make setup`)"
    specs = registry.controllers()
    assert set(declared) <= set(specs)
    for name in declared:
        assert specs[name].name == name


@pytest.mark.parametrize("package", CONTROLLER_PACKAGES)
def test_controllers_use_only_the_public_api(package):
    files = _py_files(package)
    assert files, f"{package} has no modules"
    problems = {str(p.relative_to(ROOT)): v for p in files if (v := controller_violations(p.read_text()))}
    assert not problems, problems


def test_public_modules_and_names_exist():
    import importlib
    for mod in PUBLIC_MODULES:
        importlib.import_module(f"formation_env.{mod}")
    for name in PUBLIC_NAMES:
        assert hasattr(formation_env, name), name


# ---------------------------------------------------------------------------------------------- the checker

@pytest.mark.parametrize("src", [
    "import sldmpc_agents",
    "from baselines.nominal import LQRController",
    "import baselines.ppo as p",
    "def f():\n    from sldmpc_agents import barrier\n",
    "import importlib\nimportlib.import_module('baselines.dmpc')",
])
def test_checker_flags_env_importing_controllers(src):
    assert env_package_violations(src)


@pytest.mark.parametrize("src", ["import baselines", "from baselines.compare import run_comparison",
                                 "import importlib\nimportlib.import_module('baselines.cli')"])
def test_checker_flags_agents_importing_baselines(src):
    assert upward_imports(src, "sldmpc_agents")


def test_checker_lets_the_top_layer_import_everything():
    assert not upward_imports("import sldmpc_agents\nimport formation_env\nfrom baselines import cli", "baselines")
    assert not upward_imports("from formation_env.registry import ControllerSpec", "sldmpc_agents")


def test_checker_accepts_env_internal_imports():
    assert not env_package_violations("from .model import FormationModel\nimport numpy as np\nimport pettingzoo")


@pytest.mark.parametrize("src", [
    "from formation_env.env import _Hidden",
    "from formation_env.scenario import to_dict",                  # not in __all__
    "from formation_env.kinematics import INTEGRATORS",
    "import formation_env.env",
    "import formation_env.scenario as sc",
    "from formation_env import _register",
    "from formation_env import FormationModel, column_graph",
    "import formation_env\nx = formation_env.scenario.to_dict",
    "import formation_env as fe\nfe._register()",
    "from formation_env.evaluation import _private",
    "x = env._q",
    "def f(self):\n    return self.env._k",
    "def f(self):\n    return self._model._lqr_cache",
    "x = env.unwrapped._rng",
    "x = self.par_env.unwrapped._rng",
    "x = probe_env._trail",
    "import importlib\nimportlib.import_module('formation_env.env')",
])
def test_checker_flags_private_use(src):
    assert controller_violations(src), src


@pytest.mark.parametrize("src", [
    "import formation_env\nenv = formation_env.parallel_env('paper_sim')\nm = env.model.lqr()",
    "from formation_env import FormationModel, ScenarioError, wrap_angle",
    "from formation_env.evaluation import rollout, Controller",
    "from formation_env.metrics import episode_metrics",
    "from formation_env.formation import rotation",
    "import formation_env.plotting",
    "from formation_env.video import save_video",                  # public name from its defining module
    "from formation_env.env import FormationEnv",
    "x = env.model.graph.eta\ny = env.__class__\nz = self._cache\nw = self.learner._state",
    "from .barrier import Barrier\nfrom . import network",
])
def test_checker_accepts_public_use(src):
    assert not controller_violations(src), src
