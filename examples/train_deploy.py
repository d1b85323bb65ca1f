"""Train an SL-DMPC policy offline, save it, load it frozen and deploy it on a seeded start.

    python examples/train_deploy.py --out runs/example_policy.npz           # 20 episodes on paper_real
    python examples/train_deploy.py --fast --out /tmp/policy.npz            # smoke run (what the tests run)

The same as ``sldmpc train --scenario paper_real --episodes 20 --out P.npz`` followed by
``sldmpc run --scenario paper_real --policy P.npz --out runs/real``. ``--fast`` trains one 2-second episode
without the validation check and deploys for 2 seconds: it exercises the whole path, it does not make a
useful policy.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import formation_env  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402
from formation_env.metrics import episode_metrics  # noqa: E402
from sldmpc_agents.controller import SLDMPC, train_offline  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper_real", help="built-in name or .toml file")
    parser.add_argument("--episodes", type=int, default=20, help="training episodes (default 20)")
    parser.add_argument("--out", default="runs/example_policy.npz", help="policy file to write (.npz)")
    parser.add_argument("--fast", action="store_true", help="one short episode, no validation (a smoke run)")
    args = parser.parse_args(argv)

    scenario = formation_env.load_scenario(args.scenario)
    settings = {}
    if args.fast:
        scenario = scenario.replace(duration=2.0)
        settings = {"validation_episodes": 0, "gain_search": 0}
    trained = train_offline(scenario, episodes=1 if args.fast else args.episodes, seed=0, progress=False,
                            **settings)
    path = trained.save(args.out)                          # writes the .npz and its .json header

    env = formation_env.parallel_env(scenario)
    frozen = SLDMPC.load(path, env, mode="offline")        # mode="shielded": behind the one-rollout shield
    traj = rollout(env, frozen, seed=1)
    m = episode_metrics(traj, env.model, scenario=scenario.name, controller="sldmpc-deployed", mode="offline",
                        seed=1)
    print(f"wrote {path}; deployed frozen on seed 1: collisions {m['collisions']}, "
          f"final formation error {m['final_formation_error_m']:.3f} m, J_cl {m['closed_loop_cost']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
