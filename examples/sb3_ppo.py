"""Train stock Stable-Baselines3 PPO on the Gymnasium id and compare it with random actions.

    python examples/sb3_ppo.py                 # learn(30_000) on paper_sim, about a minute on one core
    python examples/sb3_ppo.py --fast          # learn(256), one short evaluation (what the tests run)

``gymnasium.make("formation_env/Formation-v0")`` is the centralised RL view: float32 actions in [-1, 1],
bounded float32 observations, rewards in [0, 1]; ``info["stage_cost"]`` is the summed stage cost of eq. 5.
``benchmarks/sb3_out_of_box.py`` is the measured version of this script.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

import formation_env  # noqa: E402,F401  (registers the ids)


def mean_stage_cost(env, act, episodes: int, max_steps: int | None) -> float:
    """Mean per-step ``info["stage_cost"]`` of ``act(obs) -> action`` over seeded episodes 0..episodes-1."""
    costs = []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        for _ in range(max_steps or 10**9):
            obs, _, terminated, truncated, info = env.step(act(obs))
            costs.append(info["stage_cost"])
            if terminated or truncated:
                break
    return float(np.mean(costs))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper_sim", help="built-in name or .toml file")
    parser.add_argument("--timesteps", type=int, default=30_000, help="PPO budget in env steps (default 30000)")
    parser.add_argument("--fast", action="store_true", help="256 steps of learning, a 50-step evaluation")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)        # small MLPs: torch's thread pool costs more than it saves
    env = gymnasium.make(formation_env.ENV_ID, scenario=args.scenario)
    if args.fast:
        model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0).learn(256)
    else:
        model = PPO("MlpPolicy", env, seed=0).learn(args.timesteps)
    episodes, steps = (1, 50) if args.fast else (5, None)
    trained = mean_stage_cost(env, lambda o: model.predict(o, deterministic=True)[0], episodes, steps)
    rng = np.random.default_rng(0)
    random = mean_stage_cost(env, lambda o: rng.uniform(-1, 1, env.action_space.shape).astype(np.float32),
                             episodes, steps)
    print(f"mean stage cost per step: trained PPO {trained:.1f}, random actions {random:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
