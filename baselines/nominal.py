"""The nominal distributed formation controller: each robot applies its local LQR gain to its own error.

``u_i = sat(K_i e_i)`` with ``K_i`` from ``env.model.lqr()`` (spec §2.1); under ``formation.reference = "slot"``
``u_i = sat(K_i e_i + u*_i)`` with the slot's own input u*_i = (a*_i, omega*_i) from the observation. It has no obstacle avoidance; it
is the u⁰ of SL-DMPC without the barrier term, the nominal input of the CBF filter, and a sanity baseline.
"""

from __future__ import annotations

import numpy as np

from formation_env.evaluation import observation_array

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
        return dict(zip(self.agents, self.act_arrays(observations)))

    def act_arrays(self, observations: np.ndarray) -> np.ndarray:
        """(M, D) observations -> (M, 2) inputs (the batched form of :meth:`act`)."""
        obs = observation_array(observations, self.model)
        b = self.model.observation.unpack(obs)
        u = np.einsum("mij,mj->mi", self.gains, b.error)
        if self.model.reference_mode == "slot":
            u += b.reference[:, 5:3:-1]            # + (a*_i, omega*_i): the input that keeps i in its slot
        return self.model.saturate(u)
