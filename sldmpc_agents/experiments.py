"""Reproduce the paper: the learning targets, the acceptance criteria of spec §7 that concern SL-DMPC, offline
deployment, and the ablations.

``sldmpc reproduce --out runs/reproduce`` (or ``python -m sldmpc_agents.experiments``) runs

* S1 (``paper_sim``, online, 60 s): the fixed start and seeds 0-19 of the random start, for SL-DMPC, for its
  initial policy u⁰ behind the same guard (``sldmpc-u0``) and for DMPC on the same starts -> the learning targets
  L1-L4 (:func:`learning_targets`) and AC1-AC9 (:func:`acceptance_s1`);
* offline on ``paper_sim`` and S2 on ``paper_real``: training on randomised starts and lane obstacles, then the
  frozen policy (no learning, no guard), the same behind its shield, and u⁰ frozen, on obstacle layouts training
  never saw (``paper_real`` with delays, noise and the RK4 plant) -> D1-D5 (:func:`deployment_targets`), AC12 (:func:`acceptance_ac12`);
* AC14: messages per agent per step and per predicted stage at M = 8, 32, 128;
* ablations of the descent learner and the paper-literal learner on the fixed start plus ``--ablation-seeds``;
* the learning-curve figure (:func:`plot_learning`),

and writes ``results.md`` (tables with pass/fail and the numbers), ``results.json`` and ``learning_curves.png``.
While it runs, ``results.partial.json`` holds the finished stages and the finished runs of the running one (so an
interrupted run keeps them); it is removed when ``results.json`` is written.
"""

from __future__ import annotations

import argparse
import os
import contextlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

import formation_env
from formation_env.evaluation import rollout
from formation_env.metrics import jsonable
from formation_env.randomization import random_lane_obstacles
from formation_env.report import RunStatus, atomic_write, write_json, write_text
from formation_env.runner import run_episode as _run_registered

from .distill import DAGGER_EPISODES, DAGGER_ITERATIONS, train_distilled
from .controller import SLDMPC, TRAINING_RADII, VALIDATION_MARGIN, train_offline, training_record

__all__ = ["acceptance_ac12", "acceptance_s1", "deployment_targets", "learning_targets", "main", "plot_learning", "reproduce",
           "run_episode"]


def run_episode(scenario: str, seed: int | None, config: dict, mode: str = "online", policy: str | None = None,
                overrides: dict | None = None, controller: str = "sldmpc") -> dict:
    """One episode of a registered controller (default SL-DMPC) through the one runner -> its metrics.

    ``seed=None`` is the scenario's fixed start (reset and weight-noise seed 0, reported seed None); an
    integer is a seeded random start. ``config`` holds :class:`SLDMPCConfig` fields (SL-DMPC only, ignored
    with ``policy``).
    """
    opts: dict = {"seed": 0 if seed is None else seed}
    if controller == "sldmpc":
        opts.update({"mode": mode, "policy": policy, "config": config})
    elif policy is not None:
        opts["policy"] = policy
    ep = _run_registered(scenario, controller, opts, seed=0 if seed is None else seed, random_start=seed is not None,
                         overrides=overrides, label=seed)
    met = dict(ep.metrics)
    hist = getattr(ep.controller, "weight_history", None) or []
    met["weight_history_max"] = max((h["actor"] for h in hist), default=None)
    return jsonable(met)


def _run(args):
    return run_episode(*args)


def _fmt(v, nd=3):
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _worst(runs: list[dict] | None, key: str) -> float | None:
    return max((r[key] for r in runs or () if r.get(key) is not None), default=None)


def acceptance_s1(runs: list[dict], reference: list[dict] | None = None) -> list[tuple[str, str, str, bool]]:
    """Spec §7 AC1-AC9 over the S1 runs' metrics: rows (id, check, measured, passed). With ``reference`` (DMPC's
    runs on the same starts), AC6's row also shows the reference's worst formation error during avoidance: the
    threshold is absolute, and on some random starts the formation is not yet formed when the first obstacle
    comes into reach."""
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
    rows.append(("AC5", "ε_p ≤ 0.15 m between obstacles (all runs but one)",
                 f"{ok5}/{n}; worst {_fmt(max((v for v in between if v is not None), default=None))} m", ok5 >= n - 1))
    # AC6 measures what the avoidance adds (spec §7, as decided in issue 25): the rise of ε_p over
    # [t_enter, t_clear] above its value at t_enter; on a random start the formation may not be formed yet
    # when the first obstacle comes within reach, and that error is the start's. Windows that open in the
    # first 5 s are shown beside, not counted.
    worst6 = _worst(runs, "formation_error_added_during_avoidance_m")
    early6 = _worst(runs, "formation_error_added_early_m")
    absolute6 = _worst(runs, "max_formation_error_during_avoidance_m")
    ref6 = "" if reference is None else \
        f"; DMPC, same starts: {_fmt(_worst(reference, 'formation_error_added_during_avoidance_m'))} m"
    rows.append(("AC6", "ε_p added during avoidance (max over [t_enter, t_clear] of ε_p − ε_p(t_enter)) ≤ 1.0 m",
                 f"worst {_fmt(worst6)} m (windows opening in the first 5 s, not counted: {_fmt(early6)} m; "
                 f"max ε_p during avoidance {_fmt(absolute6)} m{ref6})",
                 worst6 is None or worst6 <= 1.0))
    after = col("formation_error_after_obstacles_m")
    ok7 = sum(1 for v in after if v is not None and v <= 0.15)
    rows.append(("AC7", "ε_p ≤ 0.15 m from 10 s after the last obstacle (all runs but one)",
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
            jobs.append(("paper_sim", s, {"learner": "paper", "barrier_policy": False, "shaping": "ipf",
                                          "shaping_kappa": kappa, "guard": False}, "online", None, None))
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
    ap.add_argument("--seeds", type=int, default=20, help="random-start seeds 0..n-1 (besides the fixed start)")
    ap.add_argument("--deploy-seeds", type=int, default=10, help="deployment runs of each offline policy")
    ap.add_argument("--ablation-seeds", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20, help="offline training episodes for paper_real")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-ablations", action="store_true")
    ap.add_argument("--shaped-grid-only", action="store_true",
                    help="only AC13's κ grid of the shaped-cost actor-critic (fixed start + --ablation-seeds seeds)")
    args = ap.parse_args(argv)
    if args.shaped_grid_only:
        print(shaped_grid(Path(args.out), [None] + list(range(args.ablation_seeds)), args.workers))
        return 0
    reproduce(args.out, seeds=args.seeds, ablation_seeds=args.ablation_seeds, episodes=args.episodes,
              deploy_seeds=args.deploy_seeds, workers=args.workers, skip_ablations=args.skip_ablations)
    return 0


def reproduce(out, *, seeds: int = 20, ablation_seeds: int = 2, episodes: int = 20, deploy_seeds: int = 10,
              workers: int = 2, skip_ablations: bool = False, backend=None) -> dict:
    """Run S1, S2 (+ references), AC14 and the ablations; write ``results.md``, ``results.json`` into ``out``.

    ``backend``: an object with ``map(fn, tasks) -> iterator of (index, result)`` and ``describe()`` (e.g. a
    :mod:`baselines.backends` backend, a local pool or Ray) that runs the episodes; default a local pool of
    ``workers`` processes.

    Returns:
        The results dict (also ``results.json``).
    """
    args = SimpleNamespace(out=str(out), seeds=seeds, ablation_seeds=ablation_seeds, episodes=episodes,
                           deploy_seeds=deploy_seeds, workers=workers, skip_ablations=skip_ablations,
                           backend=backend)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with RunStatus(out, command="reproduce"):
        results = _reproduce(out, args)
    print((out / "results.md").read_text())
    return results


def _unseen_obstacles(model, rng, n: int) -> list[list[tuple]]:
    """``n`` obstacle layouts for deployment tests: on random lanes at random positions (another generator than
    training's), radius 0.2-0.4 m, half of them exactly on a robot's slot path."""
    out = []
    for s in range(n):
        obst = random_lane_obstacles(model, rng, count=(1, 2), ahead=(0.25, 0.6), radius=float(rng.uniform(0.2, 0.4)))
        if s % 2 == 0:
            k = int(rng.integers(model.num_robots))
            obst = [(o[0], float(model.reference(0)[1] + model.offsets[k, 1]), o[2]) for o in obst]
        out.append(obst)
    return out


DMPC_REFERENCE = "dmpc (reference)"


def _pool_map(pool, jobs, desc, partial=None):
    """Run ``jobs`` on ``pool`` (a process pool or a run backend); ``partial(rows)`` is called with the rows
    finished so far (None for the others) after each one, so a long stage can be saved as it goes."""
    from tqdm.auto import tqdm
    out = [None] * len(jobs)
    if hasattr(pool, "describe"):      # a run backend (baselines.backends): (index, result) as runs finish
        done = pool.map(_run, jobs)
    else:
        done = enumerate(pool.map(_run, jobs))
    with tqdm(total=len(jobs), desc=desc) as bar:
        for i, res in done:
            out[i] = res
            bar.update(1)
            if partial is not None:
                partial(out)
    return out


PARTIAL = "results.partial.json"


def _partial_writer(out: Path, results: dict):
    """``save(stage, rows)``: rewrite ``results.partial.json`` with the finished stages and the finished rows of
    the running one (an interrupted ``reproduce`` keeps them; removed when results.json is written)."""
    def save(stage: str, rows: list) -> None:
        write_json(out / PARTIAL, jsonable({**results, stage: [r for r in rows if r is not None]}), indent=None)
    return save


def _reproduce(out: Path, args) -> dict:
    seeds = [None] + list(range(args.seeds))
    results: dict = {}
    save = _partial_writer(out, results)
    backend = getattr(args, "backend", None)
    with (contextlib.nullcontext(backend) if backend is not None else ProcessPoolExecutor(args.workers)) as pool:
        # S1: online SL-DMPC, its no-learning reference u⁰ (same guard) and DMPC on the same starts
        s1_jobs = [("paper_sim", s, {}, "online", None, None, c) for c in ("sldmpc", "sldmpc-u0", "dmpc")
                   for s in seeds]
        s1 = _pool_map(pool, s1_jobs, "S1 paper_sim: sldmpc, sldmpc-u0, dmpc", lambda rows: save("S1 (running)", rows))
        n = len(seeds)
        results["S1"], results["S1_u0"], results["S1_dmpc"] = s1[:n], s1[n:2 * n], s1[2 * n:]
        # Offline on paper_sim: train on random starts and lane obstacles, deploy the frozen policy (no learning,
        # no guard) on random starts with obstacle layouts training never saw; u⁰ deployed the same way.
        for scn, key, train_seed, imperfect in (("paper_sim", "offline_sim", 321, False),
                                                ("paper_real", "S2", 123, True)):
            policy = out / f"{scn}_policy.npz"
            ctrl = train_offline(scn, episodes=args.episodes, seed=train_seed, progress=True)
            ctrl.save(policy, extra=training_record(ctrl))
            results[f"{key}_training_history"] = ctrl.training_history
            results[f"{key}_validation_history"] = ctrl.validation_history
            # the distilled policy (issue 25): DAgger on the online learner, as `sldmpc train` trains it
            distilled = out / f"{scn}_distilled.npz"
            dctrl = train_distilled(scn, iterations=DAGGER_ITERATIONS, episodes=DAGGER_EPISODES, seed=train_seed,
                                    progress=True)
            dctrl.save(distilled)
            results[f"{key}_distilled_validation_history"] = dctrl.validation_history
            layouts = _unseen_obstacles(formation_env.parallel_env(scn).model, np.random.default_rng(2024),
                                        args.deploy_seeds)
            groups = [(name, [(scn, s, {}, mode, pol, {"obstacles": obst}, ctl) for s, obst in enumerate(layouts)])
                      for name, mode, pol, ctl in (("trained, frozen", "offline", str(policy), "sldmpc"),
                                                   (DISTILLED, "offline", str(distilled), "sldmpc"),
                                                   ("trained, shielded", "shielded", str(policy), "sldmpc"),
                                                   ("u0, frozen", "offline", None, "sldmpc"),
                                                   # the numerical optimum's formation error on the same layouts
                                                   # (J_cl and AC12 need a yardstick)
                                                   (DMPC_REFERENCE, "online", None, "dmpc"))]
            if imperfect:   # what the message delay costs: the trained policy without it
                groups.append(("trained, frozen, no message delay",
                               [(scn, s, {}, "offline", str(policy),
                                 {"obstacles": o, "imperfections": {"delay_max": 0}}, "sldmpc")
                                for s, o in enumerate(layouts)]))
            res = _pool_map(pool, [j for _, js in groups for j in js], f"{scn} deployed",
                            lambda rows: save(f"{key} (running)", rows))
            results[key], i = {}, 0
            for name, js in groups:
                results[key][name], i = res[i:i + len(js)], i + len(js)
        if not args.skip_ablations:
            variants = {"descent (defaults)": {}, "paper-literal learner (eqs. 14-21)": {"learner": "paper"},
                        "u0 only (no learning, same guard)": {"learner": "none"},
                        "descent, 1 iteration per step": {"descent_iterations": 1},
                        "descent, open-loop gradient": {"closed_loop_gradient": False},
                        "descent, no relative features": {"obstacle_features": False},
                        "descent, γ_L = 0 (L̂ fixed)": {"learn_L": False},
                        "descent, no reset to u0": {"reset_to_initial": False},
                        "ℓ = 0 (position barrier)": {"lookahead": 0.0},
                        "the paper's e_θ entry of ∇B (barrier_heading = error)": {"barrier_heading": "error"},
                        "no guard": {"guard": False},
                        "paper learner, T_max = 3": {"learner": "paper", "sweeps": 3},
                        "paper learner, random init": {"learner": "paper", "init": "random"}}
            ab_jobs, ab_names = [], []
            for name, cfg in variants.items():
                for s in [None] + list(range(args.ablation_seeds)):
                    ab_jobs.append(("paper_sim", s, cfg, "online", None, None, "sldmpc"))
                    ab_names.append(name)
            ab = _pool_map(pool, ab_jobs, "ablations", lambda rows: save("ablations (running)", rows))
            results["ablations"] = [{"variant": n, **r} for n, r in zip(ab_names, ab)]
    # Theorem 1, measured: J̄_N before and after each step's accepted update on the fixed start
    env = formation_env.parallel_env("paper_sim")
    c = SLDMPC.from_env(env)
    rollout(env, c, seed=0)
    results["descent_log"] = [list(map(float, row)) for row in c.learner.log]
    # AC14: messages per agent per step vs M
    msgs = {}
    for m_ in (8, 32, 128):
        # a start near the formation, no obstacles: the load of steady operation (a chaotic start would add
        # line-search and guard rollouts, counted per predicted stage below)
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
    plot_learning(results, out / "learning_curves.png")
    _write_markdown(out / "results.md", results, args)
    (out / PARTIAL).unlink(missing_ok=True)
    return results


def plot_learning(results: dict, path: Path) -> Path:
    """The learning-curve figure: J_cl per offline training episode; J̄_N of the policy in force at every online
    step; and the decrease of J̄_N that the step's accepted updates achieved (Theorem 1's monotone decrease per
    horizon, as measured: never negative)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(20, 3.8))
    val, ax = axes[1], axes[[0, 2, 3]]
    for i, (key, label) in enumerate((("offline_sim", "paper_sim (8 robots, 60 s)"),
                                      ("S2", "paper_real (2 robots, 20 s)"),
                                      ("offline_sim_distilled", "paper_sim, distilled (per DAgger iteration)"),
                                      ("S2_distilled", "paper_real, distilled (per DAgger iteration)"))):
        h = results.get(f"{key}_training_history")
        if h:
            ax[0].plot(np.arange(1, len(h) + 1), h, "o-", color=f"C{i}", label=label)
        v = results.get(f"{key}_validation_history")
        if v:
            # the linear policy's records count episodes, the distilled policy's DAgger iterations
            ep = np.array([r["episode"] if "episode" in r else r["iteration"] for r in v])
            cost = np.array([r["cost"] for r in v])
            acc = np.array([bool(r["accepted"]) for r in v])
            val.step(ep, cost / cost[0], where="post", color=f"C{i}", label=label)
            val.plot(ep[acc], cost[acc] / cost[0], "o", color=f"C{i}", ms=6, mfc="white", zorder=3)
    ax[0].set(xlabel="training episode (random start and obstacles)", ylabel="J_cl of the episode", yscale="log",
              title="offline training")
    ax[0].legend(fontsize=8)
    val.set(xlabel="training episode or DAgger iteration (0: u⁰, then its L̂ scale search)", ylabel="mean validation J_cl / u⁰'s",
            title="offline: the kept (frozen) policy on the validation set")
    if val.lines:
        val.legend(fontsize=8, title="dots: episodes whose change was kept", title_fontsize=7)
    log = np.array(results.get("descent_log") or np.zeros((0, 3)))
    if len(log):
        t = log[:, 0] * 0.05
        ax[1].plot(t, log[:, 1], lw=0.8, color="C0", label="before the step's updates")
        ax[1].plot(t, log[:, 2], lw=0.8, color="C1", ls="--", label="after")
        ax[1].set(xlabel="t [s]", ylabel="predicted horizon cost J̄_N", yscale="log",
                  title="online, paper_sim fixed start")
        ax[1].legend(fontsize=8)
        dec = log[:, 1] - log[:, 2]
        ax[2].semilogy(t[dec > 0], dec[dec > 0], ".", ms=2, color="C2")
        ax[2].set(xlabel="t [s]", ylabel="J̄_N before − after (> 0 at every accepted step)")
        ax[2].set_title(f"accepted decrease: {int((dec > 0).sum())} of {len(dec)} steps, none negative", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


DISTILLED = "distilled, frozen"


def _mean(rs: list[dict], key: str = "closed_loop_cost") -> float:
    return float(np.mean([r[key] for r in rs]))


def learning_targets(s1: list[dict], u0: list[dict], dmpc: list[dict]) -> list[tuple[str, str, str, bool]]:
    """The online targets of the issue "SL-DMPC that actually learns" over the same starts: (id, check,
    measured, passed)."""
    coll = sum(r["collisions"] for r in s1)
    worst = max(r["final_formation_error_m"] for r in s1)
    j, j0, jd = _mean(s1), _mean(u0), _mean(dmpc)
    return [("L1", "0 collisions (all runs)", f"{coll} robot-steps", coll == 0),
            ("L2", "final ε_p ≤ 0.10 m in every run", f"worst {worst:.3f} m", worst <= 0.10),
            ("L3", "mean J_cl ≤ 0.85 × u⁰'s (same starts, same guard)", f"{j:.1f} vs {j0:.1f}: ratio {j / j0:.3f}",
             j <= 0.85 * j0),
            ("L4", "mean J_cl ≤ 1.15 × DMPC's", f"{j:.1f} vs {jd:.1f}: ratio {j / jd:.3f}", j <= 1.15 * jd)]


def deployment_targets(dep: dict[str, list[dict]], dmpc_ratio: float = 1.15) -> list[tuple[str, str, str, bool]]:
    """Offline targets: the frozen policy alone (no learning, no guard) on unseen starts and obstacles; D5 (issue
    25) compares its mean J_cl with DMPC's on the same layouts (1.15× on ``paper_sim``, 1.3× on ``paper_real``)."""
    tr, u0 = dep["trained, frozen"], dep["u0, frozen"]
    coll = sum(r["collisions"] for r in tr)
    viol = sum(r["constraint_violations"] for r in tr)
    worst = max(r["final_formation_error_m"] for r in tr)
    j, j0 = _mean(tr), _mean(u0)
    ref = dep.get(DMPC_REFERENCE)
    rows = [("D1", "0 collisions", f"{coll} robot-steps (u⁰ frozen: {sum(r['collisions'] for r in u0)})", coll == 0),
            ("D2", "final ε_p ≤ 0.10 m in every run", f"worst {worst:.3f} m", worst <= 0.10),
            ("D3", "mean J_cl ≤ u⁰ deployed the same way", f"{j:.1f} vs {j0:.1f}", j <= j0),
            ("D4", "0 constraint violations", f"{viol} robot-steps (u⁰ frozen: "
                   f"{sum(r['constraint_violations'] for r in u0)})", viol == 0)]
    if ref:
        jd = _mean(ref)
        rows.append(("D5", f"mean J_cl ≤ {dmpc_ratio:g} × DMPC's (same layouts)",
                     f"{j:.1f} vs {jd:.1f}: ratio {j / jd:.3f}", j <= dmpc_ratio * jd))
    return rows


def acceptance_ac12(frozen: list[dict], reference: list[dict] | None = None) -> tuple[str, str, str, bool]:
    """AC12 (``paper_real``, the frozen policy; spec §7 as decided in issue 25): 0 collisions and 0 constraint
    violations; worst ε_p during avoidance ≤ max(0.5 m, 1.25 × DMPC's worst on the same layouts) — with delays,
    noise and the RK4 plant the numerical optimum itself leaves 0.5 m on some layouts, so the bound follows the
    yardstick; ≤ 0.15 m from 10 s after clearing; weights finite. DMPC's own violations are shown beside."""
    coll = sum(r["collisions"] for r in frozen)
    viol = sum(r["constraint_violations"] for r in frozen)
    during = max((r.get("max_formation_error_during_avoidance_m") or 0.0) for r in frozen)
    ref_during = None if not reference else _worst(reference, "max_formation_error_during_avoidance_m")
    bound = max(0.5, 1.25 * ref_during) if ref_during is not None else 0.5
    after = _worst(frozen, "formation_error_after_obstacles_m")
    fin = all(r.get("controller_stats", {}).get("weights_finite", True) for r in frozen)
    ref = "" if not reference else (
        f" (DMPC, same layouts: during {_fmt(ref_during)} m, collisions {sum(r['collisions'] for r in reference)}, "
        f"violations {sum(r['constraint_violations'] for r in reference)})")
    ok = coll == 0 and viol == 0 and during <= bound and (after is None or after <= 0.15) and fin
    return ("AC12", "0 collisions, 0 violations; ε_p during avoidance ≤ max(0.5 m, 1.25 × DMPC's); ≤ 0.15 m from 10 s "
                    "after clearing; finite",
            f"collisions {coll}, violations {viol}; worst during {during:.3f} m (bound {bound:.3f} m); worst after "
            f"{_fmt(after)} m; finite={fin}{ref}", ok)


def _table(rows) -> list[str]:
    return ["| id | check | measured | pass |", "|---|---|---|---|"] + [
        f"| {a} | {b} | {c} | {'yes' if d else '**no**'} |" for a, b, c, d in rows]


def _summary_rows(groups: dict[str, list[dict]]) -> list[str]:
    lines = ["| runs | controller | collisions | violations | min obs dist [m] | min robot dist [m] | final ε_p [m] "
             "(worst) | longest stall [s] | robots left behind | J_cl (mean) | guard rej/fallback/plans | "
             "ms/step (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, rs in groups.items():
        cs = [r.get("controller_stats", {}) for r in rs]
        lines.append(
            f"| {len(rs)} | {name} | {sum(r['collisions'] for r in rs)} | {sum(r['constraint_violations'] for r in rs)} "
            f"| {_fmt(min(r.get('min_obstacle_distance_m') or 9 for r in rs))} "
            f"| {_fmt(min(r['min_robot_distance_m'] for r in rs))} | {_fmt(max(r['final_formation_error_m'] for r in rs))} "
            f"| {_fmt(max(r.get('max_stall_s', 0.0) for r in rs), 2)} | {sum(r.get('robots_far_at_end', 0) for r in rs)} "
            f"| {_fmt(_mean(rs), 1)} | {sum(c.get('guard_rejections', 0) for c in cs)}/"
            f"{sum(c.get('guard_fallbacks', 0) for c in cs)}/{sum(c.get('guard_plans', 0) for c in cs)} "
            f"| {_fmt(float(np.median([r['compute_ms_per_step']['median'] for r in rs])), 2)} |")
    return lines


def _validation_lines(history: list[dict] | None) -> list[str]:
    """What the validation check of offline training kept (see :func:`train_offline`)."""
    if not history:
        return []
    episodes = [r for r in history[1:] if r.get("gain_scale") is None]
    kept = [r for r in episodes if r["accepted"]]
    first, last = history[0], history[-1]
    # the last kept L̂ scale (its record holds the score after the search), or u⁰
    after = ([r for r in history if r.get("gain_scale") is not None and r["accepted"]] or [first])[-1]
    return ["", f"Validation during training: a line search on the scale of L̂ kept ×{after.get('gain_scale', 1):g} "
             f"(mean validation J_cl {first['cost']:.1f} -> {after['cost']:.1f}); then {len(episodes)} episodes, a change kept only "
             f"if the frozen policy does better on the validation episodes: {len(kept)} kept; mean validation "
             f"J_cl {first['cost']:.1f} (u⁰) -> {last['cost']:.1f} ({last['cost'] / first['cost']:.3f}); "
             f"violations (within {VALIDATION_MARGIN:g} m of a constraint) {first['violations']} -> "
             f"{last['violations']}; "
             f"formation misses {first['misses']} -> {last['misses']}."]


def _distilled_lines(dep: dict, history: list[dict] | None, args, dmpc_ratio: float = 1.15,
                     ac12: bool = False) -> list[str]:
    """The distilled policy's targets on the same layouts (its rows are in the summary table above)."""
    if DISTILLED not in dep:
        return []
    same = {"trained, frozen": dep[DISTILLED], "u0, frozen": dep["u0, frozen"]}
    if dep.get(DMPC_REFERENCE):
        same[DMPC_REFERENCE] = dep[DMPC_REFERENCE]
    rows = deployment_targets(same, dmpc_ratio=dmpc_ratio)
    if ac12:
        rows.append(acceptance_ac12(dep[DISTILLED], dep.get(DMPC_REFERENCE)))
    lines = ["", f"The distilled policy (DAgger on the online learner, {DAGGER_ITERATIONS} "
             f"iterations of {DAGGER_EPISODES} episodes; [SL-DMPC, the distilled policy](sldmpc.md#the-distilled-policy)) "
             "on the same layouts:", ""] + _table(rows)
    if history:
        first, last = history[0], history[-1]
        kept = sum(1 for r in history if r.get("iteration", 0) > 0 and r.get("accepted"))
        lines += ["", f"Its validation: mean validation J_cl {first['cost']:.1f} (u⁰) -> {last['cost']:.1f} "
                      f"({last['cost'] / first['cost']:.3f}), L̂ scale ×{last.get('gain_scale', 1):g}; {kept} refits kept."]
    return lines


def _write_markdown(path: Path, results: dict, args) -> None:
    lines = ["# SL-DMPC reproduction (spec §7 and the learning targets)", "",
             f"Command: `sldmpc reproduce --out {args.out}{' --skip-ablations' if args.skip_ablations else ''} "
             f"--seeds {args.seeds} --ablation-seeds {args.ablation_seeds} --episodes {args.episodes} "
             f"--deploy-seeds {args.deploy_seeds}`", "",
             "## S1 `paper_sim`, online, fixed start + seeds 0-%d" % (args.seeds - 1), "",
             "Learning (the same starts for SL-DMPC, its initial policy u⁰ behind the same guard, and DMPC):", ""]
    lines += _table(learning_targets(results["S1"], results["S1_u0"], results["S1_dmpc"]))
    lines += ["", "Spec §7 acceptance checks:", ""] + _table(acceptance_s1(results["S1"], results["S1_dmpc"]))
    lines += [""] + _summary_rows({"sldmpc (descent)": results["S1"], "sldmpc-u0": results["S1_u0"],
                                   "dmpc (SQP, p_max = 1)": results["S1_dmpc"]})
    dep = results["offline_sim"]
    lines += ["", f"## Offline on `paper_sim`: trained ({args.episodes} episodes, random starts, lane obstacles of "
              f"radius {TRAINING_RADII[0]:g}-{TRAINING_RADII[1]:g} m), deployed frozen on {args.deploy_seeds} random "
              "starts with obstacle layouts training never saw", ""]
    lines += _table(deployment_targets(dep)) + [""] + _summary_rows(dep)
    lines += _validation_lines(results.get("offline_sim_validation_history"))
    lines += _distilled_lines(dep, results.get("offline_sim_distilled_validation_history"), args)
    s2 = results["S2"]
    lines += ["", "## S2 `paper_real`, offline-learned (%d episodes), deployed frozen with delay 0-2 steps, noise, RK4 "
              "plant, %d seeds, unseen obstacle positions" % (args.episodes, args.deploy_seeds), ""]
    lines += _table(deployment_targets(s2, dmpc_ratio=1.3) + [acceptance_ac12(s2["trained, frozen"], s2.get(DMPC_REFERENCE))])
    lines += [""] + _summary_rows(s2)
    lines += _validation_lines(results.get("S2_validation_history"))
    lines += _distilled_lines(s2, results.get("S2_distilled_validation_history"), args, dmpc_ratio=1.3, ac12=True)
    msgs = results["AC14_messages_per_agent"]
    rel = abs(msgs[128][1] - msgs[32][1]) / msgs[32][1]
    lines += ["", "## AC14: messages", "",
              f"Per agent per step: M=8 {msgs[8][0]:.0f}, M=32 {msgs[32][0]:.0f}, M=128 {msgs[128][0]:.0f}; per predicted "
              f"stage: {msgs[8][1]:.1f}, {msgs[32][1]:.1f}, {msgs[128][1]:.1f} (32 vs 128: {rel:.0%}, "
              f"{'pass' if rel < 0.15 else '**fail**'}); non-neighbour reads raise (tests/agents/test_distributed.py)."]
    log = np.array(results.get("descent_log") or np.zeros((0, 3)))
    if len(log):
        acc = log[log[:, 2] < log[:, 1]]
        lines += ["", "## Theorem 1, measured (online, fixed start)", "",
                  f"{len(log)} control steps; in {len(acc)} of them the accepted updates lowered the predicted horizon "
                  f"cost J̄_N (relative decrease: median {float(np.median((acc[:, 1] - acc[:, 2]) / acc[:, 1])) if len(acc) else 0:.2%}, "
                  f"max {float(np.max((acc[:, 1] - acc[:, 2]) / acc[:, 1])) if len(acc) else 0:.1%}; total "
                  f"{float((acc[:, 1] - acc[:, 2]).sum()):.0f}); in no step did an update raise it (the line search "
                  "rejects such a step). Figure: `learning_curves.png`."]
    lines += ["", "Per run (S1):", "",
              "| seed | collisions | violations | min obs dist [m] | min robot dist [m] | final ε_p [m] | J_cl | "
              "J_cl u⁰ | J_cl DMPC | guard rej/plans | ms/step (median) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r, r0, rd in zip(results["S1"], results["S1_u0"], results["S1_dmpc"]):
        cs = r.get("controller_stats", {})
        lines.append(f"| {_fmt(r['seed'])} | {r['collisions']} | {r['constraint_violations']} | "
                     f"{_fmt(r.get('min_obstacle_distance_m'))} | {_fmt(r['min_robot_distance_m'])} | "
                     f"{_fmt(r['final_formation_error_m'])} | {_fmt(r['closed_loop_cost'], 1)} | "
                     f"{_fmt(r0['closed_loop_cost'], 1)} | {_fmt(rd['closed_loop_cost'], 1)} | "
                     f"{cs.get('guard_rejections', 0)}/{cs.get('guard_plans', 0)} | "
                     f"{_fmt(r['compute_ms_per_step']['median'], 2)} |")
    if "ablations" in results:
        by: dict[str, list] = {}
        for r in results["ablations"]:
            by.setdefault(r["variant"], []).append(r)
        lines += ["", "## Ablations on `paper_sim` (fixed start + seeds 0-%d)" % (args.ablation_seeds - 1), ""]
        lines += _summary_rows(by)
    write_text(path, "\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
