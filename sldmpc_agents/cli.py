"""The ``sldmpc`` command line: run a controller on a scenario and write its metrics, plots and video;
train an offline SL-DMPC policy or the PPO baseline; compare every controller on the same seeds.

Examples::

    sldmpc run --scenario paper_sim --controller sldmpc --out runs/s1_online
    sldmpc run --scenario paper_sim --controller lqr --steps 600 --no-gif --out runs/s1_lqr
    sldmpc run --scenario paper_sim --controller dmpc --mode sqp-p3 --no-gif --out runs/s1_dmpc3
    sldmpc train --scenario paper_real --episodes 20 --seed 0 --out policies/s2.npz
    sldmpc run --scenario paper_real --controller sldmpc --mode offline --policy policies/s2.npz --out runs/s2
    sldmpc train-ppo --scenario paper_sim --timesteps 500000 --out policies/ppo.zip --tensorboard runs/tb
    sldmpc run --scenario paper_sim --controller ppo --policy policies/ppo.zip --out runs/s1_ppo
    sldmpc compare --scenario paper_sim --controllers sldmpc,dmpc,cbf,ppo,shaped-ac,lqr --seeds 0-9 \\
        --ppo-model policies/ppo.zip --out runs/compare

``run`` writes ``metrics.json`` (:func:`formation_env.metrics.episode_metrics`), ``trajectories.png``,
``errors.png``, ``rollout.gif`` (unless ``--no-gif``) and ``trajectory.npz``
(:meth:`formation_env.evaluation.Trajectory.save`) into ``--out``. ``compare`` is
:func:`baselines.compare.run_comparison` (see there for the files it writes).

A user's mistake (unknown scenario or controller, malformed scenario file, missing policy file, bad
argument) prints one line ``sldmpc: error: <message>`` on stderr and exits with status 2, never a
traceback. Controllers are looked up in :data:`CONTROLLERS`; a baseline joins the command line with
:func:`register_controller`.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

__all__ = ["CONTROLLERS", "ControllerEntry", "UsageError", "main", "register_controller"]

PROG = "sldmpc"
# The GIF keeps at most this many frames; longer episodes keep every n-th step.
MAX_GIF_FRAMES = 300
# GIF playback speed relative to simulated time (2: a 60 s episode plays in 30 s).
GIF_SPEEDUP = 2.0


class UsageError(Exception):
    """A mistake of the user (bad argument, missing file): reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse prints usage plus a message and exits; we want one line, so turn errors into exceptions."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        raise UsageError(message)


# ------------------------------------------------------------------------------------------ controllers
@dataclass(frozen=True)
class ControllerEntry:
    """How the command line builds one controller.

    Attributes:
        factory: ``factory(env, mode, policy) -> controller`` meeting
            :class:`formation_env.evaluation.Controller`; ``mode`` is one of ``modes`` (None if the
            controller has none), ``policy`` a checked, existing file or None. Raise :class:`UsageError`
            for an unusable combination.
        modes: the ``--mode`` values it accepts, first = default; empty if it has no modes.
        uses_policy: whether ``--policy FILE`` means anything to it.
        help: one line for ``--help``.
    """

    factory: Callable[[Any, str | None, Path | None], Any]
    modes: tuple[str, ...] = ()
    uses_policy: bool = False
    help: str = ""


def _make_lqr(env, mode: str | None, policy: Path | None):
    from baselines.nominal import LQRController

    return LQRController.from_env(env)


def _import_sldmpc():
    try:
        mod = importlib.import_module("sldmpc_agents.controller")
    except ModuleNotFoundError as err:
        # Only a missing controller module is the user's problem; a broken import inside it is a bug.
        if err.name not in ("sldmpc_agents.controller",):
            raise
        raise UsageError("controller 'sldmpc' is not available (sldmpc_agents.controller is missing)") from None
    return mod


def _make_sldmpc(env, mode: str | None, policy: Path | None):
    mod = _import_sldmpc()
    if policy is not None:
        # offline: deploy the trained weights frozen; online: keep learning from them.
        try:
            return mod.SLDMPC.load(policy, env, mode=mode)
        except (ValueError, KeyError, OSError) as err:
            raise UsageError(f"cannot load policy {str(policy)!r}: {err}") from None
    return mod.SLDMPC.from_env(env, config=mod.SLDMPCConfig(), mode=mode)


def _make_dmpc(env, mode: str | None, policy: Path | None):
    from baselines.dmpc import DMPCConfig, DMPCController

    # mode "<solver>-p<p_max>", e.g. "sqp-p1" (the real-time variant, the default) or "ipopt-p3"
    solver, _, p_max = (mode or "sqp-p1").partition("-p")
    return DMPCController.from_env(env, DMPCConfig(solver=solver, max_iterations=int(p_max)))


def _make_cbf(env, mode: str | None, policy: Path | None):
    from baselines.cbf import CBFController

    return CBFController.from_env(env)


def _make_ppo(env, mode: str | None, policy: Path | None):
    if policy is None:
        raise UsageError("controller 'ppo' needs --policy MODEL.zip (a trained SB3 model, e.g. from "
                         "`sldmpc train-ppo`)")
    import pickle
    import zipfile

    from baselines.ppo import PPOController

    try:
        return PPOController.from_env(env, policy)
    except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile, pickle.UnpicklingError) as err:
        # a file that is not an SB3 model, or one trained on another observation layout
        raise UsageError(f"cannot load PPO model {str(policy)!r}: {err}") from None


def _make_shaped_ac(env, mode: str | None, policy: Path | None):
    from baselines.shaped_ac import ShapedACController

    return ShapedACController.from_env(env, shaping=mode or "ipf", kappa=100.0)


CONTROLLERS: dict[str, ControllerEntry] = {
    "sldmpc": ControllerEntry(_make_sldmpc, modes=("online", "offline"), uses_policy=True,
                              help="SL-DMPC (online learning, or offline-trained and deployed)"),
    "lqr": ControllerEntry(_make_lqr, help="nominal local LQR on the formation error (no avoidance)"),
    "dmpc": ControllerEntry(_make_dmpc, modes=("sqp-p1", "sqp-p3", "ipopt-p1", "ipopt-p3"),
                            help="cooperative DMPC (CasADi NLP per robot; --mode SOLVER-pP_MAX, default sqp-p1, "
                                 "the real-time variant)"),
    "cbf": ControllerEntry(_make_cbf, help="CBF-QP safety filter around the local LQR"),
    "ppo": ControllerEntry(_make_ppo, uses_policy=True,
                           help="shaped-cost PPO; needs --policy MODEL.zip from `sldmpc train-ppo`"),
    "shaped-ac": ControllerEntry(_make_shaped_ac, modes=("ipf", "apf"),
                                 help="SL-DMPC's learner without the barrier structure, penalty in the cost "
                                      "(--mode ipf or apf, κ = 100)"),
}
"""Controllers known to ``sldmpc run --controller NAME`` (baselines are imported only when used).

A new controller joins with :func:`register_controller`.
"""

# Controllers the project plans but has not built; named in the error message so a user knows they are coming.
PLANNED_CONTROLLERS: tuple[str, ...] = ()


def register_controller(name: str, entry: ControllerEntry) -> None:
    """Make a controller available as ``sldmpc run --controller name`` (replaces an existing entry)."""
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"controller name must be alphanumeric (with - or _), got {name!r}")
    CONTROLLERS[name] = entry


def _controller_entry(name: str) -> ControllerEntry:
    if name in CONTROLLERS:
        return CONTROLLERS[name]
    known = ", ".join(sorted(CONTROLLERS))
    if name in PLANNED_CONTROLLERS:
        raise UsageError(f"controller {name!r} is planned but not implemented yet; available: {known}")
    raise UsageError(f"unknown controller {name!r}; available: {known}")


# ------------------------------------------------------------------------------------------ helpers
def _parse_number(text: str, kind: type, minimum: float, what: str):
    """argparse type: ``kind(text)``, finite and >= ``minimum``, or an error saying ``what`` was expected."""
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if not (math.isfinite(value) and value >= minimum):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def _seed(text: str) -> int:
    return _parse_number(text, int, 0, "a non-negative integer")


def _positive_int(text: str) -> int:
    return _parse_number(text, int, 1, "a positive integer")


def _positive_float(text: str) -> float:
    value = _parse_number(text, float, 0.0, "a positive number")
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _existing_file(path: str | None, what: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{what} {path!r} does not exist")
    return p


def _fmt(x: float | None, unit: str = "", digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}{(' ' + unit) if unit else ''}"


def summary(metrics: dict) -> str:
    """A few human-readable lines of an :func:`~formation_env.metrics.episode_metrics` result."""
    c = metrics["compute_ms_per_step"]
    mode = f" ({metrics['mode']})" if metrics.get("mode") else ""
    return "\n".join([
        f"{metrics['scenario']}: {metrics['controller']}{mode}, seed {metrics['seed']}, "
        f"{metrics['steps']} steps ({metrics['duration_s']:.1f} s)",
        f"  success: {'yes' if metrics['success'] else 'no'} | collisions: {metrics['collisions']} "
        f"(obstacle {metrics['obstacle_collisions']}, robot {metrics['robot_collisions']}) | "
        f"constraint violations: {metrics['constraint_violations']}",
        f"  final formation error: {_fmt(metrics['final_formation_error_m'], 'm')} | "
        f"min obstacle clearance: {_fmt(metrics['min_obstacle_clearance_m'], 'm')} | "
        f"min robot distance: {_fmt(metrics['min_robot_distance_m'], 'm')}",
        f"  compute per step: median {_fmt(c['median'], 'ms')}, p95 {_fmt(c['p95'], 'ms')}, "
        f"max {_fmt(c['max'], 'ms')}",
    ])


# ------------------------------------------------------------------------------------------ commands
def _cmd_run(args: argparse.Namespace) -> int:
    import formation_env
    from formation_env.evaluation import rollout
    from formation_env.metrics import episode_metrics
    from formation_env.plotting import plot_errors, plot_trajectories

    entry = _controller_entry(args.controller)
    policy = _existing_file(args.policy, "policy file")
    if policy is not None and not entry.uses_policy:
        raise UsageError(f"controller {args.controller!r} takes no --policy")
    if entry.modes:
        mode = args.mode or ("offline" if policy is not None else entry.modes[0])
        if mode not in entry.modes:
            raise UsageError(f"controller {args.controller!r} has modes {', '.join(entry.modes)}, got {mode!r}")
    else:
        if args.mode is not None:
            print(f"{PROG}: note: controller {args.controller!r} has no modes; --mode ignored", file=sys.stderr)
        mode = None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {args.out!r} exists and is not a directory")

    save_video = None
    if not args.no_gif:
        try:
            from formation_env.video import save_video
        except ImportError as err:
            raise UsageError(f"cannot write the GIF ({err}); pass --no-gif") from None

    overrides = {"initial": {"kind": "random", "poses": []}} if args.start == "random" else {}
    env = formation_env.parallel_env(args.scenario, render_mode="rgb_array", **overrides)
    try:
        model = env.model
        controller = entry.factory(env, mode, policy)
        steps = model.num_steps if args.steps is None else min(args.steps, model.num_steps)
        every = 0 if args.no_gif else max(1, math.ceil(steps / MAX_GIF_FRAMES))
        traj = rollout(env, controller, seed=args.seed, max_steps=steps, render_every=every,
                       progress=f"{args.controller} on {model.scenario_name}")
        metrics = episode_metrics(traj, model, scenario=model.scenario_name,
                                  controller=getattr(controller, "name", args.controller), mode=mode,
                                  seed=args.seed)
        metrics["run"] = {"scenario_arg": str(args.scenario), "start": args.start,
                          "policy": None if policy is None else str(policy)}
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
        title = f"{model.scenario_name}: {metrics['controller']}" + (f" ({mode})" if mode else "")
        plot_trajectories(traj, model, out / "trajectories.png", title=title)
        plot_errors(traj, model, out / "errors.png", title=title)
        traj.save(out / "trajectory.npz")
        written = ["metrics.json", "trajectories.png", "errors.png", "trajectory.npz"]
        if save_video is not None:
            fps = max(1, min(50, round(GIF_SPEEDUP / (model.dt * every))))
            save_video(traj.frames, out / "rollout.gif", fps)
            written.append("rollout.gif")
    finally:
        env.close()
    print(summary(metrics))
    print(f"  wrote {out}/{{{', '.join(written)}}}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import formation_env

    out = Path(args.out)
    if out.suffix != ".npz":
        raise UsageError(f"--out must name a .npz file, got {args.out!r}")
    formation_env.load_scenario(args.scenario)  # fail fast, before importing and building anything
    mod = _import_sldmpc()
    out.parent.mkdir(parents=True, exist_ok=True)
    ctrl = mod.train_offline(args.scenario, episodes=args.episodes, seed=args.seed, config=mod.SLDMPCConfig(),
                             progress=True)
    written = ctrl.save(out)
    print(f"trained SL-DMPC on {args.scenario} for {args.episodes} episodes (seed {args.seed}); "
          f"wrote {written or out}")
    return 0


def _cmd_train_ppo(args: argparse.Namespace) -> int:
    import formation_env

    out = Path(args.out)
    if out.suffix != ".zip":
        raise UsageError(f"--out must name a .zip file (a Stable-Baselines3 model), got {args.out!r}")
    formation_env.load_scenario(args.scenario)  # fail fast, before importing torch
    if args.tensorboard is not None:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise UsageError("--tensorboard needs the 'tensorboard' package, which is not installed") from None
    from baselines.ppo import train_ppo

    out.parent.mkdir(parents=True, exist_ok=True)
    model = train_ppo(args.scenario, args.timesteps, seed=args.seed, shaping=args.shaping, kappa=args.kappa,
                      tensorboard_log=args.tensorboard, progress=True, torch_threads=1)
    model.save(out)
    print(f"trained shaped-cost PPO ({args.shaping}, kappa {args.kappa:g}) on {args.scenario} for "
          f"{args.timesteps} robot-steps (seed {args.seed}); wrote {out}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    import os

    # Fair timings are single-threaded; the BLAS/OpenMP thread count is read when numpy is first imported.
    if "numpy" not in sys.modules:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[var] = "1"
    import formation_env
    from baselines.compare import CompareOptions, parse_controllers, parse_seeds, run_comparison

    try:
        names = parse_controllers(args.controllers)
    except ValueError as err:
        raise UsageError(f"--controllers: {err}") from None
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UsageError(f"--seeds: {err}") from None
    ppo_model = _existing_file(args.ppo_model, "--ppo-model file")
    policy = _existing_file(args.sldmpc_policy, "--sldmpc-policy file")
    if "sldmpc-deployed" in names and policy is None:
        raise UsageError("controller 'sldmpc-deployed' needs --sldmpc-policy FILE (a policy from `sldmpc train`)")
    if ppo_model is not None and "ppo" not in names:
        print(f"{PROG}: note: 'ppo' is not among --controllers; --ppo-model ignored", file=sys.stderr)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {args.out!r} exists and is not a directory")
    scn = formation_env.load_scenario(args.scenario)
    if ppo_model is not None and "ppo" in names:
        _make_ppo(formation_env.parallel_env(scn), None, ppo_model)   # a bad model file: one line, before any run
    options = CompareOptions(shaping=args.shaping, kappa=args.kappa,
                             ppo_model=None if ppo_model is None else str(ppo_model),
                             sldmpc_policy=None if policy is None else str(policy))
    if "ppo" in names and ppo_model is None:
        print(f"{PROG}: note: no --ppo-model; training PPO here with a budget of {args.ppo_timesteps} robot-steps",
              file=sys.stderr)
    result = run_comparison(scn, names, seeds, out, start=args.start, steps=args.steps, workers=args.workers,
                            options=options, ppo_timesteps=args.ppo_timesteps, progress=True)
    for line in result.markdown.splitlines():
        if line.startswith(("* collisions", "* deployed", "* online")):
            print(line)
    print(f"wrote {out}/{{{', '.join(result.files)}}} and {len(result.metrics)} run directories")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``sldmpc`` (errors raise :class:`UsageError` instead of exiting)."""
    parser = _Parser(prog=PROG, description="Safe formation control with SL-DMPC and baselines.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser("run", help="run one episode and write metrics, plots, video and trajectory",
                         description="Run one episode of a controller on a scenario.")
    run.add_argument("--scenario", required=True, help="built-in name (paper_sim, paper_real) or a .toml file")
    controllers = "; ".join(f"{k}: {v.help}" for k, v in CONTROLLERS.items())
    run.add_argument("--controller", default="sldmpc", help=f"controller (default sldmpc). {controllers}")
    run.add_argument("--mode", default=None, help="sldmpc: online (learn while running; the default without "
                     "--policy) or offline (frozen weights; the default with --policy); dmpc: sqp-p1 (default), "
                     "sqp-p3, ipopt-p1, ipopt-p3; shaped-ac: ipf (default) or apf")
    run.add_argument("--policy", default=None, metavar="FILE",
                     help="trained policy (sldmpc: .npz from `sldmpc train`; ppo: .zip from `sldmpc train-ppo`)")
    run.add_argument("--seed", type=_seed, default=0, help="episode seed (default 0)")
    run.add_argument("--start", choices=("fixed", "random"), default="fixed",
                     help="the scenario's initial condition, or a seeded random start (spec §2.1)")
    run.add_argument("--steps", type=_positive_int, default=None, metavar="K",
                     help="stop after K steps (default: the whole episode)")
    run.add_argument("--no-gif", action="store_true", help="do not render rollout.gif (faster)")
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.set_defaults(func=_cmd_run)

    train = sub.add_parser("train", help="train an offline SL-DMPC policy",
                           description="Train SL-DMPC offline (spec §4.9) and save the policy.")
    train.add_argument("--scenario", required=True, help="built-in name or a .toml file")
    train.add_argument("--episodes", type=_positive_int, default=20, help="training episodes (default 20)")
    train.add_argument("--seed", type=_seed, default=0, help="training seed (default 0)")
    train.add_argument("--out", required=True, metavar="FILE", help="policy file to write (.npz)")
    train.set_defaults(func=_cmd_train)

    tppo = sub.add_parser("train-ppo", help="train the shaped-cost PPO baseline",
                          description="Train the shared-parameter shaped-cost PPO baseline (spec §5.3) and save "
                                      "the Stable-Baselines3 model.")
    tppo.add_argument("--scenario", required=True, help="built-in name or a .toml file")
    tppo.add_argument("--timesteps", type=_positive_int, default=200_000, metavar="T",
                      help="training budget in robot-steps (default 200000)")
    tppo.add_argument("--out", required=True, metavar="FILE", help="model file to write (.zip)")
    tppo.add_argument("--seed", type=_seed, default=0, help="training seed (default 0)")
    tppo.add_argument("--shaping", choices=("ipf", "apf"), default="ipf", help="penalty (default ipf)")
    tppo.add_argument("--kappa", type=_positive_float, default=100.0, metavar="K", help="penalty weight (default 100)")
    tppo.add_argument("--tensorboard", default=None, metavar="DIR", help="write TensorBoard logs to DIR")
    tppo.set_defaults(func=_cmd_train_ppo)

    cmp_ = sub.add_parser("compare", help="run several controllers on the same seeds and compare them",
                          description="Run every controller on the same seeds/initial conditions of one scenario "
                                      "and write results.csv, results.md, compare_trajectories.png, "
                                      "compare_bars.png and one directory per run (baselines.compare).")
    cmp_.add_argument("--scenario", required=True, help="built-in name or a .toml file")
    cmp_.add_argument("--controllers", default="sldmpc,dmpc,cbf,ppo,shaped-ac,lqr", metavar="LIST",
                      help="comma-separated: sldmpc, sldmpc-deployed, dmpc, dmpc-p3, cbf, ppo, shaped-ac, lqr "
                           "(default sldmpc,dmpc,cbf,ppo,shaped-ac,lqr)")
    cmp_.add_argument("--seeds", default="0-9", metavar="SPEC", help="seeds, e.g. 0-9 or 0,3,5 (default 0-9)")
    cmp_.add_argument("--start", choices=("random", "fixed", "both"), default="random",
                      help="random: a seeded random start per seed (default); fixed: the scenario's own start "
                           "only (one run); both: the fixed start plus the seeded ones (spec §7)")
    cmp_.add_argument("--steps", type=_positive_int, default=None, metavar="K",
                      help="stop every run after K steps (default: the whole episode)")
    cmp_.add_argument("--workers", type=_positive_int, default=1, metavar="N",
                      help="parallel processes (default 1; timings are only fair with 1)")
    cmp_.add_argument("--ppo-model", default=None, metavar="FILE", help="trained PPO model (.zip) for 'ppo'")
    cmp_.add_argument("--ppo-timesteps", type=_positive_int, default=50_000, metavar="T",
                      help="without --ppo-model: train PPO here for T robot-steps (default 50000)")
    cmp_.add_argument("--sldmpc-policy", default=None, metavar="FILE",
                      help="offline SL-DMPC policy (.npz from `sldmpc train`): adds 'sldmpc-deployed' (AC10)")
    cmp_.add_argument("--shaping", choices=("ipf", "apf"), default="ipf",
                      help="penalty of shaped-ac and of PPO trained here (default ipf)")
    cmp_.add_argument("--kappa", type=_positive_float, default=100.0, metavar="K",
                      help="penalty weight of shaped-ac and of PPO trained here (default 100)")
    cmp_.add_argument("--out", required=True, metavar="DIR", help="output directory")
    cmp_.set_defaults(func=_cmd_compare)

    rep = sub.add_parser("reproduce", help="run the paper's acceptance checks and the ablations",
                         description="Reproduce the paper: spec §7 acceptance criteria AC1-AC9, AC12, AC14 and the "
                                     "§5.3 ablations; writes results.md and results.json "
                                     "(sldmpc_agents.experiments).")
    rep.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output directory")
    rep.add_argument("--seeds", type=_positive_int, default=10, help="random-start seeds 0..n-1 (default 10)")
    rep.add_argument("--ablation-seeds", type=_positive_int, default=2, help="seeds per ablation (default 2)")
    rep.add_argument("--episodes", type=_positive_int, default=20, help="offline training episodes (default 20)")
    rep.add_argument("--pretrain-episodes", type=_positive_int, default=5,
                     help="offline pre-training episodes of the pre-training ablation (default 5)")
    rep.add_argument("--workers", type=_positive_int, default=2, help="parallel processes (default 2)")
    rep.add_argument("--skip-ablations", action="store_true", help="acceptance checks only")
    rep.set_defaults(func=_cmd_reproduce)
    return parser


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from sldmpc_agents.experiments import main as reproduce

    argv = ["--out", args.out, "--seeds", str(args.seeds), "--ablation-seeds", str(args.ablation_seeds),
            "--episodes", str(args.episodes), "--pretrain-episodes", str(args.pretrain_episodes),
            "--workers", str(args.workers)] + (["--skip-ablations"] if args.skip_ablations else [])
    return reproduce(argv)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


_EXTRA_MODULES = {"torch", "stable_baselines3", "casadi", "osqp", "tensorboard"}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sldmpc`` console script.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        0 on success, 2 for a user's mistake (one line on stderr), 1 for an I/O failure, 130 on Ctrl-C.
    """
    from formation_env import ScenarioError

    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (UsageError, ScenarioError) as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:
        # the baselines need the optional extra (torch, SB3, CasADi, OSQP); anything else is a bug
        if (err.name or "").split(".")[0] not in _EXTRA_MODULES:
            raise
        print(f"{PROG}: error: this needs the '{err.name}' package of the baselines extra: "
              f"pip install torch==2.13.0 && pip install -e '.[baselines]' (or `make setup`)", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
