"""Evaluate, report and publish the multi-robot PPO baselines trained by ``sldmpc train-ppo --algo A``.

Training (one command per algorithm; defaults = the full budget, 20M robot-steps x seeds 0-4, resumable)::

    OMP_NUM_THREADS=1 nice -n 19 sldmpc train-ppo --algo ppo-lag --scenario paper_sim --out runs/rl/ppo-lag

Then this script, on ``ROOT/<algo>/seed<s>/`` folders:

* ``eval``: every seed's deterministic policy on ``--scenario`` from the fixed start and random starts 0-9
  (the same 11 starts as every other row of ``sldmpc compare``), and on its obstacle-free variant; per run the
  collisions (robot-steps in contact), constraint violations and final formation error ε_p (mean over the
  last second, ``final_formation_error_m``); written to ``seed<s>/eval_<scenario>.json``.
* ``report``: learning curves (IQM over seeds and its 95% percentile-bootstrap band, :mod:`baselines.rl_stats`)
  of the mean ε_p, the cost per robot-step, the final ε_p of completed training episodes and λ, against
  robot-steps, to ``--plot``; and the final table over seeds (IQM [95% interval] of each seed's median final ε_p
  and collision-free runs of 11, plus the budget: robot-steps, wall time, machine) to ``--table`` (markdown).
* ``publish``: the best seed (most collision-free runs, then lowest median final ε_p) is copied to
  ``policies/<algo>_<scenario>.pt`` with its training record ``.json`` only if it beats the published one on
  the same evaluation (``--force`` to publish anyway).

Usage::

    python benchmarks/rl_baselines.py eval --root runs/rl --algos ppo-lag,ippo
    python benchmarks/rl_baselines.py report --root runs/rl --algos ppo-lag,ippo --plot docs/rl_curves.png \\
        --table docs/rl_table.md
    python benchmarks/rl_baselines.py publish --root runs/rl --algos ppo-lag --against policies/ppo_lag_paper_sim.zip
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from baselines.rl_stats import iqm_interval  # noqa: E402

STARTS = [("fixed", 0, False)] + [(str(s), s, True) for s in range(10)]


def evaluate_policy(algo: str, policy: Path, scenario: str, obstacles: bool = True) -> dict:
    """11 runs (fixed start + random starts 0-9) of one policy; per-run metrics and their summary."""
    import torch

    from formation_env.runner import run_episode

    torch.set_num_threads(1)
    overrides = {} if obstacles else {"obstacles": []}
    runs = []
    for label, seed, random_start in STARTS:
        ep = run_episode(scenario, algo, {"policy": str(policy)}, seed=seed, random_start=random_start,
                         overrides=overrides, label=label)
        m = ep.metrics
        runs.append({"start": label, "collisions": int(m["collisions"]),
                     "constraint_violations": int(m["constraint_violations"]),
                     "final_eps_p": float(m["final_formation_error_m"]), "success": bool(m["success"]),
                     "closed_loop_cost": float(m["closed_loop_cost"])})
    fe = [r["final_eps_p"] for r in runs]
    return {"policy": str(policy), "scenario": scenario, "obstacles": obstacles, "runs": runs,
            "collision_free_runs": sum(r["collisions"] == 0 for r in runs), "median_final_eps_p": float(np.median(fe)),
            "mean_collisions": float(np.mean([r["collisions"] for r in runs]))}


def seed_dirs(root: Path, algo: str) -> list[Path]:
    return sorted(p for p in (root / algo).glob("seed*") if (p / "policy.pt").is_file())


def cmd_eval(args) -> None:
    for algo in args.algos:
        for d in seed_dirs(args.root, algo):
            res = {"with_obstacles": evaluate_policy(algo, d / "policy.pt", args.scenario, True),
                   "obstacle_free": evaluate_policy(algo, d / "policy.pt", args.scenario, False)}
            (d / f"eval_{args.scenario}.json").write_text(json.dumps(res, indent=1))
            w, f = res["with_obstacles"], res["obstacle_free"]
            print(f"{algo} {d.name}: {w['collision_free_runs']}/11 collision-free, median final eps_p "
                  f"{w['median_final_eps_p']:.3f} m (obstacle-free variant {f['median_final_eps_p']:.3f} m)")


def _curves(dirs: list[Path], key: str) -> tuple[np.ndarray, np.ndarray]:
    recs = [json.loads((d / "policy.json").read_text())["curve"] for d in dirs]
    n = min(len(r) for r in recs)
    steps = np.array([r["robot_steps"] for r in recs[0][:n]], float)
    vals = np.array([[np.nan if r[i].get(key) is None else r[i][key] for i in range(n)] for r in recs], float)
    return steps, vals


def cmd_report(args) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (("eps_p_mean", "mean ε_p during rollouts [m]"), ("cost_per_robot_step", "cost per robot-step"),
            ("final_eps_p", "final ε_p of training episodes [m]"), ("lambda", "Lagrange multiplier λ"))
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4))
    rows = []
    for algo in args.algos:
        dirs = seed_dirs(args.root, algo)
        if not dirs:
            continue
        for ax, (key, title) in zip(axes, keys):
            steps, vals = _curves(dirs, key)
            stride = max(1, len(steps) // 100)
            pts = [iqm_interval(vals[~np.isnan(vals[:, i]), i]) if np.any(~np.isnan(vals[:, i]))
                   else (np.nan,) * 3 for i in range(0, len(steps), stride)]
            mid, lo, hi = (np.array(c) for c in zip(*pts))
            x = steps[::stride] / 1e6
            ax.plot(x, mid, label=f"{algo} ({len(dirs)} seeds)")
            ax.fill_between(x, lo, hi, alpha=0.25)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("robot-steps [M]")
        recs = [json.loads((d / "policy.json").read_text()) for d in dirs]
        evals = [json.loads((d / f"eval_{args.scenario}.json").read_text()) for d in dirs
                 if (d / f"eval_{args.scenario}.json").is_file()]
        one = len(dirs) == 1
        fmt = lambda t, p=3: (f"{t[0]:.{p}f} (1 seed: no interval)" if one  # noqa: E731
                              else f"{t[0]:.{p}f} [{t[1]:.{p}f}, {t[2]:.{p}f}]")
        row = {"algo": algo, "seeds": len(dirs), "robot_steps": int(np.median([r["robot_steps"] for r in recs])),
               "wall_min": float(np.median([r["wall_time_s"] for r in recs])) / 60,
               "machine": f"{recs[0]['machine']['processor']}, {recs[0]['machine']['cpu_count']} cores (shared), "
                          f"{recs[0]['machine']['torch_threads']} torch thread"}
        flat = []
        for rec in recs:
            e = np.array([r["eps_p_mean"] for r in rec["curve"]])
            n = len(e)
            a, b = e[int(0.8 * n):int(0.9 * n)], e[int(0.9 * n):]
            if len(a) and len(b):
                flat.append(f"{a.mean():.3f} → {b.mean():.3f}")
        row["flat"] = "; ".join(flat) or "-"
        if evals:
            row["eps_p"] = fmt(iqm_interval([e["with_obstacles"]["median_final_eps_p"] for e in evals]))
            row["free"] = fmt(iqm_interval([e["with_obstacles"]["collision_free_runs"] for e in evals]), 1)
            row["eps_p_free"] = fmt(iqm_interval([e["obstacle_free"]["median_final_eps_p"] for e in evals]))
        rows.append(row)
    axes[0].legend(fontsize=7)
    fig.suptitle("IQM over seeds, 95% percentile-bootstrap band", fontsize=9)
    fig.tight_layout()
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
    lines = [f"| algorithm (seeds) | median final ε_p on {args.scenario} [m] | collision-free runs of 11 | "
             "median final ε_p, obstacle-free variant [m] | budget: robot-steps per seed | wall time per seed | "
             "machine | rollout ε_p, 80-90% → 90-100% of training [m] |",
             "|---|---|---|---|---:|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r['algo']} ({r['seeds']}) | {r.get('eps_p', 'not evaluated')} | {r.get('free', '-')} | "
                     f"{r.get('eps_p_free', '-')} | {r['robot_steps']:,} | {r['wall_min']:.0f} min | {r['machine']} | "
                     f"{r['flat']} |")
    text = "# RL baselines over seeds (`benchmarks/rl_baselines.py report`)\n\n" + "\n".join(lines) + ("\n\nIQM over seeds [95% percentile-bootstrap interval]; per seed: the median over "
                               "the 11 starts.\n")
    print(text)
    if args.table:
        Path(args.table).write_text(text)


def _better(new: dict, old: dict) -> bool:
    n, o = new["with_obstacles"], old["with_obstacles"]
    return (n["collision_free_runs"], -n["median_final_eps_p"]) > (o["collision_free_runs"], -o["median_final_eps_p"])


def cmd_publish(args) -> None:
    for algo in args.algos:
        cands = [(json.loads((d / f"eval_{args.scenario}.json").read_text()), d) for d in seed_dirs(args.root, algo)
                 if (d / f"eval_{args.scenario}.json").is_file()]
        if not cands:
            print(f"{algo}: no evaluated seed under {args.root / algo}; run `eval` first")
            continue
        best, d = max(cands, key=lambda c: (c[0]["with_obstacles"]["collision_free_runs"],
                                            -c[0]["with_obstacles"]["median_final_eps_p"]))
        dest = Path(args.policies) / f"{algo}_{args.scenario}.pt"
        # the published policy of this name, and the previous revision's SB3 model of the same row (--against)
        against = [(algo, dest)] + [(a.partition("=")[0], Path(a.partition("=")[2])) if "=" in a else (algo, Path(a))
                                    for a in args.against]
        beaten = True
        for ctrl, old_file in ([] if args.force else [(c, p) for c, p in against if p.is_file()]):
            old = {"with_obstacles": evaluate_policy(ctrl, old_file, args.scenario, True)}
            w = old["with_obstacles"]
            print(f"{algo}: published {old_file}: {w['collision_free_runs']}/11 collision-free, median final eps_p "
                  f"{w['median_final_eps_p']:.3f} m")
            if not _better(best, old):
                print(f"{algo}: best seed {d.name} does not beat {old_file}; not published")
                beaten = False
        if not beaten:
            continue
        shutil.copyfile(d / "policy.pt", dest)
        rec = json.loads((d / "policy.json").read_text())
        rec["evaluation"] = best
        dest.with_suffix(".json").write_text(json.dumps(rec, indent=1))
        w = best["with_obstacles"]
        print(f"{algo}: published {d.name} to {dest}: {w['collision_free_runs']}/11 collision-free, median final "
              f"eps_p {w['median_final_eps_p']:.3f} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=("eval", "report", "publish"))
    ap.add_argument("--root", type=Path, default=Path("runs/rl"))
    ap.add_argument("--algos", type=lambda s: s.split(","), default=["ippo", "mappo", "ppo-lag", "mappo-lag"])
    ap.add_argument("--scenario", default="paper_sim")
    ap.add_argument("--plot", default=None)
    ap.add_argument("--table", default=None)
    ap.add_argument("--policies", default="policies")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--against", action="append", default=[],
                    help="another published policy the new one must beat, [CONTROLLER=]FILE "
                         "(e.g. policies/ppo_lag_paper_sim.zip, ppo-vec=policies/ppo_vec_paper_sim.zip)")
    args = ap.parse_args()
    {"eval": cmd_eval, "report": cmd_report, "publish": cmd_publish}[args.command](args)


if __name__ == "__main__":
    main()
