"""Per-step controller time of every controller vs the number of robots M, single-threaded, in one run.

Controllers: SL-DMPC online (the default descent learner: prediction, adjoint gradient, line search and guard,
then deploy), SL-DMPC deployed (``mode="offline"`` on the initial weights: the same computation as a trained
policy), SL-DMPC distilled (the published ``policies/sldmpc_distilled_mixed.npz`` network on u⁰, frozen),
SL-DMPC u⁰ behind its guard (one prediction per step, no learning), DMPC (p_max = 1, CasADi SQP), the CBF-QP filter, PPO
(an untrained network from ``baselines.ppo.build_ppo``: only its forward pass is timed), the shaped-cost
actor-critic and the local LQR. Each is timed on the same short episode of ``make_scenario(M)`` with two
obstacles on the front robots' lanes (reached within the episode, so barriers, CBF rows and NLP
constraints are active) from the seed-0 random start. The figure per (controller, M) is the median and
p95 over the timed steps of the controller's ``act`` call for all robots, measured by
``formation_env.evaluation.rollout`` (construction, e.g. DMPC's NLP build, is not timed); the first
``--warmup`` steps are dropped. DMPC is run for at most ``--dmpc-steps`` steps at M >= 32 (its slowest case).

Everything runs in this one process with OMP/MKL/OPENBLAS threads = 1 and ``torch.set_num_threads(1)``.

    python benchmarks/compare_cost.py [--sizes 2 8 32] [--steps 30] [--plot benchmarks/compare_cost.png]

Prints a markdown table (ms per step and ms per robot per step) and writes a log-log plot.
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import formation_env  # noqa: E402
from baselines.cbf import CBFController  # noqa: E402
from baselines.dmpc import DMPCConfig, DMPCController  # noqa: E402
from baselines.nominal import LQRController  # noqa: E402
from baselines.ppo import PPOController, build_ppo  # noqa: E402
from baselines.shaped_ac import ShapedACController  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig  # noqa: E402

torch.set_num_threads(1)

DT = 0.05


def scenario(m: int, steps: int):
    # The front row's slots are at y = +1 and -1 about the leader's lane (y = 1), leader starting at x = -8:
    # obstacles 1.5-2 m ahead of them come within the barrier activation radius in a 30-step episode.
    return formation_env.make_scenario(m, obstacles=[(-6.5, 2.0, 0.25), (-6.0, 0.0, 0.25)],
                                       duration=steps * DT, dt=DT)


def _distilled(env, scn):
    # the published distilled policy's network on u⁰ of this team (at every M: the timing, not where it applies)
    from sldmpc_agents.distill import PolicyNet, frozen_config, frozen_controller, gate_of
    from sldmpc_agents.plugin import PUBLISHED_DISTILLED
    from sldmpc_agents.policy_file import NET_ARRAYS
    with np.load(PUBLISHED_DISTILLED) as z:
        net = PolicyNet(*(z[k] for k in NET_ARRAYS), **gate_of(json.loads(str(z["meta"]))))
    return frozen_controller(env.model, frozen_config(), 1.0, net)


def _ppo(env, scn):
    return PPOController(build_ppo(scn, seed=0, n_copies=1, torch_threads=1), env)


MAKERS = {
    "sldmpc online": lambda env, scn: SLDMPC.from_env(env, mode="online"),
    "sldmpc deployed": lambda env, scn: SLDMPC.from_env(env, mode="offline"),
    "sldmpc distilled (deployed)": _distilled,
    "sldmpc-u0 (guard only)": lambda env, scn: SLDMPC.from_env(env, SLDMPCConfig(learner="none")),
    "dmpc (sqp, p_max=1)": lambda env, scn: DMPCController.from_env(env, DMPCConfig(solver="sqp", max_iterations=1)),
    "cbf": lambda env, scn: CBFController.from_env(env),
    "ppo (forward pass)": _ppo,
    "shaped-ac": lambda env, scn: ShapedACController.from_env(env),
    "lqr": lambda env, scn: LQRController.from_env(env),
}


def time_controller(name: str, m: int, steps: int, warmup: int) -> dict:
    scn = scenario(m, steps)
    env = formation_env.parallel_env(scn)
    t0 = time.perf_counter()
    ctrl = MAKERS[name](env, scn)
    build = time.perf_counter() - t0
    traj = rollout(env, ctrl, seed=0)
    env.close()
    t = traj.compute_s[warmup:] * 1e3
    return {"controller": name, "M": m, "steps": len(t), "median": float(np.median(t)),
            "p95": float(np.percentile(t, 95)), "build_s": build}


def plot(rows: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.5, 4.8), layout="constrained")
    ax = fig.subplots()
    for i, name in enumerate(MAKERS):
        r = sorted((r for r in rows if r["controller"] == name), key=lambda r: r["M"])
        ms = np.array([x["M"] for x in r])
        med = np.array([x["median"] for x in r])
        p95 = np.array([x["p95"] for x in r])
        ax.plot(ms, med, "o-", color=f"C{i}", label=name)
        ax.fill_between(ms, med, p95, color=f"C{i}", alpha=0.12, lw=0)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    sizes = sorted({r["M"] for r in rows})
    ax.set_xticks(sizes, [str(m) for m in sizes])
    ax.minorticks_off()
    ax.set_xlabel("robots M")
    ax.set_ylabel("controller time per step, all robots [ms] (median; band to p95)")
    ax.set_title("per-step compute vs M, single-threaded", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 8, 32])
    ap.add_argument("--steps", type=int, default=30, help="episode length [steps] (default 30)")
    ap.add_argument("--dmpc-steps", type=int, default=15, help="DMPC episode length at M >= 32 (default 15)")
    ap.add_argument("--warmup", type=int, default=2, help="first steps not timed (default 2)")
    ap.add_argument("--plot", type=Path, default=Path(__file__).with_name("compare_cost.png"))
    args = ap.parse_args()
    rows = []
    t_all = time.perf_counter()
    for m in args.sizes:
        for name in MAKERS:
            steps = min(args.steps, args.dmpc_steps) if name.startswith("dmpc") and m >= 32 else args.steps
            rows.append(time_controller(name, m, steps, args.warmup))
            r = rows[-1]
            print(f"  M={m:3d} {name:22s} median {r['median']:9.3f} ms  p95 {r['p95']:9.3f} ms "
                  f"({r['steps']} steps, build {r['build_s']:.1f} s)", flush=True)
    sizes = sorted(set(args.sizes))
    print()
    print("median (p95) ms per step, all robots; one thread")
    print()
    print("| controller | " + " | ".join(f"M = {m}" for m in sizes) + " | ms/robot/step at M = "
          f"{sizes[-1]} |")
    print("|---|" + "---|" * len(sizes) + "---|")
    for name in MAKERS:
        cells = []
        for m in sizes:
            r = next(x for x in rows if x["controller"] == name and x["M"] == m)
            cells.append(f"{r['median']:.3f} ({r['p95']:.3f})")
        last = next(x for x in rows if x["controller"] == name and x["M"] == sizes[-1])
        print(f"| {name} | " + " | ".join(cells) + f" | {last['median'] / sizes[-1]:.4f} |")
    dmpc = {r["M"]: r["median"] for r in rows if r["controller"].startswith("dmpc")}
    print()
    for name in ("sldmpc online", "sldmpc deployed", "sldmpc distilled (deployed)", "sldmpc-u0 (guard only)"):
        ratios = ", ".join(f"M={r['M']}: {r['median'] / dmpc[r['M']]:.3f}" for r in rows
                           if r["controller"] == name and r["M"] in dmpc)
        print(f"{name} / dmpc median ratio: {ratios}")
    plot(rows, args.plot)
    print(f"\nwrote {args.plot} ({time.perf_counter() - t_all:.0f} s in all)")


if __name__ == "__main__":
    main()
