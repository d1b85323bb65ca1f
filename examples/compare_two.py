"""Run two registered controllers on the same seeded starts and print their metrics side by side.

    python examples/compare_two.py --controllers sldmpc,dmpc --seeds 3      # paper_sim, random starts 0-2
    python examples/compare_two.py --fast                                  # lqr vs cbf, 40 steps (the tests)

Both go through the one episode runner (``formation_env.runner.run_episode``) on the same env, start and
information, as ``sldmpc compare --controllers A,B --seeds 0-2`` does (which also writes results.csv,
results.md and plots).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

from formation_env.runner import run_episode  # noqa: E402

COLUMNS = ("collisions", "constraint_violations", "final_formation_error_m", "closed_loop_cost")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper_sim", help="built-in name or .toml file")
    parser.add_argument("--controllers", default="sldmpc,cbf", help="two registered names, comma-separated")
    parser.add_argument("--seeds", type=int, default=3, help="random starts 0..n-1 (default 3)")
    parser.add_argument("--fast", action="store_true", help="lqr vs cbf, one start, 40 steps")
    args = parser.parse_args(argv)

    names = ["lqr", "cbf"] if args.fast else args.controllers.split(",")
    seeds = range(1 if args.fast else args.seeds)
    print("| controller | seed | " + " | ".join(COLUMNS) + " |")
    print("|---|---|" + "---|" * len(COLUMNS))
    for name in names:
        for seed in seeds:
            m = run_episode(args.scenario, name, seed=seed, random_start=True,
                            steps=40 if args.fast else None).metrics
            print(f"| {name} | {seed} | " + " | ".join(f"{m[c]:.3g}" for c in COLUMNS) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
