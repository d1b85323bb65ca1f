"""Random-action throughput of FormationEnv, next to PettingZoo MPE2 ``simple_spread`` (continuous actions).

Measures agent-steps per second (robots x env steps per second) of ``FormationEnv.step`` for
M in {2, 8, 32, 128, 512, 1024} robots (``formation_env.make_scenario(M)``), and of MPE2's
``simple_spread_v3`` at N in {2, 8, 32}, in one run. Actions are drawn uniformly from each env's action
space and stored as per-agent dicts before the timed loop; resets happen outside it (every repeat resets
with its own seed, the episode is long enough for the timed steps). Each configuration is measured
``--repeats`` times, interleaved with the others so that load on a shared machine hits all of them alike,
and the median is reported.

Targets checked at the end: (a) FormationEnv at M = 8 does >= 20x MPE2's agent-steps/s at N = 8 (issue 24;
it was 10x before the env's per-step numerics were compiled);
(b) FormationEnv at M = 1024 keeps >= 0.5x its agent-steps/s at M = 8.

Usage::

    python benchmarks/env_throughput.py            # full run, about a minute
    python benchmarks/env_throughput.py --quick    # smoke test, ~20 s (mostly building the M = 1024 scenario)
    python benchmarks/env_throughput.py --repeats 9 --clock cpu

The exit status is 1 if a target fails (0 otherwise), so the script can gate CI on a quiet machine.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread, set before numpy is imported: both envs are single-threaded Python loops over tiny
# arrays, and threads would only add contention on a shared machine.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402

FORMATION_SIZES = (2, 8, 32, 128, 512, 1024)
MPE_SIZES = (2, 8, 32)
DT = 0.05                                                       # the paper's sampling interval [s]


class _Case:
    """One timed configuration: a ParallelEnv, its pre-generated action dicts and a seed per repeat."""

    def __init__(self, label: str, n: int, env, steps: int, seed: int) -> None:
        self.label, self.n, self.env, self.steps = label, n, env, steps
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        agents = list(env.agents)
        spaces = [env.action_space(a) for a in agents]
        self.actions = [{a: rng.uniform(sp.low, sp.high).astype(sp.dtype) for a, sp in zip(agents, spaces)}
                        for _ in range(steps)]
        self.times: list[float] = []

    def run(self, clock: Callable[[], float], seed: int) -> None:
        env = self.env
        env.reset(seed=seed)                                    # untimed
        step = env.step
        t0 = clock()
        for act in self.actions:
            step(act)
        self.times.append(clock() - t0)
        if len(env.agents) != self.n:                           # an episode end inside the timed loop
            raise RuntimeError(f"{self.label}: the episode ended during the timed steps; lengthen it")

    @property
    def steps_per_s(self) -> float:
        return self.steps / statistics.median(self.times)

    @property
    def agent_steps_per_s(self) -> float:
        return self.n * self.steps_per_s


def _formation_case(m: int, budget: int, seed: int) -> _Case:
    steps = max(20, budget // m)
    # long enough for no truncation inside the timed loop (building the scenario is O(M^2): once only)
    scn = formation_env.make_scenario(m, dt=DT, duration=(steps + 5) * DT)
    return _Case("FormationEnv", m, formation_env.FormationEnv(scn), steps, seed)


def _mpe_case(n: int, budget: int, seed: int) -> _Case:
    from mpe2 import simple_spread_v3
    steps = max(10, budget // n)
    env = simple_spread_v3.parallel_env(N=n, continuous_actions=True, max_cycles=steps + 5)
    return _Case("MPE2 simple_spread", n, env, steps, seed)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and steps (a smoke test)")
    ap.add_argument("--repeats", type=int, default=None, help="measurements per configuration (default 7, quick 2)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall: time.perf_counter (default); cpu: this process's CPU time (less noisy when "
                         "the machine is shared)")
    ap.add_argument("--no-mpe2", action="store_true", help="skip the MPE2 reference (target (a) is not checked)")
    args = ap.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (2 if args.quick else 7)
    if repeats < 1:
        ap.error("--repeats must be >= 1")
    # agent-steps per repeat: about 0.1-0.3 s per FormationEnv configuration, 0.2-1 s per MPE2 one
    f_budget, m_budget = (4000, 400) if args.quick else (20000, 2000)
    clock = time.perf_counter if args.clock == "wall" else time.process_time

    cases = [_formation_case(m, f_budget, seed=m) for m in FORMATION_SIZES]
    mpe: dict[int, _Case] = {}
    if not args.no_mpe2:
        try:
            mpe = {n: _mpe_case(n, m_budget, seed=n) for n in MPE_SIZES}
        except ImportError as err:
            print(f"note: MPE2 not available ({err}); install the dev extra (mpe2==1.1.1) for the reference")
    t_start = time.perf_counter()
    for rep in range(repeats):
        for case in cases + list(mpe.values()):
            case.run(clock, seed=1000 + rep)
    elapsed = time.perf_counter() - t_start

    print(f"\nRandom-action throughput, median of {repeats} ({args.clock} clock), "
          f"numpy {np.__version__}, {elapsed:.0f} s measuring\n")
    print("| M (= N) | FormationEnv steps/s | FormationEnv agent-steps/s | MPE2 steps/s | MPE2 agent-steps/s "
          "| ratio (agent-steps/s) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for case in cases:
        ref = mpe.get(case.n)
        ratio = f"{case.agent_steps_per_s / ref.agent_steps_per_s:.1f}x" if ref else "-"
        print(f"| {case.n} | {_fmt(case.steps_per_s)} | {_fmt(case.agent_steps_per_s)} | "
              f"{_fmt(ref.steps_per_s if ref else None)} | {_fmt(ref.agent_steps_per_s if ref else None)} | {ratio} |")

    by_m = {c.n: c.agent_steps_per_s for c in cases}
    ok = True
    print()
    if 8 in mpe:
        r = by_m[8] / mpe[8].agent_steps_per_s
        passed = r >= 20.0
        ok &= passed
        print(f"(a) FormationEnv M=8 vs MPE2 N=8: {r:.1f}x (target >= 20x): {'PASS' if passed else 'FAIL'}")
    else:
        print("(a) FormationEnv M=8 vs MPE2 N=8: not measured")
    r = by_m[1024] / by_m[8]
    passed = r >= 0.5
    ok &= passed
    print(f"(b) FormationEnv M=1024 vs M=8: {r:.2f}x (target >= 0.5x): {'PASS' if passed else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
