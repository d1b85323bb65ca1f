"""Detours: a lateral shift of one robot's slot that takes it around an obstacle it has stalled behind.

The policy u = W_aᵀσ + L̂∇B (eq. 19) is an attractive formation term plus a repulsive barrier term; like every
potential-field controller it has equilibria where the two cancel — a robot whose slot lies straight behind an
obstacle on its lane drives up to the barrier and stops there, and, through the neighbour errors of eq. (23),
the robots that follow it slow down and the formation halts. Learning does not remove such equilibria (the
horizon, 1 s, is too short to see round the obstacle) and neither does the guard (nothing is predicted to
violate a constraint: the robot simply stands still).

A robot that has not advanced along its reference (speed along it below ``stall_speed``: standing, creeping,
turned round) for ``stall_time``, with its slot further than ``stall_error`` away and an obstacle within its
activation radius between it and its slot, moves its own slot sideways, so that its lane passes that obstacle
at a clearance between the constraint and activation circles, on the side its slot already lies (else the
side the robot is on, else its turn preference). A slot further ahead than ``detour_reach`` activation radii
(a robot that fell behind; with :mod:`sldmpc_agents.release` its neighbours do not wait for it) is drawn back to
that distance, so that the shifted slot is a point past the obstacle the robot can steer to rather than one 30 m
ahead, a metre to the side, that still points it at the obstacle. Everything downstream then works as usual:
the error the policy, learner and guard see is the one of the shifted slot. When the obstacle is behind the
robot the shift is dropped; a robot that stalls again during a detour (the lane it picked is blocked too) tries
the other side.

Each robot uses only what it knows: its pose, its own error, its slot offset's reference heading and the
obstacles the env publishes; the shift changes its own error term only (not what its neighbours see).
"""

from __future__ import annotations

import numpy as np

from .config import PREVIEW_DISTANCE
from .kernels.detour import stall_shifts
from .learner import _c, shifted_error
from .route import RoutePlanner

__all__ = ["Detour"]


class Detour:
    """Per-robot stall detection and lateral slot shifts (see the module docstring).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        config: the :class:`sldmpc_agents.SLDMPCConfig` (``detour_*`` and ``stall_*`` fields).
    """

    def __init__(self, model, config) -> None:
        self.cfg = config
        self.route = RoutePlanner(model, config)
        self.set_model(model)

    def set_model(self, model) -> None:
        self.model = model
        self.route.set_model(model)
        self._stall_steps = max(int(round(self.cfg.stall_time / model.dt)), 1)
        self._timeout_steps = int(round(self.cfg.detour_timeout / model.dt))
        cons = model.constraints
        self._eta = _c(model.graph.eta)
        self._pref = _c(model.turn_preference)
        self._oc = _c(cons.obstacle_centers).reshape(-1, 2)
        self._r_c = _c(cons.obstacle_constraint_radii).reshape(-1)
        self._r_a = _c(cons.obstacle_activation_radii).reshape(-1)
        self.reset()

    def reset(self) -> None:
        m = self.model.num_robots
        self.count = np.zeros(m, dtype=np.int64)  # consecutive stalled steps
        self.obstacle = np.full(m, -1, dtype=np.int64)     # the obstacle a robot is going round (-1: none)
        self.side = np.zeros(m)                   # +1: pass on the left of the reference direction, -1: right
        self.age = np.zeros(m, dtype=np.int64)    # steps since the detour began
        self.flipped = np.zeros(m, dtype=bool)
        self.stats = {"detours": 0, "detour_flips": 0}
        self.route.reset()

    def apply(self, pose: np.ndarray, error: np.ndarray, ref_heading: np.ndarray, plan: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray | None]:
        """One control step: update the detours (:meth:`shifts`) and the lane previews (:meth:`preview`) and return
        the errors (M, 4) the robots act on and the :class:`~sldmpc_agents.learner.StepContext` ``slot_shift``
        (N + 1, M, 2), or ``(error, None)``.

        ``ref_heading`` is each robot's reference heading per predicted stage, (N + 1, M); the shift turns with
        it, and enters each robot's own error term η_i(p*_i − p_i) in the world frame. ``plan`` is the leader's
        plan over the same stages, (N + 1, 4) (how far the slots advance; None: stage 0 only).
        """
        routed = self.route.shifts(pose, self._slot(pose, error)[0], ref_heading[0], plan) \
            if self.route.enabled else None
        shift = self.shifts(pose, error, ref_heading[0])
        ahead = self.preview(pose, error, ref_heading[0], plan)
        if shift is None and ahead is None and routed is None:
            return error, None
        eta = self.model.graph.eta[:, None]
        slot_shift = np.zeros(ref_heading.shape + (2,))
        if routed is not None:         # (the stall detour and the preview skip the robots on a route)
            slot_shift += routed[:len(slot_shift)]
        if shift is not None:
            rot = ref_heading - ref_heading[0]
            c, s = np.cos(rot)[..., None], np.sin(rot)[..., None]
            slot_shift += np.concatenate((c * shift[:, :1] - s * shift[:, 1:], s * shift[:, :1] + c * shift[:, 1:]),
                                         axis=-1)
        if ahead is not None:
            slot_shift += ahead[:len(slot_shift)]
        slot_shift *= eta
        return shifted_error(error, pose[:, 2], slot_shift[0]), slot_shift

    def _slot(self, pose: np.ndarray, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where each robot's slot is (M, 2), from its own error (exact when its neighbours sit in their slots),
        and the error's position part in the robot's frame, unscaled by η (M, 2)."""
        exy = error[:, :2] / self.model.graph.eta[:, None]
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        return pose[:, :2] + np.stack((c * exy[:, 0] - s * exy[:, 1], s * exy[:, 0] + c * exy[:, 1]), axis=1), exy

    def preview(self, pose: np.ndarray, error: np.ndarray, ref_heading: np.ndarray, plan: np.ndarray | None
                ) -> np.ndarray | None:
        """Lane previews: the world-frame shift (N + 1, M, 2) of each robot's slot per predicted stage that makes
        its lane pass an obstacle lying on it, or None when no lane needs one.

        A symmetric barrier cannot turn a robot whose lane runs straight through an obstacle: the barrier's
        gradient points along the heading, so the policy only brakes, the horizon (1 s) is too short for the
        learner to find the way round, and the guard then swerves at full yaw rate (``paper_sim`` seed 6: u at
        both limits for 0.6 s, J_cl twice DMPC's). So a robot not on a detour whose lane (through its slot,
        along its reference heading) passes within ``preview_clearance`` of an obstacle's constraint circle,
        less than ``preview_distance`` ahead of its slot, shifts its slot sideways by what the lane lacks, on
        the side away from the obstacle's centre (dead ahead: its turn preference, outward of the formation),
        ramped in smoothly over ``preview_distance`` before the obstacle, held while beside it and ramped out
        over ``preview_distance`` / 2 after it. A shift whose lane would meet another obstacle is not taken (the
        stall detour and the guard handle clusters). Online only by default (``SLDMPCConfig.preview_distance``).
        """
        cfg, cons = self.cfg, self.model.constraints
        # (None: a detour built without a controller, which resolves it per mode, is the online one)
        span = PREVIEW_DISTANCE if cfg.preview_distance is None else cfg.preview_distance
        if not (cfg.detour and span > 0) or cons.num_obstacles == 0:
            return None
        p = pose[:, :2]
        slot, _ = self._slot(pose, error)
        t = np.stack((np.cos(ref_heading), np.sin(ref_heading)), axis=1)            # (M, 2)
        n = np.stack((-t[:, 1], t[:, 0]), axis=1)
        d = cons.obstacle_centers[None] - slot[:, None]                                # (M, K, 2)
        along = (d * t[:, None]).sum(-1)
        lat = (d * n[:, None]).sum(-1)
        clear = cons.obstacle_constraint_radii[None] + cfg.preview_clearance           # (1, K)
        on = (np.abs(lat) < clear) & (along > -clear - 0.5 * span) & (along < clear + span)
        on &= ((self.obstacle < 0) & ~self.route.active)[:, None]          # not on a stall detour or a route
        if not on.any():
            return None
        rows = np.flatnonzero(on.any(axis=1))
        k = np.where(on[rows], along[rows], np.inf).argmin(axis=1)                     # the nearest on the lane
        a0, l0, dk = along[rows, k], lat[rows, k], clear[0, k]
        pref = np.asarray(self.model.turn_preference, float)[rows]
        side = np.where(np.abs(l0) > 0.05, -np.sign(l0), pref)                        # +1: shift along n
        h = side * (dk - np.abs(l0))
        # the shifted lane beside the obstacle must keep its clearance from every other obstacle
        beside = slot[rows] + a0[:, None] * t[rows] + h[:, None] * n[rows]
        gap = np.hypot(*(beside[:, None] - cons.obstacle_centers[None]).transpose(2, 0, 1)) - clear
        gap[np.arange(len(rows)), k] = np.inf
        ok = (gap > 0).all(axis=1)
        if not ok.any():
            return None
        rows, a0, h, dk = rows[ok], a0[ok], h[ok], dk[ok]
        if plan is None:
            progress = np.zeros((1, 1))
        else:                                                   # how far each slot advances along its lane
            progress = ((plan[:, None, :2] - plan[0, :2]) * t[rows][None]).sum(-1)     # (N + 1, R)
        a = a0[None] - progress
        x = np.where(a > dk, 1.0 - (a - dk) / span, np.where(a < -dk, 1.0 + (a + dk) / (0.5 * span), 1.0))
        x = np.clip(x, 0.0, 1.0)
        ramp = x * x * (3.0 - 2.0 * x)                                                  # smoothstep: C¹
        out = np.zeros((len(progress), len(p), 2))
        out[:, rows] = (ramp * h[None])[..., None] * n[rows][None]
        return out if out.any() else None

    def shifts(self, pose: np.ndarray, error: np.ndarray, ref_heading: np.ndarray) -> np.ndarray | None:
        """Update the stall counters and detours from this step's poses (M, 4), errors (M, 4) and each robot's
        reference heading (M,); the world-frame shift of each robot's slot (M, 2), or None when no robot is
        on a detour (the compiled :func:`sldmpc_agents.kernels.detour.stall_shifts`)."""
        cfg, cons = self.cfg, self.model.constraints
        if not cfg.detour or cons.num_obstacles == 0:
            return None
        out = np.empty((len(pose), 2))
        started, flips, nonzero = stall_shifts(
            _c(pose), _c(error), self._eta, _c(ref_heading), self._pref, self._oc, self._r_c, self._r_a,
            float(cfg.stall_speed), float(cfg.stall_error), self._stall_steps, self._timeout_steps,
            float(cfg.detour_clearance), float(cfg.detour_reach), self.count, self.obstacle, self.side, self.age,
            self.flipped, self.route.active, out)
        self.stats["detours"] += started
        self.stats["detour_flips"] += flips
        return out if nonzero else None
