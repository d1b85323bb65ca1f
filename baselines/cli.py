"""The ``sldmpc`` command line (the application layer): run a controller on a scenario and write its
metrics, plots and video; train an offline SL-DMPC policy or the PPO baseline; compare every controller on
the same seeds; reproduce the paper's checks.

Examples::

    sldmpc run --scenario paper_sim --controller sldmpc --out runs/s1_online
    sldmpc run --scenario paper_sim --controller lqr --steps 600 --no-gif --out runs/s1_lqr
    sldmpc run --scenario paper_sim --controller dmpc --mode sqp-p3 --no-gif --out runs/s1_dmpc3
    sldmpc train --scenario paper_real --episodes 20 --seed 0 --out policies/s2.npz
    sldmpc run --scenario paper_real --controller sldmpc --mode offline --policy policies/s2.npz --out runs/s2
    sldmpc train-ppo --scenario paper_sim --timesteps 500000 --out policies/ppo.zip --tensorboard runs/tb
    sldmpc train-ppo --scenario paper_sim --lagrangian --timesteps 2000000 --out policies/ppo_lag.zip
    sldmpc train-ppo --algo ppo-lag --scenario paper_sim --out runs/rl/ppo-lag      # 20M robot-steps x seeds 0-4
    sldmpc run --scenario paper_sim --controller ppo-lag --policy policies/ppo_lag.zip --video mp4 --out runs/lag
    sldmpc run --scenario paper_sim --controller ppo --policy policies/ppo.zip --out runs/s1_ppo
    sldmpc compare --scenario paper_sim --controllers sldmpc,dmpc,cbf,ppo,shaped-ac,lqr --seeds 0-9 \\
        --ppo-model policies/ppo.zip --out runs/compare

Every command goes through the one controller registry (:mod:`formation_env.registry`; ``--controller``
lists what is registered) and the one episode runner (:func:`formation_env.runner.run_episode`): ``run`` is
one call of it, ``compare`` (:func:`baselines.compare.run_comparison`) and ``reproduce``
(:func:`sldmpc_agents.experiments.reproduce`) are loops over it. ``train`` and ``train-ppo`` call the
``trainer`` of the registered ``sldmpc`` and ``ppo`` controllers.

``run`` writes ``metrics.json`` (:func:`formation_env.metrics.episode_metrics`), ``trajectories.png``,
``errors.png``, ``rollout.gif`` (unless ``--no-gif``), ``trajectory.npz`` and ``status.json`` into ``--out``
(:mod:`formation_env.report`; every file is written atomically, ``--out`` is checked writable first).

A user's mistake (unknown scenario or controller, malformed scenario file, missing or unloadable policy file,
bad argument, unwritable ``--out``) prints one line ``sldmpc: error: <message>`` on stderr and exits with
status 2, never a traceback, before any folder is created or any work starts (``docs/errors.md`` lists them).
Every count has an upper bound (:mod:`baselines.limits`, shown in ``--help``), so no argument value starts
work that cannot finish or that outgrows the memory budget; Ctrl-C stops any command (exit 130), keeping what
finished. ``sldmpc status DIR`` reports the run folders under DIR, a killed run as ``interrupted``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import stat
import sys
from pathlib import Path
from typing import Sequence

from baselines import limits
from formation_env import registry, report

__all__ = ["UsageError", "build_parser", "main"]

PROG = "sldmpc"


class UsageError(Exception):
    """A mistake of the user (bad argument, missing file): reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse prints usage plus a message and exits; we want one line, so turn errors into exceptions."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        raise UsageError(message)


# ------------------------------------------------------------------------------------------ helpers
def _parse_number(text: str, kind: type, minimum: float, what: str, maximum: float = math.inf):
    """argparse type: ``kind(text)``, finite and in [``minimum``, ``maximum``], or an error saying ``what`` was
    expected (the bounds are :mod:`baselines.limits`)."""
    shown = text if len(text) <= 40 else text[:30] + f"... ({len(text):,} characters)"
    t = text.strip()
    try:
        if kind is int and not _INTEGER.fullmatch(t):
            raise ValueError(t)
        value = kind(t)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"must be {what}, got {shown!r}") from None
    if not (math.isfinite(value) and value >= minimum):
        raise argparse.ArgumentTypeError(f"must be {what}, got {shown!r}")
    if value > maximum:
        bound = f"{maximum:,}" if isinstance(maximum, int) else f"{maximum:g}"
        raise argparse.ArgumentTypeError(f"must be at most {bound}, got {shown!r}")
    return value


_INTEGER = re.compile(r"\+?[0-9]{1,30}")


def _count(minimum: int, maximum: int, what: str = ""):
    """argparse type: an integer in [minimum, maximum]."""
    what = what or ("a positive integer" if minimum == 1 else "a non-negative integer")

    def parse(text: str) -> int:
        return _parse_number(text, int, minimum, what, maximum)
    parse.__name__ = "integer"              # argparse names the type in some messages
    return parse


_seed = _count(0, limits.MAX_SEED)
_steps = _count(1, limits.MAX_STEPS)


def _workers(text: str) -> int:
    return _parse_number(text, int, 1, "a positive integer", limits.max_workers())


def _kappa(text: str) -> float:
    value = _parse_number(text, float, 0.0, "a positive number", limits.MAX_KAPPA)
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _existing_file(path: str | None, what: str) -> Path | None:
    """``path`` as a Path if it names a readable regular file, else a :class:`UsageError` saying what it is."""
    if path is None:
        return None
    shown = report.clean_message(path)
    shown = repr(shown if len(shown) <= 80 else shown[:70] + "...")
    if not path or "\0" in path:
        raise UsageError(f"{what} {shown} is not a valid path")
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise UsageError(f"{what} {shown} does not exist") from None
    except OSError as err:
        raise UsageError(f"{what} {shown} cannot be read ({err.strerror or err})") from None
    if stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{what} {shown} is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f"{what} {shown} is not a regular file")
    if not os.access(p, os.R_OK):
        raise UsageError(f"{what} {shown} cannot be read (permission denied)")
    return p


# ------------------------------------------------------------------------------------------ commands
def _spec(name: str) -> registry.ControllerSpec:
    try:
        return registry.get(name)
    except registry.ControllerError as err:
        raise UsageError(str(err)) from None


def _cmd_run(args: argparse.Namespace) -> int:
    import formation_env
    from formation_env.runner import run_episode

    spec = _spec(args.controller)
    policy = _existing_file(args.policy, "policy file")
    if policy is not None and spec.policy == "none":
        raise UsageError(f"controller {args.controller!r} takes no --policy")
    if policy is None and spec.policy == "required":
        raise UsageError(f"controller {args.controller!r} needs --policy {spec.policy_hint}")
    mode = args.mode
    notes = []
    if not spec.modes and mode is not None:
        notes.append(f"controller {args.controller!r} has no modes; --mode ignored")
        mode = None
    try:
        mode = spec.resolve_mode(mode, policy is not None)
    except registry.ControllerError as err:
        raise UsageError(str(err)) from None
    if policy is None and spec.policy_mode is not None and mode == spec.policy_mode:
        # a mode that runs a trained policy frozen, without one, would silently run the untrained initial policy
        untrained = f"{args.controller}-u0"
        hint = (f" (or --controller {untrained} for the untrained initial policy)"
                if untrained in registry.controllers() else "")
        raise UsageError(f"controller {args.controller!r} --mode {mode} runs a trained policy: pass --policy "
                         f"{spec.policy_hint}{hint}")
    files = ["metrics", "plots", "trajectory"]
    video = "none" if args.no_gif else args.video
    if video != "none":
        try:
            from formation_env.video import save_video  # noqa: F401  (needs imageio)
        except ImportError as err:
            raise UsageError(f"cannot write the {video.upper()} ({err}); pass --video none") from None
        if video == "mp4":
            import importlib.util
            if importlib.util.find_spec("imageio_ffmpeg") is None:
                raise UsageError("--video mp4 needs the imageio-ffmpeg package; pip install imageio-ffmpeg "
                                 "or pass --video gif")
        files.append(video)
    scn = _load_scenario(args.scenario, random_start=args.start == "random")  # fail fast, before --out exists
    _check_episode_size(scn, args.steps)
    _probe_start(scn, args.start == "random", args.seed)
    if policy is not None:
        # a bad policy file is one line now, not a failed run folder later
        env = formation_env.parallel_env(scn)
        registry.build(args.controller, env, {"mode": mode, "policy": policy})
        env.close()
    out = report.prepare_out_dir(args.out)
    for note in notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    ep = run_episode(scn, args.controller, {"mode": mode, "policy": policy}, seed=args.seed,
                     random_start=args.start == "random", steps=args.steps, out=out, files=files,
                     progress=f"{args.controller} on {scn.name}",
                     run_info={"scenario_arg": str(args.scenario), "start": args.start})
    print(report.summary(ep.metrics))
    print(f"  wrote {out}/{{{', '.join(ep.files)}}}")
    return 0


def _load_scenario(name: str, random_start: bool = False):
    """The scenario ``--scenario`` names, validated with the seeded random start too if the runs use it (a start
    area blocked by obstacles is refused now, not at the first reset)."""
    import formation_env
    from formation_env.runner import start_overrides

    scn = formation_env.load_scenario(name)
    if random_start and scn.initial.kind != "random":
        scn.replace(**start_overrides(True))
    return scn


def _probe_start(scn, random_start: bool, seed: int) -> None:
    """Reset the run's env once: a start that cannot be drawn (robots crowding their random start areas) is
    one line now, not a failed run folder later."""
    from formation_env.runner import make_env

    env = make_env(scn, random_start=random_start)
    try:
        env.reset(seed=seed)
    finally:
        env.close()


def _check_episode_size(scn, steps: int | None, workers: int = 1) -> None:
    """Refuse episodes whose trajectories (all ``workers`` at once) would exceed
    :data:`baselines.limits.MAX_RECORDED_ROBOT_STEPS`, naming the ``--steps`` that fits."""
    n = scn.num_steps if steps is None else min(steps, scn.num_steps)
    m, bound = scn.num_robots, limits.MAX_RECORDED_ROBOT_STEPS
    recorded = m * (n + 1) * workers
    if recorded > bound:
        fits = bound // (m * workers) - 1
        each = f" x {workers} workers" if workers > 1 else ""
        raise UsageError(f"{m:,} robots x {n + 1:,} steps{each} would record {recorded:,} robot-steps, at most "
                         f"{bound:,} (about 1.2 GB) allowed: pass --steps {fits} or fewer"
                         + (" or fewer --workers" if workers > 1 else ""))


def _trainer(name: str):
    trainer = _spec(name).trainer
    if trainer is None:
        raise UsageError(f"controller {name!r} has no trainer")
    return trainer


def _out_file(path: str) -> Path:
    """``--out FILE``, in a folder created and checked writable before training."""
    out = Path(path)
    report.prepare_out_dir(out.parent, "--out folder")
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    import formation_env

    if Path(args.out).suffix != ".npz":
        raise UsageError(f"--out must name a .npz file, got {args.out!r}")
    if (args.scenario is None) == (args.family is None):
        raise UsageError("give one of --scenario NAME and --family NAME")
    if args.family is not None and args.method == "descent":
        raise UsageError("--method descent trains on one scenario (--scenario), not on a family")
    if args.scenario is not None:
        formation_env.load_scenario(args.scenario)  # fail fast, before importing and building anything
    out = _out_file(args.out)
    command = "sldmpc " + " ".join(getattr(args, "_argv", None) or [])
    written = _trainer("sldmpc")(args.scenario, out, episodes=args.episodes, seed=args.seed, force=args.force,
                                 validation_episodes=args.validation_episodes, gain_search=args.gain_search,
                                 workers=args.workers, method=args.method, family=args.family,
                                 iterations=args.iterations, command=command.strip())
    what = args.scenario if args.family is None else f"family {args.family}"
    print(f"trained SL-DMPC ({args.method}) on {what} (seed {args.seed}, {args.validation_episodes} validation "
          f"episodes); wrote {written or out}")
    return 0


def _cmd_train_marl(args: argparse.Namespace) -> int:
    """``train-ppo --algo A``: baselines.marl_ppo, one run per seed into ``OUT/seed<s>`` (each resumable)."""
    import json
    import os

    import formation_env
    from baselines.compare import parse_seeds

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    formation_env.load_scenario(args.scenario)  # fail fast, before importing torch
    if args.lagrangian or args.vector:
        raise UsageError("--algo replaces --vector / --lagrangian (the previous SB3 rows); give one of them")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UsageError(f"--seeds: {err}") from None
    if Path(args.out).suffix:
        raise UsageError(f"--algo trains into a folder (one seed<s>/ per seed), got the file name {args.out!r}")
    out = Path(args.out)
    report.prepare_out_dir(out, "--out folder")
    from baselines.marl_ppo import TUNED_CONFIG, load_config, train

    overrides = {k: v for k, v in (("total_robot_steps", args.timesteps), ("num_envs", args.num_envs),
                                   ("n_steps", args.n_steps)) if v is not None}
    cfg_file = TUNED_CONFIG if args.config is None else Path(args.config)
    if args.config is not None and not cfg_file.is_file():
        raise UsageError(f"--config {args.config!r} does not exist")
    summary = {}
    for seed in seeds:
        try:
            cfg = load_config(args.algo, cfg_file, scenario=str(args.scenario), seed=seed, **overrides)
        except ValueError as err:
            raise UsageError(str(err)) from None
        try:
            rec = train(cfg, out / f"seed{seed}", resume=not args.no_resume, tensorboard=True, progress=True)
        except ValueError as err:       # e.g. a checkpoint of another configuration in the folder
            raise UsageError(str(err)) from None
        last = rec["curve"][-1] if rec["curve"] else {}
        summary[seed] = {"robot_steps": rec["robot_steps"], "wall_time_s": rec["wall_time_s"],
                         "final_eps_p": last.get("final_eps_p"), "ep_cost": last.get("ep_cost")}
        print(f"{args.algo} seed {seed}: {rec['robot_steps']} robot-steps in {rec['wall_time_s']:.0f} s; "
              f"wrote {out / f'seed{seed}'}/policy.pt (run it with --controller {args.algo})")
    (out / "summary.json").write_text(json.dumps({"algo": args.algo, "scenario": str(args.scenario),
                                                  "seeds": summary}, indent=1))
    return 0


def _cmd_tune_ppo(args: argparse.Namespace) -> int:
    """``tune-ppo``: the Optuna search of baselines.rl_search; the best configuration into --write-config."""
    import os

    import formation_env

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    formation_env.load_scenario(args.scenario)
    out = Path(args.out)
    report.prepare_out_dir(out, "--out folder")
    from baselines.marl_ppo import TUNED_CONFIG
    from baselines.rl_search import run_search

    target = TUNED_CONFIG if args.write_config is None else Path(args.write_config)
    res = run_search(args.algo, out, trials=args.trials, trial_steps=args.trial_steps, space=args.space,
                     seed=args.seed, scenario=str(args.scenario), write_config=None if args.dry else target)
    print(f"{args.algo}: best objective {res['best_value']:.4f} after {res['trials']} trials "
          f"({res['completed']} completed) of {args.trial_steps} robot-steps; best {res['best_params']}"
          + ("" if args.dry else f"; wrote it to {target}"))
    return 0


def _cmd_train_ppo(args: argparse.Namespace) -> int:
    import formation_env

    if args.algo is not None:
        return _cmd_train_marl(args)
    if args.timesteps is None:
        args.timesteps = 200_000
    if Path(args.out).suffix != ".zip":
        raise UsageError(f"--out must name a .zip file (a Stable-Baselines3 model), got {args.out!r}")
    formation_env.load_scenario(args.scenario)  # fail fast, before importing torch
    if args.tensorboard is not None:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise UsageError("--tensorboard needs the 'tensorboard' package, which is not installed") from None
        report.prepare_out_dir(args.tensorboard, "--tensorboard")
    out = _out_file(args.out)
    if args.lagrangian or args.vector:
        # PPO / PPO-Lagrangian on the native vector env (baselines.rl_ppo): controllers ppo-lag / ppo-vec
        name = "ppo-lag" if args.lagrangian else "ppo-vec"
        _trainer(name)(args.scenario, out, timesteps=args.timesteps, seed=args.seed)
        print(f"trained {'PPO-Lagrangian' if args.lagrangian else 'PPO'} on the native vector env of "
              f"{args.scenario} for {args.timesteps} robot-steps (seed {args.seed}); wrote {out} "
              f"(run it with --controller {name})")
        return 0
    _trainer("ppo")(args.scenario, out, timesteps=args.timesteps, seed=args.seed, shaping=args.shaping,
                    kappa=args.kappa, tensorboard=args.tensorboard)
    print(f"trained shaped-cost PPO ({args.shaping}, kappa {args.kappa:g}) on {args.scenario} for "
          f"{args.timesteps} robot-steps (seed {args.seed}); wrote {out}")
    return 0


def _controllers_and_seeds(args: argparse.Namespace) -> tuple[list[str], list[int]]:
    """``--controllers`` and ``--seeds`` of compare / sweep, parsed (a usage error names the flag).

    Fair timings are single-threaded, and the BLAS/OpenMP thread count is read when numpy is first imported:
    so this sets it first.
    """
    import os

    if "numpy" not in sys.modules:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[var] = "1"
    from baselines.compare import parse_controllers, parse_seeds

    try:
        names = parse_controllers(args.controllers)
    except ValueError as err:
        raise UsageError(f"--controllers: {err}") from None
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UsageError(f"--seeds: {err}") from None
    return names, seeds


def _compare_options(args: argparse.Namespace, names: list[str]):
    """The policy and model files of ``compare``, checked to exist: its options, the files to load before any
    run (controller -> file) and the notes to print once the command line is valid."""
    from baselines.compare import CompareOptions

    ppo_model = _existing_file(args.ppo_model, "--ppo-model file")
    policy = _existing_file(args.sldmpc_policy, "--sldmpc-policy file")
    if "sldmpc-deployed" in names and policy is None:
        raise UsageError("controller 'sldmpc-deployed' needs --sldmpc-policy FILE (a policy from `sldmpc train`)")
    notes = []
    if ppo_model is not None and "ppo" not in names:
        notes.append("'ppo' is not among --controllers; --ppo-model ignored")
    policies = {}
    for item in args.policy or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise UsageError(f"--policy must be NAME=FILE, got {report.clean_message(item)[:80]!r}")
        if _spec(name).policy == "none":
            raise UsageError(f"controller {name!r} takes no policy file (--policy {name}=...)")
        if name in policies:
            raise UsageError(f"--policy {name}=... is given more than once")
        policies[name] = str(_existing_file(path, f"--policy file of {name!r}"))
        if name not in names:
            notes.append(f"{name!r} is not among --controllers; --policy {name}=... ignored")
    if "ppo" in names and ppo_model is None:
        notes.append(f"no --ppo-model; training PPO here with a budget of {args.ppo_timesteps} robot-steps")
    _published_rl_policies(args, names, policies)
    options = CompareOptions(shaping=args.shaping, kappa=args.kappa,
                             ppo_model=None if ppo_model is None else str(ppo_model),
                             sldmpc_policy=None if policy is None else str(policy), policies=policies)
    return options, {"ppo": ppo_model, "sldmpc-deployed": policy, **policies}, notes


def _cmd_compare(args: argparse.Namespace) -> int:
    names, seeds = _controllers_and_seeds(args)
    import formation_env
    from baselines.compare import check_comparison, run_comparison

    options, files, notes = _compare_options(args, names)
    scn = _load_scenario(args.scenario, random_start=args.start != "fixed")
    _check_episode_size(scn, args.steps, args.workers)
    if args.start != "fixed":
        _probe_start(scn, True, seeds[0])
    try:
        names, _ = check_comparison(names, seeds, start=args.start, options=options)
    except ValueError as err:
        raise UsageError(str(err)) from None
    # every policy file is loaded once here, so a bad one is one line before any folder or progress bar
    env = formation_env.parallel_env(scn)
    for name, file in files.items():
        if file is not None and name in names:
            registry.build(name, env, {"policy": file})
    env.close()
    backend = _backend(args)
    out = report.prepare_out_dir(args.out)
    for note in notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    result = run_comparison(scn, names, seeds, out, start=args.start, steps=args.steps, workers=args.workers,
                            options=options, ppo_timesteps=args.ppo_timesteps, progress=True, backend=backend)
    for line in result.markdown.splitlines():
        if line.startswith(("* collisions", "* deployed", "* online")):
            print(line)
    print(f"wrote {out}/{{{', '.join(result.files)}}} and {len(result.metrics)} run directories")
    return 0


def _published_rl_policies(args: argparse.Namespace, names: list[str], policies: dict[str, str]) -> None:
    """The RL baselines' published policies (``policies/<name>_<scenario>.pt``): added to the default controllers
    when they exist, and the policy of a named RL baseline given no ``--policy``."""
    import formation_env
    from baselines.compare import DEFAULT_CONTROLLERS, RL_BASELINES, published_policy

    default = args.controllers == ",".join(DEFAULT_CONTROLLERS)
    if not default and not any(n in RL_BASELINES and n not in policies for n in names):
        return
    try:
        scn = formation_env.load_scenario(args.scenario)
    except Exception:   # noqa: BLE001 - reported with its own message when the command loads the scenario
        return

    if default:
        names.extend(n for n in RL_BASELINES if published_policy(n, scn.name) is not None and n not in names)
    for name in names:
        if name in RL_BASELINES and name not in policies:
            path = published_policy(name, scn.name)
            if path is None:
                raise UsageError(f"controller {name!r} needs --policy {name}=FILE (no published "
                                 f"policies/{name}_{scn.name}.pt)")
            policies[name] = str(path)


def _backend(args: argparse.Namespace):
    """The run backend of ``--backend`` / ``--address`` / ``--workers`` (None: the command's own default)."""
    from baselines.backends import make_backend
    if args.backend == "local" and args.address is None:
        return None if not getattr(args, "_sweep", False) else make_backend("local", workers=args.workers)
    try:
        return make_backend(args.backend, workers=args.workers, address=args.address)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _add_backend_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="where runs execute: a local process pool (default; --workers processes) or Ray")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="with --backend ray: join this cluster (e.g. ray://head:10001 or auto) instead of starting a "
                        "local Ray instance of --workers CPUs")


def _cmd_sweep(args: argparse.Namespace) -> int:
    names, seeds = _controllers_and_seeds(args)
    from baselines.sweep import check_sweep, run_sweep

    try:
        check_sweep(args.family, seeds, names)
    except ValueError as err:
        raise UsageError(str(err)) from None
    args._sweep = True
    backend = _backend(args)
    result = run_sweep(args.family, seeds, names, args.out, backend=backend, steps=args.steps, progress=True)
    for line in result.markdown.splitlines():       # the per-controller table
        if line.startswith("## "):
            break
        if line.startswith("|"):
            print(line)
    print(f"wrote {args.out}/{{{', '.join(result.files)}}}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``sldmpc`` (errors raise :class:`UsageError` instead of exiting)."""
    parser = _Parser(prog=PROG, description="Safe formation control with SL-DMPC and baselines.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser("run", help="run one episode and write metrics, plots, video and trajectory",
                         description="Run one episode of a controller on a scenario.")
    run.add_argument("--scenario", required=True, help="built-in name (paper_sim, paper_real) or a .toml file")
    specs = registry.controllers()
    controllers = "; ".join(f"{k}: {v.help}" for k, v in specs.items())
    run.add_argument("--controller", default="sldmpc", metavar="{" + ",".join(specs) + "}",
                     help=f"a registered controller (default sldmpc): {controllers}")
    modes = "; ".join(f"{k}: {', '.join(v.modes)} (default {v.modes[0]}"
                      + (f", {v.policy_mode} with --policy" if v.policy_mode else "") + ")"
                      for k, v in specs.items() if v.modes)
    run.add_argument("--mode", default=None, help=f"the controller's mode. {modes}")
    run.add_argument("--policy", default=None, metavar="FILE",
                     help="trained policy (sldmpc: .npz from `sldmpc train`; ppo: .zip from `sldmpc train-ppo`)")
    run.add_argument("--seed", type=_seed, default=0, help=f"episode seed, 0 to {limits.MAX_SEED} (default 0)")
    run.add_argument("--start", choices=("fixed", "random"), default="fixed",
                     help="the scenario's initial condition, or a seeded random start (spec §2.1)")
    run.add_argument("--steps", type=_steps, default=None, metavar="K",
                     help=f"stop after K steps, 1 to {limits.MAX_STEPS:,} (default: the whole episode)")
    run.add_argument("--video", choices=("gif", "mp4", "none"), default="gif",
                     help="rollout video: rollout.gif (default), rollout.mp4 (imageio-ffmpeg; much faster to "
                          "encode) or none (fastest: nothing rendered)")
    run.add_argument("--no-gif", action="store_true", help="same as --video none")
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.set_defaults(func=_cmd_run)

    train = sub.add_parser("train", help="train an offline SL-DMPC policy",
                           description="Train SL-DMPC offline (spec §4.9) and save the policy.")
    train.add_argument("--scenario", default=None, help="built-in name or a .toml file")
    from formation_env.families import FAMILIES
    train.add_argument("--family", default=None, choices=FAMILIES,
                       help="with --method dagger: train on the family's draws 0-999 instead of one scenario")
    train.add_argument("--method", choices=("dagger", "descent"), default="dagger",
                       help="dagger (default): distil the online learner into the network policy; descent: the "
                            "paper's linear policy by the per-step gradient")
    train.add_argument("--episodes", type=_count(1, limits.MAX_EPISODES), default=None,
                       help=f"training episodes, 1 to {limits.MAX_EPISODES:,} (default 48 for dagger, 20 for "
                            "descent)")
    train.add_argument("--iterations", type=_count(1, 100), default=8,
                       help="with --method dagger: DAgger iterations the episodes are split over (default 8)")
    train.add_argument("--seed", type=_seed, default=0, help=f"training seed, 0 to {limits.MAX_SEED} (default 0)")
    train.add_argument("--validation-episodes", type=_count(0, limits.MAX_VALIDATION_EPISODES), default=6,
                       metavar="N", help="an episode's weight change is kept only if the frozen policy does better "
                                         f"on N validation episodes, 0 to {limits.MAX_VALIDATION_EPISODES:,} "
                                         "(default 6; 0: keep every change)")
    train.add_argument("--gain-search", type=_count(0, limits.MAX_GAIN_SEARCH), default=5, metavar="K",
                       help="before the episodes, halve the barrier gain L̂ up to K times while the frozen policy "
                            f"does better on the validation episodes, 0 to {limits.MAX_GAIN_SEARCH} (default 5; 0: "
                            "keep u⁰'s L̂)")
    train.add_argument("--workers", type=_workers, default=1,
                       help=f"processes for the validation episodes, 1 to {limits.max_workers()} on this machine "
                            "(default 1; the result does not depend on it)")
    train.add_argument("--out", required=True, metavar="FILE",
                       help="policy file to write (.npz; its JSON header goes beside it as .json)")
    train.add_argument("--force", action="store_true",
                       help="overwrite a .json beside --out that is not this policy's own header")
    train.set_defaults(func=_cmd_train)

    tppo = sub.add_parser("train-ppo", help="train the shaped-cost PPO baseline",
                          description="Train the shared-parameter shaped-cost PPO baseline (spec §5.3) and save "
                                      "the Stable-Baselines3 model.")
    tppo.add_argument("--scenario", required=True, help="built-in name or a .toml file")
    tppo.add_argument("--timesteps", type=_count(1, limits.MAX_TIMESTEPS), default=None, metavar="T",
                      help=f"training budget in robot-steps, 1 to {limits.MAX_TIMESTEPS:,}, exactly what SB3's "
                           "learn(total_timesteps) counts "
                           "(one per robot per env step: every robot is a slot of the shared policy; "
                           "rounded up to whole rollouts by SB3) (default 200000; with --algo the tuned "
                           "configuration's, 20000000, rounded up to whole rollouts)")
    tppo.add_argument("--algo", choices=("ippo", "mappo", "ppo-lag", "mappo-lag"), default=None,
                      help="multi-robot PPO of baselines.marl_ppo on the native vector env: IPPO, MAPPO "
                           "(centralised critic) or their PPO-Lagrangian variants (cost critic, λ toward a cost "
                           "limit); --out is then a folder, one resumable run per seed")
    tppo.add_argument("--seeds", default="0-4", help="with --algo: the seeds to train, e.g. 0-4 (default)")
    tppo.add_argument("--config", default=None, metavar="FILE",
                      help="with --algo: the configuration JSON (default baselines/configs/marl_ppo_tuned.json, "
                           "the Optuna search's best)")
    tppo.add_argument("--num-envs", type=_count(1, 4096), default=None, metavar="K",
                      help="with --algo: scenario copies in the vector env (default the configuration's, 64)")
    tppo.add_argument("--n-steps", type=_count(1, 100_000), default=None, metavar="N",
                      help="with --algo: env steps per copy per rollout (default the configuration's, 64)")
    tppo.add_argument("--no-resume", action="store_true",
                      help="with --algo: start afresh even if a checkpoint exists in the seed's folder")
    kind = tppo.add_mutually_exclusive_group()
    kind.add_argument("--vector", action="store_true",
                      help="plain PPO on the native vector env (RL view, baselines.rl_ppo): a model for "
                           "--controller ppo-vec")
    kind.add_argument("--lagrangian", action="store_true",
                      help="PPO-Lagrangian on the native vector env (λ on info['cost'] adapted toward a cost "
                           "limit): a model for --controller ppo-lag")
    tppo.add_argument("--out", required=True, metavar="FILE",
                      help="model file to write (.zip); with --algo a folder")
    tppo.add_argument("--seed", type=_seed, default=0, help=f"training seed, 0 to {limits.MAX_SEED} (default 0)")
    tppo.add_argument("--shaping", choices=("ipf", "apf"), default="ipf", help="penalty (default ipf)")
    tppo.add_argument("--kappa", type=_kappa, default=100.0, metavar="K",
                      help=f"penalty weight, > 0 and at most {limits.MAX_KAPPA:g} (default 100)")
    tppo.add_argument("--tensorboard", default=None, metavar="DIR", help="write TensorBoard logs to DIR")
    tppo.set_defaults(func=_cmd_train_ppo)

    tune = sub.add_parser("tune-ppo", help="Optuna search of the multi-robot PPO baselines' hyper-parameters",
                          description="Search the hyper-parameters of `train-ppo --algo A` (baselines.rl_search: "
                                      "named space, TPE, median pruning, a resumable study in OUT/study.db) and "
                                      "write the best configuration to the tuned file train-ppo reads.")
    tune.add_argument("--algo", required=True, choices=("ippo", "mappo", "ppo-lag", "mappo-lag"))
    tune.add_argument("--scenario", default="paper_sim", help="built-in name or a .toml file (default paper_sim)")
    tune.add_argument("--trials", type=_count(1, 100_000), default=50, help="trials to run now (default 50)")
    tune.add_argument("--trial-steps", type=_count(1, limits.MAX_TIMESTEPS), default=2_000_000, metavar="T",
                      help="robot-steps per trial (default 2000000)")
    tune.add_argument("--space", default="ppo-v1", help="named search space (default ppo-v1)")
    tune.add_argument("--seed", type=_seed, default=0, help="sampler and training seed (default 0)")
    tune.add_argument("--out", required=True, metavar="DIR", help="folder of the study (study.db, best.json)")
    tune.add_argument("--write-config", default=None, metavar="FILE",
                      help="the tuned file to update (default baselines/configs/marl_ppo_tuned.json)")
    tune.add_argument("--dry", action="store_true", help="do not write the tuned file")
    tune.set_defaults(func=_cmd_tune_ppo)

    # the comparison's own default (imported here: baselines.compare pulls in the plotting stack)
    from baselines.compare import DEFAULT_CONTROLLERS

    cmp_ = sub.add_parser("compare", help="run several controllers on the same seeds and compare them",
                          description="Run every controller on the same seeds/initial conditions of one scenario "
                                      "and write results.csv, results.md, compare_trajectories.png, "
                                      "compare_bars.png and one directory per run (baselines.compare).")
    cmp_.add_argument("--scenario", required=True, help="built-in name or a .toml file")
    cmp_.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS), metavar="LIST",
                      help=f"comma-separated registered names: {', '.join(specs)} "
                           f"(default {','.join(DEFAULT_CONTROLLERS)})")
    cmp_.add_argument("--seeds", default="0-9", metavar="SPEC",
                      help=f"seeds, e.g. 0-9 or 0,3,5 (default 0-9): at most {limits.MAX_SEEDS:,} seeds, each 0 to "
                           f"{limits.MAX_SEED}, and at most {limits.MAX_RUNS:,} runs (controllers x starts)")
    cmp_.add_argument("--start", choices=("random", "fixed", "both"), default="random",
                      help="random: a seeded random start per seed (default); fixed: the scenario's own start "
                           "only (one run); both: the fixed start plus the seeded ones (spec §7)")
    cmp_.add_argument("--steps", type=_steps, default=None, metavar="K",
                      help=f"stop every run after K steps, 1 to {limits.MAX_STEPS:,} (default: the whole episode)")
    cmp_.add_argument("--workers", type=_workers, default=1, metavar="N",
                      help=f"parallel processes, 1 to {limits.max_workers()} on this machine (its CPUs, at least 4, "
                           f"at most {limits.MAX_WORKERS}) (default 1; timings are only fair with 1)")
    cmp_.add_argument("--ppo-model", default=None, metavar="FILE", help="trained PPO model (.zip) for 'ppo'")
    cmp_.add_argument("--ppo-timesteps", type=_count(1, limits.MAX_TIMESTEPS), default=50_000, metavar="T",
                      help=f"without --ppo-model: train PPO here for T robot-steps, 1 to {limits.MAX_TIMESTEPS:,} "
                           "(default 50000)")
    cmp_.add_argument("--policy", action="append", default=None, metavar="NAME=FILE",
                      help="policy file of another controller, e.g. ppo-lag=runs/rl_ppo/best_ppo-lag.zip "
                           "(repeatable)")
    cmp_.add_argument("--sldmpc-policy", default=None, metavar="FILE",
                      help="offline SL-DMPC policy (.npz from `sldmpc train`): adds 'sldmpc-deployed' (AC10)")
    cmp_.add_argument("--shaping", choices=("ipf", "apf"), default="ipf",
                      help="penalty of shaped-ac and of PPO trained here (default ipf)")
    cmp_.add_argument("--kappa", type=_kappa, default=100.0, metavar="K",
                      help=f"penalty weight of shaped-ac and of PPO trained here, > 0 and at most "
                           f"{limits.MAX_KAPPA:g} (default 100)")
    cmp_.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _add_backend_options(cmp_)

    swp = sub.add_parser("sweep", help="run controllers on the seeded scenarios of a scenario family",
                         description="Run controllers on the scenarios of a family (formation_env.families): "
                                     "results.csv, results.md (per controller and family feature), a plot.")
    swp.add_argument("--family", required=True, choices=FAMILIES, help="scenario family")
    swp.add_argument("--seeds", default="0-19", metavar="SPEC",
                     help=f"scenario seeds, e.g. 0-199 (default 0-19): at most {limits.MAX_SEEDS:,} seeds, each 0 to "
                          f"{limits.MAX_SEED}, and at most {limits.MAX_RUNS:,} runs (controllers x scenarios)")
    swp.add_argument("--controllers", default="sldmpc,dmpc,cbf,lqr", metavar="LIST",
                     help="comma-separated registered controllers (default sldmpc,dmpc,cbf,lqr)")
    swp.add_argument("--steps", type=_steps, default=None, metavar="K",
                     help=f"stop every run after K steps, 1 to {limits.MAX_STEPS:,}")
    swp.add_argument("--workers", type=_workers, default=1, metavar="N",
                     help=f"local processes, or the CPUs of a local Ray instance, 1 to {limits.max_workers()} on "
                          f"this machine (default 1)")
    swp.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _add_backend_options(swp)
    swp.set_defaults(func=_cmd_sweep)
    cmp_.set_defaults(func=_cmd_compare)

    rep = sub.add_parser("reproduce", help="run the paper's acceptance checks and the ablations",
                         description="Reproduce the paper: the learning targets (SL-DMPC vs its initial policy u⁰ "
                                     "and DMPC), spec §7 acceptance criteria AC1-AC9, AC12, AC14, offline deployment "
                                     "and the ablations; writes results.md, results.json and learning_curves.png "
                                     "(sldmpc_agents.experiments).")
    rep.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output directory")
    n_max = limits.MAX_REPRODUCE_SEEDS
    rep.add_argument("--seeds", type=_count(1, n_max), default=20,
                     help=f"random-start seeds 0..n-1, n from 1 to {n_max:,} (default 20)")
    rep.add_argument("--ablation-seeds", type=_count(1, n_max), default=2,
                     help=f"seeds per ablation, 1 to {n_max:,} (default 2)")
    rep.add_argument("--episodes", type=_count(1, limits.MAX_EPISODES), default=20,
                     help=f"offline training episodes, 1 to {limits.MAX_EPISODES:,} (default 20)")
    rep.add_argument("--deploy-seeds", type=_count(1, n_max), default=10,
                     help=f"deployment runs of each offline-trained policy, 1 to {n_max:,} (default 10)")
    rep.add_argument("--workers", type=_workers, default=2,
                     help=f"parallel processes, 1 to {limits.max_workers()} on this machine (default 2)")
    rep.add_argument("--skip-ablations", action="store_true", help="acceptance checks only")
    _add_backend_options(rep)
    rep.set_defaults(func=_cmd_reproduce)

    sts = sub.add_parser("status", help="show the status of run folders (a killed run shows as interrupted)",
                         description="Print the status.json of each DIR and of its run subfolders: running (with "
                                     "the process id and heartbeat), complete, failed or interrupted. A run whose "
                                     "process is gone or whose heartbeat stopped is reported as interrupted.")
    sts.add_argument("dirs", nargs="+", metavar="DIR", help="run folders (e.g. runs/compare)")
    sts.set_defaults(func=_cmd_status)
    return parser


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from sldmpc_agents.experiments import reproduce

    backend = _backend(args)                 # a bad --address before the folder exists
    out = report.prepare_out_dir(args.out)
    reproduce(out, seeds=args.seeds, ablation_seeds=args.ablation_seeds, episodes=args.episodes,
              deploy_seeds=args.deploy_seeds, workers=args.workers, skip_ablations=args.skip_ablations,
              backend=backend)
    return 0


def _commands() -> list[str]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def _cmd_status(args: argparse.Namespace) -> int:
    """One line per run folder under each DIR (itself and its subfolders with a status.json, depth 3)."""
    found = 0
    for root in args.dirs:
        base = Path(root)
        try:
            is_dir = bool(root) and base.is_dir()
        except (OSError, ValueError):
            is_dir = False
        if not is_dir:
            raise UsageError(f"{report.clean_message(root)[:80]!r} is not a directory")
        folders = [base] + sorted(p.parent for depth in ("*/", "*/*/", "*/*/*/")
                                  for p in base.glob(depth + report.RunStatus.FILE))
        for folder in dict.fromkeys(folders):
            st = report.read_status(folder)
            if st is None:
                continue
            found += 1
            detail = {"running": lambda: f"pid {st.get('pid')}, heartbeat {st.get('heartbeat')}",
                      "interrupted": lambda: st.get("stale") or f"stopped {st.get('finished', '?')}",
                      "failed": lambda: report.clean_message(st.get("error", ""))[:200],
                      "complete": lambda: f"finished {st.get('finished', '?')}",
                      "unreadable": lambda: st.get("error", "")}.get(st.get("status"), lambda: "")()
            print(f"{folder}: {report.clean_message(st.get('status'))}" + (f" ({detail})" if detail else ""))
    if not found:
        print(f"no status.json under {', '.join(args.dirs)}")
    return 0


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("safe-formation")
    except PackageNotFoundError:      # run from a source tree that was never installed
        return "unknown (not installed)"


def _one_line(err: BaseException) -> str:
    """The message of ``err`` as one printable line (terminal escapes, e.g. torch's ``\\x1b[1m``, removed)."""
    return report.clean_message(err) or type(err).__name__


_EXTRA_MODULES = {"torch", "stable_baselines3", "casadi", "osqp", "tensorboard"}


def _close_bars() -> None:
    """End the progress bars a stopped command left open, so its last message starts a line of its own."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        bar.close()


def _on_sigint(signum, frame) -> None:
    """Ctrl-C: recorded (see :func:`formation_env.report.note_interrupt`), then raised as usual."""
    report.note_interrupt()
    raise KeyboardInterrupt


def _catch_sigint():
    """Install :func:`_on_sigint` where Python's own handler is (main thread only); returns what to restore."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler:        # ignored or taken by an embedding program: leave it
        return None
    signal.signal(signal.SIGINT, _on_sigint)
    return previous


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sldmpc`` console script.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        0 on success, 2 for a user's mistake (one line on stderr), 1 for an I/O failure, 130 on Ctrl-C.
    """
    import signal

    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        # a bare `sldmpc`: the argparse convention (usage and the missing argument on stderr, status 2)
        print(build_parser().format_usage(), end="", file=sys.stderr)
        print(f"{PROG}: error: a command is required ({', '.join(_commands())}); see `{PROG} --help`",
              file=sys.stderr)
        return 2
    report.note_interrupt(False)
    previous = _catch_sigint()
    try:
        return _dispatch(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        report.note_interrupt(False)     # an in-process caller (a test, a notebook) goes on without the record


def _dispatch(argv: list[str]) -> int:
    from formation_env import ScenarioError

    try:
        args = build_parser().parse_args(argv)
        args._argv = list(argv)
        return args.func(args)
    except KeyboardInterrupt:
        return _interrupted()
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except Exception as err:
        if report.interrupt_requested():                  # a library turned the Ctrl-C into another error
            return _interrupted()
        if isinstance(err, (UsageError, ScenarioError, registry.ControllerError, report.OutputError)):
            print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
            return 2
        if isinstance(err, ModuleNotFoundError):
            # the baselines need the optional extra (torch, SB3, CasADi, OSQP); anything else is a bug
            if (err.name or "").split(".")[0] not in _EXTRA_MODULES:
                raise
            print(f"{PROG}: error: this needs the '{err.name}' package of the baselines extra: "
                  f"pip install torch==2.13.0 && pip install -e '.[baselines]' (or `make setup`)", file=sys.stderr)
            return 2
        if isinstance(err, OSError):
            _close_bars()
            print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
            return 1
        raise


def _interrupted() -> int:
    _close_bars()
    print(f"{PROG}: interrupted", file=sys.stderr)
    return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
