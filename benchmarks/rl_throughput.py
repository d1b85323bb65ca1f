"""Training throughput (robot-steps/s, one torch thread) of the RL pipeline, side by side in one process.

Three figures, interleaved over ``--repeats`` (medians):

1. the native vector env alone (zero actions) at K = 16, 64, 128, 256 copies of ``paper_sim``: which batch is fastest;
2. the compact PPO loop of :mod:`baselines.marl_ppo` (IPPO and MAPPO-Lagrangian), K copies, n_steps 64, 5 epochs,
   minibatch 1024: rollout + update;
3. stock SB3 PPO through :class:`baselines.sb3_vec_env.NativeVecEnv` (``per_robot=True``) with the same K,
   n_steps, epochs, minibatch and ReLU layers: SB3's ``learn`` over the same number of robot-steps.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/rl_throughput.py --copies 64 --updates 2 --repeats 3
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def env_rate(k: int, steps: int = 100) -> float:
    from formation_env.vector_env import FormationVectorEnv

    vec = FormationVectorEnv(k, "paper_sim", initial={"kind": "random"})
    vec.reset(seed=0)
    a = np.zeros((k, 2 * vec.model.num_robots), np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        vec.step(a)
    return k * vec.model.num_robots * steps / (time.perf_counter() - t0)


def loop_rate(algo: str, k: int, updates: int) -> float:
    from baselines.marl_ppo import PPOConfig, Trainer

    with tempfile.TemporaryDirectory() as tmp:
        per = 64 * k * 8
        cfg = PPOConfig(algo=algo, num_envs=k, n_steps=64, epochs=5, minibatch_size=1024,
                        total_robot_steps=per * updates, curriculum=(("obstacles/random", 1.0),),
                        checkpoint_every=10_000)
        tr = Trainer(cfg, tmp, tensorboard=False)
        t0 = time.perf_counter()
        while tr.steps < cfg.total_robot_steps:
            tr._update(tr._rollout())
            tr.steps += tr.rollout_steps
        return tr.steps / (time.perf_counter() - t0)


def sb3_rate(k: int, updates: int) -> float:
    from stable_baselines3 import PPO

    from baselines.sb3_vec_env import NativeVecEnv

    venv = NativeVecEnv(per_robot=True, num_copies=k, scenario="paper_sim", initial={"kind": "random"})
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=1024, n_epochs=5, seed=0, device="cpu",
                policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.ReLU})
    n = 64 * venv.num_envs * updates
    t0 = time.perf_counter()
    model.learn(total_timesteps=n)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=64)
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = {k: [] for k in (16, 64, 128, 256)}
    runs: dict[str, list[float]] = {"marl_ppo ippo": [], "marl_ppo mappo-lag": [], "sb3 PPO (NativeVecEnv)": []}
    for _ in range(args.repeats):
        for k in env:
            env[k].append(env_rate(k))
        runs["marl_ppo ippo"].append(loop_rate("ippo", args.copies, args.updates))
        runs["marl_ppo mappo-lag"].append(loop_rate("mappo-lag", args.copies, args.updates))
        runs["sb3 PPO (NativeVecEnv)"].append(sb3_rate(args.copies, args.updates))
    print(f"vector env alone (paper_sim, random starts, zero actions), median of {args.repeats}:")
    for k, v in env.items():
        print(f"  K = {k:4d}: {statistics.median(v):10.0f} robot-steps/s")
    print(f"training, K = {args.copies} copies x 8 robots, n_steps 64, 5 epochs, minibatch 1024, "
          f"{args.updates} updates, median of {args.repeats}:")
    for name, v in runs.items():
        print(f"  {name:28s}: {statistics.median(v):10.0f} robot-steps/s  (runs: {', '.join(f'{x:.0f}' for x in v)})")
    sb3 = statistics.median(runs["sb3 PPO (NativeVecEnv)"])
    print(f"  marl_ppo ippo / sb3: {statistics.median(runs['marl_ppo ippo']) / sb3:.2f}x")


if __name__ == "__main__":
    main()
