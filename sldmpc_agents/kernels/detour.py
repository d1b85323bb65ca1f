"""Stall detection and the lateral slot shift of a stall detour (:mod:`sldmpc_agents.detour`), compiled.

Per robot: where its slot is, from its own error (``p + R(θ) e_xy / η``); whether it is stalled (not advancing
along its reference, its slot far or a detour running, an obstacle within the activation radius on its side
towards the slot); the detour state machine (start on the side the slot lies, flip once when stalled again,
give up after both sides); and the world-frame shift of its slot while a detour runs.
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["stall_shifts"]


@jit
def stall_shifts(pose: np.ndarray, error: np.ndarray, eta: np.ndarray, ref_heading: np.ndarray,
                 turn_preference: np.ndarray, oc: np.ndarray, r_c: np.ndarray, r_a: np.ndarray,
                 stall_speed: float, stall_error: float, stall_steps: int, timeout_steps: int, clearance: float,
                 reach_radii: float, count: np.ndarray, obstacle: np.ndarray, side: np.ndarray, age: np.ndarray,
                 flipped: np.ndarray, skip: np.ndarray, out: np.ndarray) -> tuple[int, int, bool]:
    """One step of every robot's stall detour.

    Args:
        pose, error: (M, 4) own poses and errors; eta: (M,) η_i; ref_heading: (M,) reference headings [rad];
            turn_preference: (M,) ±1. oc, r_c, r_a: (K, 2), (K,), (K,) obstacle centres, constraint and
            activation radii [m]. stall_speed [m/s], stall_error [m], stall_steps, timeout_steps, clearance,
            reach_radii: the ``SLDMPCConfig`` settings (times in steps).

    State (updated in place): count (M,) consecutive stalled steps, obstacle (M,) the obstacle being passed
    (−1: none), side (M,) ±1, age (M,) steps since the detour began, flipped (M,) bool.

    skip: (M,) bool, robots on a route round a cluster (:mod:`sldmpc_agents.route`): no stall detour for them
    (their counters and detours are cleared, their shift is zero).

    Output: out (M, 2) the world-frame shift of each robot's slot.

    Returns:
        (detours started, detours flipped, whether any shift is non-zero).
    """
    m = pose.shape[0]
    k = oc.shape[0]
    started = 0
    flips = 0
    nonzero = False
    for i in range(m):
        if skip[i]:
            count[i] = 0
            obstacle[i] = -1
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            continue
        px, py, th, v = pose[i, 0], pose[i, 1], pose[i, 2], pose[i, 3]
        c = math.cos(th)
        s = math.sin(th)
        ex = error[i, 0] / eta[i]
        ey = error[i, 1] / eta[i]
        slx = px + (c * ex - s * ey)
        sly = py + (s * ex + c * ey)
        progress = v * math.cos(th - ref_heading[i])
        stalled = False
        blocker = -1
        if progress < stall_speed and (math.hypot(ex, ey) > stall_error or obstacle[i] >= 0):
            best = np.inf
            tx = slx - px
            ty = sly - py
            for t in range(k):
                dx = oc[t, 0] - px
                dy = oc[t, 1] - py
                dist = math.hypot(dx, dy)
                if dx * tx + dy * ty > 0.0 and dist < r_a[t]:
                    gap = dist - r_c[t]
                    if gap < best:
                        best = gap
                        blocker = t
            stalled = blocker >= 0
        count[i] = count[i] + 1 if stalled else 0
        if count[i] >= stall_steps:
            if obstacle[i] < 0:
                o0, o1 = oc[blocker, 0], oc[blocker, 1]
                nx, ny = -math.sin(ref_heading[i]), math.cos(ref_heading[i])
                lane = (slx - o0) * nx + (sly - o1) * ny
                own = (px - o0) * nx + (py - o1) * ny
                if abs(lane) > 0.05:
                    sd = math.copysign(1.0, lane)
                elif abs(own) > 0.05:
                    sd = math.copysign(1.0, own)
                else:
                    sd = turn_preference[i]
                obstacle[i] = blocker
                side[i] = sd
                age[i] = 0
                flipped[i] = False
                started += 1
            elif not flipped[i]:
                side[i] = -side[i]
                flipped[i] = True
                flips += 1
            else:
                obstacle[i] = -1          # both sides tried: start afresh at the next stall
            count[i] = 0
        out[i, 0] = 0.0
        out[i, 1] = 0.0
        if obstacle[i] >= 0:
            t = obstacle[i]
            o0, o1 = oc[t, 0], oc[t, 1]
            tx, ty = math.cos(ref_heading[i]), math.sin(ref_heading[i])
            nx, ny = -ty, tx
            age[i] += 1
            passed = (o0 - px) * tx + (o1 - py) * ty < -r_c[t]
            done = passed or age[i] > timeout_steps
            if done:
                obstacle[i] = -1
            target = side[i] * (r_c[t] + clearance * (r_a[t] - r_c[t]))     # the lane's offset from o
            lateral = 0.0 if done else (o0 - slx) * nx + (o1 - sly) * ny + target
            # a slot far ahead (a robot that fell behind) is drawn back to reach_radii activation radii ahead
            ahead = max((o0 - px) * tx + (o1 - py) * ty + r_a[t], reach_radii * r_a[t])
            reach = ahead - ((slx - px) * tx + (sly - py) * ty)
            along = 0.0 if done else min(reach, 0.0)
            out[i, 0] = lateral * nx + along * tx
            out[i, 1] = lateral * ny + along * ty
            if out[i, 0] != 0.0 or out[i, 1] != 0.0:
                nonzero = True
    return started, flips, nonzero
