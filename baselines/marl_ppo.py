"""Multi-robot PPO on the native vector env: IPPO, MAPPO and their Lagrangian (safe-RL) variants.

One compact PPO loop (CleanRL-style, reading top to bottom) on :class:`formation_env.vector_env.FormationVectorEnv`:
every robot of every copy is one sample of one parameter-shared Gaussian policy that sees only the robot's own
:func:`formation_env.rl.rl_features`. The four algorithms (:data:`ALGOS`) differ in two switches:

* ``ippo``: each robot's critic sees its own observation (independent PPO with parameter sharing);
* ``mappo``: a centralised critic sees the whole copy (all robots' features, in robot order) plus a one-hot
  robot index (Yu et al. 2022, "The surprising effectiveness of PPO in cooperative multi-agent games");
* ``ppo-lag`` / ``mappo-lag``: the same plus a separate cost critic and a Lagrange multiplier λ (PPO-Lagrangian
  as OmniSafe's ``PPOLag`` defines it): before each policy update λ takes an Adam step on ``-λ (J_c - d)``
  (lr 0.035, init 0.001, projected onto λ ≥ 0), J_c being the mean episode cost of the latest completed
  episodes, d = :attr:`PPOConfig.cost_limit`; the actor maximises the surrogate of
  ``(A_r - λ A_c) / (1 + λ)`` with A_r, A_c the standardised reward and cost advantages.

**Reward and cost, kept apart.** Per robot and step, reward ``r_i = 1 - log(1 + ρ_i / d0) / log(1 + D / d0)``
clipped to [0, 1], with ``d0 = slot_scale`` (5 cm), ``D`` the lost-formation bound (10 m) and ρ_i [m] the error
the robot observes: the position part ``||(e_i,x, e_i,y)||`` of its own formation error e_i (eq. 23: relative to
its in-neighbours and, if pinned, the leader), taken from the state the step reached (``reward_error =
"formation"``, the default); ``reward_error = "slot"`` uses the slot error ``||δ_i||`` instead (info
``robot_slot_error``, the evaluation's quantity, which a non-pinned robot cannot observe). The log keeps a
gradient down to centimetres: its slope ``1 / ((d0 + ρ) log(1 + D/d0))`` is 17x larger at 1 cm than at 1 m (the
team reward ``1 - min(Σ r / (100 M), 1)`` of the RL view is flat there). Measured, IPPO on obstacle-free
paper_sim with random starts (32 copies, seed 0): the observed-error reward brought the rollouts' mean ε_p from
3.0 m to 0.15 m within 0.7M robot-steps, the slot-error reward only to 1.6-2.0 m. e = 0 for all robots iff the
formation holds (the graph has a spanning tree from the pinned robots), so both rewards have the same optimum.
The reward is never negative, so ending an episode by losing the formation never pays. The safety cost c_i is
the env's ``info["robot_cost"]`` (violated obstacle and inter-robot constraints of the robot), never mixed into
r_i: IPPO / MAPPO ignore it, the Lagrangian variants learn it with their own critic. Observations are
normalised by running mean and variance (frozen into the saved policy), rewards and costs by the running
standard deviation of their discounted returns.

**Curriculum** (:attr:`PPOConfig.curriculum`): stages of the budget, each ``"<obstacles>/<start>"``:
``no-obstacles`` removes the scenario's obstacles, ``scenario`` keeps the scenario's own start (paper_sim's fixed
disordered start), ``random`` draws random starts around the slots. Default: 10% obstacle-free from the fixed
start, 20% with obstacles from it, 70% with obstacles from random starts.

**Why this loop and not SB3.** Not speed: measured on the project's 2-core machine (shared, one torch thread,
``benchmarks/rl_throughput.py``, K = 64 copies x 8 robots, n_steps 64, 5 epochs, minibatch 1024, ReLU 64x64),
this loop trains IPPO at 4,391 robot-steps/s and stock SB3 PPO through :class:`baselines.sb3_vec_env.NativeVecEnv`
at 4,259 (1.03x; MAPPO-Lagrangian with its two critics at 3,260); the update dominates both (the vector env alone
steps 81,209 robot-steps/s at K = 64, its fastest batch: 30,692 at 16, 56,722 at 128, 63,894 at 256). The
algorithms decide it: SB3's PPO has one critic on the policy's own input, so neither MAPPO's centralised critic
nor PPO-Lagrangian's separate cost critic and multiplier fit without rewriting its rollout buffer and ``train``;
this loop has them in one place and keeps the rollout as (T, K M) arrays.
OmniSafe 0.5.0 is not used because it does not install with the project's pins
(``pip install --dry-run omnisafe==0.5.0``): it needs safety-gymnasium, which pins ``gymnasium==0.28.1`` (we pin
1.4.0) and ``pygame`` (we use pygame-ce; here pip even tries to build pygame from source and fails), and
``pandas==2.0.3``. Its PPOLag (``configs/on-policy/PPOLag.yaml``) is the reference for the algorithm and its
defaults: λ init 0.001, Adam with lr 0.035, separate reward and cost critics, GAE (0.95) on both, standardised
advantages, observation normalisation, a KL early stop at 0.02, linear learning-rate decay. Where this differs:
the rollout size and minibatch (sized for K M robot slots, not OmniSafe's 2 envs), desynchronised copies
(:attr:`PPOConfig.desync`, needed for the standardised cost advantages, see :meth:`Trainer._update`), ReLU instead
of tanh
(:attr:`PPOConfig.activation`), a gradient-norm clip of 0.5 (CleanRL's) instead of 40, and the cost limit, whose
units are ours: d = 2 violated-constraint robot-steps per robot and 60 s episode.

**Checkpoints and resume.** Every ``checkpoint_every`` updates (and at the end) the whole training state is
written atomically to ``OUT/checkpoint.pt``: networks, optimisers, normalisers, λ and its optimiser, the
random generators and the vector env itself (pickled, mid-episode), the curve so far. :func:`train` with
``resume=True`` continues from it and gives the same result as an uninterrupted run with the same seed
(``tests/baselines/test_marl_ppo.py``). TensorBoard scalars go to ``OUT/tb``; the final policy to
``OUT/policy.pt`` (:mod:`baselines.marl_policy`) with its training record ``OUT/policy.json``.
"""

from __future__ import annotations

import json
import math
import pickle
import platform
import time
from collections import deque
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from formation_env.rl import RLConfig

__all__ = ["ALGOS", "PPOConfig", "RunningMeanStd", "Trainer", "gae", "lagrange_step", "load_config",
           "policy_from_checkpoint", "slot_reward", "train"]

ALGOS: dict[str, dict[str, bool]] = {
    "ippo": {"central": False, "lagrangian": False},
    "mappo": {"central": True, "lagrangian": False},
    "ppo-lag": {"central": False, "lagrangian": True},
    "mappo-lag": {"central": True, "lagrangian": True},
}
"""Algorithm name -> (centralised critic, Lagrangian cost constraint)."""

TUNED_CONFIG = Path(__file__).with_name("configs") / "marl_ppo_tuned.json"
"""The best configuration of the Optuna search (:mod:`baselines.rl_search`), read by default by
:func:`load_config`: one entry per algorithm, each a dict of :class:`PPOConfig` fields."""

_STAGE_OBSTACLES = ("obstacles", "no-obstacles")
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}
_STAGE_STARTS = ("scenario", "random")


@dataclass(frozen=True)
class PPOConfig:
    """Every setting of one training run (JSON-able; stored in checkpoints and training records).

    Attributes:
        algo: one of :data:`ALGOS`.
        scenario: built-in scenario name or TOML path.
        total_robot_steps: budget, robot-steps of experience (K M per env step); the full budget is 20M.
        num_envs: K, scenario copies stepped together (64: the fastest env batch measured here).
        n_steps: env steps per copy per rollout (rollout = n_steps K M robot-steps).
        epochs: passes over each rollout. minibatch_size: robot-samples per gradient step.
        lr: Adam step of actor and critics, decayed linearly to 0 when ``lr_decay``.
        gamma, gae_lambda: discount and GAE λ (rewards and costs alike, as OmniSafe).
        clip: PPO ratio clip. target_kl: stop an update's epochs once the approximate KL exceeds it (0: never).
        ent_coef: entropy bonus. max_grad_norm: gradient clipping per network.
        hidden: width of the two hidden layers of every network. activation: ``"relu"`` or ``"tanh"``; ReLU
            (the default of MAPPO's reference code) because tanh took 19x longer per element with one torch
            thread here and dominated the update. init_log_std: initial log σ of actions.
        slot_scale: d0 of the reward [m]. reward_error: the error the reward measures, ``"slot"`` (the robot's
            slot error ``||δ_i||``, the evaluation's quantity) or ``"formation"`` (the position part of the robot's
            own formation error e_i of eq. 23, which its observation holds: reward and input then agree).
        cost_limit: d, the per-robot episode cost the Lagrangian aims at (violated constraints summed over the
            episode's steps; an episode of paper_sim is 1200 steps).
        lambda_init, lambda_lr: the Lagrange multiplier's start and Adam step (OmniSafe's defaults).
        cost_window: completed copy-episodes whose mean robot episode cost is J_c.
        desync: cut each copy's first episode of a stage at a random step (uniform over the episode), so the
            copies' episodes cover all phases in every rollout; otherwise all K copies start and end together
            and a rollout (n_steps of a 1200-step episode) sees one phase only, e.g. no obstacle at all. The cut
            episodes count as truncated (bootstrapped) and not in J_c.
        curriculum: (stage, fraction of the budget) pairs, stage ``"<obstacles|no-obstacles>/<scenario|random>"``.
        checkpoint_every: updates between checkpoints.
        seed: seeds the networks, the sampling and the copies (copy c of stage s starts from seed + 1000 s + c).
    """

    algo: str = "ippo"
    scenario: str = "paper_sim"
    total_robot_steps: int = 20_000_000
    num_envs: int = 64
    n_steps: int = 64
    epochs: int = 5
    minibatch_size: int = 1024
    lr: float = 3e-4
    lr_decay: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    target_kl: float = 0.02
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: int = 64
    activation: str = "relu"
    init_log_std: float = -1.0
    slot_scale: float = 0.05
    reward_error: str = "formation"
    cost_limit: float = 2.0
    lambda_init: float = 0.001
    lambda_lr: float = 0.035
    cost_window: int = 100
    desync: bool = True
    curriculum: tuple[tuple[str, float], ...] = (("no-obstacles/scenario", 0.1), ("obstacles/scenario", 0.2),
                                                 ("obstacles/random", 0.7))
    checkpoint_every: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"PPOConfig.algo must be one of {sorted(ALGOS)}, got {self.algo!r}")
        for name in ("total_robot_steps", "num_envs", "n_steps", "epochs", "minibatch_size", "hidden",
                     "cost_window", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"PPOConfig.{name} must be a positive integer, got {v!r}")
        for name in ("lr", "gamma", "gae_lambda", "clip", "max_grad_norm", "slot_scale", "lambda_lr"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"PPOConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("target_kl", "ent_coef", "cost_limit", "lambda_init"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"PPOConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.gamma > 1 or self.gae_lambda > 1:
            raise ValueError(f"PPOConfig.gamma and gae_lambda must be <= 1, got {self.gamma}, {self.gae_lambda}")
        if self.reward_error not in ("slot", "formation"):
            raise ValueError(f"PPOConfig.reward_error must be 'slot' or 'formation', got {self.reward_error!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"PPOConfig.activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"PPOConfig.seed must be an integer >= 0, got {self.seed!r}")
        stages = tuple((str(s), float(f)) for s, f in self.curriculum)
        object.__setattr__(self, "curriculum", stages)
        if not stages or any(f <= 0 for _, f in stages) or abs(sum(f for _, f in stages) - 1.0) > 1e-6:
            raise ValueError(f"PPOConfig.curriculum fractions must be positive and sum to 1, got {self.curriculum}")
        for s, _ in stages:
            obst, _, start = s.partition("/")
            if obst not in _STAGE_OBSTACLES or start not in _STAGE_STARTS:
                raise ValueError(f"PPOConfig.curriculum stage {s!r} must be '<{'|'.join(_STAGE_OBSTACLES)}>/"
                                 f"<{'|'.join(_STAGE_STARTS)}>'")

    @property
    def central(self) -> bool:
        return ALGOS[self.algo]["central"]

    @property
    def lagrangian(self) -> bool:
        return ALGOS[self.algo]["lagrangian"]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["curriculum"] = [list(s) for s in self.curriculum]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PPOConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown PPOConfig field(s) {unknown}; known: {sorted(known)}")
        d = dict(d)
        if "curriculum" in d:
            d["curriculum"] = tuple(tuple(s) for s in d["curriculum"])
        return cls(**d)


def load_config(algo: str, path: str | Path | None = TUNED_CONFIG, **overrides: Any) -> PPOConfig:
    """The configuration of ``algo``: the tuned file's entry (if the file and the entry exist), then overrides.

    Args:
        algo: one of :data:`ALGOS`.
        path: JSON file ``{algo: {field: value}}`` (default the repository's tuned file); None: defaults only.
        overrides: :class:`PPOConfig` fields that win over the file.
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {sorted(ALGOS)}, got {algo!r}")
    base: dict[str, Any] = {}
    if path is not None and Path(path).is_file():
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"tuned configuration {str(path)!r} is not valid JSON: {err}") from None
        entry = data.get(algo, {})
        base = {k: v for k, v in entry.items() if not k.startswith("_")}
    return PPOConfig.from_dict({**base, **overrides, "algo": algo})


# ----------------------------------------------------------------------------------------------- pieces
def slot_reward(slot_error: np.ndarray, slot_scale: float, max_error: float) -> np.ndarray:
    """Per-robot reward ``1 - log(1 + ||δ|| / d0) / log(1 + D / d0)`` in [0, 1] (module docstring).

    Args:
        slot_error: ``||δ_i||`` [m], any shape. slot_scale: d0 [m]. max_error: D [m], where the reward reaches 0.
    """
    r = 1.0 - np.log1p(np.asarray(slot_error) / slot_scale) / math.log1p(max_error / slot_scale)
    return np.clip(r, 0.0, 1.0)


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al. 2016) over a rollout.

    Args:
        rewards, values, dones: (T, N); ``dones[t]`` is 1 where the episode ended with step t (no bootstrap
            across it; a truncated end's bootstrap value is already folded into ``rewards[t]``).
        last_value: (N,) value of the observation after the last step.

    Returns:
        (advantages, returns), each (T, N); returns = advantages + values.
    """
    t_len = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(t_len)):
        next_v = last_value if t == t_len - 1 else values[t + 1]
        keep = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * keep - values[t]
        running = delta + gamma * lam * keep * running
        adv[t] = running
    return adv, adv + values


def lagrange_step(lam: torch.Tensor, optimizer: torch.optim.Optimizer, episode_cost: float,
                  cost_limit: float) -> float:
    """One dual step: minimise ``-λ (J_c - d)`` (λ grows while J_c > d, shrinks below), then λ <- max(λ, 0)."""
    optimizer.zero_grad()
    loss = -lam * (episode_cost - cost_limit)
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        lam.clamp_(min=0.0)
    return float(lam.detach())


class RunningMeanStd:
    """Running mean and variance (parallel Welford / Chan et al.) of arrays of shape (..., *shape)."""

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, *self.mean.shape)
        b_mean, b_var, b_n = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b_n
        self.mean = self.mean + delta * b_n / tot
        m2 = self.var * self.count + b_var * b_n + delta * delta * self.count * b_n / tot
        self.var, self.count = m2 / tot, tot

    def state(self) -> dict[str, Any]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": float(self.count)}

    def load(self, st: dict[str, Any]) -> None:
        self.mean, self.var, self.count = np.array(st["mean"]), np.array(st["var"]), float(st["count"])


class ReturnScaler:
    """Divides a per-slot signal by the running std of its discounted return (CleanRL's NormalizeReward)."""

    def __init__(self, n: int, gamma: float) -> None:
        self.rms, self.ret, self.gamma = RunningMeanStd(), np.zeros(n), gamma

    def __call__(self, x: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + x
        self.rms.update(self.ret)
        self.ret = np.where(done, 0.0, self.ret)
        return x / math.sqrt(self.rms.var + 1e-8)

    def state(self) -> dict[str, Any]:
        return {"rms": self.rms.state(), "ret": self.ret.copy()}

    def load(self, st: dict[str, Any]) -> None:
        self.rms.load(st["rms"])
        self.ret = np.array(st["ret"])


def mlp(n_in: int, n_out: int, hidden: int, out_gain: float, activation: str = "relu") -> nn.Sequential:
    """Two hidden layers, orthogonal init (gain √2, output gain ``out_gain``), as CleanRL's PPO."""
    act = _ACTIVATIONS[activation]
    layers = [nn.Linear(n_in, hidden), act(), nn.Linear(hidden, hidden), act(), nn.Linear(hidden, n_out)]
    for i, layer in enumerate(l for l in layers if isinstance(l, nn.Linear)):
        nn.init.orthogonal_(layer.weight, out_gain if i == 2 else math.sqrt(2))
        nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Gaussian policy: mean ``mlp(obs)`` (F -> 2), state-independent log σ."""

    def __init__(self, n_obs: int, hidden: int, init_log_std: float, activation: str = "relu") -> None:
        super().__init__()
        self.mean = mlp(n_obs, 2, hidden, 0.01, activation)
        self.log_std = nn.Parameter(torch.full((2,), float(init_log_std)))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp().expand(obs.shape[0], 2))


class CentralCritic(nn.Module):
    """MAPPO's centralised critic: V_i from the whole copy's observations (M F) and robot i's one-hot index.

    The first layer of an MLP on ``[joint, onehot_i]`` is ``W_j joint + W_id[i]``; the joint part is computed
    once per copy and the identity part added per robot, which is the same function as the concatenated
    input at 1/M of the first layer's cost. Input (B, M, F) normalised observations, output (B, M).
    """

    def __init__(self, num_robots: int, n_obs: int, hidden: int, activation: str = "relu") -> None:
        super().__init__()
        act = _ACTIVATIONS[activation]
        self.joint = nn.Linear(num_robots * n_obs, hidden)
        self.ident = nn.Parameter(torch.zeros(num_robots, hidden))
        self.rest = nn.Sequential(act(), nn.Linear(hidden, hidden), act(), nn.Linear(hidden, 1))
        nn.init.orthogonal_(self.joint.weight, math.sqrt(2))
        nn.init.zeros_(self.joint.bias)
        nn.init.orthogonal_(self.rest[1].weight, math.sqrt(2))
        nn.init.zeros_(self.rest[1].bias)
        nn.init.orthogonal_(self.rest[3].weight, 1.0)
        nn.init.zeros_(self.rest[3].bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.joint(obs.reshape(obs.shape[0], -1))[:, None, :] + self.ident
        return self.rest(h).squeeze(-1)


class LocalCritic(nn.Module):
    """IPPO's critic: V_i from robot i's own observation. Input (B, M, F), output (B, M)."""

    def __init__(self, n_obs: int, hidden: int, activation: str = "relu") -> None:
        super().__init__()
        self.net = mlp(n_obs, 1, hidden, 1.0, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


# ----------------------------------------------------------------------------------------------- trainer
def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


class Trainer:
    """The training state of one run and its loop (:meth:`run`); :func:`train` is the entry point.

    Args:
        config: the run's :class:`PPOConfig`.
        out: folder for ``checkpoint.pt``, ``tb/``, ``policy.pt`` and ``policy.json``.
        tensorboard: write TensorBoard scalars. progress: a tqdm bar over robot-steps.
    """

    def __init__(self, config: PPOConfig, out: str | Path, *, tensorboard: bool = True,
                 progress: bool = False) -> None:
        self.cfg = config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.tensorboard, self.progress = tensorboard, progress
        self.rl = RLConfig()
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed + 1)
        self.stage = -1
        self.vec = None
        self._enter_stage(0)
        m, f = self.num_robots, self.n_feat
        self.n_slots = config.num_envs * m
        self.actor = Actor(f, config.hidden, config.init_log_std, config.activation)
        act = config.activation
        make = ((lambda: CentralCritic(m, f, config.hidden, act)) if config.central
                else (lambda: LocalCritic(f, config.hidden, act)))
        self.critic = make()
        self.cost_critic = make() if config.lagrangian else None
        critic_params = list(self.critic.parameters()) + (
            list(self.cost_critic.parameters()) if self.cost_critic is not None else [])
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=config.lr, eps=1e-5)
        self.opt_critic = torch.optim.Adam(critic_params, lr=config.lr, eps=1e-5)
        self.lam = torch.tensor(float(config.lambda_init), requires_grad=True)
        self.opt_lam = torch.optim.Adam([self.lam], lr=config.lambda_lr)
        self.obs_rms = RunningMeanStd((f,))
        self.rew_scale = ReturnScaler(self.n_slots, config.gamma)
        self.cost_scale = ReturnScaler(self.n_slots, config.gamma)
        self.ep_cost = np.zeros((config.num_envs, m))
        self.ep_len = np.zeros(config.num_envs, dtype=int)
        self.recent: deque[dict[str, float]] = deque(maxlen=config.cost_window)
        self.steps = 0
        self.updates = 0
        self.wall = 0.0
        self.curve: list[dict[str, float]] = []

    # -------------------------------------------------------------- environment
    @property
    def rollout_steps(self) -> int:
        return self.cfg.n_steps * self.n_slots

    def _stage_at(self, steps: int) -> int:
        acc = 0.0
        for i, (_, frac) in enumerate(self.cfg.curriculum):
            acc += frac
            if steps < acc * self.cfg.total_robot_steps - 1e-9:
                return i
        return len(self.cfg.curriculum) - 1

    def _enter_stage(self, index: int) -> None:
        """Build the vector env of curriculum stage ``index`` and reset it (copy c from seed + 1000 index + c)."""
        from gymnasium.vector import AutoresetMode

        import formation_env as fe
        from formation_env.vector_env import FormationVectorEnv

        name = self.cfg.curriculum[index][0]
        obst, _, start = name.partition("/")
        scn = fe.load_scenario(self.cfg.scenario)
        overrides: dict[str, Any] = {}
        if obst == "no-obstacles":
            overrides["obstacles"] = []
        if start == "random":
            overrides["initial"] = {"kind": "random"}
        if scn.imperfections.active:
            # the vector env simulates perfect sensing only: train without the radio's imperfections (stated
            # in the training record; evaluation runs the scenario as given)
            overrides["imperfections"] = {"delay_max": 0, "delay": None, "drop_prob": 0.0,
                                          "noise_std": [0.0, 0.0, 0.0]}
        if self.vec is not None:
            self.vec.close()
        self.vec = FormationVectorEnv(self.cfg.num_envs, scn, rl=self.rl, autoreset_mode=AutoresetMode.SAME_STEP,
                                      **overrides)
        self.num_robots = self.vec.model.num_robots
        self.n_feat = self.vec.single_observation_space.shape[0] // self.num_robots
        obs, _ = self.vec.reset(seed=self.cfg.seed + 1000 * index)
        self.obs = obs.reshape(self.cfg.num_envs, self.num_robots, self.n_feat)
        t_ep = self.vec.model.num_steps
        self.first_cut = (self.rng.integers(1, t_ep + 1, self.cfg.num_envs) if self.cfg.desync
                          else np.zeros(self.cfg.num_envs, dtype=int))
        self.stage = index
        if hasattr(self, "ep_cost"):
            self.ep_cost[:] = 0.0
            self.ep_len[:] = 0

    # -------------------------------------------------------------- networks on arrays
    def _norm(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8), -10.0, 10.0)

    def _values(self, nobs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reward and cost values (K M,) of normalised observations (K, M, F) (cost 0 without a cost critic)."""
        with torch.no_grad():
            x = torch.as_tensor(nobs, dtype=torch.float32)
            v = self.critic(x).reshape(-1).numpy().astype(np.float64)
            vc = (self.cost_critic(x).reshape(-1).numpy().astype(np.float64) if self.cost_critic is not None
                  else np.zeros_like(v))
        return v, vc

    # -------------------------------------------------------------- rollout
    def _rollout(self) -> dict[str, np.ndarray]:
        cfg, k, m, f = self.cfg, self.cfg.num_envs, self.num_robots, self.n_feat
        t_len, n = cfg.n_steps, self.n_slots
        buf = {"nobs": np.zeros((t_len, k, m, f), np.float32), "act": np.zeros((t_len, n, 2), np.float32),
               "logp": np.zeros((t_len, n), np.float32), "rew": np.zeros((t_len, n)),
               "cost": np.zeros((t_len, n)), "done": np.zeros((t_len, n)), "val": np.zeros((t_len, n)),
               "cval": np.zeros((t_len, n))}
        raw_rew = raw_cost = slot_sq = 0.0
        for t in range(t_len):
            self.obs_rms.update(self.obs.reshape(-1, f))
            nobs = self._norm(self.obs).astype(np.float32)
            buf["nobs"][t] = nobs
            with torch.no_grad():
                d = self.actor.dist(torch.as_tensor(nobs.reshape(n, f)))
                a = d.mean + d.stddev * torch.randn(d.mean.shape, generator=self.gen)
                buf["logp"][t] = d.log_prob(a).sum(-1).numpy()
            buf["act"][t] = a.numpy()
            buf["val"][t], buf["cval"][t] = self._values(nobs)
            obs, _, term, trunc, info = self.vec.step(np.clip(a.numpy(), -1, 1).reshape(k, 2 * m))
            cut = (self.ep_len + 1 == self.first_cut) & ~(term | trunc)
            self.first_cut = np.where(cut | term | trunc, 0, self.first_cut)     # only the first episode
            trunc = trunc | cut
            ended = term | trunc
            rew = slot_reward(self._reward_error(obs, ended & ~cut, info), cfg.slot_scale,
                              self.rl.max_formation_error)
            cost = np.asarray(info["robot_cost"], float)
            raw_rew += rew.sum()
            raw_cost += cost.sum()
            slot_sq += float(np.mean(np.sqrt(np.mean(info["robot_slot_error"] ** 2, axis=1)))) * k
            self._track_episodes(cost, ended, info, record=~cut)
            done = np.repeat(ended, m)
            r = self.rew_scale(rew.ravel(), done)
            c = self.cost_scale(cost.ravel(), done)
            if trunc.any():         # time limit (or a desync cut): bootstrap from the value of the last observation
                fin = np.stack([info["final_obs"][i] if trunc[i] and not cut[i] else obs[i] for i in range(k)])
                v_fin, vc_fin = self._values(self._norm(fin.reshape(k, m, f)))
                tr = np.repeat(trunc & ~term, m)
                r = r + cfg.gamma * v_fin * tr
                c = c + cfg.gamma * vc_fin * tr
            buf["rew"][t], buf["cost"][t], buf["done"][t] = r, c, done
            if cut.any():
                obs = self.vec.reset_copies(np.flatnonzero(cut))
            self.obs = obs.reshape(k, m, f)
        buf["last_val"], buf["last_cval"] = self._values(self._norm(self.obs))
        n_rs = t_len * n
        buf["stats"] = {"reward_per_robot_step": raw_rew / n_rs, "cost_per_robot_step": raw_cost / n_rs,
                        "eps_p_mean": slot_sq / (t_len * k)}
        return buf

    def _reward_error(self, obs: np.ndarray, ended: np.ndarray, info: dict) -> np.ndarray:
        """(K, M) error [m] of the state each step reached (the ended copies' last state, not their reset)."""
        if self.cfg.reward_error == "slot":
            return info["robot_slot_error"]
        o = obs.reshape(self.cfg.num_envs, self.num_robots, self.n_feat)
        if ended.any():
            o = o.copy()
            for c in np.flatnonzero(ended):
                o[c] = info["final_obs"][c].reshape(self.num_robots, self.n_feat)
        return np.hypot(o[..., 0], o[..., 1]) * self.rl.position_scale

    def _track_episodes(self, cost: np.ndarray, ended: np.ndarray, info: dict, record: np.ndarray) -> None:
        self.ep_cost += cost
        self.ep_len += 1
        for c in np.flatnonzero(ended):
            fin = info["robot_slot_error"][c]
            if record[c]:
                self.recent.append({"ep_cost": float(self.ep_cost[c].mean()), "ep_len": int(self.ep_len[c]),
                                    "final_eps_p": float(np.sqrt(np.mean(fin ** 2))),
                                    "collided": float(bool(info["collision"][c]))})
            self.ep_cost[c] = 0.0
            self.ep_len[c] = 0

    # -------------------------------------------------------------- update
    def _update(self, buf: dict[str, np.ndarray]) -> dict[str, float]:
        cfg = self.cfg
        stats: dict[str, float] = {}
        if cfg.lagrangian and self.recent:
            jc = float(np.mean([e["ep_cost"] for e in self.recent]))
            stats["lambda"] = lagrange_step(self.lam, self.opt_lam, jc, cfg.cost_limit)
        lam = float(self.lam.detach()) if cfg.lagrangian else 0.0
        adv, ret = gae(buf["rew"], buf["val"], buf["done"], buf["last_val"], cfg.gamma, cfg.gae_lambda)
        cadv, cret = gae(buf["cost"], buf["cval"], buf["done"], buf["last_cval"], cfg.gamma, cfg.gae_lambda)
        m, f = self.num_robots, self.n_feat
        units = adv.shape[0] * self.cfg.num_envs            # copy-steps; a minibatch takes all M robots of each
        obs = torch.as_tensor(buf["nobs"].reshape(units, m, f))
        act = torch.as_tensor(buf["act"].reshape(units, m, 2))
        logp_old = torch.as_tensor(buf["logp"].reshape(units, m))
        shape = (units, m)
        adv_t = torch.as_tensor(((adv - adv.mean()) / (adv.std() + 1e-8)).reshape(shape), dtype=torch.float32)
        if cfg.lagrangian:
            # standardised as OmniSafe does, so λ weighs two unit-size signals. This needs cost events in every
            # rollout (PPOConfig.desync): with all copies in phase, a rollout without an obstacle had cost
            # advantages of pure critic noise blown up to unit size (measured: J_c stayed at 16 per robot-episode,
            # as unconstrained IPPO's 20); centring them only, they stayed ~3x smaller than λ needs (λ = 5:
            # raw std 0.059 against the reward's 0.018, i.e. 0.3 after standardising the reward's; J_c 21)
            cadv_t = torch.as_tensor(((cadv - cadv.mean()) / (cadv.std() + 1e-8)).reshape(shape), dtype=torch.float32)
            adv_t = (adv_t - lam * cadv_t) / (1.0 + lam)
        ret_t = torch.as_tensor(ret.reshape(shape), dtype=torch.float32)
        cret_t = torch.as_tensor(cret.reshape(shape), dtype=torch.float32)
        if cfg.lr_decay:         # linear decay over the budget, from the robot-steps before this rollout
            frac = max(1.0 - (self.steps - self.rollout_steps) / cfg.total_robot_steps, 0.0)
            for opt in (self.opt_actor, self.opt_critic):
                for g in opt.param_groups:
                    g["lr"] = cfg.lr * frac
        mb = max(1, min(cfg.minibatch_size // m, units))
        kl = pl = vl = 0.0
        n_mb = 0
        for _ in range(cfg.epochs):
            perm = torch.as_tensor(self.rng.permutation(units))
            epoch_kl, epoch_mb = 0.0, 0
            for start in range(0, units - mb + 1, mb):
                idx = perm[start:start + mb]
                o = obs[idx]
                d = self.actor.dist(o.reshape(-1, f))
                logp = d.log_prob(act[idx].reshape(-1, 2)).sum(-1)
                log_ratio = logp - logp_old[idx].reshape(-1)
                ratio = log_ratio.exp()
                a = adv_t[idx].reshape(-1)
                loss_pi = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
                loss_pi = loss_pi - cfg.ent_coef * d.entropy().sum(-1).mean()
                self.opt_actor.zero_grad()
                loss_pi.backward()
                nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.opt_actor.step()
                loss_v = ((self.critic(o) - ret_t[idx]) ** 2).mean()
                if self.cost_critic is not None:
                    loss_v = loss_v + ((self.cost_critic(o) - cret_t[idx]) ** 2).mean()
                self.opt_critic.zero_grad()
                loss_v.backward()
                nn.utils.clip_grad_norm_([p for g in self.opt_critic.param_groups for p in g["params"]],
                                         cfg.max_grad_norm)
                self.opt_critic.step()
                with torch.no_grad():
                    step_kl = float(((ratio - 1) - log_ratio).mean())     # Schulman's k3 estimator
                kl, epoch_kl, epoch_mb = kl + step_kl, epoch_kl + step_kl, epoch_mb + 1
                pl, vl, n_mb = pl + float(loss_pi.detach()), vl + float(loss_v.detach()), n_mb + 1
            if cfg.target_kl > 0 and epoch_kl / max(epoch_mb, 1) > cfg.target_kl:
                break               # OmniSafe's kl_early_stop: the policy moved far enough for this rollout
        stats.update({"approx_kl": kl / max(n_mb, 1), "loss_pi": pl / max(n_mb, 1), "loss_v": vl / max(n_mb, 1),
                      "lambda": lam if cfg.lagrangian else 0.0,
                      "action_std": float(self.actor.log_std.detach().exp().mean())})
        return stats

    # -------------------------------------------------------------- loop
    def run(self, callback: Callable[[dict[str, Any]], None] | None = None, save: bool = True) -> dict[str, Any]:
        """Train until the budget is spent (from wherever the state is); returns the training record.

        Args:
            callback: called with each update's curve row (e.g. Optuna's pruning; it may raise to stop).
            save: write checkpoints, ``policy.pt`` and ``policy.json`` (off for search trials).
        """
        from tqdm.auto import tqdm

        writer = None
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            writer = SummaryWriter(str(self.out / "tb"), purge_step=self.steps or None)
        bar = tqdm(total=self.cfg.total_robot_steps, initial=self.steps, unit="robot-step", unit_scale=True,
                   desc=f"{self.cfg.algo} seed {self.cfg.seed}", disable=not self.progress)
        torch.set_num_threads(1)
        try:
            while self.steps < self.cfg.total_robot_steps:
                stage = self._stage_at(self.steps)
                if stage != self.stage:
                    self._enter_stage(stage)
                t0 = time.perf_counter()
                buf = self._rollout()
                self.steps += self.rollout_steps
                stats = self._update(buf)
                self.updates += 1
                dt = time.perf_counter() - t0
                self.wall += dt
                row = self._curve_row(buf["stats"], stats, dt)
                self.curve.append(row)
                if writer is not None:
                    for key, val in row.items():
                        if key != "robot_steps" and val is not None:
                            writer.add_scalar(key, val, self.steps)
                bar.update(self.rollout_steps)
                bar.set_postfix(eps_p=f"{row['eps_p_mean']:.3f}", cost=f"{row['cost_per_robot_step']:.4f}",
                                sps=f"{row['robot_steps_per_s']:.0f}")
                if save and self.updates % self.cfg.checkpoint_every == 0:
                    self.save_checkpoint()
                if callback is not None:
                    callback(row)
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        if not save:
            return self.record()
        self.save_checkpoint()
        return self.save_policy()

    def _curve_row(self, roll: dict[str, float], upd: dict[str, float], dt: float) -> dict[str, Any]:
        rec = list(self.recent)
        mean = (lambda key: float(np.mean([e[key] for e in rec])) if rec else None)
        return {"robot_steps": self.steps, "stage": self.stage, **roll,
                "ep_cost": mean("ep_cost"), "ep_len": mean("ep_len"), "final_eps_p": mean("final_eps_p"),
                "ep_collided": mean("collided"),
                **upd, "robot_steps_per_s": self.rollout_steps / dt}

    # -------------------------------------------------------------- persistence
    def _state(self) -> dict[str, Any]:
        nets = {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "cost_critic": None if self.cost_critic is None else self.cost_critic.state_dict()}
        opts = {"actor": self.opt_actor.state_dict(), "critic": self.opt_critic.state_dict(),
                "lam": self.opt_lam.state_dict()}
        return {"config": self.cfg.to_dict(), "nets": nets, "opts": opts, "lam": float(self.lam.detach()),
                "obs_rms": self.obs_rms.state(), "rew_scale": self.rew_scale.state(),
                "cost_scale": self.cost_scale.state(), "rng": self.rng.bit_generator.state,
                "gen": self.gen.get_state(), "torch_rng": torch.get_rng_state(), "stage": self.stage,
                "vec": pickle.dumps(self.vec), "obs": self.obs, "ep_cost": self.ep_cost, "ep_len": self.ep_len,
                "first_cut": self.first_cut,
                "recent": list(self.recent), "steps": self.steps, "updates": self.updates, "wall": self.wall,
                "curve": self.curve}

    def save_checkpoint(self) -> Path:
        path = self.out / "checkpoint.pt"
        _atomic_torch_save(self._state(), path)
        return path

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore the whole state saved by :meth:`save_checkpoint` (the config must match but the budget)."""
        st = torch.load(path, weights_only=False)   # our own file: it holds the pickled env and generators
        saved = PPOConfig.from_dict(st["config"])
        if replace(saved, total_robot_steps=self.cfg.total_robot_steps) != self.cfg:
            raise ValueError(f"checkpoint {str(path)!r} was written by another configuration; "
                             f"saved {saved.to_dict()}, asked {self.cfg.to_dict()}")
        self.actor.load_state_dict(st["nets"]["actor"])
        self.critic.load_state_dict(st["nets"]["critic"])
        if self.cost_critic is not None:
            self.cost_critic.load_state_dict(st["nets"]["cost_critic"])
        self.opt_actor.load_state_dict(st["opts"]["actor"])
        self.opt_critic.load_state_dict(st["opts"]["critic"])
        with torch.no_grad():
            self.lam.fill_(st["lam"])
        self.opt_lam.load_state_dict(st["opts"]["lam"])
        self.obs_rms.load(st["obs_rms"])
        self.rew_scale.load(st["rew_scale"])
        self.cost_scale.load(st["cost_scale"])
        self.rng.bit_generator.state = st["rng"]
        self.gen.set_state(st["gen"])
        torch.set_rng_state(st["torch_rng"])
        self.vec.close()
        self.vec, self.stage, self.obs = pickle.loads(st["vec"]), st["stage"], st["obs"]
        self.ep_cost, self.ep_len, self.first_cut = st["ep_cost"], st["ep_len"], st["first_cut"]
        self.recent = deque(st["recent"], maxlen=self.cfg.cost_window)
        self.steps, self.updates, self.wall, self.curve = st["steps"], st["updates"], st["wall"], st["curve"]

    def record(self) -> dict[str, Any]:
        """The training record: configuration, budget, wall time, machine, the curve."""
        import os

        import formation_env as fe

        perfect = fe.load_scenario(self.cfg.scenario).imperfections.active
        return {"algo": self.cfg.algo, "config": self.cfg.to_dict(), "robot_steps": self.steps,
                "code_revision": _git_revision(),
                "trained_without_scenario_imperfections": perfect,
                "updates": self.updates, "wall_time_s": self.wall,
                "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                            "torch": torch.__version__},
                "reward": "1 - log(1 + |delta_i| / d0) / log(1 + D / d0), d0 = slot_scale, D = 10 m",
                "cost": "info['robot_cost'] (violated constraints per robot-step), separate from the reward",
                "curve": self.curve}

    def save_policy(self) -> dict[str, Any]:
        from .marl_policy import save_policy

        rec = self.record()
        save_policy(self.out / "policy.pt", self.actor, self.obs_rms, self.cfg, self.vec.model.num_robots,
                    self.n_feat)
        (self.out / "policy.json").write_text(json.dumps(rec, indent=1, default=float))
        return rec


def _git_revision() -> str | None:
    """The repository's commit (with ``-dirty`` if modified), for the training record; None outside a checkout."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev or None


def train(config: PPOConfig, out: str | Path, *, resume: bool = True, tensorboard: bool = True,
          progress: bool = False) -> dict[str, Any]:
    """Train one run; resumes from ``out/checkpoint.pt`` when it exists and ``resume`` is set.

    Returns:
        the training record (also written to ``out/policy.json``; the policy to ``out/policy.pt``).
    """
    tr = Trainer(config, out, tensorboard=tensorboard, progress=progress)
    ck = Path(out) / "checkpoint.pt"
    if resume and ck.is_file():
        tr.load_checkpoint(ck)
    return tr.run()


def policy_from_checkpoint(out: str | Path) -> dict[str, Any]:
    """Write ``out/policy.pt`` and ``out/policy.json`` from ``out/checkpoint.pt`` (a run stopped before its end;
    the record's ``robot_steps`` says how far it got). Returns the record."""
    st = torch.load(Path(out) / "checkpoint.pt", weights_only=False)   # our own file
    tr = Trainer(PPOConfig.from_dict(st["config"]), out, tensorboard=False)
    tr.load_checkpoint(Path(out) / "checkpoint.pt")
    return tr.save_policy()
