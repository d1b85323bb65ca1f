"""What routes round obstacle clusters add to SL-DMPC's online step: route on against ``route=False``, one process.

The layout is the issue 26 wall (benchmarks/wall6.py) stretched across M robots' lanes, so that routes are
planned, committed and re-planned within the timed window; both controllers run the same episode from the same
start, interleaved episode by episode (``--repeats``), one thread. Printed: the median and p95 of the
controller's ``act`` time per step, and the ratio on / off (also of the routes' own two kernel calls).

    python benchmarks/route_cost.py [--sizes 8 32] [--steps 400] [--repeats 3]
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig  # noqa: E402


def _scenario(m: int):
    """The wall6 discs repeated across the formation's width, 14 m ahead of the start."""
    base = [(0.0, 0.7, 0.6), (0.05, 1.04, 0.35), (-0.21, -0.82, 0.5)]
    cols = 2
    width = 2.0 * (cols - 1) + 4.0
    obstacles = [(14.0 + x, y + dy, r) for dy in np.arange(-width / 2, width / 2 + 0.1, 2.6) for x, y, r in base]
    return formation_env.make_scenario(m, columns=cols, obstacles=obstacles,
                                       reference={"kind": "line", "start": [0.0, 0.0, 0.0], "speed": 0.7},
                                       duration=60.0)


def _episode(env, ctrl, steps: int) -> tuple[list[float], list[float]]:
    obs, _ = env.reset(seed=0)
    ctrl.reset(0)
    route = ctrl.detour.route
    inner = route.shifts
    spent: list[float] = []

    def timed(*a):
        t = time.perf_counter()
        out = inner(*a)
        spent.append(time.perf_counter() - t)
        return out

    route.shifts = timed
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        u = ctrl.act(obs)
        times.append(time.perf_counter() - t)
        obs, *_ = env.step(u)
        if not env.agents:
            break
    route.shifts = inner
    return times, spent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print("| M | route on: median (p95) ms/step | route off | on / off (median) | route kernels ms/step | routes |")
    print("|---:|---|---|---:|---:|---:|")
    for m in args.sizes:
        env = formation_env.parallel_env(_scenario(m))
        on = SLDMPC.from_env(env, SLDMPCConfig())
        off = SLDMPC.from_env(env, SLDMPCConfig(route=False))
        t_on, t_off, kern = [], [], []
        _episode(env, on, 3)                                   # compile and warm the caches
        for _ in range(args.repeats):
            a, k = _episode(env, on, args.steps)
            t_on += a
            kern += k
            t_off += _episode(env, off, args.steps)[0]
        med_on, med_off = np.median(t_on) * 1e3, np.median(t_off) * 1e3
        print(f"| {m} | {med_on:.2f} ({np.percentile(t_on, 95) * 1e3:.2f}) | {med_off:.2f} "
              f"({np.percentile(t_off, 95) * 1e3:.2f}) | {med_on / med_off:.2f} | {np.mean(kern) * 1e3:.3f} | "
              f"{on.detour.route.stats['routes']} |", flush=True)


if __name__ == "__main__":
    main()
