"""The new user's check: stock SB3 PPO on the Gymnasium id, default hyper-parameters, one torch thread.

Runs ``PPO("MlpPolicy", gymnasium.make("formation_env/Formation-v0"), seed=0).learn(TIMESTEPS)`` and reports
its wall time, then the mean per-step raw stage cost (``info["stage_cost"]``, summed over robots) of the
deterministic trained policy against uniformly random actions, each averaged over every step of
``--episodes`` episodes (seeds 0..; paper_sim's start is fixed, so the seeds only change random actions).

Targets (issue 10): learn(30_000) in <= 5 min; trained per-step cost <= 1/2 of random's.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/sb3_out_of_box.py [--timesteps 30000] [--episodes 5]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

import formation_env  # noqa: E402
from formation_env.rl import RLConfig  # noqa: E402


def per_step_cost(env, act, episodes: int) -> tuple[float, float]:
    """Mean per-step stage cost over all steps of ``episodes`` episodes, and the mean episode length."""
    costs, lengths = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        env.action_space.seed(ep)
        n = 0
        while True:
            obs, _, term, trunc, info = env.step(act(obs))
            costs.append(info["stage_cost"])
            n += 1
            if term or trunc:
                break
        lengths.append(n)
    return float(np.mean(costs)), float(np.mean(lengths))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=30_000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-formation-error", type=float, default=None,
                    help="RLConfig.max_formation_error [m] (default: the id's default)")
    ap.add_argument("--cost-scale", type=float, default=None, help="RLConfig.cost_scale (default: the id's)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = {k: v for k, v in (("max_formation_error", args.max_formation_error), ("cost_scale", args.cost_scale))
           if v is not None}
    kw = {"rl": RLConfig(**cfg)} if cfg else {}
    t0 = time.perf_counter()
    model = PPO("MlpPolicy", gymnasium.make(formation_env.ENV_ID, **kw), seed=args.seed, device="cpu")
    model.learn(args.timesteps)
    wall = time.perf_counter() - t0
    env = gymnasium.make(formation_env.ENV_ID, **kw)
    trained, t_len = per_step_cost(env, lambda o: model.predict(o, deterministic=True)[0], args.episodes)
    rand, r_len = per_step_cost(env, lambda o: env.action_space.sample(), args.episodes)
    ok_t, ok_c = wall <= 300, trained * 2 <= rand
    print(f"RLConfig: {kw.get('rl', RLConfig())}")
    print(f"PPO('MlpPolicy', gymnasium.make(id), seed={args.seed}).learn({args.timesteps}): {wall:.1f} s wall "
          f"(target <= 300 s: {'met' if ok_t else 'MISSED'})")
    print(f"per-step stage cost: trained {trained:.1f} (episode length {t_len:.0f} steps), random {rand:.1f} "
          f"(episode length {r_len:.0f}); ratio {rand / trained:.2f}x (target >= 2x: {'met' if ok_c else 'MISSED'})")
    return 0 if ok_t and ok_c else 1


if __name__ == "__main__":
    raise SystemExit(main())
