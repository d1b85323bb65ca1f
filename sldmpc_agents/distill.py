"""The distilled explicit policy: the online learner's behaviour in one small network, trained by DAgger.

The frozen policy the paper deploys is linear in fixed features, and the per-step gradient that trains it
(:func:`sldmpc_agents.controller.train_offline`) is that of a 1 s horizon: it barely improves on u⁰. The
online descent learner, in contrast, matches DMPC. This module distils the second into the first's form:

    u_i = sat( u⁰_i + g(f_i) π_θ(f_i) ),    u⁰_i = sat( W⁰_aᵀ σ_a + L̂ ∇B_i )

u⁰ the initial policy of the scenario the policy runs on (its LQR term and the barrier term of eq. 19, with
the validated L̂ scale; correcting its saturated input keeps every regression target within twice the input
limits), π_θ one tanh layer shared by all robots of a type, on the body-frame
inputs f_i of :mod:`sldmpc_agents.kernels.policy_net` (own and neighbour errors, relative obstacle and
robot features, barrier gradient, constraint margin), g the gate that closes where no obstacle or robot is in
feature range and fades as the constraint margin shrinks. Nothing in θ depends on the team, so a policy trained on
a family deploys on any scenario of the same robot type and team-size range (:func:`check_applies`).

Training is the paper's actor regression (eqs. 20-21) with the online learner's applied input — line-searched,
guard-checked — as the desired control, by dataset aggregation (DAgger): roll out the current frozen policy on
randomised episodes while the online learner runs on the same observations (its input labels the state, the
env steps once, with the frozen policy's input), aggregate, refit π_θ, and keep half of the refit (or a quarter)
only if the frozen policy scores better on the validation episodes (lexicographic: violations, misses, mean
J_cl; the full refit did worse in closed loop, docs/sldmpc.md "Where the frozen policy lost"). The first
iteration rolls out the online learner itself (its own state distribution); iteration i applies the online
learner's input at a step with probability 2^−i (DAgger's mixture), the frozen policy's otherwise.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import formation_env
from formation_env.evaluation import observation_array, rollout
from formation_env.metrics import closed_loop_cost
from formation_env.randomization import random_lane_obstacles
from formation_env.report import atomic_paths

from .config import SLDMPCConfig
from .kernels.policy_net import GATE_KINDS, GATE_MARGIN, INPUT_NAMES, MARGIN_GATE, NUM_INPUTS, V1_INPUTS, gate, \
    net_forward
from .policy_file import DISTILLED_FORMAT, NET_ARRAYS

__all__ = ["DAGGER_EPISODES", "DAGGER_ITERATIONS", "DISTILLED_FORMAT", "PolicyNet", "check_applies", "fit_policy_net",
           "gate_of", "guard_robot_margin", "imitation_loss", "robot_type", "save_distilled", "train_distilled"]

STD_FLOOR = 0.25
"""Smallest input scale of the standardisation: an input constant in training (a pinning flag on one team)
must not be magnified where it varies."""
DEFAULT_HIDDEN = 64
DAGGER_ITERATIONS = 8
"""DAgger iterations of ``sldmpc train`` and ``sldmpc reproduce``."""
DAGGER_EPISODES = 6
"""Labelled episodes per DAgger iteration of ``sldmpc train`` and ``sldmpc reproduce`` (3 per iteration gave a
policy 2.5% costlier on held-out layouts: docs/sldmpc.md, "Where the frozen policy lost")."""


@dataclass
class PolicyNet:
    """π_θ (see the module docstring): input standardisation ``mean``, ``std`` (D,), hidden layer ``w1`` (D, H),
    ``b1`` (H,), output layer ``w2`` (H, 2), ``b2`` (2,); the network reads the first D inputs. ``gate_mode`` and
    ``gate_bounds`` (s_lo, s_hi): how its gate fades near constraints (:func:`sldmpc_agents.kernels.policy_net.gate`;
    :data:`sldmpc_agents.kernels.policy_net.GATE_GRADIENT` for a policy of format v1)."""

    mean: np.ndarray
    std: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    gate_mode: int = GATE_MARGIN
    gate_bounds: tuple[float, float] = MARGIN_GATE

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The parameters as the deploy kernel takes them (float64, contiguous)."""
        return tuple(np.ascontiguousarray(a, dtype=float) for a in (self.mean, self.std, self.w1, self.b1,
                                                                   self.w2, self.b2))

    def kernel_args(self) -> tuple:
        """The arguments of :func:`sldmpc_agents.kernels.policy_net.net_forward` after the inputs."""
        return self.arrays() + (int(self.gate_mode), float(self.gate_bounds[0]), float(self.gate_bounds[1]))

    def gate_values(self, inputs: np.ndarray) -> np.ndarray:
        """The gate g (N,) at ``inputs`` (N, :data:`sldmpc_agents.kernels.policy_net.NUM_INPUTS`)."""
        g = np.empty(len(inputs))
        gate(np.ascontiguousarray(inputs, dtype=float), int(self.gate_mode), float(self.gate_bounds[0]),
             float(self.gate_bounds[1]), g)
        return g

    def scaled(self, alpha: float) -> "PolicyNet":
        """The same network with its output scaled by ``alpha`` (a partial step toward a refit)."""
        return replace(self, w2=alpha * self.w2, b2=alpha * self.b2)

    @staticmethod
    def zero(hidden: int = DEFAULT_HIDDEN) -> "PolicyNet":
        """A network whose output is 0 (the policy is u⁰)."""
        return PolicyNet(np.zeros(NUM_INPUTS), np.ones(NUM_INPUTS), np.zeros((NUM_INPUTS, hidden)),
                         np.zeros(hidden), np.zeros((hidden, 2)), np.zeros(2))


def residual_targets(base: np.ndarray, applied: np.ndarray, umax: np.ndarray) -> np.ndarray:
    """What π_θ should add to u⁰'s input ``base`` (N, 2) so that the saturated input is ``applied`` (N, 2): the
    difference (in [−2 u_max, 2 u_max])."""
    return applied - base


def imitation_loss(net: PolicyNet | None, inputs: np.ndarray, targets: np.ndarray) -> float:
    """Mean squared difference between the gated π_θ (the compiled kernel; None: 0, i.e. u⁰) at ``inputs``
    (N, D) and the residual ``targets`` (N, 2)."""
    out = np.zeros((len(inputs), 2))
    if net is not None:
        net_forward(np.ascontiguousarray(inputs, dtype=float), *net.kernel_args(), out)
    return float(np.mean((out - targets) ** 2))


def fit_policy_net(inputs: np.ndarray, targets: np.ndarray, *, hidden: int = DEFAULT_HIDDEN, seed: int = 0,
                   ridge: float = 1e-2, epochs: int = 300, lr: float = 3e-3, weight_decay: float = 1e-4,
                   scale: np.ndarray | None = None,
                   gate_bounds: tuple[float, float] = MARGIN_GATE) -> tuple[PolicyNet, dict]:
    """Fit π_θ (π_θ ≈ ``targets`` (N, 2) at ``inputs`` (N, D) where the gate g is open; deployed, g π_θ is
    applied): random tanh features with the output layer in closed form (ridge ``ridge``), then ``epochs``
    full-batch Adam steps on both layers (torch, seeded; 0: none). Samples with a closed gate carry no
    information and are left out.
    ``scale`` (2,): the targets' units (the input limits: acceleration and yaw rate weigh alike); the
    recorded ``mse`` is in these units. ``gate_bounds``: (s_lo, s_hi) of the network's margin gate.

    Returns:
        The network and its fit record (``mse`` of the ridge start and of the result, ``samples``).
    """
    if inputs.ndim != 2 or inputs.shape[1] != NUM_INPUTS or targets.shape != (len(inputs), 2):
        raise ValueError(f"inputs must be (N, {NUM_INPUTS}) and targets (N, 2), got {inputs.shape} and "
                         f"{targets.shape}")
    rng = np.random.default_rng(seed)
    g = replace(PolicyNet.zero(hidden), gate_bounds=tuple(gate_bounds)).gate_values(inputs)
    open_ = g > 0
    unit = np.ones(2) if scale is None else np.asarray(scale, dtype=float)
    # π_θ itself is fitted to the targets, not g π_θ: where the gate fades, the applied correction is the fraction g
    # of the target (conservative), rather than a network inflated by 1/g that overshoots where g grows
    inputs, targets = inputs[open_], targets[open_] / unit
    if len(inputs) == 0:
        return replace(PolicyNet.zero(hidden), gate_bounds=tuple(gate_bounds)), {"samples": 0, "mse_ridge": 0.0,
                                                                                   "mse": 0.0}
    mean = inputs.mean(axis=0)
    std = np.maximum(inputs.std(axis=0), STD_FLOOR)
    f = (inputs - mean) / std
    w1 = rng.normal(0.0, 1.0 / np.sqrt(NUM_INPUTS), (NUM_INPUTS, hidden))
    b1 = rng.uniform(-1.0, 1.0, hidden)
    h = np.tanh(f @ w1 + b1)
    ha = np.concatenate((h, np.ones((len(h), 1))), axis=1)
    reg = ridge * len(h) * np.eye(hidden + 1)
    reg[-1, -1] = 0.0
    sol = np.linalg.solve(ha.T @ ha + reg, ha.T @ targets)
    w2, b2 = sol[:-1], sol[-1]
    mse0 = float(np.mean((ha @ sol - targets) ** 2))
    mse = mse0
    if epochs > 0:
        import torch
        torch.manual_seed(seed)
        with torch.random.fork_rng():
            params = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in (w1, b1, w2, b2)]
            x = torch.tensor(f, dtype=torch.float64)
            y = torch.tensor(targets, dtype=torch.float64)
            opt = torch.optim.Adam(params, lr=lr)
            for _ in range(epochs):
                opt.zero_grad()
                out = torch.tanh(x @ params[0] + params[1]) @ params[2] + params[3]
                loss = ((out - y) ** 2).mean() + weight_decay * (params[0] ** 2).mean()
                loss.backward()
                opt.step()
            with torch.no_grad():
                out = torch.tanh(x @ params[0] + params[1]) @ params[2] + params[3]
                mse = float(((out - y) ** 2).mean())
            w1, b1, w2, b2 = (p.detach().numpy().copy() for p in params)
    net = PolicyNet(mean, std, w1, b1, w2 * unit, b2 * unit, GATE_MARGIN, tuple(gate_bounds))
    return net, {"samples": int(len(inputs)), "mse_ridge": mse0, "mse": mse}


def gate_of(meta: dict) -> dict:
    """The ``gate_mode`` and ``gate_bounds`` of :class:`PolicyNet` that a distilled policy's ``meta`` records
    (format v1 has no ``gate``: the gradient gate)."""
    gate_meta = meta.get("gate") or {"kind": "gradient", "bounds": [0.0, 1.0]}
    return {"gate_mode": GATE_KINDS.index(gate_meta["kind"]),
            "gate_bounds": (float(gate_meta["bounds"][0]), float(gate_meta["bounds"][1]))}


# ---------------------------------------------------------------------- where a policy applies
def robot_type(model) -> dict:
    """What a distilled policy assumes of the robots: the unicycle's input limits, speed limits, Δt and the
    constraint radii (a policy trained for other robots would saturate or brake at the wrong places)."""
    cons = model.constraints
    lo, hi = model.speed_limits
    return {"dynamics": "unicycle", "u_max": [round(float(v), 6) for v in model.u_max],
            "speed_limits": [None if lo is None else round(float(lo), 6), None if hi is None else round(float(hi), 6)],
            "dt": round(float(model.dt), 6), "robot_constraint_radius": round(float(cons.robot_constraint_radius), 6)}


def check_applies(meta: dict, model) -> None:
    """Raise a one-line ``ValueError`` when the distilled policy of ``meta`` does not apply to ``model``: another
    robot type, a team size outside the trained range, inputs it does not know, a reference mode it was not
    trained with."""
    want, got = meta["robot_type"], robot_type(model)
    for key in want:
        if want[key] != got.get(key):
            raise ValueError(f"it was trained for robots with {key} {want[key]}, this scenario's have {got.get(key)} "
                             f"(another robot type: retrain with `sldmpc train` on this scenario)")
    lo, hi = meta["team_size"]
    if not lo <= model.num_robots <= hi:
        raise ValueError(f"it was trained on teams of {lo}-{hi} robots, this scenario has {model.num_robots} (train on "
                         "a family that covers it, e.g. `sldmpc train --family mixed`)")
    # a network of format v1, or one re-saved from it, reads the first V1_INPUTS inputs
    names = INPUT_NAMES[:V1_INPUTS] if len(meta["inputs"]) == V1_INPUTS else INPUT_NAMES
    if list(meta["inputs"]) != list(names):
        missing = [n for n in names if n not in meta["inputs"]] or [n for n in meta["inputs"] if n not in names]
        raise ValueError(f"its network inputs {missing} are not this version's (retrain with `sldmpc train`)")
    if model.reference_mode not in meta["reference_modes"]:
        raise ValueError(f"it was trained with reference mode {meta['reference_modes']}, this scenario uses "
                         f"{model.reference_mode!r}")


def frozen_config(config: SLDMPCConfig | None = None) -> SLDMPCConfig:
    """The base policy's settings: those of ``config`` without the initial-weight noise (u⁰ is then the same
    function on every team), resolved for offline deployment."""
    return replace(config or SLDMPCConfig(), init_noise=0.0).resolved("offline")


def frozen_controller(model, config: SLDMPCConfig, gain_scale: float, net: PolicyNet | None):
    """The distilled policy on ``model``: u⁰ of ``model`` (L̂ scaled by ``gain_scale``) plus ``net``."""
    from .controller import SLDMPC
    ctrl = SLDMPC(model, config, "offline", seed=0)
    ctrl.learner.w.gain *= gain_scale
    ctrl.learner.policy_net = net
    ctrl.distilled = {"gain_scale": float(gain_scale)}
    return ctrl


# ---------------------------------------------------------------------- training episodes
@dataclass(frozen=True)
class Episode:
    """One randomised episode: its scenario (with every override applied) and the reset seed."""

    scenario: object
    seed: int


def scenario_sampler(scenario: str | None, family: str | None, radius: tuple[float, float],
                     off_lane: float = 0.3):
    """``draw(rng) -> Episode``: random episodes of ``scenario`` (random start, 1-2 obstacles on or beside the
    lanes, radius uniform in ``radius``, the scenario's own imperfections and plant) or of ``family`` (its
    seeded draws 0-999: ``sldmpc sweep`` evaluates on seeds from 1000)."""
    if family is not None:
        from formation_env.families import generate

        def draw_family(rng):
            return Episode(generate(family, int(rng.integers(1000))).scenario, int(rng.integers(2**31)))
        return draw_family
    base = formation_env.load_scenario(scenario)
    probe = formation_env.parallel_env(base).model

    def draw(rng):
        obst = random_lane_obstacles(probe, rng, radius=float(rng.uniform(*radius)))
        moved = []
        for x, y, r in obst:        # some beside the lanes: what to ignore is learned too
            if rng.random() < off_lane:
                th = probe.reference(0)[2]
                side = float(rng.choice((-1.0, 1.0)) * rng.uniform(0.6, 1.2))
                x, y = x - np.sin(th) * side, y + np.cos(th) * side
            moved.append((float(x), float(y), float(r)))
        env = formation_env.parallel_env(base, initial={"kind": "random"}, obstacles=moved)
        return Episode(env.scenario, int(rng.integers(2**31)))
    return draw


class _Labeller:
    """A controller for :func:`formation_env.evaluation.rollout` that runs the frozen policy and the online
    learner on the same observations, keeps (inputs, ũ⁰, online input) of every robot and step, and applies
    the frozen policy's input, or at each step with probability ``beta`` the online learner's (DAgger's
    mixture: early iterations do not drift far from where the labels are good)."""

    name = "dagger"

    def __init__(self, frozen, expert, beta: float, rng: np.random.Generator, fresh: bool = False) -> None:
        self.frozen, self.expert, self.beta, self.rng, self.fresh = frozen, expert, beta, rng, fresh
        frozen.learner.record_inputs = True
        self.inputs, self.base, self.labels = [], [], []

    def reset(self, seed=None) -> None:
        self.frozen.reset(seed)
        self.expert.reset(seed)

    def act_arrays(self, obs: np.ndarray) -> np.ndarray:
        obs = observation_array(obs, self.frozen.model)
        uf = self.frozen.act_arrays(obs)
        if self.fresh:      # the label a function of the state alone: every step's learning starts from u⁰
            ln = self.expert.learner
            ln.w = ln.initial.copy()
            ln.trust[:] = ln.cfg.trust_radius
            ln._converged, ln._quiet, ln._last_total = False, 0, np.inf
        ue = self.expert.act_arrays(obs)
        self.inputs.append(self.frozen.learner.last_inputs.copy())
        self.base.append(self.frozen.learner.last_base.copy())
        self.labels.append(np.array(ue, dtype=float))
        return ue if self.rng.random() < self.beta else uf

    def act(self, observations):
        return dict(zip(self.frozen.agents, self.act_arrays(observations)))


def _label_episode(job) -> tuple[np.ndarray, np.ndarray, float]:
    """One DAgger episode: (inputs (K·M, D), residual targets (K·M, 2), J_cl of the driven episode)."""
    ep, config, gain_scale, net, beta, fresh = job
    from .controller import SLDMPC
    env = formation_env.parallel_env(ep.scenario)
    frozen = frozen_controller(env.model, config, gain_scale, net)
    expert = SLDMPC(env.model, SLDMPCConfig(), "online", seed=ep.seed)
    lab = _Labeller(frozen, expert, beta, np.random.default_rng([ep.seed, 7]), fresh)
    traj = rollout(env, lab, seed=ep.seed)
    x = np.concatenate(lab.inputs)
    t = residual_targets(np.concatenate(lab.base), np.concatenate(lab.labels), np.asarray(env.model.u_max, float))
    # a guard brake or conflict plan of the online learner is a label too: the frozen policy has no guard
    return x, t, float(closed_loop_cost(traj))


def _validate_one(job) -> tuple[float, int, int]:
    from .controller import _validation_episode
    ep, config, gain_scale, net, margin, guard_margin = job
    env = formation_env.parallel_env(ep.scenario)
    ctrl = frozen_controller(env.model, config, gain_scale, net)
    robots = guard_robot_margin(env.model, config) if guard_margin else None
    return _validation_episode((ep.scenario, {}, None, ep.seed, config, None, margin), ctrl, robots)


def guard_robot_margin(model, config: SLDMPCConfig) -> float:
    """[m] How far beyond the robots' constraint radius r_c the online learner's guard keeps two robots (its
    buffer on the normalised margin, ``SLDMPCConfig.guard_robot_buffer``: 0.08 m with the default radii)."""
    cons = model.constraints
    r, rho = float(cons.robot_constraint_radius), float(cons.robot_activation_radius)
    return float(np.sqrt(r * r + config.guard_robot_buffer * (rho * rho - r * r)) - r)


def train_distilled(scenario: str | None = "paper_sim", *, family: str | None = None, iterations: int = 4,
                    episodes: int = 3, seed: int = 0, validation_episodes: int = 6, gain_search: int = 5,
                    hidden: int = DEFAULT_HIDDEN, epochs: int = 500, radius: tuple[float, float] = (0.1, 0.6),
                    validation_margin: float | None = None, workers: int = 1, progress: bool = True,
                    labels: str = "online", robot_margin: str = "guard", gate_bounds: tuple[float, float] = MARGIN_GATE,
                    alphas: tuple[float, ...] = (0.5, 0.25)):
    """Distil the online learner into a frozen policy by DAgger (see the module docstring).

    Args:
        scenario, family: train on random episodes of this scenario, or on the draws of this family
            (:mod:`formation_env.families`; then ``scenario`` is ignored).
        iterations: DAgger iterations (the first rolls out the online learner, the others the frozen policy).
        episodes: labelled episodes per iteration.
        seed: everything random (episodes, validation set, network initialisation) follows it.
        validation_episodes: frozen episodes a refit must do better on (0: every refit is kept).
        gain_search: halvings of the L̂ scale tried on u⁰ before distilling (as :func:`train_offline`).
        hidden, epochs: the network's hidden units and the Adam epochs of each refit.
        radius: [m] obstacle radii of the scenario's episodes.
        workers: processes for the episodes of an iteration and the validation episodes.
        labels: ``"online"``: the online learner's input as it runs (its weights carry over from step to step);
            ``"fresh"``: its input when every step's learning starts from u⁰ (a function of the state alone).
        robot_margin: how close two robots of a validation episode may come before it counts as violating:
            ``"guard"``, the margin the online learner's guard keeps (:func:`guard_robot_margin`), or ``"margin"``,
            ``validation_margin`` as for obstacles.
        gate_bounds: (s_lo, s_hi) of the network's margin gate
            (:data:`sldmpc_agents.kernels.policy_net.MARGIN_GATE`).
        alphas: the fractions of a refit tried on validation, in order (the first that does better is kept).

    Returns:
        The trained controller (offline mode) on the scenario (on family draw 0 for a family), with
        ``training_record`` (command-independent record: data size, validation history, timings).
    """
    from .controller import VALIDATION_MARGIN
    if robot_margin not in ("guard", "margin"):
        raise ValueError(f"robot_margin must be 'guard' or 'margin', got {robot_margin!r}")
    if labels not in ("online", "fresh"):
        raise ValueError(f"labels must be 'online' or 'fresh', got {labels!r}")
    if iterations < 1 or episodes < 1:
        raise ValueError(f"iterations and episodes must be >= 1, got {iterations} and {episodes}")
    margin = VALIDATION_MARGIN if validation_margin is None else validation_margin
    config = frozen_config()
    draw = scenario_sampler(scenario, family, radius)
    rng = np.random.default_rng([seed, 2])
    vrng = np.random.default_rng([seed, 3])
    cases = [draw(vrng) for _ in range(validation_episodes)]
    pool = None
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(workers)
    pmap = map if pool is None else pool.map

    def validate(gain_scale: float, net: PolicyNet | None) -> dict:
        scores = list(pmap(_validate_one, [(c, config, gain_scale, net, margin, robot_margin == "guard")
                                           for c in cases]))
        cost = float(np.mean([c for c, _, _ in scores])) if scores else 0.0
        return {"violations": int(sum(v for _, v, _ in scores)), "misses": int(sum(x for _, _, x in scores)),
                "cost": cost if np.isfinite(cost) else float("inf")}

    def key(score):
        return score["violations"], score["misses"], score["cost"]

    # the robots' input limits (one robot type in every draw): the units of the regression
    umax = np.asarray(formation_env.parallel_env(draw(np.random.default_rng(0)).scenario).model.u_max, dtype=float)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=iterations, desc="distil sldmpc (DAgger)", unit="iteration")
    history = []
    gain_scale, net = 1.0, None
    best = validate(gain_scale, net)
    history.append({"iteration": 0, "accepted": True, "alpha": None, "gain_scale": 1.0, **best})
    for _ in range(gain_search if cases else 0):
        if bar is not None:
            bar.set_postfix_str(f"L̂ scale ×{gain_scale:g} val={best['cost']:.1f}")
        score = validate(gain_scale / 2, None)
        better = key(score) < key(best)
        history.append({"iteration": 0, "accepted": better, "alpha": None, "gain_scale": gain_scale / 2,
                        "tried": score, **(score if better else best)})
        if not better:
            break
        gain_scale, best = gain_scale / 2, score
    data_x, data_t, fits, train_cost = [], [], [], []
    latest = None          # DAgger rolls out the latest fit (the kept one is what validation accepted)
    seen = []
    for it in range(iterations):
        eps = [draw(rng) for _ in range(episodes)]
        seen += eps
        jobs = [(e, config, gain_scale, latest, 0.5 ** it, labels == "fresh") for e in eps]
        for x, t, cost in pmap(_label_episode, jobs):
            data_x.append(x)
            data_t.append(t)
            train_cost.append(cost)
        cand, fit = fit_policy_net(np.concatenate(data_x), np.concatenate(data_t), hidden=hidden,
                                   seed=int(rng.integers(2**31)), epochs=epochs, scale=umax, gate_bounds=gate_bounds)
        fits.append(fit)
        latest = cand
        record = {"iteration": it + 1, "accepted": False, "alpha": None, "gain_scale": gain_scale,
                  "samples": fit["samples"], "mse": fit["mse"]}
        for alpha in (alphas if cases else (1.0,)):
            trial = cand if alpha == 1.0 else cand.scaled(alpha)
            score = validate(gain_scale, trial) if cases else best
            record.setdefault("tried", []).append({"alpha": alpha, **score})
            if not cases or key(score) < key(best):
                net, best = trial, score
                record.update(accepted=True, alpha=alpha)
                break
        history.append({**record, **best})
        if bar is not None:
            bar.set_postfix(samples=fit["samples"], mse=f"{fit['mse']:.4f}", val=f"{best['cost']:.1f}",
                            kept=record["accepted"])
            bar.update(1)
    if bar is not None:
        bar.close()
    if pool is not None:
        pool.shutdown()
    if family is not None:
        from formation_env.families import generate
        home = generate(family, 0).scenario
    else:
        home = formation_env.load_scenario(scenario)
    ctrl = frozen_controller(formation_env.parallel_env(home).model, config, gain_scale, net)
    sizes = [c.scenario.num_robots for c in cases + seen]
    team = (2, 16) if family == "mixed" else (min(sizes), max(sizes))
    modes = sorted({formation_env.parallel_env(e.scenario).model.reference_mode for e in cases + seen})
    ctrl.distilled = {
        "gain_scale": float(gain_scale), "team_size": list(team), "reference_modes": modes, "training": {
            "scenario": None if family else str(getattr(scenario, "name", scenario)), "family": family, "seed": int(seed),
            "iterations": iterations, "episodes_per_iteration": episodes, "hidden": hidden, "epochs": epochs,
            "alphas": list(alphas), "robot_margin": robot_margin,
            "validation_episodes": validation_episodes, "samples": int(sum(len(x) for x in data_x)),
            "training_cost": train_cost, "fits": fits, "validation_history": history,
            "seconds": round(time.perf_counter() - t0, 1)}}
    ctrl.validation_history = history
    ctrl.training_history = train_cost
    return ctrl


# ---------------------------------------------------------------------- policy files
def save_distilled(ctrl, path: str | Path, command: str | None = None) -> Path:
    """Write a distilled controller's policy (``.npz``: the network arrays and ``meta``) and its ``.json``
    header (the same ``meta``: format, config, robot type, team-size range, inputs, L̂ scale, training record)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    net = ctrl.learner.policy_net or PolicyNet.zero()
    d = ctrl.distilled
    meta = {"format": DISTILLED_FORMAT, "config": ctrl.config.to_dict(), "robot_type": robot_type(ctrl.model),
            "team_size": d.get("team_size", [ctrl.model.num_robots] * 2), "inputs": list(INPUT_NAMES[:len(net.mean)]),
            "reference_modes": d.get("reference_modes", [ctrl.model.reference_mode]), "gain_scale": d["gain_scale"],
            "hidden": int(net.w1.shape[1]),
            "gate": {"kind": GATE_KINDS[net.gate_mode],
                     "bounds": [float(b) for b in net.gate_bounds]},
            "command": command, **({"training": d["training"]} if "training" in d else {})}
    arrays = dict(zip(NET_ARRAYS, net.arrays()))
    with atomic_paths(path, path.with_suffix(".json")) as (tmp, tmp_json):
        np.savez(tmp, **arrays, meta=np.array(json.dumps(meta)))
        tmp_json.write_text(json.dumps(meta, indent=2))
    return path
