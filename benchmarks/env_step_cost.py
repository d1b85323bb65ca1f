"""Milliseconds per FormationEnv step at 8, 1,024 and 10,000 robots, and the kernels' cold and warm start.

Step cost: ``make_scenario(M, columns=c, graph="knn")`` (c = 2, 32, 50), reset with a seed, then the median over
``--steps`` steps of uniform random actions (drawn before the timed loop) of the array API ``step_arrays`` and
of the PettingZoo dict API ``step``, each next to the sampling interval Δt = 50 ms that issue 24 gives as the
budget of deployed policy + env step at 10,000 robots.

Start-up (``--compile``): two fresh interpreters share an empty ``NUMBA_CACHE_DIR``; each imports
``formation_env`` and times the first ``reset`` + ``step_arrays`` of paper_sim and of paper_real (every env
kernel compiled or loaded), then one more step. The first interpreter compiles and writes the cache (cold: once
per install), the second loads it (warm: every later start).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/env_step_cost.py [--steps 30] [--compile]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402

SIZES = ((8, 2), (1024, 32), (10_000, 50))
BUDGET_MS = 50.0                                            # Δt of the paper's scenarios [ms]

_START = """
import json, time
t0 = time.perf_counter()
import numpy as np
import formation_env
out = {"import_s": time.perf_counter() - t0}
for name in ("paper_sim", "paper_real"):
    env = formation_env.FormationEnv(name)
    u = np.zeros((env.model.num_robots, 2))
    t1 = time.perf_counter()
    env.reset(seed=0)
    env.step_arrays(u)
    t2 = time.perf_counter()
    env.step_arrays(u)
    out[name] = (t2 - t1, time.perf_counter() - t2)
print(json.dumps(out))
"""


def step_cost(m: int, columns: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """Median ms per step of ``step_arrays`` and of ``step`` (dicts), M robots."""
    scn = formation_env.make_scenario(m, columns=columns, graph="knn", duration=(2 * steps + 10) * 0.05)
    env = formation_env.FormationEnv(scn)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    u_max = env.model.u_max
    acts = rng.uniform(-u_max, u_max, (2 * steps + 1, m, 2))
    env.step_arrays(acts[0])                                # any first-call cost outside the timing
    t_arr, t_dict = [], []
    for a in acts[1:steps + 1]:
        t0 = time.perf_counter()
        env.step_arrays(a)
        t_arr.append(time.perf_counter() - t0)
    names = env.possible_agents
    dicts = [dict(zip(names, a)) for a in acts[steps + 1:]]
    for d in dicts:
        t0 = time.perf_counter()
        env.step(d)
        t_dict.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(t_arr)), 1e3 * float(np.median(t_dict))


def start_up() -> tuple[dict, dict]:
    """(cold, warm) start-up timings of two fresh interpreters sharing an empty Numba cache."""
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        runs = [json.loads(subprocess.run([sys.executable, "-c", _START], env=env, check=True, capture_output=True,
                                          text=True).stdout.strip().splitlines()[-1]) for _ in range(2)]
    return runs[0], runs[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="timed steps per API and size (default 30)")
    ap.add_argument("--compile", action="store_true", help="also time the cold and warm start of the kernels")
    args = ap.parse_args()
    if args.steps < 1:
        ap.error("--steps must be >= 1")
    print(f"FormationEnv step cost, median of {args.steps} steps, make_scenario(M, columns=c, graph='knn')\n")
    print("| M | array API ms/step | dict API ms/step | array API / Δt (50 ms) |")
    print("|---:|---:|---:|---:|")
    for m, cols in SIZES:
        arr, dic = step_cost(m, cols, args.steps)
        print(f"| {m:,} | {arr:.3f} | {dic:.3f} | {arr / BUDGET_MS:.1%} |")
    if args.compile:
        cold, warm = start_up()
        print("\nStart-up, fresh interpreter, empty then filled NUMBA_CACHE_DIR (first reset + step, then one step):\n")
        print("| | import formation_env s | paper_sim first s | paper_real first s | next step ms |")
        print("|---|---:|---:|---:|---:|")
        for label, r in (("cold (compiles, writes the cache)", cold), ("warm (loads the cache)", warm)):
            print(f"| {label} | {r['import_s']:.2f} | {r['paper_sim'][0]:.2f} | {r['paper_real'][0]:.2f} | "
                  f"{1e3 * r['paper_sim'][1]:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
