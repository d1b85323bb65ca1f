"""Record the env's step outputs on fixed scenarios and actions into ``tests/env/data/env_reference.npz``.

The stored file is the regression oracle of ``tests/env/test_env_reference.py``: it was written by the numpy
implementation of the env's per-step numerics (before the Numba kernels, issue 24) and the compiled kernels
must reproduce it. Rerun this script only when the env's dynamics, sensing or costs change on purpose (and
bump the env id's version then).

Usage::

    python tests/env/record_env_reference.py            # rewrites tests/env/data/env_reference.npz
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

import formation_env
from formation_env import FormationEnv, make_scenario

DATA = pathlib.Path(__file__).with_name("data") / "env_reference.npz"
INFO_KEYS = ("cost", "collision", "obstacle_clearance", "robot_distance", "formation_error", "error")


def cases() -> dict[str, tuple[formation_env.Scenario, int, int]]:
    """name -> (scenario, steps, seed): each family of the env's per-step code paths once.

    paper_sim (fixed start, euler); paper_real (uniform 0-2 step delays, noise, rk4); the same with fixed
    delays and burst drops; a slot reference on an arc with obstacles (semi_implicit); 64 robots on a knn graph
    (the dense pair path); 300 robots (the KD-tree path, grouped by lexsort); 1,100 robots in a tight
    formation (the KD-tree path with more than 8,000 sensed pairs: the CSR grouping).
    """
    arc = make_scenario(6, reference={"kind": "arc", "start": (0.0, 0.0, 0.3), "speed": 1.0, "yaw_rate": 0.25},
                        obstacles=[(4.0, 2.5, 0.4), (1.0, 4.0, 0.3), (6.0, 6.0, 0.5)], integrator="semi_implicit",
                        duration=10.0)
    drops = formation_env.load_scenario("paper_real").replace(
        imperfections={"delay_max": 0, "delay": {"kind": "fixed", "steps": 1}, "drop_prob": 0.3, "drop_burst": 2,
                       "noise_std": (0.02, 0.01, 0.02)})
    return {
        "paper_sim": (formation_env.load_scenario("paper_sim"), 50, 0),
        "paper_real": (formation_env.load_scenario("paper_real"), 50, 1),
        "real_drops": (drops, 50, 2),
        "arc_slot": (arc, 50, 3),
        "knn64": (make_scenario(64, columns=8, graph="knn", obstacles=[(0.0, 3.0, 0.5), (4.0, -2.0, 0.8)]), 30, 4),
        "kd300": (make_scenario(300, columns=20, graph="knn", lateral_spacing=0.9, longitudinal_spacing=0.8,
                                obstacles=[(2.0, 3.0, 0.5)],
                                initial={"kind": "random", "min_robot_distance": 0.3, "min_obstacle_distance": 0.5}),
                  4, 5),
        "kd1100": (make_scenario(1100, columns=40, graph="knn", lateral_spacing=0.7, longitudinal_spacing=0.7,
                                 initial={"kind": "random", "min_robot_distance": 0.3}), 2, 6),
    }


def actions(env: FormationEnv, steps: int, seed: int) -> np.ndarray:
    """(steps, M, 2) uniform inputs in 1.2 x the bounds (so that saturation is exercised)."""
    u_max = env.model.u_max
    return np.random.default_rng(seed).uniform(-1.2 * u_max, 1.2 * u_max, (steps, env.model.num_robots, 2))


def run(scn: formation_env.Scenario, steps: int, seed: int) -> dict[str, np.ndarray]:
    """Reset with ``seed`` and step the array API with :func:`actions`; every output stacked over steps."""
    env = FormationEnv(scn)
    acts = actions(env, steps, seed)
    obs, info = env.reset_arrays(seed=seed)
    out = {"obs": [obs], **{k: [info[k]] for k in INFO_KEYS}, "reward": [], "term": [], "trunc": []}
    for a in acts:
        obs, rew, cost, term, trunc, info = env.step_arrays(a)
        assert cost is info["cost"]
        out["obs"].append(obs)
        out["reward"].append(rew)
        out["term"].append(term)
        out["trunc"].append(trunc)
        for k in INFO_KEYS:
            out[k].append(info[k])
        if term or trunc:
            break
    return {k: np.array(v) for k, v in out.items()}


VECTOR_KEYS = ("cost", "collision", "formation_error", "stage_cost", "robot_cost", "robot_stage_cost")


def run_vector(steps: int = 40, seed: int = 7) -> dict[str, np.ndarray]:
    """:class:`FormationVectorEnv` with 4 copies of paper_sim from random starts: its outputs over ``steps``."""
    from formation_env.vector_env import FormationVectorEnv
    vec = FormationVectorEnv(4, "paper_sim", initial={"kind": "random"})
    acts = np.random.default_rng(seed).uniform(-1.2, 1.2, (steps, *vec.action_space.shape))
    obs, _ = vec.reset(seed=seed)
    out = {"obs": [obs], "reward": [], "term": [], "trunc": [], **{k: [] for k in VECTOR_KEYS}}
    for a in acts:
        obs, rew, term, trunc, info = vec.step(a)
        for key, val in (("obs", obs), ("reward", rew), ("term", term), ("trunc", trunc)):
            out[key].append(val)
        for k in VECTOR_KEYS:
            out[k].append(info[k])
    return {k: np.array(v) for k, v in out.items()}


def main() -> int:
    DATA.parent.mkdir(exist_ok=True)
    store = {}
    for name, (scn, steps, seed) in cases().items():
        rec = run(scn, steps, seed)
        print(f"{name}: M = {rec['obs'].shape[1]}, {len(rec['reward'])} steps, cost sum {rec['cost'].sum():.0f}, "
              f"collisions {int(rec['collision'].sum())}")
        store.update({f"{name}/{k}": v for k, v in rec.items()})
    store.update({f"vector/{k}": v for k, v in run_vector().items()})
    np.savez_compressed(DATA, **store)
    print(f"wrote {DATA} ({DATA.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
