"""Neighbour release: a saturated in-neighbour coupling, so that one stalled robot does not halt the team.

The formation error (eq. 23) of robot i sums, over its in-neighbours j, the discrepancy
w_ij = (p_j − R_r d_j) − (p_i − R_r d_i) between where j is and where j's slot is as seen from i's slot. Only
the robots pinned to the leader know where the formation is; every other robot knows it through its
neighbours. That is what keeps the shape during avoidance — and what, when one robot is held up behind an
obstacle cluster for ten seconds, holds up every robot downstream of it in the graph: they settle half-way
between following the front and waiting for it, the formation stops tens of metres behind the leader, and
after the stalled robot is free the whole chain catches up one row after the other.

With ``neighbor_release = c`` each robot clips the backward part of every term: a neighbour more than c metres
behind its slot (along the robot's reference heading) pulls back as one c metres behind; terms that pull
forward, sideways or by less than c are untouched (normal formation keeping, and the shape across the path,
stay the paper's). A robot waiting for a stalled neighbour then lags its slot by about c instead of by half
the stall, and a team that fell behind catches up row by row in parallel rather than in series; the stalled
robot itself still feels the full pull of the neighbours ahead of it. The clip is one-sided on purpose:
clipping both ways lets the pulls of a neighbour ahead and one behind cancel wherever the robot is.

The clip enters as a world-frame shift of the robot's own error term (the same channel as a detour's,
:class:`~sldmpc_agents.learner.StepContext` ``slot_shift``), held over the horizon: the prediction keeps the
neighbour's motion and its exact Jacobians, with the neighbour's virtual slot moved to within c. Each robot
uses only the neighbour poses it receives anyway; no message is added.

The release is part of the online controller, whose guard checks every step. Offline training and the frozen
explicit policy (``offline``, ``shielded``) keep the paper's error: deployed frozen without a guard, a policy with
the release ran into an obstacle on one of ``sldmpc reproduce``'s layouts (223 robot-steps; 22 without).
"""

from __future__ import annotations

import numpy as np

__all__ = ["NeighborRelease"]


class NeighborRelease:
    """Per-robot saturation of the in-neighbour terms of the formation error (see the module docstring).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        config: the :class:`sldmpc_agents.SLDMPCConfig` (``neighbor_release``).
        network: the controller's :class:`~sldmpc_agents.network.Network` (the in-edges' receive slots).
    """

    def __init__(self, model, config, network) -> None:
        self.cfg = config
        self.net = network
        self.set_model(model)

    def set_model(self, model) -> None:
        self.model = model
        self.reset()

    def reset(self) -> None:
        self.stats = {"released_edge_steps": 0}

    def shift(self, pose: np.ndarray, neighbor_pose: np.ndarray, neighbor_valid: np.ndarray, heading_r: float,
              ref_heading: np.ndarray) -> np.ndarray | None:
        """The world-frame shift (M, 2) to add to each robot's error term eps_i, or None when no term is clipped.

        Args:
            pose: (M, 4) own poses. neighbor_pose: (M, H, 4) the in-neighbour poses each robot received (the
                observation's ``neighbor_pose``). neighbor_valid: (M, H) which of those slots hold a pose (a
                term with no pose is left alone). heading_r: the leader's heading (the frame of the offsets).
            ref_heading: (M,) each robot's own reference heading (the direction "behind" is measured along).
        """
        c = self.cfg.neighbor_release
        g = self.model.graph
        if c is None or g.num_edges == 0:
            return None
        cs, sn = np.cos(heading_r), np.sin(heading_r)
        d = self.model.offsets
        dr = np.stack((cs * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + cs * d[:, 1]), axis=1)   # R_r d_i
        src, dst = g.edge_src, g.edge_dst
        w = (neighbor_pose[dst, self.net.edge_slot, :2] - dr[src]) - (pose[dst, :2] - dr[dst])
        t = np.stack((np.cos(ref_heading[dst]), np.sin(ref_heading[dst])), axis=1)
        behind = (w * t).sum(1) + c                       # < 0: the neighbour is more than c behind its slot
        over = (behind < 0) & (neighbor_valid[dst, self.net.edge_slot] > 0)
        if not over.any():
            return None
        self.stats["released_edge_steps"] += int(over.sum())
        return -g.edge_sum(np.where(over, behind, 0.0)[:, None] * t)
