"""Per-step controller time of SL-DMPC, online (learn + deploy) and deployed (frozen), vs the number of robots.

Single-threaded (OMP/MKL/OPENBLAS threads = 1). Each figure is the median (and p95) over the timed steps of
the controller's ``act`` call for all robots, measured by ``formation_env.evaluation.rollout``; the local LQR
controller is timed in the same run as a peer. Online is the default descent learner (prediction, adjoint
gradient, up to 5 line-searched updates and the guard per step). Targets (issue 3): online M = 8 under 5 ms per
step, deployed under 0.02 ms per robot per step, both linear in M.

    python benchmarks/controller_cost.py [--steps 60] [--sizes 2 8 32 128] [--only deployed "deployed, κ = 0"]
"""

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from baselines.nominal import LQRController  # noqa: E402
from formation_env.evaluation import rollout  # noqa: E402
from sldmpc_agents.controller import SLDMPC, SLDMPCConfig  # noqa: E402


def scenario(m: int, steps: int, dt: float = 0.05):
    # obstacles on two lanes ahead of the formation, so barriers and collision sets are exercised
    return formation_env.make_scenario(m, obstacles=[(2.0, 2.0, 0.25), (4.0, 0.0, 0.25)],
                                       duration=steps * dt, dt=dt)


def time_controller(m: int, steps: int, make) -> tuple[float, float]:
    env = formation_env.parallel_env(scenario(m, steps))
    ctrl = make(env)
    traj = rollout(env, ctrl, seed=0)
    t = traj.compute_s[5:] * 1e3          # drop warm-up steps
    return float(np.median(t)), float(np.percentile(t, 95))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 8, 32, 128, 512])
    ap.add_argument("--only", nargs="+", help="time only these controllers (names as in the table)")
    args = ap.parse_args()
    rows = []
    makers = {"online": lambda env: SLDMPC.from_env(env),
              "deployed": lambda env: SLDMPC.from_env(env, mode="offline"),
              # the deployed default's speed-aware pair barrier against the position-only one it replaced
              "deployed, κ = 0": lambda env: SLDMPC.from_env(env, SLDMPCConfig(robot_braking=0.0), mode="offline"),
              "lqr (peer)": LQRController.from_env}
    if args.only:
        unknown = sorted(set(args.only) - set(makers))
        if unknown:
            ap.error(f"--only: unknown controllers {unknown}; choose from {sorted(makers)}")
        makers = {k: v for k, v in makers.items() if k in args.only}
    for m in args.sizes:
        for name, make in makers.items():
            med, p95 = time_controller(m, args.steps, make)
            rows.append((m, name, med, p95))
    print("| M | controller | median ms/step | p95 ms/step | median ms/robot/step |")
    print("|---|---|---|---|---|")
    for m, name, med, p95 in rows:
        print(f"| {m} | {name} | {med:.3f} | {p95:.3f} | {med / m:.4f} |")
    for name in ("online", "deployed"):
        ms = np.array([r[0] for r in rows if r[1] == name])
        t = np.array([r[2] for r in rows if r[1] == name])
        if len(ms) < 2:
            continue
        fit = np.polyfit(ms, t, 1)
        pred = np.polyval(fit, ms)
        r2 = 1 - np.sum((t - pred) ** 2) / np.sum((t - t.mean()) ** 2)
        per = t / ms
        print(f"{name}: linear fit R^2 = {r2:.3f}; ms per robot ranges {per.min():.4f}..{per.max():.4f}")
    peer = {r[0]: r[2] for r in rows if r[1] == "deployed, κ = 0"}
    ratio = [f"M={r[0]} {r[2] / peer[r[0]]:.2f}" for r in rows if r[1] == "deployed" and r[0] in peer]
    if ratio:
        print("deployed / deployed with kappa = 0 (same run): " + ", ".join(ratio))
    on8 = [r[2] for r in rows if r[0] == 8 and r[1] == "online"]
    # per-robot cost at M = 2 is the fixed per-step overhead of numpy calls, so the target is read from M = 8 on
    dep = [r[2] / r[0] for r in rows if r[1] == "deployed" and r[0] >= 8]
    if on8:
        print(f"target online M=8 < 5 ms/step: {on8[0]:.2f} ms -> {'met' if on8[0] < 5 else 'NOT met'}")
    if dep:
        print(f"target deployed < 0.02 ms/robot/step (M >= 8): worst {max(dep):.4f} ms -> "
              f"{'met' if max(dep) < 0.02 else 'NOT met'}")


if __name__ == "__main__":
    main()
