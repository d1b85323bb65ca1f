"""Cost of large formations: scenario build, env step, SL-DMPC (deployed and online), LQR, peak memory vs M.

For each M (default 8, 128, 1,024, 10,000, 100,000) a fresh child process (so that its peak resident memory
is that size's own) builds ``make_scenario(M, columns=C, graph=G)`` (C = ceil(sqrt(M) / 2) columns: a block,
not a line kilometres long; G = ``knn`` with k = 3 by default, a sparse graph whose in-degree does not grow with
the block's width (the ``paper`` graph links every pair of row partners: C - 1 in-edges per robot); two
obstacles ahead), the env, and times on one core (OMP_NUM_THREADS=1):

* ``build``: ``make_scenario`` + ``parallel_env`` (validation, graph, model, LQR gains are built later);
* ``step``: ``env.step_arrays`` (the batched API) with the deployed policy's actions;
* ``deployed``: ``SLDMPC(mode="offline").act_arrays`` (the explicit policy, eq. 19, with its safe initial
  weights: a trained policy has the same cost per step);
* ``lqr``: ``LQRController.act_arrays``;
* ``online``: ``SLDMPC(mode="online").act_arrays`` (learn and deploy) for ``--online-steps`` steps from the
  same seeded start (skipped above ``--online-max``);
* ``dict step``: ``env.step`` with per-agent dicts, for comparison with the batched API;
* ``peak MB``: the child's peak resident set (``ru_maxrss``), everything above included.

Timing: the sizes up to ``--interleave-max`` (10,000) are built side by side in one process and timed in
rounds (per round a block of 10 steps of every size, and one online step of every size), so that load from
other jobs on a shared machine falls on all of them alike; the clock is this process's CPU time by default
(``--clock wall`` for perf_counter). Larger sizes are timed in their own process. Build time and peak memory
come from a fresh child process per size (build, 10 steps, one online step). Figures are medians over the
timed steps; per-robot figures are divided by M, and the ratio columns compare each size's per-robot cost
with that of M = 1,024 measured in the same run. The issue-12 targets are checked
at the end (exit status 1 if one fails): ``make_scenario(10_000)`` <= 2 s, peak memory at 10,000 <= 2 GB,
env step + deployed act at 10,000 <= 50 ms and <= 1.5x the per-robot cost at 1,024, online per-robot cost at
10,000 <= 1.5x that at 1,024.

    python benchmarks/scale.py                      # all sizes, ~3 min on a quiet core
    python benchmarks/scale.py --sizes 8 1024 10000 --steps 30 --online-steps 3 --plot docs/scale.png
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

SIZES = (8, 128, 1024, 10_000, 100_000)
DT = 0.05


def _columns(m: int) -> int:
    return max(2, math.ceil(math.sqrt(m) / 2))


class _Case:
    """One size: its env, controllers, the last observations and the timings gathered so far."""

    def __init__(self, m: int, steps_hint: int, online: bool, graph: str, columns: int | None, clock,
                 seed: int = 0) -> None:
        import formation_env
        from baselines.nominal import LQRController
        from sldmpc_agents.controller import SLDMPC

        self.m, self.clock = m, clock
        cols = _columns(m) if columns is None else columns
        rows = math.ceil(m / cols)
        # obstacles in the formation's path, half a formation length ahead (barriers and sensing exercised)
        ahead = 8.0 + 0.5 * rows
        obstacles = [(ahead, 1.0, 0.5), (ahead + 4.0, -2.0, 0.5)]
        duration = (steps_hint + 20) * DT
        self.info: dict = {"M": m, "graph": graph, "columns": cols}
        t = time.perf_counter()
        scn = formation_env.make_scenario(m, columns=cols, graph=graph, obstacles=obstacles, duration=duration,
                                          dt=DT)
        self.info["make_scenario_s"] = time.perf_counter() - t
        self.env = formation_env.parallel_env(scn)
        self.info["build_s"] = time.perf_counter() - t
        self.info["edges"] = self.env.model.graph.num_edges
        self.deployed = SLDMPC.from_env(self.env, mode="offline")
        self.lqr = LQRController.from_env(self.env)
        self.obs, _ = self.env.reset_arrays(seed=seed)
        self.deployed.reset(seed)
        self.t_step, self.t_dep, self.t_lqr, self.t_sum, self.t_dict, self.t_on = [], [], [], [], [], []
        self.online = None
        if online:
            self.env_on = formation_env.parallel_env(scn)
            self.online = SLDMPC.from_env(self.env_on, mode="online")
            self.obs_on, _ = self.env_on.reset_arrays(seed=seed)
            self.online.reset(seed)

    def block(self, steps: int) -> None:
        """``steps`` timed steps of the batched loop (LQR, deployed act, env step), then one dict step."""
        clock = self.clock
        obs = self.obs
        for _ in range(steps):
            t0 = clock()
            self.lqr.act_arrays(obs)
            t1 = clock()
            u = self.deployed.act_arrays(obs)
            t2 = clock()
            obs, *_ = self.env.step_arrays(u)
            t3 = clock()
            self.t_lqr.append(t1 - t0)
            self.t_dep.append(t2 - t1)
            self.t_step.append(t3 - t2)
            self.t_sum.append(t3 - t1)
        acts = self.deployed.act(dict(zip(self.env.possible_agents, obs)))
        t0 = clock()
        obs_d, *_ = self.env.step(acts)
        self.t_dict.append(clock() - t0)
        self.obs = np.stack([obs_d[a] for a in self.env.possible_agents])

    def online_step(self) -> None:
        t0 = self.clock()
        u = self.online.act_arrays(self.obs_on)
        self.t_on.append(self.clock() - t0)
        self.obs_on, *_ = self.env_on.step_arrays(u)

    def row(self) -> dict:
        med = lambda xs: float(np.median(xs)) * 1e3 if xs else None      # noqa: E731
        out = dict(self.info)
        out.update(step_ms=med(self.t_step), deployed_ms=med(self.t_dep), lqr_ms=med(self.t_lqr),
                   dict_step_ms=med(self.t_dict), step_plus_deployed_ms=med(self.t_sum), online_ms=med(self.t_on),
                   online_steps=len(self.t_on), timed_steps=len(self.t_step))
        return out


def measure(m: int, steps: int, online_steps: int, graph: str = "knn", columns: int | None = None,
            clock_name: str = "cpu") -> dict:
    """Everything for one M in this process (run in a child: its peak memory is that size's own)."""
    import torch
    torch.set_num_threads(1)
    clock = time.process_time if clock_name == "cpu" else time.perf_counter
    case = _Case(m, max(steps, online_steps), online_steps > 0, graph, columns, clock)
    for _ in range(max(1, steps // 10)):
        case.block(min(10, steps))
    for _ in range(online_steps):
        case.online_step()
    out = case.row()
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def interleaved(sizes: list[int], steps: int, online_steps: int, online_max: int, graph: str,
                columns: int | None, clock_name: str) -> list[dict]:
    """Timings of several sizes in one process, in rounds (a block of steps of every size per round), so that
    load from other jobs on a shared machine falls on every size alike."""
    import torch
    torch.set_num_threads(1)
    clock = time.process_time if clock_name == "cpu" else time.perf_counter
    cases = [_Case(m, steps + online_steps, online_steps > 0 and m <= online_max, graph, columns, clock)
             for m in sizes]
    rounds = max(1, steps // 10)
    for r in range(max(rounds, online_steps)):
        for case in cases:
            if r < rounds:
                case.block(min(10, steps))
            if r < online_steps and case.online is not None:
                case.online_step()
    return [c.row() for c in cases]


def _child(m: int, steps: int, online_steps: int, graph: str, columns: int | None, clock: str) -> dict:
    cmd = [sys.executable, __file__, "--child", str(m), "--steps", str(steps), "--online-steps", str(online_steps),
           "--graph", graph, "--clock", clock] + ([] if columns is None else ["--columns", str(columns)])
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"M = {m} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _fmt(x, digits=2) -> str:
    return "-" if x is None else f"{x:,.{digits}f}"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = np.array([r["M"] for r in rows], float)
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    series = [("step_plus_deployed_ms", "env step + deployed act (arrays)"), ("step_ms", "env step (arrays)"),
              ("deployed_ms", "SL-DMPC deployed act"),
              ("online_ms", "SL-DMPC online act"), ("lqr_ms", "LQR act"), ("dict_step_ms", "env step (dicts)")]
    for key, label in series:
        pts = [(r["M"], r[key]) for r in rows if r.get(key) is not None]
        if pts:
            x, y = zip(*pts)
            ax.loglog(x, y, "o-", label=label)
    ref = [r for r in rows if r["M"] == 1024]
    if ref:
        c = ref[0]["step_plus_deployed_ms"] / 1024
        ax.loglog(ms, c * ms, "k:", lw=1, label="linear (through step + deployed at 1,024)")
    ax.axhline(DT * 1e3, color="grey", lw=0.8, ls="--")
    ax.text(ms[0], DT * 1e3 * 1.1, "Δt = 50 ms", color="grey", fontsize=8)
    ax.set_xlabel("robots M")
    ax.set_ylabel("time per step [ms] (median, one core)")
    ax.set_title("Cost per step vs formation size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    ap.add_argument("--steps", type=int, default=30, help="timed env / deployed / LQR steps per size")
    ap.add_argument("--online-steps", type=int, default=3, help="timed online SL-DMPC steps per size")
    ap.add_argument("--online-max", type=int, default=10_000, help="largest M the online learner is run at")
    ap.add_argument("--plot", type=Path, default=None, help="write the log-log plot here (e.g. docs/scale.png)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows as JSON here")
    ap.add_argument("--graph", choices=("knn", "paper", "chain", "star"), default="knn")
    ap.add_argument("--columns", type=int, default=None, help="formation columns (default ceil(sqrt(M) / 2))")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="cpu: this process's CPU time (default: less noisy on a shared machine); wall: perf_counter")
    ap.add_argument("--interleave-max", type=int, default=10_000,
                    help="sizes up to this are timed together in one process, in rounds (the figures of the table "
                         "and the targets); larger ones in their own process only")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure(args.child, args.steps, args.online_steps, args.graph, args.columns, args.clock)))
        return 0
    if args.steps < 1 or args.online_steps < 0:
        ap.error("--steps must be >= 1 and --online-steps >= 0")
    # each size alone in a child: its peak memory and build time (and the timings of sizes not interleaved)
    alone = {}
    for m in args.sizes:
        big = m > args.interleave_max
        # (one online step even when not timed here, so that the peak memory includes the learner's)
        online = (args.online_steps if big else min(1, args.online_steps)) if m <= args.online_max else 0
        r = _child(m, args.steps if big else 10, online, args.graph, args.columns, args.clock)
        alone[m] = r
        print(f"M = {m:,}: built in {r['build_s']:.2f} s, peak {r['peak_mb']:.0f} MB", file=sys.stderr)
    small = [m for m in args.sizes if m <= args.interleave_max]
    timed = {r["M"]: r for r in interleaved(small, args.steps, args.online_steps, args.online_max, args.graph,
                                            args.columns, args.clock)}
    rows = []
    for m in args.sizes:
        r = dict(timed.get(m, alone[m]))
        # build time and memory from the fresh process (the interleaved one holds every size at once)
        for key in ("make_scenario_s", "build_s", "peak_mb"):
            r[key] = alone[m][key]
        r["timed_in"] = "interleaved" if m in timed else "own process"
        rows.append(r)
    ref = next((r for r in rows if r["M"] == 1024), None)

    def ratio(r, key):
        if ref is None or r.get(key) is None or ref.get(key) is None:
            return None
        return (r[key] / r["M"]) / (ref[key] / 1024)

    print(f"\n{args.clock} clock; sizes <= {args.interleave_max:,} timed together in rounds, larger ones alone\n")
    print("| M | edges | make_scenario s | env step ms | deployed act ms | step + deployed ms | per robot µs "
          "| vs 1,024 | online act ms | online per robot µs | vs 1,024 | LQR act ms | dict step ms | peak MB |")
    print("|---:" * 14 + "|")
    for r in rows:
        on = r.get("online_ms")
        print(f"| {r['M']:,} | {r['edges']:,} | {_fmt(r['make_scenario_s'], 3)} | {_fmt(r['step_ms'])} | "
              f"{_fmt(r['deployed_ms'])} | {_fmt(r['step_plus_deployed_ms'])} | "
              f"{_fmt(r['step_plus_deployed_ms'] / r['M'] * 1e3)} | {_fmt(ratio(r, 'step_plus_deployed_ms'))} | "
              f"{_fmt(on, 0)} | {_fmt(None if on is None else on / r['M'] * 1e3, 0)} | "
              f"{_fmt(ratio(r, 'online_ms'))} | {_fmt(r['lqr_ms'])} | {_fmt(r['dict_step_ms'])} | "
              f"{r['peak_mb']:,.0f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.plot:
        plot(rows, args.plot)
        print(f"\nplot: {args.plot}")
    big = next((r for r in rows if r["M"] == 10_000), None)
    if big is None:
        print("\ntargets: not checked (M = 10,000 not in --sizes)")
        return 0
    checks = [
        ("make_scenario(10_000) <= 2 s", big["make_scenario_s"], big["make_scenario_s"] <= 2.0),
        ("peak memory at 10,000 <= 2 GB", big["peak_mb"], big["peak_mb"] <= 2048),
        ("env step + deployed act at 10,000 <= 50 ms", big["step_plus_deployed_ms"],
         big["step_plus_deployed_ms"] <= 50.0),
    ]
    r1 = ratio(big, "step_plus_deployed_ms")
    if r1 is not None:
        checks.append(("per-robot step + deployed at 10,000 <= 1.5x at 1,024", r1, r1 <= 1.5))
    r2 = ratio(big, "online_ms")
    if r2 is not None:
        checks.append(("per-robot online act at 10,000 <= 1.5x at 1,024", r2, r2 <= 1.5))
    print()
    ok = True
    for name, value, passed in checks:
        ok &= passed
        print(f"{name}: {value:,.3f} {'PASS' if passed else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
