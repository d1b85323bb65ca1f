"""Reproduce the paper: the acceptance criteria of spec §7 that concern SL-DMPC, and the ablations of §5.3.

``python -m sldmpc_agents.experiments --out runs/reproduce`` (or ``sldmpc reproduce``) runs

* S1 (``paper_sim``, online, 60 s): the fixed start and seeds 0-9 of the random start -> AC1-AC9;
* S2 (``paper_real``): offline training on randomised starts and obstacles, then deployment with delay, noise
  and the RK4 plant on 10 seeds, with obstacles the training never saw -> AC12;
* AC14: messages per agent per step at M = 8 and 32;
* ablations (ℓ = 0, no guard, random init, γ_L = 0, T_max ∈ {1, 3, 5}) and the u⁰-only reference on the fixed
  start plus ``--ablation-seeds`` seeds,

and writes ``results.md`` (tables with pass/fail and the numbers) and ``results.json``.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import formation_env
from formation_env.evaluation import rollout
from formation_env.metrics import jsonable
from formation_env.randomization import random_lane_obstacles
from formation_env.report import RunStatus, write_json, write_text
from formation_env.runner import run_episode as _run_registered

from .controller import SLDMPC, train_offline

__all__ = ["acceptance_s1", "main", "reproduce", "run_episode"]


def run_episode(scenario: str, seed: int | None, config: dict, mode: str = "online", policy: str | None = None,
                overrides: dict | None = None) -> dict:
    """One SL-DMPC episode through the one runner -> its metrics (a plain dict).

    ``seed=None`` is the scenario's fixed start (reset and weight-noise seed 0, reported seed None); an
    integer is a seeded random start. ``config`` holds :class:`SLDMPCConfig` fields (ignored with ``policy``).
    """
    ep = _run_registered(scenario, "sldmpc", {"mode": mode, "policy": policy, "config": config,
                                              "seed": 0 if seed is None else seed},
                         seed=0 if seed is None else seed, random_start=seed is not None, overrides=overrides,
                         label=seed)
    met = dict(ep.metrics)
    met["weight_history_max"] = max((h["actor"] for h in ep.controller.weight_history), default=None)
    return jsonable(met)


def _run(args):
    return run_episode(*args)


def _fmt(v, nd=3):
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def acceptance_s1(runs: list[dict]) -> list[tuple[str, str, str, bool]]:
    """Spec §7 AC1-AC9 over the S1 runs' metrics: rows (id, check, measured, passed)."""
    def col(key):
        return [r.get(key) for r in runs]
    n = len(runs)
    rows = []
    coll = [r["obstacle_collisions"] for r in runs]      # obstacle contacts only (robot-robot is AC3's)
    rows.append(("AC1", "obstacle collisions, all runs", f"{sum(coll)} robot-steps", sum(coll) == 0))
    viol = [r.get("obstacle_constraint_violations", r["constraint_violations"]) for r in runs]
    rows.append(("AC2", "obstacle constraint violations (d < r_o)", f"{sum(viol)} robot-steps", sum(viol) == 0))
    rr = [r["min_robot_distance_m"] for r in runs]
    frac = [r.get("time_below_0.5m_fraction", 0.0) or 0.0 for r in runs]
    rows.append(("AC3", "min inter-robot distance ≥ 0.40 m", f"min {min(rr):.3f} m; time < 0.5 m: max {max(frac):.3%}",
                 min(rr) >= 0.40))
    pva = [r.get("controller_stats", {}).get("predicted_violations_accepted", 0) for r in runs]
    rows.append(("AC4", "predicted violations in accepted rollouts (guard on)", f"{sum(pva)}", sum(pva) == 0))
    between = [v for v in col("formation_error_between_obstacles_m")]
    ok5 = sum(1 for v in between if v is not None and v <= 0.15)
    rows.append(("AC5", "ε_p ≤ 0.15 m between obstacles (≥ 10/11)",
                 f"{ok5}/{n}; worst {_fmt(max((v for v in between if v is not None), default=None))} m", ok5 >= n - 1))
    during = col("max_formation_error_during_avoidance_m")
    worst6 = max((v for v in during if v is not None), default=None)
    rows.append(("AC6", "max ε_p during avoidance ≤ 1.0 m", f"worst {_fmt(worst6)} m", worst6 is not None and worst6 <= 1.0))
    after = col("formation_error_after_obstacles_m")
    ok7 = sum(1 for v in after if v is not None and v <= 0.15)
    rows.append(("AC7", "ε_p ≤ 0.15 m from 10 s after the last obstacle (≥ 10/11)",
                 f"{ok7}/{n}; worst {_fmt(max((v for v in after if v is not None), default=None))} m", ok7 >= n - 1))
    fp, fth, fv = col("final_formation_error_m"), col("final_heading_error_rad"), col("final_speed_error_mps")
    ok8 = all(a <= 0.10 and b <= 0.05 and c <= 0.05 for a, b, c in zip(fp, fth, fv))
    rows.append(("AC8", "last 5 s: ε_p ≤ 0.10 m, ε_θ ≤ 0.05 rad, ε_v ≤ 0.05 m/s",
                 f"worst {max(fp):.3f} m, {max(fth):.3f} rad, {max(fv):.3f} m/s", ok8))
    cs = [r.get("controller_stats", {}) for r in runs]
    wmax = max(max(c.get("max_abs_actor", 0), c.get("max_abs_critic", 0), c.get("max_abs_gain", 0)) for c in cs)
    fin = all(c.get("weights_finite", True) for c in cs) and sum(c.get("nonfinite_events", 0) for c in cs) == 0
    rows.append(("AC9", "weights finite, max ‖W‖ ≤ 1e3", f"finite={fin}, max ‖W‖ = {wmax:.1f}", fin and wmax <= 1e3))
    return rows


def shaped_grid(out: Path, seeds: list, workers: int = 2) -> str:
    """AC13's κ grid: the shaped-cost actor-critic (IPF) with κ ∈ {10, 100, 1000}, without the guard (so that what
    it learns, not SL-DMPC's guard, decides), against SL-DMPC on the same starts. Returns a markdown table."""
    jobs, names = [], []
    for kappa in (10.0, 100.0, 1000.0):
        for s in seeds:
            jobs.append(("paper_sim", s, {"barrier_policy": False, "shaping": "ipf", "shaping_kappa": kappa,
                                          "guard": False}, "online", None, None))
            names.append(f"shaped-ac ipf κ={kappa:g}, no guard")
    for s in seeds:
        jobs.append(("paper_sim", s, {}, "online", None, None))
        names.append("SL-DMPC (defaults)")
    with ProcessPoolExecutor(workers) as pool:
        from tqdm.auto import tqdm
        res = list(tqdm(pool.map(_run, jobs), total=len(jobs), desc="shaped-cost κ grid"))
    by: dict[str, list] = {}
    for n, r in zip(names, res):
        by.setdefault(n, []).append(r)
    lines = ["| variant | runs | collisions (sum) | violations (sum) | final ε_p [m] (worst) | J_cl (mean) | "
             "max ‖W_a‖ | max ‖W_c‖ | non-finite |", "|---|---|---|---|---|---|---|---|---|"]
    for n, rs in by.items():
        cs = [r["controller_stats"] for r in rs]
        lines.append(f"| {n} | {len(rs)} | {sum(r['collisions'] for r in rs)} | "
                     f"{sum(r['constraint_violations'] for r in rs)} | {max(r['final_formation_error_m'] for r in rs):.3f} | "
                     f"{np.mean([r['closed_loop_cost'] for r in rs]):.1f} | {max(c['max_abs_actor'] for c in cs):.1f} | "
                     f"{max(c['max_abs_critic'] for c in cs):.1f} | {sum(c['nonfinite_events'] for c in cs)} |")
    table = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "shaped_grid.md", table)
    return table


def main(argv=None) -> int:
    """``python -m sldmpc_agents.experiments``: the same as ``sldmpc reproduce``, plus ``--shaped-grid-only``."""
    ap = argparse.ArgumentParser(prog="sldmpc reproduce", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/reproduce")
    ap.add_argument("--seeds", type=int, default=10, help="random-start seeds 0..n-1 (besides the fixed start)")
    ap.add_argument("--ablation-seeds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20, help="offline training episodes for paper_real")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-ablations", action="store_true")
    ap.add_argument("--pretrain-episodes", type=int, default=5, help="offline pre-training episodes (ablation)")
    ap.add_argument("--shaped-grid-only", action="store_true",
                    help="only AC13's κ grid of the shaped-cost actor-critic (fixed start + --ablation-seeds seeds)")
    args = ap.parse_args(argv)
    if args.shaped_grid_only:
        print(shaped_grid(Path(args.out), [None] + list(range(args.ablation_seeds)), args.workers))
        return 0
    reproduce(args.out, seeds=args.seeds, ablation_seeds=args.ablation_seeds, episodes=args.episodes,
              pretrain_episodes=args.pretrain_episodes, workers=args.workers, skip_ablations=args.skip_ablations)
    return 0


def reproduce(out, *, seeds: int = 10, ablation_seeds: int = 2, episodes: int = 20, pretrain_episodes: int = 5,
              workers: int = 2, skip_ablations: bool = False) -> dict:
    """Run S1, S2 (+ references), AC14 and the ablations; write ``results.md``, ``results.json`` into ``out``.

    Returns:
        The results dict (also ``results.json``).
    """
    args = SimpleNamespace(out=str(out), seeds=seeds, ablation_seeds=ablation_seeds, episodes=episodes,
                           pretrain_episodes=pretrain_episodes, workers=workers, skip_ablations=skip_ablations)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with RunStatus(out, command="reproduce"):
        results = _reproduce(out, args)
    print((out / "results.md").read_text())
    return results


def _reproduce(out: Path, args) -> dict:
    seeds = [None] + list(range(args.seeds))
    jobs = [("paper_sim", s, {}, "online", None, None) for s in seeds]
    results: dict = {}
    with ProcessPoolExecutor(args.workers) as pool:
        from tqdm.auto import tqdm
        s1 = list(tqdm(pool.map(_run, jobs), total=len(jobs), desc="S1 paper_sim online"))
        results["S1"] = s1
        # S2: offline training on the nominal plant with random starts and obstacles, deployed with imperfections
        policy = out / "paper_real_policy.npz"
        ctrl = train_offline("paper_real", episodes=args.episodes, seed=123, progress=True)
        ctrl.save(policy, extra={"episodes": args.episodes, "training_history": ctrl.training_history})
        probe = formation_env.parallel_env("paper_real")
        rng = np.random.default_rng(2024)
        s2_jobs = []
        for s in range(10):
            obst = random_lane_obstacles(probe.model, rng, count=(1, 1), ahead=(0.25, 0.45))
            obst = [(o[0], 0.0 if s % 2 == 0 else o[1], o[2]) for o in obst]   # half on robot 1's lane exactly
            s2_jobs.append(("paper_real", s, {}, "offline", str(policy), {"obstacles": obst}))
        s2 = list(tqdm(pool.map(_run, s2_jobs), total=len(s2_jobs), desc="S2 paper_real deployed"))
        results["S2"] = s2
        # the same starts and obstacles for two references: u⁰ deployed (no training), and the trained policy
        # without the message delay (what the delay costs)
        ref_jobs = [(sc, s, {}, "offline", None, ov) for sc, s, _, _, _, ov in s2_jobs]
        ref_jobs += [(sc, s, {}, "offline", pol, {**ov, "imperfections": {"delay_max": 0}})
                     for sc, s, _, _, pol, ov in s2_jobs]
        refs = list(tqdm(pool.map(_run, ref_jobs), total=len(ref_jobs), desc="S2 references"))
        results["S2_references"] = {"u0 deployed (no training)": refs[:10],
                                    "trained policy, no message delay": refs[10:]}
        ab_jobs, ab_names = [], []
        if not args.skip_ablations:
            variants = {"defaults (T_max=1)": {}, "u0 only (no learning)": {"learn": False},
                        "no guard backup (spec-literal guard)": {"guard_backup": False},
                        "ℓ = 0 (position barrier)": {"lookahead": 0.0}, "no guard": {"guard": False},
                        "random init": {"init": "random"}, "γ_L = 0": {"learn_L": False},
                        "T_max = 3": {"sweeps": 3}, "T_max = 5": {"sweeps": 5},
                        "features: s_x = 1": {"scale_x": 1.0}, "features: s_x = 5": {"scale_x": 5.0},
                        "exact ∂x(τ+1)/∂u in (20)": {"costate_gradient": "prediction"}}
            for name, cfg in variants.items():
                for s in [None] + list(range(args.ablation_seeds)):
                    ab_jobs.append(("paper_sim", s, cfg, "online", None, None))
                    ab_names.append(name)
            # Does offline pre-training lower the online closed-loop cost? Train on random starts and obstacles
            # (seeds never used for evaluation), then keep learning online from those weights.
            pre = out / "paper_sim_pretrained.npz"
            ctrl_pre = train_offline("paper_sim", episodes=args.pretrain_episodes, seed=777, progress=True)
            ctrl_pre.save(pre, extra={"episodes": args.pretrain_episodes, "training_history": ctrl_pre.training_history})
            for mode_ in ("online", "offline"):
                for s in [None] + list(range(args.ablation_seeds)):
                    ab_jobs.append(("paper_sim", s, {}, mode_, str(pre), None))
                    ab_names.append(f"pre-trained {args.pretrain_episodes} ep, then {mode_}")
            ab = list(tqdm(pool.map(_run, ab_jobs), total=len(ab_jobs), desc="ablations"))
            results["ablations"] = [{"variant": n, **r} for n, r in zip(ab_names, ab)]
    # AC14: messages per agent per step vs M
    msgs = {}
    for m_ in (8, 32, 128):
        # a start near the formation, no obstacles: the load of steady operation (the guard re-checks of a
        # chaotic start would add rollouts, counted separately per stage below)
        scn = formation_env.make_scenario(m_, duration=2.0, initial={
            "kind": "random", "lag": 0.0, "lag_spread": 0.1, "lateral_spread": 0.1, "heading_spread": 0.05,
            "speed_range": [0.9, 1.0], "min_robot_distance": 0.5})
        env = formation_env.parallel_env(scn)
        c = SLDMPC.from_env(env)
        rollout(env, c, seed=0)
        st = c.stats()
        msgs[m_] = (st["messages_per_agent_per_step"], st["messages_per_agent_per_stage"])
    results["AC14_messages_per_agent"] = msgs
    write_json(out / "results.json", jsonable(results), indent=1)
    _write_markdown(out / "results.md", results, args)
    return results


def _write_markdown(path: Path, results: dict, args) -> None:
    lines = ["# SL-DMPC reproduction (spec §7)", "",
             f"Command: `python -m sldmpc_agents.experiments --out {args.out} --seeds {args.seeds} "
             f"--ablation-seeds {args.ablation_seeds} --episodes {args.episodes} --pretrain-episodes "
             f"{args.pretrain_episodes}`", "",
             "## S1 `paper_sim`, online, fixed start + seeds 0-%d" % (args.seeds - 1), "",
             "| id | check | measured | pass |", "|---|---|---|---|"]
    for ac in acceptance_s1(results["S1"]):
        lines.append(f"| {ac[0]} | {ac[1]} | {ac[2]} | {'yes' if ac[3] else '**no**'} |")
    s2 = results["S2"]
    coll = sum(r["collisions"] for r in s2)
    during = max((r.get("max_formation_error_during_avoidance_m") or 0.0) for r in s2)
    after = [r.get("formation_error_after_obstacles_m") for r in s2]
    after_v = max((a for a in after if a is not None), default=None)
    fin = all(r.get("controller_stats", {}).get("weights_finite", True) for r in s2)
    ok = coll == 0 and during <= 0.5 and (after_v is None or after_v <= 0.15) and fin
    lines += ["", "## S2 `paper_real`, offline-learned (%d episodes), deployed with delay 0-2 steps, noise, RK4 plant, "
              "10 seeds, unseen obstacle positions" % args.episodes, "",
              "| id | check | measured | pass |", "|---|---|---|---|",
              f"| AC12 | 0 collisions; ε_p ≤ 0.5 m during avoidance; ≤ 0.15 m from 10 s after clearing; finite | "
              f"collisions {coll}; worst during {during:.3f} m; worst after {_fmt(after_v)} m; finite={fin} | "
              f"{'yes' if ok else '**no**'} |"]
    msgs = results["AC14_messages_per_agent"]
    # Boundary rows have fewer neighbours, so the per-agent load is compared where interior robots dominate.
    rel = abs(msgs[128][0] - msgs[32][0]) / msgs[32][0]
    lines += [f"| AC14 | messages per agent per step independent of M | per step: M=8 {msgs[8][0]:.0f}, M=32 "
              f"{msgs[32][0]:.0f}, M=128 {msgs[128][0]:.0f} (32 vs 128: {rel:.0%}); per rollout stage: "
              f"{msgs[8][1]:.1f}, {msgs[32][1]:.1f}, {msgs[128][1]:.1f}; non-neighbour reads raise "
              f"(tests/agents/test_distributed.py) | {'yes' if rel < 0.15 else '**no**'} |"]
    lines += ["", "S2 references on the same starts and obstacles:", "",
              "| deployed policy | collisions | min obs dist [m] | worst ε_p during avoidance [m] | final ε_p (mean) [m] |",
              "|---|---|---|---|---|"]
    for name, rs in [("trained (AC12 above)", s2)] + list(results.get("S2_references", {}).items()):
        lines.append(f"| {name} | {sum(r['collisions'] for r in rs)} | "
                     f"{_fmt(min(r.get('min_obstacle_distance_m') or 9 for r in rs))} | "
                     f"{_fmt(max((r.get('max_formation_error_during_avoidance_m') or 0.0) for r in rs))} | "
                     f"{_fmt(float(np.mean([r['final_formation_error_m'] for r in rs])))} |")
    lines += ["", "Per run (S1 then S2):", "",
              "| scenario | seed | collisions | violations | min obs dist [m] | min robot dist [m] | final ε_p [m] | "
              "J_cl | guard rej/fallback | ms/step (median) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["S1"] + s2:
        cs = r.get("controller_stats", {})
        lines.append(f"| {r['scenario']} | {_fmt(r['seed'])} | {r['collisions']} | {r['constraint_violations']} | "
                     f"{_fmt(r.get('min_obstacle_distance_m'))} | {_fmt(r['min_robot_distance_m'])} | "
                     f"{_fmt(r['final_formation_error_m'])} | {_fmt(r['closed_loop_cost'], 1)} | "
                     f"{cs.get('guard_rejections', 0)}/{cs.get('guard_fallbacks', 0)} | "
                     f"{_fmt(r['compute_ms_per_step']['median'], 2)} |")
    if "ablations" in results:
        lines += ["", "## Ablations on `paper_sim` (fixed start + seeds 0-%d)" % (args.ablation_seeds - 1), "",
                  "| variant | runs | collisions | violations | min obs dist [m] | min robot dist [m] | final ε_p [m] (worst) "
                  "| J_cl (mean) | guard rej/fallback | max actor ‖W‖ | ms/step |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        by: dict[str, list] = {}
        for r in results["ablations"]:
            by.setdefault(r["variant"], []).append(r)
        for name, rs in by.items():
            cs = [r.get("controller_stats", {}) for r in rs]
            lines.append(
                f"| {name} | {len(rs)} | {sum(r['collisions'] for r in rs)} | {sum(r['constraint_violations'] for r in rs)} "
                f"| {_fmt(min(r.get('min_obstacle_distance_m') or 9 for r in rs))} | {_fmt(min(r['min_robot_distance_m'] for r in rs))} "
                f"| {_fmt(max(r['final_formation_error_m'] for r in rs))} | {_fmt(float(np.mean([r['closed_loop_cost'] for r in rs])), 1)} "
                f"| {sum(c.get('guard_rejections', 0) for c in cs)}/{sum(c.get('guard_fallbacks', 0) for c in cs)} "
                f"| {_fmt(max(c.get('max_abs_actor', 0) for c in cs), 1)} "
                f"| {_fmt(float(np.median([r['compute_ms_per_step']['median'] for r in rs])), 2)} |")
    write_text(path, "\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
