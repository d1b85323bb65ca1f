"""SL-DMPC: barrier-function-based safe reinforcement learning for distributed MPC (Zhang et al., ICRA 2022).

``SLDMPC.from_env(env)`` builds every robot's local actor-critic from the env's public API; see
:mod:`sldmpc_agents.controller` (modes, save/load, offline training), :mod:`sldmpc_agents.learner` (eqs. 14-21),
:mod:`sldmpc_agents.barrier`, :mod:`sldmpc_agents.network` (the information pattern), :mod:`sldmpc_agents.plugin`
(its controller-registry entries) and :mod:`sldmpc_agents.experiments` (``sldmpc reproduce``).
"""

from .config import SLDMPCConfig
from .controller import SLDMPC, train_offline

__all__ = ["SLDMPC", "SLDMPCConfig", "train_offline"]
