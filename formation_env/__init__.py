"""formation_env: a PettingZoo ParallelEnv of a leader-follower formation of unicycle robots.

Public API (controllers may use these names and nothing else of this package):

* :func:`parallel_env`, :func:`env` (AEC), :class:`FormationEnv`, :class:`WorldState`
* scenarios: :func:`load_scenario`, :func:`make_scenario`, :func:`builtin_scenarios`, :class:`Scenario`
  and its parts, :class:`ScenarioError`
* the published model: :class:`FormationModel`, :class:`ConstraintSet`, :class:`Graph`,
  :class:`ObservationLayout`, :class:`ObservationBatch`, :func:`integrate`, :func:`wrap_angle`, the shaped
  constraint penalties :func:`ipf_penalty`, :func:`apf_penalty`
* evaluation helpers shared by every controller: :mod:`formation_env.evaluation`, :mod:`formation_env.metrics`,
  :mod:`formation_env.plotting`, :func:`save_video`, :mod:`formation_env.randomization`,
  :mod:`formation_env.families` (seeded scenario families for sweeps)
* the RL view and the native vector env: :class:`RLConfig`, :class:`RLParallelEnv`, :func:`rl_features`,
  :func:`agent_features`, :func:`rl_feature_size`, :func:`feature_scales` (:mod:`formation_env.rl`), :class:`FormationVectorEnv`
* the application layer every controller package may use: :mod:`formation_env.registry` (controllers by
  name, entry points), :mod:`formation_env.runner` (one episode), :mod:`formation_env.report` (its files)

Importing the package registers ``formation_env/Formation-v0`` with PettingZoo (``pettingzoo.make("parallel",
...)``) and, as a centralised single-agent adapter, with Gymnasium (``gymnasium.make(...)``; its RL view,
:mod:`formation_env.rl`, has float32 [-1, 1] actions, bounded float32 observations and rewards in [0, 1]);
``gymnasium.make_vec(ENV_ID, num_envs=K, vectorization_mode="vector_entry_point")`` gives the native vector env
:class:`formation_env.vector_env.FormationVectorEnv`.
"""

from __future__ import annotations

import gymnasium
import pettingzoo
from pettingzoo.utils.conversions import parallel_to_aec

from .constraints import ConstraintSet, apf_penalty, ipf_penalty
from .env import FormationEnv, WorldState
from .graph import Graph
from .kinematics import integrate, wrap_angle
from .model import FormationModel, ObservationBatch, ObservationLayout
from .rl import RLConfig, RLParallelEnv, agent_features, feature_scales, rl_feature_size, rl_features
from .scenario import (Cost, Delay, Formation, Imperfections, InitialCondition, Limits, Obstacle, Reference, Safety,
                       Scenario, ScenarioError, ShapeChange, builtin_scenarios, load_scenario, make_scenario)
from .vector_env import FormationVectorEnv
from .video import save_video

__all__ = [
    "ENV_ID", "ConstraintSet", "Cost", "Delay", "Formation", "FormationEnv", "FormationModel", "FormationVectorEnv",
    "Graph", "Imperfections", "InitialCondition", "Limits", "ObservationBatch", "ObservationLayout", "Obstacle",
    "RLConfig", "RLParallelEnv", "Reference", "Safety", "Scenario", "ScenarioError", "ShapeChange", "WorldState",
    "agent_features", "apf_penalty", "builtin_scenarios", "env", "feature_scales", "integrate", "ipf_penalty", "load_scenario",
    "make_scenario", "parallel_env", "rl_feature_size", "rl_features", "save_video", "wrap_angle",
]

ENV_ID = "formation_env/Formation-v0"


def parallel_env(scenario="paper_sim", render_mode=None, **overrides) -> FormationEnv:
    """The formation ParallelEnv (see :class:`FormationEnv` for spaces, rewards, costs and episode end)."""
    return FormationEnv(scenario, render_mode=render_mode, **overrides)


def env(scenario="paper_sim", render_mode=None, **overrides):
    """The same environment as an AEC env, through PettingZoo's ``parallel_to_aec``."""
    return parallel_to_aec(parallel_env(scenario, render_mode=render_mode, **overrides))


def _register() -> None:
    if ENV_ID not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", ENV_ID, entry_point="formation_env:parallel_env")
    if ENV_ID not in pettingzoo.aec_registry:
        pettingzoo.register("aec", ENV_ID, entry_point="formation_env:env")
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point="formation_env.gym_adapter:CentralizedFormationEnv",
                           vector_entry_point="formation_env.vector_env:FormationVectorEnv",
                           disable_env_checker=False)


_register()
