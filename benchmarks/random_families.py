"""A randomised check beyond the paper's scenarios: SL-DMPC (descent learner) against its initial policy u⁰ behind
the same guard on random formations, references, obstacles and message imperfections.

Each trial draws M ∈ {3, 5, 8, 12} (one file below 4 robots, else two), a straight reference at 0.6-1.3 m/s or
an arc (0.6-1.0 m/s, |ω| 0.03-0.06 rad/s), 1-3 obstacles of radius 0.25-0.45 m on random lanes, a seeded random
start, and in 30% of trials 0-2 step message delays with measurement noise; both controllers run the same
episode. Prints one row per trial and a summary (collisions, final formation error, J_cl).

    python benchmarks/random_families.py [--trials 12] [--seed 1000] [--duration 30] [--config '{"stage_features": false}']
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402
from formation_env.metrics import episode_metrics  # noqa: E402
from formation_env.randomization import random_lane_obstacles  # noqa: E402
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig  # noqa: E402


def draw(rng: np.random.Generator, duration: float):
    """One random scenario and its start seed."""
    m = int(rng.choice([3, 5, 8, 12]))
    if rng.random() < 0.6:
        ref = {"kind": "line", "speed": float(rng.uniform(0.6, 1.3))}
    else:
        ref = {"kind": "arc", "speed": float(rng.uniform(0.6, 1.0)),
               "yaw_rate": float(rng.choice([-1, 1]) * rng.uniform(0.03, 0.06))}
    extra = {"imperfections": {"delay_max": 2, "noise_std": [0.01, 0.005, 0.01]}} if rng.random() < 0.3 else {}
    base = formation_env.make_scenario(m, columns=2 if m > 3 else 1, reference=ref, duration=duration, **extra)
    obst = random_lane_obstacles(formation_env.parallel_env(base).model, rng, count=(1, 3),
                                 radius=float(rng.uniform(0.25, 0.45)))
    label = f"M={m:2d} {ref['kind']:4s} v={ref['speed']:.2f} delays={'yes' if extra else 'no ':3s} obstacles={len(obst)}"
    return base, obst, int(rng.integers(1000)), label


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--config", default="{}", help="SLDMPCConfig fields of the learner, as JSON")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    controllers = {"sldmpc": SLDMPCConfig(**json.loads(args.config)), "sldmpc-u0": SLDMPCConfig(learner="none")}
    res = {name: [] for name in controllers}
    print("| scenario | " + " | ".join(f"{n}: J_cl / collisions / final ε_p [m]" for n in controllers) + " |")
    print("|---|" + "---|" * len(controllers))
    for _ in range(args.trials):
        base, obst, seed, label = draw(rng, args.duration)
        cells = []
        for name, cfg in controllers.items():
            env = formation_env.parallel_env(base, obstacles=obst)
            traj = rollout(env, SLDMPC.from_env(env, cfg), seed=seed)
            met = episode_metrics(traj, env.model, scenario="random", controller=name, mode="online", seed=seed)
            res[name].append(met)
            cells.append(f"{met['closed_loop_cost']:.1f} / {met['collisions']} / {met['final_formation_error_m']:.3f}")
        print(f"| {label} | " + " | ".join(cells) + " |", flush=True)
    a, b = res["sldmpc"], res["sldmpc-u0"]
    print()
    for name, rs in res.items():
        print(f"{name}: collisions {sum(r['collisions'] for r in rs)}, final ε_p ≤ 0.10 m in "
              f"{sum(r['final_formation_error_m'] <= 0.10 for r in rs)}/{len(rs)}, median J_cl "
              f"{np.median([r['closed_loop_cost'] for r in rs]):.1f}")
    print(f"sldmpc lower J_cl than u⁰ in {sum(x['closed_loop_cost'] < y['closed_loop_cost'] for x, y in zip(a, b))}"
          f"/{len(a)}; lower final ε_p in "
          f"{sum(x['final_formation_error_m'] < y['final_formation_error_m'] for x, y in zip(a, b))}/{len(a)}")


if __name__ == "__main__":
    main()
