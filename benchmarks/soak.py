"""Soak test of FormationEnv: many steps of random actions, memory sampled, no NaN allowed.

Runs ``--steps`` env steps (default 100,000) of uniform random actions on ``paper_sim`` (or ``--scenario``),
resetting with a fresh seed at every episode end, and samples the process's memory every ``--every`` steps:
the resident set size (``/proc/self/statm``, the current RSS; the peak from ``resource`` on other systems) and
the Python heap traced by ``tracemalloc`` (with ``--tracemalloc``; slower). It prints a table of the samples
and the growth from the first sample (taken after the first episode, once caches are warm) to the last, and
exits with status 1 if an observation, reward or cost was not finite, or if RSS grew by more than
``--max-growth-mb``.

Usage::

    python benchmarks/soak.py                     # 100,000 steps, about 20 s
    python benchmarks/soak.py --steps 20000 --every 2000 --tracemalloc
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402


def rss_mb() -> float:
    """Current resident set size [MiB] (Linux), else the peak RSS."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def soak(scenario: str, steps: int, every: int, seed: int, trace: bool) -> tuple[list[tuple], int, int]:
    """Run the soak; returns the samples (step, episodes, RSS MiB, traced MiB or None, s), non-finite count, episodes."""
    env = formation_env.FormationEnv(scenario)
    rng = np.random.default_rng(seed)
    lo, hi = env.model.u_max * -1.0, env.model.u_max
    agents = env.possible_agents
    if trace:
        tracemalloc.start()
    episodes, bad = 1, 0
    obs, _ = env.reset(seed=seed)
    samples = []
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        u = rng.uniform(lo * 1.2, hi * 1.2, size=(len(agents), 2))       # some out of range: clipped
        obs, rew, term, trunc, info = env.step(dict(zip(agents, u)))
        if not (all(np.isfinite(o).all() for o in obs.values()) and np.isfinite(list(rew.values())).all()
                and all(np.isfinite(i["cost"]) for i in info.values())):
            bad += 1
        if not env.agents:                                           # episode over: reset with a new seed
            obs, _ = env.reset(seed=seed + episodes)
            episodes += 1
        if k % every == 0 or k == steps:
            traced = tracemalloc.get_traced_memory()[0] / 2**20 if trace else None
            samples.append((k, episodes, rss_mb(), traced, time.perf_counter() - t0))
    return samples, bad, episodes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps (default 100000)")
    p.add_argument("--every", type=int, default=10_000, help="sample memory every N steps (default 10000)")
    p.add_argument("--scenario", default="paper_sim", help="built-in name or .toml (default paper_sim)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap (slower)")
    p.add_argument("--max-growth-mb", type=float, default=20.0, help="allowed RSS growth (default 20 MiB)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.every < 1:
        p.error("--steps and --every must be >= 1")
    samples, bad, episodes = soak(args.scenario, args.steps, args.every, args.seed, args.tracemalloc)
    print(f"soak: {args.steps:,} steps of random actions on {args.scenario}, {episodes} episodes\n")
    print("| step | episode | RSS MiB | traced MiB | elapsed s |\n|---:|---:|---:|---:|---:|")
    for k, ep, rss, traced, t in samples:
        print(f"| {k:,} | {ep} | {rss:.1f} | {'-' if traced is None else f'{traced:.2f}'} | {t:.1f} |")
    first, last = samples[0], samples[-1]
    growth = last[2] - first[2]
    print(f"\nRSS growth from step {first[0]:,} to {last[0]:,}: {growth:+.1f} MiB"
          + (f"; traced heap {last[3] - first[3]:+.2f} MiB" if args.tracemalloc else ""))
    print(f"non-finite steps (observation, reward or cost): {bad}")
    ok = bad == 0 and growth <= args.max_growth_mb
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
