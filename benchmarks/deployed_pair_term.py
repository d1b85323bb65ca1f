"""What the deployed policy's speed-aware pair term costs at large M: the frozen SL-DMPC step with the deployed
default (``robot_braking`` 1) against the position-only pair barrier (κ = 0), in one process, interleaved step by
step on the scale benchmark's layout (a block of ceil(√M / 2) columns, the ``knn`` graph, two obstacles ahead),
CPU clock, one thread. Prints the medians over the timed steps and their ratio per M.

    python benchmarks/deployed_pair_term.py [--sizes 1024 10000] [--steps 24] [--warmup 4]
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 10_000])
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--warmup", type=int, default=4, help="first steps not timed")
    args = ap.parse_args(argv)
    if args.steps <= args.warmup:
        ap.error("--steps must be larger than --warmup")
    print("| M | deployed default ms/step | κ = 0 ms/step | ratio |")
    print("|---:|---:|---:|---:|")
    for m in args.sizes:
        scn = formation_env.make_scenario(m, columns=math.ceil(math.sqrt(m) / 2), graph="knn",
                                          obstacles=[(3.0, 0.0, 0.4), (6.0, 5.0, 0.4)])
        env = formation_env.parallel_env(scn)
        obs, _ = env.reset_arrays(seed=0)
        ctrls = [SLDMPC.from_env(env, mode="offline"),
                 SLDMPC.from_env(env, SLDMPCConfig(robot_braking=0.0), mode="offline")]
        times = [[], []]
        for _ in range(args.steps):
            for c, t in zip(ctrls, times):           # both act on the same observation
                t0 = time.process_time()
                u = c.act_arrays(obs)
                t.append(time.process_time() - t0)
            obs = env.step_arrays(u)[0]                # the position-only controller drives
        med = [1e3 * float(np.median(t[args.warmup:])) for t in times]
        print(f"| {m:,} | {med[0]:.2f} | {med[1]:.2f} | {med[0] / med[1]:.2f} |")


if __name__ == "__main__":
    main()
