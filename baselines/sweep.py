"""``sldmpc sweep``: every controller on the seeded scenarios of a family (:mod:`formation_env.families`).

One run per (scenario, controller): the family's scenario number ``seed`` with its seeded random start,
through the one episode runner. Outputs in ``out``:

* ``results.csv``: one row per run with the columns of ``sldmpc compare``'s results.csv (``controller``,
  ``success``, ``collisions``, ...) plus the scenario's parameters (``family``, ``robots``, ``reference``,
  ``obstacles``, ``delay_kind``, ...) and ``halted`` (final eps_p > 1 m with no collision: the formation
  stopped far from its slots). Rewritten (atomically) as runs finish, so a stopped sweep keeps what it did;
  rows are in task order, so the file does not depend on the backend or the order runs finished in.
* ``results.md``: success rate, collisions, violations and halts per controller, and the success rate per
  controller and family feature (reference kind, formation size, obstacle count, imperfections).
* ``sweep_success.png``: success rate per controller and reference kind.
* ``status.json``: ``running`` (with the process id and a heartbeat), then ``complete``, ``interrupted``
  (Ctrl-C: results.csv keeps the finished runs) or ``failed`` (:class:`formation_env.report.RunStatus`).
* ``<controller>/<family>_<seed>/metrics.json``: each run's metrics.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from formation_env import families, report
from formation_env.runner import run_episode

from .backends import LocalBackend
from .compare import CompareOptions, _csv_row, _write_csv, controller_options, parse_controllers
from .limits import MAX_RUNS

__all__ = ["HALT_THRESHOLD_M", "SweepResult", "check_sweep", "is_timing_column", "run_sweep"]

HALT_THRESHOLD_M = 1.0
"""A run with final eps_p above this and no collision counts as a halt."""


def is_timing_column(name: str) -> bool:
    """Columns that measure compute time (differ between runs of the same seed); the rest is reproducible."""
    return "compute_ms" in name or "wall" in name



@dataclass(frozen=True)
class SweepResult:
    """The rows of results.csv (task order), the text of results.md and the files written."""

    rows: list[dict]
    markdown: str
    files: dict[str, Path]


def _sweep_task(task) -> dict:
    family, seed, name, steps, out_dir, options = task
    draw = families.generate(family, seed)
    ep = run_episode(draw.scenario, name, controller_options(name, seed=seed, options=options), seed=seed,
                     random_start=True, steps=steps, out=Path(out_dir) / name / f"{family}_{seed}",
                     files=("metrics",), run_info={"family": family})
    row = _csv_row(ep.metrics)
    row.update({f"scenario_{k}" if k in row else k: v for k, v in draw.params.items()})
    fe = row.get("final_formation_error_m")
    row["halted"] = bool(fe is not None and fe > HALT_THRESHOLD_M and not row.get("collisions"))
    return row


def _bucket(row: dict) -> dict[str, str]:
    m = int(row["robots"])
    size = "2-5" if m <= 5 else "6-11" if m <= 11 else "12-16" if m <= 16 else "17+"
    k = int(row["obstacles"])
    out = {"reference": str(row["reference"]), "robots": size,
           "obstacles": "0" if k == 0 else "1-2" if k <= 2 else "3+",
           "imperfect": "yes" if (row["delay_steps"] or row["drop_prob"] or row["noise"]
                                  or row["integrator"] == "rk4") else "no"}
    if row.get("layout"):                       # the clutter family: its features (wall, gate, pocket, field)
        out["layout"] = str(row["layout"])
    return out


def _pct(xs: list[bool]) -> str:
    return f"{100.0 * sum(xs) / len(xs):.0f}% ({sum(xs)}/{len(xs)})" if xs else "-"


def _markdown(family: str, seeds: Sequence[int], names: list[str], rows: list[dict], info: dict) -> str:
    lines = [f"# sldmpc sweep: family `{family}`, seeds {min(seeds)}-{max(seeds)} ({len(seeds)} scenarios)", ""]
    lines += [f"* {k}: {v}" for k, v in info.items()] + [""]
    lines += ["| controller | runs | success | runs with collisions | collisions | violations | halts "
              "| median final eps_p [m] | longest stall [s] | robots left behind |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        rs = [r for r in rows if r["controller"] == n]
        fe = [r["final_formation_error_m"] for r in rs if r.get("final_formation_error_m") is not None]
        stall = max((float(r.get("max_stall_s") or 0.0) for r in rs), default=0.0)
        lines.append(f"| {n} | {len(rs)} | {_pct([bool(r['success']) for r in rs])} | "
                     f"{sum(1 for r in rs if r['collisions'])} | {sum(int(r['collisions']) for r in rs)} | "
                     f"{sum(int(r.get('constraint_violations') or 0) for r in rs)} | "
                     f"{sum(1 for r in rs if r['halted'])} | {np.median(fe) if fe else math.nan:.3f} | "
                     f"{stall:.2f} | {sum(int(r.get('robots_far_at_end') or 0) for r in rs)} |")
    lines += ["", "Success = no collision and final eps_p <= the success tolerance (0.10 m); a halt = final "
              f"eps_p > {HALT_THRESHOLD_M:g} m with no collision. Longest stall: the longest time any robot stood "
              "(< 0.05 m/s) more than 0.5 m from its slot; robots left behind: robots ending more than 1 m from "
              "their slot, summed over runs.", ""]
    for feat in ("reference", "robots", "obstacles", "imperfect", "layout"):
        if not all(feat in _bucket(r) for r in rows):
            continue
        values = sorted({_bucket(r)[feat] for r in rows})
        lines += [f"## success by {feat}", "", f"| {feat} | " + " | ".join(names) + " |",
                  "|---|" + "---|" * len(names)]
        for v in values:
            cells = [_pct([bool(r["success"]) for r in rows if r["controller"] == n and _bucket(r)[feat] == v])
                     for n in names]
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _plot(rows: list[dict], names: list[str], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    kinds = sorted({str(r["reference"]) for r in rows})
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(kinds) * max(len(names), 1) / 3, 3.2))
    width = 0.8 / max(len(names), 1)
    for j, n in enumerate(names):
        vals = []
        for kd in kinds:
            rs = [r for r in rows if r["controller"] == n and str(r["reference"]) == kd]
            vals.append(100.0 * sum(bool(r["success"]) for r in rs) / len(rs) if rs else 0.0)
        ax.bar(np.arange(len(kinds)) + j * width, vals, width, label=n)
    ax.set_xticks(np.arange(len(kinds)) + 0.4 - width / 2, kinds)
    ax.set_ylabel("success [%]")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    report.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


def check_sweep(family: str, seeds: Sequence[int], controllers: Sequence[str]) -> tuple[list[int], list[str]]:
    """Validate the arguments of :func:`run_sweep` without running anything; returns the seeds and names.

    Raises:
        ValueError: unknown family, empty seeds or controllers, more than :data:`baselines.limits.MAX_RUNS`
            runs, or a family that cannot generate its first scenario.
    """
    if family not in families.FAMILIES:
        raise ValueError(f"unknown family {family!r}; families are {', '.join(families.FAMILIES)}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("a sweep needs at least one seed")
    names = parse_controllers(controllers)
    if len(seeds) * len(names) > MAX_RUNS:
        raise ValueError(f"{len(names)} controllers x {len(seeds)} scenarios = {len(seeds) * len(names):,} runs; at "
                         f"most {MAX_RUNS:,} allowed in one sweep (split the seeds)")
    for s in seeds[:1]:
        families.generate(family, s)          # a generator error before any worker starts
    return seeds, names


def run_sweep(family: str, seeds: Sequence[int], controllers: Sequence[str], out: str | Path, *,
              backend=None, steps: int | None = None, options: CompareOptions = CompareOptions(),
              progress: bool = False) -> SweepResult:
    """Run ``controllers`` on the scenarios ``seeds`` of ``family`` and write the files of the module docstring.

    Raises:
        ValueError: unknown family, empty seeds or controllers, more than
            :data:`baselines.limits.MAX_RUNS` runs.
    """
    seeds, names = check_sweep(family, seeds, controllers)
    out = report.prepare_out_dir(out)
    backend = backend or LocalBackend(1)
    with report.RunStatus(out, command="sweep", family=family, controllers=", ".join(names)):
        return _sweep(family, seeds, names, out, backend, steps, options, progress)


def _sweep(family: str, seeds: list[int], names: list[str], out: Path, backend, steps: int | None,
           options: CompareOptions, progress: bool) -> SweepResult:
    """The body of :func:`run_sweep` after validation: the runs (results.csv as they finish), then the tables."""
    tasks = [(family, s, n, steps, str(out), options) for s in seeds for n in names]
    rows: list[dict | None] = [None] * len(tasks)
    csv_path = out / "results.csv"
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(tasks), desc=f"sweep {family}", unit="run")
    t0 = time.perf_counter()
    try:
        for i, row in backend.map(_sweep_task, tasks):
            rows[i] = row
            _write_csv(csv_path, [r for r in rows if r is not None])       # partial results, in task order
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"{row['controller']} {family}_{row['seed']}")
    finally:                  # also on Ctrl-C: the bar's line ends before the command's last message
        if bar is not None:
            bar.close()
    done = [r for r in rows if r is not None]
    info = {"controllers": ", ".join(names), "backend": backend.describe(),
            "episodes": "whole" if steps is None else f"cut at {steps} steps (halts then mean little)",
            "wall time": f"{time.perf_counter() - t0:.0f} s for {len(tasks)} runs",
            "generator": f"`formation_env.families.generate({family!r}, seed)`"}
    md = _markdown(family, seeds, names, done, info)
    files = {"results.csv": csv_path, "results.md": out / "results.md", "sweep_success.png": out / "sweep_success.png"}
    report.write_text(files["results.md"], md + "\n")
    _plot(done, names, files["sweep_success.png"], f"sweep {family}: {len(seeds)} scenarios")
    return SweepResult(done, md, files)
