"""Native vector env vs Gymnasium's SyncVectorEnv, side by side in one run (env-steps per second).

Both are built through the registered id, ``gymnasium.make_vec("formation_env/Formation-v0", num_envs=K,
vectorization_mode=...)`` with ``"vector_entry_point"`` (:class:`formation_env.vector_env.FormationVectorEnv`)
and ``"sync"`` (K ``CentralizedFormationEnv`` copies in a ``SyncVectorEnv``), on the same scenario with random
starts (``initial={"kind": "random"}``, so the copies differ), reset with the same seed and fed the same
pre-drawn uniform random actions in [-1, 1]; both autoreset (NEXT_STEP). Each configuration is timed
``--repeats`` times, interleaved, and the median env-steps/s (K x steps / wall time) is reported with the ratio.

Target (issue 10): native >= 5x SyncVectorEnv at K = 64.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/vector_env_throughput.py [--num-envs 64] [--steps 200] [--repeats 5]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

import formation_env  # noqa: E402


def timed(vec, actions: np.ndarray, seed: int) -> float:
    vec.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        vec.step(a)
    return len(actions) * vec.num_envs / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenario", default="paper_sim")
    args = ap.parse_args()
    kw = {"scenario": args.scenario, "initial": {"kind": "random"}}
    envs = {mode: gymnasium.make_vec(formation_env.ENV_ID, num_envs=args.num_envs, vectorization_mode=mode, **kw)
            for mode in ("vector_entry_point", "sync")}
    shape = envs["sync"].action_space.shape
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, *shape)).astype(np.float32)
    rates: dict[str, list[float]] = {m: [] for m in envs}
    for r in range(args.repeats):
        for mode, vec in envs.items():
            rates[mode].append(timed(vec, actions, seed=r))
    med = {m: statistics.median(v) for m, v in rates.items()}
    ratio = med["vector_entry_point"] / med["sync"]
    print(f"{args.scenario}, K = {args.num_envs}, {args.steps} steps x {args.repeats} repeats (medians):")
    for mode in envs:
        print(f"  {mode:>20}: {med[mode]:10.0f} env-steps/s  ({type(envs[mode]).__name__})")
    print(f"  native / SyncVectorEnv = {ratio:.1f}x (target >= 5x: {'met' if ratio >= 5 else 'MISSED'})")
    return 0 if ratio >= 5 else 1


if __name__ == "__main__":
    raise SystemExit(main())
