"""LazyMAPPO: parameter-shared MAPPO whose agents learn when they may skip running their network."""

import os
import time
import zipfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.utils import explained_variance, safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_lazyact.common.lagrangian import LagrangianCallback, PIDLagrangianCallback, make_lagrangian_callback
from sb3_lazyact.common.losses import LossLog, lazy_ppo_loss
from sb3_lazyact.common.masks import is_action_allowed
from sb3_lazyact.common.semi_mdp import bootstrap_truncation, decision_cost
from sb3_lazyact.common.training import LazyAlgorithmMixin, lazy_parameter_groups, set_learning_rate
from sb3_lazyact.common.validation import (
    check_finite_step,
    check_int_at_least,
    check_lazy_settings,
    check_ppo_arguments,
)
from sb3_lazyact.common.wrappers import check_gamma, check_max_skip, decode_inner_action
from sb3_lazyact.mappo.buffers import MAPPODecisionBuffer
from sb3_lazyact.mappo.policies import LazyMAPPOPolicy
from sb3_lazyact.mappo.vec_env import ParallelEnvPool, check_env_fn

SelfLazyMAPPO = TypeVar("SelfLazyMAPPO", bound="LazyMAPPO")

# Arguments a fine-tuned model takes over from the MAPPO it starts from (from_mappo), unless overridden
INHERITED_ARGUMENTS = (
    "n_envs",
    "learning_rate",
    "n_steps",
    "batch_size",
    "n_epochs",
    "gamma",
    "gae_lambda",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "normalize_value",
    "normalize_advantage",
    "use_agent_id",
    "seed",
)

# What LazyMAPPO.save writes ("spaces" is optional: files from before it was added lack it)
SAVED_KEYS = (
    "policy_class",
    "init_kwargs",
    "policy",
    "optimizer",
    "lagrangian",
    "value_normalizer",
    "num_timesteps",
    "num_decisions",
    "n_gradient_steps",
    "n_updates",
)

# Attributes of a saved multiplier that are settings (constructor arguments), not state: on load, arguments given
# to LazyMAPPO.load override them while alpha, the counters and the measurement window are restored
MULTIPLIER_SETTINGS = ("target_skip_ratio", "alpha_lr", "update_interval", "kp", "kd")


def read_saved_model(path: str, device: th.device | str = "cpu") -> dict[str, Any]:
    """
    Read what :meth:`LazyMAPPO.save` wrote, refusing anything else with an error that says what the file is.

    :param path: File path
    :param device: Torch device to map the tensors to
    :return: The saved dict
    :raises FileNotFoundError: if there is no file at ``path``
    :raises ValueError: if the file is not a LazyMAPPO file (an SB3 zip such as a LazyPPO model, a file
        ``torch.load`` cannot read, or a dict without LazyMAPPO's keys)
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"no LazyMAPPO file at {path!r}: give the path that LazyMAPPO.save(path) wrote")
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
        if "data" in names and ("policy.pth" in names or "_stable_baselines3_version" in names):
            raise ValueError(
                f"{path!r} is not a LazyMAPPO file: it looks like an SB3 model zip (e.g. a LazyPPO model saved with "
                "model.save); load it with LazyPPO.load(path) (or the SB3 class that saved it), and LazyMAPPO models "
                "with LazyMAPPO.load"
            )
    try:
        data = th.load(path, map_location=device, weights_only=False)
    except OSError:
        raise
    except Exception as error:
        raise ValueError(
            f"{path!r} is not a LazyMAPPO file (LazyMAPPO.save writes a torch.save dict): torch.load failed with "
            f"{type(error).__name__}: {error}"
        ) from error
    if not isinstance(data, dict):
        raise ValueError(
            f"{path!r} is not a LazyMAPPO file: it holds a {type(data).__name__}, LazyMAPPO.save writes a dict with "
            f"the keys {list(SAVED_KEYS)}"
        )
    missing = [key for key in SAVED_KEYS if key not in data]
    if missing:
        raise ValueError(
            f"{path!r} is not a LazyMAPPO file: its dict lacks the keys {missing} (it has {sorted(map(str, data))}); "
            "load a file written by LazyMAPPO.save"
        )
    return data


def restore_multiplier_state(
    callback: LagrangianCallback,
    saved_state: dict[str, Any],
    gradient_steps: int,
    restart_alpha: float | None = None,
) -> None:
    """
    Give a freshly built multiplier the saved state (alpha, the PID terms, the counters and the measurement
    window) while keeping its own settings (target, step size, interval, gains: those the model was built with,
    which may override the saved ones).

    A plain multiplier loaded as a PID one starts its integral term at the saved alpha (and without a previous
    error); a PID one loaded as plain keeps its alpha. When the interval changes, the count of adjustments is
    rebased to ``gradient_steps // update_interval`` so that the next adjustment falls at the next multiple of the
    new interval (the old count would otherwise make the callback apply many adjustments at once, or none for a
    long time).

    :param callback: The multiplier of the loaded model
    :param saved_state: ``__getstate__()`` of the saved multiplier
    :param gradient_steps: Gradient steps of the loaded model so far
    :param restart_alpha: If given (``initial_alpha`` passed to ``load``), alpha (and a PID's integral term)
        restarts at this value
    """
    state = {name: value for name, value in saved_state.items() if name not in MULTIPLIER_SETTINGS}
    pid = isinstance(callback, PIDLagrangianCallback)
    if pid and "integral" not in state:
        state["integral"] = float(state.get("alpha", callback.alpha))
        state["previous_error"] = None
    if not pid:
        state.pop("integral", None)
        state.pop("previous_error", None)
    interval_changed = saved_state.get("update_interval", callback.update_interval) != callback.update_interval
    callback.__setstate__(state)
    if interval_changed:
        callback.n_adjustments = gradient_steps // callback.update_interval
    if restart_alpha is not None:
        callback.alpha = float(restart_alpha)
        if pid:
            callback.integral = float(restart_alpha)


@dataclass
class PendingDecision:
    """An agent's decision whose action queue has not run out yet."""

    observation: np.ndarray
    critic_input: np.ndarray
    action: np.ndarray
    env_action: Any
    mask: np.ndarray | None
    value: float
    cost_value: float
    skip_log_prob: float
    action_log_prob: float
    planned_steps: int
    episode_start: bool
    start_time: int
    reward: float = 0.0
    steps: int = 0


class LazyMAPPO(LazyAlgorithmMixin):
    """
    MAPPO (centralised critic, decentralised actors sharing their parameters) with LazyAct skip heads, on a
    PettingZoo ParallelEnv with homogeneous agents.

    Each agent has its own action queue. At each primitive step only the agents whose queue is empty run the
    actor (one batched forward over all of them, across envs); a decision ``(k, a)`` fills the agent's queue
    with ``k + 1`` copies of ``a`` and the other agents repeat their queued action. Each decision is a semi-MDP
    transition of its agent: reward ``sum_i gamma^i r_i`` over its n primitive steps, discount ``gamma^n`` and
    cost ``1 - (1 - eps) * n`` (the ratio cost of :class:`sb3_lazyact.LazyPPO`). Where the env gives action
    masks (``observation["action_mask"]`` or ``info["action_mask"]``, ``Discrete`` action spaces) and a queued
    action becomes unavailable, the queue is cleared and the agent decides afresh (an inference like any other);
    masked actions get zero probability in the action head. The Lagrange multiplier
    alpha follows :class:`sb3_lazyact.LagrangianCallback` (once per ``alpha_update_interval`` gradient steps).
    ``max_skip=0`` is plain MAPPO with the same code.

    Environments: ``env_fn`` is called ``n_envs`` times and the copies are stepped in a loop by
    :class:`sb3_lazyact.mappo.vec_env.ParallelEnvPool`. SuperSuit's ``MarkovVectorEnv`` is not used: it makes
    every agent act at every step (agents here decide at different primitive steps), never flags truncation (so
    max_cycles could not be bootstrapped) and with ``black_death_v3`` its episodes do not end (SuperSuit 3.11).
    Here truncation is bootstrapped with ``gamma^n V(s_end)``; an agent that terminates (dies) mid-episode
    makes no decision after its last one (which ends with ``done``), so it is masked out of every loss, and its
    slot of the fallback global state is zero; an env is reset when all its agents are done. Agents that
    *appear* mid-episode are not supported (a ``RuntimeError`` says so).

    Centralised critic input, per agent: ``[agent observation, global state, skipping fraction, onehot(agent) if
    use_agent_id]``; the global state is ``env.state()`` where the env has one, else all agents' observations
    concatenated in ``possible_agents`` order (zeros for dead agents). The skipping fraction is the fraction of the
    env's possible agents whose action queue is non-empty at the primitive step at which the row is evaluated,
    counted before this step's deciders choose (a queue that ran out, was cut by a mask or ended with its agent's
    episode does not count); the same definition serves the rows of decisions, of truncation bootstraps and of
    the rollout's end. Value normalisation (``normalize_value``, MAPPO's ValueNorm) keeps a running mean / std of
    the reward returns and trains V on normalised targets.

    Units: ``total_timesteps`` and ``num_timesteps`` count primitive steps of the vectorised env (one step of
    each env copy counts 1, whatever its number of agents); ``n_steps`` is the rollout length in primitive
    steps per env. ``num_decisions`` counts agent decisions (actor inference rows). Decisions still pending at
    the end of a rollout are not cut: their queues carry over into the next rollout, as in deployment, and each
    is recorded (with the log-probabilities and values of the policy that made it) in the rollout in which it
    finishes. A rollout's GAE bootstraps each live agent's stream with the value of the start state of its next
    decision: the stored V and C of the decision in flight if there is one, else V and C of the state the agent
    stands in. A decision is thus recorded with fewer steps than it planned only when its episode ends or a mask
    rules its action out. ``rollout/ep_rew_mean`` is the episode reward summed over the agents.

    :param policy: ``"MlpPolicy"`` or a :class:`sb3_lazyact.mappo.policies.LazyMAPPOPolicy` subclass
    :param env_fn: Returns a new PettingZoo ParallelEnv
    :param n_envs: Number of env copies
    :param max_skip: K, the largest skip length
    :param target_skip_ratio: eps, in ``[0, K / (K + 1))``; 0 keeps alpha at 0
    :param cost_type: ``"ratio"``: cost ``1 - (1 - eps) * n`` per decision; ``"constant"``: 1 per decision
        (the LazyAct authors' form)
    :param cost_horizon: ``"myopic"`` (cost advantage ``c_t - C(s_t)``) or ``"discounted"``
    :param alpha_lr: Step size of the multiplier
    :param alpha_update_interval: Gradient steps between two multiplier adjustments
    :param initial_alpha: Starting alpha
    :param alpha_kp: Proportional gain; ``alpha_kp`` or ``alpha_kd`` > 0 makes the multiplier a PID Lagrangian
        (:class:`sb3_lazyact.common.lagrangian.PIDLagrangianCallback`, integral gain ``alpha_lr``)
    :param alpha_kd: Derivative gain of the PID Lagrangian
    :param learning_rate: Adam learning rate
    :param skip_lr_scale: The skip head learns with ``skip_lr_scale`` times the learning rate (as in LazyPPO)
    :param n_steps: Primitive steps per env per rollout
    :param batch_size: Decisions per mini-batch
    :param n_epochs: Epochs per rollout
    :param gamma: Discount per primitive step
    :param gae_lambda: GAE lambda (over decisions)
    :param clip_range: PPO clipping
    :param ent_coef: Entropy coefficient of the action factor
    :param skip_ent_coef: Entropy coefficient of the skip factor
    :param vf_coef: Reward value loss coefficient
    :param cost_vf_coef: Cost value loss coefficient
    :param max_grad_norm: Gradient clipping
    :param normalize_value: Value normalisation of the reward critic
    :param normalize_advantage: Normalise advantages per mini-batch
    :param use_agent_id: Append the agent's one-hot id to the critic input
    :param trainable: ``"all"`` trains every parameter; ``"heads"`` (for fine-tuning, see :meth:`from_mappo`) only
        the last layers: ``skip_net``, ``action_net`` (and ``log_std``), ``value_net`` and ``cost_value_net``
    :param policy_kwargs: Extra arguments of the policy (``net_arch``, ``activation_fn``, ``initial_no_skip_prob``, ...)
    :param verbose: 1 logs to stdout
    :param seed: Seed of torch, numpy and the first env resets
    :param device: Torch device
    """

    def __init__(
        self,
        policy: str | type[LazyMAPPOPolicy],
        env_fn: Callable[[], Any],
        n_envs: int = 8,
        max_skip: int = 2,
        target_skip_ratio: float = 0.0,
        cost_type: str = "ratio",
        cost_horizon: str = "myopic",
        alpha_lr: float = 0.05,
        alpha_update_interval: int = 100,
        initial_alpha: float = 0.0,
        alpha_kp: float = 0.0,
        alpha_kd: float = 0.0,
        learning_rate: float = 5e-4,
        skip_lr_scale: float = 1.0,
        n_steps: int = 128,
        batch_size: int = 256,
        n_epochs: int = 5,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float = 0.2,
        ent_coef: float = 0.01,
        skip_ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        cost_vf_coef: float = 0.5,
        max_grad_norm: float = 10.0,
        normalize_value: bool = True,
        normalize_advantage: bool = True,
        use_agent_id: bool = False,
        trainable: str = "all",
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        # Every argument is checked before an env is built
        check_env_fn(env_fn)
        self.max_skip = check_max_skip(max_skip)
        self.gamma = check_gamma(gamma)
        check_int_at_least("n_envs", n_envs, 1, "env copies")
        check_int_at_least("n_steps", n_steps, 1, "primitive steps per env per rollout")
        check_int_at_least("batch_size", batch_size, 2)
        check_ppo_arguments(
            learning_rate, n_epochs, gae_lambda, clip_range, ent_coef, skip_ent_coef, vf_coef, cost_vf_coef, max_grad_norm
        )
        self.lagrangian_callback = make_lagrangian_callback(
            target_skip_ratio, self.max_skip, alpha_lr, alpha_update_interval, initial_alpha, alpha_kp, alpha_kd
        )
        self.cost_type, self.cost_horizon, self.trainable, self.skip_lr_scale = check_lazy_settings(
            cost_type, cost_horizon, trainable, skip_lr_scale
        )
        if isinstance(policy, str):
            if policy != "MlpPolicy":
                raise ValueError(f"policy must be 'MlpPolicy' or a LazyMAPPOPolicy class, got {policy!r}")
            policy_class: type[LazyMAPPOPolicy] = LazyMAPPOPolicy
        elif isinstance(policy, type) and issubclass(policy, LazyMAPPOPolicy):
            policy_class = policy
        else:
            raise TypeError(f"policy must be 'MlpPolicy' or a LazyMAPPOPolicy class, got {policy!r}")
        self._init_kwargs = dict(
            n_envs=n_envs,
            max_skip=max_skip,
            target_skip_ratio=target_skip_ratio,
            alpha_lr=alpha_lr,
            alpha_update_interval=alpha_update_interval,
            initial_alpha=initial_alpha,
            alpha_kp=alpha_kp,
            alpha_kd=alpha_kd,
            cost_type=cost_type,
            cost_horizon=cost_horizon,
            learning_rate=learning_rate,
            skip_lr_scale=skip_lr_scale,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            ent_coef=ent_coef,
            skip_ent_coef=skip_ent_coef,
            vf_coef=vf_coef,
            cost_vf_coef=cost_vf_coef,
            max_grad_norm=max_grad_norm,
            normalize_value=normalize_value,
            normalize_advantage=normalize_advantage,
            use_agent_id=use_agent_id,
            trainable=trainable,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
        )
        self.policy_class = policy_class
        self.n_envs = n_envs
        self.learning_rate = learning_rate
        self.n_steps = n_steps
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.gae_lambda = gae_lambda
        self.clip_range = clip_range
        self.ent_coef = ent_coef
        self.skip_ent_coef = skip_ent_coef
        self.vf_coef = vf_coef
        self.cost_vf_coef = cost_vf_coef
        self.max_grad_norm = max_grad_norm
        self.normalize_value = normalize_value
        self.normalize_advantage = normalize_advantage
        self.verbose = verbose
        self.seed = seed
        self.device = th.device(device)
        if seed is not None:
            th.manual_seed(seed)
            np.random.seed(seed)

        self.env = ParallelEnvPool(env_fn, n_envs)
        action_space = self.env.action_space
        if not isinstance(action_space, (spaces.Discrete, spaces.MultiDiscrete, spaces.Box)):
            raise ValueError(f"LazyMAPPO supports Discrete, MultiDiscrete and Box action spaces, got {action_space}")
        self.policy = policy_class(
            obs_dim=self.env.obs_dim,
            state_dim=self.env.state_dim,
            n_agents=self.env.n_agents,
            action_space=action_space,
            max_skip=self.max_skip,
            use_agent_id=use_agent_id,
            **(policy_kwargs or {}),
        ).to(self.device)
        # Freeze what ``trainable`` leaves out; the skip head learns at skip_lr_scale times the learning rate
        self.optimizer = th.optim.Adam(
            lazy_parameter_groups(self.policy, self.trainable, self.skip_lr_scale), lr=learning_rate, eps=1e-5
        )
        set_learning_rate(self.optimizer, learning_rate)
        self.value_normalizer = RunningMeanStd(shape=())
        self.rollout_buffer = MAPPODecisionBuffer(self.gamma, gae_lambda, self.device)
        self.num_timesteps = 0
        self._num_decisions = 0
        self._n_gradient_steps = 0
        self._n_updates = 0
        self._pending: list[dict[str, PendingDecision]] = [{} for _ in range(n_envs)]
        self._episode_start: list[dict[str, bool]] = [{} for _ in range(n_envs)]
        self._env_time = np.zeros(n_envs, dtype=np.int64)
        self._episode_returns = np.zeros(n_envs, dtype=np.float64)
        self._episode_lengths = np.zeros(n_envs, dtype=np.int64)
        self.ep_info_buffer: deque[dict[str, float]] = deque(maxlen=100)
        self._needs_reset = True
        self._logger: Logger | None = None

    @classmethod
    def from_mappo(
        cls: type[SelfLazyMAPPO],
        mappo_model: "LazyMAPPO | str",
        env_fn: Callable[[], Any],
        max_skip: int = 2,
        target_skip_ratio: float = 0.0,
        trainable: str = "all",
        initial_no_skip_prob: float = 0.95,
        **kwargs: Any,
    ) -> SelfLazyMAPPO:
        """
        Build a LazyMAPPO from a MAPPO pre-trained without skipping (a LazyMAPPO with ``max_skip=0``, or the path it
        was saved to), ready for constrained fine-tuning.

        The actor and critic MLPs, the reward and cost value heads, the value normaliser and the action head
        (its weight on ``onehot(k)`` copied from the pre-trained ``k = 0`` column to every k, so the action does
        not depend on k at first) are copied, so the new model acts as the MAPPO did. The skip head starts with
        zero weights and a bias that picks ``k = 0`` with probability ``initial_no_skip_prob``. The optimiser and
        the counters start afresh; ``num_timesteps`` counts the fine-tuning steps.

        Hyperparameters (``n_envs``, learning rate, rollout and PPO settings, ``normalize_value``, ``use_agent_id``,
        ``seed``, ``policy_kwargs``) default to the MAPPO's; ``kwargs`` override them and pass any other argument.

        :param mappo_model: The pre-trained model (``max_skip=0``) or its path
        :param env_fn: Returns a new ParallelEnv (the kind the MAPPO was trained on)
        :param max_skip: K of the new model
        :param target_skip_ratio: eps
        :param trainable: ``"all"`` or ``"heads"`` (see the class docstring)
        :param initial_no_skip_prob: Initial ``P(k = 0)`` of the skip head
        :return: The model
        """
        if isinstance(mappo_model, str) or hasattr(mappo_model, "__fspath__"):
            mappo_model = LazyMAPPO.load(str(mappo_model), env_fn)
        if not isinstance(mappo_model, LazyMAPPO):
            raise TypeError(f"mappo_model must be a LazyMAPPO (or the path of one), got {type(mappo_model).__name__}")
        if mappo_model.max_skip != 0:
            raise ValueError(
                f"mappo_model must be a MAPPO pre-trained without skipping (max_skip=0), got max_skip={mappo_model.max_skip}"
            )
        arguments = {name: mappo_model._init_kwargs[name] for name in INHERITED_ARGUMENTS}
        policy_kwargs = dict(mappo_model._init_kwargs.get("policy_kwargs") or {})
        policy_kwargs.update(kwargs.pop("policy_kwargs", None) or {})
        policy_kwargs["initial_no_skip_prob"] = initial_no_skip_prob
        arguments.update(kwargs)
        model = cls(
            mappo_model.policy_class,
            env_fn,
            max_skip=max_skip,
            target_skip_ratio=target_skip_ratio,
            trainable=trainable,
            policy_kwargs=policy_kwargs,
            device=mappo_model.device,
            **arguments,
        )
        pretrained_spaces, new_spaces = mappo_model._space_signature(), model._space_signature()
        if pretrained_spaces != new_spaces:
            raise ValueError(f"env mismatch: the MAPPO was trained with {pretrained_spaces}, env_fn gives {new_spaces}")
        source, target = mappo_model.policy, model.policy
        with th.no_grad():
            for name in ("actor", "critic", "value_net", "cost_value_net"):
                getattr(target, name).load_state_dict(getattr(source, name).state_dict())
            latent_dim = source.action_net.in_features - 1
            target_net = target.action_net
            target_net.weight[:, :latent_dim] = source.action_net.weight[:, :latent_dim]
            target_net.weight[:, latent_dim:] = source.action_net.weight[:, latent_dim:]  # broadcast the k = 0 column
            target_net.bias.copy_(source.action_net.bias)
            if source.log_std is not None and target.log_std is not None:
                target.log_std.copy_(source.log_std)
        model.value_normalizer.mean = np.copy(mappo_model.value_normalizer.mean)
        model.value_normalizer.var = np.copy(mappo_model.value_normalizer.var)
        model.value_normalizer.count = mappo_model.value_normalizer.count
        return model

    # ------------------------------------------------------------------ properties
    @property
    def logger(self) -> Logger:
        """SB3 logger (stdout when ``verbose >= 1``, nothing otherwise, unless set with :meth:`set_logger`)."""
        if self._logger is None:
            self._logger = configure(None, ["stdout"] if self.verbose >= 1 else [])
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """
        :param logger: An SB3 logger, e.g. ``stable_baselines3.common.logger.configure(folder, ["csv"])``
        """
        self._logger = logger

    # ------------------------------------------------------------------ helpers
    def _value_scale(self) -> tuple[float, float]:
        return float(self.value_normalizer.mean), float(np.sqrt(self.value_normalizer.var + 1e-5))

    def _real_values(self, normalised: th.Tensor) -> np.ndarray:
        values = normalised.cpu().numpy().astype(np.float64)
        if self.normalize_value:
            mean, std = self._value_scale()
            values = values * std + mean
        return values

    def _critic_values(self, critic_inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with th.no_grad():
            values, cost_values = self.policy.values(th.as_tensor(critic_inputs, device=self.device))
        return self._real_values(values), cost_values.cpu().numpy().astype(np.float64)

    def _skipping_fraction(self, env_idx: int) -> float:
        """
        The critic's "fraction of agents currently skipping", the one definition used for every critic row (at a
        decision, at a truncation's bootstrap and at a rollout's end): the fraction of the env's possible agents
        whose action queue is non-empty at the primitive step at which the row is evaluated, counted before this
        step's deciders choose. A queue that the step's end empties (its decision ran its planned steps, or the
        agent's episode ended) or that a mask cuts does not count.

        ``self._pending[env_idx]`` holds exactly those queues wherever this is called: a decision leaves it when
        its queue runs out, when its agent's episode ends (truncated decisions are taken out before their
        bootstrap rows are built) or when the env's mask rules its action out, and the deciders of a step enter
        it only after their rows are built.

        :param env_idx: Which env
        :return: The fraction, in ``[0, 1]``
        """
        return len(self._pending[env_idx]) / self.env.n_agents

    def _critic_row(self, env_idx: int, agent: str, state: np.ndarray, fraction: float) -> np.ndarray:
        agent_idx = self.env.agent_index[agent]
        return self.policy.critic_input(
            self.env.last_obs[env_idx, agent_idx][None], state[None], np.array([fraction]), np.array([agent_idx])
        )[0]

    def _reset_env(self, env_idx: int, seed: int | None = None) -> None:
        self.env.reset(env_idx, seed=seed)
        self._pending[env_idx] = {}
        self._episode_start[env_idx] = dict.fromkeys(self.env.alive[env_idx], True)
        self._episode_returns[env_idx] = 0.0
        self._episode_lengths[env_idx] = 0

    def _reset_all(self) -> None:
        for env_idx in range(self.n_envs):
            self._reset_env(env_idx, seed=None if self.seed is None else self.seed + env_idx)
        self._needs_reset = False

    def _queued_action_unavailable(self, env_idx: int, agent: str, pending: PendingDecision) -> bool:
        mask = self.env.last_masks[env_idx].get(agent)
        if mask is None or not isinstance(self.env.action_space, spaces.Discrete):
            return False
        return not is_action_allowed(mask, pending.env_action, self.env.action_space)

    def _finish(self, env_idx: int, agent: str, done: bool, bootstrap: tuple[float, float] | None = None) -> None:
        """Record an agent's pending decision in the buffer and clear its queue."""
        self._record(env_idx, agent, self._pending[env_idx].pop(agent), done, bootstrap)

    def _record(
        self, env_idx: int, agent: str, pending: PendingDecision, done: bool, bootstrap: tuple[float, float] | None = None
    ) -> None:
        """
        Store a finished decision.

        :param env_idx: Its env
        :param agent: Its agent
        :param pending: The decision (already out of the agent's queue)
        :param done: Whether it ended the agent's episode
        :param bootstrap: ``(V, C)`` of the state reached, added with ``gamma^n`` at a truncation (C only with
            ``cost_horizon="discounted"``)
        """
        reward = pending.reward
        cost = decision_cost(1.0, pending.steps, self.cost_type, self.target_skip_ratio)
        if bootstrap is not None:
            reward, cost = bootstrap_truncation(reward, cost, self.gamma**pending.steps, *bootstrap, self.cost_horizon)
        self.rollout_buffer.add(
            observation=pending.observation,
            critic_input=pending.critic_input,
            action=pending.action,
            mask=pending.mask,
            value=pending.value,
            cost_value=pending.cost_value,
            skip_log_prob=pending.skip_log_prob,
            action_log_prob=pending.action_log_prob,
            reward=reward,
            cost=cost,
            primitive_steps=pending.steps,
            done=done,
            episode_start=pending.episode_start,
            env_index=env_idx,
            agent_index=self.env.agent_index[agent],
            start_time=pending.start_time,
        )
        self.lagrangian_callback.record([pending.steps])

    def _decide(self) -> None:
        """One batched actor forward over every live agent whose queue is empty, in every env."""
        deciders: list[tuple[int, str]] = []
        for env_idx in range(self.n_envs):
            for agent in self.env.possible_agents:
                if agent in self.env.alive[env_idx] and agent not in self._pending[env_idx]:
                    deciders.append((env_idx, agent))
        if not deciders:
            return
        env_indices = np.array([e for e, _ in deciders])
        agent_indices = np.array([self.env.agent_index[a] for _, a in deciders])
        observations = self.env.last_obs[env_indices, agent_indices]
        states = np.stack([self.env.global_state(e) for e in range(self.n_envs)])[env_indices]
        fractions = np.array([self._skipping_fraction(e) for e in range(self.n_envs)])[env_indices]
        critic_inputs = self.policy.critic_input(observations, states, fractions, agent_indices)
        masks_list = [self.env.last_masks[e].get(a) for e, a in deciders]
        use_masks = any(m is not None for m in masks_list) and isinstance(self.env.action_space, spaces.Discrete)
        masks = None
        if use_masks:
            n_actions = int(self.env.action_space.n)  # type: ignore[attr-defined]
            masks = np.stack([m if m is not None else np.ones(n_actions, dtype=bool) for m in masks_list])
        with th.no_grad():
            obs_tensor = th.as_tensor(observations, device=self.device)
            mask_tensor = None if masks is None else th.as_tensor(masks, device=self.device)
            actions, skip_log_probs, action_log_probs = self.policy.act(obs_tensor, mask_tensor)
        values, cost_values = self._critic_values(critic_inputs)
        actions_np = actions.cpu().numpy()
        skip_np = skip_log_probs.cpu().numpy()
        action_np = action_log_probs.cpu().numpy()
        for row, (env_idx, agent) in enumerate(deciders):
            flat = actions_np[row]
            env_action = decode_inner_action(flat[1:], self.env.action_space)
            if isinstance(self.env.action_space, spaces.Box):
                env_action = np.clip(env_action, self.env.action_space.low, self.env.action_space.high)
            self._pending[env_idx][agent] = PendingDecision(
                observation=observations[row].copy(),
                critic_input=critic_inputs[row],
                action=flat.copy(),
                env_action=env_action,
                mask=None if masks is None else masks[row],
                value=float(values[row]),
                cost_value=float(cost_values[row]),
                skip_log_prob=float(skip_np[row]),
                action_log_prob=float(action_np[row]),
                planned_steps=round(float(flat[0])) + 1,
                episode_start=self._episode_start[env_idx].get(agent, False),
                start_time=int(self._env_time[env_idx]),
            )
            self._episode_start[env_idx][agent] = False
        self._num_decisions += len(deciders)

    def _cut_unavailable(self, env_idx: int) -> None:
        """End the pending decisions whose queued action the env's latest action mask rules out."""
        for agent in list(self._pending[env_idx]):
            if self._queued_action_unavailable(env_idx, agent, self._pending[env_idx][agent]):
                self._finish(env_idx, agent, done=False)

    def _step_env(self, env_idx: int) -> None:
        """
        One primitive step of one env: every live agent takes the first action of its queue. Afterwards the queues
        that ran out, the decisions of agents whose episode ended and those whose queued action the new mask rules
        out are recorded, so that ``self._pending`` holds the non-empty queues (see :meth:`_skipping_fraction`).
        """
        alive = [a for a in self.env.possible_agents if a in self.env.alive[env_idx]]
        actions = {agent: self._pending[env_idx][agent].env_action for agent in alive}
        _, rewards, terminations, truncations, _ = self.env.step(env_idx, actions)
        check_finite_step(
            self.env.last_obs[env_idx],
            np.array(list(rewards.values()), dtype=np.float64),
            self.num_timesteps,
            "step a copy of env_fn() by hand with the same actions",
        )
        self._env_time[env_idx] += 1
        self._episode_lengths[env_idx] += 1
        still_present = set(self.env.envs[env_idx].agents)
        truncated: list[str] = []
        finished: list[str] = []
        for agent in alive:
            pending = self._pending[env_idx][agent]
            reward = float(rewards.get(agent, 0.0))
            pending.reward += self.gamma**pending.steps * reward
            pending.steps += 1
            self._episode_returns[env_idx] += reward
            if terminations.get(agent, False) or (agent not in still_present and not truncations.get(agent, False)):
                self._finish(env_idx, agent, done=True)
                finished.append(agent)
            elif truncations.get(agent, False):
                truncated.append(agent)
            elif pending.steps >= pending.planned_steps:
                self._finish(env_idx, agent, done=False)
        # A truncated agent's queue ends with its episode: out of the pending ones before the bootstrap rows
        truncated_decisions = [self._pending[env_idx].pop(agent) for agent in truncated]
        self._cut_unavailable(env_idx)
        if truncated:
            # Bootstrap with V of the state the truncated agents stand in: gamma^n V(s_end)
            state = self.env.global_state(env_idx)
            fraction = self._skipping_fraction(env_idx)
            rows = np.stack([self._critic_row(env_idx, agent, state, fraction) for agent in truncated])
            values, cost_values = self._critic_values(rows)
            for row, (agent, pending) in enumerate(zip(truncated, truncated_decisions, strict=True)):
                bootstrap = (float(values[row]), float(cost_values[row]))
                self._record(env_idx, agent, pending, done=True, bootstrap=bootstrap)
                finished.append(agent)
        for agent in finished:
            self.env.mark_dead(env_idx, agent)
        if not self.env.alive[env_idx]:
            self.ep_info_buffer.append({"r": float(self._episode_returns[env_idx]), "l": int(self._episode_lengths[env_idx])})
            self._reset_env(env_idx)

    def _flush(self) -> None:
        """
        End of rollout: give every live agent's stream the values its GAE bootstraps with, those of the start state
        of its next decision. Pending decisions are not cut: they carry over to the next rollout, where they are
        recorded when they finish. An agent with a decision in flight gets that decision's stored V and C (its next
        decision started there); an agent without one decides at the next step, in the state it stands in now, and
        gets V and C of it.
        """
        rows, keys = [], []
        for env_idx in range(self.n_envs):
            state: np.ndarray | None = None
            for agent in self.env.possible_agents:
                if agent not in self.env.alive[env_idx]:
                    continue
                agent_idx = self.env.agent_index[agent]
                pending = self._pending[env_idx].get(agent)
                if pending is not None:
                    self.rollout_buffer.set_last_values(env_idx, agent_idx, pending.value, pending.cost_value)
                    continue
                if state is None:
                    state = self.env.global_state(env_idx)
                rows.append(self._critic_row(env_idx, agent, state, self._skipping_fraction(env_idx)))
                keys.append((env_idx, agent_idx))
        if rows:
            values, cost_values = self._critic_values(np.stack(rows))
            for (env_idx, agent_idx), value, cost_value in zip(keys, values, cost_values, strict=True):
                self.rollout_buffer.set_last_values(env_idx, agent_idx, float(value), float(cost_value))

    def collect_rollouts(self) -> None:
        """Run ``n_steps`` primitive steps in each env and fill the rollout buffer with the finished decisions."""
        if self._needs_reset:
            self._reset_all()
        self.rollout_buffer.reset()
        self.lagrangian_callback.maybe_update(self._n_gradient_steps)
        for _ in range(self.n_steps):
            self._decide()
            for env_idx in range(self.n_envs):
                self._step_env(env_idx)
            self.num_timesteps += self.n_envs
        self._flush()
        self.rollout_buffer.compute_returns_and_advantage(myopic_cost=self.cost_horizon == "myopic")

    # ------------------------------------------------------------------ training
    def train(self) -> None:
        """PPO epochs over the decisions of the rollout buffer (factored clipped loss as in LazyPPO)."""
        buffer = self.rollout_buffer
        if self.normalize_value:
            self.value_normalizer.update(buffer.data["returns"].astype(np.float64))
        value_scale = self._value_scale() if self.normalize_value else None
        coefficients = self._loss_coefficients(self.clip_range)
        alpha = self.alpha
        self.policy.train()
        losses = LossLog()
        for _ in range(self.n_epochs):
            for batch in buffer.get(self.batch_size, value_scale):
                skip_log_prob, action_log_prob, skip_entropy, action_entropy = self.policy.evaluate_actions(
                    batch.observations, batch.actions, batch.masks
                )
                values, cost_values = self.policy.values(batch.critic_inputs)
                lazy_loss = lazy_ppo_loss(
                    batch,
                    batch.old_action_log_prob,
                    skip_log_prob,
                    action_log_prob,
                    skip_entropy,
                    action_entropy,
                    values,
                    cost_values,
                    alpha,
                    coefficients,
                )
                self.optimizer.zero_grad()
                lazy_loss.loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.optimizer.step()
                self._n_gradient_steps += 1
                losses.add(lazy_loss)
            self._n_updates += 1
        self.policy.eval()
        data = buffer.data
        self.logger.record("train/policy_gradient_loss", safe_mean(losses.policy_losses))
        self.logger.record("train/value_loss", safe_mean(losses.value_losses))
        self.logger.record("train/entropy", -safe_mean(losses.entropy_losses))
        self.logger.record("train/skip_entropy", -safe_mean(losses.skip_entropy_losses))
        self.logger.record("train/clip_fraction", safe_mean(losses.clip_fractions))
        self.logger.record("train/explained_variance", float(explained_variance(data["values"], data["returns"])))
        self.logger.record("train/n_updates", self._n_updates)
        self._record_lazyact(data["primitive_steps"], losses.cost_value_losses)

    def learn(
        self: SelfLazyMAPPO, total_timesteps: int, log_interval: int = 1, reset_num_timesteps: bool = True
    ) -> SelfLazyMAPPO:
        """
        Train for ``total_timesteps`` primitive steps of the vectorised env (rounded up to whole rollouts).

        :param total_timesteps: Primitive steps (summed over the env copies)
        :param log_interval: Dump the logger every ``log_interval`` rollouts
        :param reset_num_timesteps: Restart the step and decision counters (alpha and the optimiser carry on)
        :return: self
        """
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._num_decisions = 0
            self._needs_reset = True
        target = self.num_timesteps + total_timesteps if not reset_num_timesteps else total_timesteps
        start_time, start_steps = time.time(), self.num_timesteps
        iteration = 0
        while self.num_timesteps < target:
            self.collect_rollouts()
            self.train()
            iteration += 1
            if log_interval and iteration % log_interval == 0:
                elapsed = max(time.time() - start_time, 1e-8)
                self.logger.record("time/iterations", iteration)
                self.logger.record("time/fps", int((self.num_timesteps - start_steps) / elapsed))
                self.logger.record("time/total_timesteps", self.num_timesteps)
                if self.ep_info_buffer:
                    self.logger.record("rollout/ep_rew_mean", safe_mean([info["r"] for info in self.ep_info_buffer]))
                    self.logger.record("rollout/ep_len_mean", safe_mean([info["l"] for info in self.ep_info_buffer]))
                self.logger.dump(step=self.num_timesteps)
        return self

    # ------------------------------------------------------------------ acting, saving and loading
    def predict(self, observations: dict[str, Any], deterministic: bool = True) -> dict[str, tuple[int, Any]]:
        """
        One decision per agent (no queue: the caller repeats each action k more times).

        :param observations: Observation per agent
        :param deterministic: Modes instead of samples
        :return: ``(k, action)`` per agent
        """
        agents = list(observations)
        obs = np.stack([self.env.actor_obs(observations[agent]) for agent in agents])
        masks_list = [self.env.action_mask(observations[agent], None) for agent in agents]
        masks = None
        if any(m is not None for m in masks_list) and isinstance(self.env.action_space, spaces.Discrete):
            n_actions = int(self.env.action_space.n)
            masks = th.as_tensor(np.stack([m if m is not None else np.ones(n_actions, dtype=bool) for m in masks_list]))
        with th.no_grad():
            actions, _, _ = self.policy.act(th.as_tensor(obs, device=self.device), masks, deterministic=deterministic)
        actions_np = actions.cpu().numpy()
        return {
            agent: (round(float(flat[0])), decode_inner_action(flat[1:], self.env.action_space))
            for agent, flat in zip(agents, actions_np, strict=True)
        }

    def evaluate_lazy(
        self, env_fn: Callable[[], Any], n_eval_episodes: int = 10, deterministic: bool = True, count_flops: bool = True
    ) -> dict[str, Any]:
        """
        Evaluate with per-agent action queues (:func:`sb3_lazyact.mappo.evaluate_lazy_mappo`); this is how
        :func:`sb3_lazyact.evaluate_lazy_policy` evaluates a LazyMAPPO model.

        :param env_fn: Returns a new PettingZoo ParallelEnv of the kind the model was trained on
        :param n_eval_episodes: Episodes to run
        :param deterministic: Modes of the skip and action distributions instead of samples
        :param count_flops: Count the FLOPs of one agent's actor forward
        :return: See :func:`sb3_lazyact.mappo.evaluate_lazy_mappo`
        :raises TypeError: if ``env_fn`` is a gymnasium env or a VecEnv (or not callable)
        """
        from sb3_lazyact.mappo.evaluation import evaluate_lazy_mappo  # it imports this module

        if not callable(env_fn) or isinstance(env_fn, (gym.Env, VecEnv)):
            raise TypeError(
                f"env must be a function returning a new PettingZoo ParallelEnv for a LazyMAPPO model, got {env_fn!r}"
            )
        return evaluate_lazy_mappo(
            self, env_fn, n_eval_episodes=n_eval_episodes, deterministic=deterministic, count_flops=count_flops
        )

    def _space_signature(self) -> dict[str, Any]:
        # What a saved model must find again in the env it is loaded with
        return {
            "obs_dim": self.env.obs_dim,
            "state_dim": self.env.state_dim,
            "n_agents": self.env.n_agents,
            "action_space": repr(self.env.action_space),
        }

    def save(self, path: str) -> None:
        """
        Save the constructor arguments, the policy and optimiser weights, alpha and the multiplier's state,
        the value normaliser and the counters (``torch.save`` of a dict).

        :param path: File path
        """
        th.save(
            {
                "policy_class": self.policy_class,
                "init_kwargs": self._init_kwargs,
                "spaces": self._space_signature(),
                "policy": self.policy.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "lagrangian": self.lagrangian_callback.__getstate__(),
                "value_normalizer": (self.value_normalizer.mean, self.value_normalizer.var, self.value_normalizer.count),
                "num_timesteps": self.num_timesteps,
                "num_decisions": self._num_decisions,
                "n_gradient_steps": self._n_gradient_steps,
                "n_updates": self._n_updates,
            },
            path,
        )

    @classmethod
    def load(
        cls: type[SelfLazyMAPPO], path: str, env_fn: Callable[[], Any], device: th.device | str = "cpu", **kwargs: Any
    ) -> SelfLazyMAPPO:
        """
        Load a model saved with :meth:`save` (``torch.load`` with ``weights_only=False``: load only files you trust).

        Arguments in ``kwargs`` override the saved ones, and the model, its multiplier and ``_init_kwargs`` all
        take them: the multiplier's state (alpha, the PID terms, its counters and measurement window) is restored,
        its settings (``target_skip_ratio``, ``alpha_lr``, ``alpha_update_interval``, ``alpha_kp``, ``alpha_kd``)
        are the given ones (see :func:`restore_multiplier_state`); ``initial_alpha`` restarts alpha at that value;
        ``learning_rate`` and ``skip_lr_scale`` set the restored optimiser's learning rates.

        :param path: File path
        :param env_fn: Returns a new ParallelEnv (the same kind as in training)
        :param device: Torch device
        :param kwargs: Constructor arguments to override (e.g. ``n_envs``, ``target_skip_ratio``)
        :return: The model
        :raises FileNotFoundError: if there is no file at ``path``
        :raises ValueError: if the file is not a LazyMAPPO file, or the env does not match the saved model
        """
        path = os.fspath(path)
        data = read_saved_model(path, device)
        init_kwargs = dict(data["init_kwargs"])
        init_kwargs.update(kwargs)
        model = cls(data["policy_class"], env_fn, device=device, **init_kwargs)
        saved, current = data.get("spaces"), model._space_signature()
        if saved is not None and saved != current:
            differences = ", ".join(f"{key} {saved[key]} (env: {current[key]})" for key in saved if saved[key] != current[key])
            raise ValueError(f"env mismatch: the model in {path} was saved with {differences}")
        model.policy.load_state_dict(data["policy"])
        model.optimizer.load_state_dict(data["optimizer"])
        # load_state_dict brings back the saved learning rates and scales: the model's own (possibly overridden) ones apply
        for group, lr_scale in zip(model.optimizer.param_groups, (1.0, model.skip_lr_scale), strict=True):
            group["lr_scale"] = lr_scale
        set_learning_rate(model.optimizer, float(model.learning_rate))
        restore_multiplier_state(
            model.lagrangian_callback,
            data["lagrangian"],
            int(data["n_gradient_steps"]),
            restart_alpha=kwargs.get("initial_alpha"),
        )
        mean, var, count = data["value_normalizer"]
        model.value_normalizer.mean, model.value_normalizer.var, model.value_normalizer.count = mean, var, count
        model.num_timesteps = data["num_timesteps"]
        model._num_decisions = data["num_decisions"]
        model._n_gradient_steps = data["n_gradient_steps"]
        model._n_updates = data["n_updates"]
        return model
