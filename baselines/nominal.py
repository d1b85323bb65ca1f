"""The nominal distributed formation controller: each robot applies its local LQR gain to its own error.

``u_i = sat(K_i e_i)`` with ``K_i`` from ``env.model.lqr()`` (spec §2.1). It has no obstacle avoidance; it
is the u⁰ of SL-DMPC without the barrier term, the nominal input of the CBF filter, and a sanity baseline.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LQRController"]


class LQRController:
    """Local LQR on the formation error; uses only each robot's own observation and the published model."""

    name = "lqr"

    def __init__(self, model) -> None:
        self.model = model
        _, self.gains = model.lqr()                  # (M, 2, 4)
        self.agents = list(model.agents)

    @classmethod
    def from_env(cls, env) -> "LQRController":
        return cls(env.model)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        obs = np.stack([observations[a] for a in self.agents])
        e = self.model.observation.unpack(obs).error
        u = self.model.saturate(np.einsum("mij,mj->mi", self.gains, e))
        return dict(zip(self.agents, u))
