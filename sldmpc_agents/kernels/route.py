"""Dead-end detection and route planning round obstacle clusters (:mod:`sldmpc_agents.route`), compiled.

Two kernels, per robot:

* :func:`sensed_clusters` — which obstacles the robot senses (constraint circle within ``sense`` of it) and how
  they group into blocking clusters: two sensed discs whose constraint circles are less than ``gap`` apart (so
  their physical clearance is below a robot's width plus both margins plus ``gap``) are one cluster; clusters
  are the connected components (union-find). Recomputed only for robots whose sensed set changed (a signature
  of the set is kept per robot).
* :func:`route_shifts` — for a robot whose lane (through its slot along its reference heading) or whose own
  position lies in the lateral shadow of a cluster of two or more discs ahead, the lane shift that passes the
  cluster's hull (extended over every cluster beside it, or through a gate the lane is already in), the side
  committed until the cluster is passed, and — for a robot that stalls on its route — the waypoint phases that
  take it out of the hull and to the hull's corner first.
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["route_shifts", "sensed_clusters"]

_MIX = 0x9E3779B97F4A7C15 >> 2       # an odd 62-bit multiplier: signatures of index sets stay within int64


@jit
def sensed_clusters(pos: np.ndarray, oc: np.ndarray, r_c: np.ndarray, sense: float, gap: float,
                    signature: np.ndarray, label: np.ndarray) -> int:
    """Update each robot's sensed blocking clusters where its sensed set changed.

    Args:
        pos: (M, 2) robot positions [m]. oc, r_c: (K, 2), (K,) obstacle centres and constraint radii [m].
        sense: sensing range [m] (from the robot to a constraint circle). gap: the smallest gap [m] between two
            constraint circles that a robot may pass through.

    State (updated in place): signature (M,) int64, a hash of each robot's sensed set (−1: never computed);
    label (M, K) int64, the cluster of each sensed obstacle (the smallest obstacle index in it), −1 unsensed.

    Returns:
        how many robots' clusters were recomputed.
    """
    m = pos.shape[0]
    k = oc.shape[0]
    replans = 0
    parent = np.empty(k, dtype=np.int64)
    for i in range(m):
        sig = np.int64(k)
        for t in range(k):
            if math.hypot(oc[t, 0] - pos[i, 0], oc[t, 1] - pos[i, 1]) - r_c[t] < sense:
                sig = (sig * np.int64(31) + np.int64(t + 1) * np.int64(_MIX)) & np.int64(0x3FFFFFFFFFFFFFFF)
        if sig == signature[i]:
            continue
        signature[i] = sig
        replans += 1
        for t in range(k):
            inside = math.hypot(oc[t, 0] - pos[i, 0], oc[t, 1] - pos[i, 1]) - r_c[t] < sense
            parent[t] = t if inside else -1
        for a in range(k):
            if parent[a] < 0:
                continue
            for b in range(a + 1, k):
                if parent[b] < 0:
                    continue
                if math.hypot(oc[a, 0] - oc[b, 0], oc[a, 1] - oc[b, 1]) - r_c[a] - r_c[b] < gap:
                    ra = a
                    while parent[ra] != ra:
                        ra = parent[ra]
                    rb = b
                    while parent[rb] != rb:
                        rb = parent[rb]
                    if ra != rb:        # the smaller index is the root: labels do not depend on the order
                        parent[max(ra, rb)] = min(ra, rb)
        for t in range(k):
            if parent[t] < 0:
                label[i, t] = -1
            else:
                r = t
                while parent[r] != r:
                    r = parent[r]
                label[i, t] = r
    return replans


@jit
def _free_lane(edge: float, sign: float, a0: float, a1: float, amin: np.ndarray, amax: np.ndarray, lmin: np.ndarray,
               lmax: np.ndarray, size: np.ndarray, open_lo: np.ndarray, open_hi: np.ndarray, clearance: float,
               gap: float) -> float:
    """The lateral offset nearest the hull edge ``edge`` on side ``sign`` (+1: towards +lateral) where a lane
    passes every cluster overlapping [a0, a1] along: ``clearance`` outside the hulls (``lmin``, ``lmax``: the
    constraint-circle hulls) where the free interval is wide enough, else the centre line of the first gap at
    least ``gap`` wide (a gate passable in single file) if that lies within ``clearance`` of the lane (offset 0).
    ±inf when the way on that side leads past a hull whose far side is open (``open_lo``, ``open_hi``: its end
    may lie beyond what the robot senses)."""
    k = size.shape[0]
    y = edge
    for _ in range(2 * k + 2):
        # inside a hull: go on to its far edge
        moved = False
        for r in range(k):
            if size[r] == 0 or amax[r] < a0 or amin[r] > a1:
                continue
            lo, hi = (lmin[r], lmax[r]) if sign > 0 else (-lmax[r], -lmin[r])
            if lo < sign * y < hi:
                if (open_hi[r] if sign > 0 else open_lo[r]):
                    return sign * np.inf
                y = sign * hi
                moved = True
        if moved:
            continue
        # free at y: how wide is the free interval beyond it
        nxt = np.inf
        far = 0.0
        nr = -1
        for r in range(k):
            if size[r] == 0 or amax[r] < a0 or amin[r] > a1:
                continue
            lo, hi = (lmin[r], lmax[r]) if sign > 0 else (-lmax[r], -lmin[r])
            if lo >= sign * y and lo < nxt:
                nxt = lo
                far = hi
                nr = r
        width = nxt - sign * y
        if width >= 2.0 * clearance:
            return y + sign * clearance
        # a gate narrower than that: only for a lane already in it (within ``clearance`` of its centre line), so
        # that the lanes of several columns are not all drawn into one single-file gap at once
        if width >= gap and abs(y + sign * 0.5 * width) <= clearance:
            return y + sign * 0.5 * width
        if (open_hi[nr] if sign > 0 else open_lo[nr]):
            return sign * np.inf
        y = sign * far                      # too narrow: past the next hull
    return y + sign * clearance


@jit
def _ramp(a: float, a0: float, a1: float, span: float) -> float:
    """1 beside [a0, a1], smoothstep to 0 over ``span`` before a0 and ``span`` / 2 after a1."""
    if a < a0:
        x = 1.0 - (a0 - a) / span
    elif a > a1:
        x = 1.0 - (a - a1) / (0.5 * span)
    else:
        x = 1.0
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@jit
def route_shifts(pose: np.ndarray, slot: np.ndarray, ref_heading: np.ndarray, label: np.ndarray, oc: np.ndarray,
                 r_c: np.ndarray, sense: float, clearance: float, gap: float, span: float, ahead: float,
                 max_shift: float,
                 moved: np.ndarray, stall_speed: float, stall_steps: int, count: np.ndarray, commit: np.ndarray,
                 side: np.ndarray, flipped: np.ndarray, given_up: np.ndarray, phase: np.ndarray, out: np.ndarray,
                 active: np.ndarray) -> tuple[int, int, int]:
    """One step of every robot's route round the blocking clusters it senses.

    Args:
        pose: (M, 4) own poses. slot: (M, 2) own slot positions (from the own error). ref_heading: (M,) reference
            headings [rad]. label: (M, K) the sensed clusters (:func:`sensed_clusters`). oc, r_c: obstacles.
        sense: the sensing range [m] the labels were computed with (a side of a hull with a disc near its
            boundary is open: the cluster may go on there, so no route is planned round that side).
        clearance: how far [m] outside the constraint circles the routed lane passes (where the free interval
            is at least twice as wide; else along the centre of a gap at least ``gap`` [m] wide). span: ramp
            length [m].
        ahead: how far [m] ahead of the robot (or its slot) a cluster is looked for. max_shift: the largest
            lateral lane shift [m] a route may take (a side needing more is infeasible).
        moved: (N + 1, 2) the plan's displacement from stage 0 per stage (how far the slots advance) [m].
        stall_speed [m/s], stall_steps: a robot on a route whose speed along its reference stays below
            ``stall_speed`` for ``stall_steps`` steps has stalled: its waypoint phase is derived afresh.

    State (in place): count (M,) int64 consecutive slow steps on a route; commit (M,) int64 an obstacle of the
    cluster the robot is committed to pass (−1: none); side (M,) ±1 the committed side (+1: left of the reference
    heading); flipped (M,) bool whether the side changed during this commitment (at most once); given_up (M,)
    int64 an obstacle of a cluster whose route was dropped after both sides closed (no new route round it while it
    is sensed; −1: none); phase (M,) int64 the waypoint phase (2: backing out of the hull, 1: to the hull's
    corner, 0: along the shifted lane): 0 when the route starts, derived from where the robot stands when it
    stalls on the route, never increasing otherwise.

    Output: out (N + 1, M, 2) world-frame slot shifts (zero where no route); active (M,) bool.

    Returns:
        (new commitments, side changes, stalls on a route).
    """
    m = pose.shape[0]
    k = oc.shape[0]
    stages = out.shape[0]
    amin = np.empty(k)
    amax = np.empty(k)
    lmin = np.empty(k)
    lmax = np.empty(k)
    size = np.zeros(k, dtype=np.int64)
    open_lo = np.zeros(k, dtype=np.bool_)
    open_hi = np.zeros(k, dtype=np.bool_)
    commits = 0
    flips = 0
    stalls = 0
    for i in range(m):
        active[i] = False
        for l in range(stages):
            out[l, i, 0] = 0.0
            out[l, i, 1] = 0.0
        tx, ty = math.cos(ref_heading[i]), math.sin(ref_heading[i])
        nx, ny = -ty, tx
        sx, sy = slot[i, 0], slot[i, 1]
        ar = (pose[i, 0] - sx) * tx + (pose[i, 1] - sy) * ty        # the robot in the lane frame of its slot
        lr = (pose[i, 0] - sx) * nx + (pose[i, 1] - sy) * ny
        for r in range(k):
            size[r] = 0
        for t in range(k):
            r = label[i, t]
            if r < 0:
                continue
            a = (oc[t, 0] - sx) * tx + (oc[t, 1] - sy) * ty
            b = (oc[t, 0] - sx) * nx + (oc[t, 1] - sy) * ny
            rad = r_c[t]                    # hulls of the constraint circles (clearance added where used)
            if size[r] == 0:
                amin[r], amax[r], lmin[r], lmax[r] = a - rad, a + rad, b - rad, b + rad
            else:
                amin[r] = min(amin[r], a - rad)
                amax[r] = max(amax[r], a + rad)
                lmin[r] = min(lmin[r], b - rad)
                lmax[r] = max(lmax[r], b + rad)
            size[r] += 1
        # a cluster may go on beyond what the robot senses only through a disc whose constraint circle comes
        # within gap of the sensing boundary: the hull's side of such a disc is open (its end is not known)
        for r in range(k):
            open_lo[r] = False
            open_hi[r] = False
        for t in range(k):
            r = label[i, t]
            if r < 0:
                continue
            if math.hypot(oc[t, 0] - pose[i, 0], oc[t, 1] - pose[i, 1]) + r_c[t] + gap >= sense:
                b = (oc[t, 0] - sx) * nx + (oc[t, 1] - sy) * ny
                if b >= 0.5 * (lmin[r] + lmax[r]):
                    open_hi[r] = True
                else:
                    open_lo[r] = True
        # the cluster to pass: the committed one while it still lies ahead, else the nearest blocking one
        best = -1
        if commit[i] >= 0 and label[i, commit[i]] >= 0:
            r = label[i, commit[i]]
            if size[r] >= 2 and amax[r] + clearance > ar:
                best = r
        if best < 0:
            near = np.inf
            for r in range(k):
                if size[r] < 2 or amax[r] + clearance <= ar or amin[r] - clearance > max(ar, 0.0) + ahead:
                    continue
                lo, hi = lmin[r] - clearance, lmax[r] + clearance
                if (lo < 0.0 < hi) or (lo < lr < hi):
                    if amin[r] < near:
                        near = amin[r]
                        best = r
        if best < 0:
            commit[i] = -1
            count[i] = 0
            continue
        slow = pose[i, 3] * math.cos(pose[i, 2] - ref_heading[i]) < stall_speed
        count[i] = count[i] + 1 if slow else 0
        stalled = count[i] >= stall_steps
        if stalled:
            count[i] = 0
            stalls += 1
        a0, a1 = amin[best] - clearance, amax[best] + clearance
        up = _free_lane(lmax[best], 1.0, a0, a1, amin, amax, lmin, lmax, size, open_lo, open_hi, clearance, gap)
        down = _free_lane(lmin[best], -1.0, a0, a1, amin, amax, lmin, lmax, size, open_lo, open_hi, clearance, gap)
        fit_up = abs(up) <= max_shift
        fit_down = abs(down) <= max_shift
        ok_up = fit_up and not open_hi[best]
        ok_down = fit_down and not open_lo[best]
        fresh = commit[i] < 0 or label[i, commit[i]] != best
        if given_up[i] >= 0 and label[i, given_up[i]] < 0:
            given_up[i] = -1            # out of sight: a cluster met later is a new one
        if fresh and given_up[i] >= 0 and label[i, given_up[i]] == best:
            commit[i] = -1
            count[i] = 0
            continue
        if fresh:
            # the shorter side; while its end lies beyond what the robot senses, no route yet (it sees more as it
            # comes closer; a wall it never sees the end of is left to the barrier, the guard and the stall detour)
            cost_up = abs(up) + abs(up - lr) if fit_up else np.inf
            cost_down = abs(down) + abs(down - lr) if fit_down else np.inf
            pick = 1.0 if cost_up <= cost_down else -1.0
            if not ((pick > 0 and ok_up) or (pick < 0 and ok_down)):
                commit[i] = -1
                count[i] = 0
                continue
            side[i] = pick
            flipped[i] = False
            commit[i] = best
            phase[i] = 0
            commits += 1
        elif (side[i] > 0 and not ok_up) or (side[i] < 0 and not ok_down):
            other_ok = ok_down if side[i] > 0 else ok_up
            if flipped[i] or not other_ok:      # both sides closed: no route round this cluster again
                given_up[i] = commit[i]
                commit[i] = -1
                count[i] = 0
                continue
            side[i] = -side[i]          # the committed side closed (the hull grew past max_shift): the other,
            flipped[i] = True           # once per commitment
            flips += 1
        y = up if side[i] > 0 else down
        inside = a0 < ar < a1 and lmin[best] - clearance < lr < lmax[best] + clearance
        tol = 0.5 * clearance
        shadow = ar <= a0 and ((side[i] > 0 and lr < y - tol) or (side[i] < 0 and lr > y + tol))
        want = 2 if inside else (1 if shadow else 0)
        # the waypoints are the release of a robot that stalls on its route anyway (else it follows the lane)
        phase[i] = want if stalled else min(phase[i], want)
        active[i] = True
        if phase[i] == 0:
            for l in range(stages):
                prog = moved[l, 0] * tx + moved[l, 1] * ty
                x = max(_ramp(prog, a0, a1, span), _ramp(ar + prog, a0, a1, span))
                out[l, i, 0] = x * y * nx
                out[l, i, 1] = x * y * ny
        else:
            # a waypoint held still in the world: in front of the hull beside it (phase 1; a slot behind that
            # corner only moves sideways) or straight back from where the robot stands (phase 2)
            wa = min(0.0, a0 - clearance) if phase[i] == 1 else a0 - clearance
            wl = y if phase[i] == 1 else lr
            for l in range(stages):
                out[l, i, 0] = wa * tx + wl * nx - moved[l, 0]
                out[l, i, 1] = wa * ty + wl * ny - moved[l, 1]
    return commits, flips, stalls
