"""Issue 26's ``wall6`` reproducer over seeds: final ε_p, the longest stall, collisions and the robots left behind.

Five obstacles form a wall whose gaps are narrower than a robot plus both constraint margins; six robots with
random starts and delayed messages must go round it (``formation_env.make_scenario`` as in the issue). Targets:
0 collisions, final ε_p ≤ 0.10 m and no stall longer than 3 s in every run.

    OMP_NUM_THREADS=1 python benchmarks/wall6.py --seeds 0-9 [--controller sldmpc]
"""

from __future__ import annotations

import argparse
import time

import formation_env
from formation_env.runner import run_episode

WALL6 = [(15.82, 0.7, 0.6), (17.59, 1.21, 0.25), (15.87, 1.04, 0.35), (21.55, 0.9, 0.35), (15.61, -0.82, 0.5)]


def wall6_scenario(duration: float = 70.0):
    """The issue's reproducer scenario (6 robots, the paper graph, delays up to 2 steps)."""
    return formation_env.make_scenario(num_robots=6, name="wall6", graph="paper", obstacles=WALL6,
                                       reference={"kind": "line", "start": [-8.0, 1.0, 0.0], "speed": 0.7},
                                       initial={"kind": "random"}, duration=duration,
                                       imperfections={"delay_max": 2})


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--controller", default="sldmpc")
    args = ap.parse_args()
    scn = wall6_scenario()
    print(f"{'seed':>4} {'final_eps_p_m':>13} {'max_stall_s':>11} {'collisions':>10} {'violations':>10} "
          f"{'far_at_end':>10} {'J_cl':>7} {'wall_s':>6}")
    worst = {"eps": 0.0, "stall": 0.0, "coll": 0}
    for seed in _seeds(args.seeds):
        t0 = time.perf_counter()
        m = run_episode(scn, args.controller, seed=seed).metrics
        eps, stall, coll = m["final_formation_error_m"], m["max_stall_s"], m["collisions"]
        worst = {"eps": max(worst["eps"], eps), "stall": max(worst["stall"], stall), "coll": worst["coll"] + coll}
        print(f"{seed:>4} {eps:>13.4f} {stall:>11.1f} {coll:>10} {m['constraint_violations']:>10} "
              f"{m['robots_far_at_end']:>10} {m['closed_loop_cost']:>7.1f} {time.perf_counter() - t0:>6.1f}",
              flush=True)
    print(f"worst: final eps_p {worst['eps']:.3f} m, longest stall {worst['stall']:.1f} s, "
          f"collisions {worst['coll']} (targets: <= 0.10 m, <= 3 s, 0)")


if __name__ == "__main__":
    main()
