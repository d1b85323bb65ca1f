"""Shaped-cost PPO (spec §5.3's "RL with cost shaping" baseline, the paper's criticism of [25]).

One Stable-Baselines3 PPO policy shared by all robots (parameter sharing): every robot of every env copy
is a slot of :class:`baselines.sb3_vec_env.ParallelVecEnv`, the policy maps a robot's own observation to
its own action, and the reward is minus the robot's stage cost and a shaped collision penalty
(:mod:`baselines.shaping`, IPF or APF), scaled. There is no barrier structure and no safety filter: the
policy learns safety only through the penalty, which is the point of the comparison (AC13).

Policy input [decision]: :func:`policy_features`, a fixed function of the robot's own observation that
drops the world-frame position and heading (which grow along the path and would make the policy depend
on where on the map it is) and expresses the received neighbour poses relative to the robot's own pose in
its body frame. Everything else (formation error, speeds, reference rates, sensed robots and obstacles)
is kept as observed. The controller applies the same map, so a saved model needs only its zip file.

Timing convention: the env's reward of step k is ``−r_i(x(k), u(k))``; the penalty is evaluated on the
observation *reached* by the step (k + 1), the state the action led to.

Usage::

    model = train_ppo("paper_sim", 2_000_000, seed=0, shaping="ipf", kappa=100.0)
    model.save("ppo.zip")
    env = formation_env.parallel_env("paper_sim")
    traj = rollout(env, PPOController.from_env(env, "ppo.zip"), seed=0)
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from pettingzoo import ParallelEnv
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecMonitor

from formation_env import FormationEnv, Scenario, load_scenario, wrap_angle
from formation_env.randomization import lane_obstacles  # re-exported: its home is formation_env

from .sb3_vec_env import ParallelVecEnv
from .shaping import ShapedReward, Shaping

__all__ = ["FEATURES_VERSION", "PPOController", "RandomObstacleEnv", "TqdmCallback", "build_ppo", "feature_size",
           "lane_obstacles", "load_policy", "policy_features", "train_centralized", "train_ppo", "training_vec_env"]

FEATURES_VERSION = "policy_features-v1"
"""Stored on trained models (``model.formation_features``); bump when :func:`policy_features` changes."""


# ---------------------------------------------------------------------------------------------- features
def feature_size(layout) -> int:
    """Length F of :func:`policy_features` for an observation layout (derived from it, not restated)."""
    return policy_features(layout, np.zeros((1, layout.size))).shape[1]


def policy_features(layout, obs: np.ndarray) -> np.ndarray:
    """The policy input of each robot, from its own raw observation only.

    ``[e_i (4) | v_i, v_r, ω_r, a_r (4) | s_i (1) | H x (valid, Δx, Δy, Δθ, Δv) | Kr x (valid, dx, dy) |
    Ko x (valid, dx, dy, radius)]``, where the neighbour block is the received pose minus the own pose
    (position rotated into the robot's body frame, Δθ wrapped); invalid slots stay zero.

    Args:
        layout: ``env.model.observation``.
        obs: (M, D) raw observations (or (D,)).

    Returns:
        (M, F) float64, F = :func:`feature_size` ``(layout)``.
    """
    b = layout.unpack(obs)
    m = len(b.error)
    th = b.pose[:, 2]
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    rel = b.neighbor_pose[..., :2] - b.pose[:, None, :2]
    valid = b.neighbor_valid
    nb = np.stack((valid,
                   valid * (c * rel[..., 0] + s * rel[..., 1]),
                   valid * (-s * rel[..., 0] + c * rel[..., 1]),
                   valid * wrap_angle(b.neighbor_pose[..., 2] - th[:, None]),
                   valid * (b.neighbor_pose[..., 3] - b.pose[:, None, 3])), axis=-1)
    rb = np.concatenate((b.robot_valid[..., None], b.robot_rel), axis=-1)
    ob = np.concatenate((b.obstacle_valid[..., None], b.obstacle_rel, b.obstacle_radius[..., None]), axis=-1)
    return np.concatenate((b.error, b.pose[:, 3:4], b.reference[:, 3:6], b.pinned[:, None],
                           nb.reshape(m, -1), rb.reshape(m, -1), ob.reshape(m, -1)), axis=1)


# ---------------------------------------------------------------------------------------------- randomisation
class RandomObstacleEnv(ParallelEnv):
    """A :class:`formation_env.FormationEnv` whose obstacles move to random lane points at every reset.

    ``reset(seed)`` seeds this wrapper's generator; each reset draws the obstacles with
    :func:`lane_obstacles`, builds a fresh FormationEnv on the modified scenario (the observation and
    action spaces do not depend on where the obstacles are) and resets it with a seed drawn from the same
    generator, so an episode sequence is a deterministic function of the first seed.

    Attributes delegate to the current inner env: ``model``, ``scenario``, ``agents``, ``world``, ``state()``.
    """

    metadata = FormationEnv.metadata

    def __init__(self, scenario: str | os.PathLike | Scenario, render_mode: str | None = None) -> None:
        self.base_scenario = load_scenario(scenario)
        self.render_mode = render_mode
        self.env = FormationEnv(self.base_scenario, render_mode=render_mode)
        self.possible_agents = list(self.env.possible_agents)
        self.observation_spaces = self.env.observation_spaces
        self.action_spaces = self.env.action_spaces
        self._rng = np.random.default_rng()

    @property
    def model(self):
        return self.env.model

    @property
    def scenario(self) -> Scenario:
        return self.env.scenario

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    @property
    def world(self):
        return self.env.world

    def state(self) -> np.ndarray:
        return self.env.state()

    def observation_space(self, agent: str):
        return self.env.observation_space(agent)

    def action_space(self, agent: str):
        return self.env.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        scn = self.base_scenario.replace(obstacles=lane_obstacles(self.base_scenario, self._rng))
        self.env.close()
        self.env = FormationEnv(scn, render_mode=self.render_mode)
        return self.env.reset(seed=int(self._rng.integers(2 ** 32)), options=options)

    def step(self, actions: dict):
        return self.env.step(actions)

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()


# ---------------------------------------------------------------------------------------------- training
def _make_env(scenario: Scenario, move_obstacles: bool, render_mode: str | None):
    return RandomObstacleEnv(scenario, render_mode) if move_obstacles else FormationEnv(scenario, render_mode)


def training_vec_env(scenario: str | os.PathLike | Scenario, *, n_copies: int = 4, randomize: bool = True,
                     shaping: Shaping = Shaping(), render_mode: str | None = None) -> ParallelVecEnv:
    """The training VecEnv of :func:`train_ppo`: ``n_copies`` env copies, one slot per robot.

    Args:
        scenario: built-in name, TOML path or :class:`formation_env.Scenario`.
        n_copies: env copies (num_envs = n_copies x M).
        randomize: random initial conditions (``initial.kind = "random"``, seeded per reset) and, if the
            scenario has obstacles, obstacles redrawn on the lanes every episode (:class:`RandomObstacleEnv`).
        shaping: the reward shaping and scale.
        render_mode: passed to every copy.
    """
    if n_copies < 1:
        raise ValueError(f"n_copies must be >= 1, got {n_copies}")
    scn = load_scenario(scenario)
    if randomize:
        scn = scn.replace(initial={"kind": "random", "poses": []})
    layout = FormationEnv(scn).model.observation     # the layout does not depend on obstacle positions
    fns = [partial(_make_env, scn, randomize and bool(scn.obstacles), render_mode) for _ in range(n_copies)]
    return ParallelVecEnv(fns, reward_fn=ShapedReward(layout, scn.safety, shaping),
                          obs_fn=partial(policy_features, layout))


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over timesteps (SB3's own ``progress_bar=True`` also needs ``rich``, not installed)."""

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm
        self.bar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, unit="step", desc="ppo",
                        smoothing=0.05)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _default_ppo_kwargs(num_envs: int) -> dict[str, Any]:
    # ~2048 samples per rollout whatever the number of robots; minibatches of 256.
    n_steps = max(16, 2048 // num_envs)
    return dict(n_steps=n_steps, batch_size=min(256, n_steps * num_envs), n_epochs=10, learning_rate=3e-4,
                gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0,
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64])))


def build_ppo(scenario: str | os.PathLike | Scenario, *, seed: int = 0, shaping: str | Shaping = "ipf",
              kappa: float = 100.0, n_copies: int = 4, randomize: bool = True,
              tensorboard_log: str | os.PathLike | None = None, ppo_kwargs: dict[str, Any] | None = None,
              reward_scale: float = 0.001, torch_threads: int | None = 1, verbose: int = 0) -> PPO:
    """The untrained shared-parameter PPO of :func:`train_ppo` on its (VecMonitor-wrapped) training VecEnv.

    Takes the arguments of :func:`train_ppo` except ``timesteps`` and ``progress``.
    """
    if tensorboard_log is not None:
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        except ImportError:
            raise ImportError("tensorboard_log needs the 'tensorboard' package, which is not installed "
                              "(pip install tensorboard), or pass tensorboard_log=None") from None
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    sh = shaping if isinstance(shaping, Shaping) else Shaping(kind=shaping, kappa=kappa, reward_scale=reward_scale)
    vec = VecMonitor(training_vec_env(scenario, n_copies=n_copies, randomize=randomize, shaping=sh))
    kw = _default_ppo_kwargs(vec.num_envs)
    kw.update(ppo_kwargs or {})
    model = PPO("MlpPolicy", vec, seed=seed, verbose=verbose, device="cpu",
                tensorboard_log=None if tensorboard_log is None else str(tensorboard_log), **kw)
    model.formation_features = FEATURES_VERSION
    model.formation_shaping = asdict(sh)
    return model


def train_ppo(scenario: str | os.PathLike | Scenario, timesteps: int, *, seed: int = 0,
              shaping: str | Shaping = "ipf", kappa: float = 100.0, n_copies: int = 4, randomize: bool = True,
              tensorboard_log: str | os.PathLike | None = None, progress: bool = True,
              ppo_kwargs: dict[str, Any] | None = None, reward_scale: float = 0.001,
              torch_threads: int | None = 1, verbose: int = 0) -> PPO:
    """Train the shared-parameter shaped-cost PPO policy.

    Args:
        scenario: built-in name, TOML path or :class:`formation_env.Scenario`.
        timesteps: total robot-steps of experience (SB3 counts each slot step; num_envs = n_copies x M).
        seed: seeds PPO (torch, action sampling) and the env copies (copy c resets with ``seed + c``).
        shaping: ``"ipf"``, ``"apf"``, ``"none"`` or a full :class:`baselines.shaping.Shaping` (then
            ``kappa`` and ``reward_scale`` are ignored).
        kappa: κ of the penalty.
        n_copies: env copies.
        randomize: random starts, and obstacles redrawn on the lanes each episode
            (see :func:`training_vec_env`).
        tensorboard_log: directory for SB3's TensorBoard logs (None: off).
        progress: show a tqdm bar.
        ppo_kwargs: overrides of the PPO settings (``n_steps``, ``batch_size``, ``gamma``, ``learning_rate``...;
            defaults: ~2048 samples per rollout, minibatch 256, 10 epochs, lr 3e-4, γ 0.99, λ 0.95, 64x64 nets).
        reward_scale: multiplies the shaped reward (see :mod:`baselines.shaping`).
        torch_threads: ``torch.set_num_threads`` value (1 by default: on 2 shared cores, two torch threads
            made step times swing 50x); None leaves torch alone. This is process-wide.
        verbose: SB3 verbosity.

    Returns:
        The trained ``stable_baselines3.PPO``; ``model.formation_features`` and ``model.formation_shaping``
        record the feature-map version and the shaping, and are saved with ``model.save``.
    """
    if isinstance(timesteps, bool) or not isinstance(timesteps, int) or timesteps < 1:
        raise ValueError(f"timesteps must be a positive integer, got {timesteps!r}")
    model = build_ppo(scenario, seed=seed, shaping=shaping, kappa=kappa, n_copies=n_copies, randomize=randomize,
                      tensorboard_log=tensorboard_log, ppo_kwargs=ppo_kwargs, reward_scale=reward_scale,
                      torch_threads=torch_threads, verbose=verbose)
    model.learn(total_timesteps=timesteps, callback=TqdmCallback() if progress else None,
                tb_log_name=f"ppo_{model.formation_shaping['kind']}")
    return model


# ---------------------------------------------------------------------------------------------- loading
MAX_MODEL_BYTES = 64 * 2**20
"""Largest model zip (and largest ``policy.pth`` inside it) read by :func:`load_policy` (the 64x64 nets are ~100 KB)."""
MAX_DATA_BYTES = 4 * 2**20
"""Largest ``data`` (JSON) entry read."""
_MAX_LAYERS, _MAX_WIDTH = 8, 4096


def _read_entry(archive: zipfile.ZipFile, name: str, limit: int) -> bytes:
    if name not in archive.namelist():
        raise ValueError(f"it has no '{name}' entry (not a Stable-Baselines3 model zip)")
    if archive.getinfo(name).file_size > limit:
        raise ValueError(f"its '{name}' entry is larger than {limit // 2**20} MiB")
    with archive.open(name) as fh:
        raw = fh.read(limit + 1)             # the header's size can lie: never read more than the cap
    if len(raw) > limit:
        raise ValueError(f"its '{name}' entry is larger than {limit // 2**20} MiB")
    return raw


def _net_arch(data: dict) -> dict[str, list[int]]:
    """The plain-JSON ``net_arch`` of the saved ``policy_kwargs`` (default: the 64x64 nets of :func:`build_ppo`)."""
    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict) or ":serialized:" in kwargs:
        raise ValueError("its policy_kwargs are not plain JSON (custom policy classes or activations are not "
                         "loaded: that would need unpickling)")
    unknown = set(kwargs) - {"net_arch"}
    if unknown:
        raise ValueError(f"its policy_kwargs have settings this loader does not rebuild: {sorted(unknown)}")
    arch = kwargs.get("net_arch", _default_ppo_kwargs(1)["policy_kwargs"]["net_arch"])
    if isinstance(arch, list):
        arch = {"pi": arch, "vf": arch}
    if not (isinstance(arch, dict) and set(arch) == {"pi", "vf"}
            and all(isinstance(v, list) and len(v) <= _MAX_LAYERS for v in arch.values())
            and all(isinstance(w, int) and not isinstance(w, bool) and 1 <= w <= _MAX_WIDTH
                    for v in arch.values() for w in v)):
        raise ValueError(f"its net_arch must be {{'pi': [...], 'vf': [...]}} of at most {_MAX_LAYERS} layer "
                         f"widths in [1, {_MAX_WIDTH}], got {str(arch)[:80]}")
    return {"pi": list(arch["pi"]), "vf": list(arch["vf"])}


def load_policy(path: str | os.PathLike, model, *, features_version: str = FEATURES_VERSION,
                feature_dim: int | None = None, action_bound: np.ndarray | None = None) -> ActorCriticPolicy:
    """Load the policy of a model zip written by ``PPO.save`` (:func:`train_ppo`), without unpickling anything.

    ``PPO.load`` unpickles the ``:serialized:`` entries of the zip's ``data`` file, so a crafted file runs code.
    This reads only plain JSON from ``data`` (``formation_features``, ``use_sde``, ``policy_kwargs.net_arch``),
    never decodes a ``:serialized:`` entry, rebuilds SB3's ``ActorCriticPolicy`` (the ``"MlpPolicy"`` of
    :func:`build_ppo`) for this env's feature and action sizes, and loads ``policy.pth`` with
    ``torch.load(weights_only=True)``; every tensor must have the key, shape and dtype (float32) of the rebuilt
    policy and be finite.

    Args:
        path: the ``.zip`` (``model.save("ppo")`` writes ``ppo.zip``; either name is accepted).
        model: ``env.model`` of the env the policy will act in.
        features_version, feature_dim, action_bound: the input the policy must have been trained on, its
            size and the action Box bound (defaults: :func:`policy_features` and ``u_max``; the RL-view
            policies of :mod:`baselines.rl_ppo` pass ``rl_features-v1``, its size and 1).

    Returns:
        The policy, in evaluation mode, on the CPU.

    Raises:
        ValueError: the file is missing, too large, not a zip, truncated or corrupt, not an SB3 PPO model, made
            by a custom policy, trained on other features, or its weights do not fit this env (the message
            says what is wrong; the caller names the file).
    """
    p = Path(path)
    if not p.exists() and Path(f"{path}.zip").exists():
        p = Path(f"{path}.zip")
    if not p.is_file():
        raise ValueError(f"PPO model file {str(path)!r} does not exist")
    f = feature_size(model.observation) if feature_dim is None else int(feature_dim)
    bound = model.u_max.astype(np.float32) if action_bound is None else np.asarray(action_bound, np.float32)
    try:
        if p.stat().st_size > MAX_MODEL_BYTES:
            raise ValueError(f"it is larger than {MAX_MODEL_BYTES // 2**20} MiB")
        with zipfile.ZipFile(p) as archive:
            try:
                data = json.loads(_read_entry(archive, "data", MAX_DATA_BYTES).decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise ValueError(f"its 'data' entry is not JSON text ({err})") from None
            if not isinstance(data, dict):
                raise ValueError(f"its 'data' entry is a JSON {type(data).__name__}, not an object")
            version = data.get("formation_features", FEATURES_VERSION)
            if version != features_version:
                raise ValueError(f"it was trained on features {str(version)[:60]!r}, this controller computes "
                                 f"{features_version!r}; retrain it (or use the controller of its kind)")
            if data.get("use_sde", False) is not False:
                raise ValueError("it uses state-dependent exploration (use_sde), which this loader does not rebuild")
            arch = _net_arch(data)
            weights = torch.load(io.BytesIO(_read_entry(archive, "policy.pth", MAX_MODEL_BYTES)),
                                 map_location="cpu", weights_only=True)
        obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (f,), dtype=np.float32)
        act_space = gymnasium.spaces.Box(-bound, bound, dtype=np.float32)
        policy = ActorCriticPolicy(obs_space, act_space, lambda _: 0.0, net_arch=arch)
        want = policy.state_dict()
        if not isinstance(weights, dict) or set(weights) != set(want):
            got = sorted(weights)[:6] if isinstance(weights, dict) else type(weights).__name__
            raise ValueError(f"its policy.pth does not hold the weights of an MlpPolicy with net_arch {arch} "
                             f"(got {got})")
        for key, ref in want.items():
            w = weights[key]
            if not isinstance(w, torch.Tensor) or w.dtype != ref.dtype or w.shape != ref.shape:
                what = f"{w.dtype} {tuple(w.shape)}" if isinstance(w, torch.Tensor) else type(w).__name__
                raise ValueError(f"weight {key!r} is {what}, expected {ref.dtype} {tuple(ref.shape)} (scenario "
                                 f"{model.scenario_name!r}: {f} policy features; max in-degree, "
                                 "max_observed_robots, max_observed_obstacles must match the training scenario)")
            if not torch.isfinite(w).all():
                raise ValueError(f"weight {key!r} is not finite")
        policy.load_state_dict(weights)
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - an outside file: whatever its parsers raise means "not a valid model"
        raise ValueError(f"not a readable Stable-Baselines3 model zip ({type(err).__name__}: "
                         f"{str(err)[:120]})") from None
    policy.set_training_mode(False)
    return policy


# ---------------------------------------------------------------------------------------------- controller
class PPOController:
    """A trained shared PPO policy as a :class:`formation_env.evaluation.Controller`.

    Each robot's action is the deterministic policy (the Gaussian mean) of :func:`policy_features` of its
    own observation; all robots go through the network in one batched forward pass, and the actions are
    saturated to the env's input bounds.

    Args:
        model_or_path: a ``stable_baselines3.PPO`` or the path of one saved with ``model.save`` (loaded by
            :func:`load_policy`, which unpickles nothing).
        env: the env it will act in (only ``env.model`` is read: agents, observation layout, input bounds).

    Raises:
        ValueError: the policy's input size does not match this env's features (a different scenario
            layout: max in-degree, observed robots or obstacles), or the file is not a valid model.
    """

    name = "ppo"

    def __init__(self, model_or_path, env) -> None:
        self.model = env.model
        self.agents = list(env.model.agents)
        self.layout = env.model.observation
        if isinstance(model_or_path, (str, os.PathLike)):
            self.policy = load_policy(model_or_path, env.model)
            return
        self.policy = model_or_path.policy
        version = getattr(model_or_path, "formation_features", FEATURES_VERSION)
        if version != FEATURES_VERSION:
            raise ValueError(f"the model was trained on features {version!r}, this code computes "
                             f"{FEATURES_VERSION!r}; retrain it")
        want = model_or_path.observation_space.shape
        if want != (feature_size(self.layout),):
            raise ValueError(f"the policy expects inputs of shape {want}, but scenario "
                             f"{env.model.scenario_name!r} gives {(feature_size(self.layout),)} (observation "
                             "layout: max in-degree, max_observed_robots, max_observed_obstacles must match)")

    @classmethod
    def from_env(cls, env, path: str | os.PathLike) -> "PPOController":
        return cls(path, env)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        agents = [a for a in self.agents if a in observations]
        obs = np.stack([observations[a] for a in agents])
        feats = policy_features(self.layout, obs).astype(np.float32)
        u, _ = self.policy.predict(feats, deterministic=True)
        u = self.model.saturate(np.asarray(u, dtype=float))
        return dict(zip(agents, u))


# ---------------------------------------------------------------------------------------------- centralised
def train_centralized(scenario: str | os.PathLike | Scenario, timesteps: int, seed: int = 0, *,
                      reward_scale: float = 1.0, progress: bool = False, ppo_kwargs: dict[str, Any] | None = None,
                      torch_threads: int | None = 1, verbose: int = 0):
    """Plain single-agent SB3 PPO on the centralised Gymnasium env ``formation_env/Formation-v0``.

    One policy sees the joint observation and outputs the joint action (no parameter sharing, no shaping:
    the env's own reward, multiplied by ``reward_scale``; the id's RL view already gives rewards in [0, 1]). This shows the Gymnasium registration working
    with off-the-shelf SB3; the shaped-cost baseline is :func:`train_ppo`.

    Returns:
        The trained ``stable_baselines3.PPO``.
    """
    import gymnasium

    from formation_env import ENV_ID

    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    env = gymnasium.make(ENV_ID, scenario=scenario)
    env = gymnasium.wrappers.TransformReward(env, lambda r: reward_scale * r)
    model = PPO("MlpPolicy", env, seed=seed, verbose=verbose, device="cpu", **(ppo_kwargs or {}))
    model.learn(total_timesteps=timesteps, callback=TqdmCallback() if progress else None)
    return model
