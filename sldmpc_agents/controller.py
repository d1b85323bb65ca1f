"""SL-DMPC as a controller: online learn-and-deploy, offline training, deployment, save and load.

``SLDMPC.from_env(env)`` builds every robot's learner from the env's public API (``env.model`` and the
observations) and meets the :class:`formation_env.evaluation.Controller` protocol. At every step each robot
reads its observation (own pose, own error, the leader data it receives), links to the robots within sensing
range, and — in ``online`` mode — runs the receding-horizon learning of Algorithm 1 (spec §4.7) before applying
its explicit barrier-based policy (eq. 19). In ``offline`` mode the weights are frozen: one feature evaluation,
one barrier gradient and one small matrix product per robot per step.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np

import formation_env
from formation_env.evaluation import observation_array, rollout
from formation_env.metrics import closed_loop_cost, episode_metrics
from formation_env.randomization import random_lane_obstacles  # re-exported: its home is formation_env
from formation_env.report import atomic_paths

from .config import SLDMPCConfig
from .descent import DescentLearner
from .detour import Detour
from .learner import StepContext, Weights, shifted_error
from .network import Network
from .release import NeighborRelease
from .policy_file import (DENSE_META_MAX, DISTILLED_FORMATS, POLICY_FORMAT, PolicyArchive, PolicyFileError,
                          config_from_meta)

__all__ = ["SLDMPC", "SLDMPCConfig", "VALIDATION_MARGIN", "random_lane_obstacles", "train_offline",
           "training_record"]

MODES = ("online", "offline", "shielded")
Mode = Literal["online", "offline", "shielded"]


class SLDMPC:
    """The paper's controller (see the module docstring).

    Args:
        model: the env's published :class:`formation_env.FormationModel`.
        config: hyper-parameters.
        mode: ``"online"`` (learn and deploy at every step), ``"offline"`` (deploy the frozen weights: the
            explicit policy alone, no rollout, no guard) or ``"shielded"`` (frozen weights behind a
            one-rollout shield that falls back to u⁰ or a brake when the policy's prediction is unsafe).
        weights: start from these weights instead of the safe initial policy.
        seed: seed of the initial-weight noise.
    """

    name = "sldmpc"
    frozen_fast_path = True
    """Deploy frozen weights through :meth:`_act_frozen` where it applies (False: always the general path)."""

    def __init__(self, model, config: SLDMPCConfig | None = None, mode: Mode = "online",
                 weights: Weights | None = None, seed: int | None = 0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(map(repr, MODES))}, got {mode!r}")
        self.model = model
        self.config = (config or SLDMPCConfig()).resolved(mode)
        self.mode = mode
        self.agents = list(model.agents)
        self.network = Network(model.graph, model.observation.max_robots)
        self.network.set_sensing_radius(model.constraints.sensing_radius)
        self.learner = DescentLearner(model, self.config, self.network, weights, np.random.default_rng(seed))
        self.detour = Detour(model, self.config)
        self.release = NeighborRelease(model, self.config, self.network)
        self._k = 0
        self.weight_history: list[dict[str, float]] = []
        self._slices = model.observation.slices
        self._ages = self._slices["ages"]

    @classmethod
    def from_env(cls, env, config: SLDMPCConfig | None = None, mode: Mode = "online",
                 weights: Weights | None = None, seed: int | None = 0) -> "SLDMPC":
        return cls(env.model, config, mode, weights, seed)

    def set_model(self, model) -> None:
        """Use another scenario's model with the same graph (a new training episode: other obstacles)."""
        self.model = model
        self.learner.set_model(model)
        self.detour.set_model(model)
        self.release.set_model(model)
        self._slices = model.observation.slices
        self._ages = self._slices["ages"]

    @property
    def weights(self) -> Weights:
        return self.learner.w

    # ------------------------------------------------------------------ Controller protocol
    def reset(self, seed: int | None = None) -> None:
        """Start an episode; learned weights persist (the paper's iteration counter is never reset)."""
        self._k = 0
        self.learner._terminal = None
        self.network.reset_counts()
        self.detour.reset()
        self.release.reset()
        self.weight_history = []

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(self.agents, self.act_arrays(observations)))

    def act_arrays(self, observations: np.ndarray) -> np.ndarray:
        """(M, D) observations (row i: agent ``robot_{i+1}``) -> (M, 2) inputs; the batched form of :meth:`act`,
        the same numbers."""
        obs = observation_array(observations, self.model)
        if self.model.shape_changes:   # formation.transform: the slots in force this step, from the published plan
            self.learner._offsets = np.ascontiguousarray(self.model.offsets_at(self._k), dtype=float)
        if self.frozen_fast_path and self.mode == "offline" and self.model.reference_mode != "slot":
            ages = obs[:, self._ages]
            if not (self.config.delay_compensation and ages.any()):
                return self._act_frozen(obs)
        ob = self.model.observation.unpack(obs)
        learning = self.mode == "online" and self.config.learn
        shielded = self.mode in ("shielded", "train")
        # deployment needs only the current leader state; the horizon's plan only when predicting
        plan = self.model.reference_window(self._k)[0] if learning or shielded else self.model.reference(self._k)[None]
        error, leader_pos = ob.error, ob.reference[:, :2]
        if self.config.delay_compensation and (ob.leader_age.any() or ob.neighbor_age.any()):
            error, leader_pos = self._compensate(ob)
        targets = ff = None
        if self.model.reference_mode == "slot":   # each robot tracks its own slot's heading and speed
            targets = self.model.target_window(self._k, len(plan) - 1)
            ff = self.model.target_inputs_window(self._k, max(len(plan) - 1, 1))
        ref_heading = np.broadcast_to(plan[:, None, 2], (len(plan), len(error))) if targets is None \
            else targets[..., 0]
        error, slot_shift = self.detour.apply(ob.pose, error, ref_heading, plan)
        # online only: the offline policy is trained and deployed on the paper's error (frozen, without the
        # guard, the release let a robot run into an obstacle: 223 robot-steps on one reproduce layout)
        release = None if self.mode != "online" else \
            self.release.shift(ob.pose, ob.neighbor_pose, ob.neighbor_valid, plan[0, 2], ref_heading[0])
        if release is not None:   # held over the horizon (see sldmpc_agents.release)
            error = shifted_error(error, ob.pose[:, 2], release)
            slot_shift = (np.broadcast_to(release, (len(plan),) + release.shape) if slot_shift is None
                          else slot_shift + release)
        ctx = StepContext(self._k, ob.pose, error, leader_pos, plan, targets, ff, slot_shift)
        if self.mode == "offline" or (self.mode == "online" and not self.config.learn):
            u = self.learner.act_deployed(ctx)          # frozen: one compiled call, no guard
            self._k += 1
            return u
        self.network.connect_collision_sets(ob.pose[:, :2])
        if self.mode == "train":
            self.learner.train_step(ctx)
        elif shielded:
            self.learner.shield_step(ctx)
        elif learning:
            self.learner.learn_step(ctx)
            if self._k % 20 == 0:
                self.weight_history.append({"step": self._k, **self.learner.w.max_abs()})
        u = self.learner.act(ctx)
        self._k += 1
        return u

    def _act_frozen(self, obs: np.ndarray) -> np.ndarray:
        """:meth:`act_arrays` of the frozen explicit policy when nothing needs the general path (fresh
        messages, the leader reference): the own error and pose straight from the observation, the stall
        detour, then one compiled call (:meth:`TeamLearner.act_deployed`). The same numbers as the general
        path (a test checks it)."""
        sl = self._slices
        pose, error = obs[:, sl["pose"]], obs[:, sl["error"]]
        plan = self.model.reference(self._k)[None]
        ref_heading = np.full((1, len(pose)), plan[0, 2])
        error, slot_shift = self.detour.apply(pose, error, ref_heading, plan)
        ctx = StepContext(self._k, pose, error, obs[:, sl["reference"].start:sl["reference"].start + 2], plan,
                          None, None, slot_shift)
        u = self.learner.act_deployed(ctx)
        self._k += 1
        return u

    def _compensate(self, ob) -> tuple[np.ndarray, np.ndarray]:
        """e_i(k) and the leader position from messages advanced to step k by their ages (each robot uses only
        its own observation: the received poses, their ages and the plan)."""
        m = self.model
        k = self._k
        age_r = ob.leader_age.astype(int)
        moved = m.reference(k)[:2] - m.reference_states[np.clip(k - age_r, 0, len(m.reference_states) - 1), :2]
        leader = ob.reference[:, :2] + m.graph.pinning[:, None] * moved
        nb = ob.neighbor_pose
        ahead = ob.neighbor_age * m.dt * nb[..., 3]
        nbc = nb.copy()
        nbc[..., 0] += ahead * np.cos(nb[..., 2])
        nbc[..., 1] += ahead * np.sin(nb[..., 2])
        g = m.graph
        error = m.formation_error(ob.pose, m.reference(k), neighbor_q=nbc[g.edge_dst, self.network.edge_slot],
                                  p_r=leader, targets=m.targets(k) if m.reference_mode == "slot" else None, k=k)
        return error, leader

    def stats(self) -> dict:
        s = dict(self.learner.stats)
        s.update(self.detour.stats)
        s.update(self.detour.route.stats)
        s.update(self.release.stats)
        s.update({f"max_abs_{k}": v for k, v in self.learner.w.max_abs().items()})
        s["weights_finite"] = self.learner.w.finite()
        steps = max(self._k, 1)
        s["messages_per_agent_per_step"] = sum(self.network.messages.values()) / steps / self.model.num_robots
        s["floats_per_agent_per_step"] = sum(self.network.floats.values()) / steps / self.model.num_robots
        # per rollout stage: the load of one predicted stage, independent of how often the guard re-checks
        # a paper-learner sweep is a rollout of its own; a descent step's rollouts are counted as rollouts and
        # its adjoint pass moves as many messages as one
        passes = s["forward_rollouts"] + (s["sweeps"] if self.config.learner == "paper" else s.get("gradients", 0))
        stages = max(1, passes * self.model.horizon)
        s["messages_per_agent_per_stage"] = sum(self.network.messages.values()) / stages / self.model.num_robots
        return s

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path, extra: dict | None = None) -> Path:
        """Write the weights (``.npz``) with a JSON header of the settings and the scenario family (a distilled
        policy: :func:`sldmpc_agents.distill.save_distilled`, ``extra`` is ignored)."""
        if self.learner.policy_net is not None:
            from .distill import save_distilled
            return save_distilled(self, path)
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        w = self.learner.w
        g = self.model.graph
        # the dense adjacency for small teams (the format older readers know), the edge list above
        graph = ({"adjacency": g.adjacency.astype(int).tolist()} if g.num_robots <= DENSE_META_MAX
                 else {"edges": g.edges.tolist()})
        meta = {"format": POLICY_FORMAT, "config": self.config.to_dict(), "scenario": self.model.scenario_name,
                "agents": self.agents, **graph, "pinning": g.pinning.astype(int).tolist(), **(extra or {})}
        with atomic_paths(path, path.with_suffix(".json")) as (tmp, tmp_json):
            np.savez(tmp, actor=w.actor, gain=w.gain, omega0=w.omega0, omega1=w.omega1,
                     barrier_weight=w.barrier_weight, obstacle=w.obstacle, meta=np.array(json.dumps(meta)))
            tmp_json.write_text(json.dumps(meta, indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path, env, mode: Mode = "offline") -> "SLDMPC":
        """A controller for ``env`` with weights from ``path``, a file written by :meth:`save`.

        The file is read strictly (:mod:`sldmpc_agents.policy_file`): nothing is unpickled; ``meta`` must be a
        JSON object of this format with every key and a valid ``config``; the graph (adjacency, pinning) and
        agents must be ``env``'s; every weight must be float64, finite and of the shape of the same weight of a
        controller built for ``env`` (``obstacle`` may be absent: older files).

        Raises:
            FileNotFoundError: ``path`` does not exist.
            ValueError: anything else wrong with the file, in one line naming the file and what is wrong
                (``cannot load SL-DMPC policy 'p.npz': its 'actor' array is not finite (NaN or inf)``).
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"policy file {str(path)!r} does not exist")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(map(repr, MODES))}, got {mode!r}")
        model = env.model
        try:
            with PolicyArchive(path) as archive:
                if archive.raw_meta().get("format") in DISTILLED_FORMATS:
                    return cls._load_distilled(archive, model, mode)
                cfg = config_from_meta(archive.meta(model)["config"])
                default = cls(model, cfg, mode)         # the weight shapes this env's controller has
                weights = archive.weights(default.learner.w)
        except PolicyFileError as err:
            raise ValueError(f"cannot load SL-DMPC policy {str(path)!r}: {err}") from None
        return cls(model, cfg, mode, weights=weights)

    @classmethod
    def _load_distilled(cls, archive: PolicyArchive, model, mode: Mode) -> "SLDMPC":
        """A distilled policy (:mod:`sldmpc_agents.distill`) on ``model``: u⁰ of ``model`` plus the network."""
        from .distill import PolicyNet, check_applies, frozen_controller, gate_of
        if mode != "offline":
            raise PolicyFileError(f"it is a distilled policy, deployed frozen (mode 'offline'), not {mode!r}: its "
                                  "network is not part of the online learner's or the shield's prediction")
        meta = archive.distilled_meta()
        try:
            check_applies(meta, model)
        except ValueError as err:
            raise PolicyFileError(str(err)) from None
        cfg = config_from_meta(meta["config"])
        net = PolicyNet(*archive.net_arrays(len(meta["inputs"]), meta["hidden"]), **gate_of(meta))
        ctrl = frozen_controller(model, cfg, float(meta["gain_scale"]), net)
        ctrl.distilled.update(team_size=meta["team_size"], reference_modes=meta["reference_modes"],
                              **({"training": meta["training"]} if "training" in meta else {}))
        return ctrl


# ---------------------------------------------------------------------- offline training
VALIDATION_MARGIN = 0.15
"""[m] How close to a constraint a validation run of :func:`train_offline` may come before it counts as violating."""
TRAINING_RADII = (0.1, 0.6)
"""[m] The range of obstacle radii :func:`train_offline` draws (training and validation episodes)."""


def train_offline(scenario, episodes: int = 20, *, seed: int = 0, config: SLDMPCConfig | None = None,
                  randomize_obstacles: bool = True, progress: bool = True, training_overrides: dict | None = None,
                  obstacle_radius: tuple[float, float] = TRAINING_RADII, validation_episodes: int = 6,
                  validation_margin: float = VALIDATION_MARGIN, gain_search: int = 5, workers: int = 1) -> SLDMPC:
    """Learn over ``episodes`` episodes on randomised starts (and obstacles), weights persisting.

    With the descent learner (the default) every step moves the weights along the exact closed-loop gradient
    of the predicted horizon cost (Adam, :meth:`DescentLearner.train_step`), behind the guard's shield; with
    ``learner="paper"`` the episodes are the paper's online learning. Obstacles (1-2 per episode) sit on random
    lanes with a radius drawn from ``obstacle_radius``. Training runs on the nominal plant (no imperfections)
    unless ``training_overrides`` says otherwise.

    The horizon cost is myopic (N steps): a correction that lowers it step by step can still make the frozen
    policy worse over an episode (on ``paper_real`` every one of ten deployments was dearer than u⁰ before this
    check). So with ``validation_episodes`` > 0 an episode's weight change is kept only if the frozen policy it
    gives does better on a fixed validation set: that many episodes drawn like the training ones (their own
    seeds) but run on the scenario's own plant, imperfections included, frozen and without the guard, exactly
    as deployed. "Better" is lexicographic: fewer constraint violations, then fewer runs that miss the
    formation (final ε_p > 0.10 m), then a lower mean J_cl. A run counts as violating when any robot comes
    within ``validation_margin`` of a constraint (obstacle or robot), so that what is kept has room to spare
    on layouts it has not seen (0.1 m was not enough: a policy kept with it came 0.03 m inside the constraint
    of obstacles smaller than any training drew). The change is tried whole, then halved twice; if none is
    better the previous weights are kept, so the validation score never rises (Theorem 1's monotonicity, at
    the level of the deployed policy). u⁰'s score is the first incumbent.

    Before the episodes, a validated line search on the scale of the barrier gain L̂ (``gain_search`` halvings
    at most, stopped at the first that is not better): u⁰'s L̂ is chosen to be safe behind the online guard,
    and frozen it holds every robot about a metre off an obstacle (min distance 0.98 m against r_o = 0.5 m
    on paper_real's held-out layouts); the per-step gradient moves L̂ far too slowly to find that out
    (``gain_step_scale``), and the validation set measures it directly.

    The returned controller is in ``offline`` mode (frozen weights) and ready to deploy or save;
    ``training_history`` holds each training episode's J_cl and ``validation_history`` one record per episode
    (``accepted``, ``alpha``, ``cost``: the incumbent's mean validation J_cl after the episode, ``violations``,
    ``misses``; the first record, episode 0, is u⁰'s, then one record per tried L̂ scale, episode 0 too, with
    ``gain_scale``); ``validation_cases`` the validation episodes' (reset seed, obstacles).

    ``workers`` > 1 runs the validation episodes in that many processes (each episode is independent, so the
    result is the same for any number of workers).
    """
    base = formation_env.load_scenario(scenario)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if validation_episodes < 0:
        raise ValueError(f"validation_episodes must be >= 0, got {validation_episodes}")
    if not validation_margin >= 0:
        raise ValueError(f"validation_margin must be >= 0 [m], got {validation_margin}")
    if gain_search < 0:
        raise ValueError(f"gain_search must be >= 0, got {gain_search}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    rng = np.random.default_rng(seed)
    overrides = {"initial": {"kind": "random"}, "imperfections": {"delay_max": 0, "delay": None, "drop_prob": 0.0,
                                                                  "noise_std": [0.0, 0.0, 0.0]},
                 "integrator": "euler" if base.integrator == "rk4" else base.integrator}
    overrides.update(training_overrides or {})
    probe = formation_env.parallel_env(base, **overrides)
    # trained with the barrier it is deployed with (frozen, without the online guard)
    config = (config or SLDMPCConfig()).resolved("offline")
    ctrl = SLDMPC.from_env(probe, config, mode="online", seed=seed)
    if ctrl.config.learner == "descent":
        ctrl.mode = "train"
    train_mode = ctrl.mode
    # the validation set: its own stream, so it does not shift the training episodes' draws
    vrng = np.random.default_rng([seed, 1])
    cases = [(int(vrng.integers(2**31)),
              random_lane_obstacles(probe.model, vrng, radius=float(vrng.uniform(*obstacle_radius)))
              if randomize_obstacles else None) for _ in range(validation_episodes)]
    held = {k: v for k, v in overrides.items() if k not in ("imperfections", "integrator")}

    pool = None
    if workers > 1 and len(cases) > 1:
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(min(workers, len(cases)))

    def validate(w: Weights) -> dict:
        jobs = [(base, held, obst, reset_seed, ctrl.config, w, validation_margin) for reset_seed, obst in cases]
        if pool is not None:
            scores = list(pool.map(_validation_episode, jobs))
        else:
            ctrl.learner.w, ctrl.mode = w, "offline"
            scores = [_validation_episode(job, ctrl) for job in jobs]
            ctrl.mode = train_mode
        cost = float(np.mean([c for c, _, _ in scores]))
        return {"violations": int(sum(v for _, v, _ in scores)), "misses": int(sum(x for _, _, x in scores)),
                "cost": cost if np.isfinite(cost) else np.inf}

    def key(score: dict) -> tuple:
        return score["violations"], score["misses"], score["cost"]

    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=episodes, desc="train sldmpc", unit="episode")
    history, vhistory = [], []
    best_w = ctrl.learner.w.copy()
    best = validate(best_w) if cases else None
    if best is not None:
        vhistory.append({"episode": 0, "accepted": True, "alpha": None, **best})
        scale = 1.0
        for _ in range(gain_search):
            if bar is not None:     # the search runs before the first episode: say what the bar waits for
                bar.set_postfix_str(f"L̂ scale search: ×{scale:g} val={best['cost']:.1f}, trying ×{scale / 2:g}")
            cand = best_w.copy()
            cand.gain *= 0.5
            score = validate(cand)
            better = key(score) < key(best)
            scale *= 0.5
            vhistory.append({"episode": 0, "accepted": better, "alpha": None, "gain_scale": scale,
                             "tried": score, **(score if better else best)})
            if not better:
                break
            best_w, best = cand, score
    ctrl.learner.w = best_w.copy()
    for ep in range(episodes):
        ep_over = dict(overrides)
        if randomize_obstacles:
            ep_over["obstacles"] = random_lane_obstacles(probe.model, rng, radius=float(rng.uniform(*obstacle_radius)))
        env = formation_env.parallel_env(base, **ep_over)
        ctrl.set_model(env.model)
        traj = rollout(env, ctrl, seed=int(rng.integers(2**31)))
        history.append(float(closed_loop_cost(traj)))
        if best is not None:
            trained = ctrl.learner.w.copy()
            record = {"episode": ep + 1, "accepted": False, "alpha": None}
            for alpha in (1.0, 0.5, 0.25):
                cand = best_w.toward(trained, alpha)
                score = validate(cand)
                if key(score) < key(best):
                    best_w, best = cand, score
                    record.update(accepted=True, alpha=alpha)
                    break
            vhistory.append({**record, **best})
            ctrl.learner.w = best_w.copy()     # the next episode learns from the kept weights
        if bar is not None:
            bar.set_postfix(cost=f"{history[-1]:.0f}", **({} if best is None else {"val": f"{best['cost']:.1f}"}))
            bar.update(1)
    if bar is not None:
        bar.close()
    if pool is not None:
        pool.shutdown()
    # Deploy on the scenario itself, not on the last training episode's model (its random obstacles, duration).
    ctrl.set_model(formation_env.parallel_env(base).model)
    ctrl.mode = "offline"
    ctrl.training_history = history
    ctrl.validation_history = vhistory
    ctrl.validation_cases = cases
    return ctrl


def _validation_episode(job: tuple, ctrl: SLDMPC | None = None, robot_margin: float | None = None
                        ) -> tuple[float, int, int]:
    """One validation episode of :func:`train_offline`, frozen and without the guard: (J_cl, violating 0/1,
    missing the formation 0/1). ``job`` = (scenario, overrides, obstacles, reset seed, config, weights, margin);
    ``ctrl``: a controller to reuse (its weights already set), else one is built (a worker process);
    ``robot_margin`` [m]: how close two robots may come to their constraint radius (default: ``margin``)."""
    base, held, obst, reset_seed, config, w, margin = job
    env = formation_env.parallel_env(base, **held, **({} if obst is None else {"obstacles": obst}))
    if ctrl is None:
        ctrl = SLDMPC(env.model, config, "offline", weights=w)
    else:
        ctrl.set_model(env.model)
    met = episode_metrics(rollout(env, ctrl, seed=reset_seed), env.model)
    cons = env.model.constraints
    close = [o["min_distance_m"] is not None and o["min_distance_m"] < r + margin
             for o, r in zip(met["obstacles"], cons.obstacle_constraint_radii)]
    close.append(met["min_robot_distance_m"] < cons.robot_constraint_radius +
                 (margin if robot_margin is None else robot_margin))
    violating = max(met["constraint_violations"], int(any(close)))
    return met["closed_loop_cost"], violating, int(not met["final_formation_error_m"] <= 0.10)


def training_record(ctrl: SLDMPC) -> dict:
    """What a policy file's header keeps of :func:`train_offline`: the episode count and both histories."""
    return {"episodes": len(ctrl.training_history), "training_history": ctrl.training_history,
            "validation_history": ctrl.validation_history}
