"""Running any controller on the env and recording what happened, the same way for every method.

Every controller in this project (SL-DMPC, the baselines, a user's own) meets :class:`Controller`:
it is built from the env's public API (observations and ``env.model``), ``reset(seed)`` starts an
episode and ``act(observations)`` returns one action per live agent. :func:`rollout` runs it, times
only the ``act`` calls (the controller's own computation), and records the true world in a
:class:`Trajectory` from which :mod:`formation_env.metrics` computes every reported number.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .report import check_interrupt

__all__ = ["Controller", "Trajectory", "observation_array", "rollout"]


def observation_array(observations: Any, model) -> np.ndarray:
    """The (M, D) observation array of ``model``'s agents from a per-agent dict or an (M, D) array.

    The one conversion every controller's ``act`` (dicts) and ``act_arrays`` (arrays) share.

    Raises:
        ValueError: a missing agent (named), a wrong shape, or a non-real dtype.
    """
    agents = model.agents
    if isinstance(observations, dict):
        try:
            obs = np.stack([observations[a] for a in agents])
        except KeyError as err:
            raise ValueError(f"no observation for agent {err.args[0]!r}") from None
    else:
        obs = np.asarray(observations)
    shape = (len(agents), model.observation.size)
    if obs.shape != shape:
        raise ValueError(f"observations must have shape {shape} = (M, observation size), got {obs.shape}")
    if obs.dtype.kind not in "fiu":
        raise ValueError(f"observations must be real numbers, got dtype {obs.dtype}")
    return obs


@runtime_checkable
class Controller(Protocol):
    """The protocol every controller meets.

    ``act`` is called once per env step, in order, after ``reset``; a controller that needs the step
    index counts its own calls since ``reset``.
    """

    name: str

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (clear per-episode state; learned weights may persist)."""

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Map per-agent observations to per-agent actions (a, omega)."""


# Optional batched form (SL-DMPC, LQR, CBF have it): ``act_arrays(obs (M, D)) -> (M, 2)``, row i for agent
# ``robot_{i+1}``, the same numbers as ``act``. :func:`rollout` uses it, with the env's ``step_arrays``, when
# both sides have it: at thousands of robots the per-agent dicts are the bottleneck.


@dataclass
class Trajectory:
    """What one episode did, from the true world state (not the controller's noisy view).

    Attributes:
        dt: interval [s].
        poses: (K + 1, M, 4) true poses.
        reference: (K + 1, 4) leader states.
        actions: (K, M, 2) saturated actions applied.
        errors: (K + 1, M, 4) true formation errors e_i.
        rewards: (K, M) rewards returned by the env.
        costs: (K + 1, M) safety costs from ``infos[agent]["cost"]``.
        compute_s: (K,) wall time of each ``act`` call [s].
        controller_stats: whatever ``controller.stats()`` returned at the end (if it has that method).
        frames: rendered frames when requested.
    """

    dt: float
    poses: np.ndarray
    reference: np.ndarray
    actions: np.ndarray
    errors: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    compute_s: np.ndarray
    controller_stats: dict[str, Any] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def num_steps(self) -> int:
        return len(self.actions)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.num_steps + 1) * self.dt

    def save(self, path: str | Path) -> None:
        """Write the arrays to an ``.npz`` file."""
        np.savez_compressed(path, dt=self.dt, poses=self.poses, reference=self.reference, actions=self.actions,
                            errors=self.errors, rewards=self.rewards, costs=self.costs, compute_s=self.compute_s)

    @classmethod
    def load(cls, path: str | Path) -> "Trajectory":
        with np.load(path) as z:
            return cls(dt=float(z["dt"]), poses=z["poses"], reference=z["reference"], actions=z["actions"],
                       errors=z["errors"], rewards=z["rewards"], costs=z["costs"], compute_s=z["compute_s"])


def _acts_on_arrays(controller) -> bool:
    """Whether ``controller.act_arrays`` is its ``act``: present, and not below an ``act`` that a subclass
    overrides (a wrapper that changes ``act`` must be called through it)."""
    mro = type(controller).__mro__
    owner = {name: next((i for i, c in enumerate(mro) if name in vars(c)), None) for name in ("act", "act_arrays")}
    return owner["act_arrays"] is not None and owner["act"] is not None and owner["act"] >= owner["act_arrays"]


def rollout(env, controller: Controller, seed: int | None = None, *, max_steps: int | None = None,
            render_every: int = 0, progress: bool | str = False) -> Trajectory:
    """Run one episode of ``controller`` on a :class:`formation_env.FormationEnv`.

    Args:
        env: the ParallelEnv (for ``render_every > 0`` built with ``render_mode="rgb_array"``).
        controller: anything meeting :class:`Controller`.
        seed: passed to ``env.reset`` and ``controller.reset``.
        max_steps: stop earlier than the episode length.
        render_every: keep every n-th frame (0: none).
        progress: show a tqdm bar (a string is used as its description).

    Returns:
        The recorded :class:`Trajectory` (the same numbers whether the batched or the dict API ran).
    """
    batched = hasattr(env, "step_arrays") and _acts_on_arrays(controller)
    if batched:
        obs, infos = env.reset_arrays(seed=seed)
        errs, costs = [infos["error"]], [infos["cost"]]
    else:
        obs, infos = env.reset(seed=seed)
        agents = list(env.possible_agents)
        errs = [np.array([infos[a]["error"] for a in agents])]
        costs = [np.array([infos[a]["cost"] for a in agents])]
    controller.reset(seed)
    n_total = env.model.num_steps if max_steps is None else min(max_steps, env.model.num_steps)
    w = env.world
    poses, refs = [w.poses], [w.reference]
    acts, rews, comp = [], [], []
    frames = []
    if render_every:
        frames.append(env.render())
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_total, desc=progress if isinstance(progress, str) else controller.name,
                   unit="step", leave=False)
    for k in range(n_total):
        check_interrupt()
        t0 = time.perf_counter()
        actions = controller.act_arrays(obs) if batched else controller.act(obs)
        comp.append(time.perf_counter() - t0)
        if batched:
            obs, rew, cost, term, trunc, infos = env.step_arrays(actions)
            rews.append(rew)
            errs.append(infos["error"])
            costs.append(cost)
        else:
            obs, rew, term, trunc, infos = env.step(actions)
            rews.append([rew[a] for a in agents])
            errs.append([infos[a]["error"] for a in agents])
            costs.append([infos[a]["cost"] for a in agents])
        w = env.world
        poses.append(w.poses)
        refs.append(w.reference)
        acts.append(w.actions)
        if render_every and (k + 1) % render_every == 0:
            frames.append(env.render())
        if bar is not None:
            bar.update(1)
        if not env.agents:
            break
    if bar is not None:
        bar.close()
    stats = controller.stats() if hasattr(controller, "stats") else {}
    return Trajectory(dt=env.model.dt, poses=np.array(poses), reference=np.array(refs), actions=np.array(acts),
                      errors=np.array(errs, dtype=float), rewards=np.array(rews, dtype=float),
                      costs=np.array(costs, dtype=float), compute_s=np.array(comp), controller_stats=stats,
                      frames=frames)
