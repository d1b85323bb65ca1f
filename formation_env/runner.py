"""The one episode runner: scenario -> env -> controller (from the registry) -> rollout -> metrics -> files.

``sldmpc run`` is one call of :func:`run_episode`; ``sldmpc compare`` and ``sldmpc reproduce`` are loops
over it that add only their own tables. The steps, in order:

1. the env: the scenario (a built-in name, a ``.toml`` path or a :class:`formation_env.Scenario`) with
   ``overrides`` and, for ``random_start``, the seeded random start :func:`start_overrides`;
2. the controller: :func:`formation_env.registry.build` (name + options);
3. :func:`formation_env.evaluation.rollout` with the reset seed;
4. :func:`formation_env.metrics.episode_metrics`, plus the divergence summary for learners and a ``run``
   record of how the episode was started;
5. with ``out``: :class:`formation_env.report.RunStatus` around the whole episode and the files of
   :func:`formation_env.report.write_episode_files`.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from . import registry, report
from .evaluation import Trajectory, rollout
from .metrics import divergence, episode_metrics, jsonable

__all__ = ["Episode", "make_env", "run_episode", "start_overrides"]

_SEED = object()     # "label the run by its reset seed"


def start_overrides(random_start: bool) -> dict:
    """Scenario overrides of a seeded random start (spec §2.1, drawn by ``env.reset(seed)``), or none."""
    return {"initial": {"kind": "random", "poses": []}} if random_start else {}


def make_env(scenario, *, random_start: bool = False, overrides: Mapping[str, Any] | None = None,
             render_mode: str | None = None):
    """The episode's env: ``scenario`` with ``overrides``, and the random start if asked."""
    import formation_env

    over = dict(overrides or {})
    for k, v in start_overrides(random_start).items():
        over.setdefault(k, v)
    return formation_env.parallel_env(scenario, render_mode=render_mode, **over)


@dataclass
class Episode:
    """What :func:`run_episode` produced.

    Attributes:
        metrics: the JSON-ready metrics (also ``metrics.json`` when written).
        trajectory: the recorded trajectory (frames dropped after the GIF is written).
        controller: the controller after the episode (learned weights, statistics).
        label: the mode label of the reports (e.g. ``"online"``, ``"sqp-p1"``).
        files: file name -> written path.
    """

    metrics: dict
    trajectory: Trajectory
    controller: Any
    label: str | None
    files: dict[str, Path] = field(default_factory=dict)


def run_episode(scenario, controller: str, options: Mapping[str, Any] | None = None, *, seed: int = 0,
                random_start: bool = False, overrides: Mapping[str, Any] | None = None, steps: int | None = None,
                label: Any = _SEED, out: str | os.PathLike | None = None,
                files: Sequence[str] = ("metrics", "trajectory"), progress: bool | str = False,
                run_info: Mapping[str, Any] | None = None, policy_option: str = "--policy FILE") -> Episode:
    """Run one episode of a registered controller and score it (see the module docstring).

    Args:
        scenario: built-in name, ``.toml`` path or :class:`formation_env.Scenario`.
        controller: a registered name (:func:`formation_env.registry.controllers`).
        options: controller options (``mode``, ``policy``, ``seed``, the spec's own).
        seed: the reset seed of env and controller (it draws the random start).
        random_start: a seeded random start instead of the scenario's own.
        overrides: further scenario overrides (e.g. ``obstacles``, ``imperfections``).
        steps: stop after this many steps (default: the whole episode).
        label: what ``metrics["seed"]`` shows (default: ``seed``; e.g. None or ``"fixed"`` for the fixed start).
        out: the run folder (created); None writes nothing.
        files: what to write into ``out`` (see :func:`formation_env.report.write_episode_files`); with
            ``"gif"`` or ``"mp4"`` the episode is rendered.
        progress: a tqdm bar over steps (a string is its description).
        run_info: extra entries of ``metrics["run"]``.
        policy_option: how the caller spells the policy file (for the error message).

    Raises:
        ControllerError: the controller cannot be built as asked. OutputError: ``out`` is unusable.
    """
    if out is not None:
        out = report.prepare_out_dir(out)
    gif = out is not None and ("gif" in files or "mp4" in files)
    env = make_env(scenario, random_start=random_start, overrides=overrides,
                   render_mode="rgb_array" if gif else None)
    written: dict[str, Path] = {}
    with contextlib.ExitStack() as stack:
        if out is not None:
            status = stack.enter_context(report.RunStatus(out, controller=controller))
            written["status.json"] = status.path
        stack.callback(env.close)
        model = env.model
        n = model.num_steps if steps is None else min(steps, model.num_steps)
        every = report.gif_every(n) if gif else 0
        built = registry.build(controller, env, options, policy_option=policy_option)
        ctrl = built.controller
        traj = rollout(env, ctrl, seed=seed, max_steps=n, render_every=every, progress=progress)
        met = episode_metrics(traj, model, scenario=model.scenario_name, controller=controller, mode=built.label,
                              seed=seed if label is _SEED else label)
        if built.spec.learner:
            met["divergence"] = divergence(met["controller_stats"])
        policy = built.options.get("policy")
        met["run"] = {"random_start": random_start, "reset_seed": seed,
                      "policy": None if policy is None else str(policy),
                      "controller_name": getattr(ctrl, "name", controller), **dict(run_info or {})}
        met = jsonable(met)
        if out is not None:
            title = f"{model.scenario_name}: {controller}" + (f" ({built.label})" if built.label else "")
            written.update(report.write_episode_files(out, traj, model, met, files=files, title=title,
                                                      render_every=max(every, 1)))
        traj.frames = []
    return Episode(met, traj, ctrl, built.label, written)
