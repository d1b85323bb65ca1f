"""One-command comparison of every controller on one scenario, under the fairness protocol of spec §5.4.

:func:`run_comparison` runs each requested controller on the same list of runs (the same seeds and hence
the same initial conditions), on the very same env (plant, integrator, Δt, N, Q, R, radii, graph and
sensing), through :func:`formation_env.evaluation.rollout` (which times only the ``act`` calls) and scores
every run with :func:`formation_env.metrics.episode_metrics`. A fresh controller is built for every run
(build time, e.g. DMPC's NLPs, is never timed), so no run sees another's learned weights.

Controllers: any registered name (:mod:`formation_env.registry`, the same names as ``sldmpc run
--controller``); the project registers

* ``sldmpc``: SL-DMPC learning online (T_max = 1), the default :class:`sldmpc_agents.SLDMPCConfig`;
* ``sldmpc-deployed``: an offline-trained SL-DMPC policy (``sldmpc_policy=FILE`` from ``sldmpc train``),
  frozen; added automatically when a policy is given, so AC10 can be checked;
* ``dmpc``: cooperative DMPC (spec §5.1), real-time variant p_max = 1 with CasADi's SQP solver by default;
  ``dmpc-p3``: the iterated variant p_max = 3 with the same solver;
* ``cbf``: the CBF-QP safety filter around the local LQR (:mod:`baselines.cbf`);
* ``ppo``: shaped-cost PPO (:mod:`baselines.ppo`), from ``ppo_model=FILE`` or trained on the spot with the
  stated budget ``ppo_timesteps`` (same shaping and κ as ``shaped-ac``);
* ``shaped-ac``: SL-DMPC's learner without the barrier structure (:mod:`baselines.shaped_ac`);
* ``lqr``: the nominal local LQR (no avoidance).

Every run is one call of :func:`formation_env.runner.run_episode`; this module adds only the loop and
its own tables.

Runs. ``start="random"`` (default): one run per seed s, a seeded random start
(``initial.kind = "random"``, drawn by ``env.reset(seed=s)``), labelled ``s``. ``start="fixed"``: one run
from the scenario's own initial condition, labelled ``fixed``. ``start="both"``: the fixed run plus the
seeded ones (spec §7's "deterministic start and seeds 0-9"). Controllers that draw random numbers
(the SL-DMPC family's initial-weight noise) are seeded with the run's seed (0 for ``fixed``).

Files written into ``out``:

* ``results.csv``: one row per run (controller, seed, mode, every scalar metric, compute statistics,
  divergence, and the scalar entries of the controller's ``stats()`` as ``stats_*``), rewritten (atomically)
  as runs finish, so a stopped comparison keeps what it did;
* ``results.md``: the settings, per-controller tables (mean ± std over runs, worst case in brackets for
  the safety columns), the learners' divergence table and the AC10 / AC13 checks of spec §7;
* ``compare_trajectories.png`` (:func:`formation_env.plotting.plot_compare_trajectories` of the first run),
  ``compare_bars.png`` (success rate, collisions, J_cl, compute time on a log scale);
* ``<controller>/seed_<label>/metrics.json`` and ``trajectory.npz`` for every run
  (and ``ppo_model.zip`` when PPO is trained here).

Timing is fair only single-threaded: ``sldmpc compare`` sets OMP/MKL/OPENBLAS threads to 1 before numpy is
imported (a library caller should do the same), torch is set to one thread, and worker processes get one
thread each. With ``workers > 1`` runs share the cores, and ``results.md`` says so.

Usage::

    result = run_comparison("paper_sim", ["sldmpc", "dmpc", "cbf", "shaped-ac", "lqr"], [0, 1], "runs/cmp")
    print(result.markdown)
"""

from __future__ import annotations

import csv
import io
import math
import os
import platform
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np

import formation_env
from formation_env import registry, report
from formation_env.evaluation import Trajectory
from formation_env.runner import make_env, run_episode

from .backends import LocalBackend
from .limits import MAX_RECORDED_ROBOT_STEPS, MAX_RUNS, MAX_SEED, MAX_SEEDS

__all__ = ["CompareOptions", "ComparisonResult", "RunSpec", "build_controller", "controller_names",
           "check_comparison", "controller_options", "make_runs", "parse_controllers", "parse_seeds", "run_comparison",
           "summarize"]

KEEP_TRAJECTORIES = 200
"""A comparison of at most this many runs (and at most :data:`baselines.limits.MAX_RECORDED_ROBOT_STEPS`
robot-steps in all) returns every run's trajectory; a larger one only the first run's, or none if even those
exceed it (each run's ``trajectory.npz`` is on disk), so its memory does not grow with the runs."""

DEFAULT_CONTROLLERS = ("sldmpc", "sldmpc-u0", "dmpc", "cbf", "ppo", "shaped-ac", "lqr")

RL_BASELINES = ("ippo", "mappo", "ppo-lag", "mappo-lag")
"""The multi-robot PPO baselines (:mod:`baselines.marl_ppo`); ``sldmpc compare`` adds to its default
controllers those with a published policy for the scenario (:func:`published_policy`)."""

POLICIES_DIR = Path(__file__).resolve().parent.parent / "policies"


def published_policy(name: str, scenario_name: str) -> Path | None:
    """``policies/<name>_<scenario>.pt`` (a published, evaluated checkpoint with its ``.json`` record), if any."""
    path = POLICIES_DIR / f"{name}_{scenario_name}.pt"
    return path if name in RL_BASELINES and path.is_file() else None
"""The ``sldmpc compare`` default."""


def controller_names() -> tuple[str, ...]:
    """The registered controller names (:func:`formation_env.registry.controllers`)."""
    return tuple(registry.controllers())


_START_TEXT = {"random": " (seeded random starts)", "fixed": " (the scenario's own start)",
               "both": " (the scenario's own start, then seeded random starts)"}



def _is_learner(name: str) -> bool:
    """Whether ``name``'s weights can diverge (spec §5.3 divergence metrics), as its spec says."""
    spec = registry.controllers().get(name)
    return spec is not None and spec.learner


# ---------------------------------------------------------------------------------------------- parsing
_DIGITS = re.compile(r"[0-9]{1,30}")


def parse_seeds(text: str, max_count: int = MAX_SEEDS) -> list[int]:
    """Seeds from ``"0-9"``, ``"0,3,5"`` or a mix (``"0-2,7"``), in the given order.

    The count is checked before any list is built, so ``"0-1000000000"`` is refused at once.

    Raises:
        ValueError: empty, non-integer, negative or above :data:`baselines.limits.MAX_SEED`, reversed range,
            repeated seed, or more than ``max_count`` seeds.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"seeds must be like '0-9' or '0,3,5', got {_short(text)}")
    parts: list[tuple[str, int, int]] = []
    count = 0
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not _DIGITS.fullmatch(lo.strip()) or (sep and not _DIGITS.fullmatch(hi.strip())):
            raise ValueError(f"seeds must be like '0-9' or '0,3,5' (non-negative integers), got {_short(text)}")
        a = int(lo)
        b = int(hi) if sep else a
        if b > MAX_SEED:
            raise ValueError(f"seeds must be at most {MAX_SEED}, got {_short(part)}")
        if b < a:
            raise ValueError(f"seed range {_short(part)} is reversed (write '{b}-{a}')")
        count += b - a + 1
        if count > max_count:
            raise ValueError(f"at most {max_count:,} seeds allowed, got {_short(text)}")
        parts.append((part, a, b))
    seeds: list[int] = []
    seen: set[int] = set()
    for part, a, b in parts:
        for s in range(a, b + 1):
            if s in seen:
                raise ValueError(f"seed {s} is given more than once in {_short(text)}")
            seen.add(s)
            seeds.append(s)
    return seeds


def _short(text: object, n: int = 60) -> str:
    """``repr(text)``, cut to about ``n`` characters (a 100 kB argument never makes a long message)."""
    r = repr(text)
    return r if len(r) <= n else r[: n - 5] + "...'" + f" ({len(str(text)):,} characters)"


def parse_controllers(names: str | Sequence[str]) -> list[str]:
    """Controller names from ``"sldmpc,dmpc,lqr"`` or a sequence, checked against the registry.

    Raises:
        ValueError: empty list, unknown or repeated name.
    """
    items = [n.strip() for n in names.split(",")] if isinstance(names, str) else [str(n).strip() for n in names]
    items = [n for n in items if n]
    if not items:
        raise ValueError("no controllers given (e.g. 'sldmpc,dmpc,cbf,shaped-ac,lqr')")
    for n in items:
        registry.get(n)            # ControllerError (a ValueError) naming the available ones
        if items.count(n) > 1:
            raise ValueError(f"controller {n!r} is listed more than once")
    return items


# ---------------------------------------------------------------------------------------------- controllers
@dataclass(frozen=True)
class CompareOptions:
    """Settings of the controllers in a comparison (everything else is each controller's default)."""

    shaping: Literal["ipf", "apf"] = "ipf"
    """Penalty of ``shaped-ac`` and of PPO trained on the spot (spec §5.3)."""
    kappa: float = 100.0
    """κ of that penalty."""
    dmpc_solver: Literal["sqp", "ipopt"] = "sqp"
    """NLP solver of ``dmpc`` and ``dmpc-p3``."""
    dmpc_p_max: int = 1
    """Jacobi iterations of ``dmpc`` (1: the real-time variant; ``dmpc-p3`` always uses 3)."""
    ppo_model: str | None = None
    """Trained SB3 model (``.zip``) for ``ppo``."""
    sldmpc_policy: str | None = None
    """Offline-trained SL-DMPC policy (``.npz``) for ``sldmpc-deployed``."""
    policies: Mapping[str, str] = field(default_factory=dict)
    """Policy files of other controllers, name -> file (e.g. a third-party learner)."""

    def policy_for(self, name: str) -> str | None:
        """The policy file of controller ``name`` in this comparison, if any."""
        return {"ppo": self.ppo_model, "sldmpc-deployed": self.sldmpc_policy,
                "sldmpc-shielded": self.sldmpc_policy}.get(name) or self.policies.get(name)

    def __post_init__(self) -> None:
        if self.shaping not in ("ipf", "apf"):
            raise ValueError(f"CompareOptions.shaping must be 'ipf' or 'apf', got {self.shaping!r}")
        if not (isinstance(self.kappa, (int, float)) and math.isfinite(self.kappa) and self.kappa > 0):
            raise ValueError(f"CompareOptions.kappa must be a finite number > 0, got {self.kappa!r}")
        if self.dmpc_solver not in ("sqp", "ipopt"):
            raise ValueError(f"CompareOptions.dmpc_solver must be 'sqp' or 'ipopt', got {self.dmpc_solver!r}")
        if not isinstance(self.dmpc_p_max, int) or self.dmpc_p_max < 1:
            raise ValueError(f"CompareOptions.dmpc_p_max must be an integer >= 1, got {self.dmpc_p_max!r}")


def controller_options(name: str, *, seed: int = 0, options: CompareOptions = CompareOptions()) -> dict:
    """The registry options of controller ``name`` in a comparison.

    Every controller gets the run's seed and its policy file (:meth:`CompareOptions.policy_for`); a
    controller that declares the option gets ``solver`` / ``p_max`` (DMPC) or ``kappa``, and one that takes
    ``kappa`` runs with the comparison's shaping as its mode.
    """
    spec = registry.get(name)
    opts: dict[str, Any] = {"seed": seed, "policy": options.policy_for(name)}
    if "solver" in spec.options:
        opts["solver"] = options.dmpc_solver
    if "p_max" in spec.options:
        opts["p_max"] = options.dmpc_p_max
    if "kappa" in spec.options:
        opts["kappa"] = options.kappa
        if options.shaping in spec.modes:
            opts["mode"] = options.shaping
    return opts


_POLICY_OPTION = {"ppo": "ppo_model", "sldmpc-deployed": "sldmpc_policy", "sldmpc-shielded": "sldmpc_policy"}


def build_controller(name: str, env, *, seed: int = 0, options: CompareOptions = CompareOptions()
                     ) -> tuple[Any, str | None]:
    """A fresh controller ``name`` for ``env`` and its mode label (for the tables).

    Args:
        name: a registered controller name.
        env: the run's env (only its public model is read by the controllers).
        seed: seed of the controller's own randomness (SL-DMPC's initial-weight noise).
        options: :class:`CompareOptions`.

    Raises:
        ValueError: unknown name, or ``ppo`` / ``sldmpc-deployed`` without their model file.
    """
    built = registry.build(name, env, controller_options(name, seed=seed, options=options),
                           policy_option=_POLICY_OPTION.get(name, "CompareOptions.policies"))
    return built.controller, built.label


# ---------------------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class RunSpec:
    """One initial condition, run by every controller.

    Attributes:
        label: ``"fixed"`` or the seed as text; names the ``seed_<label>`` directory and the CSV ``seed``.
        seed: passed to ``env.reset`` and ``controller.reset`` (and seeds the controller's own noise).
        random_start: draw the start from the seed (``initial.kind = "random"``) instead of the scenario's.
    """

    label: str
    seed: int
    random_start: bool


def make_runs(seeds: Sequence[int], start: Literal["random", "fixed", "both"] = "random") -> list[RunSpec]:
    """The runs of a comparison (see the module docstring for ``start``)."""
    if start not in ("random", "fixed", "both"):
        raise ValueError(f"start must be 'random', 'fixed' or 'both', got {start!r}")
    runs = [RunSpec("fixed", 0, False)] if start in ("fixed", "both") else []
    if start in ("random", "both"):
        if not seeds:
            raise ValueError("start 'random' needs at least one seed")
        runs += [RunSpec(str(int(s)), int(s), True) for s in seeds]
    return runs


def _torch_single_thread() -> None:
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_one(scenario, name: str, run: RunSpec, steps: int | None, options: CompareOptions,
             out_dir: str) -> tuple[dict, Trajectory]:
    """One (controller, run) through the one runner; writes ``<name>/seed_<label>/{metrics.json, trajectory.npz}``."""
    ep = run_episode(scenario, name, controller_options(name, seed=run.seed, options=options), seed=run.seed,
                     random_start=run.random_start, steps=steps,
                     label=run.seed if run.random_start else run.label,
                     out=Path(out_dir) / name / f"seed_{run.label}", files=("metrics", "trajectory"),
                     run_info={"label": run.label}, policy_option=_POLICY_OPTION.get(name, "CompareOptions.policies"))
    return ep.metrics, ep.trajectory


def _run_task(args) -> tuple[dict, Trajectory]:
    return _run_one(*args)


# ---------------------------------------------------------------------------------------------- tables
def _csv_row(met: dict) -> dict:
    """The scalar part of one run's metrics, flattened."""
    row: dict[str, Any] = {"controller": met["controller"], "seed": met["seed"], "mode": met["mode"]}
    for k, v in met.items():
        if k in row or k in ("controller_stats", "obstacles", "run", "divergence"):
            continue
        if isinstance(v, dict):
            for kk, vv in v.items():
                if vv is None or isinstance(vv, (int, float, str, bool)):
                    row[f"{k}_{kk}"] = vv
        elif v is None or isinstance(v, (int, float, str, bool)):
            row[k] = v
    for k, v in (met.get("divergence") or {}).items():
        row[k] = v
    for k, v in sorted((met.get("controller_stats") or {}).items()):
        if k in row:  # the divergence summary, already a column
            continue
        if v is None or isinstance(v, (int, float, str, bool)):
            row[f"stats_{k}"] = v
    return row


def _write_csv(path: Path, rows: list[dict]) -> None:
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    report.atomic_write(path, lambda tmp: tmp.write_bytes(buf.getvalue().encode("utf-8")))


def _values(runs: list[dict], key: str) -> np.ndarray:
    """Finite values of a (possibly nested ``a.b``) metric over runs."""
    out = []
    for met in runs:
        v: Any = met
        for part in key.split("."):
            v = v.get(part) if isinstance(v, dict) else None
        if isinstance(v, bool):
            v = float(v)
        if isinstance(v, (int, float)) and math.isfinite(v):
            out.append(float(v))
    return np.array(out)


def _agg(runs: list[dict], key: str, worst: str | None = None) -> dict[str, float | None]:
    v = _values(runs, key)
    if not len(v):
        return {"mean": None, "std": None, "worst": None, "median": None, "n": 0}
    w = None if worst is None else float(v.max() if worst == "max" else v.min())
    return {"mean": float(v.mean()), "std": float(v.std()), "worst": w, "median": float(np.median(v)),
            "n": int(len(v))}


# Columns of the summary: (key in the summary, metric path, worst-case direction or None).
_SUMMARY_COLUMNS = (
    ("success", "success", None),
    ("collisions", "collisions", "max"),
    ("obstacle_collisions", "obstacle_collisions", "max"),
    ("robot_collisions", "robot_collisions", "max"),
    ("constraint_violations", "constraint_violations", "max"),
    ("min_obstacle_clearance_m", "min_obstacle_clearance_m", "min"),
    ("min_obstacle_distance_m", "min_obstacle_distance_m", "min"),
    ("min_robot_distance_m", "min_robot_distance_m", "min"),
    ("final_formation_error_m", "final_formation_error_m", "max"),
    ("rms_formation_error_m", "rms_formation_error_m", "max"),
    ("max_stall_s", "max_stall_s", "max"),
    ("robots_far_at_end", "robots_far_at_end", "max"),
    ("closed_loop_cost", "closed_loop_cost", "max"),
    ("compute_ms_median", "compute_ms_per_step.median", "max"),
    ("compute_ms_p95", "compute_ms_per_step.p95", "max"),
    ("agent_ms_median", "compute_ms_per_agent_step.median", "max"),
    ("max_abs_actor", "controller_stats.max_abs_actor", "max"),
    ("max_abs_critic", "controller_stats.max_abs_critic", "max"),
    ("max_abs_gain", "controller_stats.max_abs_gain", "max"),
    ("nonfinite_events", "controller_stats.nonfinite_events", "max"),
    ("guard_rejections", "guard_rejections", "max"),
    ("diverged", "divergence.diverged", "max"),
)


def summarize(metrics: list[dict]) -> dict[str, dict]:
    """Per controller (in first-seen order): ``runs``, ``collisions_total`` and, for every summary column,
    ``{"mean", "std", "worst", "median", "n"}`` over its runs."""
    out: dict[str, dict] = {}
    for name in dict.fromkeys(m["controller"] for m in metrics):
        runs = [m for m in metrics if m["controller"] == name]
        s: dict[str, Any] = {"runs": len(runs), "mode": runs[0].get("mode"),
                             "collisions_total": int(_values(runs, "collisions").sum())}
        for key, path, worst in _SUMMARY_COLUMNS:
            s[key] = _agg(runs, path, worst)
        out[name] = s
    return out


def _num(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "–"
    if abs(x) >= 1e4 or (0 < abs(x) < 10 ** -digits):
        return f"{x:.2e}"
    return f"{x:.{digits}f}"


def _cell(a: dict, digits: int = 3, worst: bool = False) -> str:
    if not a["n"]:
        return "–"
    txt = f"{_num(a['mean'], digits)} ± {_num(a['std'], digits)}"
    return f"{txt} [{_num(a['worst'], digits)}]" if worst else txt


def _ac_checks(summary: dict[str, dict], options: CompareOptions) -> list[str]:
    """AC10 and AC13 of spec §7 from the table, as markdown lines."""
    lines = ["## Acceptance checks (spec §7)", ""]
    med = {k: v["agent_ms_median"]["median"] for k, v in summary.items()}
    dmpcs = [(k, "p_max = 3" if k == "dmpc-p3" else f"p_max = {options.dmpc_p_max}") for k in ("dmpc", "dmpc-p3")
             if med.get(k)]
    lines.append("**AC10** (computational load below DMPC; median per-agent per-step time, the median over runs "
                 "of each run's median):")
    lines.append("")
    if not dmpcs:
        lines.append("* not checked: no DMPC run in this comparison.")
    for k, label in dmpcs:
        if med.get("sldmpc-deployed"):
            r = med["sldmpc-deployed"] / med[k]
            lines.append(f"* deployed SL-DMPC {med['sldmpc-deployed']:.4f} ms vs {k} ({label}) {med[k]:.4f} ms: "
                         f"ratio {r:.4f} → {'PASS' if r <= 0.1 else 'FAIL'} (hard, ≤ 0.1)")
        else:
            lines.append(f"* deployed SL-DMPC vs {k} ({label}): not measured — pass an offline policy "
                         "(`--sldmpc-policy FILE` from `sldmpc train`); `benchmarks/compare_cost.py` times the "
                         "deployed policy on initial weights.")
        if med.get("sldmpc") and (k == "dmpc" and options.dmpc_p_max == 1):
            r = med["sldmpc"] / med[k]
            lines.append(f"* online SL-DMPC (T_max = 1) {med['sldmpc']:.4f} ms vs {k} ({label}) {med[k]:.4f} ms: "
                         f"ratio {r:.3f} → {'PASS' if r < 1 else 'FAIL'} (soft, < 1)")
    lines.append("")
    lines.append("**AC13** (barrier structure beats cost shaping; collisions summed over the same runs):")
    lines.append("")
    sl, sh = summary.get("sldmpc"), summary.get("shaped-ac")
    if sl is None or sh is None:
        lines.append("* not checked: needs both `sldmpc` and `shaped-ac`.")
    else:
        ok = sl["collisions_total"] <= sh["collisions_total"]
        lines.append(f"* collisions SL-DMPC {sl['collisions_total']} vs shaped-ac ({sh['mode']}) "
                     f"{sh['collisions_total']} → {'PASS' if ok else 'FAIL'} (collisions_SL ≤ collisions_shape)")
        lines.append(f"* J_cl SL-DMPC {_cell(sl['closed_loop_cost'], 1)} vs shaped-ac "
                     f"{_cell(sh['closed_loop_cost'], 1)} (reported, no threshold)")
        lines.append(f"* divergence: SL-DMPC max|W| {_num(sl['max_abs_actor']['worst'])} (actor), "
                     f"{_num(sl['max_abs_critic']['worst'])} (critic), diverged runs "
                     f"{_count(sl['diverged'])}; shaped-ac {_num(sh['max_abs_actor']['worst'])}, "
                     f"{_num(sh['max_abs_critic']['worst'])}, diverged runs {_count(sh['diverged'])}")
        lines.append("* one κ only; spec §5.3 asks for κ ∈ {10, 100, 1000} and the best: rerun with `--kappa`.")
    lines.append("")
    return lines


def _count(a: dict) -> int:
    """The number of runs where a 0/1 column is 1, from its aggregate."""
    return int(round(a["mean"] * a["n"])) if a["n"] else 0


def _markdown(scenario_name: str, info: dict, summary: dict[str, dict], options: CompareOptions) -> str:
    lines = [f"# Controller comparison on `{scenario_name}`", ""]
    lines += [f"* {k}: {v}" for k, v in info.items()]
    lines += ["", "## Safety", "",
              "Mean ± std over runs, worst case in brackets (max for counts, min for distances). Collisions: "
              "robot-steps in physical contact (obstacle: centre distance < r_obs + r_rob; robot: < 2 r_rob); "
              "constraint violations: robot-steps closer than r_o = r_c to an obstacle or another robot; "
              "clearance: surface gap to the nearest obstacle.", "",
              "| controller | mode | runs | success rate | collisions | constraint violations | "
              "min obstacle clearance [m] | min obstacle distance [m] | min robot distance [m] |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lines.append(f"| {name} | {s['mode'] or '–'} | {s['runs']} | {_num(s['success']['mean'], 2)} | "
                     f"{_cell(s['collisions'], 1, True)} | {_cell(s['constraint_violations'], 1, True)} | "
                     f"{_cell(s['min_obstacle_clearance_m'], 3, True)} | "
                     f"{_cell(s['min_obstacle_distance_m'], 3, True)} | "
                     f"{_cell(s['min_robot_distance_m'], 3, True)} |")
    lines += ["", "## Formation, cost and compute", "",
              "Compute: wall time of one `act` call for all robots (one process), each run's median and p95, "
              "then mean ± std over runs; per agent = per step / M.", "",
              "Longest stall: the longest time a robot stood (< 0.05 m/s) more than 0.5 m from its slot; left "
              "behind: robots ending more than 1 m from their slot.", "",
              "| controller | final formation error [m] | RMS formation error [m] | longest stall [s] | "
              "robots left behind | J_cl | ms/step median | ms/step p95 | ms/agent/step median |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        lines.append(f"| {name} | {_cell(s['final_formation_error_m'])} | {_cell(s['rms_formation_error_m'])} | "
                     f"{_cell(s['max_stall_s'], 2, True)} | {_cell(s['robots_far_at_end'], 1, True)} | "
                     f"{_cell(s['closed_loop_cost'], 1)} | {_cell(s['compute_ms_median'])} | "
                     f"{_cell(s['compute_ms_p95'])} | {_cell(s['agent_ms_median'], 4)} |")
    learners = [n for n in summary if _is_learner(n)]
    if learners:
        lines += ["", "## Learning health (spec §5.3 divergence metrics)", "",
                  "Largest over runs; diverged: a weight above 1e4 or non-finite.", "",
                  "| controller | max abs W_a | max abs W_c | max abs L̂ | non-finite events | guard rejections | "
                  "diverged runs |", "|---|---|---|---|---|---|---|"]
        for name in learners:
            s = summary[name]
            lines.append(f"| {name} | {_num(s['max_abs_actor']['worst'])} | {_num(s['max_abs_critic']['worst'])} | "
                         f"{_num(s['max_abs_gain']['worst'])} | {_num(s['nonfinite_events']['worst'], 0)} | "
                         f"{_num(s['guard_rejections']['worst'], 0)} | {_count(s['diverged'])} |")
    lines.append("")
    lines += _ac_checks(summary, options)
    return "\n".join(lines)


def _plot_bars(summary: dict[str, dict], path: Path, title: str) -> Path:
    from matplotlib.figure import Figure

    names = list(summary)
    x = np.arange(len(names))
    fig = Figure(figsize=(max(8.0, 1.3 * len(names) * 2), 6.5), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    panels = (("success", "success rate", False), ("collisions", "collisions (robot-steps; ▲ worst)", False),
              ("closed_loop_cost", "closed-loop cost J_cl", False),
              ("compute_ms_median", "compute per step [ms] (median; ▲ p95)", True))
    colors = [f"C{i}" for i in range(len(names))]
    for ax, (key, label, log) in zip(axes, panels):
        mean = np.array([summary[n][key]["mean"] if summary[n][key]["n"] else np.nan for n in names])
        std = np.array([summary[n][key]["std"] if summary[n][key]["n"] else 0.0 for n in names])
        if log:
            ax.bar(x, mean, color=colors)
            p95 = np.array([summary[n]["compute_ms_p95"]["mean"] or np.nan for n in names])
            ax.plot(x, p95, "k^", ms=6)
            ax.set_yscale("log")
        else:
            ax.bar(x, mean, yerr=std if key != "success" else None, color=colors, capsize=3)
            if key == "collisions":
                ax.plot(x, [summary[n][key]["worst"] or 0 for n in names], "k^", ms=6)
            if key == "success":
                ax.set_ylim(0, 1.05)
        ax.set_xticks(x, names, rotation=20, fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    report.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    return path


# ---------------------------------------------------------------------------------------------- runner
@dataclass
class ComparisonResult:
    """What :func:`run_comparison` produced.

    Attributes:
        metrics: every run's metrics dict (controller order, then run order).
        summary: :func:`summarize` of them.
        markdown: the text of ``results.md``.
        files: name -> written path.
        trajectories: controller -> run label -> trajectory (only the first run's, or none, beyond
            :data:`KEEP_TRAJECTORIES`; see there).
    """

    metrics: list[dict]
    summary: dict[str, dict]
    markdown: str
    files: dict[str, Path]
    trajectories: dict[str, dict[str, Trajectory]] = field(default_factory=dict, repr=False)


def check_comparison(controllers: str | Sequence[str], seeds: str | Sequence[int], *,
                     start: Literal["random", "fixed", "both"] = "random", steps: int | None = None,
                     workers: int = 1, options: CompareOptions = CompareOptions(), ppo_timesteps: int = 50_000
                     ) -> tuple[list[str], list[RunSpec]]:
    """Validate the arguments of :func:`run_comparison` without running anything.

    Returns:
        The controller names (with ``sldmpc-deployed`` and ``sldmpc-shielded`` added when
        ``options.sldmpc_policy`` is set) and the runs.

    Raises:
        ValueError: bad names, seeds, steps, workers, budget, missing model files, or more than
            :data:`baselines.limits.MAX_RUNS` runs.
    """
    names = parse_controllers(controllers)
    if options.sldmpc_policy is not None:
        # the frozen policy alone and behind its shield, reported separately
        for extra in ("sldmpc-deployed", "sldmpc-shielded"):
            if extra not in names:
                names.insert(names.index("sldmpc") + 1 if "sldmpc" in names else 0, extra)
    seed_list = parse_seeds(seeds) if isinstance(seeds, str) else [int(s) for s in seeds]
    if any(s < 0 for s in seed_list):
        raise ValueError(f"seeds must be non-negative, got {_short(seed_list)}")
    runs = make_runs(seed_list, start)
    if len(runs) * len(names) > MAX_RUNS:
        raise ValueError(f"{len(names)} controllers x {len(runs)} runs = {len(runs) * len(names):,} runs; at most "
                         f"{MAX_RUNS:,} allowed in one comparison (split the seeds)")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    for needs in ("sldmpc-deployed", "sldmpc-shielded"):
        if needs in names and options.sldmpc_policy is None:
            raise ValueError(f"controller {needs!r} needs an SL-DMPC policy file (--sldmpc-policy)")
    for f in (options.sldmpc_policy, options.ppo_model):
        if f is not None and not Path(f).is_file():
            raise ValueError(f"model file {str(f)!r} does not exist")
    if "ppo" in names and options.ppo_model is None and (
            isinstance(ppo_timesteps, bool) or not isinstance(ppo_timesteps, int) or ppo_timesteps < 1):
        raise ValueError(f"ppo_timesteps must be a positive integer, got {ppo_timesteps!r}")
    return names, runs


def run_comparison(scenario, controllers: str | Sequence[str] = DEFAULT_CONTROLLERS,
                   seeds: str | Sequence[int] = "0-9", out: str | os.PathLike = "runs/compare", *,
                   start: Literal["random", "fixed", "both"] = "random", steps: int | None = None, workers: int = 1,
                   options: CompareOptions = CompareOptions(), ppo_timesteps: int = 50_000,
                   progress: bool = True, backend=None) -> ComparisonResult:
    """Run every controller on the same runs and write the comparison files (see the module docstring).

    Args:
        scenario: built-in name, ``.toml`` path or :class:`formation_env.Scenario`.
        controllers: names from the registry (a list or ``"a,b,c"``). ``sldmpc-deployed`` is
            added when ``options.sldmpc_policy`` is set.
        seeds: seeds of the random starts (a list or ``"0-9"`` / ``"0,3,5"``).
        out: output directory (created).
        start: ``"random"``, ``"fixed"`` or ``"both"`` (see :func:`make_runs`).
        steps: stop every run after this many steps (default: the whole episode).
        workers: processes running episodes in parallel (1: serial, the fair setting for timings).
        options: :class:`CompareOptions` (shaping, κ, DMPC solver, model files).
        ppo_timesteps: training budget [robot-steps] of PPO when ``ppo`` is requested without
            ``options.ppo_model``; the model is saved as ``out/ppo_model.zip``.
        progress: tqdm bars (runs, and PPO training).
        backend: where the runs execute (:mod:`baselines.backends`: a local pool or Ray); None: ``workers``
            local processes.

    Returns:
        The :class:`ComparisonResult`.

    Raises:
        ValueError: bad names, seeds, steps, workers or missing model files (before anything is run).
    """
    names, runs = check_comparison(controllers, seeds, start=start, steps=steps, workers=workers, options=options,
                                   ppo_timesteps=ppo_timesteps)
    scn = formation_env.load_scenario(scenario)
    out = report.prepare_out_dir(out, "out")
    _torch_single_thread()
    with report.RunStatus(out, command="compare", controllers=", ".join(names)):
        return _compare(scn, names, runs, out, start, steps, workers, options, ppo_timesteps, progress, backend)


def _first_runs(trajs: dict, names: list[str], first: str, out: Path) -> dict[str, Trajectory]:
    """The first run's trajectory of every controller, for the plot: kept ones, or read back from disk and
    thinned in time so that together they stay within MAX_RECORDED_ROBOT_STEPS / 4 robot-steps."""
    picked = {}
    for n in names:
        tr = trajs.get(n, {}).get(first)
        if tr is None:
            tr = Trajectory.load(out / n / f"seed_{first}" / "trajectory.npz")
            every = math.ceil(tr.poses.shape[0] * tr.poses.shape[1] * len(names) * 4 / MAX_RECORDED_ROBOT_STEPS)
            if every > 1:
                k = len(tr.poses[::every]) - 1          # steps of the thinned trajectory
                tr = Trajectory(dt=tr.dt * every, poses=tr.poses[::every], reference=tr.reference[::every],
                                actions=tr.actions[::every][:k], errors=tr.errors[::every],
                                rewards=tr.rewards[::every][:k], costs=tr.costs[::every],
                                compute_s=tr.compute_s[::every][:k])
        picked[n] = tr
    return picked


def _compare(scn, names: list[str], runs: list[RunSpec], out: Path, start: str, steps: int | None, workers: int,
             options: CompareOptions, ppo_timesteps: int, progress: bool, backend=None) -> ComparisonResult:
    """The body of :func:`run_comparison` after validation: PPO training if needed, the runs, the files."""

    info: dict[str, Any] = {}
    if "ppo" in names and options.ppo_model is None:
        from baselines.ppo import train_ppo
        t0 = time.perf_counter()
        ppo = train_ppo(scn, ppo_timesteps, seed=0, shaping=options.shaping, kappa=options.kappa,
                        progress=progress)
        ppo_path = out / "ppo_model.zip"
        report.atomic_write(ppo_path, ppo.save)
        options = CompareOptions(**{**asdict(options), "ppo_model": str(ppo_path)})
        info["PPO"] = (f"trained here: {ppo_timesteps:,} robot-steps (seed 0, {options.shaping}, κ = "
                       f"{options.kappa:g}, random starts and lane obstacles) in {time.perf_counter() - t0:.0f} s; "
                       f"saved to `{ppo_path}` (a small budget: not a converged policy)")
    elif "ppo" in names:
        info["PPO"] = f"model `{options.ppo_model}`"

    tasks = [(scn, n, r, steps, options, str(out)) for n in names for r in runs]
    results: list[tuple[dict, Trajectory] | None] = [None] * len(tasks)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(tasks), desc="compare", unit="run")
    t_start = time.perf_counter()
    csv_path = out / "results.csv"

    first = runs[0].label
    # what the trajectories of a run record [robot-steps]; a comparison holds at most MAX_RECORDED_ROBOT_STEPS
    per_run = scn.num_robots * ((scn.num_steps if steps is None else min(steps, scn.num_steps)) + 1)
    keep_all = len(tasks) <= KEEP_TRAJECTORIES and len(tasks) * per_run <= MAX_RECORDED_ROBOT_STEPS
    keep_first = len(names) * per_run <= MAX_RECORDED_ROBOT_STEPS

    def finished(i: int, res) -> None:
        # a large comparison holds only the first run's trajectories (the plot's), or none; all are on disk
        keep = keep_all or (keep_first and tasks[i][2].label == first)
        results[i] = res if keep else (res[0], None)
        # partial results (finished runs, task order) so a stopped comparison keeps what it did
        _write_csv(csv_path, [_csv_row(r[0]) for r in results if r is not None])
        if bar is not None:
            bar.update(1)

    # the local default is the same process pool as --backend local (single-threaded workers, retried runs)
    try:
        for i, res in (backend or LocalBackend(workers)).map(_run_task, tasks):
            finished(i, res)
    finally:                  # also on Ctrl-C: the bar's line ends before the command's last message
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t_start

    metrics = [r[0] for r in results]
    trajs: dict[str, dict[str, Trajectory]] = {}
    for (met, tr), t in zip(results, tasks):
        if tr is not None:
            trajs.setdefault(t[1], {})[t[2].label] = tr
    summary = summarize(metrics)
    probe = make_env(scn, random_start=runs[0].random_start)
    model = probe.model
    probe.close()
    k_run = metrics[0]["steps"]
    info = {
        "controllers": ", ".join(names),
        "runs": ", ".join(r.label for r in runs) + _START_TEXT[start],
        "episode": f"{k_run} of {model.num_steps} steps of Δt = {model.dt:g} s ({k_run * model.dt:g} s), "
                   f"M = {model.num_robots}, N = {model.horizon}, same env for every controller",
        "execution": (backend.describe() if backend is not None else
                      "serial, single-threaded (timings comparable)" if workers == 1 else
                      f"PARALLEL: {workers} worker processes on {os.cpu_count()} cores — timings noisier "
                      "(runs compete for the CPU)"),
        "shaped-ac": f"SL-DMPC learner, barrier structure removed, {options.shaping} penalty, κ = {options.kappa:g}",
        "DMPC": f"solver {options.dmpc_solver}, dmpc: p_max = {options.dmpc_p_max}, dmpc-p3: p_max = 3",
        **info,
        "SL-DMPC policy": options.sldmpc_policy or "none (sldmpc learns online from the safe initial policy)",
        "wall time": f"{wall:.0f} s for {len(tasks)} runs",
        "compare_trajectories.png": f"run {runs[0].label}, one panel per controller",
        "platform": f"Python {platform.python_version()}, {platform.machine()}, {os.cpu_count()} CPUs",
    }
    md = _markdown(model.scenario_name, info, summary, options)
    files = {"results.csv": out / "results.csv", "results.md": out / "results.md",
             "compare_trajectories.png": out / "compare_trajectories.png",
             "compare_bars.png": out / "compare_bars.png"}
    _write_csv(files["results.csv"], [_csv_row(m) for m in metrics])
    report.write_text(files["results.md"], md + "\n")
    from formation_env.plotting import plot_compare_trajectories
    report.atomic_write(files["compare_trajectories.png"],
                        lambda tmp: plot_compare_trajectories(_first_runs(trajs, names, first, out), model, tmp))
    _plot_bars(summary, files["compare_bars.png"], f"{model.scenario_name}: {len(runs)} runs per controller")
    return ComparisonResult(metrics, summary, md, files, trajs)
