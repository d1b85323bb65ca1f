"""Frozen SL-DMPC policies on held-out obstacle layouts and starts: the randomised check behind D1-D3.

``sldmpc reproduce`` deploys its trained policies on 10 layouts from one generator seed; a policy (or a default)
chosen on those layouts is judged on them too. This script draws another set — the same generator
(``experiments._unseen_obstacles``: 1-2 obstacles of radius 0.2-0.4 m on random lanes, half exactly on a robot's
slot path) with another seed, and random starts from another seed range — and deploys, frozen (no learning, no
guard), each given policy file and u⁰, printing collisions, constraint violations, the formation error during
avoidance (AC12's measure), the final formation error and J_cl per controller.

    python benchmarks/heldout_deploy.py --scenario paper_sim --policy runs/reproduce/paper_sim_policy.npz \
        [--layout-seed 7] [--start-offset 100] [--runs 20] [--workers 2] [--config '{"barrier_heading": "error"}'] \
        [--radius 0.15]

``--radius`` gives every obstacle that radius [m] (e.g. one outside ``train_offline``'s 0.1-0.6 m).

``--config`` sets SLDMPCConfig fields of u⁰ (a policy file carries its own).
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from sldmpc_agents.experiments import _unseen_obstacles, run_episode  # noqa: E402


def _run(job):
    scenario, seed, config, policy, obstacles = job
    r = run_episode(scenario, seed, config, "offline", policy, {"obstacles": obstacles})
    return {k: r[k] for k in ("collisions", "obstacle_collisions", "robot_collisions", "final_formation_error_m",
                              "closed_loop_cost", "min_obstacle_distance_m", "min_robot_distance_m",
                              "constraint_violations", "max_formation_error_during_avoidance_m")}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper_sim")
    ap.add_argument("--policy", action="append", default=[], help="a policy file (repeatable)")
    ap.add_argument("--layout-seed", type=int, default=7, help="obstacle-layout generator seed (reproduce: 2024)")
    ap.add_argument("--start-offset", type=int, default=100, help="random starts are seeds offset..offset+runs-1")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", type=json.loads, default={}, help="SLDMPCConfig fields for u⁰, as JSON")
    ap.add_argument("--radius", type=float, default=None, help="every obstacle's radius [m] (default: as drawn)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    if args.radius is not None and not 0 < args.radius <= 5:
        ap.error(f"--radius must be in (0, 5] m, got {args.radius}")
    layouts = _unseen_obstacles(formation_env.parallel_env(args.scenario).model,
                                np.random.default_rng(args.layout_seed), args.runs)
    if args.radius is not None:
        layouts = [[(x, y, args.radius) for x, y, _ in layout] for layout in layouts]
    rows = {}
    # (--workers 1: in this process, no pool)
    with ProcessPoolExecutor(args.workers) if args.workers > 1 else contextlib.nullcontext() as pool:
        for name, policy, cfg in [("u0, frozen", None, args.config)] + [(p, p, {}) for p in args.policy]:
            jobs = [(args.scenario, args.start_offset + s, cfg, policy, layouts[s]) for s in range(args.runs)]
            rows[name] = list((pool.map if pool is not None else map)(_run, jobs))
    print(f"{args.scenario}: {args.runs} frozen runs, layouts of generator seed {args.layout_seed}"
          f"{'' if args.radius is None else f' (every obstacle of radius {args.radius:g} m)'}, random starts "
          f"{args.start_offset}-{args.start_offset + args.runs - 1}\n")
    print("| controller | collisions [robot-steps] | runs with contact | obstacle / robot | violations [robot-steps] "
          "| min obstacle distance [m] | min robot distance [m] | max ε_p during avoidance [m] | final ε_p worst [m] "
          "| runs with final ε_p > 0.10 m | J_cl mean |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, rs in rows.items():
        c = np.array([r["collisions"] for r in rs], dtype=float)
        eps = np.array([r["final_formation_error_m"] for r in rs], dtype=float)
        print(f"| {name} | {int(c.sum())} | {int((c > 0).sum())} | "
              f"{sum(r['obstacle_collisions'] for r in rs)} / {sum(r['robot_collisions'] for r in rs)} | "
              f"{sum(r['constraint_violations'] for r in rs)} | "
              f"{min(r['min_obstacle_distance_m'] or np.inf for r in rs):.3f} | "
              f"{min(r['min_robot_distance_m'] for r in rs):.3f} | "
              f"{max(r['max_formation_error_during_avoidance_m'] or 0.0 for r in rs):.3f} | "
              f"{eps.max():.3f} | {int((eps > 0.10).sum())} | {np.mean([r['closed_loop_cost'] for r in rs]):.1f} |")


if __name__ == "__main__":
    main()
