"""Train PPO and PPO-Lagrangian on the native vector env for several seeds; learning curves and evaluation.

For each kind (``ppo``, ``ppo-lag``) and seed: :func:`baselines.rl_ppo.train_rl_ppo` on ``--scenario`` (random
starts, 16 copies x M robots, :data:`baselines.rl_ppo.HYPERPARAMETERS`), the model saved to
``OUT/<kind>_seed<s>.zip`` and its curve to ``OUT/curves.json``; then the deterministic policy runs one
episode of the scenario as given (paper_sim: its fixed disordered start), reporting the mean stage cost per
step, the safety violations and collisions, and the final mean formation error. The best seed of each kind
(fewest collisions, then lowest cost) is copied to ``OUT/best_<kind>.zip`` for ``sldmpc compare``. The
curves (stage cost, violations and formation error per robot-step against robot-steps; mean and range over
seeds) are plotted to ``--plot``.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/rl_ppo_curves.py --timesteps 1000000 --seeds 3 --out runs/rl_ppo \\
        --plot docs/rl_ppo_curves.png
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import formation_env as fe  # noqa: E402
from baselines.rl_ppo import RLPolicyController, train_rl_ppo  # noqa: E402


def evaluate(policy, scenario: str) -> dict[str, float]:
    env = fe.FormationEnv(scenario)
    ctrl = RLPolicyController(policy, env)
    obs, _ = env.reset(seed=0)
    stage, viol, coll, steps = 0.0, 0.0, False, 0
    while env.agents:
        obs, rew, term, trunc, info = env.step(ctrl.act(obs))
        stage -= sum(rew.values())
        viol += sum(i["cost"] for i in info.values())
        coll |= any(i["collision"] for i in info.values())
        steps += 1
    ferr = float(np.mean([i["formation_error"] for i in info.values()]))
    return {"stage_cost_per_step": stage / steps, "violations": viol, "collision": bool(coll),
            "final_formation_error": ferr, "steps": steps}


def plot(curves: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    keys = (("stage_cost", "stage cost r_i per robot-step"), ("cost", "violations per robot-step"),
            ("formation_error", "largest slot error max_i ||δ_i|| of the copy [m]"))
    for kind, color in (("ppo", "tab:blue"), ("ppo-lag", "tab:red")):
        runs = [c for k, c in curves.items() if k.startswith(kind + "_seed")]
        if not runs:
            continue
        n = min(len(r["steps"]) for r in runs)
        x = np.array(runs[0]["steps"][:n])
        for ax, (key, label) in zip(axes, keys):
            y = np.array([r[key][:n] for r in runs])
            ax.plot(x, y.mean(0), color=color, label=f"{kind} (mean of {len(runs)} seeds)")
            ax.fill_between(x, y.min(0), y.max(0), color=color, alpha=0.2)
            ax.set_xlabel("robot-steps")
            ax.set_title(label, fontsize=9)
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper_sim")
    ap.add_argument("--timesteps", type=int, default=1_000_000)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--kinds", default="ppo,ppo-lag")
    ap.add_argument("--out", type=Path, default=Path("runs/rl_ppo"))
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--plot-only", action="store_true", help="re-plot OUT/curves.json, train nothing")
    args = ap.parse_args()
    if args.plot_only:
        plot(json.loads((args.out / "curves.json").read_text()), args.plot)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    curves_path = args.out / "curves.json"
    curves = json.loads(curves_path.read_text()) if curves_path.exists() else {}
    results = {}
    for kind in args.kinds.split(","):
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            res = train_rl_ppo(args.scenario, args.timesteps, seed=seed, lagrangian=kind == "ppo-lag")
            name = f"{kind}_seed{seed}"
            res.model.save(args.out / f"{name}.zip")
            curves[name] = {**res.curve, "wall_time": res.wall_time}
            curves_path.write_text(json.dumps(curves))
            ev = evaluate(res.model.policy, args.scenario)
            results[name] = ev
            print(f"{name}: {args.timesteps} robot-steps in {time.perf_counter() - t0:.0f} s; last rollout: "
                  f"stage cost {res.curve['stage_cost'][-1]:.2f}, violations {res.curve['cost'][-1]:.4f}, "
                  f"lambda {res.curve['lam'][-1]:.2f}; {args.scenario} eval: {json.dumps(ev)}", flush=True)
        runs = {k: v for k, v in results.items() if k.startswith(kind + "_seed")}
        best = min(runs, key=lambda k: (runs[k]["collision"], runs[k]["violations"] > 0,
                                        runs[k]["stage_cost_per_step"]))
        shutil.copy(args.out / f"{best}.zip", args.out / f"best_{kind}.zip")
        print(f"best {kind}: {best}")
    (args.out / "eval.json").write_text(json.dumps(results, indent=1))
    if args.plot:
        plot(curves, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
