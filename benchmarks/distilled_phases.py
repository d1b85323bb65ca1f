"""Where the frozen policies lose to the online learner and DMPC: the stage cost over time, split by phase.

    python benchmarks/distilled_phases.py --scenario paper_sim --policy P.npz --layouts 4 --cache runs/phases

On ``--layouts`` random starts with unseen obstacle layouts (generator ``--layout-seed``, by default not
``reproduce``'s 2024, so nothing here is tuned on its layouts), runs online SL-DMPC, u⁰ frozen, the distilled
policy and DMPC (cached in ``--cache``: it is slow), and prints each controller's J_cl split into the start
transient (before any robot reaches an obstacle's activation circle), the avoidance (until every robot is past
every obstacle) and the settle/cruise after. For the online learner it also prints, per phase, how much of its
input differs from u⁰'s at the same state (the residual the network must learn: mean squared, in units of the
input limits) and the share of that residual where the distilled policy's gate is closed (where π_θ cannot
act at all), for the gradient gate of format v1 and the margin gate of v2.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

import formation_env
from formation_env import registry
from formation_env.evaluation import rollout
from formation_env.metrics import obstacle_timing
from formation_env.runner import make_env
from sldmpc_agents import SLDMPCConfig
from sldmpc_agents.controller import SLDMPC
from sldmpc_agents.distill import _Labeller, frozen_config, frozen_controller
from sldmpc_agents.experiments import _unseen_obstacles
from sldmpc_agents.distill import PolicyNet
from sldmpc_agents.kernels.policy_net import GATE_GRADIENT, GATE_MARGIN

PHASES = ("start", "avoid", "after")


def stage_costs(traj) -> np.ndarray:
    """(K,) dt·Σ_i (‖e_i‖² + ‖u_i‖²) of every step (J_cl is their sum)."""
    e = np.asarray(traj.errors, float)[:-1]
    u = np.asarray(traj.actions, float)
    return traj.dt * ((e * e).sum(axis=(1, 2)) + (u * u).sum(axis=(1, 2)))


def phase_bounds(traj, model) -> tuple[int, int]:
    """(k_enter, k_clear): the first step any robot meets an obstacle, the step every robot is past all."""
    timing = obstacle_timing(traj, model)
    ent = [t["t_enter_s"] for t in timing if t["t_enter_s"] is not None]
    clr = [t["t_clear_s"] if t["t_clear_s"] is not None else model.num_steps * model.dt for t in timing
           if t["t_enter_s"] is not None]
    if not ent:
        return model.num_steps, model.num_steps
    return int(round(min(ent) / model.dt)), int(round(max(clr) / model.dt))


def split(c: np.ndarray, bounds: tuple[int, int]) -> list[float]:
    a, b = bounds
    return [float(c[:a].sum()), float(c[a:b].sum()), float(c[b:].sum())]


def dmpc_trajectory(scenario, seed, obst, cache: Path):
    path = cache / f"dmpc_{scenario}_{seed}.npz"
    if path.exists():
        d = np.load(path)
        return d["cost"], tuple(int(v) for v in d["bounds"])
    env = make_env(scenario, random_start=True, overrides={"obstacles": obst})
    ctrl = registry.build("dmpc", env, {"seed": seed}).controller
    traj = rollout(env, ctrl, seed=seed)
    cost, bounds = stage_costs(traj), phase_bounds(traj, env.model)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, cost=cost, bounds=np.array(bounds))
    return cost, bounds


def online_with_labels(scenario, seed, obst):
    """Online SL-DMPC's run, with u⁰ evaluated at every state it visits: (stage costs, bounds, gate (K, M),
    residual (K, M, 2) in units of u_max)."""
    env = make_env(scenario, random_start=True, overrides={"obstacles": obst})
    u0 = frozen_controller(env.model, frozen_config(), 1.0, None)
    expert = SLDMPC(env.model, SLDMPCConfig(), "online", seed=seed)
    lab = _Labeller(u0, expert, 1.0, np.random.default_rng(0))
    traj = rollout(env, lab, seed=seed)
    x = np.stack(lab.inputs)
    k, m = x.shape[:2]
    flat = x.reshape(k * m, -1)
    g = {name: replace(PolicyNet.zero(1), gate_mode=mode).gate_values(flat).reshape(k, m)
         for name, mode in (("gradient", GATE_GRADIENT), ("margin", GATE_MARGIN))}
    res = (np.stack(lab.labels) - np.stack(lab.base)) / np.asarray(env.model.u_max, float)
    return stage_costs(traj), phase_bounds(traj, env.model), g, res


def frozen_run(scenario, seed, obst, policy):
    env = make_env(scenario, random_start=True, overrides={"obstacles": obst})
    if policy is None:
        ctrl = frozen_controller(env.model, frozen_config(), 1.0, None)
    else:
        ctrl = SLDMPC.load(policy, env, mode="offline")
    traj = rollout(env, ctrl, seed=seed)
    return stage_costs(traj), phase_bounds(traj, env.model)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="paper_sim")
    ap.add_argument("--policy", action="append", default=[], help="a distilled policy (repeatable)")
    ap.add_argument("--layouts", type=int, default=4)
    ap.add_argument("--layout-seed", type=int, default=77)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--cache", default="runs/phases")
    ap.add_argument("--no-dmpc", action="store_true")
    args = ap.parse_args(argv)
    model = formation_env.parallel_env(args.scenario).model
    layouts = _unseen_obstacles(model, np.random.default_rng(args.layout_seed), args.layouts)
    names = ["online", "u0"] + [Path(p).stem for p in args.policy] + ([] if args.no_dmpc else ["dmpc"])
    table = {n: [] for n in names}
    resid = []
    for s, obst in enumerate(layouts):
        seed = args.first_seed + s
        c, b, g, res = online_with_labels(args.scenario, seed, obst)
        table["online"].append(split(c, b))
        r2 = (res ** 2).sum(axis=2)                        # (K, M)
        a, bb = b
        row = []
        for sl in (slice(0, a), slice(a, bb), slice(bb, None)):
            row.append([r2[sl].sum()] + [r2[sl][gk[sl] < lim].sum() for gk in g.values() for lim in (1e-12, 0.5)])
        resid.append(row)
        c, b = frozen_run(args.scenario, seed, obst, None)
        table["u0"].append(split(c, b))
        for p in args.policy:
            c, b = frozen_run(args.scenario, seed, obst, p)
            table[Path(p).stem].append(split(c, b))
        if not args.no_dmpc:
            c, b = dmpc_trajectory(args.scenario, seed, obst, Path(args.cache))
            table["dmpc"].append(split(c, b))
        print(f"layout {s} (seed {seed}): " + "; ".join(
            f"{n} {sum(table[n][-1]):.1f} [{', '.join(f'{v:.1f}' for v in table[n][-1])}]" for n in names), flush=True)
    print(f"\nmean J_cl by phase over {len(layouts)} layouts of {args.scenario} (start transient | avoidance | after):")
    print("| controller | start | avoid | after | total |")
    print("|---|---|---|---|---|")
    for n in names:
        a = np.mean(table[n], axis=0)
        print(f"| {n} | {a[0]:.1f} | {a[1]:.1f} | {a[2]:.1f} | {a.sum():.1f} |")
    r = np.array(resid)       # (L, 3 phases, 5)
    print("\nonline learner's input minus u⁰'s at the same state, Σ‖Δu/u_max‖² over robot-steps, by phase, and "
          "its share where a gate is closed (g = 0) or mostly closed (g < 0.5):")
    print("| phase | residual | gradient gate (v1): closed | < 0.5 | margin gate: closed | < 0.5 |")
    print("|---|---|---|---|---|---|")
    for i, ph in enumerate(PHASES):
        tot = max(r[:, i, 0].sum(), 1e-12)
        print(f"| {ph} | {tot:.1f} | " + " | ".join(f"{r[:, i, j].sum() / tot:.1%}" for j in range(1, 5)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
