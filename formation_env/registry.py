"""The one controller registry: a name -> a factory ``(env, options) -> controller``, used by every command.

Controllers register themselves. A package declares, in its ``pyproject.toml``, one entry point per
controller in the group :data:`ENTRY_POINT_GROUP`, pointing at a :class:`ControllerSpec` (the way Gymnasium
environments and pytest plugins are found)::

    [project.entry-points."safe_formation.controllers"]
    my-ctrl = "my_package.plugin:MY_CTRL"      # a ControllerSpec(name="my-ctrl", factory=...)

After ``pip install`` the controller is available to ``sldmpc run --controller my-ctrl``, ``sldmpc compare
--controllers ...,my-ctrl`` and :func:`formation_env.runner.run_episode`, without editing this project.
In-process, :func:`register_controller` does the same (tests, notebooks; not seen by worker processes).

Loading an entry point imports the plug-in module only when the registry is first asked, so this package
never imports ``sldmpc_agents`` or ``baselines`` itself; a plug-in module should import its heavy
dependencies (torch, CasADi) inside the factory.

Options are a plain mapping. Three keys mean the same for every controller: ``mode`` (one of
:attr:`ControllerSpec.modes`), ``policy`` (a trained-policy file) and ``seed`` (the controller's own
randomness; absent: the controller's default). Any other key must be declared in
:attr:`ControllerSpec.options`.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

__all__ = ["ENTRY_POINT_GROUP", "BuiltController", "ControllerError", "ControllerSpec", "build", "controllers",
           "get", "register_controller", "unregister_controller"]

ENTRY_POINT_GROUP = "safe_formation.controllers"
"""The ``importlib.metadata`` entry-point group controllers are discovered in."""

COMMON_OPTIONS = ("mode", "policy", "seed")


class ControllerError(ValueError):
    """A controller cannot be built as asked (unknown name, bad mode, missing or unusable policy file)."""


@dataclass(frozen=True)
class ControllerSpec:
    """How to build one controller, and how the command line describes it.

    Attributes:
        name: registry name (letters, digits, ``-``, ``_``), e.g. ``"dmpc-p3"``.
        factory: ``factory(env, options) -> controller`` meeting
            :class:`formation_env.evaluation.Controller`; ``options`` holds the resolved ``mode`` (None if
            the controller has no modes), ``policy`` (an existing file or None), ``seed`` if given, and the
            declared extra options. Raise :class:`ControllerError` for an unusable combination.
        help: one line for ``--help``.
        modes: accepted ``mode`` values, first = default; empty if it has none.
        policy: whether a policy file is ``"none"`` (refused), ``"optional"`` or ``"required"``.
        policy_hint: what the policy file is, for messages (e.g. ``"MODEL.zip from `sldmpc train-ppo`"``).
        policy_mode: the default mode when a policy is given (e.g. ``"offline"``), else ``modes[0]``.
        options: extra option keys the factory reads -> one line of help each.
        learner: its weights can diverge; the runner adds the spec §5.3 divergence summary to its metrics.
        label: ``label(controller, options) -> str | None``, the mode column of reports (default: the mode).
        trainer: ``trainer(scenario, out, **settings) -> Path`` if the controller can be trained from the
            command line (``sldmpc train`` / ``train-ppo``): trains and writes the policy file ``out``.
    """

    name: str
    factory: Callable[[Any, Mapping[str, Any]], Any]
    help: str = ""
    modes: tuple[str, ...] = ()
    policy: Literal["none", "optional", "required"] = "none"
    policy_hint: str = "FILE"
    policy_mode: str | None = None
    options: Mapping[str, str] = field(default_factory=dict)
    learner: bool = False
    label: Callable[[Any, Mapping[str, Any]], str | None] | None = None
    trainer: Callable[..., Path] | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"controller name must be alphanumeric (with - or _), got {self.name!r}")
        if not callable(self.factory):
            raise ValueError(f"controller {self.name!r}: factory must be callable, got {self.factory!r}")
        if self.policy not in ("none", "optional", "required"):
            raise ValueError(f"controller {self.name!r}: policy must be 'none', 'optional' or 'required', "
                             f"got {self.policy!r}")
        if self.policy_mode is not None and self.policy_mode not in self.modes:
            raise ValueError(f"controller {self.name!r}: policy_mode {self.policy_mode!r} is not in {self.modes}")
        clash = set(self.options) & set(COMMON_OPTIONS)
        if clash:
            raise ValueError(f"controller {self.name!r}: options {sorted(clash)} are common options")

    def resolve_mode(self, mode: str | None, has_policy: bool) -> str | None:
        """The mode to run (the default when ``mode`` is None), or :class:`ControllerError`."""
        if not self.modes:
            return None
        if mode is None:
            return self.policy_mode if has_policy and self.policy_mode else self.modes[0]
        if mode not in self.modes:
            raise ControllerError(f"controller {self.name!r} has modes {', '.join(self.modes)}, got {mode!r}")
        return mode


@dataclass(frozen=True)
class BuiltController:
    """What :func:`build` returns: the controller, its spec and the label of its mode for reports."""

    controller: Any
    spec: ControllerSpec
    label: str | None
    options: Mapping[str, Any]


_REGISTERED: dict[str, ControllerSpec] = {}     # register_controller(), in call order
_DISCOVERED: dict[str, ControllerSpec] | None = None


def _entry_points():
    return importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)


def _discover() -> dict[str, ControllerSpec]:
    global _DISCOVERED
    if _DISCOVERED is None:
        found: dict[str, ControllerSpec] = {}
        for ep in _entry_points():
            spec = ep.load()
            if callable(spec) and not isinstance(spec, ControllerSpec):
                spec = spec()                       # a zero-argument function returning the spec
            if not isinstance(spec, ControllerSpec):
                raise TypeError(f"entry point {ep.name} = {ep.value!r} in group {ENTRY_POINT_GROUP!r} is not a "
                                f"ControllerSpec")
            if spec.name != ep.name:
                raise ValueError(f"entry point {ep.name!r} gives a controller named {spec.name!r}")
            found[spec.name] = spec
        _DISCOVERED = found
    return _DISCOVERED


def controllers() -> dict[str, ControllerSpec]:
    """Every registered controller, name -> spec (entry points first, then :func:`register_controller`)."""
    return {**_discover(), **_REGISTERED}


def register_controller(spec: ControllerSpec) -> ControllerSpec:
    """Make ``spec`` available to every command in this process (replaces a controller of the same name)."""
    if not isinstance(spec, ControllerSpec):
        raise TypeError(f"register_controller takes a ControllerSpec, got {type(spec).__name__}")
    _REGISTERED[spec.name] = spec
    return spec


def unregister_controller(name: str) -> None:
    """Undo :func:`register_controller` (entry-point controllers stay)."""
    _REGISTERED.pop(name, None)


def get(name: str) -> ControllerSpec:
    """The spec of ``name``, or :class:`ControllerError` listing the available names."""
    known = controllers()
    if name in known:
        return known[name]
    if not known:
        raise ControllerError(f"unknown controller {name!r}: no controllers are registered (group "
                              f"{ENTRY_POINT_GROUP!r}); reinstall the project (`make setup`)")
    raise ControllerError(f"unknown controller {name!r}; available: {', '.join(sorted(known))}")


def build(name: str, env, options: Mapping[str, Any] | None = None, *,
          policy_option: str = "--policy FILE") -> BuiltController:
    """A fresh controller ``name`` for ``env``.

    Args:
        name: a registered name.
        env: the env it will run on (controllers read only its public API).
        options: ``mode``, ``policy``, ``seed`` and the spec's declared options; None values count as absent.
        policy_option: how the caller spells the policy file, for the "needs a policy" message.

    Raises:
        ControllerError: unknown name or option, bad mode, missing, refused or non-existent policy file.
    """
    spec = get(name)
    opts = {k: v for k, v in dict(options or {}).items() if v is not None}
    unknown = sorted(set(opts) - set(COMMON_OPTIONS) - set(spec.options))
    if unknown:
        raise ControllerError(f"controller {name!r} has no option {unknown[0]!r}"
                              + (f"; its options: {', '.join(spec.options)}" if spec.options else ""))
    policy = opts.get("policy")
    if policy is None and spec.policy == "required":
        raise ControllerError(f"controller {name!r} needs a trained model file ({policy_option}: {spec.policy_hint})")
    if policy is not None:
        if spec.policy == "none":
            raise ControllerError(f"controller {name!r} takes no policy file")
        try:
            is_dir, is_file = Path(policy).is_dir(), Path(policy).is_file()
        except (OSError, ValueError):          # a name too long for the file system, a NUL byte
            is_dir = is_file = False
        if is_dir:
            raise ControllerError(f"policy file {str(policy)!r} is a directory, not a file")
        if not is_file:
            raise ControllerError(f"policy file {str(policy)!r} does not exist")
        opts["policy"] = Path(policy)
    opts["mode"] = spec.resolve_mode(opts.get("mode"), policy is not None)
    ctrl = spec.factory(env, opts)
    label = spec.label(ctrl, opts) if spec.label is not None else opts["mode"]
    return BuiltController(ctrl, spec, label, opts)
