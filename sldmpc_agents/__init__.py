"""SL-DMPC: barrier-function-based safe reinforcement learning for distributed MPC (Zhang et al., ICRA 2022).

``SLDMPC.from_env(env)`` builds every robot's explicit barrier-based policy and its learner from the env's public
API; see :mod:`sldmpc_agents.controller` (modes, save/load, offline training), :mod:`sldmpc_agents.descent` (the
default learner: exact adjoint gradient of the horizon cost, line-searched updates, the guard),
:mod:`sldmpc_agents.learner` (the shared prediction and the paper-literal actor-critic, eqs. 14-21),
:mod:`sldmpc_agents.features`, :mod:`sldmpc_agents.barrier`, :mod:`sldmpc_agents.network` (the information
pattern), :mod:`sldmpc_agents.policy_file` (strict policy loading), :mod:`sldmpc_agents.plugin` (its
controller-registry entries) and :mod:`sldmpc_agents.experiments` (``sldmpc reproduce``).
"""

from .config import SLDMPCConfig
from .controller import SLDMPC, train_offline

__all__ = ["SLDMPC", "SLDMPCConfig", "train_offline"]
