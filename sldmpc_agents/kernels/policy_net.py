"""The distilled policy's network, compiled: its inputs from what each robot observes, and its output.

The distilled explicit policy (:mod:`sldmpc_agents.distill`) is ``u_i = sat(u⁰_i + π_θ(f_i))``, with
u⁰_i = sat(W_aᵀ σ_a + L̂ ∇B_i) the initial policy's input (the LQR term and the barrier term that keep the
paper's safety structure) and π_θ one tanh hidden layer shared by every robot:

    π_θ(f) = g(f) · ( W₂ᵀ tanh(W₁ᵀ (f − m) / s + b₁) + b₂ ),
    g(f) = min(1, GATE_GAIN · (a_obs + a_rob)) · clip((ς_i − s_lo) / (s_hi − s_lo), 0, 1)

The gate g closes (i) where no obstacle or robot is within feature range, via the activations a of the relative
features (where the online learner runs u⁰ too, ``SLDMPCConfig.learn_near_constraints``), so the policy is u⁰
exactly in cruise and a network error cannot drift the formation where nothing is to be avoided; and (ii) as the
robot's smallest constraint margin ς_i (the normalised margin s of the barrier, 0 on a constraint, 1 on its
activation circle) falls from s_hi to s_lo (:data:`MARGIN_GATE`), so that close to a constraint the barrier
term of u⁰ acts alone, as in the frozen u⁰ that never collides: the network shapes the approach, the barrier
keeps the robot out. Policies of format ``sldmpc-distilled-v1`` closed the gate by the barrier gradient instead,
(1 − max_a |tanh(∇B_i)_a|) (:data:`GATE_GRADIENT`); that gradient is large wherever the look-ahead point meets an
obstacle's activation circle, far from the constraint, and shut the network out of most of the avoidance, where
the online learner's input differs from u⁰'s (docs/sldmpc.md, "Where the frozen policy lost").

The inputs f_i (:data:`NUM_INPUTS`) are body-frame quantities robot i has: its own squashed error
tanh(x_i / s_x) (4), the mean of its in-neighbours' (4, zero without any: a size-free summary), the relative
obstacle and robot features φ_i (10), the squashed barrier gradient tanh(∇_x B_i) (4), tanh of its own speed,
its pinning s_i and η_i / (1 + η_i) (its place in the graph), and its margin ς_i clipped to [−1, 1]. A
policy of format v1 reads the first :data:`V1_INPUTS` of them.
"""

from __future__ import annotations

import math

import numpy as np

from . import jit

__all__ = ["GATE_GAIN", "GATE_GRADIENT", "GATE_KINDS", "GATE_MARGIN", "INPUT_NAMES", "MARGIN_GATE", "NUM_INPUTS",
           "V1_INPUTS", "gate", "net_forward", "policy_inputs"]

INPUT_NAMES = ("e_x", "e_y", "e_theta", "e_v", "nbr_e_x", "nbr_e_y", "nbr_e_theta", "nbr_e_v",
               "obs_a", "obs_bx", "obs_by", "obs_bxby", "obs_bx2", "rob_a", "rob_bx", "rob_by", "rob_bxby", "rob_bx2",
               "dB_x", "dB_y", "dB_theta", "dB_v", "speed", "pinned", "eta", "margin")
"""The inputs f_i in order (recorded in a policy file: a policy refuses a scenario without one of them)."""
NUM_INPUTS = len(INPUT_NAMES)
V1_INPUTS = 25
"""How many of the inputs a policy of format ``sldmpc-distilled-v1`` reads (all but the margin)."""
GATE_GAIN = 10.0
"""Slope of the gate g (module docstring): fully open from a summed feature activation of 0.1."""
GATE_GRADIENT = 0
"""Gate mode: the fade near constraints by the barrier gradient (format v1)."""
GATE_MARGIN = 1
"""Gate mode: the fade near constraints by the margin ς_i (format v2)."""
GATE_KINDS = ("gradient", "margin")
"""The gates' names in a policy file's ``meta["gate"]["kind"]``, indexed by mode."""
MARGIN_GATE = (0.1, 0.3)
"""(s_lo, s_hi) of the margin fade: closed at s_lo, open from s_hi. s_lo is 0.16 m outside a 0.6 m constraint circle
of an obstacle (activation radius 1 m larger), and 0.12 m outside the robots' (0.5 m, activation 0.9 m; their
margin counts less the guard's buffer, ``SLDMPCConfig.guard_robot_buffer``)."""
_GATE_A = (8, 13)    # the inputs a_obs and a_rob
_GATE_DB = 18        # the first of the inputs tanh(∇B)
_MARGIN = 25         # the input ς_i


@jit
def gate(inputs: np.ndarray, mode: int, s_lo: float, s_hi: float, out: np.ndarray) -> None:
    """The gate g (M,) of every robot's inputs (M, D) (module docstring), written into ``out``.

    Args:
        mode: :data:`GATE_MARGIN` (fade from margin ``s_hi`` down to ``s_lo``) or :data:`GATE_GRADIENT` (v1).
    """
    for i in range(inputs.shape[0]):
        near = min(1.0, GATE_GAIN * (inputs[i, _GATE_A[0]] + inputs[i, _GATE_A[1]]))
        if mode == GATE_GRADIENT:
            push = 0.0
            for a in range(_GATE_DB, _GATE_DB + 4):
                push = max(push, abs(inputs[i, a]))
            out[i] = near * (1.0 - push)
        else:
            out[i] = near * min(1.0, max(0.0, (inputs[i, _MARGIN] - s_lo) / (s_hi - s_lo)))


@jit
def policy_inputs(error: np.ndarray, pose: np.ndarray, neighbor_index: np.ndarray, grad_x: np.ndarray,
                  features: np.ndarray, pinning: np.ndarray, eta: np.ndarray, min_s: np.ndarray, scale_x: float,
                  out: np.ndarray) -> None:
    """Every robot's network inputs f (M, :data:`NUM_INPUTS`), written into ``out``.

    Args:
        error: (M, 4) errors x_i. pose: (M, 4) measured poses (the speed is read). neighbor_index: (M, H)
            in-neighbours (−1: padding). grad_x: (M, 4) ∇_x B_i. features: (M, 10) relative features φ_i.
        pinning, eta: (M,) s_i and η_i. min_s: (M,) the smallest constraint margins (inf: none). scale_x: s_x.
    """
    m = error.shape[0]
    h = neighbor_index.shape[1]
    z = np.empty((m, 4))
    for j in range(m):
        for a in range(4):
            z[j, a] = math.tanh(error[j, a] / scale_x)
    for i in range(m):
        count = 0
        for a in range(4):
            out[i, a] = z[i, a]
            out[i, 4 + a] = 0.0
        for s in range(h):
            j = neighbor_index[i, s]
            if j >= 0:
                count += 1
                for a in range(4):
                    out[i, 4 + a] += z[j, a]
        if count > 0:
            for a in range(4):
                out[i, 4 + a] /= count
        for f in range(10):
            out[i, 8 + f] = features[i, f]
        for a in range(4):
            out[i, 18 + a] = math.tanh(grad_x[i, a])
        out[i, 22] = math.tanh(pose[i, 3])
        out[i, 23] = pinning[i]
        out[i, 24] = eta[i] / (1.0 + eta[i])
        out[i, 25] = min(1.0, max(-1.0, min_s[i]))


@jit
def net_forward(inputs: np.ndarray, mean: np.ndarray, std: np.ndarray, w1: np.ndarray, b1: np.ndarray,
                w2: np.ndarray, b2: np.ndarray, gate_mode: int, s_lo: float, s_hi: float, out: np.ndarray) -> None:
    """π_θ of every robot, gated (see the module docstring), added into ``out`` (M, 2).

    Args:
        inputs: (M, :data:`NUM_INPUTS`) f. mean, std: (D,) the input standardisation (the network reads the first
            D inputs). w1: (D, H), b1: (H,), w2: (H, 2), b2: (2,). gate_mode, s_lo, s_hi: the gate (:func:`gate`).
    """
    m = inputs.shape[0]
    d = mean.shape[0]
    nh = w1.shape[1]
    f = np.empty(d)
    g = np.empty(m)
    gate(inputs, gate_mode, s_lo, s_hi, g)
    for i in range(m):
        if g[i] <= 0.0:
            continue
        for k in range(d):
            f[k] = (inputs[i, k] - mean[k]) / std[k]
        o0 = b2[0]
        o1 = b2[1]
        for j in range(nh):
            acc = b1[j]
            for k in range(d):
                acc += f[k] * w1[k, j]
            t = math.tanh(acc)
            o0 += t * w2[j, 0]
            o1 += t * w2[j, 1]
        out[i, 0] += g[i] * o0
        out[i, 1] += g[i] * o1
