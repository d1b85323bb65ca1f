"""Route planning round obstacle clusters: dead ends seen before they trap, and a committed way out of them.

A gap between two obstacles is passable only if a robot fits through it with both constraint margins: two
discs whose constraint circles (``r_o + r_robot + margin``) are less than ``route_gap`` apart close it, and
discs linked by closed gaps form one blocking cluster (union-find over the discs a robot senses, within
``route_range`` of it). The lane preview (:meth:`sldmpc_agents.detour.Detour.preview`) shifts a lane round one
obstacle and gives up where the shifted lane meets another; a cluster is what it cannot handle, and the potential
field of eq. (19) has an equilibrium in front of it (issue 26: a robot stands in front of a closed gap with ω
chattering at ±3 rad/s while the formation drives on).

So each robot, from the obstacles it senses, takes the lateral hull of every cluster of two or more discs in its
lane frame (along and across its reference heading through its slot; the extent of the discs' constraint
circles). A cluster ahead whose hull, widened by ``route_clearance``, covers its lane or its own position blocks
it; the robot's lane is shifted to the nearer free side of that hull — extended over every other cluster beside
it, so the shifted lane never runs into the next one — the shortest lateral detour that the sensed clusters leave
open (a side needing more than
``route_max_shift`` is infeasible). The side is committed until the cluster is behind the robot: it changes only
if the committed side closes, never because the other became slightly shorter.

The release of a robot that stalls on its route anyway (slower than ``stall_speed`` along its reference for
``stall_time``): a fixed sequence of waypoints. One inside the hull (in a pocket, or pushed against a wall) first
backs out straight to the cluster's front; one in the hull's shadow (in front of it, not yet beside the chosen
lane) first goes to the hull's corner in front of the cluster; then it follows the shifted lane. The phases (2
back out, 1 to the corner, 0 along the shifted lane) never increase until the robot stalls again, each phase's
target lies in free space by construction (outside every inflated disc of the cluster), and the side does not
flip: the committed-side rule of the deadlock literature (docs/sldmpc.md, "Routes round clusters"). A route
itself starts on the shifted lane (phase 0). The side changes only if the committed side closes (a newly sensed
disc) while the other is open, once; a cluster whose route was dropped is not routed round again while sensed,
and no route is committed round a hull side whose end may lie beyond the sensing range.

Clusters are recomputed only when a robot's sensed set changes (a per-robot signature of the set); the per-step
work is one pass over the sensed discs. Each robot uses only its own pose and error and the published obstacles
within its range, and changes only its own error term (as the detour does); no message is added.
"""

from __future__ import annotations

import numpy as np

from .kernels.route import route_shifts, sensed_clusters

__all__ = ["RoutePlanner"]


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


class RoutePlanner:
    """Per-robot cluster detection and routes (see the module docstring).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        config: the :class:`sldmpc_agents.SLDMPCConfig` (``route_*``, ``stall_*`` and ``preview_distance``).
    """

    def __init__(self, model, config) -> None:
        self.cfg = config
        self.set_model(model)

    def set_model(self, model) -> None:
        self.model = model
        cons = model.constraints
        self._oc = _c(cons.obstacle_centers).reshape(-1, 2)
        self._r_c = _c(cons.obstacle_constraint_radii).reshape(-1)
        self._stall_steps = max(int(round(self.cfg.stall_time / model.dt)), 1)
        # whether any two published discs close a gap: if none do, no robot ever senses a cluster, and the
        # per-step kernels are skipped (the same decisions, no cost on layouts of lone obstacles)
        d = np.hypot(*(self._oc[:, None] - self._oc[None]).transpose(2, 0, 1)) - self._r_c[:, None] - self._r_c[None]
        np.fill_diagonal(d, np.inf)
        self._closed_gaps = bool((d < self.cfg.route_gap).any())
        self.reset()

    def reset(self) -> None:
        m, k = self.model.num_robots, len(self._r_c)
        self.signature = np.full(m, -1, dtype=np.int64)
        self.label = np.full((m, k), -1, dtype=np.int64)
        self.count = np.zeros(m, dtype=np.int64)
        self.commit = np.full(m, -1, dtype=np.int64)
        self.side = np.zeros(m)
        self.flipped = np.zeros(m, dtype=bool)
        self.given_up = np.full(m, -1, dtype=np.int64)
        self.phase = np.zeros(m, dtype=np.int64)
        self.active = np.zeros(m, dtype=bool)
        self.stats = {"route_replans": 0, "routes": 0, "route_side_changes": 0, "route_stalls": 0}

    @property
    def enabled(self) -> bool:
        """Routes run where the lane preview does (online; see ``SLDMPCConfig.route``)."""
        span = self.cfg.preview_distance
        return bool(self.cfg.detour and self.cfg.route and span and self._closed_gaps)

    def shifts(self, pose: np.ndarray, slot: np.ndarray, ref_heading: np.ndarray, plan: np.ndarray | None
               ) -> np.ndarray | None:
        """The world-frame slot shifts (N + 1, M, 2) of the robots on a route (``active`` marks them), or None.

        Args:
            pose: (M, 4) own poses. slot: (M, 2) own slot positions (from the own error) [m].
            ref_heading: (M,) each robot's reference heading at stage 0 [rad].
            plan: (N + 1, 4) the leader's plan (how far the slots advance per stage), or None (stage 0 only).
        """
        self.active[:] = False
        if not self.enabled:
            return None
        cfg = self.cfg
        self.stats["route_replans"] += sensed_clusters(_c(pose[:, :2]), self._oc, self._r_c, float(cfg.route_range),
                                                       float(cfg.route_gap), self.signature, self.label)
        moved = np.zeros((1, 2)) if plan is None else _c(plan[:, :2] - plan[0, :2])
        out = np.empty((len(moved), len(pose), 2))
        commits, flips, stalls = route_shifts(
            _c(pose), _c(slot), _c(ref_heading), self.label, self._oc, self._r_c, float(cfg.route_range),
            float(cfg.route_clearance), float(cfg.route_gap), float(cfg.preview_distance),
            float(cfg.preview_distance), float(cfg.route_max_shift), moved, float(cfg.stall_speed),
            self._stall_steps, self.count, self.commit, self.side, self.flipped, self.given_up, self.phase, out,
            self.active)
        self.stats["routes"] += commits
        self.stats["route_side_changes"] += flips
        self.stats["route_stalls"] += stalls
        return out if self.active.any() else None
